"""Summarises ``python -m hil join`` results (join.json files) per track and scenario.

    python docs/results/join_summary.py DIR/*/join.json

Per scenario: the decision correlation with the ideal skyhook decision, mean (min ... max) over
every join of every seed, its mean difference to the uninterrupted controller in the same
windows, and the heave-velocity error (m/s RMS), mean (min ... max).
"""
from __future__ import annotations

import json
import sys
from collections import defaultdict

import numpy as np


def summarise(paths: list[str]) -> str:
    rows: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    seeds: dict[tuple, set] = defaultdict(set)
    for path in paths:
        with open(path, encoding="utf-8") as handle:
            result = json.load(handle)
        track = (result["track"], result.get("speed_kmh"))
        seeds[track].add(result["seed"])
        for entry in result["joins"]:
            reference = entry["uninterrupted"]["decision_correlation"]
            for name, figures in entry.items():
                if not isinstance(figures, dict):
                    continue
                rows[track][name].append((figures["decision_correlation"],
                                          figures["decision_correlation"] - reference,
                                          figures["heave_error_rms"]))
    out = []
    for track, scenarios in rows.items():
        name, speed = track
        out.append(f"{name} {speed if speed is not None else 'default'} km/h, seeds "
                   f"{', '.join(str(s) for s in sorted(seeds[track]))}")
        out.append("")
        out.append("| scenario | joins | decision correlation | minus uninterrupted | heave error (m/s RMS) |")
        out.append("|---|---|---|---|---|")
        for scenario, values in scenarios.items():
            a = np.array([[np.nan if v is None else v for v in row] for row in values], float)
            corr, diff, err = a[:, 0], a[:, 1], a[:, 2]
            out.append(f"| {scenario} | {len(a)} | {corr.mean():.3f} ({corr.min():.2f} … {corr.max():.2f}) | "
                       f"{diff.mean():+.3f} ({diff.min():+.2f} … {diff.max():+.2f}) | "
                       f"{np.nanmean(err):.3f} ({np.nanmin(err):.3f} … {np.nanmax(err):.3f}) |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print(summarise(sys.argv[1:]))

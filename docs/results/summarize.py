"""Tables of the re-measurement (docs/results/remeasure.sh, diagnose.sh) from the runs' metrics.json.

    python docs/results/summarize.py OUT [--diag DIAG_OUT]  > remeasure.md

Reads only what the runs wrote; a missing run is a "–" and the mean is over the seeds present.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

MAIN_CASES = ("iso-rough@10", "iso-smooth@15")
VEHICLES = ("nominal", "mismatch")
CONTROLLERS = ("passive", "sky-cg", "sky-ra")
NF_METRIC = {"nf-heave": "heave_rms", "nf-pitch": "pitch_rms", "nf-roll": "roll_rms",
             "nf-wheelhop": "dtl_rms_max_kN"}
LIMIT = 0.90


def load(dir_: Path) -> dict[str, dict]:
    runs = {}
    if dir_.is_dir():
        for path in sorted(dir_.glob("*/metrics.json")):
            runs[path.parent.name.replace("_", ":", 1) if path.parent.name.startswith("fixed_")
                 else path.parent.name] = json.loads(path.read_text("utf-8"))
    return runs


def current(name: str) -> float:
    return float(name.split(":", 1)[1])


def best_fixed(runs: dict[str, dict], metric: str):
    fixed = sorted((k for k in runs if k.startswith("fixed:")), key=current)
    if not fixed:
        return None
    best = min(fixed, key=lambda k: (runs[k][metric], current(k)))
    swept = [current(k) for k in fixed]
    at_edge = current(best) in (swept[0], swept[-1]) and current(best) not in (0.0, 2.0)
    return best, runs[best][metric], swept, at_edge


def fmt(v, digits=4) -> str:
    return "–" if v is None else f"{v:.{digits}g}"


def seeds_of(out: Path, vehicle: str) -> list[int]:
    return sorted(int(p.name[4:]) for p in (out / vehicle).glob("seed*") if p.name[4:].isdigit())


def main_tables(out: Path) -> tuple[list[str], dict]:
    lines, summary = [], {}
    for case in MAIN_CASES:
        for vehicle in VEHICLES:
            lines += [f"### {case}, {vehicle} vehicle", "",
                      "| seed | best fixed | swept A | " + " | ".join(CONTROLLERS)
                      + " | best fixed heave | sky-cg/best | sky-ra/best |",
                      "|---|---|---|" + "---|" * len(CONTROLLERS) + "---|---|---|"]
            ratios = {"sky-cg": [], "sky-ra": []}
            for seed in seeds_of(out, vehicle):
                runs = load(out / vehicle / f"seed{seed}" / case)
                found = best_fixed(runs, "heave_rms")
                if found is None:
                    continue
                name, value, swept, edge = found
                cells = [str(seed), name + (" (edge of sweep)" if edge else ""),
                         ",".join(f"{a:g}" for a in swept)]
                cells += [fmt(runs.get(k, {}).get("heave_rms")) for k in CONTROLLERS]
                cells.append(fmt(value))
                for k in ("sky-cg", "sky-ra"):
                    r = runs[k]["heave_rms"] / value if k in runs else None
                    if r is not None:
                        ratios[k].append(r)
                    cells.append(fmt(r, 3))
                lines.append("| " + " | ".join(cells) + " |")
            means = {k: statistics.fmean(v) if v else None for k, v in ratios.items()}
            n = len(ratios["sky-ra"])
            lines.append(f"| mean ({n} seeds) | | | | | | | {fmt(means['sky-cg'], 3)} | **{fmt(means['sky-ra'], 3)}** |")
            lines.append("")
            summary[(case, vehicle)] = {"mean": means["sky-ra"], "values": ratios["sky-ra"]}
    return lines, summary


def sweep_tables(out: Path) -> list[str]:
    lines = ["### The fixed sweep, seed 1: heave RMS [m/s²] against the held current", ""]
    keys = [(c, v) for c in MAIN_CASES for v in VEHICLES]
    rows = {(c, v): load(out / v / "seed1" / c) for c, v in keys}
    currents = sorted({current(k) for r in rows.values() for k in r if k.startswith("fixed:")})
    lines.append("| case, vehicle | " + " | ".join(f"{a:g} A" for a in currents) + " |")
    lines.append("|---|" + "---|" * len(currents))
    for (c, v), runs in rows.items():
        cells = [fmt(runs.get(f"fixed:{a:g}", {}).get("heave_rms")) for a in currents]
        lines.append(f"| {c}, {v} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def nf_tables(out: Path) -> list[str]:
    lines = []
    for vehicle in VEHICLES:
        cases = {t: load(out / vehicle / "seed1" / t) for t in NF_METRIC}
        if not any(cases.values()):
            continue
        lines += [f"### Natural-frequency tracks, {vehicle} vehicle, seed 1", "",
                  "| track | metric | sky-ra | best fixed (by that metric) | its value | sky-ra/best | no worse? |",
                  "|---|---|---|---|---|---|---|"]
        for track, metric in NF_METRIC.items():
            runs = cases[track]
            found = best_fixed(runs, metric)
            ours = runs.get("sky-ra", {}).get(metric)
            if found is None or ours is None:
                lines.append(f"| {track} | {metric} | {fmt(ours)} | – | – | – | not measured |")
                continue
            name, value, swept, _ = found
            r = ours / value
            lines.append(f"| {track} | {metric} | {fmt(ours)} | {name} (of {','.join(f'{a:g}' for a in swept)} A) "
                         f"| {fmt(value)} | {fmt(r, 3)} | {'yes' if r <= 1.0 else 'no'} |")
        lines.append("")
    return lines


def diag_tables(diag: Path, out: Path) -> list[str]:
    base = load(out / "nominal" / "seed1" / "iso-smooth@15")
    found = best_fixed(base, "heave_rms")
    if found is None:
        return []
    name, value, _, _ = found
    lines = ["| variant | sky-ra heave | best fixed (variant's plant) | sky-ra/best |", "|---|---|---|---|"]
    lines.append(f"| as shipped | {fmt(base['sky-ra']['heave_rms'])} | {name}: {fmt(value)} | "
                 f"{fmt(base['sky-ra']['heave_rms'] / value, 3)} |")
    for variant in ("fast-valve", "calibrated", "zeta-heave-0.5", "zeta-heave-2", "map-low-speed",
                    "fast-valve+map-low-speed", "linear-fast"):
        runs = load(diag / variant)
        ours = runs.get("sky-ra", {}).get("heave_rms")
        own = best_fixed(runs, "heave_rms")
        b_name, b_value = (own[0], own[1]) if own else (name + " (as shipped: same plant)", value)
        lines.append(f"| {variant} | {fmt(ours)} | {b_name}: {fmt(b_value)} | "
                     f"{fmt(None if ours is None else ours / b_value, 3)} |")
    lines.append("")
    return lines


OTHER_DIAG = (("rough10", "iso-rough@10", "heave_rms"), ("nf-heave", "nf-heave", "heave_rms"),
              ("nf-wheelhop", "nf-wheelhop", "dtl_rms_max_kN"))


def diag_other_tables(diag: Path, out: Path) -> list[str]:
    """The smooth-road levers on other cases, against the shipped runs' best fixed setting."""
    lines = ["| case | metric | variant | sky-ra | sky-ra as shipped | best fixed | variant/best | shipped/best |",
             "|---|---|---|---|---|---|---|---|"]
    for cid, case, metric in OTHER_DIAG:
        base = load(out / "nominal" / "seed1" / case)
        found = best_fixed(base, metric)
        if found is None or not (diag / cid).is_dir():
            continue
        shipped = base.get("sky-ra", {}).get(metric)
        for vdir in sorted(p for p in (diag / cid).iterdir() if p.is_dir()):
            ours = load(vdir).get("sky-ra", {}).get(metric)
            if ours is None:
                continue
            lines.append(f"| {case} | {metric} | {vdir.name} | {fmt(ours)} | {fmt(shipped)} | {found[0]}: {fmt(found[1])} "
                         f"| {fmt(ours / found[1], 3)} | {fmt(None if shipped is None else shipped / found[1], 3)} |")
    lines.append("")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--diag", type=Path, default=None)
    args = parser.parse_args()
    main_lines, summary = main_tables(args.out)
    lines = ["## Heave RMS [m/s²] against the best fixed setting (target: sky-ra/best ≤ 0.90)", ""]
    lines += ["| case | vehicle | sky-ra/best fixed per seed | mean | target ≤ 0.90 |", "|---|---|---|---|---|"]
    for (case, vehicle), s in summary.items():
        verdict = "–" if s["mean"] is None else ("met" if max(s["values"]) <= LIMIT else
                                                 f"missed by {max(s['values']) - LIMIT:+.3f} (worst seed)")
        lines.append(f"| {case} | {vehicle} | {', '.join(fmt(v, 3) for v in s['values'])} | "
                     f"{fmt(s['mean'], 3)} | {verdict} |")
    lines += ["", *main_lines, *sweep_tables(args.out), *nf_tables(args.out)]
    if args.diag is not None:
        lines += ["## Diagnosis: iso-smooth 15 km/h, seed 1, nominal", "", *diag_tables(args.diag, args.out),
                  "### The same levers elsewhere (seed 1, nominal)", "", *diag_other_tables(args.diag, args.out)]
    print("\n".join(lines))


if __name__ == "__main__":
    main()

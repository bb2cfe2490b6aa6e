"""Tables of docs/results/bound.md from the runs of `hil compare --bound` (docs/results/bound.sh).

    python docs/results/bound_tables.py [--vehicle V] OUT [OUT ...] > part of bound.md

Each OUT holds one `hil compare --out` directory per seed, OUT/seed<N>; the rows of every OUT
are listed one after the other, each with its scored window (seconds on the track differ when a
run was shortened with --duration). Reads only what the runs
wrote (metrics.json, the bound's bound.json); a case without its bound run is left out, a missing
controller run is a "–".
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from hil import compare

CONTROLLERS = ("sky-cg", "sky-ra", "comfort-ra")
FIXED = compare.fixed_controllers((0.0, 0.5, 1.0, 1.5, 2.0))


def fmt(v, digits=4) -> str:
    return "–" if v is None else f"{v:.{digits}g}"


def pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def seeds(out: Path) -> list[int]:
    return sorted(int(p.name[4:]) for p in out.glob("seed*") if p.name[4:].isdigit())


def load(out: Path, seed: int, vehicle: str) -> dict[str, dict[str, dict]]:
    runs = compare.load_matrix(out / f"seed{seed}", compare.BOUND_CASES,
                               compare.CONTROLLERS + FIXED + (compare.BOUND,), vehicle)
    compare.add_best_fixed(runs, FIXED)
    return runs


def bound_json(out: Path, seed: int, case: str, vehicle: str) -> dict | None:
    path = compare.run_dir(out / f"seed{seed}", case, compare.BOUND, vehicle) / "bound.json"
    return json.loads(path.read_text("utf-8")) if path.exists() else None


def scored(run: dict) -> str:
    w = run.get("window", {})
    return f"{w['start_s']:.1f}–{w['end_s']:.1f}" if "start_s" in w else "–"


def value(run, key, sub=None):
    return compare._value(run, key, sub)


def heave_table(out: Path, vehicle: str) -> list[str]:
    head = ["case", "seed", "scored window (s)", "bound", "best fixed", *CONTROLLERS, *(f"{k} gap closed" for k in CONTROLLERS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seed in seeds(out):
        results = load(out, seed, vehicle)
        for case in compare.BOUND_CASES:
            runs = results[case]
            if compare.BOUND not in runs or compare.BEST_FIXED not in runs:
                continue
            b, f = runs[compare.BOUND]["heave_rms"], runs[compare.BEST_FIXED]["heave_rms"]
            vals = [value(runs.get(k), "heave_rms") for k in CONTROLLERS]
            lines.append("| " + " | ".join(
                [case, str(seed), scored(runs[compare.BOUND]), f"**{fmt(b)}**", f"{fmt(f)} ({runs[compare.BEST_FIXED]['best_fixed_controller']})"]
                + [fmt(v) for v in vals] + [pct(compare.gap_closed(f, v, b)) for v in vals]) + " |")
    return lines


def other_table(out: Path, vehicle: str) -> list[str]:
    """The other targets of comfort-ra beside the bound's and the best fixed setting's values."""
    head = ["case", "seed", "run", "pitch", "roll", "seat Wk z", "seat Wk z gap closed", "rattlespace %",
            "end-stop hits", "lift-off s", "DTL max kN"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seed in seeds(out):
        results = load(out, seed, vehicle)
        for case in compare.BOUND_CASES:
            runs = results[case]
            if compare.BOUND not in runs or compare.BEST_FIXED not in runs:
                continue
            b, f = value(runs[compare.BOUND], "aw_seat", "z"), value(runs[compare.BEST_FIXED], "aw_seat", "z")
            for name in (compare.BOUND, compare.BEST_FIXED, "sky-ra", "comfort-ra"):
                r = runs.get(name)
                if r is None:
                    continue
                gap = "" if name in (compare.BOUND, compare.BEST_FIXED) else pct(
                    compare.gap_closed(f, value(r, "aw_seat", "z"), b))
                label = name if name != compare.BEST_FIXED else f"best fixed ({r['best_fixed_controller']})"
                lines.append("| " + " | ".join(
                    [case, str(seed), label, fmt(r.get("pitch_rms")), fmt(r.get("roll_rms")),
                     fmt(value(r, "aw_seat", "z")), gap, fmt(r.get("rattlespace_max_pct"), 3),
                     str(r.get("end_stop_hits_total", "–")), fmt(r.get("lift_off_s"), 3),
                     fmt(r.get("dtl_rms_max_kN"), 3)]) + " |")
    return lines


def targets_table(out: Path, vehicle: str, controller: str = "comfort-ra") -> list[str]:
    """The issue's targets of comfort-ra, evaluated (never tuned towards) on every row with a bound."""
    head = ["case", "seed", "heave gap closed ≥ 85 %", "pitch ≤ sky-ra", "roll ≤ sky-ra", "seat Wk z ≤ sky-ra",
            "rattlespace ≤ best fixed", "no end-stop hit where a fixed setting has none", "lift-off ≤ best fixed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def verdict(ok, text):
        return f"{'met' if ok else 'missed'} ({text})"

    for seed in seeds(out):
        results = load(out, seed, vehicle)
        for case in compare.BOUND_CASES:
            runs = results[case]
            ours, sky, best = runs.get(controller), runs.get("sky-ra"), runs.get(compare.BEST_FIXED)
            if compare.BOUND not in runs or not ours or not sky or not best:
                continue
            gap = compare.gap_closed(best["heave_rms"], ours["heave_rms"], runs[compare.BOUND]["heave_rms"])
            cells = [case, str(seed), "–" if gap is None else verdict(gap >= compare.GAP_TARGET, pct(gap))]
            for key, sub in (("pitch_rms", None), ("roll_rms", None), ("aw_seat", "z")):
                a, b = value(ours, key, sub), value(sky, key, sub)
                cells.append(verdict(a <= b, f"{fmt(a)} vs {fmt(b)}"))
            a, b = ours["rattlespace_max_pct"], best["rattlespace_max_pct"]
            cells.append(verdict(a <= b, f"{a:.1f} vs {b:.1f} %"))
            clean = [k for k in FIXED if k in runs and runs[k].get("end_stop_hits_total") == 0]
            hits = ours.get("end_stop_hits_total")
            cells.append(verdict(hits == 0 or not clean,
                                 f"{hits} hits; fixed without: {', '.join(clean) if clean else 'none'}"))
            a, b = ours["lift_off_s"], best["lift_off_s"]
            cells.append(verdict(a <= b, f"{a:.3f} vs {b:.3f} s"))
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def solver_table(out: Path, vehicle: str) -> list[str]:
    head = ["case", "seed", "simulated s", "solver wall s", "wall s / simulated s", "windows solved",
            "iterations", "model cost", "model error heave / pitch / roll"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seed in seeds(out):
        for case in compare.BOUND_CASES:
            b = bound_json(out, seed, case, vehicle)
            if b is None:
                continue
            s, e = b["solver"], b["model_error"]
            solved = [w for w in s["windows"] if w["status"] != "flat_road_at_rest"]
            ok = sum(w["status"] == "Solve_Succeeded" for w in solved)
            lines.append("| " + " | ".join(
                [case, str(seed), fmt(b["simulated_s"]), fmt(s["wall_s"]), fmt(s["wall_s"] / b["simulated_s"], 3),
                 f"{ok}/{len(solved)}", str(s["iterations"]), fmt(b["cost"]),
                 " / ".join(pct(e[f"{k}_rms_error_rel"]) for k in ("heave", "pitch", "roll"))]) + " |")
    return lines


def main(argv: list[str]) -> None:
    vehicle = compare.NOMINAL_VEHICLE
    if argv[:1] == ["--vehicle"]:
        vehicle, argv = argv[1], argv[2:]
    outs = [Path(a) for a in argv]
    for title, table in (("Heave RMS [m/s²] and the gap closed", heave_table),
                         ("The other metrics: bound, best fixed, sky-ra, comfort-ra", other_table),
                         ("comfort-ra against the issue's targets", targets_table),
                         ("The bound's solver", solver_table)):
        print(f"### {title} ({vehicle} vehicle)\n")
        rows = [table(out, vehicle) for out in outs]
        print("\n".join(rows[0] + [line for r in rows[1:] for line in r[2:]]))
        print()


if __name__ == "__main__":
    main(sys.argv[1:])

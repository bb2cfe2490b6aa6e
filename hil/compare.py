"""The reference's 12 cases for every controller, side by side with [T] tables 5-11, and the demo.

Every run is an independent ``hil.harness.run_closed_loop`` on the virtual lockstep bus, on the
executor layer (``firmware_py.executor`` through ``hil.sweep.run_grid``: a process pool, or a Dask
cluster; one run per worker at a time; the plant and controller of one run share a process).
Results are collected by (case, controller), so the output does not depend on completion order.

The "best fixed setting" is the plant's own semi-active damper held at a constant current
(``fixed:CURRENT_A``, no controller), swept over the drivers' range (``FIXED_SWEEP_A``): per case
the sweep's run with the lowest heave RMS is the ``best-fixed`` column, and a controller is worth
what it gains over that (the passive references are other dampers).

The comparison runs on the nominal vehicle (the vehicle the controller is calibrated for: like
with like). Its robustness column runs every controller again, unchanged, on the ``mismatch``
vehicle (plant_sim/data/mismatch.toml: payload +15 %, CG 0.2 m higher, damper force -10 %, tire
rate -10 %), into ``runs-mismatch/``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil import report
from hil.reference import TABLE_METRICS, load_reference, reference_value

CONTROLLERS = ("passive", "passive-ride", "passive-handling", "sky-cg", "sky-ra", "comfort-ra")
NOMINAL_VEHICLE = "nominal"
ROBUSTNESS_VEHICLE = "mismatch"
REFERENCE_CONTROLLERS = ("passive", "sky-cg", "sky-ra")   # what [T] tabulates
SEMI_ACTIVE = ("sky-cg", "sky-ra", "comfort-ra")
# 0 ... 2 A by 0.25 A: the plant damper's whole range (plant_sim/data/damper.toml).
FIXED_SWEEP_A = tuple(0.25 * k for k in range(9))
BEST_FIXED = "best-fixed"
# What "no worse" means on a natural-frequency track: the metric of the mode it excites.
NF_TRACK_METRIC = {"nf-heave": "heave_rms", "nf-pitch": "pitch_rms", "nf-roll": "roll_rms",
                   "nf-wheelhop": "dtl_rms_max_kN"}
# The targets against the best fixed setting, evaluated, never tuned towards.
BEST_FIXED_HEAVE_CASES = ("iso-rough@10", "iso-smooth@15")
BEST_FIXED_HEAVE_LIMIT = 0.90
# The clairvoyant semi-active optimum (hil.bound), the row ``--bound`` adds, and the share of the
# gap between the best fixed setting and it that comfort-ra has to close (issue target).
BOUND = "bound"
BOUND_CASES = ("iso-rough@10", "iso-smooth@15", "washboard-sym@10", "bump-sym@8")
GAP_TARGET = 0.85
# The metrics the gap is reported on: (key, sub-key or None, label).
GAP_METRICS = (("heave_rms", None, "heave"), ("aw_seat", "z", "seat Wk z"))


@dataclass(frozen=True)
class Case:
    key: str           # the reference's case name
    track: str         # plant_sim track name
    speed_kmh: float | None  # None: the track's own speed (natural-frequency tracks)


CASES = (
    Case("iso-smooth@10", "iso-smooth", 10.0),
    Case("iso-smooth@15", "iso-smooth", 15.0),
    Case("iso-rough@5", "iso-rough", 5.0),
    Case("iso-rough@10", "iso-rough", 10.0),
    Case("washboard-asym@10", "washboard-asym", 10.0),
    Case("washboard-sym@10", "washboard-sym", 10.0),
    Case("nf-heave", "nf-heave", None),
    Case("nf-pitch", "nf-pitch", None),
    Case("nf-roll", "nf-roll", None),
    Case("nf-wheelhop", "nf-wheelhop", None),
    Case("bump-sym@8", "bump-sym", 8.0),
    Case("bump-asym@8", "bump-asym", 8.0),
)
CASE_BY_KEY = {c.key: c for c in CASES}
DEMO_CASES = ("iso-rough@10", "washboard-asym@10")
# --quick (a smoke test): seconds on the track after the run-up; too short for the full window,
# so each run scores the second half of its time on the track (its metrics.json says so).
QUICK_DURATION_S = 6.0
DEMO_DURATION_S = None  # the tracks' full length: the same runs as those cases of compare
# The demo's best-fixed baseline: the damper's range in 0.5 A steps (the full compare sweeps 0.25 A).
DEMO_FIXED_SWEEP_A = (0.0, 0.5, 1.0, 1.5, 2.0)


# --------------------------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------------------------
def _run_one(job: tuple) -> tuple[str, str, dict]:
    from hil.harness import run_closed_loop  # noqa: PLC0415  (imported in the worker)
    config, case_key, controller, duration_s, seed, out_dir, vehicle = job
    case = CASE_BY_KEY[case_key]
    if controller == BOUND:
        from hil.bound import run_bound  # noqa: PLC0415  (casadi, the sim extra)
        import sys  # noqa: PLC0415
        run_bound(config, case.track, case.speed_kmh, seed, Path(out_dir), duration_s=duration_s,
                  vehicle=vehicle,
                  progress=lambda w: print(f"bound {case_key} ({vehicle}): window at {w['start_s']:g} s: "
                                           f"{w['status']}, {w['iterations']} iterations", file=sys.stderr, flush=True))
        return case_key, controller, json.loads((Path(out_dir) / "metrics.json").read_text("utf-8"))
    metrics = run_closed_loop(config, controller, case.track, case.speed_kmh, duration_s, seed,
                              out_dir=Path(out_dir), vehicle=vehicle)
    return case_key, controller, metrics


def run_dir(out_dir: Path, case_key: str, controller: str, vehicle: str = NOMINAL_VEHICLE) -> Path:
    runs = "runs" if vehicle == NOMINAL_VEHICLE else f"runs-{Path(vehicle).stem}"
    return out_dir / runs / case_key.replace("@", "_at_") / controller


def load_matrix(out_dir: Path, cases, controllers, vehicle: str = NOMINAL_VEHICLE) -> dict[str, dict[str, dict]]:
    """The metrics of runs already on disk (to rebuild tables and charts without re-running)."""
    results: dict[str, dict[str, dict]] = {c: {} for c in cases}
    for c in cases:
        for k in controllers:
            path = run_dir(out_dir, c, k, vehicle) / "metrics.json"
            if path.exists():
                results[c][k] = json.loads(path.read_text("utf-8"))
    return results


def run_matrix(config, cases, controllers, out_dir: Path, *, duration_s: float | None, seed: int,
               jobs: int | None, desc: str, vehicle: str = NOMINAL_VEHICLE,
               scheduler: str | None = None) -> dict[str, dict[str, dict]]:
    """Run every (case, controller) on ``vehicle`` into ``out_dir/runs[-vehicle]/<case>/<controller>``;
    returns results[case][controller] = metrics. A fixed grid on the sweep's executor layer
    (``hil.sweep.run_grid``): a process pool of ``jobs`` workers, or a Dask ``scheduler``."""
    from hil.sweep import run_grid  # noqa: PLC0415

    jobs_list = [(config, c, k, duration_s, seed, str(run_dir(out_dir, c, k, vehicle)), vehicle)
                 for c in cases for k in controllers]
    results: dict[str, dict[str, dict]] = {c: {} for c in cases}
    for case_key, controller, metrics in run_grid(_run_one, jobs_list, workers=jobs,
                                                  scheduler=scheduler, desc=desc):
        results[case_key][controller] = metrics
    return results


# --------------------------------------------------------------------------------------------
# targets (the acceptance criteria; evaluated, never tuned towards)
# --------------------------------------------------------------------------------------------
def _ratio(a, b):
    return None if a is None or b in (None, 0) else a / b


def evaluate_targets(results: dict[str, dict[str, dict]]) -> list[dict]:
    rough = results.get("iso-rough@10", {})
    wash = results.get("washboard-asym@10", {})

    def get(run, key, sub=None):
        if not run:
            return None
        v = run.get(key)
        return v.get(sub) if (sub and isinstance(v, dict)) else v

    targets = []

    def add(name, description, value, limit, passed):
        targets.append({"name": name, "description": description,
                        "value": None if value is None else float(f"{value:.6g}"),
                        "limit": limit, "pass": None if passed is None else bool(passed)})

    r = _ratio(get(rough.get("sky-ra"), "heave_rms"), get(rough.get("passive"), "heave_rms"))
    add("heave_ratio_iso_rough_10", "sky-ra / passive heave RMS, iso-rough 10 km/h", r, "<= 0.5",
        None if r is None else r <= 0.5)
    r = _ratio(get(wash.get("sky-ra"), "heave_rms"), get(wash.get("passive"), "heave_rms"))
    add("heave_ratio_washboard_asym_10", "sky-ra / passive heave RMS, washboard-asym 10 km/h", r, "<= 0.3",
        None if r is None else r <= 0.3)
    r = _ratio(get(rough.get("sky-ra"), "aw_seat", "z"), get(rough.get("passive"), "aw_seat", "z"))
    add("seat_z_weighted_ratio_iso_rough_10", "sky-ra / passive ISO 2631 Wk seat z, iso-rough 10 km/h", r,
        "<= 0.5", None if r is None else r <= 0.5)
    lo = get(rough.get("sky-ra"), "lift_off")
    add("no_lift_off_sky_ra_iso_rough_10", "no wheel lift-off with sky-ra, iso-rough 10 km/h",
        get(rough.get("sky-ra"), "lift_off_s"), "lift_off_s == 0", None if lo is None else not lo)
    ra, cg = get(rough.get("sky-ra"), "roll_rms"), get(rough.get("sky-cg"), "roll_rms")
    add("roll_sky_ra_le_sky_cg_iso_rough_10", "sky-ra roll RMS / sky-cg roll RMS, iso-rough 10 km/h",
        _ratio(ra, cg), "<= 1.0", None if ra is None or cg is None else ra <= cg)
    ride, handling = get(rough.get("passive-ride"), "heave_rms"), get(rough.get("passive-handling"), "heave_rms")
    best = None if ride is None or handling is None else min(ride, handling)
    r = _ratio(get(rough.get("sky-ra"), "heave_rms"), best)
    add("heave_vs_best_passive_iso_rough_10",
        "sky-ra heave RMS / best of passive-ride, passive-handling, iso-rough 10 km/h", r, "<= 0.95",
        None if r is None else r <= 0.95)
    return targets


def fixed_controllers(currents) -> tuple[str, ...]:
    from hil.harness import fixed_controller  # noqa: PLC0415
    return tuple(fixed_controller(i) for i in currents)


def best_fixed(runs: dict[str, dict], metric: str = "heave_rms", fixed=None) -> tuple[str, dict] | None:
    """(spec, metrics) of the fixed setting with the lowest ``metric`` among ``runs`` (of one
    case); None without fixed runs. Ties go to the lower current (the sweep's order)."""
    from hil.harness import FIXED_PREFIX, fixed_current_of  # noqa: PLC0415
    names = [k for k in runs if k.startswith(FIXED_PREFIX)] if fixed is None else [k for k in fixed if k in runs]
    names = [k for k in names if runs[k].get(metric) is not None]
    if not names:
        return None
    names.sort(key=lambda k: (runs[k][metric], fixed_current_of(k)))
    return names[0], runs[names[0]]


def add_best_fixed(results: dict[str, dict[str, dict]], fixed) -> None:
    """results[case]["best-fixed"]: the metrics of the case's best fixed setting by heave RMS,
    with ``best_fixed_controller`` naming it."""
    for runs in results.values():
        found = best_fixed(runs, "heave_rms", fixed)
        if found is not None:
            runs[BEST_FIXED] = {**found[1], "best_fixed_controller": found[0]}


def best_fixed_targets(results: dict[str, dict[str, dict]], controller: str = "sky-ra") -> list[dict]:
    """sky-ra against the best fixed setting: heave RMS <= 0.90 of it on iso-rough 10 and
    iso-smooth 15 km/h; on the natural-frequency tracks no worse in the excited mode's metric
    than the fixed setting best in that metric."""
    out = []
    for case in BEST_FIXED_HEAVE_CASES:
        runs = results.get(case, {})
        found = best_fixed(runs, "heave_rms")
        ours = runs.get(controller, {}).get("heave_rms")
        r = None if found is None else _ratio(ours, found[1]["heave_rms"])
        out.append({"name": f"heave_vs_best_fixed_{case.replace('@', '_').replace('-', '_')}",
                    "description": f"{controller} heave RMS / best fixed setting's ({found[0] if found else '–'}), {case}",
                    "value": None if r is None else float(f"{r:.6g}"), "limit": f"<= {BEST_FIXED_HEAVE_LIMIT}",
                    "pass": None if r is None else bool(r <= BEST_FIXED_HEAVE_LIMIT)})
    for case, metric in NF_TRACK_METRIC.items():
        runs = results.get(case, {})
        found = best_fixed(runs, metric)
        ours = runs.get(controller, {}).get(metric)
        r = None if found is None else _ratio(ours, found[1][metric])
        out.append({"name": f"{metric}_vs_best_fixed_{case.replace('-', '_')}",
                    "description": f"{controller} {metric} / best fixed setting's ({found[0] if found else '–'}), {case}",
                    "value": None if r is None else float(f"{r:.6g}"), "limit": "<= 1.0",
                    "pass": None if r is None else bool(r <= 1.0)})
    return out


def gap_closed(best_fixed_value, controller_value, bound_value):
    """The share of the gap between the best fixed setting and the bound that a controller closes:
    (best fixed - controller) / (best fixed - bound); 1 at the bound, 0 at the best fixed
    setting, negative when worse than it. None when a value is missing or the bound is not below
    the best fixed setting (no gap to close)."""
    if best_fixed_value is None or controller_value is None or bound_value is None:
        return None
    gap = best_fixed_value - bound_value
    if not gap > 0:
        return None
    return (best_fixed_value - controller_value) / gap


def _value(run: dict | None, key: str, sub: str | None):
    if not run:
        return None
    v = run.get(key)
    return v.get(sub) if sub is not None and isinstance(v, dict) else v


def gap_markdown(results: dict[str, dict[str, dict]], controllers=SEMI_ACTIVE, vehicle: str = NOMINAL_VEHICLE) -> str:
    """Per case with a bound and a best fixed setting: the bound's, the best fixed setting's and
    every controller's value, and the gap each controller closes, on each of GAP_METRICS."""
    lines = [f"### Against the bound: the gap closed ({vehicle} vehicle)", "",
             "gap closed = (best fixed − controller) / (best fixed − bound); 100 % is the bound "
             "(clairvoyant semi-active optimum, replayed in the plant), 0 % the best fixed setting.", ""]
    for key, sub, label in GAP_METRICS:
        head = ["case", "bound", "best fixed"] + [f"{k}" for k in controllers] + [f"{k} gap closed" for k in controllers]
        lines += [f"{label}:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for case, runs in results.items():
            bound_v, best_v = _value(runs.get(BOUND), key, sub), _value(runs.get(BEST_FIXED), key, sub)
            if bound_v is None or best_v is None:
                continue
            values = [_value(runs.get(k), key, sub) for k in controllers]
            gaps = [gap_closed(best_v, v, bound_v) for v in values]
            cells = [case, _fmt(bound_v), f"{_fmt(best_v)} ({runs[BEST_FIXED].get('best_fixed_controller', '')})"]
            cells += [_fmt(v) for v in values] + ["–" if g is None else f"{100 * g:.0f} %" for g in gaps]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def gap_targets(results: dict[str, dict[str, dict]], controller: str = "comfort-ra") -> list[dict]:
    """The issue's target against the bound: ``controller`` closes >= GAP_TARGET of the heave gap
    on every case that has a bound."""
    out = []
    for case, runs in results.items():
        if BOUND not in runs:
            continue
        g = gap_closed(_value(runs.get(BEST_FIXED), "heave_rms", None),
                       _value(runs.get(controller), "heave_rms", None), runs[BOUND].get("heave_rms"))
        out.append({"name": f"heave_gap_closed_{case.replace('@', '_').replace('-', '_')}",
                    "description": f"{controller}: share of the heave gap between the best fixed setting and the bound, {case}",
                    "value": None if g is None else float(f"{g:.6g}"), "limit": f">= {GAP_TARGET}",
                    "pass": None if g is None else bool(g >= GAP_TARGET)})
    return out


def best_fixed_markdown(results: dict[str, dict[str, dict]], controllers=SEMI_ACTIVE) -> str:
    """Per case: the best fixed setting (by heave RMS), its heave RMS and each semi-active
    controller's heave RMS as a ratio to it."""
    head = ["case", "best fixed", "heave RMS"] + [f"{k}/best fixed" for k in controllers]
    lines = ["### Heave RMS against the best fixed setting", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for case, runs in results.items():
        found = best_fixed(runs, "heave_rms")
        if found is None:
            continue
        name, best = found
        cells = [case, name, _fmt(best["heave_rms"])]
        cells += [_fmt(_ratio(runs.get(k, {}).get("heave_rms"), best["heave_rms"]), 3) for k in controllers]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------
def _fmt(v, digits=4) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.{digits}g}"


def _metric(run: dict | None, table: str, axis: str | None = None):
    if run is None:
        return None
    v = run.get(TABLE_METRICS[table])
    if axis is not None:
        return None if v is None else v.get(axis)
    return v


def _ref(table, case, controller, axis=None):
    v = reference_value(table, case, controller)
    if axis is not None:
        return None if v is None else v.get(axis)
    return v


def comparison_tables(results: dict[str, dict[str, dict]], controllers=CONTROLLERS) -> tuple[str, dict]:
    """Markdown in the layout of [T] tables 5-11 (rows: cases; columns: controllers), each of
    our cells followed by the reference's value in brackets, then the ratios to passive."""
    ref = load_reference()
    lines: list[str] = []
    data: dict = {}
    for table, title in ref["table_titles"].items():
        axes = ("x", "y", "z") if TABLE_METRICS[table] in ("aw_cg", "aw_seat") else (None,)
        for axis in axes:
            label = title + (f" — {axis}" if axis else "")
            lines += [f"### {label}", ""]
            head = ["case"] + [f"{k}" for k in controllers] + [f"{k}/passive" for k in SEMI_ACTIVE]
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
            key = table + (f".{axis}" if axis else "")
            data[key] = {}
            for case in results:
                runs = results[case]
                row = [case]
                data[key][case] = {}
                for k in controllers:
                    ours = _metric(runs.get(k), table, axis)
                    theirs = _ref(table, case, k, axis) if k in REFERENCE_CONTROLLERS else None
                    data[key][case][k] = {"ours": ours, "reference": theirs}
                    row.append(_fmt(ours) + (f" ({_fmt(theirs)})" if k in REFERENCE_CONTROLLERS else ""))
                for k in SEMI_ACTIVE:
                    ours = _ratio(_metric(runs.get(k), table, axis), _metric(runs.get("passive"), table, axis))
                    theirs = _ratio(_ref(table, case, k, axis), _ref(table, case, "passive", axis))
                    data[key][case][f"{k}/passive"] = {"ours": ours, "reference": theirs}
                    row.append(f"{_fmt(ours, 3)} ({_fmt(theirs, 3)})")
                lines.append("| " + " | ".join(row) + " |")
            lines.append("")
    lines += ["### Wheel lift-off", "",
              "| case | " + " | ".join(controllers) + " | [T] passive |", "|" + "---|" * (len(controllers) + 2)]
    lifted = set(ref["wheel_lift_off_passive"])
    for case, runs in results.items():
        cells = [_fmt(runs[k]["lift_off"]) + (f" ({runs[k]['lift_off_s']:.2f} s)" if runs[k]["lift_off"] else "")
                 if k in runs else "–" for k in controllers]
        lines.append(f"| {case} | " + " | ".join(cells) + f" | {'yes' if case in lifted else 'no'} |")
    lines.append("")
    return "\n".join(lines), data


def robustness_table(nominal: dict[str, dict[str, dict]], mismatched: dict[str, dict[str, dict]],
                     controllers=CONTROLLERS) -> tuple[str, dict]:
    """Heave RMS of every controller on the nominal and on the mismatched vehicle, per case: each
    cell "nominal -> mismatch (mismatch / nominal)", then sky-ra over the baseline (best fixed
    setting, else passive) of each vehicle."""
    # each vehicle's own best fixed setting when the sweep ran, else its passive damper
    baseline = BEST_FIXED if BEST_FIXED in controllers else "passive"
    lines = [f"### Robustness: heave RMS [m/s²], nominal -> {ROBUSTNESS_VEHICLE} vehicle (ratio)", "",
             "| case | " + " | ".join(controllers)
             + f" | sky-ra/{baseline} nominal | sky-ra/{baseline} {ROBUSTNESS_VEHICLE} |",
             "|" + "---|" * (len(controllers) + 3)]
    data: dict = {}
    for case in nominal:
        row, data[case] = [case], {}
        for k in controllers:
            a = (nominal[case].get(k) or {}).get("heave_rms")
            b = ((mismatched.get(case) or {}).get(k) or {}).get("heave_rms")
            data[case][k] = {"nominal": a, ROBUSTNESS_VEHICLE: b, "ratio": _ratio(b, a)}
            row.append(f"{_fmt(a)} -> {_fmt(b)} ({_fmt(_ratio(b, a), 3)})")
        for vehicle, runs in (("nominal", nominal[case]), (ROBUSTNESS_VEHICLE, mismatched.get(case) or {})):
            r = _ratio((runs.get("sky-ra") or {}).get("heave_rms"), (runs.get(baseline) or {}).get("heave_rms"))
            data[case][f"sky-ra/{baseline} {vehicle}"] = r
            row.append(_fmt(r, 3))
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    return "\n".join(lines), data


def targets_markdown(targets: list[dict]) -> str:
    lines = ["| target | value | limit | result |", "|---|---|---|---|"]
    for t in targets:
        verdict = "n/a" if t["pass"] is None else ("PASS" if t["pass"] else "FAIL")
        lines.append(f"| {t['description']} | {_fmt(t['value'], 4)} | {t['limit']} | {verdict} |")
    return "\n".join(lines)


def bar_charts(results: dict[str, dict[str, dict]], out_dir: Path, controllers=CONTROLLERS) -> list[str]:
    cases = list(results)
    written = []
    charts = [("heave_rms", None, "5_heave_rms_m_s2", "heave RMS [m/s²]"),
              ("pitch_rms", None, "6_pitch_rms_rad_s2", "pitch RMS [rad/s²]"),
              ("roll_rms", None, "7_roll_rms_rad_s2", "roll RMS [rad/s²]"),
              ("aw_seat", "z", "9_iso2631_weighted_rms_seat_m_s2", "seat a_wz (Wk) [m/s²]"),
              ("dtl_rms_max_kN", None, "10_worst_tire_load_rms_kN", "worst dynamic tire load RMS [kN]"),
              ("rattlespace_max_pct", None, "11_worst_rattlespace_pct", "worst rattlespace [%]")]
    for key, axis, table, ylabel in charts:
        series = {}
        for k in controllers:
            vals = []
            for c in cases:
                run = results[c].get(k)
                v = None if run is None else run.get(key)
                vals.append(v.get(axis) if (axis and isinstance(v, dict)) else v)
            series[k] = vals
        reference = {k: [_ref(table, c, k, axis) for c in cases] for k in REFERENCE_CONTROLLERS}
        name = f"bars_{key}{'_' + axis if axis else ''}.png"
        report.bar_chart(f"{ylabel}: ours (bars) and [T] (black ticks)", cases, series, ylabel,
                         out_dir / name, reference)
        written.append(name)
    return written


def damper_curves(config, out_dir: Path) -> str:
    """The passive dampers' force-velocity curves over the semi-active range ([T] figure 40),
    from the plant's own damper models (so the plot is what the plant simulates): the band is
    the plant's semi-active damper's steady force at its lowest and highest current."""
    from plant_sim import vehicle  # noqa: PLC0415
    from plant_sim.tracks import make_track  # noqa: PLC0415
    v_ext = np.linspace(-1.0, 1.0, 401)   # damper extension velocity (rebound +)
    plant = vehicle.VehiclePlant(NOMINAL_VEHICLE, make_track("bump-sym", 0), damper="passive", record_hz=0)
    semi = plant.plant_damper
    # Tension in the damper (rebound +): the plant's force resists compression, so -F(-v).
    soft = np.array([-semi.steady_force(-x, semi.current_min_A) for x in v_ext])
    firm = np.array([-semi.steady_force(-x, semi.current_max_A) for x in v_ext])
    mr0 = plant.vehicle.damper.motion_ratio
    # The passive damper's force() takes compression speed and returns the force resisting it.
    curves = {"passive": np.array([-plant.passive_damper.force(-x) for x in v_ext])}
    for name, zeta in (("passive-ride", vehicle.ZETA_PASSIVE_RIDE), ("passive-handling", vehicle.ZETA_PASSIVE_HANDLING)):
        c_damper = zeta * plant.critical_damping_wheel / (mr0 * mr0)
        curves[name] = c_damper * v_ext
    report.damper_curve_plot(v_ext, curves, out_dir / "damper_force_velocity.png", (soft, firm))
    return "damper_force_velocity.png"


# --------------------------------------------------------------------------------------------
# verbs
# --------------------------------------------------------------------------------------------
def _write_outputs(results, out_dir: Path, *, config, controllers, meta: dict, mismatched=None) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    targets = evaluate_targets(results)
    has_fixed = any(BEST_FIXED in runs for runs in results.values())
    if has_fixed:
        targets += best_fixed_targets(results)
        targets += best_fixed_targets(results, "comfort-ra")
    has_bound = has_fixed and any(BOUND in runs for runs in results.values())
    if has_bound:
        targets += gap_targets(results)
    md, table_data = comparison_tables(results, controllers)
    if has_fixed:
        md += "\n" + best_fixed_markdown(results)
    if has_bound:
        md += "\n" + gap_markdown(results)
        if mismatched is not None and any(BOUND in runs for runs in mismatched.values()):
            md += "\n" + gap_markdown(mismatched, vehicle=ROBUSTNESS_VEHICLE)
    robustness = None
    if mismatched is not None:
        robust_md, robustness = robustness_table(results, mismatched, controllers)
        md = robust_md + "\n" + md
    charts = bar_charts(results, out_dir, controllers)
    charts.append(damper_curves(config, out_dir))
    ref = load_reference()
    meta = {**meta, "provenance": provenance(config)}
    header = [f"# {meta['title']}", "",
              f"Ours (this project's plant and controllers, seed {meta['seed']}, "
              f"{meta['duration_note']}) with the reference's value in brackets: {ref['source']}.",
              "Reference notes: " + " ".join(ref["notes"]), "",
              f"Vehicle: {NOMINAL_VEHICLE} (as calibrated)"
              + (f"; robustness column: every controller again on the {ROBUSTNESS_VEHICLE} vehicle." if mismatched is not None else "."),
              "Each run starts at rest before the track; the metrics window opens when both axles are past "
              "the track's ramp and the vehicle has settled (each run's metrics.json, `window`).", "",
              "## Targets", "", targets_markdown(targets), ""]
    text = "\n".join(header) + "\n## Tables\n\n" + md
    result = {**meta, "targets": targets, "tables": table_data, "charts": charts,
              "runs": {case: {k: results[case][k] for k in (*controllers, *meta.get("fixed_sweep", ()), BOUND)
                              if k in results[case]} for case in results},
              "complete": all(k in results[c] for c in results for k in controllers)}
    if mismatched is not None:
        result["robustness"] = {"vehicle": ROBUSTNESS_VEHICLE, "heave_rms": robustness}
        result["complete"] = result["complete"] and all(k in mismatched.get(c, {}) for c in results for k in controllers)
    (out_dir / f"{meta['name']}.json").write_text(json.dumps(result, indent=1), "utf-8")
    (out_dir / f"{meta['name']}.md").write_text(text, "utf-8")
    result["markdown"] = text
    return result


def provenance(config) -> dict:
    """What produced these numbers: the configuration's digest and the digest of the plant,
    controller and harness sources (the comparison is only meaningful for a fixed code state)."""
    import hashlib  # noqa: PLC0415
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for package in ("firmware_py", "plant_sim", "hil"):
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
    return {"config_sha256": config.sha256, "sources_sha256": digest.hexdigest()}


def run_comparison(config, out_dir: Path, *, quick: bool = False, jobs: int | None = None, seed: int = 1,
                   fixed_currents=FIXED_SWEEP_A, robustness: bool = True, cases=None,
                   scheduler: str | None = None, bound: bool = False, duration_s: float | None = None) -> dict:
    """Every case for every controller and every fixed setting of ``fixed_currents`` (empty: no
    sweep, no best-fixed column), on the nominal vehicle and (``robustness``) on the mismatched
    one; with ``bound``, also the clairvoyant bound of every case (``hil.bound``, the costly
    part: minutes per case) and the gap each controller closes. ``duration_s``: seconds on the
    track for every run (default: each track's full length; ``quick``: QUICK_DURATION_S)."""
    duration = QUICK_DURATION_S if quick else duration_s
    keys = [c.key for c in CASES] if cases is None else list(cases)
    fixed = fixed_controllers(fixed_currents)
    runs = CONTROLLERS + fixed + ((BOUND,) if bound else ())
    results = run_matrix(config, keys, runs, out_dir, duration_s=duration,
                         seed=seed, jobs=jobs, desc="compare", scheduler=scheduler)
    mismatched = None
    if robustness:
        mismatched = run_matrix(config, keys, runs, out_dir, duration_s=duration, seed=seed,
                                jobs=jobs, desc=f"compare ({ROBUSTNESS_VEHICLE})", vehicle=ROBUSTNESS_VEHICLE,
                                scheduler=scheduler)
    columns = CONTROLLERS
    if fixed:
        add_best_fixed(results, fixed)
        if mismatched is not None:
            add_best_fixed(mismatched, fixed)
        columns = CONTROLLERS + (BEST_FIXED,)
    meta = {"name": "compare", "title": "Comparison with [T] tables 5-11", "seed": seed, "quick": quick,
            "duration_note": (f"{QUICK_DURATION_S} s on the track (--quick)" if quick
                              else f"{duration_s:g} s on the track (--duration)" if duration_s is not None
                              else "each track's full duration"),
            "fixed_sweep": list(fixed)}
    return _write_outputs(results, out_dir, config=config, controllers=columns, meta=meta,
                          mismatched=mismatched)


def demo_table(results: dict[str, dict[str, dict]]) -> str:
    """Per case, every controller (and the best fixed setting, when the sweep ran), with heave
    against the passive damper and against the best fixed setting."""
    cols = [("heave_rms", None, "heave"), ("roll_rms", None, "roll"), ("pitch_rms", None, "pitch"),
            ("aw_seat", "z", "seat a_wz"), ("dtl_rms_max_kN", None, "DTL max kN"),
            ("lift_off", None, "lift-off"), ("rattlespace_max_pct", None, "rattle %")]
    lines = []
    for case, runs in results.items():
        lines.append(f"{case}")
        lines.append(f"  {'controller':<17}" + "".join(f"{name:>11}" for _, _, name in cols)
                     + f"{'heave/pass':>11}{'heave/fixed':>12}")
        base = runs.get("passive", {}).get("heave_rms")
        fixed = runs.get(BEST_FIXED, {}).get("heave_rms")
        for k in (*CONTROLLERS, BEST_FIXED):
            if k not in runs:
                continue
            cells = []
            for key, axis, _ in cols:
                v = runs[k][key]
                v = v[axis] if axis else v
                cells.append(f"{_fmt(v):>11}")
            cells.append(f"{_fmt(_ratio(runs[k]['heave_rms'], base), 3):>11}")
            cells.append(f"{_fmt(_ratio(runs[k]['heave_rms'], fixed), 3):>12}")
            name = f"{k} ({runs[k]['best_fixed_controller']})" if k == BEST_FIXED else k
            lines.append(f"  {name:<17}" + "".join(cells))
        lines.append("")
    return "\n".join(lines)


def run_demo(config, out_dir: Path, *, jobs: int | None = None, seed: int = 1) -> dict:
    fixed = fixed_controllers(DEMO_FIXED_SWEEP_A)
    results = run_matrix(config, list(DEMO_CASES), CONTROLLERS + fixed, out_dir, duration_s=DEMO_DURATION_S,
                         seed=seed, jobs=jobs, desc="demo")
    add_best_fixed(results, fixed)
    return demo_outputs(config, results, out_dir, seed, fixed_sweep=fixed)


def demo_outputs(config, results, out_dir: Path, seed: int, fixed_sweep=()) -> dict:
    meta = {"name": "demo", "title": "Demo: passive vs skyhook (CG, RA) vs comfort-ra vs the best fixed setting",
            "seed": seed, "duration_note": "each track's full duration", "fixed_sweep": list(fixed_sweep)}
    columns = CONTROLLERS + ((BEST_FIXED,) if fixed_sweep else ())
    result = _write_outputs(results, out_dir, config=config, controllers=columns, meta=meta)
    # the targets of cases the demo does not run cannot be evaluated here: `compare` has them all
    table = demo_table(results) + "\n" + targets_markdown([t for t in result["targets"] if t["value"] is not None])
    (out_dir / "demo.txt").write_text(table + "\n", "utf-8")
    result["table"] = table
    return result

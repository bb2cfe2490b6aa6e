"""``python -m hil sweep --grid GRID.toml --out DIR``: a parameter grid of closed-loop runs on the
executor layer (``firmware_py.executor``: a process pool, a Dask LocalCluster or a Dask
scheduler), into one table and the plots a tuning engineer looks at.

The grid (TOML)::

    controllers = ["sky-ra", "comfort-ra", "fixed:1.0"]   # controller / mode, or a fixed setting
    tracks = ["iso-rough", "washboard-asym"]              # plant_sim track names
    speeds_kmh = [10.0, 15.0]                             # optional: default the track's speed
    seeds = [1, 2]                                        # optional: default [1]
    duration_s = 8.0                                      # optional: default the track's length
    vehicle = "nominal"                                   # optional: a plant_sim vehicle
    [parameters]                                          # optional: configuration keys
    "controller.zeta_heave" = [0.5, 1.0, 1.5]
    "controller.groundhook_zeta" = [0.0, 0.1]

Every combination of the parameters (the configuration merged over ``--config`` or the defaults)
runs every controller on every track, speed and seed: one task each (``run_point``, a pure
top-level function), results in grid order, so the table is the same bytes whatever the executor
and the worker count (it has no wall-clock column).

Outputs: ``sweep.csv`` (``sweep.parquet`` too when pyarrow is installed), ``sweep.md``, and with
matplotlib ``metric_vs_<parameter>.png`` (each metric against each parameter, one line per
controller and case, mean over seeds) and ``pareto_<case>.png`` (comfort, the seat's ISO 2631 Wk
weighted vertical r.m.s., against road holding, the largest dynamic tire load r.m.s., with the
Pareto front of the grid's settings). A run that fails is a row with its ``error`` (and a line
on stderr); the others finish. Exit status: 0 ok, 2 usage (grid, configuration, missing extra),
3 a run failed or an output could not be written.
"""
from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import os
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from firmware_py.executor import add_scheduler_arguments

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_FAILED = 3

GRID_KEYS = {"controllers", "tracks", "speeds_kmh", "seeds", "duration_s", "vehicle", "parameters"}
# (column, what it is): the table's metrics, all from hil.metrics, none a wall-clock value
METRICS = (
    ("heave_rms", "body heave acceleration r.m.s. at the CG [m/s^2]"),
    ("pitch_rms", "pitch acceleration r.m.s. [rad/s^2]"),
    ("roll_rms", "roll acceleration r.m.s. [rad/s^2]"),
    ("seat_wk_rms", "seat vertical acceleration, ISO 2631 Wk weighted, r.m.s. [m/s^2]"),
    ("seat_aw_total", "seat vibration total value, ISO 2631 [m/s^2]"),
    ("dtl_rms_max_kN", "largest dynamic tire load r.m.s. of the four tires [kN]"),
    ("rattlespace_max_pct", "largest use of the free stroke [%]"),
    ("end_stop_hits_total", "end-stop hits, all corners"),
    ("lift_off_s", "time with a tire off the ground [s]"),
)
COMFORT = "seat_wk_rms"
ROAD_HOLDING = "dtl_rms_max_kN"
PLOTTED = ("heave_rms", COMFORT, ROAD_HOLDING)


class SweepUsageError(ValueError):
    """A bad grid the user can fix; its text is the one line to print."""


@dataclass(frozen=True)
class Grid:
    controllers: tuple[str, ...]
    tracks: tuple[str, ...]
    speeds_kmh: tuple[float | None, ...] = (None,)
    seeds: tuple[int, ...] = (1,)
    duration_s: float | None = None
    vehicle: str = "nominal"
    parameters: dict[str, tuple] = field(default_factory=dict)

    def settings(self) -> list[dict]:
        """Every combination of the parameter values, in the grid's order."""
        keys = list(self.parameters)
        return [dict(zip(keys, values))
                for values in itertools.product(*(self.parameters[k] for k in keys))]


@dataclass(frozen=True)
class Point:
    """One run of the grid: the work item of ``run_point``."""
    index: int
    setting: tuple[tuple[str, object], ...]
    controller: str
    track: str
    speed_kmh: float | None
    seed: int
    duration_s: float | None
    vehicle: str
    config: object        # firmware_py.config.Config with the setting applied
    out_dir: str


def _list(raw: dict, key: str, kind, default=None) -> tuple:
    value = raw.get(key, default)
    if value is None:
        raise SweepUsageError(f"grid: '{key}' is missing: give a list, e.g. {key} = [...]")
    if not isinstance(value, list) or not value:
        raise SweepUsageError(f"grid: '{key}' must be a non-empty list")
    try:
        return tuple(kind(v) for v in value)
    except (TypeError, ValueError):
        raise SweepUsageError(f"grid: '{key}' = {value!r}: give {kind.__name__} values") from None


def parse_grid(text: str, source: str = "grid") -> Grid:
    from hil.harness import check_controller  # noqa: PLC0415
    from plant_sim.tracks import TRACKS  # noqa: PLC0415

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepUsageError(f"{source}: not TOML: {exc}") from None
    unknown = sorted(set(raw) - GRID_KEYS)
    if unknown:
        raise SweepUsageError(f"{source}: unknown key(s) {', '.join(unknown)} (known: "
                              f"{', '.join(sorted(GRID_KEYS))})")
    controllers = _list(raw, "controllers", str)
    for c in controllers:
        try:
            check_controller(c)
        except ValueError as exc:
            raise SweepUsageError(f"{source}: {exc}") from None
    tracks = _list(raw, "tracks", str)
    for t in tracks:
        if t not in TRACKS:
            raise SweepUsageError(f"{source}: unknown track {t!r} (python -m plant_sim tracks "
                                  "lists them)")
    speeds = _list(raw, "speeds_kmh", float, [None]) if "speeds_kmh" in raw else (None,)
    seeds = _list(raw, "seeds", int, [1])
    parameters = raw.get("parameters", {})
    if not isinstance(parameters, dict):
        raise SweepUsageError(f"{source}: [parameters] must be a table of \"section.key\" = [values]")
    params = {}
    for key, values in parameters.items():
        if not isinstance(values, list) or not values:
            raise SweepUsageError(f"{source}: parameter {key!r} must be a non-empty list of values")
        if "." not in key:
            raise SweepUsageError(f"{source}: parameter {key!r}: give the configuration key as "
                                  "\"section.key\", e.g. \"controller.zeta_heave\"")
        params[key] = tuple(values)
    duration = raw.get("duration_s")
    if duration is not None and not (isinstance(duration, (int, float)) and duration > 0):
        raise SweepUsageError(f"{source}: duration_s = {duration!r}: give seconds > 0")
    vehicle = str(raw.get("vehicle", "nominal"))
    from plant_sim.params import load_vehicle  # noqa: PLC0415
    try:
        load_vehicle(vehicle)
    except ValueError as exc:
        raise SweepUsageError(f"{source}: {exc}") from None
    return Grid(controllers, tracks, speeds, seeds,
                None if duration is None else float(duration), vehicle, params)


def overrides_of(setting: dict) -> dict:
    """{"controller.comfort.x": 1} -> {"controller": {"comfort": {"x": 1}}}"""
    out: dict = {}
    for key, value in setting.items():
        node = out
        *path, leaf = key.split(".")
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in text)


def points_of(grid: Grid, out_dir: Path, config_path: str | None = None) -> list[Point]:
    """The grid's runs in order (settings, controllers, tracks, speeds, seeds); each setting's
    configuration is validated here (a bad key is one ConfigError before any run)."""
    from firmware_py.config import load_config  # noqa: PLC0415

    points = []
    for setting in grid.settings():
        config = load_config(config_path, overrides_of(setting))
        for controller, track, speed, seed in itertools.product(
                grid.controllers, grid.tracks, grid.speeds_kmh, grid.seeds):
            index = len(points)
            speed_text = "own" if speed is None else f"{speed:g}"
            name = _slug(f"{index:05d}_{controller}_{track}_{speed_text}_s{seed}")
            points.append(Point(index, tuple(setting.items()), controller, track, speed, seed,
                                grid.duration_s, grid.vehicle, config, str(out_dir / "runs" / name)))
    return points


def run_point(point: Point) -> dict:
    """One closed-loop run; its row of the table (no wall-clock value). A run that raises gives
    a row with its ``error`` and no metrics: one failed run does not lose the others."""
    from hil.harness import run_closed_loop  # noqa: PLC0415  (imported in the worker)

    head = {"index": point.index, **dict(point.setting), "controller": point.controller,
            "track": point.track}
    try:
        m = run_closed_loop(point.config, point.controller, point.track, point.speed_kmh,
                            point.duration_s, point.seed, out_dir=Path(point.out_dir),
                            write_report=False, vehicle=point.vehicle)
    except Exception as exc:  # noqa: BLE001 - reported in the table and by the exit status
        return {**head, "speed_kmh": point.speed_kmh, "seed": point.seed,
                "error": f"{type(exc).__name__}: {exc}"}
    values = {
        "heave_rms": m["heave_rms"], "pitch_rms": m["pitch_rms"], "roll_rms": m["roll_rms"],
        "seat_wk_rms": m["aw_seat"]["z"], "seat_aw_total": m["aw_seat"]["total"],
        "dtl_rms_max_kN": m["dtl_rms_max_kN"], "rattlespace_max_pct": m["rattlespace_max_pct"],
        "end_stop_hits_total": m["end_stop_hits_total"], "lift_off_s": m["lift_off_s"],
    }
    return {**head, "speed_kmh": m["speed_kmh"], "seed": point.seed,
            "evaluated_s": m["evaluated_s"], **{k: float(v) for k, v in values.items()}}


def run_grid(fn, items, *, workers: int | None, scheduler: str | None = None, retries: int = 2,
             desc: str = "sweep", executor=None) -> list:
    """``fn`` over ``items`` on the executor layer with a progress bar; results in item order.
    ``workers`` 1 without a scheduler runs here (no pool). ``executor``: one to use."""
    from tqdm import tqdm  # noqa: PLC0415 - [sim], as the harness

    from firmware_py.executor import make_executor, run_ordered  # noqa: PLC0415

    items = list(items)
    own = executor is None
    if own:
        n = max(1, min(workers or os.cpu_count() or 1, len(items) or 1))
        executor = make_executor(0 if n == 1 and scheduler is None else n, scheduler,
                                 retries=retries)
    bar = tqdm(total=len(items), desc=desc, unit="run", file=sys.stderr)
    try:
        return run_ordered(executor, fn, items, on_done=lambda i, r: bar.update(1))
    finally:
        bar.close()
        if own:
            executor.shutdown()


# ------------------------------------------------------------------------------------------
# Outputs
# ------------------------------------------------------------------------------------------
def _columns(rows: list[dict]) -> list[str]:
    columns: list[str] = []
    for row in rows:
        for key in row:
            if key not in columns:
                columns.append(key)
    return columns


def _cell(value) -> str:
    if isinstance(value, float):
        return repr(value)
    return "" if value is None else str(value)


def table_csv(rows: list[dict]) -> str:
    columns = _columns(rows)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def table_markdown(rows: list[dict], parameters: list[str]) -> str:
    columns = ["index", *parameters, "controller", "track", "speed_kmh", "seed",
               *(m for m, _ in METRICS)]
    lines = ["# Sweep", "", f"{len(rows)} runs done. Metrics:", ""]
    lines += [f"- `{m}`: {text}" for m, text in METRICS]
    lines += ["", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [f"{row[c]:.4g}" if isinstance(row.get(c), float) else _cell(row.get(c))
                 for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_parquet(rows: list[dict], path: Path) -> bool:
    try:
        import pyarrow as pa  # noqa: PLC0415
        import pyarrow.parquet as pq  # noqa: PLC0415
    except ImportError:
        return False
    pq.write_table(pa.Table.from_pylist(rows), path)
    return True


def case_of(row: dict) -> str:
    return f"{row['track']}@{row['speed_kmh']:g}"


def _label(row: dict, parameters: list[str]) -> str:
    return " ".join([row["controller"], *(f"{p.split('.')[-1]}={row[p]}" for p in parameters)])


def mean_over_seeds(rows: list[dict], parameters: list[str]) -> list[dict]:
    """One row per setting, controller and case: the metrics' mean over the seeds."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        key = (*(row[p] for p in parameters), row["controller"], row["track"], row["speed_kmh"])
        groups.setdefault(key, []).append(row)
    out = []
    for members in groups.values():
        first = dict(members[0])
        for m, _ in METRICS:
            first[m] = sum(r[m] for r in members) / len(members)
        first["seeds"] = len(members)
        out.append(first)
    return out


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats on both axes (both minimised), by x."""
    front = []
    for i, (x, y) in enumerate(points):
        dominated = any((x2 <= x and y2 <= y) and (x2 < x or y2 < y) for x2, y2 in points)
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i])


def draw_plots(rows: list[dict], parameters: list[str], out_dir: Path) -> list[str] | None:
    try:
        import matplotlib  # noqa: PLC0415
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    means = mean_over_seeds(rows, parameters)
    written = []
    numeric = [p for p in parameters if all(isinstance(r[p], (int, float)) for r in means)]
    axes_of = numeric or ["speed_kmh"]
    for param in axes_of:
        fig, axes = plt.subplots(1, len(PLOTTED), figsize=(5 * len(PLOTTED), 4), squeeze=False)
        others = [p for p in parameters if p != param]
        lines: dict[tuple, list[dict]] = {}
        for r in means:
            key = (r["controller"], *(r[p] for p in others),
                   r["track"] if param == "speed_kmh" else case_of(r))
            lines.setdefault(key, []).append(r)
        for ax, metric in zip(axes[0], PLOTTED):
            for key, members in lines.items():
                members = sorted(members, key=lambda r: r[param])
                ax.plot([r[param] for r in members], [r[metric] for r in members], "o-",
                        label=" ".join(str(k) for k in key), markersize=4)
            ax.set_xlabel(param)
            ax.set_ylabel(metric)
            ax.grid(True, alpha=0.3)
        axes[0][0].legend(fontsize=6)
        fig.tight_layout()
        name = f"metric_vs_{_slug(param)}.png"
        fig.savefig(out_dir / name, metadata={"Software": None})
        plt.close(fig)
        written.append(name)
    for case in sorted({case_of(r) for r in means}):
        members = [r for r in means if case_of(r) == case]
        xy = [(r[COMFORT], r[ROAD_HOLDING]) for r in members]
        front = pareto_front(xy)
        fig, ax = plt.subplots(figsize=(6.5, 5))
        for controller in dict.fromkeys(r["controller"] for r in members):
            sel = [i for i, r in enumerate(members) if r["controller"] == controller]
            ax.scatter([xy[i][0] for i in sel], [xy[i][1] for i in sel], label=controller, s=18)
        ax.plot([xy[i][0] for i in front], [xy[i][1] for i in front], "k--", lw=1,
                label="Pareto front")
        for i in front:
            ax.annotate(_label(members[i], parameters), xy[i], fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(f"comfort: {COMFORT} [m/s^2] (lower is better)")
        ax.set_ylabel(f"road holding: {ROAD_HOLDING} [kN] (lower is better)")
        ax.set_title(f"{case}: comfort vs road holding")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        name = f"pareto_{_slug(case)}.png"
        fig.savefig(out_dir / name, metadata={"Software": None})
        plt.close(fig)
        written.append(name)
    return written


def write_outputs(rows: list[dict], grid: Grid, out_dir: Path) -> dict:
    parameters = list(grid.parameters)
    ok = [r for r in rows if "error" not in r]
    failed = [r for r in rows if "error" in r]
    (out_dir / "sweep.csv").write_text(table_csv(rows), "utf-8")
    parquet = write_parquet(rows, out_dir / "sweep.parquet")
    plots = draw_plots(ok, parameters, out_dir)
    md = table_markdown(ok, parameters)
    if failed:
        md += "\n## Failed runs\n\n" + "".join(
            f"- {r['index']}: {r['controller']} on {r['track']} "
            f"({', '.join(f'{p}={r[p]}' for p in parameters) or 'defaults'}, seed {r['seed']}): "
            f"{r['error']}\n" for r in failed)
    means = mean_over_seeds(ok, parameters)
    md += "\n## Pareto fronts (comfort vs road holding, mean over seeds)\n\n"
    for case in sorted({case_of(r) for r in means}):
        members = [r for r in means if case_of(r) == case]
        front = pareto_front([(r[COMFORT], r[ROAD_HOLDING]) for r in members])
        md += f"- {case}: " + "; ".join(
            f"{_label(members[i], parameters)} ({members[i][COMFORT]:.4g} m/s^2, "
            f"{members[i][ROAD_HOLDING]:.4g} kN)" for i in front) + "\n"
    if plots is None:
        md += "\nPlots: not drawn (matplotlib is not installed: pip install 'susp-controller[sim]').\n"
    elif plots:
        md += "\n" + "\n".join(f"![{p}]({p})" for p in plots) + "\n"
    if not parquet:
        md += "\n(sweep.parquet: not written, pyarrow is not installed)\n"
    (out_dir / "sweep.md").write_text(md, "utf-8")
    return {"runs": len(rows), "failed": len(failed), "parquet": parquet, "plots": plots}


def run_sweep(grid: Grid, out_dir: Path, *, config_path: str | None = None,
              workers: int | None = None, scheduler: str | None = None, retries: int = 2,
              executor=None) -> list[dict]:
    out_dir = out_dir.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    points = points_of(grid, out_dir, config_path)
    rows = run_grid(run_point, points, workers=workers, scheduler=scheduler, retries=retries,
                    executor=executor)
    write_outputs(rows, grid, out_dir)
    return rows


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------
def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m hil sweep",
        description="A parameter grid (controllers, configuration keys) x tracks x speeds x seeds "
                    "of closed-loop runs on a process pool or a Dask cluster.",
        epilog="exit status: 0 ok, 2 usage (grid, configuration, missing extra), 3 a run failed "
               "or an output could not be written")
    parser.add_argument("--grid", required=True, type=Path, help="the grid (TOML)")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--config", help="configuration file the grid's keys are merged over")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: the CPU count; 1 = this process)")
    add_scheduler_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="tracebacks on errors")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    from firmware_py.config import ConfigError  # noqa: PLC0415
    from firmware_py.executor import SchedulerAddressError, check_scheduler  # noqa: PLC0415
    from firmware_py.extras import report_missing_extra  # noqa: PLC0415

    try:
        check_scheduler(args.scheduler)
        try:
            text = args.grid.read_text("utf-8")
        except OSError as exc:
            raise SweepUsageError(f"{args.grid}: {exc.strerror or exc}: give --grid a TOML grid "
                                  "file") from None
        grid = parse_grid(text, str(args.grid))
        rows = run_sweep(grid, args.out, config_path=args.config, workers=args.workers,
                         scheduler=args.scheduler, retries=args.retries)
    except (SweepUsageError, SchedulerAddressError, ConfigError) as exc:
        if args.verbose:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ImportError as exc:
        if args.verbose:
            raise
        return report_missing_extra("'hil sweep'", exc)
    except OSError as exc:
        if args.verbose:
            raise
        print(f"error: {exc.filename or args.out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED
    except Exception as exc:  # noqa: BLE001 - a run that failed (on a worker): one line
        if args.verbose:
            raise
        print(f"error: a run failed: {type(exc).__name__}: {exc} (-v for the traceback)",
              file=sys.stderr)
        return EXIT_FAILED
    failed = [r for r in rows if "error" in r]
    for r in failed:
        print(f"error: run {r['index']} ({r['controller']}, {r['track']}, seed {r['seed']}): "
              f"{r['error']}", file=sys.stderr)
    print(json.dumps({"runs": len(rows), "failed": len(failed),
                      "table": str(args.out / "sweep.csv"), "markdown": str(args.out / "sweep.md")}))
    return EXIT_FAILED if failed else EXIT_OK

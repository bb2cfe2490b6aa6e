"""Join while driving: a controller that starts (or is restarted) while the vehicle already drives
a road, against one that ran all along, both scored against the plant's truth.

``python -m hil join [--track iso-rough] [--speed-kmh V] [--seed 1] [--join 6 --join 11 --join 16]
[--restart-gap G] [--learnt-state] [--out DIR]``
runs, in the in-process lockstep harness (virtual bus, real frames, the project's own plant):

- the uninterrupted drive (the controller from t = 0);
- per join time T, a drive whose controller starts at T (before it no controller runs: the
  damper drivers stay de-energised, as in a vehicle whose ECU boots late), and, with
  ``--restart-gap G``, a drive whose controller is killed at T - G and restarted at T (no
  fail-safe frame: the drivers hold, then de-energise).

Each drive is scored in the window [T + delay, T + delay + window] (default delay 2 s: the
target is a joined controller as good as the uninterrupted one within 2 s of its first frames)
against its own truth (``hil.truth``): every drive's plant follows its own commands, so each is
compared with what was ideal on its own trajectory.

- ``decision_correlation``: Pearson correlation, pooled over the four corners, between the
  current command in force at the drivers (``current_commanded`` of the next truth row: the
  command the cycle computed from these sensors) and the ideal skyhook decision
  ``hil.truth.ideal_skyhook_decision`` (+1 firm, -1 soft). A controller that ignores the
  motion scores 0.
- ``heave_error_rms``: RMS of the controller's heave-velocity estimate (an in-process probe of
  its control law) minus the true CG heave velocity; ``heave_rms``: RMS of the latter.

``--learnt-state`` adds the drives with a state file (``firmware_py.learnt_state``, as the runtime
with ``--state-file``): ``join_stored`` starts at T from the file a previous trip (20 s on another
stretch of the road, seed + 1000) left at its clean stop; with ``--restart-gap``,
``restart_stored`` (the first controller starts from that file and writes periodically; the
restarted one reads what its last periodic write left: a kill, not a clean stop) and
``restart_own_writes`` (no previous trip: only the killed controller's own writes).
``--learnt-state-only`` leaves out the drives without a file. Results: docs/results/join.md.

The result (``join.json``) lists every drive's figures and, per join, the differences to the
uninterrupted drive in the same window.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.harness import _run_virtual, controller_lifetimes, resolve_run
from hil.truth import TruthRecorder, ideal_skyhook_decision

DEFAULT_JOINS_S = (6.0, 11.0, 16.0)
DEFAULT_DELAY_S = 2.0
DEFAULT_WINDOW_S = 4.0
# --learnt-state: the previous trip that leaves the state file (another stretch of the same road).
PREVIOUS_TRIP_S = 20.0
PREVIOUS_TRIP_SEED = 1000


@dataclass
class Drive:
    """One drive's truth (``hil.truth`` keys) and the controller's per-cycle probe."""
    truth: dict
    cycle_t: np.ndarray          # controller cycle times, s
    heave_estimate: np.ndarray   # the law's heave velocity estimate after each cycle, m/s (NaN: no law)
    state: np.ndarray            # ControllerState value after each cycle
    restored_offset: float | None = None   # the last controller instance's stored heave offset, m/s2


def drive(config, *, track: str = "iso-rough", speed_kmh: float | None = None, duration_s: float = 24.0,
          seed: int = 1, controller: str = "sky-ra", join_at_s: float | None = None, restarts=(),
          vehicle: str = "nominal", learnt_state_path: Path | None = None) -> Drive:
    """One closed-loop drive in the lockstep harness (frames on a private virtual bus);
    ``vehicle``: the plant's vehicle as built (a ``plant_sim.params`` preset or TOML file);
    ``learnt_state_path``: the state file every controller instance of the drive starts from and
    writes to, as the runtime with ``--state-file`` (``firmware_py.learnt_state``)."""
    from firmware_py.learnt_state import LearntStateFile, LearntStateKeeper  # noqa: PLC0415
    from plant_sim.params import load_vehicle  # noqa: PLC0415
    keeper = None if learnt_state_path is None else LearntStateKeeper(
        LearntStateFile.from_config(config, learnt_state_path), config.estimator.state_write_interval_s,
        background=False)
    track_obj, speed, duration = resolve_run(track, speed_kmh, duration_s, seed)
    period = float(config.runtime.period_s)
    truth = TruthRecorder(period)
    cycle_t: list[float] = []
    heave: list[float] = []
    state: list[int] = []

    def probe(t_s: float, core) -> None:
        law = core.control_law
        cycle_t.append(t_s)
        heave.append(law.body.heave_velocity if law is not None else math.nan)
        state.append(int(core.state))

    with tempfile.TemporaryDirectory(prefix="hil-join-") as tmp:
        # The vehicle drives at speed on the track from t = 0 (start_at_rest=False): every join
        # time lies on the rough road.
        _run_virtual(config, controller, track_obj, speed, duration, seed, None, Path(tmp) / "can.log", None,
                     load_vehicle(vehicle), False,
                     lifetimes=controller_lifetimes(join_at_s, restarts), truth=truth, on_cycle=probe,
                     learnt_state=keeper)
    restored = None if keeper is None or keeper.restored is None else keeper.restored.heave_accel_offset_m_per_s2
    return Drive(truth.arrays(), np.asarray(cycle_t), np.asarray(heave), np.asarray(state, int), restored)


def score(run: Drive, t0_s: float, t1_s: float) -> dict:
    """The window's figures (see the module docstring); the window is of sensor sampling times."""
    truth = run.truth
    t = truth["t"]
    rows = np.flatnonzero((t >= t0_s) & (t < t1_s) & (np.arange(t.size) + 1 < t.size))
    if rows.size < 2:
        raise ValueError(f"window [{t0_s:g}, {t1_s:g}) s holds no cycles of this drive")
    ideal = ideal_skyhook_decision(truth)[rows]
    command = truth["current_commanded"][rows + 1]
    if np.ptp(command) == 0.0:
        correlation = 0.0      # a constant command follows nothing
    else:
        correlation = float(np.corrcoef(command.ravel(), ideal.ravel())[0, 1])
    out = {"window_s": [round(t0_s, 6), round(t1_s, 6)], "decision_correlation": correlation,
           "heave_rms": float(np.sqrt(np.mean(truth["zdot"][rows] ** 2)))}
    # The cycle that used row k's sensors is the next grid time after their sampling instant.
    period = float(truth["period_s"])
    index = np.minimum(np.searchsorted(run.cycle_t, t[rows]), max(run.cycle_t.size - 1, 0))
    used = (run.cycle_t.size > 0) & (np.abs(run.cycle_t[index] - t[rows]) < period)
    estimate = run.heave_estimate[index] if run.cycle_t.size else np.zeros(0)
    if run.cycle_t.size and used.all() and np.isfinite(estimate).all():
        out["heave_error_rms"] = float(np.sqrt(np.mean((estimate - truth["zdot"][rows]) ** 2)))
    else:
        out["heave_error_rms"] = None     # the controller did not run through the whole window
    return out


def first_active_s(run: Drive, after_s: float) -> float | None:
    """Time of the first cycle at or after ``after_s`` in ACTIVE or DEGRADED."""
    from firmware_py.types import ControllerState  # noqa: PLC0415
    running = (run.state == int(ControllerState.ACTIVE)) | (run.state == int(ControllerState.DEGRADED))
    hits = np.flatnonzero(running & (run.cycle_t >= after_s - 1e-9))
    return float(run.cycle_t[hits[0]]) if hits.size else None


def previous_trip(config, state_path: Path, *, track: str, speed_kmh: float | None, seed: int,
                  controller: str = "sky-ra") -> dict:
    """A previous trip of the same vehicle (another stretch of the road: seed + 1000), ended by a
    clean stop: its final write leaves ``state_path``. Returns that file's content."""
    drive(config, track=track, speed_kmh=speed_kmh, duration_s=PREVIOUS_TRIP_S, seed=seed + PREVIOUS_TRIP_SEED,
          controller=controller, learnt_state_path=state_path)
    return json.loads(state_path.read_text("utf-8"))


def join_experiment(config, *, track: str = "iso-rough", speed_kmh: float | None = None, seed: int = 1,
                    joins_s=DEFAULT_JOINS_S, delay_s: float = DEFAULT_DELAY_S, window_s: float = DEFAULT_WINDOW_S,
                    restart_gap_s: float | None = None, controller: str = "sky-ra",
                    learnt_state: bool = False, cold: bool = True) -> dict:
    """``learnt_state``: also the drives with a state file (module docstring); ``cold``: the
    drives without one."""
    joins = sorted(float(j) for j in joins_s)
    if not joins or joins[0] <= 0.0:
        raise ValueError("join times must be > 0 s (the controller joins a vehicle already driving)")
    duration = joins[-1] + delay_s + window_s + 0.1
    common = {"track": track, "speed_kmh": speed_kmh, "duration_s": duration, "seed": seed,
              "controller": controller}
    base = drive(config, **common)
    result = {"track": track, "speed_kmh": speed_kmh, "seed": seed, "controller": controller, "delay_s": delay_s,
              "window_s": window_s, "joins": []}
    gap = None if restart_gap_s is None else float(restart_gap_s)
    # (name, restart gap or None for a join, where the state file starts from)
    scenarios = []
    if cold:
        scenarios += [("join", None, None)] + ([("restart", gap, None)] if gap is not None else [])
    with tempfile.TemporaryDirectory(prefix="hil-join-state-") as tmp:
        trip_file = Path(tmp) / "previous-trip.json"
        if learnt_state:
            result["previous_trip"] = previous_trip(config, trip_file, track=track, speed_kmh=speed_kmh,
                                                    seed=seed, controller=controller)
            scenarios += [("join_stored", None, "previous trip")]
            if gap is not None:
                scenarios += [("restart_stored", gap, "previous trip"), ("restart_own_writes", gap, "empty")]
        for join in joins:
            t0, t1 = join + delay_s, join + delay_s + window_s
            entry = {"join_s": join, "uninterrupted": score(base, t0, t1)}
            for name, gap_s, state_from in scenarios:
                state_path = None
                if state_from is not None:
                    state_path = Path(tmp) / f"{name}-{join:g}.json"
                    if state_from == "previous trip":
                        state_path.write_bytes(trip_file.read_bytes())
                lifetime = {"join_at_s": join} if gap_s is None else {"restarts": [(join - gap_s, join)]}
                run = drive(config, learnt_state_path=state_path, **lifetime, **common)
                figures = score(run, t0, t1)
                active = first_active_s(run, join)
                figures["active_after_s"] = None if active is None else round(active - join, 6)
                if state_path is not None:
                    figures["restored_offset_m_per_s2"] = run.restored_offset
                figures["decision_correlation_minus_uninterrupted"] = (
                    figures["decision_correlation"] - entry["uninterrupted"]["decision_correlation"])
                if figures["heave_error_rms"] is not None and entry["uninterrupted"]["heave_error_rms"]:
                    figures["heave_error_ratio_to_uninterrupted"] = (
                        figures["heave_error_rms"] / entry["uninterrupted"]["heave_error_rms"])
                entry[name] = figures
            result["joins"].append(entry)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil join", description=__doc__.split("\n\n")[0])
    parser.add_argument("--track", default="iso-rough", help="track name (default iso-rough; python -m plant_sim tracks)")
    parser.add_argument("--speed-kmh", type=float, default=None, help="default: the track's speed")
    parser.add_argument("--seed", type=int, default=1, help="random seed of the track and the sensor noise (same seed, same run)")
    parser.add_argument("--join", type=float, action="append", default=None, metavar="T",
                        help=f"join time in s (repeatable; default {' '.join(f'{j:g}' for j in DEFAULT_JOINS_S)})")
    parser.add_argument("--delay", type=float, default=DEFAULT_DELAY_S, help="window start after the join [s]")
    parser.add_argument("--window", type=float, default=DEFAULT_WINDOW_S, help="window length [s]")
    parser.add_argument("--restart-gap", type=float, default=None, metavar="G",
                        help="also kill the controller G s before each join time and restart it at it")
    parser.add_argument("--learnt-state", action="store_true",
                        help="also the drives with a state file: a join that starts from a previous trip's "
                             "file and, with --restart-gap, restarts that read what the killed controller's "
                             "last periodic write left")
    parser.add_argument("--learnt-state-only", action="store_true",
                        help="--learnt-state without the drives that have no state file")
    parser.add_argument("--config", default=None, help="TOML merged over the defaults")
    parser.add_argument("--out", type=Path, default=None, help="directory for join.json")
    args = parser.parse_args(argv)
    from firmware_py.config import ConfigError, load_config  # noqa: PLC0415
    try:
        config = load_config(args.config)
        result = join_experiment(config, track=args.track, speed_kmh=args.speed_kmh, seed=args.seed,
                                 joins_s=args.join or DEFAULT_JOINS_S, delay_s=args.delay, window_s=args.window,
                                 restart_gap_s=args.restart_gap,
                                 learnt_state=args.learnt_state or args.learnt_state_only,
                                 cold=not args.learnt_state_only)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "join.json").write_text(text + "\n", "utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Ride and handling metrics of THEORY.md §9, as pure functions of sampled arrays.

Every function takes the evaluated window only (the caller cuts it out, see ``window``), except
the ISO weighting, which filters the whole record and evaluates the r.m.s. over the window only,
so the filter's start-up transient is not counted. ``metrics.json`` states its window
(``window``: start, end and why there): the run starts with the vehicle at rest before the
track, and the window opens when the vehicle is on the track and has settled; nothing of the
controller's start is skipped by a hidden offset.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from hil import iso2631

CORNERS = ("fl", "fr", "rl", "rr")


def rms(x: np.ndarray) -> float:
    """Root mean square (no mean removal: an r.m.s. acceleration includes any offset)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        raise ValueError("r.m.s. of an empty record")
    return float(np.sqrt(np.mean(x * x)))


def window(t: np.ndarray, settle_s: float) -> slice:
    """Index slice of the samples at or after ``t[0] + settle_s``."""
    start = int(np.searchsorted(t, t[0] + settle_s - 1e-12, side="left"))
    if start >= len(t):
        raise ValueError(f"record of {t[-1] - t[0]:.3f} s is shorter than the settling time {settle_s} s")
    return slice(start, len(t))


def window_from(t: np.ndarray, start_s: float) -> slice:
    """Index slice of the samples at or after simulation time ``start_s``."""
    start = int(np.searchsorted(t, start_s - 1e-12, side="left"))
    if start >= len(t):
        raise ValueError(f"the metrics window starts at {start_s:.3f} s, after the record's end {t[-1]:.3f} s")
    return slice(start, len(t))


def dynamic_tire_load_rms(force_N: np.ndarray, static_N: float | np.ndarray) -> float:
    """R.m.s. of the tire load about its static value (N). A lifted wheel (force 0) counts fully:
    its variation is minus the static load."""
    return rms(np.asarray(force_N, dtype=float) - static_N)


@dataclass(frozen=True)
class LiftOff:
    occurred: bool
    duration_s: float  # time with at least one wheel off the ground
    per_corner_s: tuple[float, float, float, float]


def lift_off(flags: np.ndarray, dt_s: float) -> LiftOff:
    """``flags``: (n, 4) booleans, a wheel off the ground at that sample."""
    flags = np.asarray(flags, dtype=bool)
    any_off = flags.any(axis=1)
    per = tuple(float(np.count_nonzero(flags[:, i]) * dt_s) for i in range(flags.shape[1]))
    return LiftOff(bool(any_off.any()), float(np.count_nonzero(any_off) * dt_s), per)


@dataclass(frozen=True)
class Rattlespace:
    used_m: float          # max - min strut deflection in the window
    free_m: float          # bump + rebound free stroke
    pct: float             # used / free x 100
    bump_pct: float        # deepest compression / bump free stroke x 100
    rebound_pct: float     # deepest extension / rebound free stroke x 100


def rattlespace(defl_m: np.ndarray, free_bump_m: float, free_rebound_m: float) -> Rattlespace:
    """Rattlespace demand of one corner ([T] §6.3: used stroke over the maximum free stroke).

    ``defl_m`` is the strut deflection (compression +) from the design position; the used stroke
    is its peak-to-peak excursion, the free stroke the full travel between the stops. The
    per-direction usage is reported as well because an offset trajectory can reach one stop
    while using only half the total stroke.
    """
    d = np.asarray(defl_m, dtype=float)
    free = free_bump_m + free_rebound_m
    used = float(d.max() - d.min())
    return Rattlespace(used, free, 100.0 * used / free,
                       100.0 * max(0.0, float(d.max())) / free_bump_m,
                       100.0 * max(0.0, float(-d.min())) / free_rebound_m)


def count_rising_edges(flags: np.ndarray) -> int:
    """Number of False->True transitions (a stop contact that lasts many samples is one hit)."""
    f = np.asarray(flags, dtype=bool)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def percentile(values: Sequence[float], q: float) -> float | None:
    if len(values) == 0:
        return None
    return float(np.percentile(np.asarray(values, dtype=float), q))


def weighted_triplet(specific_force: np.ndarray, fs_hz: float, settle_s: float) -> dict[str, float]:
    """ISO 2631-1 weighted r.m.s. of an (n, 3) specific force record in body axes: Wd on x and
    y, Wk on z (clause 8.2.2, seated person), plus the vibration total value with the comfort
    multiplying factors k = 1 (clause 8.2.3)."""
    out = {}
    for i, axis in enumerate("xyz"):
        out[axis] = iso2631.weighted_rms(iso2631.AXIS_WEIGHTING[axis], specific_force[:, i], fs_hz, settle_s)
    out["total"] = math.sqrt(out["x"] ** 2 + out["y"] ** 2 + out["z"] ** 2)
    return out


def state_shares(times_s: Iterable[float], states: Iterable[str], t_start: float, t_end: float) -> dict[str, float]:
    """Share of [t_start, t_end) spent in each state, from a sequence of state reports (each
    report holds until the next one)."""
    ts = list(times_s)
    ss = list(states)
    total = t_end - t_start
    shares: dict[str, float] = {}
    if total <= 0 or not ts:
        return shares
    for i, (t, s) in enumerate(zip(ts, ss)):
        t_next = ts[i + 1] if i + 1 < len(ts) else t_end
        lo, hi = max(t, t_start), min(t_next, t_end)
        if hi > lo:
            shares[s] = shares.get(s, 0.0) + (hi - lo) / total
    return {k: round(v, 6) for k, v in sorted(shares.items())}


# --------------------------------------------------------------------------------------------
# One run's metrics.json
# --------------------------------------------------------------------------------------------
SIGNIFICANT_DIGITS = 6


def _sig(x: float | None) -> float | None:
    """Round for the report (6 significant digits is far below any physical uncertainty)."""
    if x is None:
        return None
    return float(f"{x:.{SIGNIFICANT_DIGITS}g}")


def _sig_tree(obj):
    if isinstance(obj, float):
        return _sig(obj)
    if isinstance(obj, dict):
        return {k: _sig_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sig_tree(v) for v in obj]
    return obj


def sensor_to_command_latency_s(sensor_t: np.ndarray, cmd_t: np.ndarray) -> np.ndarray:
    """For each command, the age of the newest sensor frame sent before it (the input it could
    have used). Commands before the first sensor frame are skipped."""
    sensor_t = np.sort(np.asarray(sensor_t, dtype=float))
    cmd_t = np.asarray(cmd_t, dtype=float)
    if sensor_t.size == 0 or cmd_t.size == 0:
        return np.zeros(0)
    idx = np.searchsorted(sensor_t, cmd_t, side="right") - 1
    ok = idx >= 0
    return cmd_t[ok] - sensor_t[idx[ok]]


def run_metrics(record, trace, *, controller: str, track: str, speed_kmh: float, duration_s: float,
                seed: int, settle_s: float, timing_basis: str, cycle_lateness_s=None,
                overruns: int | None = None, window: dict | None = None) -> dict:
    """metrics.json for one run. ``record`` is a ``hil.record.RunRecord``, ``trace`` a
    ``hil.record.BusTrace``; ``cycle_lateness_s`` the per-cycle start lateness the trigger
    reported (lockstep: simulation time), else the SUSP_STATUS CycleLatenessMax is used.
    ``window``: {start_s, reason, ...} of what is scored (``hil.harness.metrics_window``);
    without it, everything after ``settle_s`` from the record's start."""
    if window is None:
        window = {"start_s": float(record.t[0]) + settle_s,
                  "reason": f"everything after the first {settle_s:g} s of the record"}
    w = window_from(record.t, float(window["start_s"]))
    dt = 1.0 / record.fs_hz
    t_start, t_end = float(record.t[w][0]), float(record.t[-1]) + dt
    iso_skip_s = t_start - float(record.t[0])

    dtl = [dynamic_tire_load_rms(record.tire_force_N[w, i], record.tire_static_N[i]) / 1000.0
           for i in range(4)]
    lo = lift_off(record.lift_off[w], dt)
    rs = [rattlespace(record.strut_defl_m[w, i], float(record.free_bump_m[i]), float(record.free_rebound_m[i]))
          for i in range(4)]
    hits = [count_rising_edges(record.end_stop_contact[w, i]) for i in range(4)]

    timing = _timing(trace, t_start, t_end, timing_basis, cycle_lateness_s, overruns)
    # The state reported last before the window holds into it.
    first = max(0, int(np.searchsorted(trace.status_t, t_start, side="right")) - 1)
    states_t = trace.status_t[first:]
    states_s = trace.status_state[first:]

    m = {
        "controller": controller,
        "track": track,
        "speed_kmh": speed_kmh,
        "duration_s": duration_s,
        "seed": seed,
        "settle_s": settle_s,
        "window": {"end_s": t_end, **window, "start_s": t_start},
        "simulated_s": float(record.t[-1]) + dt,
        "evaluated_s": t_end - t_start,
        "sample_rate_hz": record.fs_hz,
        "heave_rms": rms(record.heave_acc[w]),
        "pitch_rms": rms(record.pitch_acc[w]),
        "roll_rms": rms(record.roll_acc[w]),
        "aw_cg": weighted_triplet(record.sf_cg, record.fs_hz, iso_skip_s),
        "aw_seat": weighted_triplet(record.sf_seat, record.fs_hz, iso_skip_s),
        "seat_position_m": list(record.seat_position_m),
        "dtl_rms_kN": dict(zip(CORNERS, dtl)),
        "dtl_rms_max_kN": max(dtl),
        "tire_static_kN": dict(zip(CORNERS, (float(v) / 1000.0 for v in record.tire_static_N))),
        "lift_off": lo.occurred,
        "lift_off_s": lo.duration_s,
        "lift_off_s_per_corner": dict(zip(CORNERS, lo.per_corner_s)),
        "rattlespace_pct": dict(zip(CORNERS, (r.pct for r in rs))),
        "rattlespace_max_pct": max(r.pct for r in rs),
        "rattlespace_bump_pct": dict(zip(CORNERS, (r.bump_pct for r in rs))),
        "rattlespace_rebound_pct": dict(zip(CORNERS, (r.rebound_pct for r in rs))),
        "end_stop_hits": dict(zip(CORNERS, hits)),
        "end_stop_hits_total": sum(hits),
        "current_delivered_mean_A": dict(zip(CORNERS, (float(np.mean(record.current_delivered_A[w, i]))
                                                       for i in range(4)))),
        "timing": timing,
        "states": state_shares(states_t, states_s, t_start, t_end),
        "frames": {"total": trace.total_frames, "per_id": trace.frames_per_id},
        "definitions": {
            "window": "metrics over window.start_s <= t < window.end_s (window.reason says why there; "
                      "ISO filters run over the whole record)",
            "heave_rms": "r.m.s. of body heave acceleration at the CG [m/s^2]",
            "pitch_rms, roll_rms": "r.m.s. of body angular acceleration [rad/s^2]",
            "aw_cg, aw_seat": "ISO 2631-1:1997 weighted r.m.s. of the specific force in body axes [m/s^2]: "
                              "Wd on x and y, Wk on z (Annex A, Table A.2); total = vector sum, k = 1",
            "dtl_rms_kN": "r.m.s. of tire load minus its static value, per tire [kN]",
            "lift_off_s": "time with at least one tire at zero load",
            "rattlespace_pct": "(max - min strut deflection) / (bump + rebound free stroke) x 100, per corner",
            "end_stop_hits": "contacts with a bump or rebound stop (each contact counted once)",
        },
    }
    return _sig_tree(m)


def _timing(trace, t_start: float, t_end: float, basis: str, cycle_lateness_s, overruns) -> dict:
    # Commands of the evaluated window only: a real-time controller keeps commanding after the
    # plant's last sensor frame until it is stopped, and those ages are no latency.
    keep = (trace.cmd_t >= t_start) & (trace.cmd_t < t_end)
    sensor_all = np.concatenate(list(trace.sensor_t.values())) if trace.sensor_t else np.zeros(0)
    latency = sensor_to_command_latency_s(sensor_all, trace.cmd_t[keep]) * 1000.0
    if cycle_lateness_s is not None:
        late_ms = [1000.0 * v for v in cycle_lateness_s]
    else:
        late_ms = list(trace.status_lateness_max_ms)
    if overruns is None:
        overruns = int(trace.status_overrun_count[-1]) if trace.status_overrun_count.size else 0
    return {
        "basis": basis,
        "cycles": int(trace.cmd_t.size),
        "lateness_ms_p50": percentile(late_ms, 50),
        "lateness_ms_p99": percentile(late_ms, 99),
        "lateness_ms_max": max(late_ms) if late_ms else None,
        "overruns": overruns,
        "sensor_to_command_latency_ms_p50": percentile(latency, 50),
        "sensor_to_command_latency_ms_p99": percentile(latency, 99),
        "sensor_to_command_latency_ms_max": float(latency.max()) if latency.size else None,
    }

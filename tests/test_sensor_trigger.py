"""SensorTrigger: its decisions (cycle start times) on simulated sensor schedules.

A simulated sensor ECU sends STRUT_POS, IMU_ACCEL and IMU_RATE back to back at each sampling
instant of its own clock (drifting against ours), each frame jittered; the harness plays the
arrivals and the trigger's deadlines in time order, as a loop on a perfect clock would. No
wall clock anywhere.
"""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.codec import IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ
from firmware_py.sensor_trigger import SENSOR_SET, CycleStart, SensorTrigger

PERIOD_S = 0.01
TOLERANCE_S = 1.0e-3
# back-to-back frames at 500 kbit/s: about 0.23 ms each
FRAME_OFFSETS_S = {STRUT_POS: 0.0, IMU_ACCEL: 0.25e-3, IMU_RATE: 0.5e-3}
T0_S = 100.0


def sensor_arrivals(duration_s, *, ppm=0.0, jitter_s=0.0, seed=1, phase_s=0.003, drop=(),
                    outage=None, phase_step=None):
    """[(arrival, frame_id, instant)] sorted by arrival. ``drop``: (instant, id) pairs not sent;
    ``outage``: (from, to) simulated times with no frame; ``phase_step``: (from, step) the ECU
    restarts its schedule shifted by ``step`` from time ``from`` on."""
    rng = np.random.default_rng(seed)
    period = PERIOD_S * (1 + ppm * 1e-6)
    out = []
    n = 0
    while True:
        t_instant = T0_S + phase_s + n * period
        if phase_step is not None and t_instant - T0_S >= phase_step[0]:
            t_instant += phase_step[1]
        if t_instant - T0_S > duration_s:
            break
        for frame_id, offset in FRAME_OFFSETS_S.items():
            jitter = rng.uniform(-jitter_s, jitter_s)
            if (n, frame_id) in drop:
                continue
            if outage is not None and outage[0] <= t_instant - T0_S < outage[1]:
                continue
            out.append((t_instant + offset + jitter, frame_id, n))
        n += 1
    out.sort()
    return out


def play(trigger, arrivals, t_end_s):
    """Runs arrivals and deadlines in time order; returns [(CycleStart, locked after it)]."""
    trigger.start(T0_S)
    starts = []
    i = 0
    while True:
        deadline = trigger.deadline
        if i < len(arrivals) and arrivals[i][0] < deadline:
            t, frame_id, _ = arrivals[i]
            i += 1
            decision = trigger.on_frame(frame_id, t)
        else:
            if deadline > T0_S + t_end_s:
                return starts
            decision = trigger.poll(deadline)
        if decision is not None:
            starts.append((decision, trigger.locked))


def last_arrival_by_instant(arrivals):
    out = {}
    for t, _, n in arrivals:
        out[n] = max(out.get(n, -np.inf), t)
    return out


def new_trigger(**kwargs):
    return SensorTrigger(PERIOD_S, TOLERANCE_S, **kwargs)


@pytest.mark.parametrize("ppm", [-100.0, 0.0, 100.0])
def test_with_drift_and_jitter_every_cycle_starts_on_its_complete_set(ppm):
    arrivals = sensor_arrivals(5.0, ppm=ppm, jitter_s=0.5e-3, seed=int(ppm) + 107)
    trigger = new_trigger()
    starts = play(trigger, arrivals, 5.0)
    completions = sorted(last_arrival_by_instant(arrivals).values())
    settled = [(s, locked) for s, locked in starts if s.t_s > T0_S + 1.0]
    # after the first second: locked, no fallback, each cycle at its set's last arrival
    assert settled and all(locked and not s.fallback for s, locked in settled)
    settled_completions = [t for t in completions if t > T0_S + 1.0]
    assert [s.t_s for s, _ in settled] == settled_completions
    # one cycle per sampling instant over the whole run, none extra
    assert len(starts) == len(completions)
    assert trigger.period_s == pytest.approx(PERIOD_S * (1 + ppm * 1e-6), rel=80e-6)
    assert abs(trigger.phase_error_s) < 1.0e-3 and trigger.locks_lost == 0


def test_the_fallback_deadline_sits_just_after_the_expected_arrival():
    arrivals = sensor_arrivals(3.0, ppm=100.0, jitter_s=0.5e-3, seed=3)
    trigger = new_trigger()
    play(trigger, arrivals, 3.0)
    # the next instant's set is due at the tracked schedule; the deadline is within
    # tolerance + jitter of it, not a period later
    n_next = max(n for _, _, n in arrivals) + 1
    due = T0_S + 0.003 + n_next * PERIOD_S * (1 + 100e-6) + FRAME_OFFSETS_S[IMU_RATE]
    assert trigger.expected_arrival_s == pytest.approx(due, abs=0.4e-3)
    assert trigger.deadline - trigger.expected_arrival_s == pytest.approx(TOLERANCE_S)


@pytest.mark.parametrize("lost", SENSOR_SET)
def test_a_lost_frame_never_delays_the_cycle_past_expected_arrival_plus_tolerance(lost):
    arrivals = sensor_arrivals(2.0, ppm=-100.0, jitter_s=0.5e-3, seed=5, drop={(150, lost)})
    trigger = new_trigger()
    starts = play(trigger, arrivals, 2.0)
    fallbacks = [s for s, _ in starts if s.fallback]
    assert len(fallbacks) == 1
    (fb,) = fallbacks
    assert fb.missing == (lost,)
    nominal = T0_S + 0.003 + 150 * PERIOD_S * (1 - 100e-6)
    # the set would have been complete at nominal + 0.5 ms (+ jitter); the cycle runs no later
    # than that expected arrival plus the tolerance (and a tracking error far below the jitter)
    assert nominal < fb.t_s <= nominal + FRAME_OFFSETS_S[IMU_RATE] + TOLERANCE_S + 0.3e-3
    # the neighbours are sensor cycles and the lock holds
    times = [s.t_s for s, _ in starts]
    k = times.index(fb.t_s)
    assert not starts[k - 1][0].fallback and not starts[k + 1][0].fallback
    assert all(locked for _, locked in starts[k:])
    assert len(starts) == len(last_arrival_by_instant(arrivals)) + (lost == STRUT_POS and 0)


def test_a_late_frame_after_the_fallback_starts_no_second_cycle():
    arrivals = sensor_arrivals(1.5, jitter_s=0.2e-3, seed=2)
    late = [(t + (4e-3 if n == 120 and fid == IMU_RATE else 0.0), fid, n) for t, fid, n in arrivals]
    late.sort()
    trigger = new_trigger()
    starts = play(trigger, late, 1.5)
    assert sum(s.fallback for s, _ in starts) == 1
    assert trigger.late_frames == 1
    assert len(starts) == len(last_arrival_by_instant(arrivals))


def test_a_100_ms_outage_runs_fallback_cycles_and_lock_is_regained_within_1_s():
    outage = (2.0, 2.1)
    arrivals = sensor_arrivals(4.0, ppm=100.0, jitter_s=0.5e-3, seed=11, outage=outage)
    trigger = new_trigger()
    starts = play(trigger, arrivals, 4.0)
    during = [s for s, _ in starts if T0_S + outage[0] < s.t_s < T0_S + outage[1]]
    # the cycle keeps its period on the tracked schedule while the sensors are silent
    assert len(during) >= 9 and all(s.fallback for s in during)
    assert np.allclose(np.diff([s.t_s for s in during]), PERIOD_S, atol=5e-6)
    assert trigger.locks_lost == 1
    relocked = [s.t_s for s, locked in starts if locked and s.t_s > T0_S + outage[1]]
    assert relocked and relocked[0] - (T0_S + outage[1]) < 1.0
    unlocked_after = [s for s, locked in starts if not locked and s.t_s > T0_S + outage[1]]
    assert len(unlocked_after) < 100


def test_after_an_outage_with_a_phase_step_the_schedule_is_captured_again():
    # the sensor ECU restarts 4 ms later in its period after a 100 ms outage
    arrivals = sensor_arrivals(4.0, ppm=-100.0, jitter_s=0.5e-3, seed=13, outage=(2.0, 2.1),
                               phase_step=(2.1, 4e-3))
    trigger = new_trigger()
    starts = play(trigger, arrivals, 4.0)
    relocked = [s.t_s for s, locked in starts if locked and s.t_s > T0_S + 2.1]
    assert relocked and relocked[0] - (T0_S + 2.1) < 1.0
    # settled again: every cycle on its complete set
    completions = [t for t in sorted(last_arrival_by_instant(arrivals).values()) if t > T0_S + 3.0]
    assert [s.t_s for s, _ in starts if s.t_s > T0_S + 3.0] == completions


def test_a_phase_step_without_an_outage_unlocks_and_recaptures():
    arrivals = sensor_arrivals(3.0, jitter_s=0.3e-3, seed=17, phase_step=(1.5, -3e-3))
    trigger = new_trigger()
    starts = play(trigger, arrivals, 3.0)
    assert trigger.locks_lost == 1 and trigger.locked
    completions = [t for t in sorted(last_arrival_by_instant(arrivals).values()) if t > T0_S + 2.0]
    assert [s.t_s for s, _ in starts if s.t_s > T0_S + 2.0] == completions


def test_reordered_frames_of_one_set_start_one_cycle_at_the_last_arrival():
    trigger = new_trigger()
    trigger.start(T0_S)
    t = T0_S + 0.003
    decisions = []
    for n in range(20):
        order = (IMU_RATE, STRUT_POS, IMU_ACCEL) if n % 2 else (IMU_ACCEL, IMU_RATE, STRUT_POS)
        for j, frame_id in enumerate(order):
            assert trigger.poll(t + j * 1e-4) is None
            decisions.append(trigger.on_frame(frame_id, t + j * 1e-4))
        t += PERIOD_S
    starts = [d for d in decisions if d is not None]
    assert len(starts) == 20 and not any(s.fallback for s in starts)
    assert [round(s.t_s - T0_S, 9) for s in starts] == [round(0.003 + n * PERIOD_S + 2e-4, 9)
                                                         for n in range(20)]
    assert trigger.locked


def test_duplicates_and_other_frames_start_nothing():
    trigger = new_trigger()
    trigger.start(T0_S)
    t = T0_S + 0.002
    assert trigger.on_frame(STRUT_POS, t) is None
    assert trigger.on_frame(STRUT_POS, t + 1e-5) is None          # a duplicate
    assert trigger.on_frame(SUSP_MODE_REQ, t + 2e-5) is None      # not a sensor of the set
    assert trigger.on_frame(IMU_ACCEL, float("nan")) is None      # unplaceable
    assert trigger.on_frame(IMU_ACCEL, t + 3e-5) is None
    start = trigger.on_frame(IMU_RATE, t + 4e-5)
    assert start == CycleStart(t + 4e-5, False)
    assert trigger.on_frame(IMU_RATE, t + 5e-5) is None           # a duplicate after the cycle
    assert trigger.duplicates == 1 and trigger.late_frames == 1 and trigger.cycles == 1


def test_a_silent_bus_runs_clock_cycles_from_the_start():
    trigger = new_trigger()
    starts = play(trigger, [], 0.5)
    assert len(starts) == 50 and all(s.fallback and s.missing == tuple(sorted(SENSOR_SET))
                                     for s, _ in starts)
    assert [s.t_s for s, _ in starts] == [T0_S + k * PERIOD_S for k in range(1, 51)]
    assert not trigger.locked and trigger.fallbacks == 50


def test_a_late_caller_gets_one_cycle_not_a_burst():
    trigger = new_trigger()
    trigger.start(T0_S)
    start = trigger.poll(T0_S + 0.0555)
    assert start.fallback and start.skipped == 4 and start.t_s == pytest.approx(T0_S + 0.05)
    assert trigger.poll(T0_S + 0.0555) is None
    play_from = sensor_arrivals(1.0, seed=4)
    trigger = new_trigger()
    play(trigger, play_from, 1.0)
    start = trigger.poll(trigger.deadline + 3.5 * PERIOD_S)
    assert start.fallback and start.skipped == 3 and trigger.poll(start.t_s) is None


def test_a_frame_long_after_an_unpolled_deadline_serves_the_passed_slots():
    trigger = new_trigger()
    play(trigger, sensor_arrivals(0.5, seed=6), 0.5)
    skipped = trigger.skipped
    # the caller did not poll: the frame lands three periods on; the passed slots are skipped
    t = trigger.expected_arrival_s + 3 * PERIOD_S - FRAME_OFFSETS_S[IMU_RATE]
    assert trigger.on_frame(STRUT_POS, t) is None
    assert trigger.skipped == skipped + 3


def test_the_same_arrivals_give_bit_identical_decisions():
    arrivals = sensor_arrivals(2.0, ppm=100.0, jitter_s=0.5e-3, seed=21, drop={(40, IMU_RATE)},
                               outage=(1.0, 1.1))
    first = play(new_trigger(), arrivals, 2.0)
    second = play(new_trigger(), arrivals, 2.0)
    assert first == second


def test_describe_and_status_report_lock_phase_error_and_fallbacks():
    trigger = new_trigger()
    play(trigger, sensor_arrivals(1.0, seed=8, drop={(50, STRUT_POS)}), 1.0)
    text = trigger.describe()
    assert "locked" in text and "1 fallback(s)" in text and "phase error" in text
    status = trigger.status()
    assert status["locked"] is True and status["fallbacks"] == 1


@pytest.mark.parametrize("kwargs", [dict(period_s=0.0, tolerance_s=0.001),
                                    dict(period_s=0.01, tolerance_s=0.006),
                                    dict(period_s=0.01, tolerance_s=-0.001),
                                    dict(period_s=0.01, tolerance_s=0.001, set_ids=())])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(ValueError):
        SensorTrigger(**kwargs)


def test_deadline_needs_a_start():
    with pytest.raises(RuntimeError):
        _ = new_trigger().deadline


def test_the_tolerance_is_configured_and_checked_against_the_period():
    from firmware_py.config import ConfigError, load_config
    assert load_config().runtime.sensor_tolerance_ms == pytest.approx(TOLERANCE_S * 1e3)
    with pytest.raises(ConfigError, match="runtime.sensor_tolerance_ms"):
        load_config(overrides={"runtime": {"sensor_tolerance_ms": 5.0}})


def test_scattered_late_sets_unlock_but_never_throw_the_schedule_about():
    # a stalled sender: every third set 3 to 4.5 ms late, the others on time
    arrivals = sensor_arrivals(3.0, jitter_s=0.2e-3, seed=23)
    delays = np.random.default_rng(29).uniform(3e-3, 4.5e-3, len(arrivals))
    scattered = sorted((t + (delays[i] if n % 3 == 0 and T0_S + 1.0 < t < T0_S + 2.0 else 0.0), f, n)
                       for i, (t, f, n) in enumerate(arrivals))
    trigger = new_trigger()
    starts = play(trigger, scattered, 3.0)
    # one cycle per instant: no schedule shift adds or drops one
    assert len(starts) == len(last_arrival_by_instant(arrivals))
    # the on-time sets still start their cycles on completion, the late ones at the fallback
    during = [s for s, _ in starts if T0_S + 1.0 < s.t_s < T0_S + 2.0]
    assert sum(not s.fallback for s in during) >= 0.6 * len(during)
    assert trigger.locked and trigger.period_s == pytest.approx(PERIOD_S, rel=100e-6)


def test_consecutive_scattered_outliers_unlock_without_a_capture():
    trigger = new_trigger()
    trigger.start(T0_S)
    t = T0_S + 0.003
    for n in range(12):                                    # locked on a clean schedule
        for frame_id, offset in FRAME_OFFSETS_S.items():
            trigger.on_frame(frame_id, t + n * PERIOD_S + offset)
    assert trigger.locked
    phase_before = trigger.expected_arrival_s
    for j, late in enumerate((2e-3, 4.5e-3, 1.5e-3)):     # three slots late, each differently
        n = 12 + j
        assert trigger.poll(t + n * PERIOD_S + late) is not None
        trigger.on_frame(STRUT_POS, t + n * PERIOD_S + late)
    assert not trigger.locked and trigger.locks_lost == 1
    # the phase moved by the clamped acquisition steps only, not by a re-seed
    assert abs(trigger.expected_arrival_s - 3 * PERIOD_S - phase_before) < 3 * 1e-3 * 0.3 + 1e-4

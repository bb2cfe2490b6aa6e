"""Triggers: grid semantics, drift-free deadlines, overrun skipping, identical decisions."""
from __future__ import annotations

import gc

import numpy as np
import pytest

from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import ClockTrigger, FrameTrigger, _first_grid_index_after
from test_runtime_support import PERIOD_S, ScriptedLaw, SensorStream, make_config


class RecordingCore:
    def __init__(self):
        self.events = []

    def on_frame(self, frame_id, data, timestamp, is_extended=False, is_error_frame=False,
                 is_remote=False):
        self.events.append(("frame", timestamp))

    def cycle(self, t_s, lateness_s=0.0, overrun=False, missed_cycles=None):
        self.events.append(("cycle", t_s, lateness_s, overrun, missed_cycles))
        return [(t_s, lateness_s)]


class FakeClock:
    """Monotonic time that only moves when slept on; ``oversleep(dt)`` models a late wake-up."""

    def __init__(self, t0=1000.0, oversleep=lambda dt: 0.0):
        self.t = t0
        self.oversleep = oversleep
        self.sleeps = 0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.sleeps += 1
        self.t += dt + self.oversleep(dt)


@pytest.mark.parametrize("t", [0.0, 0.002, 0.01, 0.03, 0.07, 0.1, 1.23, 12345.6789])
def test_first_grid_index_is_strictly_after(t):
    k = _first_grid_index_after(t, PERIOD_S)
    assert k * PERIOD_S > t >= (k - 1) * PERIOD_S


def test_frame_trigger_runs_due_cycles_before_the_frame_on_an_integer_grid():
    core = RecordingCore()
    trig = FrameTrigger(core, PERIOD_S)
    assert trig.feed(1, b"", 0.0123) == []                 # first frame: no cycle yet
    assert trig.next_cycle_time == pytest.approx(0.02)
    out = trig.feed(1, b"", 0.0555)                        # T = 0.02, 0.03, 0.04, 0.05 due
    assert [t for t, _ in out] == [2 * PERIOD_S, 3 * PERIOD_S, 4 * PERIOD_S, 5 * PERIOD_S]
    assert core.events[-1] == ("frame", 0.0555)            # the frame after its cycles
    out = trig.advance_to(100.0)
    times = [t for t, _ in out]
    # Cycle times are k * period, exactly (no accumulated sum): 6 ... 10000.
    assert times[0] == 6 * PERIOD_S and times[-1] == 10000 * PERIOD_S
    assert all(t == k * PERIOD_S for k, t in zip(range(6, 10001), times))


def test_frame_trigger_advance_first_anchors_the_grid():
    trig = FrameTrigger(RecordingCore(), PERIOD_S)
    assert trig.advance_to(5.0) == []
    assert trig.next_cycle_time == pytest.approx(5.01)


def test_clock_trigger_is_drift_free_with_jittery_sleep():
    rng = np.random.default_rng(7)
    clock = FakeClock(oversleep=lambda dt: float(rng.uniform(0.0, 0.004)))
    core = RecordingCore()
    trig = ClockTrigger(core, PERIOD_S, clock=clock, sleep=clock.sleep)
    trig.start()
    results = [trig.step() for _ in range(5000)]
    # Deadlines stay on t0 + k * period however late each wake-up was.
    assert [t for t, _ in results] == [trig.t0 + k * PERIOD_S for k in range(1, 5001)]
    lateness = [frames[0][1] for _, frames in results]
    assert max(lateness) < 0.004 + 1e-9 and min(lateness) >= 0.0
    assert trig.overruns == 0
    # The lateness handed to the core is the honest wake-up delay.
    assert all(ev[2] == pytest.approx(late) for ev, late in zip(
        [e for e in core.events if e[0] == "cycle"], lateness))


def test_clock_trigger_skips_overrun_cycles_without_a_burst():
    clock = FakeClock()
    core = RecordingCore()
    trig = ClockTrigger(core, PERIOD_S, clock=clock, sleep=clock.sleep)
    trig.start()
    for _ in range(10):
        trig.step()
    # A 35 ms stall inside the idle part of cycle 11.
    stalled = trig.step(idle=lambda deadline: setattr(clock, "t", deadline + 0.035))
    t_stalled, frames = stalled
    # Deadlines 11, 12, 13 missed; the cycle of the current slot (14) runs once, now.
    assert t_stalled == pytest.approx(trig.t0 + 14 * PERIOD_S)
    assert clock.t - t_stalled < PERIOD_S
    cycle_event = core.events[-1]
    assert cycle_event[3] is True and cycle_event[4] == 3
    assert cycle_event[2] == pytest.approx(0.035)          # lateness against the missed deadline
    assert trig.overruns == 3
    nxt, _ = trig.step()
    assert nxt == pytest.approx(trig.t0 + 15 * PERIOD_S)   # back on the grid, no catch-up burst
    starts = [e[1] for e in core.events if e[0] == "cycle"]
    assert all(b > a for a, b in zip(starts, starts[1:]))


def test_clock_trigger_idle_gc_and_freeze():
    clock = FakeClock()
    trig = ClockTrigger(RecordingCore(), PERIOD_S, clock=clock, sleep=clock.sleep, gc_control=True)
    enabled = gc.isenabled()
    trig.start()
    try:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        for _ in range(5):
            trig.step()
        assert trig.idle_collections == 5                  # a whole period idle each time
        trig.step(idle=lambda deadline: setattr(clock, "t", deadline - 0.001))
        trig.step(idle=None)
    finally:
        trig.stop()
    assert gc.isenabled() == enabled


def test_clock_and_frame_trigger_reach_identical_decisions():
    """Same frames, same reception times: byte-identical outputs when nothing is late."""
    cfg = make_config()
    stream_a, stream_b = SensorStream(seed=21), SensorStream(seed=21)
    core_frame = ControllerCore(cfg, control_law=ScriptedLaw())
    core_clock = ControllerCore(cfg, control_law=ScriptedLaw())
    frame_trig = FrameTrigger(core_frame, PERIOD_S)

    def script(k):
        stream_a.drop = stream_b.drop = {"IMU_ACCEL"} if 40 <= k < 45 else set()
        value = {"StrutDefl_FL": 202.0} if 80 <= k < 82 else {}
        stream_a.override = stream_b.override = value

    frame_out = []
    for k in range(150):
        script(k)
        for fid, data, t in stream_a.frames(k):
            frame_out += frame_trig.feed(fid, data, t)

    clock = FakeClock(t0=0.0)
    clock_trig = ClockTrigger(core_clock, PERIOD_S, clock=clock, sleep=clock.sleep)
    clock_trig.start(t0=(_first_grid_index_after(stream_b.phase_s, PERIOD_S) - 1) * PERIOD_S)
    pending = []
    k_next = 0

    def idle(deadline):
        nonlocal k_next
        while pending or k_next < 150:
            if not pending:
                script(k_next)
                pending.extend(stream_b.frames(k_next))
                k_next += 1
            fid, data, t = pending[0]
            if t >= deadline:
                return
            clock.t = t
            core_clock.on_frame(fid, data, t)
            pending.pop(0)

    clock_out = [clock_trig.step(idle) for _ in range(len(frame_out))]
    assert [t for t, _ in clock_out] == pytest.approx([t for t, _ in frame_out])
    assert [f for _, f in clock_out] == [f for _, f in frame_out]
    assert [(tr.from_state, tr.to_state, tr.cause) for tr in core_clock.transitions] == \
           [(tr.from_state, tr.to_state, tr.cause) for tr in core_frame.transitions]
    assert len(core_frame.transitions) >= 4


def test_frame_trigger_places_no_cycle_for_unusable_timestamps_and_restarts_after_a_clock_jump():
    from firmware_py.scheduler import CLOCK_JUMP_S, GRID_TIME_LIMIT_S

    core = RecordingCore()
    trig = FrameTrigger(core, PERIOD_S)
    for t in (float("nan"), float("inf"), -float("inf"), 2 * GRID_TIME_LIMIT_S):
        assert trig.feed(1, b"", t) == []                  # handed over, no grid
    assert trig.next_cycle_time is None and trig.unplaceable_timestamps == 4
    assert trig.feed(1, b"", 0.0123) == []
    assert [t for t, _ in trig.feed(1, b"", 0.0355)] == [2 * PERIOD_S, 3 * PERIOD_S]
    jump_to = 0.04 + CLOCK_JUMP_S + 1.0
    assert trig.feed(1, b"", jump_to) == [] and trig.clock_jumps == 1
    assert trig.next_cycle_time > jump_to >= trig.next_cycle_time - PERIOD_S
    assert sum(1 for e in core.events if e[0] == "frame") == 7

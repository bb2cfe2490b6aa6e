"""scheduler.py edge rules: unplaceable times, clock jumps, the rate keeper's overrun and GC
handling, and the real-time settings' refusal paths (all on injected clocks)."""
from __future__ import annotations

import gc
import math
import os

import pytest

from firmware_py import scheduler
from firmware_py.scheduler import (CLOCK_JUMP_S, ClockTrigger, FrameTrigger,
                                   _first_grid_index_after, apply_realtime)


class RecordingCore:
    def __init__(self):
        self.cycles = []
        self.frames = []

    def cycle(self, t_s, **kwargs):
        self.cycles.append((t_s, kwargs))
        return [(0x200, b"\0" * 8)]

    def on_frame(self, frame_id, data, t_s, is_extended=False, is_error_frame=False, is_remote=False):
        self.frames.append((frame_id, t_s, {"is_extended": is_extended,
                                            "is_error_frame": is_error_frame, "is_remote": is_remote}))


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.sleeps.append(dt)
        self.t += dt


@pytest.mark.parametrize("period", [0.01, 0.1, 0.003])
@pytest.mark.parametrize("t", [0.0, 0.01, 0.02999999, 1.7e9 + 0.005, -0.015])
def test_first_grid_index_is_the_smallest_strictly_after(period, t):
    k = _first_grid_index_after(t, period)
    assert k * period > t >= (k - 1) * period


def test_period_must_be_positive():
    with pytest.raises(ValueError, match="period_s must be positive"):
        FrameTrigger(RecordingCore(), 0.0)
    with pytest.raises(ValueError, match="period_s must be positive"):
        ClockTrigger(RecordingCore(), -1.0)


@pytest.mark.parametrize("t", [math.nan, math.inf, 2e12])
def test_unplaceable_timestamps_run_no_cycle_but_reach_the_core(t):
    core = RecordingCore()
    trigger = FrameTrigger(core, 0.01)
    assert trigger.feed(0x110, b"x", 1.0) == []
    assert trigger.feed(0x110, b"y", t) == []
    assert trigger.unplaceable_timestamps == 1
    assert core.cycles == [] and len(core.frames) == 2
    # the grid is unaffected: the next good frame runs the due cycles
    results = trigger.feed(0x110, b"z", 1.025)
    assert [t for t, _ in results] == pytest.approx([1.01, 1.02])


def test_an_unplaceable_first_timestamp_does_not_start_the_grid():
    trigger = FrameTrigger(RecordingCore(), 0.01)
    assert trigger.advance_to(-2e12) == []
    assert trigger.unplaceable_timestamps == 1 and trigger.next_cycle_time is None


def test_a_clock_jump_restarts_the_grid_instead_of_filling_it(caplog):
    core = RecordingCore()
    trigger = FrameTrigger(core, 0.01)
    trigger.feed(0x110, b"", 10.0)
    assert trigger.next_cycle_time == pytest.approx(10.01)
    assert trigger.feed(0x110, b"", 10.0 + CLOCK_JUMP_S + 5.0) == []
    assert trigger.clock_jumps == 1 and core.cycles == []
    assert "clock jump" in caplog.text
    assert trigger.next_cycle_time > 10.0 + CLOCK_JUMP_S + 5.0


def test_feed_message_passes_the_flags():
    import can

    core = RecordingCore()
    trigger = FrameTrigger(core, 0.01)
    msg = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_remote_frame=True, timestamp=3.0)
    trigger.feed_message(msg)
    assert core.frames == [(0x1ABCDE, 3.0, {"is_extended": True, "is_error_frame": False,
                                             "is_remote": True})]


def test_next_deadline_needs_start():
    with pytest.raises(RuntimeError, match="start"):
        ClockTrigger(RecordingCore(), 0.01).next_deadline


def test_clock_trigger_on_time_sleeps_to_each_deadline():
    clock = FakeClock()
    core = RecordingCore()
    trigger = ClockTrigger(core, 0.01, clock=clock, sleep=clock.sleep)
    trigger.start()
    seen = []
    for k in range(1, 4):
        t_cycle, frames = trigger.step(lambda deadline: seen.append(deadline))
        assert t_cycle == pytest.approx(100.0 + k * 0.01)
        assert frames == [(0x200, b"\0" * 8)]
    assert seen == pytest.approx([100.01, 100.02, 100.03])
    assert trigger.overruns == 0 and trigger.cycles == 3
    assert all(not kw["overrun"] and kw["missed_cycles"] is None for _, kw in core.cycles)


def test_an_overrun_skips_to_the_current_slot_and_counts_the_missed_deadlines():
    clock = FakeClock()
    core = RecordingCore()
    trigger = ClockTrigger(core, 0.01, clock=clock, sleep=clock.sleep)
    trigger.start()
    trigger.step()
    clock.t += 0.0351            # the loop stalled until 100.0451: deadlines 100.02, .03 passed
    t_cycle, _ = trigger.step()
    assert t_cycle == pytest.approx(100.04)      # the slot that contains the wake-up
    assert trigger.overruns == 2
    _, kw = core.cycles[-1]
    assert kw["overrun"] and kw["missed_cycles"] == 2
    assert kw["lateness_s"] == pytest.approx(0.0251)
    assert trigger.lateness_max_s == pytest.approx(0.0251)
    # back on the grid afterwards
    assert trigger.step()[0] == pytest.approx(100.05)


def test_gc_control_freezes_collects_in_idle_time_and_restores():
    clock = FakeClock()
    was_enabled = gc.isenabled()
    trigger = ClockTrigger(RecordingCore(), 0.01, clock=clock, sleep=clock.sleep, gc_control=True)
    try:
        trigger.start()
        assert not gc.isenabled()
        trigger.step()               # 10 ms of idle time > half a period: one gen-0 collection
        assert trigger.idle_collections == 1
        clock.t += 0.008             # only 2 ms left before the next deadline: no collection
        trigger.step()
        assert trigger.idle_collections == 1
    finally:
        trigger.stop()
    assert gc.isenabled() == was_enabled


def test_apply_realtime_reports_what_it_could_not_apply(monkeypatch, caplog):
    def refuse_affinity(pid, cpus):
        raise OSError(22, "Invalid argument")

    def refuse_priority(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setaffinity", refuse_affinity)
    monkeypatch.setattr(os, "sched_setscheduler", refuse_priority)
    warnings = apply_realtime(10, (3, 1))
    assert warnings[0].startswith("CPU affinity [1, 3] not applied")
    assert "SCHED_FIFO priority 10 not permitted" in warnings[1] and "LimitRTPRIO" in warnings[1]
    assert all(w in caplog.text for w in warnings)

    def broken_priority(pid, policy, param):
        raise OSError(38, "Function not implemented")

    monkeypatch.setattr(os, "sched_setscheduler", broken_priority)
    assert apply_realtime(10, ()) == ["SCHED_FIFO priority 10 not applied: [Errno 38] Function not implemented"]


def test_apply_realtime_success_is_silent(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: calls.append(("cpus", cpus)))
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: calls.append(
        ("fifo", policy, param.sched_priority)))
    assert apply_realtime(20, [0]) == []
    assert calls == [("cpus", {0}), ("fifo", os.SCHED_FIFO, 20)]
    assert apply_realtime(0, ()) == [] and len(calls) == 2
    assert scheduler.log.name == "firmware_py.scheduler"

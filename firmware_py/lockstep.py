"""Lockstep across processes: the controller's cycle clock counted from the plant's sensor sets.

Across processes every frame's timestamp is the *receiver's* wall-clock time, so a lockstep
plant (which waits for each DAMPER_CMD before it steps on) and a controller that runs on frame
timestamps do not share a time base. This module gives them one without touching the CAN
matrix (no extra frames, no new signals): the cycle index itself.

Contract with the plant (``python -m plant_sim run --lockstep``):

- Cycle k = 0, 1, 2, ...: the plant sends that cycle's sensor set in the fixed order
  ``SET_ORDER`` = STRUT_POS, IMU_ACCEL, IMU_RATE, SUSP_MODE_REQ, where SUSP_MODE_REQ is part of
  the set only in cycles with ``k % mode_req_every == 0`` (its DBC cycle time over the control
  period: 100 ms / 10 ms = every 10th cycle), then waits for the DAMPER_CMD of that cycle.
- The first set the controller receives is cycle 0: the controller must be listening before the
  plant sends (``hil.processes`` waits for the controller's ``READY=1``). A controller that joins
  a running plant (restarted after a crash) counts from its first set instead and learns the
  plant's SUSP_MODE_REQ cadence from the first one it hears, without a jump in its time.
- Frame i of ``SET_ORDER`` in set k carries the simulation time ``k P + sensor_phase + i *
  frame_spacing`` (exactly what ``VehiclePlant.sensor_frames`` stamps: ``plant.sensor_phase_s``
  and ``FRAME_SPACING_S`` back to back). The cycle answering set k runs at ``(k + 1) P``.

With these virtual timestamps ``LockstepTrigger`` makes exactly the ControllerCore calls that
``FrameTrigger`` makes in the in-process virtual harness (every frame of set k with its
simulation time, then ``cycle((k + 1) P)``), so for the same frames the decisions are the same.

A set is complete (its cycle runs) when

1. the frame expected last in cycle k has arrived (the order is fixed, so whatever is missing
   before it was lost); or
2. a sensor frame arrives whose position in ``SET_ORDER`` is not after the last one of the
   current set (a repeat or a step back: the next cycle has begun, the current set lost a
   frame); the new frame then opens set k + 1; or
3. the bus has been silent for ``set_timeout_s`` of wall time with a partial set pending (its
   last frame was lost and the plant is waiting for the command): ``poll(now)``.

Frames outside ``SET_ORDER`` (unknown IDs, error frames, another node's commands) go to the core
at the current simulation time and do not touch the sets. A set lost *entirely* (every frame of
one cycle) is invisible here: the count falls one behind the plant's until the next
SUSP_MODE_REQ, which arrives after a set that did not expect it and re-aligns the count on the
plant's mode-request cadence (``resyncs``). The plant, which got no command for the lost cycle,
carries on after its own timeout.
"""
from __future__ import annotations

import math
import time
from typing import Callable

from firmware_py.codec import IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ, cycle_time_s

CycleResult = tuple[float, list[tuple[int, bytes]]]

SET_ORDER = (STRUT_POS, IMU_ACCEL, IMU_RATE, SUSP_MODE_REQ)
# The sensor gateway sends a cycle's frames back to back: one 8-byte classic frame with stuffing
# takes ~0.25 ms at 500 kbit/s. Must equal plant_sim.vehicle.FRAME_SPACING_S (tested).
FRAME_SPACING_S = 0.25e-3
# Wall time a partial set may stay open before its cycle runs anyway. The plant sends a set in
# a few hundred microseconds; half a second of silence mid-set means a lost frame, not a slow
# sender (also under qemu emulation). The plant waits far longer for its command.
DEFAULT_SET_TIMEOUT_S = 0.5


def mode_request_every(period_s: float) -> int:
    """Cycles between two SUSP_MODE_REQ frames: the DBC cycle time over the control period."""
    ratio = cycle_time_s(SUSP_MODE_REQ) / period_s
    every = int(round(ratio))
    if every < 1 or not math.isclose(ratio, every, rel_tol=1e-9):
        raise ValueError(f"SUSP_MODE_REQ cycle time is not a whole number of periods of {period_s} s")
    return every


class SensorSetClock:
    """Assigns the lockstep simulation time to each sensor frame and tells when a set is complete.

    Used by ``LockstepTrigger`` (controller) and by the harness's bus listener (to write the
    capture in simulation time).
    """

    def __init__(self, period_s: float, sensor_phase_s: float, *, mode_req_every: int | None = None,
                 frame_spacing_s: float = FRAME_SPACING_S):
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.period_s = float(period_s)
        self.sensor_phase_s = float(sensor_phase_s)
        self.frame_spacing_s = float(frame_spacing_s)
        self.mode_req_every = mode_request_every(self.period_s) if mode_req_every is None else int(mode_req_every)
        self.k = 0                      # the cycle whose set is being collected
        self._last_position = -1        # position in SET_ORDER of the set's last frame; -1: empty
        self._seen: set[int] = set()
        self.sets_complete = 0
        self.sets_incomplete = 0        # closed with a frame missing
        self.timeout_completions = 0    # closed by rule 3
        self.resyncs = 0                # count re-aligned on SUSP_MODE_REQ
        # k modulo mode_req_every of the sets that carry SUSP_MODE_REQ: 0 by the contract until
        # the first one is heard (a controller that joined mid-run learns it then).
        self.mode_req_phase: int | None = None

    @property
    def pending(self) -> bool:
        return self._last_position >= 0

    def expected(self, k: int) -> frozenset[int]:
        ids = {STRUT_POS, IMU_ACCEL, IMU_RATE}
        if (k - (self.mode_req_phase or 0)) % self.mode_req_every == 0:
            ids.add(SUSP_MODE_REQ)
        return frozenset(ids)

    def frame_time(self, k: int, position: int) -> float:
        return k * self.period_s + self.sensor_phase_s + position * self.frame_spacing_s

    def cycle_time(self, k: int) -> float:
        """When the cycle answering set k runs."""
        return (k + 1) * self.period_s

    @property
    def now_s(self) -> float:
        """The current simulation time: the last set frame's time, or the last cycle's."""
        if self.pending:
            return self.frame_time(self.k, self._last_position)
        return self.k * self.period_s

    def accept(self, frame_id: int) -> tuple[float, int | None, int | None]:
        """A frame in ``SET_ORDER``: returns ``(t_frame, closed_before, closed_by)``, the cycle
        index of a set this frame closes before it joins the next one (rule 2) and of the set it
        completes itself (rule 1), each None when there is none."""
        position = SET_ORDER.index(frame_id)
        every = self.mode_req_every
        if (frame_id == SUSP_MODE_REQ and not self.pending and self.k > 0
                and SUSP_MODE_REQ not in self.expected(self.k - 1)):
            if self.mode_req_phase is None:
                # The first one heard, after a set that did not expect it: this side joined a
                # running plant. Its cadence is learnt; the count (this side's time) stays.
                self.mode_req_phase = (self.k - 1) % every
                return self.frame_time(self.k - 1, position), None, None
            # It belongs to the set that just closed without it: the count has slipped against
            # the plant's (a whole set lost, or a set split by silence). Re-align on the plant's
            # mode-request cadence; the nearest multiple is right for slips under half of it.
            phase = self.mode_req_phase
            aligned = phase + int(round((self.k - 1 - phase) / every)) * every
            self.k = aligned + 1
            self.resyncs += 1
            return self.frame_time(aligned, position), None, None
        if frame_id == SUSP_MODE_REQ and self.mode_req_phase is None:
            self.mode_req_phase = self.k % every
        closed_before = None
        if self.pending and position <= self._last_position:
            closed_before = self._close(complete=False)
        self._seen.add(frame_id)
        self._last_position = position
        t_frame = self.frame_time(self.k, position)
        expected = self.expected(self.k)
        closed_by = None
        if position >= max(SET_ORDER.index(i) for i in expected):
            closed_by = self._close(complete=self._seen >= expected)
        return t_frame, closed_before, closed_by

    def close_pending(self) -> int | None:
        """Rule 3: closes a partial set; returns its cycle index (None when nothing is pending)."""
        if not self.pending:
            return None
        self.timeout_completions += 1
        return self._close(complete=False)

    def _close(self, *, complete: bool) -> int:
        k = self.k
        if complete:
            self.sets_complete += 1
        else:
            self.sets_incomplete += 1
        self.k += 1
        self._seen = set()
        self._last_position = -1
        return k


class LockstepTrigger:
    """Cycles of ``core`` driven by the plant's sensor sets (see the module docstring).

    ``feed`` has FrameTrigger's signature (the frame's own timestamp is ignored: across processes
    it is only a receive time); ``poll(now)`` applies the silence rule on the injectable
    monotonic ``clock``.
    """

    def __init__(self, core, period_s: float, sensor_phase_s: float, *,
                 set_timeout_s: float = DEFAULT_SET_TIMEOUT_S, mode_req_every: int | None = None,
                 clock: Callable[[], float] = time.monotonic):
        if not set_timeout_s > 0:
            raise ValueError(f"set_timeout_s must be positive, got {set_timeout_s}")
        self.core = core
        self.sets = SensorSetClock(period_s, sensor_phase_s, mode_req_every=mode_req_every)
        self.period_s = self.sets.period_s
        self.set_timeout_s = float(set_timeout_s)
        self.clock = clock
        self.lateness_max_s = 0.0        # cycles run at their nominal simulation times
        self._last_frame_wall: float | None = None

    @classmethod
    def from_config(cls, core, config, **kwargs) -> "LockstepTrigger":
        return cls(core, config.runtime.period_s, config.plant.sensor_phase_s, **kwargs)

    @property
    def now_s(self) -> float:
        return self.sets.now_s

    def _run(self, k: int) -> CycleResult:
        t_cycle = self.sets.cycle_time(k)
        return t_cycle, self.core.cycle(t_cycle)

    def feed(self, frame_id: int, data: bytes, timestamp: float | None = None, is_extended: bool = False,
             is_error_frame: bool = False, is_remote: bool = False) -> list[CycleResult]:
        in_set = (frame_id in SET_ORDER and not (is_extended or is_error_frame or is_remote))
        if not in_set:
            self.core.on_frame(frame_id, data, self.sets.now_s, is_extended=is_extended,
                               is_error_frame=is_error_frame, is_remote=is_remote)
            return []
        self._last_frame_wall = self.clock()
        t_frame, closed_before, closed_by = self.sets.accept(frame_id)
        out = []
        if closed_before is not None:      # runs before the frame that opened the next set
            out.append(self._run(closed_before))
        self.core.on_frame(frame_id, data, t_frame)
        if closed_by is not None:
            out.append(self._run(closed_by))
        return out

    def feed_message(self, msg) -> list[CycleResult]:
        return self.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp,
                         is_extended=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                         is_remote=msg.is_remote_frame)

    def poll(self, now: float | None = None) -> list[CycleResult]:
        """Rule 3: runs a partial set's cycle once the bus has been silent for set_timeout_s."""
        if not self.sets.pending or self._last_frame_wall is None:
            return []
        now = self.clock() if now is None else now
        if now - self._last_frame_wall < self.set_timeout_s:
            return []
        k = self.sets.close_pending()
        return [] if k is None else [self._run(k)]

    def describe(self) -> str:
        s = self.sets
        return (f"lockstep sets: {s.sets_complete} complete, {s.sets_incomplete} with a frame missing "
                f"({s.timeout_completions} closed by silence), {s.resyncs} re-alignments")

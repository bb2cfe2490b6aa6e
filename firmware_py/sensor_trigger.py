"""Sensor-synchronous cycle trigger: a cycle starts when the sampling instant's sensor set is
complete, with a tracked clock deadline as the fallback.

Pure decisions: the trigger reads no clock and does no I/O. It is fed frame arrival times
(``on_frame``) and the current time (``poll``) and answers when a cycle starts (``CycleStart``)
and until when the caller may wait (``deadline``).

What identifies a sampling instant: the CAN matrix gives each frame its own E2E alive counter
(per frame, not shared across STRUT_POS/IMU_ACCEL/IMU_RATE, and not specified to be aligned)
and no timestamp signal, so nothing in the payload names the instant. The set is therefore
identified by arrival: the sensor schedule is tracked as *slots*, one per sensor period, and a
frame belongs to the slot whose predicted first arrival is nearest (within half a period).
A frame of a slot already served (a late frame, a duplicate) completes nothing.

The schedule tracker is an alpha-beta filter (a second-order PLL) on the arrival of each slot's
first frame: it follows the sensor ECU's clock drift (period) and phase, so the fallback
deadline, ``predicted first arrival + expected set spread + tolerance``, sits just after the
expected arrival instead of a period later. Before the first frame, and while the bus is
silent, the deadline free-runs on the tracked period (a clock trigger), so supervision still
sees every cycle and judges the missing frames.

Lock: ``lock_sets`` consecutive slots whose first arrival is within ``lock_threshold_s`` of the
prediction. Lost after ``unlock_missing`` consecutive slots without any frame (an outage) or
``unlock_outliers`` consecutive slots beyond the threshold; when those agree with each other
(within twice the threshold: a phase step; a stalled sender scatters its errors instead) they
re-seed the phase to the last arrival (capture), keeping the period. While locked, a single outlier moves
the phase and the period no more than an arrival at the threshold would (a symmetric clamp: a
one-sided cut would bias the period, late frames being common and early ones rare); while not
locked, the phase follows with the faster acquisition gain (clamped alike) and the period is
left alone.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.codec import IMU_ACCEL, IMU_RATE, STRUT_POS

SENSOR_SET = (STRUT_POS, IMU_ACCEL, IMU_RATE)

# Gains of the schedule tracker. alpha 0.05 averages the +-0.5 ms frame jitter down to about
# 0.05 ms of phase noise. beta well below the critically damped alpha^2 / (2 - alpha): the
# period estimate must resolve 100 ppm (1 us per period) under 0.3 ms rms jitter, so it
# averages over ~2 s; a drift is followed with zero steady-state phase error all the same.
PHASE_GAIN = 0.05
PERIOD_GAIN = 3.0e-4
# While not locked the phase follows faster (acquisition), re-seeded only by consecutive
# outliers: a single late frame on a noisy bus must not throw the schedule about.
ACQUIRE_GAIN = 0.3
# The tracked period never leaves nominal +- this (a clock 1 % off is a broken sensor ECU).
PERIOD_LIMIT = 0.01
SPREAD_GAIN = 0.1


@dataclass(frozen=True)
class CycleStart:
    """A decision: a cycle starts for the slot at ``t_s`` (the completing frame's arrival, or
    the fallback deadline); ``missing`` are the set's frames not received for it; ``skipped``
    the slots whose deadline passed before anyone asked (a late caller), served by none."""
    t_s: float
    fallback: bool
    missing: tuple[int, ...] = ()
    skipped: int = 0


class SensorTrigger:
    """Decides cycle starts from sensor frame arrivals; see the module text."""

    def __init__(self, period_s: float, tolerance_s: float, *, set_ids=SENSOR_SET,
                 lock_threshold_s: float = 1.0e-3, lock_sets: int = 8, unlock_missing: int = 3,
                 unlock_outliers: int = 3):
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        if not 0 <= tolerance_s < period_s / 2:
            raise ValueError(f"tolerance_s must be in [0, period/2), got {tolerance_s}")
        if not set_ids:
            raise ValueError("set_ids must name at least one frame")
        self.nominal_period_s = float(period_s)
        self.tolerance_s = float(tolerance_s)
        self.set_ids = frozenset(set_ids)
        self.lock_threshold_s = lock_threshold_s
        self.lock_sets = lock_sets
        self.unlock_missing = unlock_missing
        self.unlock_outliers = unlock_outliers
        self.period_s = float(period_s)        # tracked sensor period
        self._phase: float | None = None       # predicted first arrival of the open slot
        self._clock_origin: float | None = None
        self._clock_k = 1
        self._spread = 0.0                     # expected first-to-last arrival within a set
        self._received: set[int] = set()
        self._first: float | None = None       # first arrival in the open slot
        self._served_unmeasured = False        # the previous slot was served with no frame
        self._good_run = 0
        self._missing_run = 0
        self._outliers: list[float] = []     # the consecutive errors beyond the threshold
        self.locked = False
        self.phase_error_s = 0.0               # last slot: first arrival - prediction
        self.phase_error_max_s = 0.0           # worst |error| while locked
        self.cycles = 0
        self.sensor_cycles = 0
        self.fallbacks = 0
        self.skipped = 0
        self.duplicates = 0
        self.late_frames = 0
        self.locks_acquired = 0
        self.locks_lost = 0

    # -- the caller's questions ----------------------------------------------------------------
    def start(self, t_s: float) -> None:
        """Before any frame: the first fallback is one period after ``t_s``."""
        self._clock_origin = t_s
        self._clock_k = 1

    @property
    def deadline(self) -> float:
        """The latest start of the next cycle: wait for frames until then, then ``poll``."""
        if self._phase is None:
            if self._clock_origin is None:
                raise RuntimeError("SensorTrigger.start() was not called")
            return self._clock_origin + self._clock_k * self.period_s
        return self._phase + self._spread + self.tolerance_s

    @property
    def expected_arrival_s(self) -> float | None:
        """Predicted arrival of the open slot's complete set (None before the first frame)."""
        return None if self._phase is None else self._phase + self._spread

    def poll(self, now_s: float) -> CycleStart | None:
        """The fallback: a cycle at the deadline if ``now_s`` reached it, else None. Deadlines
        passed long ago are skipped (counted), never a burst of catch-up cycles."""
        deadline = self.deadline
        if not now_s >= deadline:
            return None
        skipped = 0
        if self._phase is None:
            skipped = int(math.floor((now_s - deadline) / self.period_s))
            self._clock_k += skipped
            deadline = self.deadline
            self._clock_k += 1
        else:
            while now_s >= deadline + self.period_s:
                self._serve(self._first)
                skipped += 1
                deadline = self.deadline
        self.skipped += skipped
        missing = tuple(sorted(self.set_ids - self._received))
        if self._phase is not None:
            self._serve(self._first)
        self.cycles += 1
        self.fallbacks += 1
        return CycleStart(deadline, True, missing, skipped)

    def on_frame(self, frame_id: int, t_s: float) -> CycleStart | None:
        """A frame arrived at ``t_s``: a CycleStart when it completes its slot's set.

        Call ``poll(t_s)`` first (and run the fallback it returns before handing the frame to
        the core); a deadline passed meanwhile is served here without a cycle and counted as
        skipped."""
        if frame_id not in self.set_ids or not math.isfinite(t_s):
            return None
        if self._phase is None:
            self._phase = t_s                   # the schedule starts with the first frame
        while t_s >= self._phase + self.period_s / 2:
            # beyond the open slot's half period: that slot passed unserved
            self._serve(self._first)
            self.skipped += 1
        offset = t_s - self._phase
        if offset < -self.period_s / 2:
            self._late_frame(t_s)
            return None
        if frame_id in self._received:
            self.duplicates += 1
            return None
        if self._first is None:
            self._first = t_s
        self._received.add(frame_id)
        if self._received != self.set_ids:
            return None
        spread = min(max(t_s - self._first, 0.0), self.period_s / 2 - self.tolerance_s)
        self._spread += SPREAD_GAIN * (spread - self._spread)
        self._serve(self._first)
        self.cycles += 1
        self.sensor_cycles += 1
        return CycleStart(t_s, False)

    def describe(self) -> str:
        return (f"sensor-synchronous, {'locked' if self.locked else 'not locked'}, "
                f"phase error {self.phase_error_s * 1e3:+.3f} ms "
                f"(worst {self.phase_error_max_s * 1e3:.3f} ms while locked), "
                f"period {self.period_s * 1e3:.5f} ms, {self.sensor_cycles} on the sensor set, "
                f"{self.fallbacks} fallback(s), {self.skipped} skipped, "
                f"{self.locks_acquired} lock(s) acquired, {self.locks_lost} lost, "
                f"{self.late_frames} late and {self.duplicates} duplicate frame(s)")

    def status(self) -> dict:
        """The scalars a monitor shows."""
        return {"locked": self.locked, "phase_error_ms": round(self.phase_error_s * 1e3, 4),
                "period_ms": round(self.period_s * 1e3, 6), "fallbacks": self.fallbacks,
                "sensor_cycles": self.sensor_cycles, "locks_lost": self.locks_lost}

    # -- the schedule --------------------------------------------------------------------------
    def _late_frame(self, t_s: float) -> None:
        """A frame of the slot served last: no cycle; still a phase measurement when that slot
        had no frame before (served by the fallback), so a late schedule pulls the tracker."""
        self.late_frames += 1
        if self._served_unmeasured:
            self._served_unmeasured = False
            self._missing_run = 0
            self._track(t_s - (self._phase - self.period_s))

    def _serve(self, first: float | None) -> None:
        """Closes the open slot (with its first arrival, None: no frame) and predicts the next."""
        self._received = set()
        self._first = None
        self._phase += self.period_s
        self._served_unmeasured = first is None
        if first is None:
            self._missing_run += 1
            self._good_run = 0
            if self.locked and self._missing_run >= self.unlock_missing:
                self._unlock()
            return
        self._missing_run = 0
        self._track(first - (self._phase - self.period_s))

    def _track(self, error: float) -> None:
        """One phase measurement (arrival - prediction) into the alpha-beta tracker."""
        self.phase_error_s = error
        threshold = self.lock_threshold_s
        clamped = min(max(error, -threshold), threshold)
        if abs(error) > threshold:
            self._good_run = 0
            outliers = self._outliers
            outliers.append(error)
            del outliers[:-self.unlock_outliers]
            if len(outliers) == self.unlock_outliers:
                if self.locked:
                    self._unlock()
                # a phase step moves every arrival alike; a stalled sender scatters them
                if max(outliers) - min(outliers) <= 2 * threshold:
                    self._outliers = []
                    self._phase += error        # capture: re-seed the phase, keep the period
                    return
        else:
            self._outliers = []
            self._good_run += 1
        if not self.locked:
            self._phase += ACQUIRE_GAIN * clamped
            if self._good_run >= self.lock_sets:
                self.locked = True
                self.locks_acquired += 1
            return
        self.phase_error_max_s = max(self.phase_error_max_s, abs(error))
        self._phase += PHASE_GAIN * clamped
        limit = PERIOD_LIMIT * self.nominal_period_s
        self.period_s = min(max(self.period_s + PERIOD_GAIN * clamped, self.nominal_period_s - limit),
                            self.nominal_period_s + limit)

    def _unlock(self) -> None:
        self.locked = False
        self.locks_lost += 1
        self._good_run = 0

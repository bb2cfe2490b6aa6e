"""Receive-side supervision: E2E, deadlines and signal plausibility of the frames SUSP receives.

Everything here works on the timestamps it is given (frame reception times and cycle times in one
clock domain), never on a clock of its own, so a replay or a lockstep simulation reaches exactly
the decisions the real-time loop reaches.

Validity with recovery debounce: an input (a frame's deadline, a frame's E2E window, one signal's
plausibility) goes invalid at once when its fault is seen and becomes valid again only after it
has been fault-free for ``supervision.recovery_debounce_s``. Inputs that were never received are
*unavailable*, not faulted: the controller stays in INIT without a debounce.

Plausibility of one signal sample (first failing check wins):
- saturation: the raw value is within ``saturation_margin_lsb`` of the signal's DBC limits
  (a sensor pinned at its end of scale),
- range: ``|physical| >`` the configured plausible limit,
- rate: change from the previous accepted sample of the same frame, divided by the sender time
  between the two (E2E counter difference x DBC cycle time, not the jittery reception times),
  above the physically possible rate,
- stuck: the raw value bit-identical for ``stuck_cycles`` samples while at least one other
  supervised signal moved by ``stuck_motion_min`` raw LSB since the run began (a vehicle at rest
  with all sensors frozen is not a stuck sensor).
"""
from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

from firmware_py.codec import (IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ, COUNTER_MODULO,
                               E2EReceiver, E2EStatus, load_database, message_codecs,
                               received_frame_ids)

STRUT_SIGNALS = ("StrutDefl_FL", "StrutDefl_FR", "StrutDefl_RL", "StrutDefl_RR")
ACCEL_SIGNALS = ("AccelX", "AccelY", "AccelZ")
RATE_SIGNALS = ("RollRate", "PitchRate", "YawRate")
ESSENTIAL_FRAMES = (STRUT_POS, IMU_ACCEL, IMU_RATE)
# Floating point cycle times (k * period) minus reception times must not turn "exactly three
# cycles" into "more than three cycles".
DEADLINE_TOLERANCE_S = 1e-6
# Logged samples after which every waiting run is checked and the motion log starts afresh
# (bounds its memory whatever stuck_cycles is).
_MOTION_LOG_MAX = 256


class PlausibilityFault(enum.Enum):
    SATURATION = "saturation"
    RANGE = "range"
    RATE = "rate"
    STUCK = "stuck"


_SATURATION, _RANGE, _RATE, _STUCK = (PlausibilityFault.SATURATION, PlausibilityFault.RANGE,
                                      PlausibilityFault.RATE, PlausibilityFault.STUCK)


_OK = E2EStatus.OK
_INITIAL = E2EStatus.INITIAL


class DebouncedValidity:
    """Invalid at once on a fault; valid again after ``debounce_s`` without one."""

    __slots__ = ("debounce_s", "ok_now", "last_fault_t")

    def __init__(self, debounce_s: float):
        self.debounce_s = debounce_s
        self.ok_now = True
        self.last_fault_t = -math.inf

    def fault(self, t_s: float) -> None:
        self.ok_now = False
        if t_s > self.last_fault_t:
            self.last_fault_t = t_s

    def clear(self) -> None:
        self.ok_now = True

    def valid(self, t_s: float) -> bool:
        # The tolerance keeps "exactly debounce_s later" from failing on float grid times.
        return self.ok_now and (t_s - self.last_fault_t) >= self.debounce_s - DEADLINE_TOLERANCE_S


# Monitors are compared by identity (``eq=False``): two signals with equal state are still two
# signals, and a field-by-field __eq__ would cost microseconds on the hot path.
@dataclass(slots=True, eq=False)
class SignalMonitor:
    """Plausibility state of one received signal."""
    name: str
    frame_id: int
    index: int                 # position in Supervisor.raw (all supervised signals)
    scale: float
    offset: float
    raw_min: int
    raw_max: int
    limit: float               # plausible |physical| (DBC units)
    rate_max: float            # plausible |d physical / dt| (DBC units per s)
    stuck_checked: bool
    validity: DebouncedValidity
    raw: int | None = None
    physical: float = 0.0
    last_plausible: float = 0.0
    fault: PlausibilityFault | None = None
    same_count: int = 0
    run_reference: list = field(default_factory=list)   # all raws when the current run began
    checked_upto: int = 0      # motion-log position from which the current run is not checked
    others_moved: bool = False
    field_index: int = 0       # position in the frame's decoded raw tuple (DBC signal order)
    saturation_low: int = 0    # raw <= this, or >= saturation_high: saturated (margin included)
    saturation_high: int = 0
    changed: bool = False      # the latest sample differs from the one before


@dataclass(slots=True, eq=False)
class FrameMonitor:
    """Deadline and E2E window of one received frame ID."""
    frame_id: int
    name: str
    cycle_s: float
    timeout_s: float
    deadline: DebouncedValidity
    e2e: DebouncedValidity
    window: deque
    window_errors: int = 0
    last_accepted_t: float | None = None
    last_counter: int | None = None
    lost: bool = False
    loss_events: int = 0
    accepted: int = 0
    rejected: int = 0
    implausible: bool = False   # a signal of the latest accepted sample has a plausibility fault

    @property
    def available(self) -> bool:
        return self.last_accepted_t is not None


class Supervisor:
    """E2E check, deadlines and plausibility of the frames received by SUSP."""

    def __init__(self, config, db=None):
        sup = config.supervision
        self.config = sup
        self.db = db or load_database()
        self.e2e = E2EReceiver()
        self.received_ids = received_frame_ids(self.db)
        # Time of the latest deadline check (the controller's cycle clock); bounds how far in the
        # future a frame's timestamp may claim to be, so a bogus stamp cannot keep data fresh.
        self._deadline_t: float | None = None
        self.bad_timestamps = 0
        self.frames: dict[int, FrameMonitor] = {}
        for frame_id in sorted(self.received_ids):
            msg = self.db.get_message_by_frame_id(frame_id)
            cycle = msg.cycle_time / 1000.0
            self.frames[frame_id] = FrameMonitor(
                frame_id=frame_id, name=msg.name, cycle_s=cycle,
                timeout_s=sup.timeout_cycles * cycle,
                deadline=DebouncedValidity(sup.recovery_debounce_s),
                e2e=DebouncedValidity(sup.recovery_debounce_s),
                window=deque(maxlen=sup.e2e_window_frames))
        limits = {}
        for name in STRUT_SIGNALS:
            limits[name] = (sup.strut_defl_limit_mm, sup.strut_rate_max_mm_per_s)
        for name in ACCEL_SIGNALS:
            limits[name] = (sup.accel_limit_m_per_s2, sup.accel_rate_max_m_per_s3)
        for name in RATE_SIGNALS:
            limits[name] = (sup.gyro_limit_rad_per_s, sup.gyro_rate_max_rad_per_s2)
        self.signals: dict[str, SignalMonitor] = {}
        self._by_frame: dict[int, list[SignalMonitor]] = {}
        self._messages = {}
        # Decoding with the codecs generated from the DBC (codec.MessageCodec): raw integers.
        self.codecs = message_codecs(self.db)
        for frame_id in ESSENTIAL_FRAMES:
            msg = self.db.get_message_by_frame_id(frame_id)
            self._messages[frame_id] = msg
            monitors = []
            for field_index, sig in enumerate(msg.signals):
                if sig.name not in limits:
                    continue
                limit, rate_max = limits[sig.name]
                raw_min = round((sig.minimum - sig.offset) / sig.scale)
                raw_max = round((sig.maximum - sig.offset) / sig.scale)
                monitor = SignalMonitor(
                    name=sig.name, frame_id=frame_id, index=len(self.signals),
                    scale=float(sig.scale), offset=float(sig.offset),
                    raw_min=raw_min, raw_max=raw_max,
                    limit=limit, rate_max=rate_max,
                    stuck_checked=sig.name in sup.stuck_signals,
                    validity=DebouncedValidity(sup.recovery_debounce_s),
                    field_index=field_index,
                    saturation_low=raw_min + sup.saturation_margin_lsb,
                    saturation_high=raw_max - sup.saturation_margin_lsb)
                self.signals[sig.name] = monitor
                monitors.append(monitor)
            self._by_frame[frame_id] = monitors
        # Per frame: (monitor, field index, index in raw, scale, offset, saturation low/high,
        # limit, rate_max), the constants _check_samples needs, resolved once.
        self._checks_by_frame = {
            frame_id: tuple((m, m.field_index, m.index, m.scale, m.offset, m.saturation_low,
                             m.saturation_high, m.limit, m.rate_max) for m in monitors)
            for frame_id, monitors in self._by_frame.items()}
        self._stuck_checked = [m for m in self.signals.values() if m.stuck_checked]
        # Every frame that changed a raw since the log was last cleared: (fields, raws), where
        # fields are the (field index, index in raw, monitor) of the frame's supervised signals.
        # A run is checked against it only when it is long enough to be judged stuck.
        self._motion_log: list[tuple] = []
        self._motion_log_base = 0      # log position of _motion_log[0]
        self._motion_fields = {frame_id: tuple((m.field_index, m.index, m) for m in monitors)
                               for frame_id, monitors in self._by_frame.items()}
        # Whether the latest sensor frame's samples had any plausibility fault.
        self.sample_faults = False
        self.raw: list[int | None] = [None] * len(self.signals)
        self.mode_msg = self.db.get_message_by_frame_id(SUSP_MODE_REQ)
        self._mode_codec = self.codecs[SUSP_MODE_REQ]
        self._mode_field = self._mode_codec.signal_names.index("ModeReq")
        self.mode_req_raw: int | None = None
        self.plausibility_counts: dict[tuple[str, str], int] = {}
        self._e2e_errors_max = sup.e2e_errors_max
        self._stuck_cycles = sup.stuck_cycles
        self._stuck_motion_min = sup.stuck_motion_min

    # ----------------------------------------------------------------------------------------
    # reception
    # ----------------------------------------------------------------------------------------
    def on_frame(self, frame_id: int, data: bytes, timestamp: float) -> E2EStatus:
        """A standard data frame with an ID SUSP receives; returns the E2E verdict."""
        frame = self.frames[frame_id]
        if not math.isfinite(timestamp):
            # A frame without a usable time can neither refresh a deadline nor form a rate.
            self.bad_timestamps += 1
            frame.rejected += 1
            return E2EStatus.WRONG_SEQUENCE
        if self._deadline_t is not None and timestamp > self._deadline_t + frame.cycle_s:
            # No genuine frame is stamped later than the cycle after the last deadline check; a
            # bogus future stamp is taken as the oldest time it could honestly have (safe side).
            timestamp = self._deadline_t
        status = self.e2e.check(frame_id, data)
        accepted = status is _OK or status is _INITIAL
        # E2E window: too many errors among the latest frames of this ID fault it.
        window = frame.window
        if len(window) == window.maxlen and window[0]:
            frame.window_errors -= 1
        window.append(not accepted)
        if not accepted:
            frame.window_errors += 1
        if frame.window_errors > self._e2e_errors_max:
            frame.e2e.fault(timestamp)
        else:
            frame.e2e.ok_now = True
        if not accepted:
            frame.rejected += 1
            return status
        frame.accepted += 1
        previous_counter = frame.last_counter
        frame.last_counter = data[1] & 0x0F
        frame.last_accepted_t = timestamp
        if frame.lost:
            frame.lost = False
            frame.deadline.clear()
        if frame_id == SUSP_MODE_REQ:
            self.mode_req_raw = self._mode_codec.decode_raw(data)[self._mode_field]
            return status
        # Sender time between this sample and the previous one of the same frame; None after a
        # (re)start, where no rate can be formed.
        dt = None
        if previous_counter is not None and status is _OK:
            gap = (frame.last_counter - previous_counter) % COUNTER_MODULO
            if gap:
                dt = gap * frame.cycle_s
        raws = self.codecs[frame_id].decode_raw(data)
        self._check_samples(frame_id, self._by_frame[frame_id], raws, dt, timestamp)
        frame.implausible = self.sample_faults
        return status

    def _check_samples(self, frame_id: int, monitors: list[SignalMonitor], raws: tuple,
                       dt: float | None, t_s: float) -> None:
        all_raws = self.raw
        any_changed = False
        faulted = False
        stuck_cycles = self._stuck_cycles
        # Samples whose verdict is not plausible yet: a fault, or a run long enough to be stuck
        # (decided after the stuck bookkeeping below). The others are settled in this loop.
        unsettled = []
        # The per-signal constants come from one precomputed tuple per frame: attribute lookups
        # on the monitors are a large part of this function's cost.
        for (m, field_index, index, scale, offset, saturation_low, saturation_high, limit,
             rate_max) in self._checks_by_frame[frame_id]:
            raw = raws[field_index]
            physical = raw * scale + offset
            previous_raw = m.raw
            previous_physical = m.physical
            m.raw = raw
            m.physical = physical
            all_raws[index] = raw
            if raw == previous_raw:
                run = m.same_count = m.same_count + 1
                m.changed = False
            else:
                run = m.same_count = 1
                m.changed = any_changed = True
            if raw <= saturation_low or raw >= saturation_high:
                m.fault = _SATURATION
                faulted = True
            elif physical > limit or -physical > limit:
                m.fault = _RANGE
                faulted = True
            # -(a - b) is exactly b - a in IEEE arithmetic: both directions of one difference
            elif dt is not None and previous_raw is not None and (
                    (step := physical - previous_physical) > (bound := rate_max * dt)
                    or -step > bound):
                m.fault = _RATE
                faulted = True
            else:
                m.fault = None
                if run < stuck_cycles:
                    m.validity.ok_now = True
                    m.last_plausible = physical
                    continue
            unsettled.append(m)
        # A frame whose raws all repeat cannot complete anybody's motion, so it is not logged:
        # a signal still waiting for motion began its run either after this frame's previous
        # sample (its snapshot holds these very raws) or before it (and that sample, with these
        # raws, is in the log already).
        if any_changed:
            log = self._motion_log
            log.append((self._motion_fields[frame_id], raws))
            # A run that begins now is checked from the next logged sample on; the runs of this
            # frame's unchanged signals go on and see this one.
            after = self._motion_log_base + len(log)
            snapshot = None
            for m in monitors:
                if m.changed:
                    if snapshot is None:
                        snapshot = list(all_raws)   # shared by this frame's new runs: only read
                    m.run_reference = snapshot
                    m.checked_upto = after
                    m.others_moved = False
            if len(log) >= _MOTION_LOG_MAX:
                for w in self._stuck_checked:
                    if w.raw is not None and not w.others_moved:
                        self._others_moved(w)
                self._motion_log_base += len(log)
                log.clear()
        for m in unsettled:
            fault = m.fault
            if fault is None:
                if m.stuck_checked and (m.others_moved or self._others_moved(m)):
                    fault = m.fault = _STUCK
                    faulted = True
                else:
                    m.validity.ok_now = True
                    m.last_plausible = m.physical
                    continue
            m.validity.fault(t_s)
            key = (m.name, fault.value)
            counts = self.plausibility_counts
            counts[key] = counts.get(key, 0) + 1
        self.sample_faults = faulted

    def _others_moved(self, s: SignalMonitor) -> bool:
        """Whether a logged sample since ``s``'s run began has a signal other than ``s`` that
        moved ``stuck_motion_min`` raw LSB from the run's snapshot; remembered per run."""
        log = self._motion_log
        base = self._motion_log_base
        ref = s.run_reference
        motion_min = self._stuck_motion_min
        for position in range(s.checked_upto - base, len(log)):
            fields, raws = log[position]
            for field_index, index, m in fields:
                if m is not s:
                    before = ref[index]
                    if before is not None:
                        moved = raws[field_index] - before
                        if moved >= motion_min or -moved >= motion_min:
                            s.others_moved = True
                            s.checked_upto = base + position + 1
                            return True
        s.checked_upto = base + len(log)
        return False

    # ----------------------------------------------------------------------------------------
    # per cycle
    # ----------------------------------------------------------------------------------------
    def monitors_of(self, frame_id: int) -> list[SignalMonitor]:
        """The supervised signals of a sensor frame (empty for SUSP_MODE_REQ)."""
        return self._by_frame.get(frame_id, [])

    def update_deadlines(self, t_s: float) -> list[FrameMonitor]:
        """Marks frames lost whose deadline expired by ``t_s``; returns the newly lost ones."""
        newly_lost = []
        self._deadline_t = t_s
        for frame in self.frames.values():
            if frame.last_accepted_t is None:
                continue
            # Written as "not fresh" so that a NaN anywhere counts as expired, never as fresh.
            if not (t_s - frame.last_accepted_t <= frame.timeout_s + DEADLINE_TOLERANCE_S):
                frame.deadline.fault(t_s)
                if not frame.lost:
                    frame.lost = True
                    frame.loss_events += 1
                    newly_lost.append(frame)
                    # The sender may restart its alive counter anywhere after an outage.
                    self.e2e.forget(frame.frame_id)
                    frame.last_counter = None
        return newly_lost

    def frame_valid(self, frame_id: int, t_s: float) -> bool:
        frame = self.frames[frame_id]
        return frame.available and frame.deadline.valid(t_s) and frame.e2e.valid(t_s)

    def e2e_error_present(self) -> bool:
        for frame in self.frames.values():
            if frame.window_errors:
                return True
        return False

    def e2e_persisting(self, frame_id: int, t_s: float) -> bool:
        return not self.frames[frame_id].e2e.valid(t_s)

    def signal_valid(self, name: str, t_s: float) -> bool:
        m = self.signals[name]
        return m.raw is not None and m.validity.valid(t_s)

    def implausible_now(self) -> list[SignalMonitor]:
        return [m for m in self.signals.values() if m.fault is not None]

    def any_implausible(self) -> bool:
        for m in self.signals.values():
            if m.fault is not None:
                return True
        return False

    def mode_request(self) -> int | None:
        """The latest accepted ModeReq raw value while SUSP_MODE_REQ is not lost, else None."""
        frame = self.frames[SUSP_MODE_REQ]
        if frame.last_accepted_t is None or frame.lost:
            return None
        return self.mode_req_raw

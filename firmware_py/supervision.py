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
- stuck: the raw value bit-identical for ``stuck_cycles`` samples while the motion that must
  move it was seen since the run began. A quantised sensor whose noise is below one LSB can
  legitimately hold one code for as long as its own axis is quiet (roll rate and lateral
  acceleration on a straight road with the same profile left and right), so motion elsewhere is
  no evidence; only motion in the signal's own direction is (its *witness*):

  - a strut: another strut moved by ``stuck_motion_min`` raw LSB, or AccelZ by
    ``stuck_body_accel_min_m_per_s2`` (a body accelerating vertically loads the struts: all four
    frozen at once, a sender repeating a stale STRUT_POS, is caught by it);
  - AccelZ: the mean strut deflection (heave) moved by ``stuck_excitation_min_mm``;
  - AccelX, PitchRate: front mean minus rear mean deflection (pitch) moved by that much;
  - AccelY, RollRate (and YawRate, if checked: yaw comes with roll when cornering): left mean
    minus right mean (roll) moved by that much.

  A change of the strut deflections is a change of the spring (and anti-roll bar) forces on the
  body, so the body's acceleration in that direction must change with it; the configuration
  argues the thresholds. A vehicle at rest with all sensors frozen is not a stuck sensor.

Bus errors (``BusErrorMonitor``): error frames are counted over ``bus_error_window_s``. Isolated
ones, normal on a vehicle bus, only raise FaultBusError for the recovery debounce; SAFE is entered
on bus-off, on error-passive (the controller's own error counters past 127), on more than
``bus_error_frames_max`` error frames within the window, and on the failures the I/O layer
reports as severe (``report``).
"""
from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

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

# Witnesses of the stuck rule: the motion that must move a signal.
WITNESS_OTHER_STRUTS, WITNESS_HEAVE, WITNESS_PITCH, WITNESS_ROLL = 0, 1, 2, 3
SIGNAL_WITNESS = {"StrutDefl_FL": WITNESS_OTHER_STRUTS, "StrutDefl_FR": WITNESS_OTHER_STRUTS,
                  "StrutDefl_RL": WITNESS_OTHER_STRUTS, "StrutDefl_RR": WITNESS_OTHER_STRUTS,
                  "AccelZ": WITNESS_HEAVE, "AccelX": WITNESS_PITCH, "PitchRate": WITNESS_PITCH,
                  "AccelY": WITNESS_ROLL, "RollRate": WITNESS_ROLL, "YawRate": WITNESS_ROLL}

# SocketCAN error frames (linux/can/error.h): error class bits in the CAN ID, details in the data.
CAN_ERR_CRTL = 0x004            # controller problems, data[1]
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100       # controller restarted (after bus-off)
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40      # recovered to error active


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
    witness: int = WITNESS_OTHER_STRUTS
    # The witness when the current run began: the four strut raws and AccelZ's (a strut; the
    # latter None until the first IMU_ACCEL), the witness sum (an IMU signal; None until the
    # first STRUT_POS)
    run_reference: object = None
    others_moved: bool = False  # the witness moved during the current run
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


class BusErrorMonitor:
    """Error frames and I/O failures, in proportion: which of them make the bus unusable.

    ``on_error_frame`` classifies a SocketCAN error frame by its error class bits;
    ``report`` takes what the I/O layer saw (send or receive failure, bus state). Times are the
    cycle times at which the controller acts on them; ``update(t)`` once per cycle.
    """

    __slots__ = ("window_s", "frames_max", "severe", "rate", "passive", "events", "reason",
                 "debounce_s", "last_error_t")

    def __init__(self, window_s: float, frames_max: int, debounce_s: float):
        self.window_s = window_s
        self.frames_max = frames_max
        self.severe = DebouncedValidity(debounce_s)    # bus-off, error-passive, severe failures
        self.rate = DebouncedValidity(debounce_s)      # too many errors within the window
        self.passive = False
        self.events: deque = deque()                   # times of the errors within the window
        self.reason = ""
        self.debounce_s = debounce_s
        self.last_error_t = -math.inf

    @staticmethod
    def classify(can_id: int, data) -> tuple[str, bool, bool]:
        """(reason, severe, recovered) of an error frame."""
        controller = data[1] if (can_id & CAN_ERR_CRTL) and len(data) > 1 else 0
        if can_id & CAN_ERR_BUSOFF:
            return "error frame (bus-off)", True, False
        if controller & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            return "error frame (error-passive)", True, False
        recovered = bool(can_id & CAN_ERR_RESTARTED or controller & CAN_ERR_CRTL_ACTIVE)
        return ("error frame (recovered)" if recovered else "error frame"), False, recovered

    def on_error_frame(self, t_s: float, can_id: int, data) -> str:
        reason, severe, recovered = self.classify(can_id, data)
        if recovered:
            # The controller says it is error-active again; what it suffered still debounces.
            self.passive = False
            return reason
        if reason.endswith("(error-passive)"):
            self.passive = True
        self.report(t_s, reason, severe)
        return reason

    def report(self, t_s: float, reason: str, severe: bool) -> None:
        self.last_error_t = max(self.last_error_t, t_s)
        if not severe:
            # a severe one is SAFE by itself: counted in the rate as well, it would hold SAFE
            # for a window longer than its own debounce
            self.events.append(t_s)
        if severe or self.passive:
            # While error-passive, every further error keeps it: a controller whose counters
            # are past 127 is back to error-active only after error-free traffic (or says so).
            self.severe.fault(t_s)
        self.reason = reason

    def update(self, t_s: float) -> None:
        events = self.events
        horizon = t_s - self.window_s
        while events and events[0] <= horizon:
            events.popleft()
        if len(events) > self.frames_max:
            self.rate.fault(t_s)
            self.reason = f"{len(events)} bus errors within {self.window_s:g} s"
        else:
            self.rate.clear()
        self.severe.clear()
        if self.passive and self.severe.valid(t_s):
            self.passive = False      # error-free for the debounce: error-active again

    def valid(self, t_s: float) -> bool:
        """False while the bus is not to be trusted (a SAFE cause)."""
        return self.severe.valid(t_s) and self.rate.valid(t_s)

    def errors_present(self, t_s: float) -> bool:
        """An error within the recovery debounce (FaultBusError), SAFE or not."""
        return t_s - self.last_error_t < self.debounce_s - DEADLINE_TOLERANCE_S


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
                    witness=SIGNAL_WITNESS[sig.name],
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
        self._strut_monitors = tuple(self.signals[n] for n in STRUT_SIGNALS)
        # _observe_witnesses takes a strut's own position among the four from its index
        assert [m.index for m in self._strut_monitors] == [0, 1, 2, 3]
        # Witness thresholds on integer sums of strut raws: heave = sum of the four (mean x 4),
        # pitch = front pair - rear pair and roll = left pair - right pair (mean difference x 2).
        strut_scale = self._strut_monitors[0].scale
        excitation = sup.stuck_excitation_min_mm / strut_scale
        self.witness_min_raw = (float(sup.stuck_motion_min), 4.0 * excitation, 2.0 * excitation,
                                2.0 * excitation)
        self._accel_z = self.signals["AccelZ"]
        self.body_accel_min_raw = sup.stuck_body_accel_min_m_per_s2 / self._accel_z.scale
        self._stuck_struts = [m for m in self._stuck_checked if m.witness == WITNESS_OTHER_STRUTS]
        self.witness_raw: list[int | None] = [None, None, None, None]   # latest sums by witness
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
        if any_changed:
            for m in monitors:
                if m.changed and m.stuck_checked:
                    self._begin_run(m)
        if frame_id == STRUT_POS:
            self._observe_witnesses()
        elif frame_id == IMU_ACCEL and self._stuck_struts:
            self._observe_body_accel()
        for m in unsettled:
            fault = m.fault
            if fault is None:
                if m.stuck_checked and m.others_moved:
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

    def _begin_run(self, m: SignalMonitor) -> None:
        m.others_moved = False
        if m.witness == WITNESS_OTHER_STRUTS:
            m.run_reference = [s.raw for s in self._strut_monitors] + [self._accel_z.raw]
        else:
            m.run_reference = self.witness_raw[m.witness]

    def _observe_witnesses(self) -> None:
        """After a STRUT_POS sample: the witness sums, and which runs they moved."""
        s0, s1, s2, s3 = (m.raw for m in self._strut_monitors)
        sums = self.witness_raw
        sums[WITNESS_HEAVE] = s0 + s1 + s2 + s3
        sums[WITNESS_PITCH] = s0 + s1 - s2 - s3
        sums[WITNESS_ROLL] = s0 + s2 - s1 - s3
        struts = (s0, s1, s2, s3)
        minimum = self.witness_min_raw
        for m in self._stuck_checked:
            if m.others_moved or m.raw is None:
                continue
            witness, ref = m.witness, m.run_reference
            if witness == WITNESS_OTHER_STRUTS:
                own = m.index
                for j in range(4):
                    if j != own and abs(struts[j] - ref[j]) >= minimum[0]:
                        m.others_moved = True
                        break
            elif ref is None:
                m.run_reference = sums[witness]
            elif abs(sums[witness] - ref) >= minimum[witness]:
                m.others_moved = True

    def _observe_body_accel(self) -> None:
        """After an IMU_ACCEL sample: which strut runs AccelZ moved."""
        z = self._accel_z.raw
        minimum = self.body_accel_min_raw
        for m in self._stuck_struts:
            if m.others_moved or m.raw is None:
                continue
            ref = m.run_reference
            if ref[4] is None:
                ref[4] = z
            elif abs(z - ref[4]) >= minimum:
                m.others_moved = True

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

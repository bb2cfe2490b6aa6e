"""The controller core: frames in, supervision, state machine, control law, frames out.

No I/O and no clock: ``on_frame`` is called for every received frame with its reception time,
``cycle(t)`` once per control period with the cycle's nominal time. Both triggers of
``firmware_py.scheduler`` (real-time clock, lockstep/replay) drive this one object, so they reach
identical decisions for identical inputs.

The parts, each in its own module: ``supervision`` (E2E, deadlines, plausibility, bus errors),
``state_machine`` (the states and their transitions), ``stats`` (counters, cycle timing),
``status`` (fault flags, the frames sent). This module orchestrates them and works out the
causes each cycle (CAN_MATRIX.md "State"):

- SAFE causes: STRUT_POS or an IMU frame lost, E2E errors persisting on one of them, AccelZ or a
  body rate implausible, two or more strut signals invalid, the bus unusable (bus-off,
  error-passive, a persistent error rate, a failed send or receive; see
  ``supervision.BusErrorMonitor``), ``supervision.overrun_safe_count`` overruns within
  ``runtime.lateness_window_s``, or the control law raising.
- DEGRADED causes: exactly one corner's strut signal invalid (that corner at the fail-safe
  current, the law allocates the other three: ``strut_valid``); AccelX or AccelY invalid (the law
  runs on zero horizontal components: the vertical from AccelZ and the attitude); the control law
  reporting its kinematics outside the map (FaultKinematics; the law's fallback output is used).

Fault flags of SUSP_STATUS: timeouts and E2E/range describe what is present now (E2E: an error
within the E2E window of any received ID; range: any signal's latest sample implausible, or an
invalid ModeReq while it is the latest one); bus error is held for the recovery debounce after the
event, overrun for ``runtime.lateness_window_s`` (the window CycleLatenessMax covers).

Mode requests: a valid ModeReq switches the mode at the next cycle. Values 4...15 and a lost
SUSP_MODE_REQ keep the current mode (a gateway hiccup must not switch the damping); both are
logged and counted. Before any ModeReq arrives the configured default (or the constructor's
``mode``) applies: CAN_MATRIX's "absent" is read as "never received". ActiveMode reports the
mode that runs in every state (State tells whether it runs), which differs from the request
only while the requested mode is unavailable:

- a mode the control law does not provide (its ``supported_modes``; a law without that attribute
  provides SKYHOOK_CG and SKYHOOK_RA), such as COMFORT_RA before its law is installed: the
  current mode keeps running and stays in ActiveMode, the state does not change, and the
  request is logged once and counted per cycle (``mode_unavailable_cycles``, internal fault
  MODE_UNAVAILABLE). A valid value is not a range fault: FaultRange stays clear. A default mode
  that is unavailable at start-up has no current mode to keep: SAFE behaviour runs.
- without the control law package (firmware_py/control/law.py) or with a law that cannot be
  built, every control mode is unavailable: the runtime runs SAFE behaviour, reports ActiveMode
  SAFE and logs why.
"""
from __future__ import annotations

import importlib
import logging

from firmware_py.codec import (DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ,
                               SUSP_STATUS, E2EStatus, FrameEncoder, load_database,
                               received_frame_ids, sent_frame_ids)
from firmware_py.state_machine import StateMachine, Transition  # noqa: F401  (re-exported)
from firmware_py.stats import OVERRUN_COUNT_MAX, CycleTiming, RuntimeStats  # noqa: F401
from firmware_py.status import (CURRENT_MAX_A, LATENESS_MAX_MS, STATUS_FAULT_SIGNALS,  # noqa: F401
                                Fault, StatusEncoder, fault_of)
from firmware_py.supervision import (ACCEL_SIGNALS, DEADLINE_TOLERANCE_S, RATE_SIGNALS,
                                     STRUT_SIGNALS, BusErrorMonitor, DebouncedValidity, Supervisor)
from firmware_py.types import CORNERS, ControllerState, ControlMode, SupervisedInputs

log = logging.getLogger("firmware_py.runtime")

_E2E_OK = E2EStatus.OK
_E2E_INITIAL = E2EStatus.INITIAL
_INIT, _ACTIVE, _DEGRADED, _SAFE = (ControllerState.INIT, ControllerState.ACTIVE,
                                    ControllerState.DEGRADED, ControllerState.SAFE)
_MODE_SAFE = ControlMode.SAFE
_MODE_BY_VALUE = {int(m): m for m in ControlMode}

(_F_STRUT_TIMEOUT, _F_IMU_TIMEOUT, _F_E2E, _F_RANGE, _F_OVERRUN, _F_BUS_ERROR, _F_KINEMATICS,
 _F_MODE_REQ_TIMEOUT, _F_MODE_UNAVAILABLE, _F_CONTROL_LAW_ERROR) = (
    int(f) for f in (Fault.STRUT_TIMEOUT, Fault.IMU_TIMEOUT, Fault.E2E, Fault.RANGE, Fault.OVERRUN,
                     Fault.BUS_ERROR, Fault.KINEMATICS, Fault.MODE_REQ_TIMEOUT,
                     Fault.MODE_UNAVAILABLE, Fault.CONTROL_LAW_ERROR))

def _load_control_law(config):
    """(law, None) or (None, reason): the control law is optional until it is installed."""
    try:
        law_module = importlib.import_module("firmware_py.control.law")
    except ImportError as exc:
        return None, f"control law not installed ({exc})"
    try:
        rcmap_module = importlib.import_module("firmware_py.kinematics.rcmap")
        rc_map = rcmap_module.RollCentreMap.load_default(config)
        return law_module.ControlLaw(config, rc_map), None
    except ImportError as exc:
        return None, f"roll-centre map module not installed ({exc})"
    except (ValueError, OSError, KeyError) as exc:
        # KinematicsError is a ValueError: a map built for another geometry is refused.
        return None, f"control law cannot be built: {exc}"


_AUTO = object()

# What a control law without a ``supported_modes`` attribute provides.
LAW_MODES_BY_DEFAULT = frozenset((ControlMode.SKYHOOK_CG, ControlMode.SKYHOOK_RA))


class ControllerCore:
    """One controller instance. ``control_law`` defaults to the installed ControlLaw (if any)."""

    def __init__(self, config, mode: ControlMode | None = None, *, control_law=_AUTO, db=None):
        self.config = config
        self.db = db or load_database()
        self.supervisor = Supervisor(config, self.db)
        self.encoder = FrameEncoder(self.db)
        self.fail_safe_current_A = float(config.damper.fail_safe_current_A)
        self.period_s = float(config.runtime.period_s)
        if control_law is _AUTO:
            self.control_law, self.law_unavailable_reason = _load_control_law(config)
        else:
            self.control_law = control_law
            self.law_unavailable_reason = None if control_law is not None else "no control law given"
        if self.control_law is None:
            log.warning("control modes unavailable: %s; running SAFE behaviour only",
                        self.law_unavailable_reason,
                        extra={"fields": {"event": "mode_unavailable",
                                          "reason": self.law_unavailable_reason}})
        self._law_observe = getattr(self.control_law, "observe", None)
        self.available_modes = frozenset({ControlMode.SAFE}) | (
            frozenset() if self.control_law is None
            else frozenset(getattr(self.control_law, "supported_modes", LAW_MODES_BY_DEFAULT)))
        self.default_mode = mode if mode is not None else ControlMode.from_cli(config.controller.default_mode)
        self.requested_mode = self.default_mode
        self.active_mode = ControlMode.SAFE
        self.active_mode = self._runnable(self.requested_mode)
        debounce = config.supervision.recovery_debounce_s
        # SAFE is held at least the debounce after it was entered, whatever the inputs' own
        # debounces say: they run from the frames' stamps, which may lie before the cycle that
        # went SAFE (a frame stamped on a cycle boundary, a backdated stamp), and the outage must
        # not be shorter than the debounce for it.
        self.state_machine = StateMachine(safe_dwell_s=debounce)
        self.faults = Fault(0)
        received = sorted(received_frame_ids(self.db))
        sent = sorted(sent_frame_ids(self.db) | {DAMPER_CMD, SUSP_STATUS})
        self.stats = RuntimeStats(frames_in=dict.fromkeys(received, 0),
                                  frames_accepted=dict.fromkeys(received, 0),
                                  frames_out=dict.fromkeys(sent, 0),
                                  state_cycles=dict.fromkeys(ControllerState, 0),
                                  e2e=self.supervisor.e2e.counters,
                                  plausibility_by_signal=self.supervisor.plausibility_counts)
        self.last_output = None
        self.last_currents_A: tuple[float, float, float, float] = (self.fail_safe_current_A,) * 4
        self.last_inputs: SupervisedInputs | None = None
        sup_cfg = config.supervision
        self.bus_errors = BusErrorMonitor(sup_cfg.bus_error_window_s, sup_cfg.bus_error_frames_max,
                                          debounce)
        self._overrun = DebouncedValidity(debounce)
        self._kinematics = DebouncedValidity(debounce)
        self._law_health = DebouncedValidity(debounce)
        self._law_error_text = ""
        # (time, reason, severe, error frame ID and data or None)
        self._pending_bus_errors: list[tuple] = []
        self.timing = CycleTiming(float(config.runtime.lateness_window_s))
        self._overrun_safe_count = sup_cfg.overrun_safe_count
        self._law_fed_previous_cycle = False
        self._last_mode_raw: int | None = None
        self._mode_req_was_present = False
        self._reported_unavailable_mode: ControlMode | None = None
        self._received_ids = self.supervisor.received_ids
        # Hot-path views of the supervisor and the status frame layout, resolved once.
        sup = self.supervisor
        self._strut_monitors = tuple(sup.signals[n] for n in STRUT_SIGNALS)
        self._imu_monitors = tuple(sup.signals[n] for n in ACCEL_SIGNALS + RATE_SIGNALS)
        # AccelX/AccelY enter the law only through the second-order terms of the vertical
        # projection: their fault degrades (fallback: vertical from AccelZ and the attitude).
        self._correction_monitors = (sup.signals["AccelX"], sup.signals["AccelY"])
        self._accel_z = sup.signals["AccelZ"]
        self._essential_imu_monitors = tuple(m for m in self._imu_monitors
                                             if m not in self._correction_monitors)
        self._accel_xy_valid = False
        self._essential_frames = tuple(sup.frames[f] for f in (STRUT_POS, IMU_ACCEL, IMU_RATE))
        self._all_frames = tuple(sup.frames.values())
        self._imu_frames = (sup.frames[IMU_ACCEL], sup.frames[IMU_RATE])
        self._strut_valid = [False, False, False, False]
        self._inputs_buffer = SupervisedInputs(t_s=0.0)
        self._fail_safe_currents = (self.fail_safe_current_A,) * 4
        self.status_encoder = StatusEncoder(self.encoder)
        if self.active_mode != self.requested_mode:
            self._report_unavailable(self.requested_mode)

    @property
    def state(self) -> ControllerState:
        return self.state_machine.state

    @property
    def transitions(self) -> list[Transition]:
        """The newest transitions (bounded: ``state_machine.TRANSITION_HISTORY``)."""
        return self.state_machine.transitions

    @property
    def transition_count(self) -> int:
        """Every transition since start, including those the bounded history dropped."""
        return self.state_machine.transition_count

    # ----------------------------------------------------------------------------------------
    # inputs
    # ----------------------------------------------------------------------------------------
    def on_frame(self, frame_id: int, data: bytes, timestamp: float, is_extended: bool = False,
                 is_error_frame: bool = False, is_remote: bool = False) -> None:
        stats = self.stats
        if is_error_frame or is_remote or is_extended or frame_id not in self._received_ids:
            if is_error_frame:
                stats.error_frames += 1
                self._pending_bus_errors.append((timestamp, "", False, (frame_id, bytes(data))))
            elif is_remote:
                stats.remote_frames += 1
            elif is_extended:
                stats.extended_frames += 1
            else:
                stats.ignored_ids[frame_id] += 1
            return
        stats.frames_in[frame_id] += 1
        # bytes, bytearray or memoryview: the supervisor copies nothing it keeps
        status = self.supervisor.on_frame(frame_id, data, timestamp)
        if status is _E2E_OK or status is _E2E_INITIAL:
            stats.frames_accepted[frame_id] += 1
            if frame_id == SUSP_MODE_REQ:
                self._on_mode_request(timestamp)
            elif self.supervisor.sample_faults:
                for m in self.supervisor.monitors_of(frame_id):
                    if m.fault is not None:
                        stats.plausibility[m.fault.value] += 1
        elif status is not E2EStatus.REPEATED and log.isEnabledFor(logging.DEBUG):
            log.debug("frame 0x%03X discarded: %s", frame_id, status.value,
                      extra={"fields": {"event": "e2e", "id": frame_id, "status": status.value}})

    def _on_mode_request(self, timestamp: float) -> None:
        raw = self.supervisor.mode_req_raw
        if raw not in ControlMode._value2member_map_:
            self.stats.mode_req_invalid += 1
            if raw != self._last_mode_raw:
                log.warning("invalid ModeReq %d ignored, keeping %s", raw, self.requested_mode.name,
                            extra={"fields": {"event": "mode_req_invalid", "t_s": timestamp,
                                              "value": raw}})
        self._last_mode_raw = raw

    def report_bus_error(self, t_s: float, reason: str, *, severe: bool = True) -> None:
        """A failure the I/O layer saw. ``severe`` (bus-off, a failed receive, a failed send):
        SAFE in the next cycle, held for the debounce; otherwise (a full transmit queue, say) it
        counts towards the bus error rate like an error frame."""
        self.stats.bus_errors[reason] += 1
        self._pending_bus_errors.append((t_s, reason, severe, None))

    # ----------------------------------------------------------------------------------------
    # cycle
    # ----------------------------------------------------------------------------------------
    def cycle(self, t_s: float, lateness_s: float = 0.0, overrun: bool = False,
              missed_cycles: int | None = None) -> list[tuple[int, bytes]]:
        """One control period at nominal time ``t_s``: returns [DAMPER_CMD, SUSP_STATUS].

        ``overrun`` marks a cycle that started more than a period late; ``missed_cycles`` is the
        number of deadlines skipped for it (default 1), which OverrunCount accumulates.
        """
        stats = self.stats
        stats.cycles += 1
        sup = self.supervisor
        self._timing(t_s, lateness_s, overrun, missed_cycles)
        if self._pending_bus_errors:
            self._take_bus_errors(t_s)
        self.bus_errors.update(t_s)

        for frame in sup.update_deadlines(t_s):
            stats.timeouts[frame.frame_id] += 1
            log.warning("%s lost (not received for %.0f ms)", frame.name, frame.timeout_s * 1000,
                        extra={"fields": {"event": "timeout", "t_s": t_s, "id": frame.frame_id}})
            if frame.frame_id == SUSP_MODE_REQ:
                stats.mode_req_lost += 1
        self._update_mode(t_s)

        strut_valid = self._strut_valid
        j = 0
        for m in self._strut_monitors:
            validity = m.validity
            # DebouncedValidity.valid, inline (the expression must stay the same float-wise)
            strut_valid[j] = (m.raw is not None and validity.ok_now
                              and (t_s - validity.last_fault_t)
                              >= validity.debounce_s - DEADLINE_TOLERANCE_S)
            j += 1
        # every essential IMU signal received and plausible now (AccelX/AccelY may be replaced)
        accel_frame, rate_frame = self._imu_frames
        imu_ok_now = not (accel_frame.last_accepted_t is None or self._accel_z.fault is not None
                          or rate_frame.last_accepted_t is None or rate_frame.implausible)
        x, y = self._correction_monitors
        self._accel_xy_valid = (x.raw is not None and x.validity.valid(t_s)
                                and y.raw is not None and y.validity.valid(t_s))
        frames_ok_now = True
        for frame in self._essential_frames:
            if frame.last_accepted_t is None or frame.lost:
                frames_ok_now = False
                break
        inputs = self._inputs(t_s, strut_valid)
        self.last_inputs = inputs

        # What the inputs say is computed once; only the law's verdicts (its health, the
        # kinematics) can change between the two decisions of this cycle.
        input_causes = self._input_causes(t_s, strut_valid)
        corner_causes = self._corner_causes(strut_valid) + self._correction_causes(t_s)
        self._decide_state(t_s, input_causes + self._law_causes(t_s),
                           corner_causes + self._kinematics_causes(t_s), strut_valid)

        # The law runs whenever its inputs are usable, whatever the state, so its filters see
        # every sample: step() where its currents are used (ACTIVE/DEGRADED with a control mode),
        # observe() elsewhere. What step() reports (kinematics, a failure) acts in this cycle.
        law_output = None
        law_fed = False
        if self.control_law is not None and frames_ok_now and imu_ok_now and sum(strut_valid) >= 3:
            uses_output = (self.active_mode is not _MODE_SAFE
                           and (self.state is _ACTIVE or self.state is _DEGRADED))
            health, kinematics = self._law_health, self._kinematics
            verdicts = (health.ok_now, health.last_fault_t, kinematics.ok_now, kinematics.last_fault_t)
            law_output, law_fed = self._run_law(inputs, t_s, uses_output)
            if law_output is not None:
                self.last_output = law_output
                if law_output.kinematics_ok:
                    kinematics.clear()
                else:
                    kinematics.fault(t_s)
            # The decision is idempotent on the same causes: it is taken again only when the law
            # changed one of its verdicts.
            if (law_output is not None or not law_fed) and verdicts != (
                    health.ok_now, health.last_fault_t, kinematics.ok_now, kinematics.last_fault_t):
                self._decide_state(t_s, input_causes + self._law_causes(t_s),
                                   corner_causes + self._kinematics_causes(t_s), strut_valid)
        self._law_fed_previous_cycle = law_fed
        if law_output is None:
            # Nobody asked the map this cycle: the kinematics verdict is unknown, not bad.
            self._kinematics.clear()
        self.faults = self._fault_flags(t_s)
        stats.state_cycles[self.state] += 1

        currents = self._currents(law_output, strut_valid)
        self.last_currents_A = currents
        return self._encode(currents)

    def safe_frames(self, t_s: float, cause: str = "shutdown") -> list[tuple[int, bytes]]:
        """Fail-safe DAMPER_CMD and a SAFE SUSP_STATUS (shutdown, fatal errors)."""
        if self.state != ControllerState.SAFE:
            self.state_machine.enter(t_s, ControllerState.SAFE, cause)
        currents = (self.fail_safe_current_A,) * 4
        self.last_currents_A = currents
        return self._encode(currents)

    # ----------------------------------------------------------------------------------------
    # helpers
    # ----------------------------------------------------------------------------------------
    def _take_bus_errors(self, t_s: float) -> None:
        # Acted on at this cycle: a fault dated before it must not shorten its debounce.
        monitor = self.bus_errors
        for t_err, reason, severe, error_frame in self._pending_bus_errors:
            t_act = max(t_err, t_s)
            if error_frame is None:
                monitor.report(t_act, reason, severe)
                continue
            reason = monitor.on_error_frame(t_act, *error_frame)
            self.stats.bus_errors[reason] += 1
            if reason != "error frame":
                log.warning("%s at t=%.3f s", reason, t_err,
                            extra={"fields": {"event": "bus_error", "t_s": t_err, "reason": reason}})
        self._pending_bus_errors.clear()

    def _timing(self, t_s, lateness_s, overrun, missed_cycles) -> None:
        timing = self.timing
        missed = timing.record(t_s, lateness_s, overrun, missed_cycles)
        if missed:
            self.stats.overruns += missed
            log.warning("overrun: cycle started %.2f ms late, %d deadline(s) skipped",
                        lateness_s * 1e3, missed,
                        extra={"fields": {"event": "overrun", "t_s": t_s, "lateness_s": lateness_s,
                                          "missed": missed}})
        limit = self._overrun_safe_count
        if limit and timing.overruns_in_window >= limit:
            self._overrun.fault(t_s)
        else:
            self._overrun.clear()

    @property
    def cycle_lateness_max_s(self) -> float:
        return self.timing.lateness_max_s

    @property
    def overrun_count(self) -> int:
        return self.timing.overrun_count

    def _runnable(self, mode: ControlMode) -> ControlMode:
        """The mode that runs for a request: the request when available, else the current mode
        (SAFE without a control law)."""
        if mode in self.available_modes:
            return mode
        if self.control_law is None:
            return ControlMode.SAFE
        return self.active_mode

    def _report_unavailable(self, mode: ControlMode) -> None:
        if self._reported_unavailable_mode != mode:
            self._reported_unavailable_mode = mode
            reason = (self.law_unavailable_reason if self.control_law is None
                      else "not provided by the installed control law")
            running = self._runnable(mode)
            log.warning("mode %s unavailable (%s): running %s", mode.cli_name, reason,
                        running.cli_name,
                        extra={"fields": {"event": "mode_unavailable", "mode": mode.name,
                                          "running": running.name, "reason": reason}})

    def _update_mode(self, t_s: float) -> None:
        raw = self.supervisor.mode_request()
        present = raw is not None
        if self._mode_req_was_present and not present:
            log.warning("SUSP_MODE_REQ lost: keeping mode %s", self.requested_mode.name,
                        extra={"fields": {"event": "mode_req_lost", "t_s": t_s}})
        self._mode_req_was_present = present
        mode = _MODE_BY_VALUE.get(raw) if present else None
        if mode is not None:
            if mode is not self.requested_mode:
                log.info("mode request %s -> %s", self.requested_mode.name, mode.name,
                         extra={"fields": {"event": "mode", "t_s": t_s, "from": self.requested_mode.name,
                                           "to": mode.name}})
                self.requested_mode = mode
        active = self._runnable(self.requested_mode)
        if active != self.requested_mode:
            self.stats.mode_unavailable_cycles += 1
            self._report_unavailable(self.requested_mode)
        else:
            self._reported_unavailable_mode = None
        self.active_mode = active

    def _inputs(self, t_s: float, strut_valid: list[bool]) -> SupervisedInputs:
        """The cycle's inputs, written into the one SupervisedInputs the core owns (overwritten
        every cycle: the law copies what it keeps)."""
        inputs = self._inputs_buffer
        inputs.t_s = t_s
        # An invalid corner carries its last plausible value: the law ignores it for control but
        # may still need a number for the map lookup.
        struts, valid = inputs.strut_defl_m, inputs.strut_valid
        for j, m in enumerate(self._strut_monitors):
            struts[j] = m.last_plausible * 1e-3
            valid[j] = strut_valid[j]
        accel, rates = inputs.accel_m_per_s2, inputs.rate_rad_per_s
        a0, a1, a2, r0, r1, r2 = self._imu_monitors
        if self._accel_xy_valid:
            accel[0], accel[1] = a0.physical, a1.physical
        else:
            # The fallback: with zero horizontal components the estimator's vertical projection
            # is cos(roll) cos(pitch) AccelZ; what the X/Y terms added is second order in the
            # attitude (and removed by the heave high-pass where constant).
            accel[0] = accel[1] = 0.0
        inputs.accel_xy_valid = self._accel_xy_valid
        accel[2] = a2.physical
        rates[0], rates[1], rates[2] = r0.physical, r1.physical, r2.physical
        return inputs

    def _run_law(self, inputs: SupervisedInputs, t_s: float, uses_output: bool):
        """(output or None, fed): ``fed`` is False when the law raised."""
        law = self.control_law
        try:
            if not self._law_fed_previous_cycle:
                law.reset()    # a gap in the samples: start the filters afresh
            if not uses_output and self._law_observe is not None:
                self._law_observe(inputs, (self.fail_safe_current_A,) * 4)
                self._law_health.clear()
                return None, True
            mode = self.active_mode if self.active_mode != ControlMode.SAFE else ControlMode.SKYHOOK_RA
            output = law.step(inputs, mode)
        except Exception as exc:  # noqa: BLE001 - a failing law must leave the dampers fail-safe
            self.stats.law_errors += 1
            self._law_health.fault(t_s)
            self._law_error_text = f"{type(exc).__name__}: {exc}"
            log.error("control law failed: %s", self._law_error_text,
                      extra={"fields": {"event": "law_error", "t_s": t_s}})
            return None, False
        self._law_health.clear()
        if not uses_output:
            return None, True      # a law without observe(): stepped only to stay warm
        return output, True

    def _input_causes(self, t_s: float, strut_valid: list[bool]) -> list[str]:
        causes = []
        # DebouncedValidity.valid inline: "ok_now and (t - last fault) >= debounce - tolerance"
        for frame in self._essential_frames:
            if frame.last_accepted_t is None:
                causes.append(f"{frame.name} not received")
                continue
            v = frame.deadline
            if not (v.ok_now and (t_s - v.last_fault_t) >= v.debounce_s - DEADLINE_TOLERANCE_S):
                causes.append(f"{frame.name} lost" if frame.lost else f"{frame.name} recovering")
            v = frame.e2e
            if not (v.ok_now and (t_s - v.last_fault_t) >= v.debounce_s - DEADLINE_TOLERANCE_S):
                causes.append(f"{frame.name} E2E errors persisting")
        for m in self._essential_imu_monitors:
            v = m.validity
            if m.raw is not None and not (
                    v.ok_now and (t_s - v.last_fault_t) >= v.debounce_s - DEADLINE_TOLERANCE_S):
                causes.append(self._signal_cause(m.name))
        if not (strut_valid[0] and strut_valid[1] and strut_valid[2] and strut_valid[3]):
            invalid = [i for i, ok in enumerate(strut_valid) if not ok]
            if len(invalid) >= 2:
                causes.append(f"{len(invalid)} struts invalid: "
                              + ", ".join(self._signal_cause(STRUT_SIGNALS[i]) for i in invalid))
        if not self.bus_errors.valid(t_s):
            causes.append(f"bus error: {self.bus_errors.reason}")
        if not self._overrun.valid(t_s):
            causes.append("overruns persisting")
        return causes

    def _law_causes(self, t_s: float) -> list[str]:
        if self._law_health.valid(t_s):
            return []
        return [f"control law error: {self._law_error_text}"]

    def _corner_causes(self, strut_valid: list[bool]) -> list[str]:
        if strut_valid[0] and strut_valid[1] and strut_valid[2] and strut_valid[3]:
            return []
        return [f"corner {CORNERS[i]}: {self._signal_cause(STRUT_SIGNALS[i])}"
                for i, ok in enumerate(strut_valid) if not ok]

    def _correction_causes(self, t_s: float) -> list[str]:
        if self._accel_xy_valid:
            return []
        return [f"{self._signal_cause(m.name)}: vertical from AccelZ and the attitude"
                for m in self._correction_monitors
                if not (m.raw is not None and m.validity.valid(t_s))]

    def _kinematics_causes(self, t_s: float) -> list[str]:
        return [] if self._kinematics.valid(t_s) else ["kinematics outside the map"]

    def _signal_cause(self, name: str) -> str:
        m = self.supervisor.signals[name]
        if m.raw is None:
            return f"{name} not received"
        return f"{name} {m.fault.value}" if m.fault is not None else f"{name} recovering"

    def _decide_state(self, t_s: float, safe_causes: list[str], degraded_causes: list[str],
                      strut_valid: list[bool]) -> None:
        # INIT waits for every input, all four struts and both horizontal accelerations included,
        # and for the law's estimates to be trustworthy (its filters past their start-up,
        # ControlLaw.ready; a law without the notion is always ready).
        estimates_ready = getattr(self.control_law, "ready", True)
        ready = (strut_valid[0] and strut_valid[1] and strut_valid[2] and strut_valid[3]
                 and self._accel_xy_valid and estimates_ready)
        if not estimates_ready and self.state_machine.state is ControllerState.SAFE:
            # after a gap in its inputs the law restarts its filters: SAFE lasts their warm-up too
            safe_causes = safe_causes + ["control law estimates warming up"]
        self.state_machine.decide(t_s, safe_causes, degraded_causes, ready)

    def _fault_flags(self, t_s: float) -> Fault:
        # Plain int arithmetic: each IntFlag operation costs an enum construction.
        sup = self.supervisor
        frames = sup.frames
        flags = 0
        if frames[STRUT_POS].lost:
            flags |= _F_STRUT_TIMEOUT
        if frames[IMU_ACCEL].lost or frames[IMU_RATE].lost:
            flags |= _F_IMU_TIMEOUT
        for frame in self._all_frames:
            if frame.window_errors:
                flags |= _F_E2E
                break
        mode_frame = frames[SUSP_MODE_REQ]
        # Supervisor.mode_request(), inline
        mode_raw = (None if mode_frame.last_accepted_t is None or mode_frame.lost
                    else sup.mode_req_raw)
        if mode_raw is not None and mode_raw not in _MODE_BY_VALUE:
            flags |= _F_RANGE
        else:
            # a supervised signal implausible now (they all belong to the essential frames)
            for frame in self._essential_frames:
                if frame.implausible:
                    flags |= _F_RANGE
                    break
        if self.timing.overruns_in_window:
            flags |= _F_OVERRUN
        if self.bus_errors.errors_present(t_s) or not self.bus_errors.valid(t_s):
            flags |= _F_BUS_ERROR
        if not self._kinematics.ok_now:
            flags |= _F_KINEMATICS
        if frames[SUSP_MODE_REQ].lost:
            flags |= _F_MODE_REQ_TIMEOUT
        if self.active_mode is not self.requested_mode:
            flags |= _F_MODE_UNAVAILABLE
        if not self._law_health.valid(t_s):
            flags |= _F_CONTROL_LAW_ERROR
        return fault_of(flags)

    def _currents(self, law_output, strut_valid: list[bool]) -> tuple[float, float, float, float]:
        fail_safe = self.fail_safe_current_A
        state = self.state
        if ((state is not _ACTIVE and state is not _DEGRADED)
                or self.active_mode is _MODE_SAFE or law_output is None):
            return self._fail_safe_currents
        currents = []
        for i, value in enumerate(law_output.currents_A):
            value = float(value)
            if value - value != 0.0:    # inf or NaN, without a call per corner
                self.stats.law_nonfinite += 1
                value = fail_safe
            elif not strut_valid[i]:
                value = fail_safe
            # min(CURRENT_MAX_A, max(0.0, value)), -0.0 included
            if value >= CURRENT_MAX_A:
                value = CURRENT_MAX_A
            elif value <= 0.0:
                value = 0.0
            currents.append(value)
        return tuple(currents)

    def _encode(self, currents) -> list[tuple[int, bytes]]:
        timing = self.timing
        frames = self.status_encoder.encode(currents, self.state, self.active_mode, int(self.faults),
                                            timing.overrun_count, timing.lateness_max_s)
        frames_out = self.stats.frames_out
        frames_out[DAMPER_CMD] += 1
        frames_out[SUSP_STATUS] += 1
        return frames

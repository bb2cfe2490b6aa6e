"""Supervision faults, state transitions and recovery, on synthetic timestamps (FrameTrigger)."""
from __future__ import annotations

import pytest

from firmware_py.codec import DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_STATUS, FrameDecoder
from firmware_py.runtime import ControllerCore, Fault
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState as S
from firmware_py.types import ControlMode
from test_runtime_support import PERIOD_S, ScriptedLaw, SensorStream, make_config, run_cycles

DECODER = FrameDecoder()
EPS = 1e-9


def setup(law=None, mode=None, **supervision):
    cfg = make_config(**supervision)
    core = ControllerCore(cfg, mode, control_law=law)
    return cfg, core, FrameTrigger(core, PERIOD_S), SensorStream(seed=11)


def status_of(frames):
    (cmd_id, cmd), (st_id, st) = frames
    assert (cmd_id, st_id) == (DAMPER_CMD, SUSP_STATUS)
    return DECODER.decode(cmd_id, cmd), DECODER.decode(st_id, st)


def states(results):
    return [status_of(frames)[1]["State"] for _, frames in results]


def transitions_to(core, state):
    return [tr for tr in core.transitions if tr.to_state == state]


def currents(frames):
    cmd, _ = status_of(frames)
    return [cmd[f"Current_{c}"] for c in ("FL", "FR", "RL", "RR")]


# ------------------------------------------------------------------------------------------------
def test_init_until_every_essential_frame_then_active():
    _, core, trig, stream = setup()
    stream.drop = {"IMU_RATE"}
    results = run_cycles(trig, stream, 0, 20)
    assert set(states(results)) == {S.INIT}
    stream.drop = set()
    results = run_cycles(trig, stream, 20, 22)
    assert states(results)[-1] == S.ACTIVE
    assert [(tr.from_state, tr.to_state) for tr in core.transitions] == [(S.INIT, S.ACTIVE)]
    # No debounce in INIT: the first cycle after all three frames arrived leaves it.
    assert core.transitions[0].t_s == pytest.approx(21 * PERIOD_S)


@pytest.mark.parametrize("frame_name, flag", [("STRUT_POS", "FaultStrutTimeout"),
                                              ("IMU_ACCEL", "FaultImuTimeout"),
                                              ("IMU_RATE", "FaultImuTimeout")])
def test_timeout_after_three_missing_frames_goes_safe_in_that_cycle_and_recovers(frame_name, flag):
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 50)
    assert core.state == S.ACTIVE
    # Two missing frames: not lost yet.
    stream.drop = {frame_name}
    res = run_cycles(trig, stream, 50, 52)
    stream.drop = set()
    res += run_cycles(trig, stream, 52, 60)
    assert set(states(res)) == {S.ACTIVE}
    # Three missing frames: lost at the first cycle more than 30 ms after the last frame.
    stream.drop = {frame_name}
    res = run_cycles(trig, stream, 60, 63)
    stream.drop = set()
    res += run_cycles(trig, stream, 63, 200)
    last_frame_t = 59 * PERIOD_S + stream.phase_s
    t_safe = transitions_to(core, S.SAFE)[0].t_s
    assert t_safe == pytest.approx(63 * PERIOD_S)
    assert 0.030 < t_safe - last_frame_t <= 0.040
    by_t = {round(t, 6): frames for t, frames in res}
    cmd, status = status_of(by_t[round(t_safe, 6)])
    assert status["State"] == S.SAFE and status[flag] == 1
    assert all(c == pytest.approx(cfg.damper.fail_safe_current_A) for c in currents(by_t[round(t_safe, 6)]))
    # Recovery: 0.5 s after the last cycle that saw the frame lost (the one before its return).
    t_back = transitions_to(core, S.ACTIVE)[-1].t_s
    last_lost_cycle = 63 * PERIOD_S
    assert t_back - last_lost_cycle == pytest.approx(cfg.supervision.recovery_debounce_s, abs=PERIOD_S + EPS)
    assert t_back - last_lost_cycle >= cfg.supervision.recovery_debounce_s - EPS
    assert core.stats.timeouts[stream.encoder._messages[frame_name].frame_id] == 1


def test_one_strut_out_of_range_degrades_two_go_safe():
    law = ScriptedLaw(current_A=2.0)
    cfg, core, trig, stream = setup(law)
    run_cycles(trig, stream, 0, 30)
    assert core.state == S.ACTIVE
    stream.override = {"StrutDefl_RL": 201.0}
    res = run_cycles(trig, stream, 30, 32)
    assert core.state == S.DEGRADED
    cmd_currents = currents(res[-1][1])
    assert cmd_currents[2] == pytest.approx(cfg.damper.fail_safe_current_A)
    assert cmd_currents[0] == cmd_currents[1] == cmd_currents[3] == pytest.approx(2.0)
    assert law.steps[-1][1] == [True, True, False, True]
    assert status_of(res[-1][1])[1]["FaultRange"] == 1
    assert core.stats.plausibility["range"] >= 1
    stream.override = {"StrutDefl_RL": 201.0, "StrutDefl_FR": -201.0}
    res = run_cycles(trig, stream, 32, 33)
    assert core.state == S.SAFE
    assert "2 struts invalid" in core.transitions[-1].cause
    assert currents(res[-1][1]) == [pytest.approx(cfg.damper.fail_safe_current_A)] * 4


def test_degraded_recovers_after_debounce():
    law = ScriptedLaw()
    cfg, core, trig, stream = setup(law)
    run_cycles(trig, stream, 0, 30)
    stream.override = {"StrutDefl_FL": 203.0}
    run_cycles(trig, stream, 30, 31)
    stream.override = {}
    # The sample after the out-of-range one jumps back by ~190 mm in 10 ms: a rate fault, so the
    # debounce runs from that second faulty sample.
    t_fault = 31 * PERIOD_S + stream.phase_s
    run_cycles(trig, stream, 31, 120)
    assert [tr.to_state for tr in core.transitions] == [S.ACTIVE, S.DEGRADED, S.ACTIVE]
    dt = core.transitions[-1].t_s - t_fault
    assert cfg.supervision.recovery_debounce_s - EPS <= dt < cfg.supervision.recovery_debounce_s + PERIOD_S


def test_imu_out_of_range_goes_safe():
    _, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 30)
    stream.override = {"AccelZ": 32.5}
    run_cycles(trig, stream, 30, 32)
    assert core.state == S.SAFE
    assert "AccelZ range" in transitions_to(core, S.SAFE)[0].cause


class _RecordingLaw(ScriptedLaw):
    """ScriptedLaw that also keeps the specific force and its flag it was given."""

    def __init__(self, current_A=1.9):
        super().__init__(current_A)
        self.accel = []

    def step(self, inputs, mode):
        self.accel.append((list(inputs.accel_m_per_s2), inputs.accel_xy_valid))
        return super().step(inputs, mode)


@pytest.mark.parametrize("signal, value", [("AccelX", 32.5), ("AccelY", -32.5)])
def test_horizontal_accel_fault_degrades_with_the_vertical_fallback(signal, value):
    law = _RecordingLaw(current_A=1.9)
    cfg, core, trig, stream = setup(law)
    run_cycles(trig, stream, 0, 30)
    healthy = law.accel[-1]
    assert healthy[1] and healthy[0][0] != 0.0
    stream.override = {signal: value}
    res = run_cycles(trig, stream, 30, 40)
    assert core.state == S.DEGRADED
    cause = transitions_to(core, S.DEGRADED)[0].cause
    assert f"{signal} range" in cause and "vertical from AccelZ" in cause
    _, status = status_of(res[-1][1])
    assert status["State"] == S.DEGRADED and status["FaultRange"] == 1
    # the law keeps running, on zero horizontal components flagged invalid, AccelZ as measured
    assert currents(res[-1][1]) == [pytest.approx(1.9)] * 4
    accel, xy_valid = law.accel[-1]
    assert not xy_valid and accel[0] == accel[1] == 0.0
    assert accel[2] == pytest.approx(core.supervisor.signals["AccelZ"].physical) and accel[2] > 9.0
    # valid again for the debounce: ACTIVE, real components back
    stream.override = {}
    run_cycles(trig, stream, 40, 100)
    assert core.state == S.ACTIVE and law.accel[-1][1] and law.accel[-1][0][0] != 0.0
    back = core.transitions[-1].t_s - transitions_to(core, S.DEGRADED)[0].t_s
    assert back >= cfg.supervision.recovery_debounce_s - EPS


def test_horizontal_accel_invalid_from_the_start_holds_init():
    law = _RecordingLaw()
    _, core, trig, stream = setup(law)
    stream.override = {"AccelY": 32.5}
    run_cycles(trig, stream, 0, 30)
    assert core.state == S.INIT             # INIT until every input is valid (CAN_MATRIX.md)
    stream.override = {}
    run_cycles(trig, stream, 30, 100)
    assert core.state == S.ACTIVE


def test_saturation_is_its_own_kind():
    # With the plausible limit at the DBC limit, only the saturation check can catch 204.7 mm.
    _, core, trig, stream = setup(strut_defl_limit_mm=204.7)
    run_cycles(trig, stream, 0, 30)
    stream.override = {"StrutDefl_FR": 204.7}
    run_cycles(trig, stream, 30, 32)
    assert core.state == S.DEGRADED
    assert core.stats.plausibility_by_signal[("StrutDefl_FR", "saturation")] == 2
    assert core.stats.plausibility["range"] == 0


def test_rate_of_change_beyond_physical_is_implausible():
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 30)
    # 60 mm in 10 ms = 6 m/s, above strut_rate_max (5 m/s); the value itself is in range.
    base = stream.signals(30)["STRUT_POS"]["StrutDefl_RR"]
    stream.override = {"StrutDefl_RR": base + 60.0}
    run_cycles(trig, stream, 30, 31)
    assert core.state == S.DEGRADED
    assert core.stats.plausibility_by_signal[("StrutDefl_RR", "rate")] >= 1
    # A change just inside the limit is fine. Same seed: the twin stream reproduces the values.
    limit_mm = cfg.supervision.strut_rate_max_mm_per_s * PERIOD_S
    twin = SensorStream(seed=11)
    previous = [twin.signals(k)["STRUT_POS"]["StrutDefl_RR"] for k in range(30)][-1]
    _, core2, trig2, stream2 = setup()
    run_cycles(trig2, stream2, 0, 30)
    stream2.override = {"StrutDefl_RR": round(previous, 1) + limit_mm - 0.5}
    run_cycles(trig2, stream2, 30, 31)
    assert core2.state == S.ACTIVE
    assert not core2.stats.plausibility


def test_stuck_value_while_others_move_and_not_when_all_rest():
    _, core, trig, stream = setup(stuck_cycles=20)
    run_cycles(trig, stream, 0, 30)
    # the stream rolls the struts by several mm: RollRate's witness moves
    stream.override = {"RollRate": 0.0123}
    res = run_cycles(trig, stream, 30, 48)
    assert set(states(res)) == {S.ACTIVE}          # 18 identical samples: not yet
    run_cycles(trig, stream, 48, 52)
    assert core.state == S.SAFE                     # a body rate: essential
    assert core.stats.plausibility_by_signal[("RollRate", "stuck")] >= 1
    # Everything frozen (vehicle at rest, noise-free): no sensor is singled out as stuck.
    _, core2, trig2, stream2 = setup(stuck_cycles=20)
    frozen = stream2.signals(0)
    stream2.override = {k: v for signals in frozen.values() for k, v in signals.items()}
    run_cycles(trig2, stream2, 0, 100)
    assert core2.state == S.ACTIVE
    assert not core2.stats.plausibility


def test_yaw_rate_is_not_stuck_checked_by_default():
    _, core, trig, stream = setup(stuck_cycles=20)
    stream.override = {"YawRate": 0.0}
    run_cycles(trig, stream, 0, 100)
    assert core.state == S.ACTIVE


def test_e2e_wrong_crc_length_repeat_and_jump_are_discarded_and_counted():
    _, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    fid, data, t = stream.frames(20)[0]
    assert fid == STRUT_POS
    bad = bytes([data[0] ^ 0xFF]) + data[1:]
    trig.feed(fid, bad, t)
    trig.feed(fid, data[:7], t)
    trig.feed(fid, data, t)          # accepted
    trig.feed(fid, data, t + 0.001)  # repeated
    e2e = core.stats.e2e[STRUT_POS]
    assert (e2e.wrong_crc, e2e.wrong_length, e2e.repeated) == (1, 1, 1)
    # Two frames of the sender never arrive (within the deadline): counter jump -> the frame is
    # discarded, 2 lost, and the sequence resynchronises on it.
    for k in range(21, 23):
        stream.frames(k)
    for frame_id, d, tk in stream.frames(23):
        trig.feed(frame_id, d, tk)
    assert e2e.wrong_sequence == 1 and e2e.lost == 2
    assert core.stats.frames_in[STRUT_POS] == 20 + 4 + 1
    assert core.stats.frames_accepted[STRUT_POS] == 21
    for frame_id, d, tk in stream.frames(24):
        trig.feed(frame_id, d, tk)
    assert core.stats.frames_accepted[STRUT_POS] == 22
    res = trig.advance_to(0.251)
    assert status_of(res[-1][1])[1]["FaultE2E"] == 1


def test_persisting_e2e_errors_go_safe_while_deadlines_hold():
    _, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 30)
    # Every IMU_RATE frame arrives twice: the frame never times out, but half are repeats.
    for k in range(30, 45):
        for frame_id, data, t in stream.frames(k):
            trig.feed(frame_id, data, t)
            if frame_id == IMU_RATE:
                trig.feed(frame_id, data, t + 0.0005)
    assert core.state == S.SAFE
    assert "IMU_RATE E2E errors persisting" in transitions_to(core, S.SAFE)[0].cause
    assert not core.supervisor.frames[IMU_RATE].lost
    run_cycles(trig, stream, 45, 150)
    assert core.state == S.ACTIVE


def test_safe_lasts_the_debounce_even_when_its_fault_is_dated_before_the_cycle_that_saw_it():
    """An IMU_ACCEL sample out of range for one frame, stamped exactly on the cycle at 0.31 and
    so processed after it: its fault is dated 0.31 and its input valid again at 0.81, but SAFE,
    entered at 0.32, is held for the whole debounce (0.82). (An accelerometer jump is never a
    rate fault: the next, plausible sample adds no later fault.)"""
    cfg, core, trig, stream = setup()
    debounce = cfg.supervision.recovery_debounce_s
    run_cycles(trig, stream, 0, 31)                  # the cycle at 0.31 has run
    assert core.state == S.ACTIVE
    stream.override["AccelZ"] = cfg.supervision.accel_limit_m_per_s2 + 0.4   # inside the DBC range
    frame_id, data, _ = next(f for f in stream.frames(31) if f[0] == IMU_ACCEL)
    stream.override.clear()
    trig.feed(frame_id, data, 0.31)
    for frame_id, data, t in stream.frames(31):
        if frame_id != IMU_ACCEL:
            trig.feed(frame_id, data, t)
    run_cycles(trig, stream, 32, 32 + round(2 * debounce / PERIOD_S))
    (entered,) = transitions_to(core, S.SAFE)
    (left,) = [tr for tr in core.transitions if tr.from_state == S.SAFE]
    assert entered.t_s == pytest.approx(0.32)
    assert "AccelZ" in entered.cause
    assert left.t_s - entered.t_s >= debounce - EPS, (entered, left)


def test_unknown_extended_remote_ids_are_counted_never_decoded():
    _, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    trig.feed(0x7FF, bytes(8), 0.201)
    trig.feed(DAMPER_CMD, bytes(8), 0.202)           # a frame SUSP sends, not one it receives
    trig.feed(STRUT_POS, bytes(8), 0.203, is_extended=True)
    trig.feed(STRUT_POS, b"", 0.204, is_remote=True)
    run_cycles(trig, stream, 21, 40)
    st = core.stats
    assert st.ignored_ids == {0x7FF: 1, DAMPER_CMD: 1}
    assert (st.extended_frames, st.remote_frames) == (1, 1)
    assert core.state == S.ACTIVE
    assert st.e2e[STRUT_POS].wrong_crc == 0


# SocketCAN error frames (linux/can/error.h): the error class in the ID, details in the data
CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_PROT, CAN_ERR_RESTARTED = 0x004, 0x040, 0x008, 0x100
CRTL_RX_PASSIVE, CRTL_TX_PASSIVE, CRTL_ACTIVE, CRTL_RX_WARNING = 0x10, 0x20, 0x40, 0x04


def _error_frame(trig, t, can_id=CAN_ERR_PROT, controller=0):
    trig.feed(can_id, bytes([0, controller, 0, 0, 0, 0, 0, 0]), t, is_error_frame=True)


def test_isolated_error_frames_are_reported_not_safe():
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    # one error frame every 200 ms for 2 s: 5 within any 1 s window, fewer than the 10 allowed
    res = []
    for j in range(10):
        k0 = 20 + 20 * j
        _error_frame(trig, k0 * PERIOD_S + 0.0055)
        res += run_cycles(trig, stream, k0, k0 + 20)
    assert set(states(res)) == {S.ACTIVE}
    assert core.stats.error_frames == 10
    assert all(status_of(f)[1]["FaultBusError"] == 1 for _, f in res[5:])
    # the flag clears a debounce after the last one
    res = run_cycles(trig, stream, 220, 340)
    assert status_of(res[-1][1])[1]["FaultBusError"] == 0
    assert core.state == S.ACTIVE and not transitions_to(core, S.SAFE)


def test_persistent_error_rate_goes_safe_then_recovers():
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    limit = cfg.supervision.bus_error_frames_max
    res = []
    for j in range(limit + 1):                        # one per cycle: 11 within 110 ms
        _error_frame(trig, (20 + j) * PERIOD_S + 0.0055)
        res += run_cycles(trig, stream, 20 + j, 21 + j)
    assert states(res)[limit - 1] == S.ACTIVE       # 10 within the window: still tolerated
    assert core.state == S.SAFE
    assert "bus errors within" in transitions_to(core, S.SAFE)[0].cause
    run_cycles(trig, stream, 21 + limit, 300)
    assert core.state == S.ACTIVE
    # held until the rate fell (the window) and then for the debounce
    back = core.transitions[-1].t_s - transitions_to(core, S.SAFE)[0].t_s
    window, debounce = cfg.supervision.bus_error_window_s, cfg.supervision.recovery_debounce_s
    assert window - 0.2 <= back - debounce <= window + PERIOD_S


@pytest.mark.parametrize("can_id, controller, reason", [
    (CAN_ERR_BUSOFF, 0, "bus-off"),
    (CAN_ERR_CRTL, CRTL_RX_PASSIVE, "error-passive"),
    (CAN_ERR_CRTL, CRTL_TX_PASSIVE, "error-passive")])
def test_bus_off_and_error_passive_go_safe_at_once(can_id, controller, reason):
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    _error_frame(trig, 0.2055, can_id, controller)
    res = run_cycles(trig, stream, 20, 22)
    assert core.state == S.SAFE and reason in core.transitions[-1].cause
    assert status_of(res[-1][1])[1]["FaultBusError"] == 1
    run_cycles(trig, stream, 22, 100)
    assert core.state == S.ACTIVE
    dt = core.transitions[-1].t_s - transitions_to(core, S.SAFE)[0].t_s
    assert cfg.supervision.recovery_debounce_s - EPS <= dt < cfg.supervision.recovery_debounce_s + PERIOD_S
    assert core.stats.bus_errors[f"error frame ({reason})"] == 1


def test_python_can_error_frame_messages_are_classified():
    """As python-can's socketcan backend delivers them: is_error_frame, the error class in
    arbitration_id (the CAN ID masked to 11 bits), the details in data."""
    import can
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    trig.feed_message(can.Message(timestamp=0.2055, arbitration_id=CAN_ERR_PROT | 0x80,
                                  is_error_frame=True, is_extended_id=False, data=bytes(8)))
    run_cycles(trig, stream, 20, 22)
    assert core.state == S.ACTIVE and core.stats.bus_errors["error frame"] == 1
    trig.feed_message(can.Message(timestamp=0.2255, arbitration_id=CAN_ERR_BUSOFF,
                                  is_error_frame=True, is_extended_id=False, data=bytes(8)))
    run_cycles(trig, stream, 22, 24)
    assert core.state == S.SAFE and "bus-off" in core.transitions[-1].cause
    # a restarted controller clears nothing early: the debounce still runs from the bus-off
    trig.feed_message(can.Message(timestamp=0.2355, arbitration_id=CAN_ERR_RESTARTED,
                                  is_error_frame=True, is_extended_id=False, data=bytes(8)))
    run_cycles(trig, stream, 24, 40)
    assert core.state == S.SAFE
    assert core.stats.bus_errors["error frame (recovered)"] == 1


def test_error_passive_lasts_while_errors_continue_and_ends_on_recovery():
    cfg, core, trig, stream = setup()
    debounce = cfg.supervision.recovery_debounce_s
    run_cycles(trig, stream, 0, 20)
    _error_frame(trig, 0.2055, CAN_ERR_CRTL, CRTL_RX_PASSIVE)
    # isolated error frames while error-passive keep it SAFE (each one 0.4 s after the last)
    for j in range(1, 4):
        k0 = 20 + 40 * j
        run_cycles(trig, stream, k0 - 40, k0)
        _error_frame(trig, k0 * PERIOD_S + 0.0055)
    run_cycles(trig, stream, 140, 141)
    assert core.state == S.SAFE and len(transitions_to(core, S.SAFE)) == 1
    # the controller reports error-active again: SAFE ends a debounce after the last error
    _error_frame(trig, 1.4055, CAN_ERR_CRTL, CRTL_ACTIVE)
    run_cycles(trig, stream, 141, 250)
    assert core.state == S.ACTIVE
    assert core.transitions[-1].t_s == pytest.approx(1.41 + debounce, abs=PERIOD_S + EPS)
    assert not core.bus_errors.passive
    # after recovery, isolated errors are isolated again
    _error_frame(trig, 2.5055)
    run_cycles(trig, stream, 250, 260)
    assert core.state == S.ACTIVE


def test_error_passive_without_a_recovery_frame_ends_after_error_free_debounce():
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    _error_frame(trig, 0.2055, CAN_ERR_CRTL, CRTL_RX_PASSIVE | CRTL_RX_WARNING)
    run_cycles(trig, stream, 20, 100)
    assert core.state == S.ACTIVE and not core.bus_errors.passive


def test_io_failures_severe_or_counted():
    cfg, core, trig, stream = setup()
    run_cycles(trig, stream, 0, 20)
    core.report_bus_error(0.2, "send failed: queue full", severe=False)
    run_cycles(trig, stream, 20, 22)
    assert core.state == S.ACTIVE and core.faults & Fault.BUS_ERROR
    core.report_bus_error(0.22, "receive failed: gone")
    run_cycles(trig, stream, 22, 24)
    assert core.state == S.SAFE and "receive failed" in core.transitions[-1].cause


def test_mode_request_switches_next_cycle_invalid_and_lost_keep_mode():
    law = ScriptedLaw()
    _, core, trig, stream = setup(law, mode=ControlMode.SKYHOOK_CG)
    run_cycles(trig, stream, 0, 15)
    assert core.active_mode == ControlMode.SKYHOOK_CG     # absent: the constructor's mode
    stream.mode_req = int(ControlMode.SKYHOOK_RA)
    res = run_cycles(trig, stream, 15, 22)                # ModeReq at k = 20 (t = 0.202)
    by_t = {round(t, 6): status_of(f)[1]["ActiveMode"] for t, f in res}
    assert by_t[0.20] == ControlMode.SKYHOOK_CG and by_t[0.21] == ControlMode.SKYHOOK_RA
    stream.mode_req = 7
    res = run_cycles(trig, stream, 22, 42)
    assert core.active_mode == ControlMode.SKYHOOK_RA
    assert core.stats.mode_req_invalid == 2
    assert status_of(res[-1][1])[1]["FaultRange"] == 1
    assert core.state == S.ACTIVE                         # an invalid request is not a sensor fault
    stream.mode_req = None
    res = run_cycles(trig, stream, 42, 80)                # SUSP_MODE_REQ times out after 300 ms
    assert core.stats.mode_req_lost == 1
    assert core.active_mode == ControlMode.SKYHOOK_RA
    assert status_of(res[-1][1])[1]["FaultRange"] == 0
    assert core.faults & Fault.MODE_REQ_TIMEOUT


def test_comfort_ra_request_without_its_law_keeps_the_running_mode(caplog):
    law = ScriptedLaw(current_A=2.2)
    _, core, trig, stream = setup(law, mode=ControlMode.SKYHOOK_CG)
    run_cycles(trig, stream, 0, 15)
    stream.mode_req = int(ControlMode.COMFORT_RA)
    with caplog.at_level("WARNING", logger="firmware_py.runtime"):
        res = run_cycles(trig, stream, 15, 60)
    statuses = [status_of(f)[1] for _, f in res]
    # Answered with the mode that runs: ActiveMode SKYHOOK_CG, no fault bit on the wire (a valid
    # value is not a range fault), the state unchanged, the law still stepped in SKYHOOK_CG.
    assert {s["ActiveMode"] for s in statuses} == {ControlMode.SKYHOOK_CG}
    assert all(s["FaultRange"] == 0 and s["State"] == S.ACTIVE for s in statuses)
    assert core.requested_mode == ControlMode.COMFORT_RA
    assert core.active_mode == ControlMode.SKYHOOK_CG
    assert core.faults & Fault.MODE_UNAVAILABLE
    assert core.stats.mode_req_invalid == 0
    # cycles from the one after ModeReq at k = 20 (t = 0.21) up to t = 0.60
    assert core.stats.mode_unavailable_cycles == 40
    assert {mode for _, _, mode in law.steps[-30:]} == {ControlMode.SKYHOOK_CG}
    assert currents(res[-1][1]) == [pytest.approx(2.2)] * 4
    warnings = [r for r in caplog.records if "unavailable" in r.getMessage()]
    assert len(warnings) == 1 and "comfort-ra" in warnings[0].getMessage()
    # Back to an available request: it runs, and the flag clears.
    stream.mode_req = int(ControlMode.SKYHOOK_RA)
    run_cycles(trig, stream, 60, 75)
    assert core.active_mode == ControlMode.SKYHOOK_RA
    assert not core.faults & Fault.MODE_UNAVAILABLE


def test_comfort_ra_runs_once_the_law_provides_it():
    law = ScriptedLaw()
    law.supported_modes = (ControlMode.SKYHOOK_CG, ControlMode.SKYHOOK_RA, ControlMode.COMFORT_RA)
    _, core, trig, stream = setup(law, mode=ControlMode.SKYHOOK_RA)
    stream.mode_req = int(ControlMode.COMFORT_RA)
    res = run_cycles(trig, stream, 0, 20)
    assert status_of(res[-1][1])[1]["ActiveMode"] == ControlMode.COMFORT_RA
    assert law.steps[-1][2] == ControlMode.COMFORT_RA
    assert not core.faults & Fault.MODE_UNAVAILABLE


def test_unavailable_default_mode_has_no_mode_to_keep_and_runs_safe_behaviour():
    cfg = make_config()
    core = ControllerCore(cfg, ControlMode.COMFORT_RA, control_law=ScriptedLaw(current_A=2.5))
    trig, stream = FrameTrigger(core, PERIOD_S), SensorStream(seed=2)
    res = run_cycles(trig, stream, 0, 30)
    _, status = status_of(res[-1][1])
    assert status["State"] == S.ACTIVE and status["ActiveMode"] == ControlMode.SAFE
    assert core.faults & Fault.MODE_UNAVAILABLE
    assert currents(res[-1][1]) == [pytest.approx(cfg.damper.fail_safe_current_A)] * 4


def test_mode_cli_names_round_trip_and_configure_the_default():
    from firmware_py.config import load_config
    for mode in ControlMode:
        assert ControlMode.from_cli(mode.cli_name) is mode
    assert ControlMode.COMFORT_RA.cli_name == "comfort-ra"
    cfg = load_config(overrides={"controller": {"default_mode": "comfort-ra"}})
    assert ControlMode.from_cli(cfg.controller.default_mode) is ControlMode.COMFORT_RA


def test_mode_safe_requested_runs_fail_safe_in_state_active():
    law = ScriptedLaw(current_A=2.5)
    cfg, core, trig, stream = setup(law)
    stream.mode_req = int(ControlMode.SAFE)
    res = run_cycles(trig, stream, 0, 40)
    cmd, status = status_of(res[-1][1])
    assert status["State"] == S.ACTIVE and status["ActiveMode"] == ControlMode.SAFE
    assert currents(res[-1][1]) == [pytest.approx(cfg.damper.fail_safe_current_A)] * 4
    assert law.observed > 0                               # filters kept warm


def test_without_control_law_modes_are_unavailable_and_safe_behaviour_runs():
    cfg = make_config()
    core = ControllerCore(cfg, ControlMode.SKYHOOK_RA, control_law=None)
    trig, stream = FrameTrigger(core, PERIOD_S), SensorStream(seed=2)
    res = run_cycles(trig, stream, 0, 30)
    cmd, status = status_of(res[-1][1])
    assert status["State"] == S.ACTIVE and status["ActiveMode"] == ControlMode.SAFE
    assert core.requested_mode == ControlMode.SKYHOOK_RA
    assert core.faults & Fault.MODE_UNAVAILABLE
    assert currents(res[-1][1]) == [pytest.approx(cfg.damper.fail_safe_current_A)] * 4


def test_kinematics_not_ok_degrades_with_the_laws_output():
    law = ScriptedLaw(current_A=1.7)
    _, core, trig, stream = setup(law)
    run_cycles(trig, stream, 0, 20)
    law.output.kinematics_ok = False
    res = run_cycles(trig, stream, 20, 22)
    assert core.state == S.DEGRADED
    assert status_of(res[-1][1])[1]["FaultKinematics"] == 1
    assert currents(res[-1][1]) == [pytest.approx(1.7)] * 4
    law.output.kinematics_ok = True
    run_cycles(trig, stream, 22, 90)
    assert core.state == S.ACTIVE and not core.faults & Fault.KINEMATICS


def test_control_law_exception_goes_safe():
    law = ScriptedLaw()
    cfg, core, trig, stream = setup(law)
    run_cycles(trig, stream, 0, 20)
    law.raise_error = True
    res = run_cycles(trig, stream, 20, 21)
    assert core.state == S.SAFE
    assert currents(res[-1][1]) == [pytest.approx(cfg.damper.fail_safe_current_A)] * 4
    law.raise_error = False
    run_cycles(trig, stream, 21, 100)
    assert core.state == S.ACTIVE
    assert law.resets >= 2   # at the start and after the gap


def test_overruns_flag_count_saturate_and_persisting_overruns_go_safe():
    cfg = make_config()
    core = ControllerCore(cfg, control_law=None)
    stream = SensorStream(seed=5)

    def cycle(k, **kw):
        for fid, data, t in stream.frames(k - 1):
            core.on_frame(fid, data, t)
        return status_of(core.cycle(k * PERIOD_S, **kw))[1]

    for k in range(1, 20):
        cycle(k)
    status = cycle(20, lateness_s=0.012, overrun=True)
    assert status["FaultOverrun"] == 1 and status["OverrunCount"] == 1
    assert core.state == S.ACTIVE                 # one overrun is survivable
    assert status["CycleLatenessMax"] == pytest.approx(12.0)
    for k in range(21, 130):
        status = cycle(k, lateness_s=0.001)
    assert status["FaultOverrun"] == 0          # outside the 1 s window
    assert status["CycleLatenessMax"] == pytest.approx(1.0)
    for k in range(130, 133):
        status = cycle(k, lateness_s=0.011, overrun=True)
    assert core.state == S.SAFE and "overruns persisting" in core.transitions[-1].cause
    status = cycle(133, lateness_s=0.0, overrun=True, missed_cycles=70_000)
    assert status["OverrunCount"] == 65535


# ------------------------------------------------------------------------------------------------
# The stuck rule against a plain model of its definition (module docstring of supervision.py)
# ------------------------------------------------------------------------------------------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from firmware_py.codec import E2E_SIGNALS, FrameEncoder, load_database  # noqa: E402
from firmware_py.supervision import PlausibilityFault, Supervisor  # noqa: E402

_SENSOR_FRAMES = (STRUT_POS, IMU_ACCEL, IMU_RATE)


class _StuckModel:
    """Per signal: its run (identical raws) and whether its witness moved since the run began
    (supervision.py): a strut, when another strut moved by ``motion_min`` raw LSB from the strut
    raws at the run's start; an IMU signal, when the strut sum of its direction (heave: all four;
    pitch: front pair - rear pair; roll: left pair - right pair) moved by the excitation
    threshold from its value at the run's start (or at the first STRUT_POS after it)."""

    STRUTS = ("StrutDefl_FL", "StrutDefl_FR", "StrutDefl_RL", "StrutDefl_RR")
    DIRECTION = {"AccelZ": "heave", "AccelX": "pitch", "PitchRate": "pitch", "AccelY": "roll",
                 "RollRate": "roll", "YawRate": "roll"}

    def __init__(self, names, checked, stuck_cycles, motion_min, excitation_raw, body_accel_raw):
        self.checked, self.stuck_cycles, self.motion_min = checked, stuck_cycles, motion_min
        self.body_accel = body_accel_raw
        # thresholds on the sums: the mean moves by E mm = sum / 4 (heave), pair difference / 2
        self.excitation = {"heave": 4 * excitation_raw, "pitch": 2 * excitation_raw,
                           "roll": 2 * excitation_raw}
        self.raw = dict.fromkeys(names)
        self.run = dict.fromkeys(names, 0)
        self.start = {}
        self.moved = dict.fromkeys(names, False)

    def _sums(self):
        fl, fr, rl, rr = (self.raw[n] for n in self.STRUTS)
        if fl is None:
            return None
        return {"heave": fl + fr + rl + rr, "pitch": fl + fr - rl - rr, "roll": fl + rl - fr - rr}

    def frame(self, raws: dict) -> set:
        changed = {n for n, r in raws.items() if r != self.raw[n]}
        self.raw.update(raws)
        sums = self._sums()
        for n in raws:
            if n in changed:
                self.run[n], self.moved[n] = 1, False
                self.start[n] = ([self.raw[s] for s in self.STRUTS] + [self.raw["AccelZ"]]
                                 if n in self.STRUTS
                                 else (sums[self.DIRECTION[n]] if sums else None))
            else:
                self.run[n] += 1
        if "StrutDefl_FL" in raws:
            for s in self.checked:
                if self.raw[s] is None or self.moved[s]:
                    continue
                if s in self.STRUTS:
                    self.moved[s] = any(
                        o != s and abs(self.raw[o] - self.start[s][i]) >= self.motion_min
                        for i, o in enumerate(self.STRUTS))
                elif self.start[s] is None:
                    self.start[s] = sums[self.DIRECTION[s]]
                else:
                    direction = self.DIRECTION[s]
                    self.moved[s] = abs(sums[direction] - self.start[s]) >= self.excitation[direction]
        if "AccelZ" in raws:
            for s in self.STRUTS:
                if s not in self.checked or self.raw[s] is None or self.moved[s]:
                    continue
                if self.start[s][4] is None:
                    self.start[s][4] = self.raw["AccelZ"]
                else:
                    self.moved[s] = abs(self.raw["AccelZ"] - self.start[s][4]) >= self.body_accel
        return {n for n in raws if n in self.checked and self.run[n] >= self.stuck_cycles
                and self.moved[n]}


@settings(max_examples=150, deadline=None)
@given(data=st.data(), stuck_cycles=st.sampled_from([2, 3, 5, 40]),
       motion_min=st.sampled_from([1.0, 2.0, 3.0]),
       excitation_mm=st.sampled_from([0.1, 0.2, 0.3]), body_accel=st.sampled_from([0.002, 0.004]))
def test_stuck_detection_equals_its_definition(data, stuck_cycles, motion_min, excitation_mm,
                                               body_accel):
    """Random frame orders (frames missing, repeated, in any order) with raws drawn from a few
    values around mid-range, some signals frozen, so runs, restarts, long waits, small and large
    moves of every witness all happen: the supervisor's STUCK verdicts are the model's, sample
    by sample."""
    checked = ("StrutDefl_FL", "StrutDefl_RR", "AccelZ", "AccelY", "RollRate", "PitchRate")
    cfg = make_config(stuck_cycles=stuck_cycles, stuck_motion_min=motion_min,
                      stuck_excitation_min_mm=excitation_mm,
                      stuck_body_accel_min_m_per_s2=body_accel, stuck_signals=list(checked))
    sup = Supervisor(cfg)
    db = load_database()
    encoder = FrameEncoder(db)
    model = _StuckModel(list(sup.signals), set(checked), stuck_cycles, motion_min,
                        excitation_mm / 0.1, body_accel / 0.001)
    # each signal moves until its own frame index, then holds its value
    freeze_at = {name: data.draw(st.one_of(st.none(), st.integers(0, 160)), label=f"freeze {name}")
                 for name in sorted(sup.signals)}
    order = data.draw(st.lists(st.sampled_from(_SENSOR_FRAMES), min_size=1, max_size=160))
    for k, frame_id in enumerate(order):
        msg = db.get_message_by_frame_id(frame_id)
        monitors = sup.monitors_of(frame_id)
        steps = data.draw(st.lists(st.sampled_from([0, 0, 0, 1, 3]), min_size=len(monitors),
                                   max_size=len(monitors)))
        steps = [step if freeze_at[m.name] is None or k < freeze_at[m.name]
                 else (m.raw - (m.raw_min + m.raw_max) // 2 if m.raw is not None else 0)
                 for m, step in zip(monitors, steps)]
        raws = {m.name: (m.raw_min + m.raw_max) // 2 + step for m, step in zip(monitors, steps)}
        got = _send_raws(sup, encoder, msg, raws, k)
        expected = model.frame({m.name: m.raw for m in monitors})
        assert {m.name: m.raw for m in monitors} == raws
        assert got == expected, (k, got, expected)


def _send_raws(sup, encoder, msg, raws: dict, k: int) -> set:
    """One frame with these raw values (others 0) at k ms; the names now judged stuck."""
    monitors = sup.monitors_of(msg.frame_id)
    values = {m.name: raws[m.name] * m.scale + m.offset for m in monitors}
    signals = {s.name: values.get(s.name, 0) for s in msg.signals if s.name not in E2E_SIGNALS}
    _, payload = encoder.encode(msg.name, signals)
    # 1 ms apart, so no rate is formed across the counter (the model has no rate check)
    sup.on_frame(msg.frame_id, payload, k * 1e-3)
    return {m.name for m in monitors if m.fault is PlausibilityFault.STUCK}


def test_stuck_needs_the_signals_own_witness():
    """The body rates frozen from their first frame on, the accelerations moving: motion of
    other IMU signals is no evidence. Only when the struts roll (left - right) by the threshold
    is RollRate stuck; PitchRate, whose pitch witness stays still, is not."""
    cfg = make_config(stuck_cycles=40, stuck_motion_min=2.0, stuck_excitation_min_mm=1.0)
    sup = Supervisor(cfg)
    db = load_database()
    encoder = FrameEncoder(db)
    model = _StuckModel(list(sup.signals), set(cfg.supervision.stuck_signals), 40, 2.0, 10.0,
                        cfg.supervision.stuck_body_accel_min_m_per_s2 / 0.001)
    mid = {name: (m.raw_min + m.raw_max) // 2 for name, m in sup.signals.items()}
    k = 0
    stuck_seen, first_stuck_round = set(), {}
    for round_ in range(120):
        for frame_id in _SENSOR_FRAMES:
            msg = db.get_message_by_frame_id(frame_id)
            raws = {}
            for m in sup.monitors_of(frame_id):
                raw = mid[m.name]
                if frame_id == IMU_ACCEL:
                    raw += 5 * (round_ % 7)                     # plenty of IMU motion
                if frame_id == STRUT_POS and round_ >= 60:
                    # heave and roll in the struts: left up 6 LSB, right down 6 (roll sum 24
                    # >= 2 x 10), front and rear alike (no pitch)
                    raw += (6 if m.name in ("StrutDefl_FL", "StrutDefl_RL") else -6) * (round_ % 2)
                raws[m.name] = raw
            got = _send_raws(sup, encoder, msg, raws, k)
            assert got == model.frame(raws), (k, got)
            for name in got:
                first_stuck_round.setdefault(name, round_)
            stuck_seen |= got
            k += 1
    assert stuck_seen == {"RollRate"}
    assert first_stuck_round["RollRate"] >= 60

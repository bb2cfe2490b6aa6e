"""The parts ControllerCore orchestrates, each on its own: the state machine, the cycle timing
statistics and the status encoding."""
from __future__ import annotations

import pytest

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameDecoder, FrameEncoder
from firmware_py.state_machine import StateMachine
from firmware_py.stats import OVERRUN_COUNT_MAX, CycleTiming
from firmware_py.status import LATENESS_MAX_MS, Fault, StatusEncoder, fault_of
from firmware_py.types import ControllerState as S
from firmware_py.types import ControlMode

DWELL = 0.5


def test_state_machine_init_waits_until_ready_and_no_safe_cause():
    sm = StateMachine(DWELL)
    sm.decide(0.0, [], [], ready=False)
    sm.decide(0.01, ["STRUT_POS lost"], [], ready=True)
    assert sm.state is S.INIT and not sm.transitions
    sm.decide(0.02, [], ["kinematics outside the map"], ready=True)
    assert sm.state is S.DEGRADED
    assert sm.transitions[-1].cause == "all essential inputs valid; kinematics outside the map"


def test_state_machine_safe_dwell_then_degraded_then_active():
    sm = StateMachine(DWELL)
    sm.decide(0.0, [], [], ready=True)
    sm.decide(1.0, ["bus error: bus-off"], [], ready=True)
    assert sm.state is S.SAFE and sm.safe_entered_t == 1.0
    sm.decide(1.2, [], ["corner fl"], ready=True)          # within the dwell: stays SAFE
    assert sm.state is S.SAFE
    sm.decide(1.5, [], ["corner fl"], ready=True)
    assert sm.state is S.DEGRADED
    sm.decide(1.51, [], [], ready=True)
    assert sm.state is S.ACTIVE and sm.transitions[-1].cause == "degraded cause cleared"
    assert [(t.from_state, t.to_state) for t in sm.transitions] == [
        (S.INIT, S.ACTIVE), (S.ACTIVE, S.SAFE), (S.SAFE, S.DEGRADED), (S.DEGRADED, S.ACTIVE)]


def test_transition_history_is_bounded_and_counted():
    sm = StateMachine(0.0, history=8)
    sm.decide(0.0, [], [], ready=True)
    for k in range(1, 101):
        sm.decide(k * 0.01, ["cause"] if k % 2 else [], [], ready=True)
    assert sm.transition_count == 101
    assert len(sm.transitions) == 8
    assert sm.transitions[-1].t_s == pytest.approx(1.0)
    # chained: each record starts where the one before it ended
    assert all(a.to_state == b.from_state for a, b in zip(sm.transitions, sm.transitions[1:]))


def test_cycle_timing_window_max_and_overruns():
    timing = CycleTiming(window_s=1.0)
    assert timing.record(0.0, 0.003, False, None) == 0
    timing.record(0.5, 0.001, False, None)
    assert timing.lateness_max_s == pytest.approx(0.003)
    timing.record(1.0, 0.002, False, None)                 # 0.0 left the window
    assert timing.lateness_max_s == pytest.approx(0.002)
    assert timing.record(1.1, 0.015, True, 3) == 3
    assert (timing.overruns, timing.overrun_count, timing.overruns_in_window) == (3, 3, 1)
    timing.record(2.2, 0.0, False, None)
    assert timing.overruns_in_window == 0 and timing.overrun_count == 3
    timing.record(2.3, 0.0, True, 10 ** 6)
    assert timing.overrun_count == OVERRUN_COUNT_MAX and timing.overruns == 3 + 10 ** 6


def test_status_encoder_fills_every_signal_and_saturates():
    encoder = StatusEncoder(FrameEncoder())
    faults = int(Fault.E2E | Fault.BUS_ERROR | Fault.MODE_UNAVAILABLE)
    (cmd_id, cmd), (status_id, status) = encoder.encode(
        (0.5, 1.0, 1.5, 2.0), S.DEGRADED, ControlMode.COMFORT_RA, faults, 10 ** 6, 10.0)
    assert (cmd_id, status_id) == (DAMPER_CMD, SUSP_STATUS)
    decoder = FrameDecoder()
    currents = decoder.decode(cmd_id, cmd)
    assert [currents[f"Current_{c}"] for c in ("FL", "FR", "RL", "RR")] == pytest.approx(
        [0.5, 1.0, 1.5, 2.0])
    values = decoder.decode(status_id, status)
    assert (values["State"], values["ActiveMode"]) == (S.DEGRADED, ControlMode.COMFORT_RA)
    assert {k for k, v in values.items() if k.startswith("Fault") and v} == {"FaultE2E",
                                                                            "FaultBusError"}
    assert values["OverrunCount"] == OVERRUN_COUNT_MAX
    assert values["CycleLatenessMax"] == pytest.approx(LATENESS_MAX_MS)
    # the fault bits change: the slots follow
    _, (_, status) = encoder.encode((1.0,) * 4, S.ACTIVE, ControlMode.SKYHOOK_RA, 0, 0, 0.0)
    assert not any(v for k, v in decoder.decode(SUSP_STATUS, status).items() if k.startswith("Fault"))


def test_fault_of_is_the_flag_and_reuses_it():
    bits = int(Fault.RANGE | Fault.CONTROL_LAW_ERROR)
    assert fault_of(bits) == Fault.RANGE | Fault.CONTROL_LAW_ERROR
    assert fault_of(bits) is fault_of(bits)


def test_core_exposes_the_bounded_history_and_the_full_count():
    from firmware_py.config import load_config
    from firmware_py.runtime import ControllerCore
    core = ControllerCore(load_config(), control_law=None)
    core.state_machine.history = 2
    for k in range(5):
        if k % 2 == 0:
            core.safe_frames(k * 0.1)                    # INIT/ACTIVE -> SAFE
        else:
            core.state_machine.enter(k * 0.1, S.ACTIVE, "recovered")
    assert core.transition_count == 5 and len(core.transitions) == 2
    assert core.transitions is core.state_machine.transitions and core.state is S.SAFE

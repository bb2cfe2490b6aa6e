"""The ``kill-restart`` fault: the controller process SIGKILLed mid-run and a new one started,
plant and controller as separate processes over udp_multicast (lockstep).

What must hold (issue: faults): the damper drivers notice the silence within 3 cycles and are at
their de-energised (safe) setting within 4; nothing speaks for the dead controller; the new
process comes up, is ACTIVE again and commands the dampers; the vehicle stays within its stroke;
every frame of the run is in can.log.
"""
from __future__ import annotations

import json

import can
import numpy as np
import pytest

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameDecoder
from firmware_py.config import load_config
from firmware_py.lockstep import SET_ORDER
from firmware_py.types import ControllerState
from hil.faults import FaultSpecError, kill_restart_report, parse_fault, process_faults

from bus_support import multicast_usable, private_multicast_group

CONFIG = load_config()
P = CONFIG.runtime.period_s
HOLD = CONFIG.damper.command_hold_s
TRACK, SPEED, DURATION_S, SEED = "iso-rough", 10.0, 4.0, 3
FAULT = "kill-restart@1.5+0.3"
# A second-order actuator with zeta = 1 at -3 dB 30 Hz settles within 5 % in ~16 ms.
ACTUATOR_SETTLE_S = 0.03


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from hil.harness import run_closed_loop
    group = private_multicast_group(75)
    reason = multicast_usable(group)
    if reason:
        pytest.skip(reason)
    out = tmp_path_factory.mktemp("kill_restart")
    metrics = run_closed_loop(CONFIG, "sky-ra", TRACK, SPEED, DURATION_S, SEED, bus="udp_multicast",
                              channel=group, out_dir=out, process_faults=process_faults([FAULT]),
                              write_report=False)
    from hil.processes import record_from_npz
    record, _ = record_from_npz(out / "plant.npz", CONFIG)
    return out, metrics, record


def _controller_frames(path):
    decoder = FrameDecoder()
    out = []
    for m in can.LogReader(str(path)):
        if not m.is_rx and m.arbitration_id in (DAMPER_CMD, SUSP_STATUS):
            out.append((m.timestamp, m.arbitration_id, decoder.decode(m.arbitration_id, bytes(m.data))))
    return out


def test_the_controller_was_killed_and_a_new_one_started(run):
    out, metrics, _ = run
    processes = metrics["processes"]
    assert processes["controller_starts"] == 2
    (event,) = processes["kill_restart"]
    assert event["killed_at_s"] >= 1.5 and event["restarted_at_s"] >= 1.8
    assert (out / "controller.log").exists() and (out / "controller.restart1.log").exists()
    # The plant ran on without the controller and did not hang on it.
    plant = processes["plant"]
    assert plant["cycles"] == round(metrics["simulated_s"] / P)
    assert plant["cycles_paced_without_controller"] > 0


def test_drivers_detect_within_3_cycles_and_are_safe_within_4(run):
    _, metrics, record = run
    (fault,) = metrics["faults"]
    assert fault["kind"] == "kill-restart" and fault["expected_flag"] is None
    # Detection is the drivers' hold running out after the last command: 3 lost cycles.
    assert fault["detected_s"] - fault["commands_stopped_s"] == pytest.approx(HOLD, abs=1e-9)
    assert HOLD <= 3 * P + 1e-9
    assert fault["safe_or_degraded_s"] <= 4 * P + 1e-9
    # The delivered currents really are de-energised from then until the new commands.
    off_from = fault["killed_at_s"] + fault["safe_or_degraded_s"] + ACTUATOR_SETTLE_S
    back_at = fault["killed_at_s"] + fault["commands_stopped_s"] + fault["outage_s"]
    during = (record.t >= off_from) & (record.t < back_at)
    assert during.sum() > 10
    np.testing.assert_allclose(record.current_delivered_A[during], CONFIG.damper.deenergised_current_A,
                               atol=0.05)
    # ... and were not before the kill (the test would not see the difference otherwise).
    before = (record.t > 1.0) & (record.t < fault["killed_at_s"])
    assert np.abs(record.current_delivered_A[before] - CONFIG.damper.deenergised_current_A).max() > 0.2


def test_nothing_speaks_for_the_dead_controller_and_the_new_one_recovers(run):
    out, metrics, _ = run
    (fault,) = metrics["faults"]
    assert fault["status_frames_during_outage"] == 0
    assert fault["restart_first_state"] in ("INIT", "ACTIVE")
    assert fault["recovered_s"] is not None and fault["recovered_s"] >= fault["restart_first_status_s"]
    frames = _controller_frames(out / "can.log")
    killed, back = fault["killed_at_s"], fault["killed_at_s"] + fault["commands_stopped_s"] + fault["outage_s"]
    assert not [f for f in frames if killed + fault["commands_stopped_s"] + 1e-9 < f[0] < back - 1e-9]
    states_after = [ControllerState(int(v["State"])) for t, fid, v in frames
                    if fid == SUSP_STATUS and t >= back]
    running, shutdown = states_after[:-1], states_after[-1]
    first_active = running.index(ControllerState.ACTIVE)
    assert set(running[:first_active]) <= {ControllerState.INIT}
    assert set(running[first_active:]) == {ControllerState.ACTIVE}
    assert shutdown == ControllerState.SAFE   # the new process's own SIGTERM fail-safe frame


def test_the_vehicle_stays_within_its_stroke(run):
    _, metrics, _ = run
    assert metrics["rattlespace_max_pct"] < 100.0
    assert sum(metrics["end_stop_hits"].values()) == 0


def test_every_frame_is_in_can_log(run):
    out, metrics, _ = run
    plant = metrics["processes"]["plant"]
    logged = list(can.LogReader(str(out / "can.log")))
    assert len(logged) == metrics["processes"]["frames_logged"]
    assert sum(1 for m in logged if m.arbitration_id in SET_ORDER) == plant["sensor_frames_sent"]
    commands = sum(1 for m in logged if m.arbitration_id == DAMPER_CMD)
    # The plant consumed each command it got (accepted or discarded by E2E: the new process's
    # alive counter starts afresh); the last one is the fail-safe frame sent at shutdown.
    assert commands >= plant["damper_cmd_accepted"] + plant["damper_cmd_discarded"]
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["faults"] == metrics["faults"]


# ------------------------------------------------------------------------------------------------
# the report on known inputs, and the refusals
# ------------------------------------------------------------------------------------------------
def test_report_on_a_constructed_outage():
    events = [{"fault": "kill-restart@1+0.5", "start_s": 1.0, "duration_s": 0.5,
               "killed_at_s": 1.005, "restarted_at_s": 1.5}]
    cmd_t = [0.99, 1.0, 1.01, 1.9, 1.91]
    status_t = [0.99, 1.0, 1.01, 1.9, 1.91, 1.92]
    states = ["ACTIVE", "ACTIVE", "ACTIVE", "INIT", "INIT", "ACTIVE"]
    (entry,) = kill_restart_report(events, cmd_t, status_t, states, [(1.01, 1.04)], HOLD)
    assert entry["commands_stopped_s"] == pytest.approx(0.005)
    assert entry["detected_s"] == entry["safe_or_degraded_s"] == pytest.approx(0.035)
    assert entry["restart_first_status_s"] == pytest.approx(0.4)
    assert entry["restart_first_state"] == "INIT"
    assert entry["recovered_s"] == pytest.approx(0.42)
    assert entry["outage_s"] == pytest.approx(0.89)
    assert entry["status_frames_during_outage"] == 0


def test_report_of_a_kill_without_restart_has_no_recovery():
    events = [{"fault": "kill-restart@1", "start_s": 1.0, "duration_s": None, "killed_at_s": 1.0}]
    (entry,) = kill_restart_report(events, [0.99, 1.0], [0.99, 1.0], ["ACTIVE"] * 2, [(1.0, 1.03)], HOLD)
    assert entry["detected_s"] == pytest.approx(0.03)
    assert entry["recovered_s"] is None and entry["outage_s"] is None


def test_only_kill_restart_runs_across_processes():
    assert process_faults(["kill-restart@1+0.2"]) == [parse_fault("kill-restart@1+0.2")]
    with pytest.raises(FaultSpecError, match="--interface virtual"):
        process_faults(["loss-strut@1"])


def test_cli_kill_restart_on_the_virtual_bus_restarts_the_in_process_controller(tmp_path):
    from hil.__main__ import main
    code = main(["run", "--controller", "sky-ra", "--track", "iso-smooth", "--duration", "1",
                 "--fault", "kill-restart@0.5+0.2", "--out", str(tmp_path)])
    assert code == 0
    (fault,) = json.loads((tmp_path / "metrics.json").read_text("utf-8"))["faults"]
    assert fault["killed_at_s"] == pytest.approx(0.5) and fault["restarted_at_s"] == pytest.approx(0.7)
    assert fault["restart_first_state"] == "INIT"


def test_cli_refuses_frame_faults_across_processes(tmp_path, capsys):
    from hil.__main__ import main
    code = main(["run", "--controller", "sky-ra", "--track", "iso-smooth", "--duration", "1",
                 "--interface", "udp_multicast", "--fault", "loss-strut@0.5", "--out", str(tmp_path)])
    assert code == 2
    assert "--interface virtual" in capsys.readouterr().err

"""A controller joining a vehicle that already drives a rough road, in closed loop with the
project's own plant (lockstep, virtual bus, real frames), scored against the plant's truth.

Measured with the former start-up (every filter primed on its first sample as if the input had
been constant forever, ACTIVE on the first cycle), iso-rough seed 1, joins at 6, 11, 16 s, window
[join + 2 s, join + 6 s]: decision correlations -0.10, 0.15, 0.06 against 0.43, 0.45, 0.43
uninterrupted; heave-velocity errors 1.3, 2.2, 3.2 m/s RMS against 0.04-0.06. With the start-up
that assumes no rest (firmware_py.control.estimator, "Start-up"): 0.42, 0.37, 0.38 against 0.44,
0.45, 0.42, and 0.079, 0.102, 0.100 m/s against 0.057, 0.046, 0.061.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.control.estimator import HEAVE_WARM_UP_S
from firmware_py.types import ControllerState
from hil import join
from hil.harness import controller_lifetimes, run_closed_loop
from hil.truth import KEYS, ideal_skyhook_decision, load_truth

JOINS_S = (6.0, 11.0, 16.0)


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def experiment(config):
    return join.join_experiment(config, track="iso-rough", seed=1, joins_s=JOINS_S, restart_gap_s=0.5)


def test_joined_controller_follows_the_ideal_decision_as_the_uninterrupted_one(experiment):
    gaps = []
    for entry in experiment["joins"]:
        uninterrupted = entry["uninterrupted"]["decision_correlation"]
        assert uninterrupted > 0.3          # the reference itself follows the ideal decision
        for scenario in ("join", "restart"):
            joined = entry[scenario]["decision_correlation"]
            assert joined > uninterrupted - 0.15, (entry["join_s"], scenario)
            gaps.append(uninterrupted - joined)
    assert np.mean(gaps) < 0.08


def test_heave_velocity_estimate_after_2_s_is_comparable_to_the_uninterrupted_one(experiment):
    ratios = []
    for entry in experiment["joins"]:
        for scenario in ("join", "restart"):
            figures = entry[scenario]
            assert figures["heave_error_rms"] < 0.8 * figures["heave_rms"], (entry["join_s"], scenario)
            ratios.append(figures["heave_error_ratio_to_uninterrupted"])
    assert max(ratios) < 3.0
    assert np.mean(ratios) < 2.0


def test_init_lasts_until_the_estimates_are_warm(experiment):
    period = 0.01
    for entry in experiment["joins"]:
        for scenario in ("join", "restart"):
            active_after = entry[scenario]["active_after_s"]
            # not before the warm-up on the first frames, and not much later either
            assert HEAVE_WARM_UP_S <= active_after <= HEAVE_WARM_UP_S + 3 * period, (entry["join_s"], scenario)


def test_commands_are_fail_safe_until_active(config):
    run = join.drive(config, duration_s=4.0, join_at_s=2.0)
    fail_safe = float(config.damper.fail_safe_current_A)
    state = run.state
    assert state[0] == int(ControllerState.INIT)
    first_active = int(np.flatnonzero(state == int(ControllerState.ACTIVE))[0])
    assert run.cycle_t[first_active] - 2.0 >= HEAVE_WARM_UP_S
    truth = run.truth
    # the command in force at the drivers: none (de-energised) before the join, fail-safe in INIT
    rows_init = (truth["t"] > 2.0 + 0.02) & (truth["t"] < run.cycle_t[first_active])
    assert np.all(truth["current_commanded"][rows_init] == pytest.approx(fail_safe, abs=1e-3))
    rows_before = truth["t"] < 2.0
    assert np.all(truth["current_commanded"][rows_before] == float(config.damper.deenergised_current_A))
    rows_active = truth["t"] > run.cycle_t[first_active] + 0.02
    assert np.ptp(truth["current_commanded"][rows_active]) > 0.5    # it controls


def test_hil_run_writes_the_truth_beside_the_metrics(config, tmp_path):
    run_closed_loop(config, "sky-ra", "iso-rough", duration_s=2.0, seed=1, out_dir=tmp_path, write_report=False,
                    start_at_rest=False)
    assert (tmp_path / "metrics.json").exists()
    truth = load_truth(tmp_path / "truth.npz")
    assert set(KEYS) <= set(truth)
    n = truth["t"].size
    assert n == 200                                   # one row per control period
    np.testing.assert_allclose(np.diff(truth["t"]), 0.01, atol=1e-9)
    for key in KEYS:
        assert truth[key].shape[0] == n and np.all(np.isfinite(truth[key])), key
    # laws of the trace: the relative velocity is the body corner's minus the wheel's; the body
    # corner velocities are the CG heave velocity plus the rotation's share (fl-fr: roll, fl-rl: pitch)
    np.testing.assert_allclose(truth["relative_velocity"], truth["body_corner_velocity"] - truth["z1dot"])
    corner = truth["body_corner_velocity"]
    assert np.corrcoef(corner[:, 0] - corner[:, 1], truth["phidot"])[0, 1] > 0.99
    assert np.corrcoef(corner[:, 0] - corner[:, 2], -truth["thetadot"])[0, 1] > 0.99
    assert np.all(truth["tire_force"] >= 0.0)
    # the damper resists its velocity (compression +, force + resisting compression)
    moving = np.abs(truth["damper_velocity"]) > 0.05
    assert np.all(np.sign(truth["damper_force"][moving]) == np.sign(truth["damper_velocity"][moving]))
    decision = ideal_skyhook_decision(truth)
    assert set(np.unique(decision)) <= {-1.0, 0.0, 1.0}


def test_join_and_restart_times_are_checked():
    assert controller_lifetimes() == [(0.0, np.inf)]
    assert controller_lifetimes(3.0, [(5.0, 5.5)]) == [(3.0, 5.0), (5.5, np.inf)]
    for bad in (lambda: controller_lifetimes(-1.0), lambda: controller_lifetimes(3.0, [(2.0, 4.0)]),
                lambda: controller_lifetimes(None, [(5.0, 4.0)])):
        with pytest.raises(ValueError):
            bad()


def test_hil_join_cli_writes_its_figures(tmp_path, capsys):
    assert join.main(["--join", "1.0", "--delay", "0.5", "--window", "0.5", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "join.json").read_text("utf-8")
    assert '"decision_correlation"' in text
    capsys.readouterr()
    assert join.main(["--join", "0"]) == 2
    assert "join times must be > 0 s" in capsys.readouterr().err


def test_hil_run_joins_and_kill_restarts_in_process(tmp_path, capsys):
    from hil.__main__ import main
    out = tmp_path / "run"
    assert main(["run", "--controller", "sky-ra", "--track", "iso-rough", "--duration", "1", "--join-at", "1",
                 "--fault", "kill-restart@2+0.3", "--out", str(out)]) == 0
    assert "truth.npz" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text("utf-8"))
    assert metrics["join_at_s"] == 1.0
    (fault,) = metrics["faults"]
    assert fault["killed_at_s"] == pytest.approx(2.0) and fault["restarted_at_s"] == pytest.approx(2.3)
    assert fault["restart_first_state"] == "INIT"
    assert fault["recovered_s"] >= HEAVE_WARM_UP_S        # the new instance warms up in INIT
    assert fault["status_frames_during_outage"] == 0      # nothing spoke for the dead controller
    truth = load_truth(out / "truth.npz")
    before = truth["t"] < 1.0
    assert np.all(truth["current_commanded"][before] == 0.0)   # no controller yet: de-energised


@pytest.mark.parametrize("argv, message", [
    (["--join-at", "0"], "--join-at 0: give a simulation time > 0 s"),
    (["--join-at", "3", "--fault", "kill-restart@2+0.3"], "must come after the controller's start at 3 s"),
    (["--controller", "passive", "--join-at", "1"], "runs no controller to join or restart"),
])
def test_hil_run_refuses_a_join_it_cannot_do(tmp_path, capsys, argv, message):
    from hil.__main__ import main
    args = ["run", "--controller", "sky-ra", "--track", "iso-rough", "--duration", "1", "--out", str(tmp_path)]
    args += argv
    if "--controller" in argv:
        i = args.index("--controller")
        del args[i:i + 2]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_controller_process_joins_a_driving_vehicle(config, tmp_path):
    from bus_support import multicast_usable, private_multicast_group
    group = private_multicast_group(77)
    reason = multicast_usable(group)
    if reason:
        pytest.skip(reason)
    import can
    from firmware_py.codec import SUSP_STATUS, FrameDecoder
    # the plant paces on at about real time while the new process starts (about 1 s to READY)
    metrics = run_closed_loop(config, "sky-ra", "iso-rough", duration_s=4.0, seed=1, bus="udp_multicast",
                              channel=group, out_dir=tmp_path, write_report=False, start_at_rest=False,
                              join_at_s=1.0)
    processes = metrics["processes"]
    assert processes["controller_starts"] == 1
    assert processes["join"]["started_at_s"] >= 1.0
    decoder = FrameDecoder()
    states = [(m.timestamp, decoder.decode(SUSP_STATUS, bytes(m.data))["State"])
              for m in can.LogReader(str(tmp_path / "can.log")) if m.arbitration_id == SUSP_STATUS]
    assert states and states[0][0] >= processes["join"]["started_at_s"]   # nobody spoke before the join
    assert states[0][1] == int(ControllerState.INIT)
    active = [t for t, s in states if s == int(ControllerState.ACTIVE)]
    # INIT for about the warm-up. Across processes the log's first status is not the cycle that
    # took the first sensor set: a new process on a loaded machine may take its first sets in a
    # burst of late cycles, so this allows ten cycles; the exact warm-up is checked in-process.
    assert active and active[0] - states[0][0] >= HEAVE_WARM_UP_S - 0.1


def test_after_a_gap_safe_lasts_the_warm_up_of_the_restarted_estimates(tmp_path):
    # A recovery debounce shorter than the warm-up: SAFE must last until the law, which restarts
    # its filters after the gap in its inputs, is ready again.
    from hil.faults import FaultInjector
    from hil.record import read_bus_trace
    config = load_config(overrides={"supervision": {"recovery_debounce_s": 0.1}})
    run_closed_loop(config, "sky-ra", "iso-rough", duration_s=2.5, seed=1, out_dir=tmp_path, write_report=False,
                    start_at_rest=False, tap=FaultInjector(["loss-imu-accel@1.5+0.2"]))
    trace = read_bus_trace(tmp_path / "can.log")
    t, state = np.asarray(trace.status_t), np.asarray(trace.status_state)
    safe = t[state == "SAFE"]
    assert safe.size and 1.5 < safe[0] < 1.6
    back = t[(t > safe[0]) & (state == "ACTIVE")][0]
    # frames again from 1.7 s: without the warm-up the debounce alone would allow ACTIVE at 1.8 s
    assert back >= 1.7 + HEAVE_WARM_UP_S - 0.02
    assert back <= 1.7 + HEAVE_WARM_UP_S + 0.05

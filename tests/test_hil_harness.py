"""Short closed-loop runs over the virtual bus: files, keys, determinism, the log, the tap."""
from __future__ import annotations

import json

import can
import pytest

from firmware_py.codec import DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_STATUS, load_database
from firmware_py.config import load_config
from hil.harness import run_closed_loop
from hil.tap import TO_CONTROLLER, TO_PLANT

DURATION_S = 2.5
REQUIRED_KEYS = ("controller", "track", "speed_kmh", "duration_s", "seed", "settle_s", "heave_rms",
                 "pitch_rms", "roll_rms", "aw_cg", "aw_seat", "dtl_rms_kN", "dtl_rms_max_kN", "lift_off",
                 "lift_off_s", "rattlespace_pct", "rattlespace_max_pct", "end_stop_hits", "timing", "states")
TIMING_KEYS = ("basis", "cycles", "lateness_ms_p50", "lateness_ms_p99", "lateness_ms_max", "overruns",
               "sensor_to_command_latency_ms_p99")


@pytest.fixture(scope="module")
def config():
    return load_config()


@pytest.fixture(scope="module")
def sky_ra_run(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("sky_ra")
    metrics = run_closed_loop(config, "sky-ra", "iso-rough", 10.0, DURATION_S, seed=7, out_dir=out)
    return out, metrics


def test_run_writes_every_file_with_every_key(sky_ra_run):
    out, metrics = sky_ra_run
    for name in ("metrics.json", "can.log", "report.png"):
        assert (out / name).stat().st_size > 0
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == metrics
    for key in REQUIRED_KEYS:
        assert key in on_disk, key
    for axis in "xyz":
        assert on_disk["aw_cg"][axis] >= 0.0 and on_disk["aw_seat"][axis] >= 0.0
    assert set(on_disk["dtl_rms_kN"]) == set(on_disk["rattlespace_pct"]) == {"fl", "fr", "rl", "rr"}
    assert on_disk["dtl_rms_max_kN"] == max(on_disk["dtl_rms_kN"].values())
    assert on_disk["rattlespace_max_pct"] == max(on_disk["rattlespace_pct"].values())
    for key in TIMING_KEYS:
        assert key in on_disk["timing"], key
    # the run-up from rest, then DURATION_S on the track
    assert on_disk["timing"]["cycles"] == round(on_disk["simulated_s"] / 0.01)
    assert on_disk["simulated_s"] == pytest.approx(on_disk["window"]["track_reached_s"] + DURATION_S, abs=0.011)
    assert "lockstep" in on_disk["timing"]["basis"]
    assert sum(on_disk["states"].values()) == pytest.approx(1.0, abs=1e-6)


def test_controller_runs_active_and_commands_follow_sensors(sky_ra_run):
    _, metrics = sky_ra_run
    assert metrics["states"].get("ACTIVE", 0.0) > 0.99
    # the command of cycle T_k answers the sensor frames of the period before it
    assert 0.0 < metrics["timing"]["sensor_to_command_latency_ms_p99"] < 10.0


def test_same_seed_gives_bit_identical_metrics_and_log(config, sky_ra_run, tmp_path):
    out, _ = sky_ra_run
    run_closed_loop(config, "sky-ra", "iso-rough", 10.0, DURATION_S, seed=7, out_dir=tmp_path,
                    write_report=False)
    assert (tmp_path / "metrics.json").read_bytes() == (out / "metrics.json").read_bytes()
    assert (tmp_path / "can.log").read_bytes() == (out / "can.log").read_bytes()


def test_another_seed_gives_another_road(config, sky_ra_run, tmp_path):
    _, metrics = sky_ra_run
    other = run_closed_loop(config, "sky-ra", "iso-rough", 10.0, DURATION_S, seed=8, out_dir=tmp_path,
                            write_report=False)
    assert other["heave_rms"] != metrics["heave_rms"]


def test_can_log_reads_back_and_decodes_with_the_dbc(sky_ra_run):
    out, metrics = sky_ra_run
    db = load_database()
    frames = list(can.LogReader(str(out / "can.log")))
    assert len(frames) == metrics["frames"]["total"]
    ids = {m.arbitration_id for m in frames}
    assert {STRUT_POS, IMU_ACCEL, IMU_RATE, DAMPER_CMD, SUSP_STATUS} <= ids
    times = [m.timestamp for m in frames]
    assert times == sorted(times)
    for msg in frames:
        decoded = db.decode_message(msg.arbitration_id, bytes(msg.data))
        assert "E2E_Counter" in decoded
    # the controller's frames are its transmissions, the vehicle's its receptions
    assert all(not m.is_rx for m in frames if m.arbitration_id in (DAMPER_CMD, SUSP_STATUS))
    assert all(m.is_rx for m in frames if m.arbitration_id == STRUT_POS)


def test_passive_run_has_no_controller_on_the_bus(config, tmp_path):
    metrics = run_closed_loop(config, "passive", "iso-rough", 10.0, 2.0, seed=7, out_dir=tmp_path,
                              write_report=False)
    assert metrics["timing"]["cycles"] == 0
    assert "0x200" not in metrics["frames"]["per_id"]
    assert metrics["frames"]["per_id"]["0x110"] == round(metrics["simulated_s"] / 0.01)


def test_tap_sees_both_directions_and_can_drop_commands(config, tmp_path):
    seen = {TO_CONTROLLER: set(), TO_PLANT: set()}

    def drop_commands(direction, msg, t_s):
        seen[direction].add(msg.arbitration_id)
        if direction == TO_PLANT and msg.arbitration_id == DAMPER_CMD:
            return []
        return [msg]

    metrics = run_closed_loop(config, "sky-ra", "iso-rough", 10.0, 2.0, seed=7, out_dir=tmp_path,
                              tap=drop_commands, write_report=False)
    assert seen[TO_CONTROLLER] >= {STRUT_POS, IMU_ACCEL, IMU_RATE}
    assert seen[TO_PLANT] == {DAMPER_CMD, SUSP_STATUS}
    assert metrics["tap"]["dropped"][TO_PLANT] == metrics["tap"]["frames_in"][TO_PLANT] // 2
    # without commands the drivers de-energise: the plant never sees a current
    assert max(metrics["current_delivered_mean_A"].values()) == 0.0


def test_tap_delay_holds_frames_back(config, tmp_path):
    def delay_sensors(direction, msg, t_s):
        if direction == TO_CONTROLLER:
            delayed = can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=False,
                                  timestamp=t_s + 0.005)
            return [delayed]
        return [msg]

    metrics = run_closed_loop(config, "sky-ra", "iso-rough", 10.0, 2.0, seed=7, out_dir=tmp_path,
                              tap=delay_sensors, write_report=False)
    # sensor frames stamped +2 ms... +2.5 ms, delayed 5 ms: 2.5...3 ms before the next cycle
    assert metrics["timing"]["sensor_to_command_latency_ms_p99"] == pytest.approx(2.5, abs=0.01)


def test_the_controller_starts_with_the_vehicle_at_rest_and_the_window_says_what_it_scores(sky_ra_run):
    _, metrics = sky_ra_run
    w = metrics["window"]
    # the controller's start is in the run (from t = 0, at rest), not cut off the record
    assert metrics["timing"]["cycles"] == round(metrics["simulated_s"] / 0.01)
    assert 0.0 < w["track_reached_s"] < w["on_track_s"] and w["end_s"] == pytest.approx(metrics["simulated_s"])
    assert w["reason"] and metrics["evaluated_s"] == pytest.approx(w["end_s"] - w["start_s"], abs=0.003)


def test_a_long_enough_run_scores_from_on_the_track_plus_settling(config, tmp_path):
    metrics = run_closed_loop(config, "passive", "nf-heave", None, 12.0, seed=1, out_dir=tmp_path,
                              write_report=False)
    w = metrics["window"]
    assert w["start_s"] == pytest.approx(w["on_track_s"] + metrics["settle_s"], abs=0.003)
    assert "after the vehicle reaches the track and settles" in w["reason"]


def test_a_single_obstacle_after_a_flat_approach_is_inside_the_window(config, tmp_path):
    # bump-sym: flat for 10 m, then the bump. The flat ramp disturbs nothing, so the window opens
    # after the drive-off has settled and the bump (front and rear axle) is scored.
    from plant_sim.params import load_vehicle
    from plant_sim.vehicle import drive_profile
    from hil.harness import resolve_run
    metrics = run_closed_loop(config, "passive", "bump-sym", None, None, seed=1, out_dir=tmp_path,
                              write_report=False)
    w = metrics["window"]
    _, speed, _ = resolve_run("bump-sym", None, None, 1)
    drive = drive_profile(load_vehicle("nominal"), speed)
    bump_front_s = drive.time_at(10.0)
    bump_rear_s = drive.time_at(10.0 + 0.75 + drive.wheelbase_m)
    assert w["start_s"] < bump_front_s and bump_rear_s < w["end_s"]
    assert w["start_s"] >= drive.standstill_s + drive.accelerating_s + metrics["settle_s"] - 1e-9
    assert "flat" in w["reason"]
    # the bump is what the heave figure measures: far above the flat-road level (0 on flat ground)
    assert metrics["heave_rms"] > 0.1


def test_a_rough_track_is_not_flat_over_its_ramp():
    from hil.harness import resolve_run, track_is_flat_over
    rough, _, _ = resolve_run("iso-rough", None, None, 1)
    bump, _, _ = resolve_run("bump-sym", None, None, 1)
    assert not track_is_flat_over(rough, 8.0) and track_is_flat_over(bump, 8.0)
    assert not track_is_flat_over(bump, 10.5)

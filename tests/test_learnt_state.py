"""The estimates' learnt state across restarts (firmware_py.learnt_state): the file's round trip,
what a start does with a damaged, stale or implausible one, atomic writes under SIGKILL, a real
controller process that keeps it, and a join on a smooth road that starts from it."""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.control.estimator import NO_CORNER_LOST, OFFSET_LEARNT_S, BodyStateEstimator, LearntState
from firmware_py.learnt_state import FORMAT, VERSION, LearntStateFile, LearntStateKeeper

CONFIG = load_config(None)
G = CONFIG.vehicle.gravity_m_per_s2
T = 0.01


def make_store(path, now=1_800_000_000.0, **kwargs):
    options = {"gravity_m_per_s2": G, "max_age_s": 3600.0, "offset_max_m_per_s2": 0.5} | kwargs
    return LearntStateFile(path, clock=lambda: now, **options)


def make_body():
    return BodyStateEstimator(gravity=G, imu_position_m=(0.2, 0.0, -0.4), design_arm_x=(1.5, 1.5, -1.5, -1.5),
                              design_arm_y=(1.2, -1.2, 1.2, -1.2), period_s=T, heave_corner_hz=0.05,
                              attitude_corner_hz=0.1, derivative_corner_hz=20.0)


def drive_body(body, n, offset, rng, amplitude=0.3, frequency_hz=1.1, k0=0):
    """n samples of a heave oscillation seen by an accelerometer with ``offset`` on AccelZ;
    returns (true, estimated) heave velocity."""
    w = 2 * np.pi * frequency_hz
    true, estimate = np.empty(n), np.empty(n)
    for i in range(n):
        t = (k0 + i) * T
        a = G + offset - amplitude * np.sin(w * t) + rng.normal(0.0, 0.01)
        body.update((0.0, 0.0, a), (0.0, 0.0, 0.0), (0.0,) * 4, NO_CORNER_LOST)
        true[i] = amplitude / w * np.cos(w * t)
        estimate[i] = body.heave_velocity
    return true, estimate


# ------------------------------------------------------------------------------------------------
# the estimator's side: what is learnt, and a start from it
# ------------------------------------------------------------------------------------------------
def test_the_offset_is_learnt_only_after_its_averaging_time_and_is_the_sensor_offset():
    body, rng = make_body(), np.random.default_rng(3)
    drive_body(body, int(OFFSET_LEARNT_S / T) - 1, 0.05, rng)
    assert body.learnt_state() is None              # still the start-up prior
    drive_body(body, 6000, 0.05, rng, k0=int(OFFSET_LEARNT_S / T))
    learnt = body.learnt_state()
    assert learnt.heave_accel_offset_m_per_s2 == pytest.approx(0.05, abs=0.003)
    assert learnt.averaged_s == pytest.approx(60.0)


def test_a_start_from_the_learnt_offset_has_no_offset_transient():
    rng = np.random.default_rng(4)
    cold, warm = make_body(), make_body()
    warm.start_from(LearntState(0.05, 60.0))
    assert not warm.ready                           # the warm-up still runs
    true, cold_estimate = drive_body(cold, 600, 0.05, rng)
    _, warm_estimate = drive_body(warm, 600, 0.05, np.random.default_rng(4))
    window = slice(200, 600)                        # [2 s, 6 s] after the start
    cold_error = np.sqrt(np.mean((cold_estimate[window] - true[window]) ** 2))
    warm_error = np.sqrt(np.mean((warm_estimate[window] - true[window]) ** 2))
    # zero prior: the offset's transient b t e^(-w t), 0.05 m/s at its peak
    assert cold_error > 0.03
    assert warm_error < cold_error / 3
    assert warm.learnt_state() is not None          # learnt from the start: written at once


def test_a_gap_in_the_samples_forgets_the_motion_but_not_the_learnt_offset():
    body, rng = make_body(), np.random.default_rng(5)
    drive_body(body, 2000, 0.05, rng)
    before = body.learnt_state()
    body.reset()
    assert not body.ready
    assert body.learnt_state() == before
    true, estimate = drive_body(body, 600, 0.05, rng)
    assert np.sqrt(np.mean((estimate[200:] - true[200:]) ** 2)) < 0.01


# ------------------------------------------------------------------------------------------------
# the file
# ------------------------------------------------------------------------------------------------
def test_round_trip(tmp_path):
    store = make_store(tmp_path / "state.json")
    store.save(LearntState(0.0497, 42.0))
    assert store.load() == (LearntState(0.0497, 42.0), "")
    data = json.loads((tmp_path / "state.json").read_text())
    assert data["format"] == FORMAT and data["version"] == VERSION
    assert list(tmp_path.iterdir()) == [tmp_path / "state.json"]     # no temporary left behind


def _written(tmp_path, **changes):
    path = tmp_path / "state.json"
    data = {"format": FORMAT, "version": VERSION, "written_unix_s": 1_800_000_000.0, "gravity_m_per_s2": G,
            "heave_accel_offset_m_per_s2": 0.05, "heave_accel_offset_averaged_s": 60.0} | changes
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("content, reason", [
    (b'{"format": "susp-controller learnt state", "vers', "not valid JSON"),
    (b"\x00\x00\x00\x00", "not valid JSON"),
    (b"", "not valid JSON"),
    (b"[1, 2]", "not a"),
    (b"\xff\xfe", "unreadable"),
])
def test_a_damaged_file_is_ignored(tmp_path, content, reason):
    path = tmp_path / "state.json"
    path.write_bytes(content)
    state, why = make_store(path).load()
    assert state is None and reason in why


@pytest.mark.parametrize("changes, reason", [
    ({"version": 2}, "version 2"),
    ({"format": "something else"}, "not a"),
    ({"written_unix_s": 1_800_000_000.0 - 3601.0}, "stale"),
    ({"written_unix_s": 1_800_000_000.0 + 3600.0}, "in the future"),
    ({"gravity_m_per_s2": 9.80665}, "gravity"),
    ({"heave_accel_offset_m_per_s2": 0.8}, "implausible offset"),
    ({"heave_accel_offset_m_per_s2": -0.51}, "implausible offset"),
    ({"heave_accel_offset_m_per_s2": "0.05"}, "not a finite number"),
    ({"heave_accel_offset_m_per_s2": None}, "not a finite number"),
    ({"heave_accel_offset_averaged_s": 0.0}, "must be > 0"),
])
def test_a_stale_foreign_or_implausible_file_is_ignored(tmp_path, changes, reason):
    state, why = make_store(_written(tmp_path, **changes)).load()
    assert state is None and reason in why


def test_an_absent_file_is_a_first_start_without_warning(tmp_path, caplog):
    keeper = LearntStateKeeper(make_store(tmp_path / "none.json"), 10.0, background=False)
    body = make_body()
    with caplog.at_level(logging.WARNING, logger="firmware_py.learnt_state"):
        assert keeper.restore(body) is None
    assert caplog.records == []


def test_an_ignored_file_gives_one_warning_and_the_zero_prior(tmp_path, caplog):
    path = _written(tmp_path, heave_accel_offset_m_per_s2=3.0)
    keeper = LearntStateKeeper(make_store(path), 10.0, background=False)
    body = make_body()
    with caplog.at_level(logging.WARNING, logger="firmware_py.learnt_state"):
        assert keeper.restore(body) is None
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "implausible offset" in warnings[0].getMessage()
    assert body.learnt_state() is None              # not started from it
    assert keeper.status()["restored"] is False and "implausible" in keeper.status()["restore_note"]


def test_the_keeper_writes_when_learnt_then_every_interval_then_at_the_end(tmp_path):
    path = tmp_path / "state.json"
    store = make_store(path)
    keeper = LearntStateKeeper(store, 10.0, background=False)
    body = make_body()
    keeper.restore(body)
    rng = np.random.default_rng(6)
    for k in range(int(25.0 / T)):
        drive_body(body, 1, 0.05, rng, k0=k)
        keeper.poll(k * T, body)
        if k * T < OFFSET_LEARNT_S - T:
            assert not path.exists()
    assert keeper.writes == 2                       # learnt at 10 s, then 20 s
    keeper.close(body)
    assert keeper.writes == 3
    assert store.load()[0].heave_accel_offset_m_per_s2 == pytest.approx(0.05, abs=0.01)


def test_a_failing_write_is_counted_not_raised(tmp_path):
    keeper = LearntStateKeeper(make_store(tmp_path / "missing-dir" / "state.json"), 10.0, background=False)
    body = make_body()
    body.start_from(LearntState(0.05, 60.0))
    keeper.poll(0.0, body)
    keeper.close(body)
    assert keeper.write_failures == 2 and keeper.writes == 0 and keeper.last_error


# ------------------------------------------------------------------------------------------------
# atomic writes: a real process killed at any instant leaves a readable file
# ------------------------------------------------------------------------------------------------
WRITER = """
import sys, time
from firmware_py.control.estimator import LearntState
from firmware_py.learnt_state import LearntStateFile
store = LearntStateFile(sys.argv[1], gravity_m_per_s2={g!r}, max_age_s=1e9, offset_max_m_per_s2=0.5)
k = 0
print("writing", flush=True)
while True:
    k += 1
    store.save(LearntState(0.05 + 1e-6 * (k % 1000), 60.0))
"""


def test_sigkill_during_writes_leaves_a_complete_file(tmp_path):
    path = tmp_path / "state.json"
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    store = LearntStateFile(path, gravity_m_per_s2=G, max_age_s=1e9, offset_max_m_per_s2=0.5)
    rng = np.random.default_rng(7)
    seen = set()
    for _ in range(8):
        process = subprocess.Popen([sys.executable, "-c", WRITER.format(g=G), str(path)], env=env,
                                   stdout=subprocess.PIPE, text=True)
        try:
            assert process.stdout.readline().strip() == "writing"
            time.sleep(float(rng.uniform(0.05, 0.3)))     # somewhere in a write loop
        finally:
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=10)
            process.stdout.close()
        state, why = store.load()
        assert state is not None, why
        seen.add(state.heave_accel_offset_m_per_s2)
    assert len(seen) > 1                            # the writes went on between the kills


def _seeded(tmp_path, written):
    path = tmp_path / "state.json"
    make_store(path, now=written, max_age_s=1e9).save(LearntState(0.05, 60.0))
    return path


def _run_controller(tmp_path, *args):
    config = tmp_path / "fast-writes.toml"
    config.write_text("[estimator]\nstate_write_interval_s = 0.1\n")
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    return subprocess.Popen([sys.executable, "-m", "firmware_py", "run", "--config", str(config),
                             "--interface", "virtual", "--channel", f"ls-{uuid.uuid4().hex[:8]}",
                             "--scenario", "demo", "-q", *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_write_after(path, stamp, process, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        try:
            if json.loads(path.read_text())["written_unix_s"] > stamp:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.02)
    raise AssertionError("the controller never rewrote its learnt state")


def test_a_controller_killed_by_sigkill_leaves_its_last_periodic_write(tmp_path):
    seeded_at = time.time() - 100.0
    path = _seeded(tmp_path, seeded_at)
    process = _run_controller(tmp_path, "--state-file", str(path))
    try:
        _wait_for_write_after(path, seeded_at, process)
        time.sleep(0.23)                            # between two periodic writes, or in one
    finally:
        process.send_signal(signal.SIGKILL)
        process.communicate(timeout=10)
    store = LearntStateFile.from_config(CONFIG, path)
    state, why = store.load()
    assert state is not None, why
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] in ([], [f".state.json.{process.pid}.tmp"])
    # the next start removes what an interrupted write may have left
    (tmp_path / ".state.json.999999.tmp").write_text('{"format": "susp-contr')
    LearntStateKeeper(store, 10.0, background=False).restore(make_body())
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_controller_stopped_by_sigterm_is_fail_safe_and_writes_its_state_at_exit(tmp_path):
    seeded_at = time.time() - 100.0
    path = _seeded(tmp_path, seeded_at)
    process = _run_controller(tmp_path, "--state-file", str(path))
    try:
        _wait_for_write_after(path, seeded_at, process)
        stopped_at = time.time()
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, err
    assert "(ended by SIGTERM)" in out
    assert f"learnt:     {path}: started from it;" in out
    data = json.loads(path.read_text())
    assert data["written_unix_s"] >= stopped_at     # the exit's own write
    state, why = LearntStateFile.from_config(CONFIG, path).load()
    assert state is not None, why


def test_a_damaged_state_file_never_stops_the_controller(tmp_path):
    path = tmp_path / "state.json"
    path.write_bytes(b"\x00garbage")
    process = _run_controller(tmp_path, "--state-file", str(path), "--duration", "0.5")
    out, err = process.communicate(timeout=30)
    assert process.returncode == 0, err
    assert err.count("learnt state") == 1 and "ignored" in err
    assert "started without it (not valid JSON" in out


# ------------------------------------------------------------------------------------------------
# closed loop: a join on a smooth road from the state file
# ------------------------------------------------------------------------------------------------
def test_a_join_on_a_smooth_road_from_the_learnt_state_follows_the_ideal_as_the_uninterrupted_one():
    from hil import join  # noqa: PLC0415
    # iso-smooth 15 km/h, seed 1, join at 6 s, window [8 s, 12 s]. Measured: uninterrupted 0.422,
    # from the previous trip's file 0.442, without a file 0.312 (heave error 0.030, 0.010, 0.062).
    result = join.join_experiment(CONFIG, track="iso-smooth", speed_kmh=15.0, seed=1, joins_s=(6.0,),
                                  learnt_state=True)
    entry = result["joins"][0]
    uninterrupted, stored, cold = (entry[k] for k in ("uninterrupted", "join_stored", "join"))
    assert abs(result["previous_trip"]["heave_accel_offset_m_per_s2"] - 0.05) < 0.01
    assert stored["restored_offset_m_per_s2"] is not None
    margin = 0.05
    assert stored["decision_correlation"] > uninterrupted["decision_correlation"] - margin
    assert stored["heave_error_rms"] < 1.5 * uninterrupted["heave_error_rms"]
    # without the file the same join is measurably worse: the test can tell them apart
    assert cold["decision_correlation"] < uninterrupted["decision_correlation"] - margin
    assert cold["heave_error_rms"] > 1.5 * uninterrupted["heave_error_rms"]


def test_a_killed_controller_leaves_its_last_periodic_write_to_the_restarted_one(tmp_path):
    from hil import join  # noqa: PLC0415
    # no file before the drive: the first controller writes once learnt (10 s of samples), so a
    # kill at 10.6 s leaves that write and a kill at 9 s leaves nothing
    late, early = tmp_path / "late.json", tmp_path / "early.json"
    restarted = join.drive(CONFIG, track="iso-smooth", speed_kmh=15.0, duration_s=11.2, restarts=[(10.6, 11.0)],
                           learnt_state_path=late)
    assert restarted.restored_offset == pytest.approx(0.05, abs=0.015)
    cold = join.drive(CONFIG, track="iso-smooth", speed_kmh=15.0, duration_s=9.6, restarts=[(9.0, 9.4)],
                      learnt_state_path=early)
    assert cold.restored_offset is None

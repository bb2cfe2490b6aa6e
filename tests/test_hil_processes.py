"""Lockstep across processes: the set-counting trigger, and plant + controller as two processes.

The trigger tests compare call for call with FrameTrigger as the in-process virtual harness
drives it. The process test runs ``python -m hil run --interface udp_multicast`` for 3 s simulated
(both processes, this one listening) and checks that nothing was lost, that the controller was
ACTIVE after INIT throughout, and that its DAMPER_CMD sequence equals the virtual run's for the
same track and seed (bit for bit: same frames in, same ControllerCore calls, same plant).
"""
from __future__ import annotations

import json

import can
import pytest

from firmware_py.codec import (DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ, SUSP_STATUS,
                               FrameDecoder)
from firmware_py.config import load_config
from firmware_py.lockstep import (FRAME_SPACING_S, SET_ORDER, LockstepTrigger, SensorSetClock,
                                  mode_request_every)
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState

from bus_support import multicast_usable, private_multicast_group

P = 0.01
PHASE = 0.002


class RecordingCore:
    """Stands in for ControllerCore: records every call; a cycle answers with one frame."""

    def __init__(self):
        self.calls = []

    def on_frame(self, frame_id, data, timestamp, is_extended=False, is_error_frame=False, is_remote=False):
        self.calls.append(("frame", frame_id, bytes(data), round(timestamp, 12)))

    def cycle(self, t_s, lateness_s=0.0, overrun=False, missed_cycles=None):
        self.calls.append(("cycle", round(t_s, 12)))
        return [(DAMPER_CMD, bytes(8))]


def plant_sets(n_cycles, drop=()):
    """The plant's frames per cycle in its sending order with its simulation times; ``drop``
    holds (cycle, frame id) pairs that never arrive."""
    sets = []
    for k in range(n_cycles):
        ids = [STRUT_POS, IMU_ACCEL, IMU_RATE] + ([SUSP_MODE_REQ] if k % 10 == 0 else [])
        sets.append([(fid, bytes([k % 256, i]), k * P + PHASE + i * FRAME_SPACING_S)
                     for i, fid in enumerate(ids) if (k, fid) not in drop])
    return sets


def virtual_calls(sets):
    """What the virtual harness does: feed each frame at its time, then advance to (k+1) P."""
    core = RecordingCore()
    trigger = FrameTrigger(core, P)
    for k, frames in enumerate(sets):
        for fid, data, t in frames:
            trigger.feed(fid, data, t)
        trigger.advance_to((k + 1) * P)
    return core.calls


def lockstep_calls(sets, clock=None):
    core = RecordingCore()
    trigger = LockstepTrigger(core, P, PHASE, clock=clock or (lambda: 0.0))
    answered = []
    for frames in sets:
        for fid, data, _ in frames:
            answered += trigger.feed(fid, data, timestamp=123456.0)   # a wall time: ignored
    return core, trigger, answered


def test_frame_spacing_and_mode_request_cadence_match_the_plant_and_the_dbc():
    from plant_sim.vehicle import FRAME_SPACING_S as PLANT_SPACING, MODE_REQ_EVERY
    assert FRAME_SPACING_S == PLANT_SPACING
    assert mode_request_every(P) == MODE_REQ_EVERY
    assert load_config().plant.sensor_phase_s == pytest.approx(PHASE)
    with pytest.raises(ValueError):
        mode_request_every(0.03)


def test_lockstep_makes_the_same_core_calls_as_the_virtual_harness():
    sets = plant_sets(35)
    core, trigger, answered = lockstep_calls(sets)
    assert core.calls == virtual_calls(sets)
    assert [t for t, _ in answered] == pytest.approx([(k + 1) * P for k in range(35)])
    assert trigger.sets.sets_complete == 35 and trigger.sets.sets_incomplete == 0


def test_a_set_with_a_lost_frame_completes_at_its_last_frame_or_at_the_next_sets_first():
    for lost in (STRUT_POS, IMU_ACCEL, IMU_RATE):
        sets = plant_sets(5, drop={(2, lost)})
        core, trigger, answered = lockstep_calls(sets)
        assert core.calls == virtual_calls(sets), lost   # the same calls, in the same order
        assert [t for t, _ in answered] == pytest.approx([0.01, 0.02, 0.03, 0.04, 0.05])
        assert trigger.sets.sets_incomplete == 1 and trigger.sets.sets_complete == 4


def test_a_lost_last_frame_completes_after_the_silence_timeout():
    now = [0.0]
    sets = plant_sets(3, drop={(1, IMU_RATE)})
    core = RecordingCore()
    trigger = LockstepTrigger(core, P, PHASE, set_timeout_s=0.5, clock=lambda: now[0])
    results = []
    for frames in sets[:2]:
        for fid, data, _ in frames:
            results += trigger.feed(fid, data)
    assert [t for t, _ in results] == [0.01]       # set 1 is open: the plant waits for its command
    now[0] = 0.49
    assert trigger.poll() == []
    now[0] = 0.51
    assert [t for t, _ in trigger.poll()] == [0.02]
    assert trigger.poll() == []
    for fid, data, _ in sets[2]:
        results += trigger.feed(fid, data)
    assert core.calls[-1] == ("cycle", 0.03) and trigger.sets.timeout_completions == 1


def test_a_wholly_lost_set_is_realigned_by_the_next_mode_request():
    sets = plant_sets(25)
    del sets[13]                                   # every frame of cycle 13 lost
    core, trigger, answered = lockstep_calls(sets)
    cycles = [t for t, _ in answered]
    assert trigger.sets.resyncs == 1
    # counted one behind until cycle 20's SUSP_MODE_REQ (the answer to set 20 already went out
    # as "19"), exactly aligned from set 21 on
    assert cycles[-4:] == pytest.approx([0.22, 0.23, 0.24, 0.25])
    mode_frames = [c for c in core.calls if c[0] == "frame" and c[1] == SUSP_MODE_REQ]
    assert mode_frames[-1][3] == pytest.approx(20 * P + PHASE + 3 * FRAME_SPACING_S)


@pytest.mark.parametrize("joined_at", [7, 3, 10, 15])
def test_a_controller_joining_a_running_plant_learns_the_cadence_without_a_time_jump(joined_at):
    """A restarted controller hears its first set at plant cycle ``joined_at``: it counts from
    there (its own time base), one cycle per set, never jumping (a jump of 3+ periods would
    time out every input); a set lost later is still realigned on the learnt cadence."""
    sets = plant_sets(60)[joined_at:]
    del sets[33 - joined_at]                       # plant cycle 33 lost entirely
    core, trigger, answered = lockstep_calls(sets)
    cycles = [t for t, _ in answered]
    steps = [round((b - a) / P) for a, b in zip(cycles, cycles[1:])]
    assert set(steps) <= {1, 2}, steps             # 2 only where the lost set is realigned
    assert steps.count(2) <= 1
    assert trigger.sets.mode_req_phase == (10 - joined_at) % 10
    assert trigger.sets.resyncs == 1
    # from the realignment on, the count is the plant's minus where it joined
    assert cycles[-1] == pytest.approx((60 - joined_at) * P)


def test_frames_outside_the_set_reach_the_core_without_moving_the_count():
    core = RecordingCore()
    trigger = LockstepTrigger(core, P, PHASE)
    trigger.feed(STRUT_POS, bytes(8))
    trigger.feed(0x7FF, bytes(2))
    trigger.feed(STRUT_POS, bytes(8), is_error_frame=True)
    assert trigger.sets.k == 0 and trigger.sets.pending
    assert [c[3] for c in core.calls] == [PHASE, PHASE, PHASE]


def test_set_clock_rejects_a_bad_period():
    with pytest.raises(ValueError):
        SensorSetClock(0.0, PHASE)
    with pytest.raises(ValueError):
        LockstepTrigger(RecordingCore(), P, PHASE, set_timeout_s=0.0)


# ------------------------------------------------------------------------------------------------
# two processes over udp_multicast
# ------------------------------------------------------------------------------------------------
DURATION_S = 3.0
TRACK, SPEED, SEED = "iso-smooth", 10.0, 5


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from hil.harness import run_closed_loop
    # a group of its own: two test sessions on one host must not hear each other
    group = private_multicast_group(74)
    reason = multicast_usable(group)
    if reason:
        pytest.skip(reason)
    config = load_config()
    out_proc = tmp_path_factory.mktemp("udp_lockstep")
    out_virt = tmp_path_factory.mktemp("virtual")
    m_proc = run_closed_loop(config, "sky-ra", TRACK, SPEED, DURATION_S, SEED, bus="udp_multicast",
                             channel=group, out_dir=out_proc, write_report=False)
    m_virt = run_closed_loop(config, "sky-ra", TRACK, SPEED, DURATION_S, SEED, out_dir=out_virt,
                             write_report=False)
    return out_proc, m_proc, out_virt, m_virt


def _frames(path, ids):
    return [(m.arbitration_id, bytes(m.data), m.timestamp) for m in can.LogReader(str(path))
            if m.arbitration_id in ids]


def test_no_sensor_frame_is_lost_and_every_cycle_is_answered(runs):
    out, metrics, _, _ = runs
    n = round(metrics["simulated_s"] / P)   # the run-up from rest, then DURATION_S on the track
    plant = metrics["processes"]["plant"]
    assert plant["cycles"] == n and plant["command_timeouts"] == 0
    sent_by_plant = _frames(out / "can.log", set(SET_ORDER))
    assert len(sent_by_plant) == plant["sensor_frames_sent"] == 3 * n + (n + 9) // 10   # SUSP_MODE_REQ on every 10th set from the first
    seen_by_controller = _frames(out / "controller.log", set(SET_ORDER))
    assert sorted(d for _, d, _ in seen_by_controller) == sorted(d for _, d, _ in sent_by_plant)
    # one command per cycle, plus the fail-safe one at shutdown
    commands = _frames(out / "can.log", {DAMPER_CMD})
    assert len(commands) == n + 1
    assert plant["damper_cmd_accepted"] == n and plant["damper_cmd_discarded"] == 0
    assert metrics["processes"]["lockstep_sets"] == {"complete": n, "incomplete": 0, "resyncs": 0}


def test_controller_leaves_init_for_active_and_never_goes_safe_before_shutdown(runs):
    out, _, _, _ = runs
    decoder = FrameDecoder()
    states = [ControllerState(int(decoder.decode(SUSP_STATUS, d)["State"]))
              for _, d, _ in _frames(out / "can.log", {SUSP_STATUS})]
    running, shutdown = states[:-1], states[-1]
    first_active = running.index(ControllerState.ACTIVE)
    assert set(running[:first_active]) <= {ControllerState.INIT}
    assert set(running[first_active:]) == {ControllerState.ACTIVE}
    assert shutdown == ControllerState.SAFE


def test_damper_commands_equal_the_virtual_runs(runs):
    out_proc, m_proc, out_virt, m_virt = runs
    n = round(m_proc["simulated_s"] / P)
    proc = _frames(out_proc / "can.log", {DAMPER_CMD, SUSP_STATUS})
    virt = _frames(out_virt / "can.log", {DAMPER_CMD, SUSP_STATUS})
    assert len(virt) == 2 * n
    assert [(i, d) for i, d, _ in proc[: 2 * n]] == [(i, d) for i, d, _ in virt]
    # the capture is in simulation time, so the timestamps agree too
    assert [t for _, _, t in proc[: 2 * n]] == pytest.approx([t for _, _, t in virt], abs=1e-9)
    for key in ("heave_rms", "pitch_rms", "roll_rms", "aw_seat", "dtl_rms_max_kN", "rattlespace_max_pct"):
        assert m_proc[key] == m_virt[key], key


def test_metrics_json_is_complete(runs):
    from test_hil_harness import REQUIRED_KEYS, TIMING_KEYS
    out, metrics, _, _ = runs
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == metrics
    for key in REQUIRED_KEYS:
        assert key in on_disk, key
    for key in TIMING_KEYS:
        assert key in on_disk["timing"], key
    assert on_disk["bus"] == "udp_multicast" and "lockstep" in on_disk["timing"]["basis"]
    assert on_disk["timing"]["overruns"] == 0
    assert 0.0 < on_disk["timing"]["sensor_to_command_latency_ms_p99"] < 10.0
    wall = json.loads((out / "timing_wallclock.json").read_text())
    assert wall["set_to_command_round_trip_ms"]["sets"] == round(on_disk["simulated_s"] / P)


def test_a_realtime_run_hands_its_trigger_to_the_controller_process(tmp_path):
    """``hil run --realtime --trigger sensor``: the controller process runs the sensor trigger
    (its command line and its summary say so) and comfort-ra's mode request reaches the plant.
    Nothing here depends on how the wall clock went."""
    from hil.harness import run_closed_loop
    group = private_multicast_group(75)
    reason = multicast_usable(group)
    if reason:
        pytest.skip(reason)
    metrics = run_closed_loop(load_config(), "comfort-ra", TRACK, SPEED, 1.0, SEED, bus="udp_multicast",
                              channel=group, realtime=True, trigger="sensor", out_dir=tmp_path,
                              write_report=False)
    assert metrics["processes"]["trigger"] == "sensor" and metrics["processes"]["pacing"] == "realtime"
    commands = (tmp_path / "processes.log").read_text("utf-8").splitlines()
    controller = next(line for line in commands if "-m firmware_py run" in line)
    plant = next(line for line in commands if "-m plant_sim run" in line)
    assert "--trigger sensor" in controller and "--mode comfort-ra" in controller
    assert "--mode-req COMFORT_RA" in plant and "--realtime" in plant
    assert any(line.startswith("trigger:    sensor-synchronous") for line in commands)
    assert _frames(tmp_path / "can.log", {DAMPER_CMD})


def test_the_trigger_of_a_run_is_clock_or_sensor(tmp_path):
    from hil.processes import run_separate_processes
    with pytest.raises(ValueError, match="trigger"):
        run_separate_processes(load_config(), "sky-ra", TRACK, SPEED, 1.0, SEED, bus="udp_multicast",
                               channel=None, realtime=False, log_path=tmp_path / "can.log",
                               out_dir=tmp_path, trigger="lockstep")

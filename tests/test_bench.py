"""``python -m hil bench``: the harness runs and reports every figure with the right type.

Benchmarks are not tests: nothing here asserts a wall-clock time. The smoke run uses a handful of
cycles and a few seconds of traffic; the laws of the helpers (drift from start times, stage
instrumentation leaving no trace) are checked on synthetic data.
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from firmware_py.codec import load_database
from firmware_py.config import load_config
from hil import bench

NUMBER = (int, float)


@pytest.fixture(scope="module")
def config():
    return load_config()


# Enough cycles to pass INIT (the estimates' warm-up, 0.4 s): every stage of the law is timed.
BENCH_CYCLES = 60


@pytest.fixture(scope="module")
def result(config):
    return bench.run_benchmark(config, cycles=BENCH_CYCLES, replay_minutes=0.05, plant_seconds=0.3,
                               repeats=1, apply_settings=False)


def _is_number(value) -> bool:
    return isinstance(value, NUMBER) and not isinstance(value, bool) and math.isfinite(value)


LOOPS = ("clock", "sensor", "baseline_ratekeeper", "baseline_naive")


def test_loop_figures_for_triggers_and_baselines(result):
    assert set(result["loop"]) == set(LOOPS)
    for name in LOOPS:
        section = result["loop"][name]
        assert section["cycles"] == BENCH_CYCLES
        assert isinstance(section["overruns"], int) and section["overruns"] >= 0
        for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "drift_ppm"):
            assert _is_number(section[key]), key
        assert section["lateness_p50_ms"] <= section["lateness_p99_ms"] <= section["lateness_max_ms"]
        jitter = section["start_jitter_us"]
        assert 0 <= jitter["p50"] <= jitter["p99"] <= jitter["max"]
        latency = result["latency_us"][name]
        assert _is_number(latency["p50"]) and latency["p50"] <= latency["p99"]
    sensor = result["loop"]["sensor"]
    assert isinstance(sensor["fallbacks"], int) and 0 <= sensor["fallbacks"] <= BENCH_CYCLES
    assert all(result["loop"][n]["fallbacks"] is None for n in LOOPS if n != "sensor")
    assert isinstance(sensor["locked_at_end"], bool)
    past = sensor["past_fallback_deadline_ms"]
    assert _is_number(past["p50"]) and past["p50"] <= past["p99"] <= past["max"]


def test_the_outage_run_goes_on_fallbacks_and_reports_the_lock(result):
    outage = result["sensor_outage"]
    assert outage["cycles"] == bench.OUTAGE_RUN_CYCLES
    # every silent period is served: a fallback cycle, or an overrun if the machine stalled
    assert outage["fallbacks"] + outage["overruns"] >= bench.OUTAGE_CYCLES - 1
    lock = outage["lock"]
    assert lock["outage_ms"] == pytest.approx(bench.OUTAGE_CYCLES * result["parameters"]["period_s"] * 1e3)
    assert isinstance(lock["locked_before"], bool)
    if lock["locked_before"]:       # ten silent slots are more than the trigger tolerates
        assert _is_number(lock["lost_after_outage_began_ms"]) and lock["lost_after_outage_began_ms"] >= 0
    regained = lock["regained_after_outage_ended_s"]
    assert regained is None or (_is_number(regained) and regained >= 0)
    assert "latency_us" not in outage


def test_the_feeder_stays_silent_through_its_outage():
    bus_a, bus_b = bench._open_pair()
    per_cycle = [[(0.001, 0x110, bytes([k % 256]))] for k in range(12)]
    try:
        clock = time.monotonic
        feeder = bench._Feeder(bus_a, per_cycle, 0.002, clock(), 12, clock, outage=(4, 8))
        feeder.run()
        received = []
        while (msg := bus_b.recv(timeout=0.0)) is not None:
            received.append(msg.data[0])
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
    assert received == [0, 1, 2, 3, 8, 9, 10, 11]
    assert feeder.outage_began_at is not None and feeder.outage_ended_at >= feeder.outage_began_at


def test_the_start_jitter_is_the_distance_from_the_achieved_schedule():
    index = np.arange(200)
    offsets = np.where(index % 2, 1e-4, -1e-4)
    starts = 5.0 + index * 0.010001 + offsets          # any rate: only the scatter counts
    jitter = bench._start_jitter_us(list(starts))
    assert jitter["p50"] == pytest.approx(100.0, rel=0.02)
    assert jitter["max"] == pytest.approx(100.0, rel=0.02)
    assert bench._start_jitter_us([1.0, 2.0])["p50"] is None


def test_the_feeder_drifts_and_jitters_as_configured():
    per_cycle = [[(0.002, 0x110, b""), (0.0022, 0x120, b""), (0.0024, 0x121, b"")]] * 50
    feeder = bench._Feeder(None, per_cycle, 0.01, 0.0, 50, None, drift_ppm=100.0, jitter_s=5e-4, seed=3)
    assert feeder.period_s == pytest.approx(0.01 * (1 + 100e-6))
    offsets = np.array([[o for o, _, _ in frames] for frames in feeder.schedule])
    assert np.all(np.diff(offsets, axis=1) >= 0)                     # sent in due order
    assert np.abs(offsets - 0.0022).max() <= 0.0002 + 5e-4 + 1e-12
    assert offsets.std() > 1e-4


def test_cycle_compute_latency_plant_replay(result):
    cyc = result["cycle_compute_us"]
    assert cyc["p50"] <= cyc["p99"] <= cyc["max"]
    assert set(cyc["stages_us"]) == {name for name, _ in bench.STAGES}
    assert cyc["stages_not_timed"] == []
    for stage in cyc["stages_us"].values():
        assert _is_number(stage["p50"]) and _is_number(stage["p99"]) and _is_number(stage["mean"])
    assert set(result["latency_us"]) == set(LOOPS)
    for name in ("clock", "sensor"):
        assert _is_number(result["latency_us"][name]["p50"]) and _is_number(result["latency_us"][name]["p99"])
    assert _is_number(result["plant_realtime_factor"]) and result["plant_realtime_factor"] > 0
    rep = result["replay"]
    for key in ("frames_per_s", "baseline_decode_frames_per_s", "ratio_to_baseline", "x_realtime"):
        assert _is_number(rep[key]) and rep[key] > 0, key
    # every sensor frame of the log was replayed, and 100 Hz cycles covered it
    assert rep["frames"] == rep["log_frames"] >= 3 * rep["cycles"]
    assert rep["log_frames"] <= result["traffic"]["frames"]
    assert abs(rep["cycles"] - rep["log_duration_s"] / result["parameters"]["period_s"]) <= 1


def test_settings_machine_targets(result):
    rt = result["realtime"]
    for key in ("policy", "priority", "cpu_affinity", "gc_mode"):
        assert key in rt
    machine = result["machine"]
    assert isinstance(machine["cores_logical"], int) and machine["python"] and machine["platform"]
    assert set(result["targets"]) == set(bench.TARGETS)
    for target in result["targets"].values():
        assert isinstance(target["pass"], bool) and _is_number(target["value"])
    assert result["targets_passed"] == all(t["pass"] for t in result["targets"].values())
    json.dumps(result, allow_nan=False)   # strict JSON: no NaN/inf anywhere


def test_cli_prints_one_json_object(capsys):
    code = bench.main(["--cycles", "5", "--replay-minutes", "0.03", "--plant-seconds", "0.2",
                       "--repeats", "1", "--json", "-q"])
    assert code == 0
    parsed = json.loads(capsys.readouterr().out)
    assert {"loop", "cycle_compute_us", "latency_us", "plant_realtime_factor", "replay", "realtime",
            "machine", "targets"} <= set(parsed)


def test_drift_is_the_fitted_rate_error():
    period = 0.01
    index = np.arange(500)
    jitter = np.random.default_rng(3).uniform(0.0, 2e-4, index.size)   # lateness noise
    for ppm in (-20000.0, -30.0, 0.0, 45.0):
        starts = 100.0 + index * period / (1.0 + ppm * 1e-6) + jitter
        assert bench._drift_ppm(list(starts), period) == pytest.approx(ppm, abs=3.0)


def _callables(obj) -> dict:
    return {name: value for name, value in vars(obj).items() if callable(value)}


def _hooked_objects(core) -> list:
    from firmware_py.control import law as law_module

    law = core.control_law
    return [core, core.supervisor, core.supervisor.e2e, core.encoder,
            *core.encoder.codecs.values(), law, law.rc_map, law.allocator, law_module]


def test_every_stage_is_timed_and_the_stages_add_up(config):
    """On traffic where the controller runs ACTIVE every stage's hook is called by the core
    (a stage reading 0 means the core no longer calls what is wrapped), and the exclusive stages
    add up to the instrumented on_frame + cycle time."""
    traffic = bench.record_sensor_traffic(config, 1.0, seed=2)   # mostly past INIT (the warm-up)
    out = bench.bench_stages(config, traffic, traffic.cycles)
    assert out["controller_states"].get("ACTIVE", 0) > 0
    assert out["stages_not_timed"] == []
    for name, stage in out["stages_us"].items():
        assert stage["p50"] > 0.0 and stage["mean"] > 0.0, name
    calls = out["timed_calls_per_cycle"]
    for hook in ("on_frame", "cycle", "e2e_check", "decode_raw", "encode_values", "encode_generated",
                 "step", "estimate", "map", "roll_axis", "allocate"):
        assert calls.get(hook, 0) > 0, hook
    # one decode per accepted sensor frame, one generated encode per frame sent (two per cycle)
    assert calls["encode_generated"] == calls["encode_values"] == 2 * calls["cycle"]
    assert calls["decode_raw"] <= calls["e2e_check"] <= calls["on_frame"]
    shares = sum(s["share_of_mean"] for s in out["stages_us"].values())
    # the on_frame/cycle wrappers sit inside the instrumented total: the stages cover it up to them
    assert 0.5 < shares <= 1.0 + 1e-9


def test_stage_values_are_exclusive():
    """Each hook's time lands in exactly one stage: every hook of a known amount, distinct
    powers of two, shows up once in the sum of the stages."""
    hooks = ("on_frame", "cycle", "e2e_check", "decode_raw", "encode_values", "encode_generated",
             "step", "observe", "estimate", "map", "roll_axis", "allocate")
    # nest like the core: children are small, parents hold their children
    own = {name: 1 << (3 * i) for i, name in enumerate(hooks)}
    acc = dict(own)
    acc["on_frame"] += own["e2e_check"] + own["decode_raw"]
    acc["estimate"] += own["map"]
    acc["step"] += acc["estimate"] + own["roll_axis"] + own["allocate"]
    acc["encode_values"] += own["encode_generated"]
    acc["cycle"] += acc["step"] + own["observe"] + acc["encode_values"]
    values = bench._stage_values(acc)
    assert set(values) == {name for name, _ in bench.STAGES}
    assert all(v > 0 for v in values.values())
    assert sum(values.values()) == acc["on_frame"] + acc["cycle"]
    assert sum(values.values()) == sum(own.values())


def test_stage_instrumentation_leaves_no_trace(config):
    """The wrappers go on the instrumented core's own objects and all come off again; the shared
    database's generated codecs, the shared map and the law module are never touched."""
    import cantools

    from dbc import dbc_path
    from firmware_py.codec import message_codecs
    from firmware_py.control import law as law_module
    from firmware_py.kinematics.rcmap import RollCentreMap
    from firmware_py.runtime import ControllerCore

    shared_codecs = message_codecs(load_database())
    shared_before = {fid: _callables(c) for fid, c in shared_codecs.items()}
    module_before = (law_module.roll_axis_frame, law_module.velocities_at_ra)
    traffic = bench.record_sensor_traffic(config, 0.2, seed=2)
    bench.bench_stages(config, traffic, traffic.cycles)
    assert (law_module.roll_axis_frame, law_module.velocities_at_ra) == module_before
    assert {fid: _callables(c) for fid, c in shared_codecs.items()} == shared_before
    assert "lookup" not in vars(RollCentreMap.load_default(config))

    core = ControllerCore(config, db=cantools.database.load_file(str(dbc_path()), strict=True))
    objects = _hooked_objects(core)
    before = [_callables(o) for o in objects]
    timer = bench._StageTimer()
    bench.instrument_core(core, timer)
    assert [_callables(o) for o in objects] != before       # the wrappers are on these objects
    assert core.encoder.codecs is not shared_codecs
    with pytest.raises(ValueError):
        timer.patch(core, "cycle", "cycle")                  # never wrapped (and timed) twice
    for k, frames in enumerate(traffic.by_cycle()):
        for offset, frame_id, data in frames:
            core.on_frame(frame_id, data, k * traffic.period_s + offset)
        core.cycle((k + 1) * traffic.period_s)
    assert timer.calls["cycle"] == traffic.cycles
    timer.restore()
    assert [_callables(o) for o in objects] == before


class _OutageTimes:
    def __init__(self, began, ended):
        self.outage_began_at, self.outage_ended_at = began, ended


@pytest.mark.parametrize("changes, expected", [
    # locked at 0.1, lost 30 ms into the outage, regained 0.25 s after it ended
    ([(0.1, True), (1.03, False), (1.35, True)], (True, 30.0, 0.25)),
    # never lost: nothing to regain
    ([(0.1, True)], (True, None, 0.0)),
    # lost and never regained in the run
    ([(0.1, True), (1.03, False)], (True, 30.0, None)),
    # never locked before the outage
    ([(1.35, True)], (False, None, 0.25)),
])
def test_the_outage_lock_figures_come_from_the_lock_changes(changes, expected):
    lock = bench._outage_lock(changes, _OutageTimes(1.0, 1.1), (100, 110), 0.01)
    assert lock["outage_ms"] == pytest.approx(100.0)
    got = (lock["locked_before"], lock["lost_after_outage_began_ms"], lock["regained_after_outage_ended_s"])
    assert got[0] == expected[0]
    for value, want in zip(got[1:], expected[1:]):
        assert value == (None if want is None else pytest.approx(want))

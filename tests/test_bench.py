"""``python -m hil bench``: the harness runs and reports every figure with the right type.

Benchmarks are not tests: nothing here asserts a wall-clock time. The smoke run uses a handful of
cycles and a few seconds of traffic; the laws of the helpers (drift from start times, stage
instrumentation leaving no trace) are checked on synthetic data.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from firmware_py.codec import load_database
from firmware_py.config import load_config
from hil import bench

NUMBER = (int, float)


@pytest.fixture(scope="module")
def config():
    return load_config()


@pytest.fixture(scope="module")
def result(config):
    return bench.run_benchmark(config, cycles=12, replay_minutes=0.05, plant_seconds=0.3,
                               repeats=1, apply_settings=False)


def _is_number(value) -> bool:
    return isinstance(value, NUMBER) and not isinstance(value, bool) and math.isfinite(value)


def test_loop_figures_for_trigger_and_baseline(result):
    for section in (result["loop"], result["loop"]["baseline_naive"]):
        assert section["cycles"] == 12
        assert isinstance(section["overruns"], int) and section["overruns"] >= 0
        for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "drift_ppm"):
            assert _is_number(section[key]), key
        assert section["lateness_p50_ms"] <= section["lateness_p99_ms"] <= section["lateness_max_ms"]


def test_cycle_compute_latency_plant_replay(result):
    cyc = result["cycle_compute_us"]
    assert cyc["p50"] <= cyc["p99"] <= cyc["max"]
    assert set(cyc["stages_us"]) == {name for name, _ in bench.STAGES}
    for stage in cyc["stages_us"].values():
        assert _is_number(stage["p50"]) and _is_number(stage["p99"]) and _is_number(stage["mean"])
    assert _is_number(result["latency_us"]["p50"]) and _is_number(result["latency_us"]["p99"])
    assert _is_number(result["plant_realtime_factor"]) and result["plant_realtime_factor"] > 0
    rep = result["replay"]
    for key in ("frames_per_s", "baseline_decode_frames_per_s", "ratio_to_baseline", "x_realtime"):
        assert _is_number(rep[key]) and rep[key] > 0, key
    # every recorded sensor frame of the log was replayed, and 100 Hz cycles covered it
    assert rep["frames"] == result["traffic"]["frames"] >= 3 * rep["cycles"]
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


def test_stage_instrumentation_leaves_no_trace(config):
    from firmware_py.control import law as law_module
    from firmware_py.kinematics.rcmap import RollCentreMap

    before = (law_module.roll_axis_frame, law_module.velocities_at_ra)
    traffic = bench.record_sensor_traffic(config, 0.2, seed=2)
    bench.bench_stages(config, traffic, traffic.cycles)
    assert (law_module.roll_axis_frame, law_module.velocities_at_ra) == before
    shared = load_database()
    assert all("encode" not in vars(m) and "decode" not in vars(m) for m in shared.messages)
    assert "lookup" not in vars(RollCentreMap.load_default(config))

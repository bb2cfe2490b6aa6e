"""The ``fleet`` section of ``hil bench``: replay-batch throughput against the worker count, and
the scheduler's overhead per log.

The logs are copies of one recording of closed-loop sensor traffic (the plant driving
``bench.PLANT_TRACK`` with the controller), ``log_minutes`` long each. Every executor is started
and warmed (each worker has imported the controller) before its timed batch, so the figures are
the batch's, not the start of Python processes or of a cluster (reported apart, ``startup_s``).

- throughput: logs per wall second, and replayed log hours per wall hour, for 1 and 2 workers
  (process pool, and Dask LocalCluster when the [fleet] extra is installed); each batch runs
  ``repeats`` times on the same warm executor and the fastest counts (the machine is shared);
- scaling: throughput at 2 workers over 1 worker (target >= 1.7 on a 2-core machine);
- overhead per log: the batch's wall time on one worker minus the same batch in this process,
  per log; and the round trip of an empty task (``noop``), which is the scheduler alone;
- cores obtained: the CPU seconds the tasks used over the batch's wall seconds. On a shared
  machine two workers get less than two cores, and the scaling cannot exceed what they got.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
import zlib
from pathlib import Path

DEFAULT_LOGS = 8
DEFAULT_LOG_MINUTES = 1.0
DEFAULT_REPEATS = 3
QUICK_LOGS = 4
QUICK_LOG_MINUTES = 0.5
NOOP_TASKS = 200
SCALING_TARGET = 1.7


def _warm(executor, log: Path, out_dir: Path, workers: int) -> None:
    """Every worker imports the controller and replays once before the timed batch."""
    from firmware_py.fleet import ReplayTask, replay_task  # noqa: PLC0415

    tasks = [ReplayTask(str(log), str(out_dir / f"warm{i}.log"), None, None, None)
             for i in range(2 * workers)]
    for future in [executor.submit(replay_task, t) for t in tasks]:
        future.result()


def _noop_round_trip_us(executor) -> float:
    started = time.perf_counter()
    futures = [executor.submit(zlib.crc32, b"%d" % i) for i in range(NOOP_TASKS)]
    for f in futures:
        f.result()
    return (time.perf_counter() - started) / NOOP_TASKS * 1e6


def _timed_batch(inputs: Path, out_dir: Path, executor) -> tuple[float, float]:
    """(wall seconds, CPU seconds the tasks used)"""
    from firmware_py.fleet import run_batch  # noqa: PLC0415

    started = time.perf_counter()
    result = run_batch([str(inputs)], out_dir, executor=executor, progress=False, report=False)
    wall = time.perf_counter() - started
    if result.failed:
        raise RuntimeError(f"fleet bench: a log failed: {result.failed[0]['error']}")
    return wall, sum(r["cpu_time_s"] for r in result.records)


def bench_fleet(config, *, logs: int = DEFAULT_LOGS, log_minutes: float = DEFAULT_LOG_MINUTES,
                repeats: int = DEFAULT_REPEATS, seed: int = 1, progress: bool = False,
                work_dir=None) -> dict:
    from firmware_py.executor import make_executor  # noqa: PLC0415
    from hil.bench import _say, record_sensor_traffic, write_candump  # noqa: PLC0415

    try:
        import distributed  # noqa: F401, PLC0415
        have_dask = True
    except ImportError:
        have_dask = False
    load_before = list(os.getloadavg())
    traffic = record_sensor_traffic(config, log_minutes * 60.0, seed)
    log_hours = traffic.duration_s / 3600.0
    runs: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="hil-bench-fleet-", dir=work_dir) as tmp:
        tmp = Path(tmp)
        inputs = tmp / "logs"
        inputs.mkdir()
        write_candump(traffic, inputs / "log000.log")
        for i in range(1, logs):
            shutil.copy(inputs / "log000.log", inputs / f"log{i:03d}.log")
        warm_log = tmp / "warm.log"
        write_candump(type(traffic)(traffic.period_s, 100,
                                    [f for f in traffic.frames if f[0] < 1.0], traffic.source),
                      warm_log)
        kinds = [("in_process", None, 0)] + [("process_pool", None, n) for n in (1, 2)]
        if have_dask:
            kinds += [("dask_local", "local", n) for n in (1, 2)]
        for kind, scheduler, workers in kinds:
            label = kind if workers == 0 else f"{kind}_{workers}"
            _say(progress, f"fleet: {label}, {logs} logs of {log_minutes:g} min")
            started = time.perf_counter()
            executor = make_executor(workers, scheduler)
            try:
                _warm(executor, warm_log, tmp / "warm", max(1, workers))
                startup = time.perf_counter() - started
                noop = _noop_round_trip_us(executor)
                timed = []
                for r in range(max(1, repeats)):
                    timed.append(_timed_batch(inputs, tmp / f"{label}-{r}", executor))
                    shutil.rmtree(tmp / f"{label}-{r}", ignore_errors=True)
            finally:
                executor.shutdown()
            # the best of the repeats: the machine is shared, the slower ones measured the others
            wall, cpu = min(timed)
            runs[label] = {"workers": max(1, workers), "wall_s": wall,
                           "wall_s_repeats": [t[0] for t in timed], "logs_per_s": logs / wall,
                           "log_hours_per_wall_hour": logs * log_hours / (wall / 3600.0),
                           "startup_s": startup, "noop_task_round_trip_us": noop,
                           "task_cpu_s": cpu, "cores_obtained": cpu / wall}
    base = runs["in_process"]["wall_s"]

    def scaling(kind: str) -> float | None:
        one, two = runs.get(f"{kind}_1"), runs.get(f"{kind}_2")
        return two["logs_per_s"] / one["logs_per_s"] if one and two else None

    overhead = {kind: (runs[f"{kind}_1"]["wall_s"] - base) / logs * 1e3
                for kind in ("process_pool", "dask_local") if f"{kind}_1" in runs}
    overhead["in_process"] = 0.0
    pool_scaling = scaling("process_pool")
    return {
        "logs": logs, "log_minutes": log_minutes, "log_frames": len(traffic.frames),
        "repeats": repeats,
        "runs": runs,
        "scaling_2_over_1": {"process_pool": pool_scaling, "dask_local": scaling("dask_local")},
        "overhead_per_log_ms": overhead,
        "target": {"value": pool_scaling, "limit": f">= {SCALING_TARGET}",
                   "pass": bool(pool_scaling is not None and pool_scaling >= SCALING_TARGET)},
        "dask": have_dask,
        "cores_logical": os.cpu_count(),
        "load_average_before": load_before,
        "note": "one measurement on a machine shared with other work: the scaling is bounded by "
                "runs[...].cores_obtained, a lower bound of what two free cores give",
    }

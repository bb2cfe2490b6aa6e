"""replay-batch: byte-identical to single replays on every executor, resumable, a lost worker
loses no log, a corrupt log fails alone, exit codes and one-line errors."""
from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware_py import fleet
from firmware_py import replay as rp
from firmware_py.config import load_config
from test_replay import encode_records, sensor_records, write_log

ROOT = Path(__file__).resolve().parents[1]


def make_logs(directory: Path, count: int, seconds: float) -> list[Path]:
    """Recorded logs of different vehicles: each its own noise and its own IMU_RATE dropout."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        frames = encode_records(sensor_records(seconds, seed=100 + i),
                                drop=lambda k, n, i=i: n == "IMU_RATE" and 40 + i <= k < 46 + 2 * i)
        paths.append(write_log(directory / f"vehicle{i:02d}.log", frames))
    return paths


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    return make_logs(tmp_path_factory.mktemp("fleet") / "logs", 4, 3.0)


@pytest.fixture(scope="module")
def sequential(tmp_path_factory, logs) -> dict[str, bytes]:
    """What `firmware_py replay LOG -o OUT` writes for each log, one after the other."""
    config = load_config()
    out_dir = tmp_path_factory.mktemp("sequential")
    outputs = {}
    for log in logs:
        out = out_dir / log.name
        rp.replay(log, out, config)
        outputs[log.name] = out.read_bytes()
    return outputs


def outputs_of(out_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out_dir / "replays").iterdir())
            if not p.name.startswith(".")}


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _cli(*args, timeout=60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware_py", "replay-batch", *map(str, args)],
                          capture_output=True, text=True, env=_env(), timeout=timeout)


# ------------------------------------------------------------------------------------------
# identical whatever runs it
# ------------------------------------------------------------------------------------------
def test_every_executor_writes_the_bytes_of_sequential_replays(tmp_path, logs, sequential):
    pytest.importorskip("distributed")
    runs = {"in-process": dict(workers=0), "process pool": dict(workers=2),
            "dask local": dict(workers=2, scheduler="local")}
    contents = {}
    for label, kwargs in runs.items():
        out = tmp_path / label.replace(" ", "-")
        result = fleet.run_batch([str(logs[0].parent)], out, progress=False, **kwargs)
        assert [r["status"] for r in result.records] == ["ok"] * len(logs), label
        contents[label] = outputs_of(out)
        replays = {k: v for k, v in contents[label].items() if not k.endswith(fleet.SUMMARY_SUFFIX)}
        assert replays == sequential, label
        assert (out / "report.md").read_text("utf-8") == (tmp_path / "in-process" / "report.md").read_text("utf-8")
    # the summaries too: no wall-clock value, no dependence on the completion order
    assert contents["process pool"] == contents["in-process"] == contents["dask local"]


def test_a_summary_line_counts_what_the_replay_counted(tmp_path, logs):
    fleet.run_batch([str(logs[1])], tmp_path, workers=0, progress=False)
    text = (tmp_path / "replays" / f"{logs[1].name}{fleet.SUMMARY_SUFFIX}").read_text("utf-8")
    assert text.count("\n") == 1
    s = json.loads(text)
    info = rp.summary(rp.replay(logs[1], None, load_config()), logs[1], None)
    assert s["frames"] == info["frames"]["total"] and s["cycles"] == info["cycles"]
    assert sum(s["time_per_state_s"].values()) == pytest.approx(info["log_time"]["duration_s"])
    # the IMU_RATE dropout: one timeout, counted as a fault
    assert s["faults"]["timeouts"] == 1 and s["faults"]["total"] >= 1
    assert s["commands"]["damper_cmd_frames"] == s["cycles"]
    for corner in ("FL", "FR", "RL", "RR"):
        c = s["commands"][corner]
        assert 0.0 <= c["mean_A"] <= c["rms_A"] <= c["max_A"] <= 4.095


# ------------------------------------------------------------------------------------------
# robustness
# ------------------------------------------------------------------------------------------
def _kill_a_busy_worker(executor, out_dir: Path, killed: list) -> None:
    """As soon as the first log is done, SIGKILL a worker process that is running a task."""
    client = executor.client
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (out_dir / fleet.MANIFEST).exists():
        time.sleep(0.01)
    while time.monotonic() < deadline:
        busy = [addr for addr, keys in client.processing().items() if keys]
        if busy:
            pids = client.run(os.getpid, workers=busy[:1])
            pid = pids[busy[0]]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.01)


def test_a_worker_killed_mid_run_loses_no_log(tmp_path, sequential, logs):
    pytest.importorskip("distributed")
    from firmware_py.executor import make_executor

    many = make_logs(tmp_path / "logs", 10, 6.0)
    config = load_config()
    executor = make_executor(2, "local", retries=2)
    killed: list[int] = []
    out = tmp_path / "out"
    try:
        killer = threading.Thread(target=_kill_a_busy_worker, args=(executor, out, killed))
        killer.start()
        result = fleet.run_batch([str(tmp_path / "logs")], out, executor=executor, progress=False)
        killer.join()
        assert killed, "no worker was running a task to kill"
        assert killed[0] not in executor.client.run(os.getpid).values()
    finally:
        executor.shutdown()
    assert [r["status"] for r in result.records] == ["ok"] * len(many)
    for log in many:
        reference = tmp_path / "seq" / log.name
        reference.parent.mkdir(exist_ok=True)
        rp.replay(log, reference, config)
        assert (out / "replays" / log.name).read_bytes() == reference.read_bytes(), log.name
    assert not [p for p in (out / "replays").iterdir() if p.name.startswith(".")]


def test_a_dask_scheduler_and_workers_started_by_hand_replay_the_batch(tmp_path, logs, sequential):
    """The several-machines setup of the README, on one machine: `dask scheduler`, `dask worker
    tcp://...`, then `--scheduler tcp://...`."""
    pytest.importorskip("distributed")
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    scheduler_file = tmp_path / "scheduler.json"
    started = []
    try:
        started.append(subprocess.Popen(dask + ["--port", "0", "--no-dashboard", "--scheduler-file",
                                                str(scheduler_file)], env=_env(),
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 30
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://")
        started.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
             "--nworkers", "2", "--no-dashboard"], env=_env(), stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL))
        proc = _cli(logs[0].parent, "--out", tmp_path / "out", "--scheduler", address, "--quiet",
                    timeout=120)
    finally:
        for p in reversed(started):
            p.terminate()
            p.wait(timeout=30)
    assert proc.returncode == fleet.EXIT_OK, proc.stderr
    replays = {k: v for k, v in outputs_of(tmp_path / "out").items()
               if not k.endswith(fleet.SUMMARY_SUFFIX)}
    assert replays == sequential


def test_a_resumed_run_skips_what_was_done(tmp_path, logs):
    inputs = tmp_path / "logs"
    inputs.mkdir()
    for log in logs[:3]:
        shutil.copy2(log, inputs / log.name)
    out = tmp_path / "out"
    first = fleet.run_batch([str(inputs)], out, workers=0, progress=False)
    assert first.skipped == 0 and len(first.records) == 3
    done_times = {p.name: p.stat().st_mtime_ns for p in (out / "replays").iterdir()}
    # a new log arrives, and one recorded log is replaced by another recording
    shutil.copy2(logs[3], inputs / logs[3].name)
    shutil.copy(logs[3], inputs / logs[0].name)
    second = fleet.run_batch([str(inputs)], out, workers=0, progress=False)
    assert second.skipped == 2 and len(second.records) == 4
    after = {p.name: p.stat().st_mtime_ns for p in (out / "replays").iterdir()}
    assert after[logs[1].name] == done_times[logs[1].name]
    assert after[logs[2].name] == done_times[logs[2].name]
    assert after[logs[0].name] != done_times[logs[0].name]
    assert (out / "replays" / logs[0].name).read_bytes() == (out / "replays" / logs[3].name).read_bytes()
    lines = (out / fleet.MANIFEST).read_text("utf-8").splitlines()
    assert len(lines) == 5 and all(json.loads(line)["status"] == "ok" for line in lines)
    third = fleet.run_batch([str(inputs)], out, workers=0, progress=False)
    assert third.skipped == 4


def test_a_corrupt_log_is_reported_and_the_rest_finish(tmp_path, logs, sequential):
    inputs = tmp_path / "logs"
    inputs.mkdir()
    for log in logs[:2]:
        shutil.copy2(log, inputs / log.name)
    (inputs / "broken.blf").write_bytes(b"LOGG" + b"\x00" * 20)
    truncated = gzip.compress(logs[2].read_bytes())
    (inputs / "cut.log.gz").write_bytes(truncated[: len(truncated) // 2])
    out = tmp_path / "out"
    proc = _cli(inputs, "--out", out, "--workers", "2", "--quiet")
    assert proc.returncode == fleet.EXIT_FAILED, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 2 and any("broken.blf" in e for e in errors) and any("cut.log.gz" in e for e in errors)
    assert "Traceback" not in proc.stderr
    for log in logs[:2]:
        assert (out / "replays" / log.name).read_bytes() == sequential[log.name]
    records = fleet.read_manifest(out)
    assert {Path(k).name: r["status"] for k, r in records.items()} == {
        logs[0].name: "ok", logs[1].name: "ok", "broken.blf": "failed", "cut.log.gz": "failed"}
    report = (out / "report.md").read_text("utf-8")
    assert "could not be replayed" in report and "broken.blf" in report


def test_compare_finds_a_changed_reference_and_ranks_it_first(tmp_path, logs):
    reference = tmp_path / "ref"
    assert _cli(*logs, "--out", reference, "--workers", "0", "--quiet").returncode == 0
    same = _cli(*logs, "--out", tmp_path / "same", "--compare", reference, "--workers", "0", "--quiet")
    assert same.returncode == fleet.EXIT_OK, same.stderr
    # the released version's output of one log differs: three cycles are missing
    changed = reference / "replays" / logs[2].name
    lines = changed.read_text("ascii").splitlines(keepends=True)
    changed.write_text("".join(lines[:100] + lines[106:]), "ascii")
    diff = _cli(*logs, "--out", tmp_path / "diff", "--compare", reference, "--workers", "0", "--quiet")
    assert diff.returncode == fleet.EXIT_DIFFERENT, diff.stderr
    report = (tmp_path / "diff" / "report.md").read_text("utf-8")
    worst = [line for line in report.splitlines() if line.startswith("| 1 |")]
    assert worst and logs[2].name in worst[0]


def test_output_directories_inside_the_input_directory_are_not_read_back(tmp_path, logs):
    inputs = tmp_path / "logs"
    inputs.mkdir()
    shutil.copy2(logs[0], inputs / logs[0].name)
    first = fleet.run_batch([str(inputs)], inputs / "ref", workers=0, progress=False)
    again = fleet.run_batch([str(inputs)], inputs / "out", reference_dir=inputs / "ref",
                            workers=0, progress=False)
    assert len(first.records) == len(again.records) == 1
    assert again.records[0]["summary"]["compare"]["different"] is False


def test_a_list_file_and_a_glob_name_the_same_logs(tmp_path, logs):
    listing = tmp_path / "logs.txt"
    listing.write_text("# fleet logs\n" + "\n".join(os.path.relpath(p, tmp_path) for p in logs) + "\n")
    assert fleet.expand_inputs([str(listing)]) == [str(p) for p in logs]
    assert fleet.expand_inputs([str(logs[0].parent / "vehicle*.log")]) == [str(p) for p in logs]


# ------------------------------------------------------------------------------------------
# usage errors: one line, exit 2
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("args, needle", [
    (["{missing}"], "no such file, directory or matching glob"),
    (["{log}", "--scheduler", "localhost:8786"], "tcp://HOST:8786"),
    (["{log}", "--compare", "{missing}"], "no such directory"),
])
def test_usage_errors_are_one_line_and_exit_2(tmp_path, logs, args, needle):
    args = [a.format(missing=tmp_path / "nope", log=logs[0]) for a in args]
    proc = _cli(*args, "--out", tmp_path / "out")
    assert proc.returncode == fleet.EXIT_USAGE
    assert proc.stderr.count("\n") == 1 and needle in proc.stderr, proc.stderr


def test_a_url_without_fsspec_is_one_line_naming_the_package(tmp_path):
    code = ("import sys; sys.modules['fsspec'] = None; from firmware_py.__main__ import main; "
            "sys.exit(main(['replay-batch', 's3://bucket/fleet/a.log', '--out', "
            f"{str(tmp_path / 'o')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(),
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "pip install fsspec" in proc.stderr, proc.stderr


def test_a_url_input_is_read_through_fsspec(tmp_path, logs, sequential):
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    url = f"memory://fleet-{os.getpid()}/{logs[1].name}"
    with fs.open(url, "wb") as f:
        f.write(logs[1].read_bytes())
    try:
        # the memory filesystem lives in this process: replay here
        result = fleet.run_batch([url], tmp_path, workers=0, progress=False)
    finally:
        fs.rm(url)
    assert result.records[0]["status"] == "ok", result.records[0]
    assert (tmp_path / "replays" / logs[1].name).read_bytes() == sequential[logs[1].name]


def test_a_scheduler_without_the_fleet_extra_names_the_extra(tmp_path, logs):
    code = ("import sys; sys.modules['distributed'] = None; from firmware_py.__main__ import main; "
            f"sys.exit(main(['replay-batch', {str(logs[0])!r}, '--out', {str(tmp_path / 'o')!r}, "
            "'--scheduler', 'local']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(),
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("error: 'replay-batch --scheduler local' needs the [fleet] extra: "
                                   "pip install 'susp-controller[fleet]'")


def test_a_second_run_on_the_same_directory_is_refused(tmp_path, logs, capsys):
    out = tmp_path / "out"
    out.mkdir()
    with fleet.exclusive_run(out.resolve()):
        assert fleet.main([str(logs[0]), "--out", str(out), "--workers", "0", "--quiet"]) == fleet.EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another replay-batch is writing" in err
    assert fleet.main([str(logs[0]), "--out", str(out), "--workers", "0", "--quiet"]) == fleet.EXIT_OK


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_other_output_formats_are_the_bytes_of_a_single_replay(tmp_path, logs, suffix):
    fleet.run_batch([str(logs[0])], tmp_path / "out", workers=0, output_format=suffix,
                    progress=False)
    single = tmp_path / f"single{suffix}"
    rp.replay(logs[0], single, load_config())
    assert (tmp_path / "out" / "replays" / f"{logs[0].stem}{suffix}").read_bytes() == single.read_bytes()

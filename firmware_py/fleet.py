"""``python -m firmware_py replay-batch INPUTS... --out DIR``: every recorded log through the
controller, on a process pool or a Dask cluster, resumable, with a fleet report.

Each log is one task (``replay_task``, a pure top-level function): it replays the log with
``firmware_py.replay.replay`` (the function ``firmware_py replay LOG -o OUT`` calls, so the output
is byte-identical to that command's) into ``DIR/replays/<name>``, writes the log's one-line JSON
summary next to it (``<name>.summary.json``) and, with ``--compare REFDIR``, compares the output
with ``REFDIR/replays/<name>`` (a reference run of replay-batch, e.g. the released version's).
Outputs are written to a temporary name and renamed, so a task that dies half-way (its worker
killed) leaves nothing that looks finished; Dask reschedules it on another worker.

``DIR/manifest.jsonl`` records every finished log, one JSON line appended (and flushed to disk)
as it finishes, keyed by the input's path, size and modification time. A rerun skips the logs
whose key it finds with status ``ok`` and whose output is still there; a changed or failed log is
replayed again. The summaries are deterministic (no wall-clock values): the same inputs give the
same bytes whatever the executor, the worker count or the completion order. Wall and CPU time per
log are in the manifest only.

Exit status: 0 every log replayed (and, with --compare, identical within tolerance), 1 --compare
found differences (or a reference output is missing), 2 usage (no input matched, a bad
--scheduler, a missing extra), 3 at least one log could not be read (each is reported with its
error; the others finish), 130 interrupted (the manifest keeps what finished).
"""
from __future__ import annotations

import argparse
import glob
import contextlib
import json
import logging
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from firmware_py.executor import add_scheduler_arguments

EXIT_OK = 0
EXIT_DIFFERENT = 1
EXIT_USAGE = 2
EXIT_FAILED = 3
EXIT_INTERRUPTED = 130

MANIFEST = "manifest.jsonl"
LOCK = ".replay-batch.lock"
REPLAYS = "replays"
SUMMARY_SUFFIX = ".summary.json"
PARTIAL = ".partial"
MAX_COUNTED_DIFFERENCES = 1000
FIRST_DIFFERENCES = 5
OUTPUT_FORMATS = (".log", ".asc", ".blf")
MANIFEST_SUFFIXES = (".txt", ".lst", ".list", ".manifest")


class BatchUsageError(ValueError):
    """A bad argument the user can fix; its text is the one line to print."""


# ------------------------------------------------------------------------------------------
# Inputs
# ------------------------------------------------------------------------------------------
def _is_url(text: str) -> bool:
    return "://" in text and not text.startswith("file://")


def _log_suffixes() -> set[str]:
    from can.io.player import MESSAGE_READERS  # noqa: PLC0415

    return set(MESSAGE_READERS) | {".log"}


def _is_log(path: Path, suffixes: set[str]) -> bool:
    from firmware_py.replay import _format_suffix  # noqa: PLC0415

    return path.is_file() and _format_suffix(path) in suffixes and not path.name.endswith(SUMMARY_SUFFIX)


def _expand_one(text: str, suffixes: set[str], base: Path | None = None) -> list[str]:
    if _is_url(text):
        return [text]
    if text.startswith("file://"):
        text = text[len("file://"):]
    path = Path(text)
    if base is not None and not path.is_absolute():
        path = base / path
    if path.is_dir():
        return sorted(str(p) for p in path.rglob("*") if _is_log(p, suffixes))
    if path.is_file():
        if path.suffix.lower() in MANIFEST_SUFFIXES:
            return _read_manifest_list(path, suffixes)
        return [str(path)]
    if glob.has_magic(str(path)):
        return sorted(p for p in glob.glob(str(path), recursive=True) if _is_log(Path(p), suffixes))
    raise BatchUsageError(f"{text}: no such file, directory or matching glob: give logs, "
                          "directories of logs, globs or a list file (.txt) of logs")


def _read_manifest_list(path: Path, suffixes: set[str]) -> list[str]:
    """A list file: one log (path, glob, directory or URL) a line; '#' starts a comment;
    relative paths are relative to the list file."""
    out: list[str] = []
    for line in path.read_text("utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.extend(_expand_one(line, suffixes, base=path.parent))
    return out


def expand_inputs(inputs: list[str]) -> list[str]:
    """Every log the arguments name, each once, in a stable order (the order of the arguments,
    each directory or glob sorted)."""
    suffixes = _log_suffixes()
    seen: dict[str, None] = {}
    for text in inputs:
        for item in _expand_one(text, suffixes):
            key = item if _is_url(item) else os.path.abspath(item)
            seen.setdefault(key, None)
    if any(_is_url(item) for item in seen):
        _require_fsspec()
    return list(seen)


def _require_fsspec():
    try:
        import fsspec  # noqa: PLC0415
    except ImportError:
        raise BatchUsageError("a URL input needs the fsspec package (and its filesystem's, e.g. "
                              "s3fs): pip install fsspec, or copy the logs to a local path") from None
    return fsspec


def input_key(item: str) -> dict:
    """What identifies one version of an input: path, size and modification time."""
    if _is_url(item):
        info = _require_fsspec().core.url_to_fs(item)[0].info(item)
        mtime = info.get("mtime") or info.get("LastModified") or info.get("last_modified")
        return {"input": item, "size": info.get("size"), "mtime": str(mtime) if mtime else None}
    st = os.stat(item)
    return {"input": item, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def output_names(items: list[str], output_format: str) -> list[str]:
    """Output names relative to DIR/replays: each input's path below the inputs' common
    directory (for URLs: below their common prefix), with the output format's suffix."""
    from firmware_py.replay import _format_suffix  # noqa: PLC0415

    if not items:
        return []
    local = [i if not _is_url(i) else i.split("://", 1)[1] for i in items]
    parents = [os.path.dirname(p) for p in local]
    root = os.path.commonpath(parents) if len(set(p.startswith("/") for p in parents)) == 1 else ""
    names = []
    for path in local:
        rel = os.path.relpath(path, root) if root else path.lstrip("/")
        name = Path(rel)
        suffix = _format_suffix(name)
        stem = name.name
        if stem.lower().endswith(".gz"):
            stem = stem[:-3]
        if suffix and stem.lower().endswith(suffix):
            stem = stem[:-len(suffix)]
        names.append(str(name.with_name(stem + output_format)))
    return names


# ------------------------------------------------------------------------------------------
# The task
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayTask:
    input: str
    output: str           # the replay output's path
    reference: str | None  # --compare: the reference output's path
    config_path: str | None
    mode: str | None
    time_tolerance_s: float = 1e-6


def _load_config(path: str | None):
    from firmware_py.config import load_config  # noqa: PLC0415

    return load_config(path)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, "utf-8")
    os.replace(tmp, path)


def command_stats(output: Path) -> dict:
    """DAMPER_CMD currents the controller sent: count, mean, r.m.s. and maximum per corner."""
    import numpy as np  # noqa: PLC0415

    from firmware_py.codec import DAMPER_CMD, load_database  # noqa: PLC0415
    from firmware_py.replay import read_log  # noqa: PLC0415

    message = load_database().get_message_by_frame_id(DAMPER_CMD)
    signals = [s for s in message.signals if s.name.startswith("Current_")]
    payloads = bytearray()
    count = 0
    for msg in read_log(output):
        if msg.arbitration_id == DAMPER_CMD and len(msg.data) == 8:
            payloads += msg.data
            count += 1
    words = np.frombuffer(bytes(payloads), dtype="<u8")
    out: dict = {"damper_cmd_frames": count}
    for s in signals:
        raw = (words >> np.uint64(s.start)) & np.uint64((1 << s.length) - 1)
        amps = raw.astype(np.float64) * float(s.scale) + float(s.offset)
        corner = s.name.removeprefix("Current_")
        out[corner] = ({"mean_A": float(np.mean(amps)), "rms_A": float(np.sqrt(np.mean(amps * amps))),
                        "max_A": float(np.max(amps))} if count else None)
    return out


def fleet_summary(info: dict, name: str, commands: dict, comparison: dict | None) -> dict:
    """The one-line summary of a log: the replay's --json summary reduced to what the fleet
    report ranks by, without wall-clock values."""
    duration = info["log_time"]["duration_s"] or 0.0
    faults = info["faults"]
    e2e_errors = sum(v for c in faults["e2e"].values() for k, v in c.items() if k != "ok")
    fault_counts = {
        "status_flag_cycles": faults["status_flag_cycles"],
        "e2e_errors": e2e_errors,
        "timeouts": sum(faults["timeouts"].values()),
        "plausibility": sum(faults["plausibility"].values()),
        "bus_errors": sum(faults["bus_errors"].values()),
        "overruns": faults["overruns"],
        "mode_req_invalid": faults["mode_req_invalid"],
        "mode_req_lost": faults["mode_req_lost"],
        "control_law_errors": faults["control_law_errors"],
        "malformed_records": info["malformed"]["count"],
    }
    fault_counts["total"] = sum(v for k, v in fault_counts.items() if k != "status_flag_cycles")
    return {
        "name": name,
        "frames": info["frames"]["total"],
        "frames_written": info["frames"]["written"],
        "cycles": info["cycles"],
        "duration_s": duration,
        "time_per_state_s": {state: share * duration for state, share in info["state_share"].items()},
        "transitions": len(info["transitions"]),
        "final_state": info["final"]["state"],
        "faults": fault_counts,
        "commands": commands,
        "compare": comparison,
    }


def _compare(output: Path, reference: str, tolerance: float) -> dict:
    from firmware_py.replay import compare_logs  # noqa: PLC0415

    if not os.path.isfile(reference):
        return {"reference": reference, "missing_reference": True, "differences": None,
                "different": True}
    n_out, n_ref, diffs = compare_logs(output, reference, time_tolerance_s=tolerance,
                                       max_differences=MAX_COUNTED_DIFFERENCES)
    return {"reference": reference, "missing_reference": False, "frames_out": n_out,
            "frames_ref": n_ref, "differences": len(diffs),
            "differences_capped": len(diffs) >= MAX_COUNTED_DIFFERENCES,
            "different": bool(diffs) or n_out != n_ref,
            "first": [{"index": d.index, "time_s": d.time_s, "frame": d.frame, "signal": d.signal,
                       "out": str(d.out_value), "ref": str(d.ref_value)}
                      for d in diffs[:FIRST_DIFFERENCES]]}


def _local_copy(url: str, suffix: str) -> str:
    """A URL input copied to a local temporary file (the readers take a path)."""
    fsspec = _require_fsspec()
    fd, tmp = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as dst, fsspec.open(url, "rb") as src:
        while chunk := src.read(1 << 20):
            dst.write(chunk)
    return tmp


@contextlib.contextmanager
def _quiet_runtime_log():
    """The runtime's per-event warnings (a frame lost, ...) are counted in the summary; across
    thousands of logs on stderr they would bury the progress and the errors."""
    logger = logging.getLogger("firmware_py.runtime")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def replay_task(task: ReplayTask) -> dict:
    """One log: replay, summary, comparison. Returns the manifest record's body: status ``ok``
    with the summary, or ``failed`` with the error (a log that cannot be read fails alone)."""
    from firmware_py.replay import _format_suffix, replay, summary  # noqa: PLC0415
    from firmware_py.types import ControlMode  # noqa: PLC0415

    output = Path(task.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    # the same suffix: the writer is chosen by it
    partial = output.with_name(f".{output.stem}.{os.getpid()}{PARTIAL}{output.suffix}")
    local = task.input
    started = time.perf_counter()
    cpu_started = time.process_time()
    try:
        if _is_url(task.input):
            local = _local_copy(task.input, "".join(Path(task.input.split("://", 1)[1]).suffixes))
        config = _load_config(task.config_path)
        mode = ControlMode.from_cli(task.mode) if task.mode else None
        with _quiet_runtime_log():
            result = replay(Path(local), partial, config, mode)
        os.replace(partial, output)
        info = summary(result, task.input, task.output)
        comparison = (_compare(output, task.reference, task.time_tolerance_s)
                      if task.reference is not None else None)
        record = fleet_summary(info, output.name, command_stats(output), comparison)
        _atomic_write_text(output.with_name(output.name + SUMMARY_SUFFIX),
                           json.dumps(record, sort_keys=True) + "\n")
        return {"status": "ok", "summary": record, "wall_time_s": time.perf_counter() - started,
                "cpu_time_s": time.process_time() - cpu_started}
    except Exception as exc:  # noqa: BLE001 - one log's failure is reported, the others go on
        partial.unlink(missing_ok=True)
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "wall_time_s": time.perf_counter() - started,
                "cpu_time_s": time.process_time() - cpu_started}
    finally:
        if local != task.input:
            os.unlink(local)


# ------------------------------------------------------------------------------------------
# Manifest
# ------------------------------------------------------------------------------------------
def read_manifest(out_dir: Path) -> dict[str, dict]:
    """The latest record per input of ``DIR/manifest.jsonl`` (a torn last line is ignored)."""
    path = out_dir / MANIFEST
    records: dict[str, dict] = {}
    if not path.exists():
        return records
    for line in path.read_text("utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        records[record["key"]["input"]] = record
    return records


def append_manifest(out_dir: Path, record: dict) -> None:
    """One line, one write on an O_APPEND descriptor, fsync'd: a crash loses at most the line
    being written, never one already there."""
    line = (json.dumps(record, sort_keys=True) + "\n").encode("utf-8")
    fd = os.open(out_dir / MANIFEST, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


def is_done(record: dict | None, key: dict, output: Path) -> bool:
    return (record is not None and record.get("status") == "ok" and record["key"] == key
            and output.exists())


# ------------------------------------------------------------------------------------------
# Progress
# ------------------------------------------------------------------------------------------
def _fmt_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Progress:
    """Logs and recorded hours done out of the total, with an ETA, on stderr: a tqdm bar when
    tqdm is installed and stderr is a terminal, else a plain line per finished log. The hours
    still to do are estimated from the input sizes (hours per byte of the logs done so far)."""

    def __init__(self, sizes: list[int], *, enabled: bool = True):
        self.sizes = sizes
        self.total_bytes = sum(sizes) or 1
        self.done_bytes = 0
        self.done = 0
        self.hours = 0.0
        self.failed = 0
        self.started = time.monotonic()
        self.enabled = enabled
        self.bar = None
        if enabled and sys.stderr.isatty():
            try:
                from tqdm import tqdm  # noqa: PLC0415 - optional, [sim]
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=len(sizes), unit="log", desc="replay-batch", file=sys.stderr,
                                dynamic_ncols=True)

    def line(self) -> str:
        elapsed = time.monotonic() - self.started
        fraction = self.done_bytes / self.total_bytes
        total_hours = self.hours / fraction if fraction > 0 else math.nan
        eta = elapsed * (1 - fraction) / fraction if fraction > 0 else math.nan
        hours = (f"{self.hours:.2f}/{total_hours:.2f} h" if math.isfinite(total_hours)
                 else f"{self.hours:.2f}/? h")
        eta_text = _fmt_duration(eta) if math.isfinite(eta) else "?"
        failed = f", {self.failed} failed" if self.failed else ""
        return f"{self.done}/{len(self.sizes)} logs, {hours}{failed}, ETA {eta_text}"

    def update(self, index: int, body: dict) -> None:
        self.done += 1
        self.done_bytes += self.sizes[index]
        if body["status"] == "ok":
            self.hours += body["summary"]["duration_s"] / 3600.0
        else:
            self.failed += 1
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix_str(self.line().split(", ", 1)[1], refresh=False)
            self.bar.update(1)
        else:
            print(f"replay-batch: {self.line()}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------------------------------
# Batch
# ------------------------------------------------------------------------------------------
@dataclass
class BatchResult:
    records: list[dict]          # manifest records of every input, in input order
    skipped: int                 # done in an earlier run
    wall_time_s: float

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.records if r["status"] != "ok"]

    @property
    def different(self) -> list[dict]:
        return [r for r in self.records if r["status"] == "ok" and (r["summary"]["compare"] or {}).get("different")]


def plan(inputs: list[str], out_dir: Path, *, reference_dir: Path | None, config_path: str | None,
         mode: str | None, output_format: str = ".log",
         time_tolerance_s: float = 1e-6) -> tuple[list[dict], list[ReplayTask]]:
    # DIR or REFDIR inside an input directory: their replay outputs are not logs to replay
    outputs = [out_dir] + ([reference_dir.resolve()] if reference_dir is not None else [])
    items = [i for i in expand_inputs(inputs)
             if _is_url(i) or not any(Path(os.path.realpath(i)).is_relative_to(d) for d in outputs)]
    if not items:
        raise BatchUsageError(f"{' '.join(inputs)}: no log found: give logs, directories of logs, "
                              "globs or a list file (.txt) of logs")
    names = output_names(items, output_format)
    keys = []
    tasks = []
    for item, name in zip(items, names):
        try:
            keys.append(input_key(item))
        except OSError as exc:
            raise BatchUsageError(f"{item}: {exc.strerror or exc}: check that the log is readable") from None
        reference = (str(reference_dir.resolve() / REPLAYS / name) if reference_dir is not None
                     else None)
        tasks.append(ReplayTask(item, str(out_dir / REPLAYS / name), reference, config_path, mode,
                                time_tolerance_s))
    return keys, tasks


def _remove_partials(tasks: list[ReplayTask]) -> None:
    """What the tasks of workers that died half-way left: their retries wrote the outputs."""
    for task in tasks:
        output = Path(task.output)
        for pattern in (f".{glob.escape(output.stem)}.*{PARTIAL}{output.suffix}",
                        f".{glob.escape(output.name)}{SUMMARY_SUFFIX}.*.tmp"):
            for stale in output.parent.glob(pattern):
                stale.unlink(missing_ok=True)


def run_batch(inputs: list[str], out_dir: Path, *, reference_dir: Path | None = None,
              config_path: str | None = None, mode: str | None = None, workers: int | None = None,
              scheduler: str | None = None, retries: int = 2, output_format: str = ".log",
              time_tolerance_s: float = 1e-6, progress: bool = True, executor=None,
              report: bool = True) -> BatchResult:
    """Replay every log the inputs name into ``out_dir``, skipping those the manifest has done;
    writes ``report.md`` (and plots; ``report=False``: not). ``executor``: one to use instead of
    making one."""

    started = time.perf_counter()
    out_dir = out_dir.resolve()   # workers elsewhere (Dask) see the same paths on a shared disk
    out_dir.mkdir(parents=True, exist_ok=True)
    if config_path is not None:
        _load_config(config_path)   # a bad configuration is one error here, not one per log
        config_path = str(Path(config_path).resolve())
    keys, tasks = plan(inputs, out_dir, reference_dir=reference_dir, config_path=config_path,
                       mode=mode, output_format=output_format, time_tolerance_s=time_tolerance_s)
    with exclusive_run(out_dir):
        return _run_planned(out_dir, keys, tasks, workers=workers, scheduler=scheduler,
                            retries=retries, progress=progress, executor=executor, report=report,
                            started=started)


@contextlib.contextmanager
def exclusive_run(out_dir: Path):
    """One run per output directory: a second one would take the first one's temporary files
    for those of dead workers, and both would replay the same logs."""
    import fcntl  # noqa: PLC0415

    fd = os.open(out_dir / LOCK, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise BatchUsageError(f"{out_dir}: another replay-batch is writing this directory: "
                                  "wait for it, or give another --out") from None
        yield
    finally:
        os.close(fd)


def _run_planned(out_dir: Path, keys: list[dict], tasks: list[ReplayTask], *, workers, scheduler,
                 retries, progress, executor, report, started) -> BatchResult:
    from firmware_py.executor import make_executor, run_ordered  # noqa: PLC0415

    done = read_manifest(out_dir)
    records: list[dict | None] = [None] * len(tasks)
    todo = []
    for i, (key, task) in enumerate(zip(keys, tasks)):
        record = done.get(key["input"])
        if (is_done(record, key, Path(task.output))
                and (task.reference is None) == (record["summary"]["compare"] is None)):
            records[i] = record
        else:
            todo.append(i)
    skipped = len(tasks) - len(todo)
    if skipped and progress:
        print(f"replay-batch: {skipped} of {len(tasks)} logs done in an earlier run, skipped",
              file=sys.stderr)
    meter = Progress([keys[i]["size"] or 0 for i in todo], enabled=progress)

    def finished(j: int, body: dict) -> None:
        i = todo[j]
        record = {"key": keys[i], "output": tasks[i].output, **body}
        append_manifest(out_dir, record)
        records[i] = record
        meter.update(j, body)
        if body["status"] != "ok":
            print(f"error: {tasks[i].input}: {body['error']}", file=sys.stderr)

    if todo:
        own = executor is None
        if own:
            if workers is None:
                workers = os.cpu_count() or 1
            executor = make_executor(min(workers, len(todo)), scheduler, retries=retries)
        try:
            run_ordered(executor, replay_task, [tasks[i] for i in todo], on_done=finished)
        except BaseException:
            # interrupted (or the cluster lost): what finished is in the manifest; do not wait
            # for the rest
            meter.close()
            if own:
                executor.shutdown(wait=False, cancel_futures=True)
            raise
        meter.close()
        if own:
            executor.shutdown()
        _remove_partials([tasks[i] for i in todo])
    result = BatchResult([r for r in records if r is not None], skipped,
                         time.perf_counter() - started)
    if report:
        from firmware_py.fleet_report import write_report  # noqa: PLC0415

        write_report(out_dir, result.records)
    return result


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------
def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m firmware_py replay-batch",
        description="Replay many recorded CAN logs through the controller (one task per log) on a "
                    "process pool or a Dask cluster; resumable; writes a fleet report.",
        epilog="exit status: 0 every log replayed (and identical with --compare), 1 --compare found "
               "differences or a reference is missing, 2 usage, 3 at least one log could not be "
               "read (the others finish), 130 interrupted")
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="logs, directories of logs, globs, or a list file (.txt: one log a "
                             "line); URLs need fsspec")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--compare", metavar="REFDIR", type=Path,
                        help="a reference replay-batch output directory to compare with")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: the CPU count; 0 = this process)")
    add_scheduler_arguments(parser)
    parser.add_argument("--format", dest="output_format", default=".log", choices=OUTPUT_FORMATS,
                        help="replay output format (default .log, candump)")
    parser.add_argument("--config", help="configuration file (merged over the defaults)")
    parser.add_argument("--mode", choices=("sky-cg", "sky-ra", "comfort-ra", "safe"),
                        help="mode until a log's first ModeReq")
    parser.add_argument("--time-tolerance", type=float, default=1e-6,
                        help="allowed timestamp difference for --compare (s, default 1e-6)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("-v", "--verbose", action="store_true", help="tracebacks on errors")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    from firmware_py.executor import SchedulerAddressError, check_scheduler  # noqa: PLC0415
    from firmware_py.extras import report_missing_extra  # noqa: PLC0415

    try:
        check_scheduler(args.scheduler)
        if args.workers is not None and args.workers < 0:
            raise BatchUsageError(f"--workers {args.workers}: give 0 (this process) or more")
        if args.compare is not None and not args.compare.is_dir():
            raise BatchUsageError(f"{args.compare}: no such directory: give --compare the --out "
                                  "directory of a reference replay-batch run")
        result = run_batch(args.inputs, args.out, reference_dir=args.compare,
                           config_path=args.config, mode=args.mode, workers=args.workers,
                           scheduler=args.scheduler, retries=args.retries,
                           output_format=args.output_format, time_tolerance_s=args.time_tolerance,
                           progress=not args.quiet)
    except (BatchUsageError, SchedulerAddressError) as exc:
        if args.verbose:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ImportError as exc:
        if args.verbose:
            raise
        return report_missing_extra(f"'replay-batch --scheduler {args.scheduler}'", exc)
    except OSError as exc:
        if args.verbose:
            raise
        print(f"error: {exc.filename or args.out}: {exc.strerror or exc}: check that the output "
              "directory is writable", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("interrupted: the manifest keeps the logs that finished; rerun to resume",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    n = len(result.records)
    hours = sum(r["summary"]["duration_s"] for r in result.records if r["status"] == "ok") / 3600
    print(f"replay-batch: {n} logs ({result.skipped} skipped as done), {hours:.2f} h of log, "
          f"{len(result.failed)} failed, {len(result.different)} different; "
          f"{result.wall_time_s:.1f} s; report: {args.out / 'report.md'}", file=sys.stderr)
    if result.failed:
        return EXIT_FAILED
    if result.different:
        return EXIT_DIFFERENT
    return EXIT_OK


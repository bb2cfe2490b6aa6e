"""CAN log files of the controller: one python-can Listener, rotated by size when configured.

``open_can_log(path, config.logging)`` returns ``can.Logger(path)`` when
``logging.rotate_max_bytes`` is 0, else a ``can.SizedRotatingLogger`` with this module's
``namer``/``rotator`` hooks:

- the active file is always ``path`` (``drive.log``); a full file is renamed to
  ``drive_000001.log`` (sequence numbers increase and survive restarts: the next number follows
  the highest one on disk) and, with ``compress_rotated``, gzip-compressed to
  ``drive_000001.log.gz`` on a background thread so the control loop never waits for zlib
  (BLF is already zlib-compressed inside and is never gzipped; python-can cannot read gzipped BLF);
- at most ``rotate_count`` rotated files are kept: the oldest beyond that are deleted;
- a non-empty ``path`` left by a previous run (a crash, a service restart) is moved to the next
  rotated name instead of being truncated, with or without rotation.

No frame is lost across a rotation: python-can checks the size before writing each frame and
writes that frame to the new file. Writing is serialised by a lock, so a receive thread and the
control loop may log to the same Listener. python-can's readers read every rotated file
(``can.LogReader`` handles ``.gz``).

``BackgroundLog`` puts any of these writers on a thread of its own behind a bounded queue: the
receive thread and the control loop only enqueue (never wait for the disk), a full queue drops
the frame (counted), a failing write (a full disk: ENOSPC) is counted and logged, never raised,
and ``stop()`` flushes and stops the writer exactly once.
"""
from __future__ import annotations

import copy
import errno
import gzip
import logging
import os
import queue
import re
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import can

from firmware_py.scheduler import leave_stop_signals_to_main_thread, set_thread_scheduling

log = logging.getLogger("firmware_py.canlog")

SEQUENCE_DIGITS = 6
# The gzip level trades CPU for size; 6 is zlib's default and compresses candump text ~5:1.
GZIP_LEVEL = 6


def split_log_name(path: str | os.PathLike) -> tuple[Path, str, str]:
    """(directory, stem, suffix) with the format suffix kept whole: ``a/drive.log`` ->
    (``a``, ``drive``, ``.log``)."""
    p = Path(path)
    return p.parent, p.stem, p.suffix


def shadow_log_path(path: str | os.PathLike) -> Path:
    """Where shadow (listen-only) mode logs the frames it would have sent: ``<log>.shadow<ext>``,
    same format as the main log (``drive.log`` -> ``drive.shadow.log``)."""
    directory, stem, suffix = split_log_name(path)
    return directory / f"{stem}.shadow{suffix}"


def meta_path(path: str | os.PathLike) -> Path:
    """The start-up report sidecar next to a CAN log: ``<log>.meta.json``."""
    p = Path(path)
    return p.with_name(p.name + ".meta.json")


class RotationNames:
    """The numbered names of a log's rotated files: ``drive.log`` -> ``drive_000001.log[.gz]``."""

    def __init__(self, base: str | os.PathLike):
        self.base = Path(os.path.abspath(base))
        self.directory, self.stem, self.suffix = split_log_name(self.base)
        # python-can reads ``x.log.gz`` only when the name has exactly two suffixes, so any
        # dot in the stem becomes an underscore in the rotated names.
        self.rotated_stem = self.stem.replace(".", "_")
        self._pattern = re.compile(
            rf"^{re.escape(self.rotated_stem)}_(\d{{{SEQUENCE_DIGITS}}}){re.escape(self.suffix)}(\.gz)?$")
        numbers = [seq for seq, _ in self._scan()]
        self.next_sequence = max(numbers, default=0) + 1

    def _scan(self) -> list[tuple[int, Path]]:
        return sorted((int(m.group(1)), e) for e in self.directory.iterdir()
                      if (m := self._pattern.match(e.name)))

    def next_name(self) -> Path:
        name = f"{self.rotated_stem}_{self.next_sequence:0{SEQUENCE_DIGITS}d}{self.suffix}"
        self.next_sequence += 1
        return self.directory / name

    def rotated(self) -> list[list[Path]]:
        """Rotated files, oldest first; one entry per sequence number (a file being compressed
        exists twice for a moment, plain and ``.gz``)."""
        groups: dict[int, list[Path]] = {}
        for seq, entry in self._scan():
            groups.setdefault(seq, []).append(entry)
        return [groups[k] for k in sorted(groups)]

    def prune(self, keep: int) -> list[Path]:
        """Delete the oldest rotated files beyond ``keep``; returns what was deleted."""
        groups = self.rotated()
        deleted = []
        for group in groups[: max(0, len(groups) - keep)]:
            for entry in group:
                try:
                    entry.unlink()
                    deleted.append(entry)
                except FileNotFoundError:
                    pass
        return deleted

    def preserve_existing(self, keep: int) -> Path | None:
        """A non-empty log left by a previous run (a crash, a restart) is moved aside, never
        truncated: it is the log one wants after a failure."""
        if self.base.exists() and self.base.stat().st_size > 0:
            dest = self.next_name()
            os.replace(self.base, dest)
            self.prune(keep)
            return dest
        return None


class RotatingCanLog(can.SizedRotatingLogger):
    """``can.SizedRotatingLogger`` with numbered, optionally compressed, bounded rotation."""

    def __init__(self, base_filename: str | os.PathLike, max_bytes: int, keep: int,
                 compress: bool, **writer_kwargs: Any):
        self.names = RotationNames(base_filename)
        self.loggable = loggable_for(base_filename)
        self.keep = keep
        # gzip'd BLF cannot be read back by python-can; BLF compresses its containers anyway.
        self.compress = compress and self.names.suffix.lower() != ".blf"
        self._lock = threading.Lock()
        self._jobs: queue.Queue[Path | None] = queue.Queue()
        self._worker: threading.Thread | None = None
        self.compress_failures: list[str] = []
        previous = self.names.preserve_existing(keep)
        if previous is not None and self.compress:
            self._submit(previous)
        # python-can's default name embeds the wall-clock time; a sequence number sorts, is
        # unique across restarts and tells the order without parsing dates.
        self.namer = lambda _default: str(self.names.next_name())
        self.rotator = self._rotate
        super().__init__(base_filename, max_bytes=max_bytes, **writer_kwargs)

    def rotated_files(self) -> list[Path]:
        """Rotated files on disk, oldest first (the compressed one when both exist)."""
        return [group[-1] for group in self.names.rotated()]

    # -- rotation ----------------------------------------------------------------------------
    def _rotate(self, source: str, dest: str) -> None:
        if not os.path.exists(source):
            return
        os.replace(source, dest)  # atomic and instant: the loop only pays for a rename
        if self.compress:
            self._submit(Path(dest))
        else:
            self.names.prune(self.keep)

    def _submit(self, path: Path) -> None:
        if self._worker is None or not self._worker.is_alive():
            self._worker = threading.Thread(target=self._compress_loop, name="canlog-gzip",
                                            daemon=True)
            self._worker.start()
        self._jobs.put(path)

    def _compress_loop(self) -> None:
        leave_stop_signals_to_main_thread()
        set_thread_scheduling(0)   # zlib must never compete with the control loop
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                self._gzip(job)
                self.names.prune(self.keep)
            finally:
                self._jobs.task_done()

    def _gzip(self, path: Path) -> None:
        target = path.with_name(path.name + ".gz")
        partial = path.with_name(path.name + ".gz.part")
        try:
            with open(path, "rb") as src, gzip.open(partial, "wb", compresslevel=GZIP_LEVEL) as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
            os.replace(partial, target)
            os.remove(path)
        except OSError as exc:
            # keep the uncompressed file: losing data to save space is the wrong trade
            self.compress_failures.append(f"{path}: {exc}")
            if partial.exists():
                partial.unlink()

    # -- Listener ----------------------------------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        msg = self.loggable(msg)
        with self._lock:
            super().on_message_received(msg)

    def flush_compression(self) -> None:
        """Wait until every rotated file is compressed and pruned."""
        if self._worker is not None:
            self._jobs.join()

    def stop(self) -> None:
        with self._lock:
            super().stop()
        if self._worker is not None and self._worker.is_alive():
            self._jobs.put(None)
            self._worker.join()
        self._worker = None


# python-can's BLF writer stores channel2int(msg.channel) + 1 in 16 bits
BLF_CHANNEL_LIMIT = 0xFFFF


def blf_loggable(msg: can.Message) -> can.Message:
    """``msg`` as python-can's BLF writer can store it. A bus whose channel name ends in a large
    number (a virtual bus "hil-20261218", an adapter's serial number) would make the writer raise
    for every frame; such a frame is written on the writer's own channel instead."""
    number = can.util.channel2int(msg.channel)
    if number is None or 0 <= number < BLF_CHANNEL_LIMIT:
        return msg
    stored = copy.copy(msg)
    stored.channel = None
    return stored


def _unchanged(msg: can.Message) -> can.Message:
    return msg


def loggable_for(path: str | os.PathLike):
    """What a frame goes through before the writer of ``path``'s format takes it."""
    return blf_loggable if Path(path).suffix.lower() == ".blf" else _unchanged


class LockedLogger(can.Listener):
    """``can.Logger`` behind a lock, for a Listener fed by more than one thread."""

    def __init__(self, writer: can.io.generic.MessageWriter, loggable=_unchanged):
        self.writer = writer
        self.loggable = loggable
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        msg = self.loggable(msg)
        with self._lock:
            self.writer.on_message_received(msg)

    def file_size(self) -> int | None:
        size = getattr(self.writer, "file_size", None)
        return size() if callable(size) else None

    def stop(self) -> None:
        with self._lock:
            self.writer.stop()


# Formats whose python-can reader or writer needs a package python-can does not depend on.
OPTIONAL_FORMAT_PACKAGES = {".mf4": ("asammdf", "python-can[mf4]")}


def format_suffix(path: Path) -> str:
    """The suffix that names the log format: ``x.log.gz`` -> ``.log``."""
    suffixes = [s.lower() for s in Path(path).suffixes]
    if suffixes and suffixes[-1] == ".gz" and len(suffixes) >= 2:
        return suffixes[-2]
    return suffixes[-1] if suffixes else ""


def log_format_problem(path: str | os.PathLike, role: str, supported=None) -> str | None:
    """Why python-can cannot handle a log at ``path`` (a suffix it has no reader or writer for,
    or a format whose optional package is missing), as one line naming the fix; None when it
    can. ``supported``: the suffixes python-can handles for this role (default: its writers)."""
    import importlib.util  # noqa: PLC0415

    if supported is None:
        from can.io.logger import MESSAGE_WRITERS as supported  # noqa: PLC0415, N811
    path = Path(path)
    kind = format_suffix(path)
    known = sorted(set(supported) | {".log"})
    if kind not in known:
        return (f"{path}: unknown {role} log format {kind or '(no suffix)'!r}: give the file one of "
                f"the suffixes {', '.join(known)} (text formats may end in .gz)")
    needed = OPTIONAL_FORMAT_PACKAGES.get(kind)
    if needed and importlib.util.find_spec(needed[0]) is None:
        return (f"{path}: {kind} needs the package {needed[0]}, which is not "
                f"installed: pip install '{needed[1]}' (or {needed[0]})")
    return None


def open_can_log(path: str | os.PathLike, logging_config: Any, **writer_kwargs: Any) -> can.Listener:
    """A Listener that writes every frame it receives to ``path`` (format from the suffix).

    ``logging_config`` is ``config.logging`` (``rotate_max_bytes``, ``rotate_count``,
    ``compress_rotated``). Call ``stop()`` at the end so buffered frames reach the disk.
    """
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if logging_config.rotate_max_bytes > 0:
        return RotatingCanLog(path, logging_config.rotate_max_bytes, logging_config.rotate_count,
                              logging_config.compress_rotated, **writer_kwargs)
    RotationNames(path).preserve_existing(logging_config.rotate_count)
    return LockedLogger(can.Logger(path, **writer_kwargs), loggable_for(path))


# Frames a BackgroundLog holds for its writer: at the controller's ~500 frames/s, about 30 s of
# a stalled disk (an fsync storm, a slow SD card) before frames are dropped; ~300 bytes each.
LOG_QUEUE_FRAMES = 16384
# How long stop() waits in all for the writer to write what is queued: a stuck disk must not
# keep the process from ending; a frame log and a shadow log together stay inside systemd's
# TimeoutStopSec (5 s), and the fail-safe frames have gone out before either is stopped.
LOG_STOP_TIMEOUT_S = 2.0
_STOP_WRITER = object()


class BackgroundLog(can.Listener):
    """A frame log written on its own thread (normal scheduling), fed through a bounded queue.

    ``on_message_received`` never blocks: a full queue drops the frame (``dropped``). A writer
    that raises OSError (ENOSPC, EIO) costs that frame (``write_failures``, ``last_error``); the
    first failure of a run of them and the recovery are logged, the thread carries on. ``stop()``
    (idempotent) writes what is queued, then stops the writer once: the file is complete
    (BLF's footer, ASC's end marker) when it returns, unless the disk is stuck beyond
    ``stop_timeout_s`` (then ``stop()`` returns False and the thread is left behind).
    """

    def __init__(self, writer: can.Listener, *, name: str = "frame log",
                 max_queued: int = LOG_QUEUE_FRAMES, stop_timeout_s: float = LOG_STOP_TIMEOUT_S):
        self.writer = writer
        self.name = name
        self.stop_timeout_s = stop_timeout_s
        self._queue: queue.Queue = queue.Queue(maxsize=max_queued)
        self.written = 0
        self.dropped = 0
        self.write_failures = 0
        self.last_error: str | None = None
        self._failing = False
        self._stopped = False
        self._thread = threading.Thread(target=self._write_loop, name=f"canlog-{name.split()[0]}",
                                        daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        if self._stopped:
            return
        try:
            self._queue.put_nowait(msg)
        except queue.Full:
            self.dropped += 1

    def _write_loop(self) -> None:
        leave_stop_signals_to_main_thread()
        set_thread_scheduling(0)   # the disk may wait; the control loop must not wait for it
        get, writer = self._queue.get, self.writer
        while True:
            msg = get()
            if msg is _STOP_WRITER:
                break
            try:
                writer.on_message_received(msg)
            except Exception as exc:   # noqa: BLE001 - a disk error or a frame the format cannot hold:
                self._failed(exc)      # counted and reported; the writer thread must go on
            else:
                self.written += 1
                if self._failing:
                    self._failing = False
                    log.warning("%s written again (%d write failure(s) so far)", self.name,
                                self.write_failures,
                                extra={"fields": {"event": "log_write_recovered",
                                                  "failures": self.write_failures}})
        try:
            writer.stop()
        except OSError as exc:
            self._failed(exc)

    def _failed(self, exc: Exception) -> None:
        self.write_failures += 1
        if isinstance(exc, OSError):
            self.last_error = f"{errno.errorcode.get(exc.errno, exc.errno)}: {exc.strerror or exc}"
        else:
            self.last_error = f"{type(exc).__name__}: {exc}"
        if not self._failing:
            self._failing = True
            log.error("%s write failed: %s (frames are dropped from the log; the controller "
                      "carries on)", self.name, exc,
                      extra={"fields": {"event": "log_write_failed", "error": self.last_error}})

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    def stop(self) -> bool:
        """Flush and stop the writer (once); True when everything queued reached the writer."""
        deadline = time.monotonic() + self.stop_timeout_s
        if not self._stopped:
            self._stopped = True
            try:
                self._queue.put(_STOP_WRITER, timeout=self.stop_timeout_s)
            except queue.Full:
                log.error("%s: writer stuck, %d frame(s) not written", self.name, self.queued)
                return False
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.error("%s: writer did not finish within %.1f s", self.name, self.stop_timeout_s)
            return False
        return True

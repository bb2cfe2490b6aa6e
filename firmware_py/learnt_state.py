"""The estimates' learnt state on disk, kept across restarts (``[estimator] state_file``).

A production ECU keeps its adaptation values (sensor offsets learnt while driving) in non-volatile
memory, so that a restart does not start from the factory value. Here that is one small JSON file:

    {"format": "susp-controller learnt state", "version": 1, "written_unix_s": ...,
     "gravity_m_per_s2": 9.81, "heave_accel_offset_m_per_s2": 0.0497,
     "heave_accel_offset_averaged_s": 60.0}

``LearntStateFile.save`` writes it atomically: a temporary file in the same directory, fsync,
``os.replace`` over the old one, fsync of the directory. A process killed at any instant leaves
either the previous complete file or the new complete one, never a partial one (at most a
temporary file beside it, which the next start removes).

``LearntStateFile.load`` takes nothing on trust: a missing file is a first start; a file that is
not the format and version above, is older than ``state_max_age_s``, was written by a clock ahead
of this one, was learnt under another gravity, or holds an offset beyond
``heave_offset_max_m_per_s2`` is ignored with its reason (the runner logs it once, as a warning),
and the controller starts from the zero prior. Loading never raises.

``LearntStateKeeper`` decides when to write: as soon as the law's state is learnt, then every
``state_write_interval_s`` and once at the end of the run. In the runtime the writes run on a helper
thread (the loop only hands over the latest value and never waits for the disk); a failing write is
counted and reported, never fatal.
"""
from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from pathlib import Path

from firmware_py.control.estimator import LearntState
from firmware_py.scheduler import leave_stop_signals_to_main_thread

FORMAT = "susp-controller learnt state"
VERSION = 1
# A file stamped up to this far in the future is taken as written now (clock adjustments).
CLOCK_SKEW_S = 60.0

log = logging.getLogger("firmware_py.learnt_state")


class LearntStateFile:
    """One state file: validated reads, atomic writes. ``clock``: wall time (s since the epoch)."""

    def __init__(self, path: str | os.PathLike, *, gravity_m_per_s2: float, max_age_s: float,
                 offset_max_m_per_s2: float, clock=time.time):
        self.path = Path(path)
        self.gravity_m_per_s2 = float(gravity_m_per_s2)
        self.max_age_s = float(max_age_s)
        self.offset_max_m_per_s2 = float(offset_max_m_per_s2)
        self.clock = clock

    @classmethod
    def from_config(cls, config, path: str | os.PathLike) -> "LearntStateFile":
        est = config.estimator
        return cls(path, gravity_m_per_s2=config.vehicle.gravity_m_per_s2, max_age_s=est.state_max_age_s,
                   offset_max_m_per_s2=est.heave_offset_max_m_per_s2)

    def load(self) -> tuple[LearntState | None, str]:
        """(state, "") when usable; (None, why) when absent ("absent") or ignored."""
        try:
            text = self.path.read_text("utf-8")
        except FileNotFoundError:
            return None, "absent"
        except (OSError, UnicodeDecodeError) as exc:
            return None, f"unreadable ({exc})"
        try:
            data = json.loads(text)
        except ValueError:
            return None, "not valid JSON (a damaged file)"
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            return None, f"not a {FORMAT!r} file"
        if data.get("version") != VERSION:
            return None, f"version {data.get('version')!r}, this controller reads version {VERSION}"
        written, gravity = data.get("written_unix_s"), data.get("gravity_m_per_s2")
        offset = data.get("heave_accel_offset_m_per_s2")
        averaged = data.get("heave_accel_offset_averaged_s")
        for name, value in (("written_unix_s", written), ("gravity_m_per_s2", gravity),
                            ("heave_accel_offset_m_per_s2", offset), ("heave_accel_offset_averaged_s", averaged)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                return None, f"{name} = {value!r} is not a finite number"
        age = self.clock() - written
        if age < -CLOCK_SKEW_S:
            return None, f"written {-age:.0f} s in the future (a clock ahead of this one)"
        if age > self.max_age_s:
            return None, f"stale: written {age:.0f} s ago (estimator.state_max_age_s = {self.max_age_s:g})"
        if gravity != self.gravity_m_per_s2:
            return None, (f"learnt with gravity {gravity:g} m/s2, the configuration has "
                          f"{self.gravity_m_per_s2:g}")
        if not abs(offset) <= self.offset_max_m_per_s2:
            return None, (f"implausible offset {offset:g} m/s2 (estimator.heave_offset_max_m_per_s2 = "
                          f"{self.offset_max_m_per_s2:g})")
        if not averaged > 0.0:
            return None, f"heave_accel_offset_averaged_s = {averaged!r} must be > 0"
        return LearntState(float(offset), float(averaged)), ""

    def remove_leftovers(self) -> int:
        """Removes the temporary files of writes that a kill interrupted (another process id's);
        returns how many. Never raises."""
        removed = 0
        own = f".{self.path.name}.{os.getpid()}.tmp"
        try:
            leftovers = [p for p in self.path.parent.glob(f".{self.path.name}.*.tmp") if p.name != own]
        except OSError:
            return 0
        for leftover in leftovers:
            try:
                leftover.unlink()
                removed += 1
            except OSError:
                pass
        return removed

    def save(self, state: LearntState) -> None:
        """Atomic replace (module docstring); raises OSError."""
        data = {"format": FORMAT, "version": VERSION, "written_unix_s": self.clock(),
                "gravity_m_per_s2": self.gravity_m_per_s2,
                "heave_accel_offset_m_per_s2": state.heave_accel_offset_m_per_s2,
                "heave_accel_offset_averaged_s": state.averaged_s}
        payload = (json.dumps(data, indent=1) + "\n").encode("utf-8")
        directory = self.path.parent
        temporary = directory / f".{self.path.name}.{os.getpid()}.tmp"
        try:
            fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                view = memoryview(payload)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(temporary, self.path)
        except OSError:
            try:
                os.unlink(temporary)
            except OSError:
                pass
            raise
        try:   # the rename itself durable; not every file system lets a directory be opened
            dir_fd = os.open(directory, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dir_fd)
        except OSError:
            pass
        finally:
            os.close(dir_fd)


class LearntStateKeeper:
    """When the law's learnt state is written (module docstring). ``background``: writes on a
    helper thread (the runtime), else at once in the caller (the deterministic harness)."""

    def __init__(self, store: LearntStateFile, interval_s: float, *, background: bool = True):
        self.store = store
        self.interval_s = float(interval_s)
        self.background = background
        self.restored: LearntState | None = None
        self.restore_note = ""
        self.writes = 0
        self.write_failures = 0
        self.last_error: str | None = None
        self._last_write_s = -math.inf
        self._polled = False               # a cycle ran since the start (else nothing new to write)
        self._pending: LearntState | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = False
        self._thread: threading.Thread | None = None

    def restore(self, law) -> LearntState | None:
        """Starts ``law`` from the stored state when the file is usable; one warning when a file
        is there but ignored."""
        self._last_write_s = -math.inf     # a new process: its first learnt state is written at once
        self._polled = False
        self.store.remove_leftovers()
        state, why = self.store.load()
        self.restore_note = why
        if state is None:
            if why != "absent":
                log.warning("learnt state %s ignored: %s; the estimates start from the zero prior",
                            self.store.path, why,
                            extra={"fields": {"event": "learnt_state_ignored", "reason": why}})
            return None
        start_from = getattr(law, "start_from", None)
        if start_from is None:
            return None
        start_from(state)
        self.restored = state
        log.info("estimates start from the learnt state in %s (heave offset %.4f m/s2)", self.store.path,
                 state.heave_accel_offset_m_per_s2,
                 extra={"fields": {"event": "learnt_state_restored",
                                   "heave_accel_offset_m_per_s2": state.heave_accel_offset_m_per_s2,
                "heave_accel_offset_averaged_s": state.averaged_s}})
        return state

    def poll(self, now_s: float, law) -> None:
        """After a cycle: hands the learnt state over when a write is due (never blocks)."""
        self._polled = True
        if now_s - self._last_write_s < self.interval_s:
            return
        state = _learnt(law)
        if state is None:
            return
        self._last_write_s = now_s
        self._submit(state)

    def close(self, law, timeout_s: float = 1.0) -> None:
        """The final write (every way out of the run, once a cycle ran); waits at most
        ``timeout_s`` for the disk."""
        state = _learnt(law) if self._polled else None
        if state is not None:
            self._submit(state)
        if self._thread is not None:
            self._closing = True
            self._wake.set()
            self._thread.join(timeout_s)

    def status(self) -> dict:
        return {"path": str(self.store.path), "restored": self.restored is not None,
                "restore_note": self.restore_note, "writes": self.writes,
                "write_failures": self.write_failures, "last_error": self.last_error}

    def _submit(self, state: LearntState) -> None:
        if not self.background:
            self._write(state)
            return
        with self._lock:
            self._pending = state
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="learnt-state", daemon=True)
            self._thread.start()
        self._wake.set()

    def _run(self) -> None:
        leave_stop_signals_to_main_thread()
        while True:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                state, self._pending = self._pending, None
            if state is not None:
                self._write(state)
            if self._closing:
                with self._lock:
                    if self._pending is None:
                        return

    def _write(self, state: LearntState) -> None:
        try:
            self.store.save(state)
        except OSError as exc:
            self.write_failures += 1
            if self.last_error is None:
                log.error("learnt state not written to %s: %s", self.store.path, exc,
                          extra={"fields": {"event": "learnt_state_write_failed", "error": str(exc)}})
            self.last_error = str(exc)
        else:
            self.writes += 1


def _learnt(law) -> LearntState | None:
    learnt_state = getattr(law, "learnt_state", None)
    return learnt_state() if learnt_state is not None else None

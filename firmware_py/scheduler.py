"""Cycle triggers for ControllerCore: a real-time rate keeper and a lockstep frame trigger.

Both call ``core.cycle(T_k, ...)`` at nominal times on a grid and hand frames to
``core.on_frame`` in time order, so for the same frames (same reception times) they produce the
same decisions; only the measured lateness differs.

ClockTrigger follows the idea of openpilot's ``common/realtime.py`` Ratekeeper (absolute next
frame time, lag measured against it) with two differences: deadlines are computed as
``t0 + k * period`` (integer k: no accumulated float drift), and a cycle that starts more than one
period late is an overrun that is *skipped*: the grid jumps to the current slot and one cycle
runs, never a burst of catch-up cycles.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import logging
import math
import os
import signal
import threading
import time
from typing import Callable

log = logging.getLogger("firmware_py.scheduler")

CycleResult = tuple[float, list[tuple[int, bytes]]]

# Timestamps a FrameTrigger can place on its grid: |t| up to 10^12 s (epoch times are ~1.7e9;
# beyond ~9e13 s, k * period no longer resolves one period in a double). NaN, inf and absurd
# values (a corrupt log line, a broken driver clock) are handed to the core but move no cycle.
GRID_TIME_LIMIT_S = 1e12
# A frame this far beyond the next due cycle is a clock discontinuity (a clock step, a corrupt
# timestamp), not silence to be filled with cycles (an hour is 360 000 cycles, a minute of CPU):
# the grid restarts after it as after the first frame, and the jump is counted. The inputs'
# deadlines still see the gap at the next cycle. Any real pause shorter than this is replayed
# cycle by cycle, as the live controller ran it.
CLOCK_JUMP_S = 3600.0


def _first_grid_index_after(t_s: float, period_s: float) -> int:
    """Smallest integer k with k * period_s > t_s (computed on the products, not on t / period)."""
    k = math.floor(t_s / period_s) + 1
    while k * period_s <= t_s:
        k += 1
    while (k - 1) * period_s > t_s:
        k -= 1
    return k


class FrameTrigger:
    """Lockstep simulation and replay: cycles at T_k = k * period_s, driven by frame times.

    The first cycle is the first grid time strictly after the first frame (or after the first
    ``advance_to`` time, whichever comes first). ``feed`` runs every cycle due (T_k <= the
    frame's timestamp) before handing the frame to the core, so a frame stamped exactly at T_k
    belongs to the next cycle. Timestamps the grid cannot hold (``GRID_TIME_LIMIT_S``) run no
    cycle; a jump beyond ``CLOCK_JUMP_S`` restarts the grid (counted, logged).
    """

    def __init__(self, core, period_s: float):
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.core = core
        self.period_s = float(period_s)
        self._next_k: int | None = None
        self.unplaceable_timestamps = 0   # NaN, inf, |t| > GRID_TIME_LIMIT_S
        self.clock_jumps = 0              # frames more than CLOCK_JUMP_S ahead of the grid

    @property
    def next_cycle_time(self) -> float | None:
        return None if self._next_k is None else self._next_k * self.period_s

    def advance_to(self, t_s: float) -> list[CycleResult]:
        """Runs every cycle with T_k <= t_s; returns [(T_k, frames), ...]."""
        if not -GRID_TIME_LIMIT_S <= t_s <= GRID_TIME_LIMIT_S:
            self.unplaceable_timestamps += 1
            return []
        if self._next_k is None:
            self._next_k = _first_grid_index_after(t_s, self.period_s)
            return []
        if t_s - self._next_k * self.period_s > CLOCK_JUMP_S:
            self.clock_jumps += 1
            log.warning("clock jump of %.3f s at t=%.6f: cycle grid restarted",
                        t_s - self._next_k * self.period_s, t_s)
            self._next_k = _first_grid_index_after(t_s, self.period_s)
            return []
        out = []
        period = self.period_s
        while self._next_k * period <= t_s:
            t_cycle = self._next_k * period
            self._next_k += 1
            out.append((t_cycle, self.core.cycle(t_cycle)))
        return out

    def feed(self, frame_id: int, data: bytes, timestamp: float, is_extended: bool = False,
             is_error_frame: bool = False, is_remote: bool = False) -> list[CycleResult]:
        if self._next_k is not None and self._next_k * self.period_s > timestamp:
            out = []     # the common case: no cycle due before this frame
        else:
            out = self.advance_to(timestamp)
        # positional: keyword arguments cost a measurable share of a frame's budget
        self.core.on_frame(frame_id, data, timestamp, is_extended, is_error_frame, is_remote)
        return out

    def feed_message(self, msg) -> list[CycleResult]:
        """A python-can Message (its timestamp is the reception time)."""
        return self.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp,
                         is_extended=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                         is_remote=msg.is_remote_frame)


class ClockTrigger:
    """Real-time rate keeper on an injectable monotonic clock and sleep.

    ``start()`` fixes t0 (default: now); cycle k is due at ``t0 + k * period``. ``step(idle)``
    spends the time until the next deadline in ``idle(deadline)`` (which receives frames and
    must return by the deadline; whatever remains is slept), then measures the start lateness
    and runs the cycle. A start more than a full period late counts the skipped deadlines as an
    overrun and runs only the cycle of the current slot.
    """

    def __init__(self, core, period_s: float, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, gc_control: bool = False,
                 gc_min_idle_s: float | None = None):
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.core = core
        self.period_s = float(period_s)
        self.clock = clock
        self.sleep = sleep
        self.gc_control = gc_control
        # A generation-0 collection costs tens of microseconds; only run it with half a period
        # of idle time left, so it can never push a cycle start late.
        self.gc_min_idle_s = self.period_s / 2 if gc_min_idle_s is None else gc_min_idle_s
        self.t0: float | None = None
        self.k = 0
        self.cycles = 0
        self.overruns = 0
        self.lateness_max_s = 0.0
        self.idle_collections = 0
        self._gc_was_enabled = gc.isenabled()

    def start(self, t0: float | None = None) -> None:
        if self.gc_control:
            # Everything allocated so far (modules, config, DBC) moves to the permanent
            # generation, automatic collection stops; gen-0 runs explicitly in idle time. Done
            # before t0 is taken: the full collection may take tens of milliseconds.
            self._gc_was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
        self.t0 = self.clock() if t0 is None else t0
        self.k = 1

    def stop(self) -> None:
        if self.gc_control:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()

    @property
    def next_deadline(self) -> float:
        if self.t0 is None:
            raise RuntimeError("ClockTrigger.start() was not called")
        return self.t0 + self.k * self.period_s

    def wait(self, idle: Callable[[float], None] | None = None) -> float:
        """Idle until the next deadline; returns the clock reading at the wake-up."""
        deadline = self.next_deadline
        if self.gc_control and deadline - self.clock() > self.gc_min_idle_s:
            gc.collect(0)
            self.idle_collections += 1
        if idle is not None:
            idle(deadline)
        now = self.clock()
        while now < deadline:
            self.sleep(deadline - now)
            now = self.clock()
        return now

    def step(self, idle: Callable[[float], None] | None = None) -> CycleResult:
        """Waits for the next deadline and runs one cycle; returns (T_k, frames)."""
        now = self.wait(idle)
        deadline = self.next_deadline
        lateness = now - deadline
        overrun = lateness >= self.period_s
        missed = 0
        if overrun:
            # Jump to the slot that contains `now`; the deadlines in between are skipped.
            missed = int(math.floor(lateness / self.period_s))
            while self.t0 + (self.k + missed + 1) * self.period_s <= now:
                missed += 1
            self.k += missed
            self.overruns += missed
        t_cycle = self.next_deadline
        self.k += 1
        self.cycles += 1
        self.lateness_max_s = max(self.lateness_max_s, lateness)
        frames = self.core.cycle(t_cycle, lateness_s=lateness, overrun=overrun,
                                 missed_cycles=missed if overrun else None)
        return t_cycle, frames


def apply_realtime(priority: int, cpu_affinity: tuple[int, ...] | list[int]) -> list[str]:
    """SCHED_FIFO priority (0 = leave) and CPU pinning (empty = leave); returns warnings.

    Both apply to the calling thread and are inherited by the threads it starts afterwards:
    call it before any thread starts (threads that must run otherwise say so themselves, with
    ``set_thread_scheduling``)."""
    warnings = []
    if cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cpu_affinity))
            log.info("pinned to CPUs %s", sorted(cpu_affinity))
        except (OSError, ValueError) as exc:
            warnings.append(f"CPU affinity {sorted(cpu_affinity)} not applied: {exc}")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            log.info("SCHED_FIFO priority %d", priority)
        except PermissionError:
            warnings.append(f"SCHED_FIFO priority {priority} not permitted (needs CAP_SYS_NICE or "
                            "an rtprio limit, e.g. LimitRTPRIO= in the systemd unit); running "
                            "with normal scheduling")
        except (OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {priority} not applied: {exc}")
    for text in warnings:
        log.warning(text)
    return warnings


def receive_priority(loop_priority: int) -> int:
    """The receive thread's SCHED_FIFO priority: one below the control loop's (0: none).

    Below, not above: a babbling node must not starve the cycle (under SCHED_FIFO a higher
    priority thread always runs first), and the frames wait in the socket buffer meanwhile; not
    normal scheduling: the reader still preempts everything else on the CPU, so frames are
    stamped as soon as the loop idles, which it does most of each period.
    """
    return max(1, loop_priority - 1) if loop_priority > 0 else 0


def set_thread_scheduling(priority: int) -> str | None:
    """The calling thread's scheduling: SCHED_FIFO ``priority``, or normal scheduling for 0.

    Normal scheduling is only set when the thread inherited a real-time policy (a disk writer
    must never compete with the loop); lowering is always permitted. Returns a warning or None.
    """
    try:
        current = os.sched_getscheduler(0)
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        elif current in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError) as exc:
        return f"thread scheduling (priority {priority}) not applied: {exc}"
    return None


# The signals that stop the controller; only the main thread (where Python runs their handlers)
# takes them.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def leave_stop_signals_to_main_thread() -> None:
    """Called first thing by every helper thread: it blocks SIGINT/SIGTERM, so the kernel
    delivers them to the main thread, whose wait they then interrupt at once (delivered to a
    helper thread, Python's handler would only run when the main thread's wait times out)."""
    if threading.current_thread() is not threading.main_thread():
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


# <sys/mman.h> on Linux
MCL_CURRENT = 1
MCL_FUTURE = 2


def lock_memory() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault of the loop waits for the disk.

    Needs CAP_IPC_LOCK or an RLIMIT_MEMLOCK above the process size (systemd: LimitMEMLOCK=).
    Returns None when locked, else the warning (logged; the controller runs unlocked).
    """
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        result = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        warning = f"memory not locked: mlockall unavailable ({exc})"
    else:
        if result == 0:
            log.info("memory locked (mlockall MCL_CURRENT|MCL_FUTURE)")
            return None
        code = ctypes.get_errno()
        warning = (f"memory not locked: mlockall failed ({errno_name(code)}: {os.strerror(code)}); "
                   "needs CAP_IPC_LOCK or LimitMEMLOCK=infinity in the systemd unit")
    log.warning(warning)
    return warning


def errno_name(code: int) -> str:
    return errno.errorcode.get(code, str(code))

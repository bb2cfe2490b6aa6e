"""``python -m firmware_py run``: the controller on a CAN bus at 100 Hz.

    python -m firmware_py run [--config FILE] [-i INTERFACE] [-c CHANNEL] [-b BITRATE] [--fd]
        [--data-bitrate N] [--bus-kwargs NAME=VALUE ...] [--mode safe|sky-cg|sky-ra] [--trigger clock|sensor|frame|lockstep] [--duration S]
        [--log FILE] [--log-all] [--log-rotate-bytes N] [--listen-only] [--scenario demo] [--lock-memory]
        [--status-file PATH]

- ``--trigger clock`` (default): real-time rate keeper; frames are stamped with the monotonic
  clock when the receive thread gets them, cycles run on absolute deadlines.
- ``--trigger sensor``: sensor-synchronous; frames are stamped as for ``clock``, and a cycle
  starts as soon as STRUT_POS, IMU_ACCEL and IMU_RATE of one sampling instant are in
  (``firmware_py.sensor_trigger``). The fallback deadline tracks the sensor schedule (drift and
  phase): a missing or late frame starts the cycle ``runtime.sensor_tolerance_ms`` after the
  set's expected arrival, on what it has; a silent bus runs cycles on the tracked period. The
  queue wait is bounded by that deadline. The summary shows lock, phase error and fallbacks.
- ``--trigger frame``: cycles follow the frames' own (bus) timestamps, as in a lockstep
  simulation; while the bus is silent the grid is advanced to the wall clock minus one period,
  so timeouts are still detected.
- ``--trigger lockstep``: the slave of a lockstep plant in another process
  (``python -m plant_sim run --lockstep``): one cycle per sensor set, frames and cycles at
  simulation times counted from the sets (``firmware_py.lockstep``); ``--duration`` is then
  simulation time.
- ``--listen-only`` (shadow mode): everything is received and computed, nothing is sent; the
  would-be frames go to the shadow log ``<log>.shadow<ext>`` next to ``--log`` (same format,
  ``canlog.shadow_log_path``), and a summary to the log once per second (each frame at DEBUG).
- Acceptance filters: the bus passes only the frames the controller receives (the DBC's
  received IDs, ``can_filters``; socketcan applies them in the kernel). ``--log-all`` opens the
  bus without filters, so ``--log`` records every frame on the bus (shadow mode on a vehicle).
- ``--log FILE``: every received frame and every sent frame (buses do not echo own frames), in
  the format ``can.Logger`` picks from the extension (.log candump, .asc, .blf, ...), through
  ``canlog.open_can_log`` (rotation by ``logging.rotate_max_bytes`` or ``--log-rotate-bytes``,
  ``rotate_count`` files kept, gzip if ``compress_rotated``; a log left by a previous run is
  moved aside). Written on a thread of its own behind a bounded queue (``canlog.BackgroundLog``):
  neither the receive thread nor the loop ever waits for the disk; a full queue drops frames, a
  failing write (ENOSPC) loses its frame; both are counted (stats, summary, systemd STATUS) and
  never change the controller's state or end the run. The start-up report (versions, hashes,
  bus, real-time settings obtained, logging) is logged and written next to it as
  ``<log>.meta.json`` (a failure to write it is counted the same way).
- ``--status-file PATH``: the process's own health, which the bus does not carry (the frame
  log's written/failed/dropped counts and last error, send and receive errors, state, cycles),
  as JSON replaced once a second (``sdnotify.StatusFile``; ``monitor --status-file`` shows it).
- Real time (``runtime.realtime_priority``, ``runtime.cpu_affinity``; ``--lock-memory``:
  mlockall): applied before any thread starts, so every thread inherits the CPUs and the locked
  memory. The receive thread runs SCHED_FIFO one below the loop (``scheduler.receive_priority``),
  the log writers and the gzip worker at normal scheduling. The cycle sends with timeout 0: a
  full transmit queue is a bus error (the frame is dropped), never a wait.
- systemd: ``READY=1`` once the loop starts, ``WATCHDOG=1`` only while cycles complete in time
  (``sdnotify.LoopWatchdog``), ``STOPPING=1`` at the end; no-ops outside systemd.
- The bus state python-can reports (``bus.state``, where the backend knows it) is polled every
  ``BUS_STATE_POLL_S``; ERROR (error passive beyond recovery / bus-off) is a bus error for the
  core (SAFE, held for the recovery debounce after the last poll that saw it).
- Bus errors do not end the run: a failing receive (socketcan after ``ip link set CH down``:
  ENETDOWN) or send is a bus error for the core (FaultBusError, SAFE, held for the recovery
  debounce after the last one); the receive thread backs off and keeps reading
  (``ReceiveQueue``), frames that cannot be sent are dropped (not in ``--log``, counted in the
  summary), and once the interface is up again frames flow and the controller recovers after
  the debounce.
- An interface that disappears (socketcan: ``ip link del CH``, a USB adapter unplugged; the
  socket reports ENODEV, its sends ENXIO) leaves a socket bound to a device that no longer
  exists, so the bus is reopened: every ``BUS_REOPEN_INTERVAL_S`` the runner tries
  ``bus_factory`` again (a failure is logged once and retried) and, once it succeeds, moves the
  reader to the new bus. The controller is SAFE meanwhile and recovers after the debounce.
- ``--scenario demo``: a second bus on the same channel plays plausible sensor frames at their
  cycle times, with a 150 ms sensor dropout at 0.6 s so the controller visibly goes SAFE and
  recovers after the debounce.
- Stopping: SIGINT/SIGTERM (systemd's KillSignal; handlers installed before any thread starts)
  end every trigger's loop within one period whatever the bus does (``StopRequest``); so does
  ``--duration`` (wall time for clock and frame, simulation time for lockstep, whose clock only
  moves with the plant's sensor sets).
- Every way out of the loop, once the bus is open, sends the fail-safe command (fail-safe
  currents and a SAFE status) exactly once, then flushes and closes the logs and the bus
  (``BusSession.close``). Exit status: 0 after a signal or ``--duration``; 1 (``EXIT_CRASH``)
  after an exception in the loop (logged with its traceback); 130 after a KeyboardInterrupt;
  3 (``EXIT_BUS_ERROR``) when the bus or the log cannot be opened; 2 for a broken
  configuration (``firmware_py.__main__``). Only SIGKILL (or a power cut) leaves without the
  fail-safe frames: the damper drivers then de-energise on their own after
  ``damper.command_hold_s``.
"""
from __future__ import annotations

import argparse
import gc
import logging
import logging.handlers
import math
import os
import queue
import signal
import sys
import threading
import time

import can
import numpy as np

from firmware_py import canlog, sdnotify, startup
from firmware_py.bus import (BusArgumentParser, BusOpenError, add_bus_arguments, bus_spec_from_args,
                             drop_delta, open_bus, read_drop_counters)
from firmware_py.bus_session import (BUS_REOPEN_INTERVAL_S, RECEIVE_BACKOFF_MAX_S,  # noqa: F401
                                     RECEIVE_BACKOFF_MIN_S, BusSession, ReceiveQueue,
                                     ReceiveThreadCrashed, device_gone)
from firmware_py.codec import FrameEncoder, load_database
from firmware_py.config import load_config
from firmware_py.learnt_state import LearntStateFile, LearntStateKeeper
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import (ClockTrigger, FrameTrigger, apply_realtime,
                                   leave_stop_signals_to_main_thread, lock_memory, receive_priority,
                                   set_thread_scheduling)
from firmware_py.sensor_trigger import CycleStart, SensorTrigger
from firmware_py.types import ControllerState, ControlMode

log = logging.getLogger("firmware_py.runner")

# Exit statuses of ``run`` (2, a configuration error, comes from ``firmware_py.__main__``).
EXIT_OK = 0            # stopped by SIGTERM/SIGINT or --duration
EXIT_CRASH = 1         # an exception in the loop: fail-safe sent, logs flushed, then this
EXIT_USAGE = 2         # bad arguments or configuration (e.g. a --log suffix python-can cannot write)
EXIT_BUS_ERROR = 3     # the bus or the frame log could not be opened
EXIT_INTERRUPTED = 130  # KeyboardInterrupt (a SIGINT before the handlers were installed)
SCENARIOS = ("demo",)
# How often the runner asks python-can for the bus state: a driver call on some backends, and a
# bus-off lasts far longer than this; the core's recovery debounce (0.5 s) outlasts the interval,
# so a persisting ERROR state keeps the controller SAFE without a gap. The frame logs' counters
# are looked at on the same cadence.
BUS_STATE_POLL_S = 0.2


# What a stop request puts into the receive queue, in place of (stamp, message): it ends the
# loop's queue wait at once (see StopRequest).
STOP = object()
# Triggers whose frames are stamped with the monotonic clock at reception.
MONOTONIC_TRIGGERS = ("clock", "sensor")


# ------------------------------------------------------------------------------------------------
# logging
# ------------------------------------------------------------------------------------------------
class FieldsFormatter(logging.Formatter):
    """``time level logger message | key=value ...`` with the structured ``fields`` extra."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        fields = getattr(record, "fields", None)
        if fields:
            text += " | " + " ".join(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}"
                                     for k, v in fields.items())
        return text


# Log records waiting for stderr (journald): a burst of warnings at a fault is a few dozen.
LOG_RECORDS_QUEUED = 1000


class LogPump:
    """stderr logging off the control thread: records pass a bounded queue to a thread that
    writes them, so the loop never waits for journald's pipe; a full queue drops the record
    (``dropped``). ``stop()`` writes what is queued."""

    def __init__(self, handler: logging.Handler, max_records: int = LOG_RECORDS_QUEUED):
        self.handler = handler
        self.queue: queue.Queue = queue.Queue(max_records)
        self.dropped = 0
        self.enqueue = _CountingQueueHandler(self)
        self._thread = threading.Thread(target=self._run, name="log-pump", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        leave_stop_signals_to_main_thread()
        set_thread_scheduling(0)
        while (record := self.queue.get()) is not None:
            self.handler.handle(record)

    def stop(self, timeout_s: float = 2.0) -> None:
        try:
            self.queue.put(None, timeout=timeout_s)
        except queue.Full:
            return
        self._thread.join(timeout_s)


class _CountingQueueHandler(logging.handlers.QueueHandler):
    def __init__(self, pump: LogPump):
        super().__init__(pump.queue)
        self.pump = pump

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            self.pump.dropped += 1


def setup_logging(verbose: int) -> LogPump:
    """The package's log to stderr, through a LogPump (stop it at the end)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(FieldsFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    pump = LogPump(handler)
    root = logging.getLogger("firmware_py")
    root.handlers[:] = [pump.enqueue]
    root.setLevel(logging.DEBUG if verbose > 1 else logging.INFO if verbose >= 0 else logging.WARNING)
    root.propagate = False
    return pump


# ------------------------------------------------------------------------------------------------
# stopping
# ------------------------------------------------------------------------------------------------
class StopRequest:
    """That and why the run should end; wakes the loop out of its receive-queue wait.

    A flag alone is not enough. CPython 3.11's ``SimpleQueue.get(timeout=...)``, interrupted by
    a signal whose handler returns after the wait's deadline (a slow handler, or only the GIL
    held by another thread meanwhile), restarts the wait with a negative timeout, i.e. forever;
    on a silent bus nothing ever wakes it. So the request also puts ``(None, STOP)`` into every
    queue it wakes (``SimpleQueue.put`` is reentrant, safe inside a signal handler): the
    restarted wait returns it at once.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self.reason = ""
        self._queues: list[queue.SimpleQueue] = []

    def wake(self, q: queue.SimpleQueue) -> None:
        """Puts the sentinel into ``q`` on every request (also one already made)."""
        self._queues.append(q)
        if self.requested:
            q.put((None, STOP))

    def request(self, reason: str) -> None:
        if not self.requested:
            self.reason = reason
        self.requested = True
        for q in self._queues:
            q.put((None, STOP))

    def on_signal(self, signum, _frame) -> None:
        self.request(signal.Signals(signum).name)

    def install(self) -> dict:
        """SIGINT/SIGTERM handlers (before any thread starts); returns the previous ones."""
        previous = {}
        for signum in self.SIGNALS:
            previous[signum] = signal.signal(signum, self.on_signal)
        return previous


# ------------------------------------------------------------------------------------------------
# demo scenario
# ------------------------------------------------------------------------------------------------
class DemoScenario(threading.Thread):
    """Plausible sensor frames on a second bus at their DBC cycle times, with one dropout.

    Body heave/pitch/roll motion of a vehicle driving over gentle undulations: struts +-15 mm at
    1.2...1.9 Hz with 0.1 mm noise, specific force around +9.81 m/s^2, rates of a few 0.01 rad/s.
    Every frame stops for ``dropout_s`` at ``dropout_at_s``: the controller goes SAFE and comes
    back after the recovery debounce. ModeReq repeats ``mode`` every 100 ms. Like a sensor node,
    it keeps its schedule through bus errors (an interface set down): a frame that cannot be sent
    is counted in ``send_failures`` and dropped; ``error`` holds the latest such error.
    """

    def __init__(self, bus: can.BusABC, mode: ControlMode, *, seed: int = 1, period_s: float = 0.01,
                 dropout_at_s: float = 0.6, dropout_s: float = 0.15):
        super().__init__(name="demo-scenario", daemon=True)
        self.bus = bus
        self.mode = mode
        self.period_s = period_s
        self.dropout = (dropout_at_s, dropout_at_s + dropout_s)
        self.rng = np.random.default_rng(seed)
        self.encoder = FrameEncoder()
        self.sent = 0
        self.send_failures = 0
        self.stop_event = threading.Event()
        self.error: Exception | None = None

    def frames_at(self, k: int) -> list[tuple[str, dict]]:
        t = k * self.period_s
        noise = self.rng.normal(0.0, 1.0, 10)
        heave = 12.0 * math.sin(2 * math.pi * 1.2 * t)
        pitch = 6.0 * math.sin(2 * math.pi * 1.9 * t + 0.7)
        roll = 5.0 * math.sin(2 * math.pi * 1.5 * t + 1.3)
        struts = [heave + pitch + roll, heave + pitch - roll, heave - pitch + roll, heave - pitch - roll]
        names = ("StrutDefl_FL", "StrutDefl_FR", "StrutDefl_RL", "StrutDefl_RR")
        out = [("STRUT_POS", {n: round(v + 0.1 * noise[i], 1) for i, (n, v) in enumerate(zip(names, struts))}),
               ("IMU_ACCEL", {"AccelX": 0.05 * noise[4],
                              "AccelY": 0.3 * math.sin(2 * math.pi * 1.5 * t) + 0.02 * noise[5],
                              "AccelZ": 9.81 + 0.8 * math.sin(2 * math.pi * 1.2 * t) + 0.02 * noise[6]}),
               ("IMU_RATE", {"RollRate": 0.04 * math.cos(2 * math.pi * 1.5 * t) + 0.001 * noise[7],
                             "PitchRate": 0.03 * math.cos(2 * math.pi * 1.9 * t) + 0.001 * noise[8],
                             "YawRate": 0.001 * noise[9]})]
        if k % 10 == 0:
            out.append(("SUSP_MODE_REQ", {"ModeReq": int(self.mode)}))
        return out

    def run(self) -> None:
        leave_stop_signals_to_main_thread()
        t0 = time.monotonic()
        k = 0
        while not self.stop_event.is_set():
            now = time.monotonic()
            due = t0 + k * self.period_s
            if now < due:
                self.stop_event.wait(due - now)
                continue
            t = k * self.period_s
            if not self.dropout[0] <= t < self.dropout[1]:
                for name, signals in self.frames_at(k):
                    frame_id, data = self.encoder.encode(name, signals)
                    try:
                        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                    except (can.CanError, OSError) as exc:
                        self.send_failures += 1
                        self.error = exc
                    else:
                        self.sent += 1
            else:
                self.frames_at(k)   # keep the noise sequence independent of the dropout
            # The controller's frames reach this bus too; drain them so its queue stays small.
            try:
                while self.bus.recv(timeout=0) is not None:
                    pass
            except (can.CanError, OSError) as exc:
                self.error = exc
            k += 1


# ------------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = BusArgumentParser(prog="python -m firmware_py run",
                                description="Run the suspension controller on a CAN bus.")
    p.add_argument("--config", help="TOML file merged over the shipped defaults")
    add_bus_arguments(p)
    p.add_argument("--mode", choices=("safe", "sky-cg", "sky-ra", "comfort-ra"),
                   help="mode until a SUSP_MODE_REQ arrives (default: controller.default_mode)")
    p.add_argument("--trigger", choices=("clock", "sensor", "frame", "lockstep"), default="clock",
                   help="what starts a cycle: clock (10 ms deadlines, default), sensor (the complete "
                        "sensor set), frame (log time, for replay), lockstep (the HIL plant's sets)")
    p.add_argument("--duration", type=float, help="stop after S seconds (default: run until a signal)")
    p.add_argument("--log", help="frame log; format by extension (.log candump, .asc, .blf)")
    p.add_argument("--listen-only", action="store_true", help="shadow mode: compute, never send")
    p.add_argument("--log-all", action="store_true",
                   help="no acceptance filters: --log records every frame on the bus, not only the "
                        "frames the controller receives (for shadow mode on a vehicle bus)")
    p.add_argument("--scenario", choices=SCENARIOS, help="built-in sensor scenario on the same channel")
    p.add_argument("--log-rotate-bytes", type=int, metavar="N",
                   help="rotate the frame log at N bytes (overrides logging.rotate_max_bytes)")
    p.add_argument("--status-file", metavar="PATH",
                   help="the process's health (frame log, bus, state) as JSON, once a second")
    p.add_argument("--state-file", metavar="PATH",
                   help="keep the estimates' learnt state (accelerometer offset) in PATH across restarts "
                        "(overrides estimator.state_file; '' = none)")
    p.add_argument("--lock-memory", action="store_true",
                   help="mlockall: keep every page in RAM (needs CAP_IPC_LOCK or LimitMEMLOCK)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="-vv: the debug log (every frame)")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    return p


class Runner:
    """One controller run (``run()``) as the command line configured it: the loops.

    The bus, its reader, the frame logs and reopening are the ``BusSession``'s (``session``).
    ``bus_factory(spec)`` opens each bus (the controller's, and the demo scenario's second one);
    default ``firmware_py.bus.open_bus``. ``log_factory(path, logging_config)`` opens a frame log
    writer; default ``canlog.open_can_log``. Tests pass their own through both.
    """

    def __init__(self, args, config, *, bus_factory=open_bus, log_factory=canlog.open_can_log,
                 stop: StopRequest | None = None):
        self.args = args
        self.config = config
        self.bus_factory = bus_factory
        self.stop = stop if stop is not None else StopRequest()
        self.sent_ok = {}
        self.send_failures = 0
        self._send_failing = False
        self.would_send = 0
        self.fail_safe_sends = 0
        self.crash: BaseException | None = None
        self.receiver: ReceiveQueue | None = None
        self.session = BusSession(None, config, None, bus_factory=bus_factory,
                                  log_path=getattr(args, "log", None),
                                  listen_only=getattr(args, "listen_only", False), log_factory=log_factory,
                                  receive_priority=receive_priority(config.runtime.realtime_priority),
                                  log_all=getattr(args, "log_all", False))
        self.notifier: sdnotify.SdNotifier | None = None
        self.status_file: sdnotify.StatusFile | None = None
        self.ended = False
        self.watchdog: sdnotify.LoopWatchdog | None = None
        self.trigger = None
        self.core = None
        self._last_shadow_report = -math.inf
        self._next_bus_state_poll = -math.inf
        self._bus_state_pollable = True
        self._log_failures_seen = (0, 0)
        self.bus_state_errors = 0
        self.t_origin = 0.0
        self.spec = None
        self.realtime_warnings: list[str] = []
        self.memory_lock_warning: str | None = None
        self.startup: dict | None = None
        self.sidecar_error: str | None = None
        self.sensor_lateness_max_s = 0.0
        self._last_cycle_t = -math.inf
        self.learnt_state: LearntStateKeeper | None = None

    # -- the session's parts, as the loops and the tests see them ------------------------------
    @property
    def bus(self):
        return self.session.bus

    @bus.setter
    def bus(self, bus) -> None:
        self.session.bus = bus

    @property
    def frame_log(self):
        return self.session.frame_log

    @frame_log.setter
    def frame_log(self, listener) -> None:
        self.session.frame_log = listener

    @property
    def shadow_log(self):
        return self.session.shadow_log

    @shadow_log.setter
    def shadow_log(self, listener) -> None:
        self.session.shadow_log = listener

    @property
    def bus_reopens(self) -> int:
        return self.session.bus_reopens

    @property
    def bus_reopen_failures(self) -> int:
        return self.session.bus_reopen_failures

    @property
    def stop_requested(self) -> bool:
        return self.stop.requested

    @property
    def stop_reason(self) -> str:
        return self.stop.reason

    def request_stop(self, signum, _frame) -> None:
        """As a SIGINT/SIGTERM would (usable from any thread)."""
        self.stop.on_signal(signum, _frame)

    # -- sending -------------------------------------------------------------------------------
    def send(self, frames, now_wall: float, timeout: float = 0.0) -> None:
        """Sends without waiting (``timeout`` 0 inside the cycle): a full transmit queue is a
        bus error like any failed send, and the frame is dropped."""
        for frame_id, data in frames:
            msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                              timestamp=now_wall, is_rx=False)
            if self.args.listen_only:
                self.would_send += 1
                if self.shadow_log is not None:
                    self.shadow_log.on_message_received(msg)
                if log.isEnabledFor(logging.DEBUG):
                    log.debug("shadow: would send 0x%03X %s", frame_id, data.hex())
                continue
            try:
                self.bus.send(msg, timeout=timeout)
            except (can.CanError, OSError) as exc:
                self.send_failures += 1
                self.core.report_bus_error(self._now_core(), f"send failed: {exc}")
                self.session.note_error(exc)
                if not self._send_failing:
                    self._send_failing = True
                    log.warning("send failed: %s (frames that cannot be sent are dropped)", exc,
                                extra={"fields": {"event": "send_error", "error": str(exc)}})
                continue
            if self._send_failing:
                self._send_failing = False
                log.warning("sending again (%d frame(s) dropped so far)", self.send_failures,
                            extra={"fields": {"event": "send_recovered", "failures": self.send_failures}})
            self.sent_ok[frame_id] = self.sent_ok.get(frame_id, 0) + 1
            if self.frame_log is not None:
                self.frame_log.on_message_received(msg)
        if self.args.listen_only and now_wall - self._last_shadow_report >= 1.0:
            self._last_shadow_report = now_wall
            currents = ", ".join(f"{c:.3f}" for c in self.core.last_currents_A)
            log.info("shadow: would command [%s] A, state %s, mode %s", currents,
                     self.core.state.name, self.core.active_mode.name,
                     extra={"fields": {"event": "shadow", "currents_A": list(self.core.last_currents_A),
                                       "state": self.core.state.name}})

    def send_fail_safe(self, reason: str) -> None:
        """The fail-safe command and a SAFE status, once per run, on every way out of it.

        Outside the cycle, so it may wait up to one period for room in the transmit queue."""
        if self.fail_safe_sends or self.core is None or self.bus is None:
            return
        self.fail_safe_sends += 1
        final = self.core.safe_frames(self._now_core(), cause=f"shutdown ({reason})")
        self.send(final, time.time(), timeout=self.config.runtime.period_s)
        log.info("fail-safe command sent (%s)", reason,
                 extra={"fields": {"event": "fail_safe_sent", "reason": reason}})

    def _now_core(self) -> float:
        if self.args.trigger == "lockstep":
            return self.trigger.now_s if self.trigger is not None else 0.0
        return time.monotonic() if self.args.trigger in MONOTONIC_TRIGGERS else time.time()

    # -- housekeeping between cycles -----------------------------------------------------------
    def poll_bus_state(self, now_mono: float) -> None:
        """At most every BUS_STATE_POLL_S: python-can's bus state (ERROR is a bus error) and the
        frame logs' failure counters (into the stats and systemd's STATUS)."""
        if now_mono < self._next_bus_state_poll:
            return
        self._next_bus_state_poll = now_mono + BUS_STATE_POLL_S
        self._poll_log_failures()
        if not self._bus_state_pollable:
            return
        try:
            state = self.bus.state
        # BusABC.state answers ACTIVE unless the backend knows better; a backend that asks its
        # adapter and fails (a driver call, a closed device) raises a CanError or an OSError.
        except (can.CanError, OSError) as exc:
            self._bus_state_pollable = False
            log.info("bus state not available from this backend (%s): not polled", exc)
            return
        if state == can.BusState.ERROR:
            self.bus_state_errors += 1
            self.core.report_bus_error(self._now_core(), "bus state ERROR (bus-off)")

    def _poll_log_failures(self) -> None:
        counts = (self.session.log_write_failures() + (self.sidecar_error is not None),
                  self.session.log_frames_dropped())
        if counts == self._log_failures_seen:
            return
        self._log_failures_seen = counts
        stats = self.core.stats
        stats.log_write_failures, stats.log_frames_dropped = counts
        if self.notifier is not None:
            errors = "; ".join(x.last_error for x in self.session.logs if x.last_error)
            self.notifier.status(f"running on {self.spec.describe()}; frame log failing: "
                                 f"{counts[0]} write failure(s), {counts[1]} frame(s) dropped"
                                 + (f" ({errors})" if errors else ""))

    def maybe_reopen_bus(self, now_mono: float) -> None:
        if self.session.maybe_reopen(now_mono):
            self._bus_state_pollable = True

    def handle_received(self, stamp, msg) -> list:
        if msg is STOP:
            return []
        if stamp is None:  # the reader failed: the bus is unusable (or the reader itself broke)
            if isinstance(msg, ReceiveThreadCrashed):
                raise msg
            self.core.report_bus_error(self._now_core(), f"receive failed: {msg}")
            self.session.note_error(msg)
            return []
        if self.args.trigger in MONOTONIC_TRIGGERS:
            self.core.on_frame(msg.arbitration_id, bytes(msg.data), stamp,
                               is_extended=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                               is_remote=msg.is_remote_frame)
            return []
        return self.trigger.feed(msg.arbitration_id, bytes(msg.data), stamp,
                                 is_extended=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                                 is_remote=msg.is_remote_frame)

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> int:
        args, config = self.args, self.config
        mode = ControlMode.from_cli(args.mode) if args.mode else None
        self.core = ControllerCore(config, mode)
        self._restore_learnt_state()
        self.spec = spec = bus_spec_from_args(config, args)
        stamp = ((lambda msg: time.monotonic()) if args.trigger in MONOTONIC_TRIGGERS
                 else (lambda msg: msg.timestamp))
        # Below the recovery debounce: a persisting receive error keeps the controller SAFE.
        self.receiver = receiver = ReceiveQueue(stamp, backoff_max_s=min(
            RECEIVE_BACKOFF_MAX_S, config.supervision.recovery_debounce_s / 2))
        session = self.session
        session.spec, session.receiver = spec, receiver
        # Before any thread starts: a signal from now on ends the loop whatever the bus does,
        # and every thread inherits the scheduling, the CPUs and the locked memory.
        self.stop.wake(receiver.queue)
        self.stop.install()
        self.realtime_warnings = apply_realtime(config.runtime.realtime_priority, config.runtime.cpu_affinity)
        if getattr(args, "lock_memory", False):
            self.memory_lock_warning = lock_memory()
        scenario_bus = None
        scenario = None
        drops_before = read_drop_counters(spec.interface, spec.channel)
        code = EXIT_OK
        t_start_wall = time.time()
        try:
            try:
                if self.stop.requested:
                    # Stopped during start-up, before the bus was opened: nothing was ever sent,
                    # so there is nothing to make safe (the drivers are de-energised).
                    log.info("stop requested during start-up (%s): the bus is not opened", self.stop_reason,
                             extra={"fields": {"event": "stopped_before_start", "reason": self.stop_reason}})
                else:
                    session.open()
                    if args.scenario == "demo":
                        scenario_bus = self.bus_factory(spec)
                        scenario = DemoScenario(scenario_bus, mode or self.core.default_mode,
                                                period_s=config.runtime.period_s)
                    self._report_startup()
                    self.notifier = sdnotify.SdNotifier()
                    self.watchdog = sdnotify.LoopWatchdog(self.notifier, config.runtime.period_s)
                    session.start_receiving()
                    if getattr(args, "status_file", None):
                        self.status_file = sdnotify.StatusFile(args.status_file, self.health)
                        self.status_file.start()
                    if scenario is not None:
                        scenario.start()
                    self.notifier.ready(status=f"running on {spec.describe()}"
                                        + (" (shadow)" if args.listen_only else ""))
                    t_start_wall = time.time()
                    if args.trigger == "clock":
                        self._run_clock(receiver, t_start_wall)
                    elif args.trigger == "sensor":
                        self._run_sensor(receiver)
                    elif args.trigger == "lockstep":
                        self._run_lockstep(receiver)
                    else:
                        self._run_frame(receiver, t_start_wall)
            except BusOpenError:
                raise
            except KeyboardInterrupt:
                self.stop.request("KeyboardInterrupt")
                code = EXIT_INTERRUPTED
            except Exception as exc:  # noqa: BLE001 - any failure: fail-safe first, then report it
                self.crash = exc
                self.stop.request(f"crash: {type(exc).__name__}")
                log.error("controller loop failed: %r", exc, exc_info=True,
                          extra={"fields": {"event": "crash", "error": repr(exc)}})
                code = EXIT_CRASH
            finally:
                self.send_fail_safe(self.stop_reason or "duration")
                self._close_learnt_state()
        finally:
            if self.notifier is not None:
                self.notifier.stopping()
            if scenario is not None:
                scenario.stop_event.set()
                scenario.join(timeout=1.0)
            session.close()
            if scenario_bus is not None:
                scenario_bus.shutdown()
            if self.notifier is not None:
                self.notifier.close()
            self._poll_log_failures()
            self.ended = True
            if self.status_file is not None:
                self.status_file.stop()
        duration = time.time() - t_start_wall
        drops = drop_delta(drops_before, read_drop_counters(spec.interface, spec.channel))
        print(self.summary(duration, drops, scenario))
        return code

    def _restore_learnt_state(self) -> None:
        """The state file (``firmware_py.learnt_state``): read before the first cycle; a file that
        is absent, damaged, stale or implausible leaves the zero prior (with one warning)."""
        path = getattr(self.args, "state_file", None)
        if path is None:
            path = self.config.estimator.state_file
        if not path:
            return
        self.learnt_state = LearntStateKeeper(LearntStateFile.from_config(self.config, path),
                                              self.config.estimator.state_write_interval_s)
        self.learnt_state.restore(self.core.control_law)

    def keep_learnt_state(self, now_mono: float) -> None:
        """After a cycle: the periodic write of the learnt state, handed to its thread."""
        if self.learnt_state is not None:
            self.learnt_state.poll(now_mono, self.core.control_law)

    def _close_learnt_state(self) -> None:
        # Every way out of the loop, after the fail-safe frames: the last learnt state (at most 1 s
        # for the disk). A failure is counted, never a reason to fail the exit.
        if self.learnt_state is None:
            return
        try:
            self.learnt_state.close(self.core.control_law)
        except Exception as exc:  # noqa: BLE001 - the exit path goes on whatever the law raises
            log.error("learnt state not written at exit: %r", exc,
                      extra={"fields": {"event": "learnt_state_write_failed", "error": repr(exc)}})

    def health(self) -> dict:
        """What ``--status-file`` writes; reads only scalars the loop updates (another thread)."""
        core, stats = self.core, self.core.stats
        return {"pid": os.getpid(), "running": not self.ended,
                "stop_reason": self.stop_reason or ("duration" if self.ended else ""),
                "state": core.state.name, "mode": core.active_mode.name, "cycles": stats.cycles,
                "overruns": stats.overruns, "send_failures": self.send_failures,
                "receive_errors": self.receiver.errors if self.receiver is not None else 0,
                "bus_reopens": self.bus_reopens, "fail_safe_sent": bool(self.fail_safe_sends),
                "crash": repr(self.crash) if self.crash is not None else None,
                "logs": [{"name": x.name, "written": x.written, "write_failures": x.write_failures,
                          "dropped": x.dropped, "last_error": x.last_error} for x in self.session.logs],
                "startup_report_error": self.sidecar_error,
                "learnt_state": self.learnt_state.status() if self.learnt_state is not None else None,
                "trigger": (self.trigger.status() if isinstance(self.trigger, SensorTrigger)
                            else None)}

    def _report_startup(self) -> None:
        """The start-up report after apply_realtime(): it shows the scheduling obtained. A
        sidecar that cannot be written is a log write failure: counted, never fatal."""
        config, spec = self.config, self.spec
        rt_info = startup.current_realtime_info(config.runtime.realtime_priority,
                                                tuple(config.runtime.cpu_affinity))
        rt_info["receive_priority"] = self.session.receive_priority
        rt_info["memory_locked"] = (None if not getattr(self.args, "lock_memory", False)
                                    else self.memory_lock_warning is None)
        if self.memory_lock_warning:
            rt_info["memory_lock_warning"] = self.memory_lock_warning
        if self.realtime_warnings:
            rt_info["warnings"] = list(self.realtime_warnings)
        report = startup.startup_report(
            config, {"interface": spec.interface, "channel": spec.channel,
                     "bitrate": spec.kwargs.get("bitrate"), "source": spec.source}, rt_info)
        report["logging"] = startup.logging_info(self.args.log, config.logging)
        report["learnt_state"] = self.learnt_state.status() if self.learnt_state is not None else None
        if self.args.log:
            try:
                startup.write_sidecar(report, self.args.log)
            except OSError as exc:
                self.sidecar_error = str(exc)
                report["logging"]["sidecar_error"] = str(exc)
                log.error("start-up report not written next to the log: %s", exc,
                          extra={"fields": {"event": "log_write_failed", "error": str(exc)}})
        startup.log_startup(report, log)
        self.startup = report

    def _run_clock(self, receiver: ReceiveQueue, t_start_wall: float) -> None:
        config = self.config
        self.trigger = trigger = ClockTrigger(self.core, config.runtime.period_s,
                                              gc_control=config.runtime.gc_freeze)
        q = receiver.queue
        stop = self.stop

        def idle(deadline: float) -> None:
            while not stop.requested:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return
                try:
                    stamp, msg = q.get(timeout=remaining)
                except queue.Empty:
                    return
                self.handle_received(stamp, msg)

        trigger.start()
        self.t_origin = trigger.t0
        try:
            end = None if self.args.duration is None else trigger.t0 + self.args.duration
            watchdog = self.watchdog
            while not stop.requested:
                overruns = trigger.overruns
                t_cycle, frames = trigger.step(idle)
                watchdog.cycle_completed(overrun=trigger.overruns != overruns)
                watchdog.poll()
                if stop.requested:
                    break
                self.send(frames, time.time())
                self.poll_bus_state(time.monotonic())
                self.maybe_reopen_bus(time.monotonic())
                self.keep_learnt_state(time.monotonic())
                if end is not None and t_cycle >= end - 1e-9:
                    break
        finally:
            trigger.stop()

    def _run_sensor(self, receiver: ReceiveQueue) -> None:
        """Cycles on the sensor set (``SensorTrigger``); the queue wait ends at its deadline.

        Frames are taken from the queue before the deadline is judged, so a frame stamped
        before it still completes its set; one stamped after it first runs the fallback."""
        config = self.config
        period = config.runtime.period_s
        self.trigger = trigger = SensorTrigger(period, config.runtime.sensor_tolerance_ms * 1e-3)
        q = receiver.queue
        stop = self.stop
        core = self.core
        gc_control = config.runtime.gc_freeze
        gc_was_enabled = gc.isenabled()
        if gc_control:      # as ClockTrigger: collections only in idle time
            gc.collect()
            gc.freeze()
            gc.disable()
        t0 = time.monotonic()
        trigger.start(t0)
        self.t_origin = t0
        end = None if self.args.duration is None else t0 + self.args.duration
        try:
            while not stop.requested:
                try:
                    stamp, msg = q.get(timeout=max(trigger.deadline - time.monotonic(), 0.0))
                except queue.Empty:
                    start = trigger.poll(time.monotonic())
                else:
                    if msg is STOP:
                        break
                    if stamp is None:
                        self.handle_received(stamp, msg)
                        continue
                    due = trigger.poll(stamp)
                    if due is not None and not self._sensor_cycle(due):
                        break
                    core.on_frame(msg.arbitration_id, bytes(msg.data), stamp, msg.is_extended_id,
                                  msg.is_error_frame, msg.is_remote_frame)
                    start = trigger.on_frame(msg.arbitration_id, stamp)
                if start is not None and not self._sensor_cycle(start):
                    break
                if gc_control and trigger.deadline - time.monotonic() > period / 2:
                    gc.collect(0)
                if end is not None and time.monotonic() >= end:
                    break
        finally:
            if gc_control:
                gc.unfreeze()
                if gc_was_enabled:
                    gc.enable()

    def _sensor_cycle(self, start: CycleStart) -> bool:
        """Runs and sends one cycle the sensor trigger decided; False when a stop came meanwhile."""
        now = time.monotonic()
        lateness = max(0.0, now - start.t_s)
        overrun = lateness >= self.config.runtime.period_s or start.skipped > 0
        # never backwards, whatever the schedule tracker re-seeded
        t_cycle = self._last_cycle_t = max(start.t_s, self._last_cycle_t)
        self.sensor_lateness_max_s = max(self.sensor_lateness_max_s, lateness)
        frames = self.core.cycle(t_cycle, lateness_s=lateness, overrun=overrun,
                                 missed_cycles=max(start.skipped, 1) if overrun else None)
        self.watchdog.cycle_completed(overrun=overrun)
        self.watchdog.poll()
        if self.stop.requested:
            return False
        self.send(frames, time.time())
        self.poll_bus_state(time.monotonic())
        self.maybe_reopen_bus(time.monotonic())
        self.keep_learnt_state(time.monotonic())
        return True

    def _run_frame(self, receiver: ReceiveQueue, t_start_wall: float) -> None:
        period = self.config.runtime.period_s
        self.trigger = trigger = FrameTrigger(self.core, period)
        self.t_origin = t_start_wall
        q = receiver.queue
        stop = self.stop
        end = None if self.args.duration is None else t_start_wall + self.args.duration
        while not stop.requested and (end is None or time.time() < end):
            try:
                stamp, msg = q.get(timeout=period)
            except queue.Empty:
                results = trigger.advance_to(time.time() - period)
            else:
                results = self.handle_received(stamp, msg)
            self.complete_cycles(results)

    def complete_cycles(self, results) -> None:
        """Sends what the triggered cycles produced and keeps the watchdog and bus state current."""
        for _, frames in results:
            self.watchdog.cycle_completed()
            self.send(frames, time.time())
        self.watchdog.poll()
        self.poll_bus_state(time.monotonic())
        self.maybe_reopen_bus(time.monotonic())
        if results:
            self.keep_learnt_state(time.monotonic())

    def _run_lockstep(self, receiver: ReceiveQueue) -> None:
        from firmware_py.lockstep import LockstepTrigger  # noqa: PLC0415
        self.trigger = trigger = LockstepTrigger.from_config(self.core, self.config)
        q = receiver.queue
        stop = self.stop
        poll_s = min(self.config.runtime.period_s, trigger.set_timeout_s / 4)
        duration = self.args.duration
        # --duration counts simulation time (the plant's sensor sets), and a bus silent for as long
        # in wall time ends the run as well: a plant that has stopped never advances the clock.
        last_frame = time.monotonic()
        while not stop.requested:
            try:
                stamp, msg = q.get(timeout=poll_s)
            except queue.Empty:
                results = trigger.poll()
                if duration is not None and time.monotonic() - last_frame >= duration:
                    stop.request(f"duration (bus silent for {duration:g} s)")
            else:
                if msg is not STOP and stamp is not None:
                    last_frame = time.monotonic()
                results = self.handle_received(stamp, msg)
            self.complete_cycles(results)
            if duration is not None and trigger.now_s >= duration - 1e-9:
                break

    def summary(self, duration: float, drops, scenario) -> str:
        core, stats = self.core, self.core.stats
        db = load_database()

        def name(frame_id):
            msg = db.get_message_by_frame_id(frame_id) if frame_id in {m.frame_id for m in db.messages} else None
            return f"0x{frame_id:03X} {msg.name if msg else '?'}"

        lines = [f"summary: {duration:.2f} s (ended by {self.stop_reason or 'duration'}), "
                 f"{stats.cycles} cycles, final state {core.state.name}, "
                 f"mode {core.active_mode.name} (requested {core.requested_mode.name})"]
        lines.append("frames in:  " + (", ".join(
            f"{name(i)} {n} (accepted {stats.frames_accepted[i]})" for i, n in sorted(stats.frames_in.items()))
            or "none"))
        if stats.ignored_ids:
            lines.append("ignored:    " + ", ".join(f"0x{i:03X} x{n}" for i, n in sorted(stats.ignored_ids.items())))
        out_word = "would send" if self.args.listen_only else "sent"
        counts = stats.frames_out if self.args.listen_only else self.sent_ok
        lines.append(f"frames out ({out_word}): " + (", ".join(
            f"{name(i)} {n}" for i, n in sorted(counts.items())) or "none")
            + (f"; send failures {self.send_failures}" if self.send_failures else ""))
        if scenario is not None:
            lines.append(f"scenario:   {scenario.sent} sensor frames sent"
                         + (f", {scenario.send_failures} failed" if scenario.send_failures else ""))
        if self.receiver is not None and self.receiver.errors:
            lines.append(f"receive errors: {self.receiver.errors} "
                         f"(receiving again {self.receiver.recoveries} time(s))")
        for frame_log in self.session.logs:
            lines.append(f"{frame_log.name}: {frame_log.written} frames written"
                         + (f", {frame_log.write_failures} write failure(s) (last {frame_log.last_error})"
                            if frame_log.write_failures else "")
                         + (f", {frame_log.dropped} dropped (queue full)" if frame_log.dropped else ""))
        if self.sidecar_error:
            lines.append(f"start-up report not written: {self.sidecar_error}")
        if self.crash is not None:
            lines.append(f"crash:      {self.crash!r} (fail-safe command sent)")
        if self.bus_reopens or self.bus_reopen_failures:
            lines.append(f"bus reopened: {self.bus_reopens} time(s) "
                         f"({self.bus_reopen_failures} failed attempt(s) while the device was gone)")
        lines.append("states:     " + ", ".join(f"{ControllerState(s).name} {n}"
                                               for s, n in sorted(stats.state_cycles.items()) if n) + " cycles")
        shown = list(core.transitions)
        if core.transition_count > len(shown):
            lines.append(f"  ({core.transition_count} transitions in all; the last {len(shown)}:)")
        for tr in shown:
            lines.append(f"  t={tr.t_s - self.t_origin:7.3f} s {tr.from_state.name} -> {tr.to_state.name}: {tr.cause}")
        e2e = {f"0x{i:03X}": {k: v for k, v in vars(c).items() if v and k != "ok"}
               for i, c in sorted(stats.e2e.items())}
        e2e = {k: v for k, v in e2e.items() if v}
        lines.append(f"faults:     timeouts {dict((f'0x{i:03X}', n) for i, n in stats.timeouts.items()) or 0}, "
                     f"E2E {e2e or 0}, plausibility {dict(stats.plausibility) or 0}, "
                     f"bus errors {dict(stats.bus_errors) or 0}, overruns {stats.overruns}, "
                     f"invalid ModeReq {stats.mode_req_invalid}, error frames {stats.error_frames}")
        lateness_max_s = (self.sensor_lateness_max_s if isinstance(self.trigger, SensorTrigger)
                          else getattr(self.trigger, 'lateness_max_s', 0.0))
        lines.append(f"timing:     worst start lateness {lateness_max_s * 1e3:.2f} ms")
        if self.learnt_state is not None:
            kept = self.learnt_state.status()
            start = ("started from it" if kept["restored"] else
                     f"started without it ({kept['restore_note']})")
            lines.append(f"learnt:     {kept['path']}: {start}; {kept['writes']} write(s), "
                         f"{kept['write_failures']} failed")
        if hasattr(self.trigger, "describe"):
            lines.append(f"trigger:    {self.trigger.describe()}")
        if drops is not None:
            lines.append(f"kernel drops: {drops}")
        if core.law_unavailable_reason:
            lines.append(f"note:       {core.law_unavailable_reason}: SKYHOOK modes unavailable")
        return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problem = args.log and canlog.log_format_problem(args.log, "frame")
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_USAGE
    # The stop handlers first: a SIGTERM during start-up (configuration, maps, logging) is then a
    # clean stop before the bus opens, or a fail-safe one once it is open, never a kill by signal.
    stop = StopRequest()
    stop.install()
    overrides = (None if args.log_rotate_bytes is None
                 else {"logging": {"rotate_max_bytes": args.log_rotate_bytes}})
    config = load_config(args.config, overrides)
    pump = setup_logging(-1 if args.quiet else args.verbose)
    runner = Runner(args, config, stop=stop)
    try:
        return runner.run()
    except BusOpenError as exc:
        pump.stop()      # the log lines before the error line
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BUS_ERROR
    finally:
        pump.stop()

"""``python -m firmware_py run``: the controller on a CAN bus at 100 Hz.

    python -m firmware_py run [--config FILE] [--interface socketcan|virtual|udp_multicast]
        [--channel CH] [--mode safe|sky-cg|sky-ra] [--trigger clock|frame|lockstep] [--duration S]
        [--log FILE] [--listen-only] [--scenario demo]

- ``--trigger clock`` (default): real-time rate keeper; frames are stamped with the monotonic
  clock when the receive thread gets them, cycles run on absolute deadlines.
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
- ``--log FILE``: every received frame (through a ``can.Notifier`` listener, so the reader never
  waits for the disk) and every sent frame (written explicitly: buses do not echo own frames),
  in the format ``can.Logger`` picks from the extension (.log candump, .asc, .blf, ...), through
  ``canlog.open_can_log`` (rotation by ``logging.rotate_max_bytes``, ``rotate_count`` files
  kept, gzip if ``compress_rotated``; a log left by a previous run is moved aside). The start-up
  report (versions, hashes, bus, real-time settings obtained) is logged and written next to it as
  ``<log>.meta.json``.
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
- SIGINT/SIGTERM (systemd's KillSignal): the fail-safe command is sent once more, the logs
  flushed, the bus closed, exit 0.
- A broken configuration or an unusable bus: one error line, non-zero exit.
"""
from __future__ import annotations

import argparse
import errno
import logging
import math
import queue
import signal
import sys
import threading
import time

import can
import numpy as np

from firmware_py import canlog, sdnotify, startup
from firmware_py.bus import (BusOpenError, drop_delta, open_bus, read_drop_counters,
                             resolve_bus_spec, set_receive_buffer)
from firmware_py.codec import FrameEncoder, load_database
from firmware_py.config import load_config
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import ClockTrigger, FrameTrigger, apply_realtime
from firmware_py.types import ControllerState, ControlMode

log = logging.getLogger("firmware_py.runner")

EXIT_BUS_ERROR = 3
SCENARIOS = ("demo",)
# How often the runner asks python-can for the bus state: a driver call on some backends, and a
# bus-off lasts far longer than this; the core's recovery debounce (0.5 s) outlasts the interval,
# so a persisting ERROR state keeps the controller SAFE without a gap.
BUS_STATE_POLL_S = 0.2
# Back-off of the receive thread after a failed recv, doubling per error in a row. The cap stays
# below the recovery debounce (supervision.recovery_debounce_s, 0.5 s): a bus that keeps failing
# is reported again before the last report's hold expires, so the controller stays SAFE without
# a gap; and a link that comes back is read again within the cap.
RECEIVE_BACKOFF_MIN_S = 0.01
RECEIVE_BACKOFF_MAX_S = 0.2
# Errors that mean the socket's device is gone (not merely down): only a new bus helps.
DEVICE_GONE_ERRNOS = frozenset({errno.ENODEV, errno.ENXIO, errno.EBADF})
# Between attempts to reopen a vanished bus: an interface re-created by udev or a script is back
# within a second; trying faster only fills the log.
BUS_REOPEN_INTERVAL_S = 1.0


# What a stop request puts into the receive queue, in place of (stamp, message): it ends the
# loop's queue wait at once (see StopRequest).
STOP = object()


def device_gone(exc: BaseException) -> bool:
    """Whether a bus error says the device itself is gone (ENODEV/ENXIO/EBADF)."""
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code in DEVICE_GONE_ERRNOS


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


def setup_logging(verbose: int) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(FieldsFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("firmware_py")
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose > 1 else logging.INFO if verbose >= 0 else logging.WARNING)
    root.propagate = False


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
# receiving
# ------------------------------------------------------------------------------------------------
class ReceiveQueue(can.Listener):
    """Hands received frames to the control loop, stamped in the receiving thread.

    A failing ``bus.recv`` (socketcan: ENETDOWN once the interface is set down, ENODEV, a closed
    socket) reaches ``on_error`` in the Notifier's thread. The error goes to the loop as
    ``(None, exc)`` (a bus error for the core) and the call returns True, i.e. handled: the
    Notifier then keeps reading instead of ending its thread, so frames flow again once the
    interface is back. Before returning, the thread backs off (RECEIVE_BACKOFF_*): a bus whose
    recv fails at once on every call would otherwise spin and flood the queue.
    """

    def __init__(self, stamp, *, backoff_min_s: float | None = None, backoff_max_s: float | None = None):
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self._stamp = stamp
        self.backoff_min_s = RECEIVE_BACKOFF_MIN_S if backoff_min_s is None else backoff_min_s
        self.backoff_max_s = RECEIVE_BACKOFF_MAX_S if backoff_max_s is None else backoff_max_s
        self.errors = 0                 # receive errors in total
        self.recoveries = 0             # times a frame arrived after a run of errors
        self._consecutive_errors = 0
        self._stopping = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        if self._consecutive_errors:
            log.warning("receiving again after %d receive error(s)", self._consecutive_errors,
                        extra={"fields": {"event": "receive_recovered", "errors": self._consecutive_errors}})
            self._consecutive_errors = 0
            self.recoveries += 1
        self.queue.put((self._stamp(msg), msg))

    def on_error(self, exc: Exception) -> bool:
        self.errors += 1
        self._consecutive_errors += 1
        if self._consecutive_errors == 1:
            log.warning("receive failed: %s; retrying", exc,
                        extra={"fields": {"event": "receive_error", "error": str(exc)}})
        self.queue.put((None, exc))
        self._stopping.wait(self.backoff_s(self._consecutive_errors))
        return True

    def backoff_s(self, consecutive_errors: int) -> float:
        """Pause after the n-th error in a row: doubling from the minimum, capped."""
        return min(self.backoff_max_s, self.backoff_min_s * 2.0 ** min(consecutive_errors - 1, 30))

    def stop(self) -> None:
        """Ends a back-off pause at once (before ``Notifier.stop`` joins the thread)."""
        self._stopping.set()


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
    p = argparse.ArgumentParser(prog="python -m firmware_py run",
                                description="Run the suspension controller on a CAN bus.")
    p.add_argument("--config", help="TOML file merged over the shipped defaults")
    p.add_argument("--interface", choices=("socketcan", "virtual", "udp_multicast"))
    p.add_argument("--channel")
    p.add_argument("--mode", choices=("safe", "sky-cg", "sky-ra"),
                   help="mode until a SUSP_MODE_REQ arrives (default: controller.default_mode)")
    p.add_argument("--trigger", choices=("clock", "frame", "lockstep"), default="clock")
    p.add_argument("--duration", type=float, help="stop after S seconds (default: run until a signal)")
    p.add_argument("--log", help="frame log; format by extension (.log candump, .asc, .blf)")
    p.add_argument("--listen-only", action="store_true", help="shadow mode: compute, never send")
    p.add_argument("--scenario", choices=SCENARIOS, help="built-in sensor scenario on the same channel")
    p.add_argument("-v", "--verbose", action="count", default=0)
    p.add_argument("-q", "--quiet", action="store_true")
    return p


class Runner:
    """One controller run (``run()``) as the command line configured it.

    ``bus_factory(spec)`` opens each bus (the controller's, and the demo scenario's second one);
    default ``firmware_py.bus.open_bus``. Tests pass buses of their own through it.
    """

    def __init__(self, args, config, *, bus_factory=open_bus):
        self.args = args
        self.config = config
        self.bus_factory = bus_factory
        self.stop = StopRequest()
        self.sent_ok = {}
        self.send_failures = 0
        self._send_failing = False
        self.would_send = 0
        self.receiver: ReceiveQueue | None = None
        self.frame_log: can.Listener | None = None
        self.shadow_log: can.Listener | None = None
        self.notifier: sdnotify.SdNotifier | None = None
        self.watchdog: sdnotify.LoopWatchdog | None = None
        self._last_shadow_report = -math.inf
        self._next_bus_state_poll = -math.inf
        self._bus_state_pollable = True
        self.bus_state_errors = 0
        self.t_origin = 0.0
        self.spec = None
        self.can_notifier: can.Notifier | None = None
        self._listeners: list = []
        self._device_gone_since: float | None = None
        self._next_reopen = -math.inf
        self._reopen_failing = False
        self.bus_reopens = 0
        self.bus_reopen_failures = 0

    @property
    def stop_requested(self) -> bool:
        return self.stop.requested

    @property
    def stop_reason(self) -> str:
        return self.stop.reason

    def request_stop(self, signum, _frame) -> None:
        """As a SIGINT/SIGTERM would (usable from any thread)."""
        self.stop.on_signal(signum, _frame)

    def send(self, frames, now_wall: float) -> None:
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
                self.bus.send(msg, timeout=self.config.runtime.period_s)
            except (can.CanError, OSError) as exc:
                self.send_failures += 1
                self.core.report_bus_error(self._now_core(), f"send failed: {exc}")
                self._note_device_gone(exc)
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

    def _now_core(self) -> float:
        if self.args.trigger == "lockstep":
            return self.trigger.now_s
        return time.monotonic() if self.args.trigger == "clock" else time.time()

    def poll_bus_state(self, now_mono: float) -> None:
        """At most every BUS_STATE_POLL_S: python-can's bus state; ERROR is a bus error."""
        if not self._bus_state_pollable or now_mono < self._next_bus_state_poll:
            return
        self._next_bus_state_poll = now_mono + BUS_STATE_POLL_S
        try:
            state = self.bus.state
        # python-can backends that cannot report a bus state raise NotImplementedError from
        # the property: that is the backend's answer, not unfinished code here.
        except (can.CanError, NotImplementedError, AttributeError, OSError) as exc:
            self._bus_state_pollable = False
            log.info("bus state not available from this backend (%s): not polled", exc)
            return
        if state == can.BusState.ERROR:
            self.bus_state_errors += 1
            self.core.report_bus_error(self._now_core(), "bus state ERROR (bus-off)")

    def _note_device_gone(self, exc: BaseException) -> None:
        if self._device_gone_since is None and device_gone(exc):
            self._device_gone_since = time.monotonic()
            log.warning("bus device gone (%s): reopening it every %.1f s", exc, BUS_REOPEN_INTERVAL_S,
                        extra={"fields": {"event": "bus_gone", "error": str(exc)}})

    def maybe_reopen_bus(self, now_mono: float) -> None:
        """Once the device is gone: at most every BUS_REOPEN_INTERVAL_S, a new bus from
        ``bus_factory``; on success the reader moves to it (the old one is shut down)."""
        if self._device_gone_since is None or now_mono < self._next_reopen:
            return
        self._next_reopen = now_mono + BUS_REOPEN_INTERVAL_S
        try:
            new_bus = self.bus_factory(self.spec)
        except (BusOpenError, can.CanError, OSError, ValueError) as exc:
            self.bus_reopen_failures += 1
            if not self._reopen_failing:
                self._reopen_failing = True
                log.warning("bus %s cannot be reopened yet: %s (retrying)", self.spec.describe(), exc,
                            extra={"fields": {"event": "bus_reopen_failed", "error": str(exc)}})
            return
        # The reader thread ends within one back-off (it is in recv or waiting after an error);
        # the controller is SAFE without a bus, so the pause costs nothing it has not lost.
        if self.can_notifier is not None:
            # Notifier.stop() stops its listeners too: the receive queue and the frame log go on.
            for listener in self._listeners:
                self.can_notifier.remove_listener(listener)
            self.can_notifier.stop()
        old, self.bus = self.bus, new_bus
        try:
            old.shutdown()
        except (can.CanError, OSError) as exc:   # a socket of a vanished device may not close cleanly
            log.info("closing the vanished bus: %s", exc)
        set_receive_buffer(new_bus, self.config.bus.receive_buffer_bytes)
        self.can_notifier = can.Notifier(new_bus, self._listeners, timeout=0.05)
        self.bus_reopens += 1
        gone_s = now_mono - self._device_gone_since
        self._device_gone_since = None
        self._reopen_failing = False
        self._bus_state_pollable = True
        log.warning("bus %s reopened after %.1f s", self.spec.describe(), gone_s,
                    extra={"fields": {"event": "bus_reopened", "gone_s": gone_s}})

    def handle_received(self, stamp, msg) -> list:
        if msg is STOP:
            return []
        if stamp is None:  # the Notifier's reader failed: the bus is unusable
            self.core.report_bus_error(self._now_core(), f"receive failed: {msg}")
            self._note_device_gone(msg)
            return []
        if self.args.trigger == "clock":
            self.core.on_frame(msg.arbitration_id, bytes(msg.data), stamp,
                               is_extended=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                               is_remote=msg.is_remote_frame)
            return []
        return self.trigger.feed(msg.arbitration_id, bytes(msg.data), stamp,
                                 is_extended=msg.is_extended_id, is_error_frame=msg.is_error_frame,
                                 is_remote=msg.is_remote_frame)

    def run(self) -> int:
        args, config = self.args, self.config
        mode = ControlMode.from_cli(args.mode) if args.mode else None
        self.core = ControllerCore(config, mode)
        self.spec = spec = resolve_bus_spec(config, args.interface, args.channel)
        stamp = (lambda msg: time.monotonic()) if args.trigger == "clock" else (lambda msg: msg.timestamp)
        # Below the recovery debounce: a persisting receive error keeps the controller SAFE.
        self.receiver = receiver = ReceiveQueue(stamp, backoff_max_s=min(
            RECEIVE_BACKOFF_MAX_S, config.supervision.recovery_debounce_s / 2))
        # Before any thread starts: a signal from now on ends the loop whatever the bus does,
        # and every thread inherits the scheduling and the CPUs.
        self.stop.wake(receiver.queue)
        self.stop.install()
        apply_realtime(config.runtime.realtime_priority, config.runtime.cpu_affinity)
        self.bus = self.bus_factory(spec)
        scenario_bus = None
        scenario = None
        drops_before = read_drop_counters(spec.interface, spec.channel)
        try:
            granted, _ = set_receive_buffer(self.bus, config.bus.receive_buffer_bytes)
            log.info("bus %s open%s", spec.describe(),
                     f", receive buffer {granted} bytes" if granted else "")
            if args.log:
                try:
                    self.frame_log = canlog.open_can_log(args.log, config.logging)
                    if args.listen_only:
                        self.shadow_log = canlog.open_can_log(canlog.shadow_log_path(args.log),
                                                              config.logging)
                except (OSError, ValueError) as exc:
                    raise BusOpenError(f"cannot write frame log {args.log}: {exc}") from None
            if args.scenario == "demo":
                scenario_bus = self.bus_factory(spec)
                scenario = DemoScenario(scenario_bus, mode or self.core.default_mode,
                                        period_s=config.runtime.period_s)
            self._listeners = [receiver] + ([self.frame_log] if self.frame_log else [])
            self.can_notifier = can.Notifier(self.bus, self._listeners, timeout=0.05)
            # after apply_realtime(): the report shows the scheduling actually obtained
            report = startup.startup_report(
                config, {"interface": spec.interface, "channel": spec.channel,
                         "bitrate": config.bus.bitrate, "source": spec.source},
                startup.current_realtime_info(config.runtime.realtime_priority,
                                              tuple(config.runtime.cpu_affinity)))
            startup.log_startup(report, log)
            if args.log:
                startup.write_sidecar(report, args.log)
            self.notifier = sdnotify.SdNotifier()
            self.watchdog = sdnotify.LoopWatchdog(self.notifier, config.runtime.period_s)
            if scenario is not None:
                scenario.start()
            self.notifier.ready(status=f"running on {spec.describe()}"
                                + (" (shadow)" if args.listen_only else ""))
            t_start_wall = time.time()
            if args.trigger == "clock":
                self._run_clock(receiver, t_start_wall)
            elif args.trigger == "lockstep":
                self._run_lockstep(receiver)
            else:
                self._run_frame(receiver, t_start_wall)
            t_end = self._now_core()
            reason = self.stop_reason or "duration"
            final = self.core.safe_frames(t_end, cause=f"shutdown ({reason})")
            self.send(final, time.time())
            log.info("fail-safe command sent (%s)", reason,
                     extra={"fields": {"event": "fail_safe_sent", "reason": reason}})
            duration = time.time() - t_start_wall
        finally:
            if self.notifier is not None:
                self.notifier.stopping()
            if scenario is not None:
                scenario.stop_event.set()
                scenario.join(timeout=1.0)
            if receiver is not None:
                receiver.stop()
            if self.can_notifier is not None:
                self.can_notifier.stop()
            if self.frame_log is not None:
                self.frame_log.stop()
            if self.shadow_log is not None:
                self.shadow_log.stop()
            self.bus.shutdown()
            if scenario_bus is not None:
                scenario_bus.shutdown()
            if self.notifier is not None:
                self.notifier.close()
        drops = drop_delta(drops_before, read_drop_counters(spec.interface, spec.channel))
        print(self.summary(duration, drops, scenario))
        return 0

    def _run_clock(self, receiver: ReceiveQueue, t_start_wall: float) -> None:
        config = self.config
        self.trigger = trigger = ClockTrigger(self.core, config.runtime.period_s,
                                              gc_control=config.runtime.gc_freeze)
        q = receiver.queue

        def idle(deadline: float) -> None:
            while not self.stop_requested:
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
            while not self.stop_requested:
                overruns = trigger.overruns
                t_cycle, frames = trigger.step(idle)
                watchdog.cycle_completed(overrun=trigger.overruns != overruns)
                watchdog.poll()
                if self.stop_requested:
                    break
                self.send(frames, time.time())
                self.poll_bus_state(time.monotonic())
                self.maybe_reopen_bus(time.monotonic())
                if end is not None and t_cycle >= end - 1e-9:
                    break
        finally:
            trigger.stop()

    def _run_frame(self, receiver: ReceiveQueue, t_start_wall: float) -> None:
        period = self.config.runtime.period_s
        self.trigger = trigger = FrameTrigger(self.core, period)
        self.t_origin = t_start_wall
        q = receiver.queue
        end = None if self.args.duration is None else t_start_wall + self.args.duration
        while not self.stop_requested and (end is None or time.time() < end):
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

    def _run_lockstep(self, receiver: ReceiveQueue) -> None:
        from firmware_py.lockstep import LockstepTrigger  # noqa: PLC0415
        self.trigger = trigger = LockstepTrigger.from_config(self.core, self.config)
        q = receiver.queue
        poll_s = min(self.config.runtime.period_s, trigger.set_timeout_s / 4)
        while not self.stop_requested:
            try:
                stamp, msg = q.get(timeout=poll_s)
            except queue.Empty:
                results = trigger.poll()
            else:
                results = self.handle_received(stamp, msg)
            self.complete_cycles(results)
            if self.args.duration is not None and trigger.now_s >= self.args.duration - 1e-9:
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
        if self.bus_reopens or self.bus_reopen_failures:
            lines.append(f"bus reopened: {self.bus_reopens} time(s) "
                         f"({self.bus_reopen_failures} failed attempt(s) while the device was gone)")
        lines.append("states:     " + ", ".join(f"{ControllerState(s).name} {n}"
                                               for s, n in sorted(stats.state_cycles.items()) if n) + " cycles")
        for tr in core.transitions:
            lines.append(f"  t={tr.t_s - self.t_origin:7.3f} s {tr.from_state.name} -> {tr.to_state.name}: {tr.cause}")
        e2e = {f"0x{i:03X}": {k: v for k, v in vars(c).items() if v and k != "ok"}
               for i, c in sorted(stats.e2e.items())}
        e2e = {k: v for k, v in e2e.items() if v}
        lines.append(f"faults:     timeouts {dict((f'0x{i:03X}', n) for i, n in stats.timeouts.items()) or 0}, "
                     f"E2E {e2e or 0}, plausibility {dict(stats.plausibility) or 0}, "
                     f"bus errors {dict(stats.bus_errors) or 0}, overruns {stats.overruns}, "
                     f"invalid ModeReq {stats.mode_req_invalid}, error frames {stats.error_frames}")
        lines.append(f"timing:     worst start lateness {getattr(self.trigger, 'lateness_max_s', 0.0) * 1e3:.2f} ms")
        if hasattr(self.trigger, "describe"):
            lines.append(f"trigger:    {self.trigger.describe()}")
        if drops is not None:
            lines.append(f"kernel drops: {drops}")
        if core.law_unavailable_reason:
            lines.append(f"note:       {core.law_unavailable_reason}: SKYHOOK modes unavailable")
        return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = load_config(args.config)
    setup_logging(-1 if args.quiet else args.verbose)
    runner = Runner(args, config)
    try:
        return runner.run()
    except BusOpenError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BUS_ERROR

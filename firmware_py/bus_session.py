"""The controller's bus for one run: open it, read it, log it, reopen it, close it.

``BusSession`` owns what lives as long as the run's connection to the vehicle and is no business
of the control loops: the python-can bus, the receive thread that feeds the loop's
``ReceiveQueue`` and the frame log, the frame logs themselves (written off the control thread,
``canlog.BackgroundLog``) and the reopening of a bus whose device vanished. ``close()`` undoes
everything exactly once, in order: receive thread stopped, logs flushed and stopped, bus shut
down.

Receiving: ``ReceiveThread`` is python-can's ``Notifier`` reading loop (``bus.recv(timeout)``,
listeners called in the reading thread) with two differences the controller needs. It sets its
own scheduling as it starts (``receive_priority``: one below the control loop's SCHED_FIFO
priority, so a babbling bus can delay the cycle by no more than the GIL's switch interval while
frames are still stamped as soon as the loop idles), and stopping it never stops its listeners:
the receive queue and the frame log outlive a reopened bus, and each is stopped once, by
``close()``.
"""
from __future__ import annotations

import errno
import logging
import math
import queue
import threading
import time

import can

from firmware_py import canlog
from firmware_py.bus import BusOpenError, receive_filters, set_receive_buffer, with_receive_filters
from firmware_py.codec import load_database, received_frame_ids
from firmware_py.scheduler import leave_stop_signals_to_main_thread, set_thread_scheduling

log = logging.getLogger("firmware_py.bus_session")

# Back-off of the receive thread after a failed recv, doubling per error in a row. The cap stays
# below the recovery debounce (supervision.recovery_debounce_s, 0.5 s): a bus that keeps failing
# is reported again before the last report's hold expires, so the controller stays SAFE without
# a gap; and a link that comes back is read again within the cap.
RECEIVE_BACKOFF_MIN_S = 0.01
RECEIVE_BACKOFF_MAX_S = 0.2
# How long one bus.recv waits: a stop or reopen waits at most this long for the thread.
RECEIVE_POLL_S = 0.05
# Errors that mean the socket's device is gone (not merely down): only a new bus helps.
DEVICE_GONE_ERRNOS = frozenset({errno.ENODEV, errno.ENXIO, errno.EBADF})
# Between attempts to reopen a vanished bus: an interface re-created by udev or a script is back
# within a second; trying faster only fills the log.
BUS_REOPEN_INTERVAL_S = 1.0


def device_gone(exc: BaseException) -> bool:
    """Whether a bus error says the device itself is gone (ENODEV/ENXIO/EBADF)."""
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code in DEVICE_GONE_ERRNOS


class ReceiveThreadCrashed(RuntimeError):
    """The receive thread's own code (not the bus) failed: a fault of the program, so fatal."""


class ReceiveQueue(can.Listener):
    """Hands received frames to the control loop, stamped in the receiving thread.

    A failing ``bus.recv`` (socketcan: ENETDOWN once the interface is set down, ENODEV, a closed
    socket) reaches ``on_error`` in the reading thread. The error goes to the loop as
    ``(None, exc)`` (a bus error for the core) and the call returns True, i.e. handled: the
    reader then keeps reading instead of ending its thread, so frames flow again once the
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
        """Ends a back-off pause at once (before the reading thread is joined)."""
        self._stopping.set()


class ReceiveThread(threading.Thread):
    """Reads one bus into the receive queue and the frame log until ``stop()``.

    Any exception of ``bus.recv`` is the bus's (python-can backends raise more than CanError
    when a socket dies) and goes to ``receiver.on_error``; an exception of the listeners is a
    fault of this program: it is handed to the loop as ``(None, ReceiveThreadCrashed)`` and the
    thread ends.
    """

    def __init__(self, bus: can.BusABC, receiver: ReceiveQueue, frame_log: can.Listener | None, *,
                 priority: int = 0, poll_s: float = RECEIVE_POLL_S):
        super().__init__(name="can-receive", daemon=True)
        self.bus = bus
        self.receiver = receiver
        self.frame_log = frame_log
        self.priority = priority
        self.poll_s = poll_s
        self.scheduling_warning: str | None = None
        self._stop_event = threading.Event()

    def run(self) -> None:
        leave_stop_signals_to_main_thread()
        self.scheduling_warning = set_thread_scheduling(self.priority)
        stop = self._stop_event
        receiver, frame_log = self.receiver, self.frame_log
        while not stop.is_set():
            try:
                msg = self.bus.recv(self.poll_s)
            except Exception as exc:  # noqa: BLE001 - whatever recv raises, the bus failed
                if stop.is_set():
                    return
                receiver.on_error(exc)
                continue
            if msg is None:
                continue
            try:
                receiver.on_message_received(msg)
                if frame_log is not None:
                    frame_log.on_message_received(msg)
            except Exception as exc:  # noqa: BLE001 - handed to the loop, which ends the run
                receiver.queue.put((None, ReceiveThreadCrashed(f"receive thread failed: {exc!r}")))
                return

    def stop(self, timeout: float = 2.0) -> bool:
        """Ends the thread (within one recv poll or back-off); False if it did not end in time."""
        self._stop_event.set()
        if self.is_alive():
            self.join(timeout)
        return not self.is_alive()


class BusSession:
    """The bus, its reader, its logs and its reopening for one run.

    ``bus_factory(spec)`` opens a bus (``firmware_py.bus.open_bus``), ``log_factory(path,
    logging_config)`` a frame log writer (``canlog.open_can_log``); tests pass their own.
    ``open()`` opens the bus and the logs but starts no thread; ``start_receiving()`` starts the
    reader. ``receive_priority``: the reader's SCHED_FIFO priority (0: normal scheduling).
    """

    def __init__(self, spec, config, receiver: ReceiveQueue, *, bus_factory, log_path=None,
                 listen_only: bool = False, log_factory=canlog.open_can_log, receive_priority: int = 0,
                 log_all: bool = False):
        self.spec = spec
        self.config = config
        self.receiver = receiver
        self.bus_factory = bus_factory
        self.log_path = log_path
        self.listen_only = listen_only
        self.log_factory = log_factory
        self.receive_priority = receive_priority
        self.log_all = log_all
        self.bus: can.BusABC | None = None
        self.frame_log: canlog.BackgroundLog | None = None
        self.shadow_log: canlog.BackgroundLog | None = None
        self.reader: ReceiveThread | None = None
        self.receive_buffer_bytes: int | None = None
        self.bus_reopens = 0
        self.bus_reopen_failures = 0
        self._device_gone_since: float | None = None
        self._next_reopen = -math.inf
        self._reopen_failing = False
        self._closed = False

    # -- opening ---------------------------------------------------------------------------------
    def open(self) -> None:
        """Bus and frame logs; a bus or log that cannot be opened is a BusOpenError.

        The bus passes only the frames the controller receives (acceptance filters from the
        DBC, in the kernel on socketcan), unless ``log_all``: then every frame on the bus
        reaches the frame log and the controller ignores the unrelated ones itself."""
        self.spec = with_receive_filters(self.spec, self.receive_filters())
        self.bus = self.bus_factory(self.spec)
        self.receive_buffer_bytes, _ = set_receive_buffer(self.bus, self.config.bus.receive_buffer_bytes)
        log.info("bus %s open%s", self.spec.describe(),
                 f", receive buffer {self.receive_buffer_bytes} bytes" if self.receive_buffer_bytes else "")
        if self.log_path:
            try:
                self.frame_log = canlog.BackgroundLog(self.log_factory(self.log_path, self.config.logging),
                                                      name="frame log")
                if self.listen_only:
                    shadow = canlog.shadow_log_path(self.log_path)
                    self.shadow_log = canlog.BackgroundLog(self.log_factory(shadow, self.config.logging),
                                                           name="shadow log")
            except (OSError, ValueError) as exc:
                raise BusOpenError(f"cannot write frame log {self.log_path}: {exc}") from None

    def receive_filters(self) -> list[dict] | None:
        """``can_filters`` for the bus: the DBC's received frame IDs, None with ``log_all``."""
        return None if self.log_all else receive_filters(received_frame_ids(load_database()))

    def start_receiving(self) -> None:
        self.reader = ReceiveThread(self.bus, self.receiver, self.frame_log, priority=self.receive_priority)
        self.reader.start()

    # -- logging ---------------------------------------------------------------------------------
    @property
    def logs(self) -> list:
        return [x for x in (self.frame_log, self.shadow_log) if x is not None]

    def log_write_failures(self) -> int:
        return sum(x.write_failures for x in self.logs)

    def log_frames_dropped(self) -> int:
        return sum(x.dropped for x in self.logs)

    # -- a vanished device -----------------------------------------------------------------------
    def note_error(self, exc: BaseException) -> None:
        """A failed recv or send: once the device is gone, reopening starts."""
        if self._device_gone_since is None and device_gone(exc):
            self._device_gone_since = time.monotonic()
            log.warning("bus device gone (%s): reopening it every %.1f s", exc, BUS_REOPEN_INTERVAL_S,
                        extra={"fields": {"event": "bus_gone", "error": str(exc)}})

    @property
    def device_gone(self) -> bool:
        return self._device_gone_since is not None

    def maybe_reopen(self, now_mono: float) -> bool:
        """Once the device is gone: at most every BUS_REOPEN_INTERVAL_S, a new bus from
        ``bus_factory``; on success the reader moves to it (the old bus is shut down). True when
        reopened."""
        if self._device_gone_since is None or now_mono < self._next_reopen:
            return False
        self._next_reopen = now_mono + BUS_REOPEN_INTERVAL_S
        try:
            new_bus = self.bus_factory(self.spec)
        except (BusOpenError, can.CanError, OSError, ValueError) as exc:
            self.bus_reopen_failures += 1
            if not self._reopen_failing:
                self._reopen_failing = True
                log.warning("bus %s cannot be reopened yet: %s (retrying)", self.spec.describe(), exc,
                            extra={"fields": {"event": "bus_reopen_failed", "error": str(exc)}})
            return False
        # The reader ends within one poll or back-off; the controller is SAFE without a bus, so
        # the pause costs nothing it has not lost. The queue and the log go on with the new bus.
        if self.reader is not None:
            self.reader.stop()
        old, self.bus = self.bus, new_bus
        try:
            old.shutdown()
        except (can.CanError, OSError) as exc:   # a socket of a vanished device may not close cleanly
            log.info("closing the vanished bus: %s", exc)
        set_receive_buffer(new_bus, self.config.bus.receive_buffer_bytes)
        if self.reader is not None:
            self.start_receiving()
        self.bus_reopens += 1
        gone_s = now_mono - self._device_gone_since
        self._device_gone_since = None
        self._reopen_failing = False
        log.warning("bus %s reopened after %.1f s", self.spec.describe(), gone_s,
                    extra={"fields": {"event": "bus_reopened", "gone_s": gone_s}})
        return True

    # -- closing ---------------------------------------------------------------------------------
    def stop_receiving(self) -> None:
        self.receiver.stop()
        if self.reader is not None and not self.reader.stop():
            log.warning("receive thread did not end within its timeout")

    def close(self) -> None:
        """Reader stopped, logs flushed and stopped, bus shut down: each once, whatever failed."""
        if self._closed:
            return
        self._closed = True
        self.stop_receiving()
        for frame_log in self.logs:
            frame_log.stop()
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.warning("closing the bus: %s", exc)

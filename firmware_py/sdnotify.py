"""systemd's ``sd_notify`` protocol, spoken directly over ``$NOTIFY_SOCKET`` (no extra library).

The protocol is one AF_UNIX datagram per notification, newline-separated ``KEY=value`` pairs
(``READY=1``, ``WATCHDOG=1``, ``STOPPING=1``, ``STATUS=...``). ``$NOTIFY_SOCKET`` is either a
filesystem path or, with a leading ``@``, a name in the Linux abstract namespace. Outside systemd
the variable is absent and every call is a cheap no-op, so the runner can always notify.

``LoopWatchdog`` is the policy on top: it sends ``WATCHDOG=1`` only while the control loop is
healthy (the last completed cycle is recent and overruns are not persistent), so systemd's
``WatchdogSec`` restarts a controller whose loop stalls even if the process itself is alive.

``StatusFile`` tells the same supervisor side, and tools on the host (``monitor
--status-file``), what the bus cannot: the health of the process itself (its frame log above
all), as one JSON object replaced atomically once a second by a thread of its own. Meant for a
tmpfs (``/run``), which a full log disk does not fill.
"""
from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from firmware_py.scheduler import leave_stop_signals_to_main_thread, set_thread_scheduling

NOTIFY_SOCKET_ENV = "NOTIFY_SOCKET"
WATCHDOG_USEC_ENV = "WATCHDOG_USEC"
WATCHDOG_PID_ENV = "WATCHDOG_PID"


def socket_address(value: str) -> str:
    """``$NOTIFY_SOCKET`` as an AF_UNIX address: ``@name`` is the abstract name ``\\0name``."""
    return "\0" + value[1:] if value.startswith("@") else value


class SdNotifier:
    """Sends sd_notify datagrams; disabled (all calls return False) without ``$NOTIFY_SOCKET``.

    Failures to send are counted, never raised: a supervisor that went away must not take the
    controller down with it.
    """

    def __init__(self, address: str | None = None, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        raw = address if address is not None else env.get(NOTIFY_SOCKET_ENV, "")
        self.address = socket_address(raw) if raw else ""
        self.send_failures = 0
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *assignments: str, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines, e.g. ``notify("READY=1", STATUS="running")``."""
        if self._sock is None:
            return False
        lines = list(assignments) + [f"{key}={value}" for key, value in fields.items()]
        payload = "\n".join(lines).encode("utf-8")
        try:
            self._sock.sendto(payload, self.address)
        except OSError:
            self.send_failures += 1
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        extra = {"STATUS": status} if status else {}
        return self.notify("READY=1", **extra)

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        extra = {"STATUS": status} if status else {}
        return self.notify("STOPPING=1", **extra)

    def status(self, text: str) -> bool:
        # STATUS is one line: a newline would start a new (bogus) assignment
        return self.notify(STATUS=text.replace("\n", " "))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "SdNotifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def watchdog_timeout_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """systemd's watchdog timeout for this process (``WatchdogSec``), or None when not armed.

    ``WATCHDOG_PID`` names the process the watchdog is meant for; another PID (a child that
    inherited the environment) must not ping.
    """
    env = os.environ if env is None else env
    usec = env.get(WATCHDOG_USEC_ENV, "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    target = env.get(WATCHDOG_PID_ENV, "")
    if target and target.isdigit() and int(target) != (os.getpid() if pid is None else pid):
        return None
    return int(usec) / 1e6


class LoopWatchdog:
    """Pings ``WATCHDOG=1`` at ``ping_interval_s`` only while the control loop is healthy.

    Healthy means both: the last completed cycle ended at most ``stall_timeout_s`` ago, and
    fewer than ``overrun_limit`` consecutive cycles overran. The loop calls ``cycle_completed``
    after every cycle and ``poll`` whenever convenient (every cycle is fine: it is two clock
    reads and a comparison); ``poll`` can also run on a helper thread, because it judges the
    loop by its last completed cycle, not by the fact that it is being called.

    ``clock`` is injectable (seconds, monotonic) so tests can stall the loop deterministically.
    """

    def __init__(self, notifier: SdNotifier, period_s: float, *, ping_interval_s: float | None = None,
                 stall_timeout_s: float | None = None, overrun_limit: int = 10,
                 clock: Callable[[], float] = time.monotonic, env: Mapping[str, str] | None = None):
        timeout = watchdog_timeout_s(env)
        self.notifier = notifier
        # systemd's advice: ping at half the timeout. Without a timeout (not under a watchdog)
        # pinging is pointless, so it is disabled unless the caller asks for an interval.
        self.ping_interval_s = ping_interval_s if ping_interval_s is not None else (
            timeout / 2.0 if timeout is not None else None)
        # Ten missed cycles is far beyond jitter yet well inside any sensible WatchdogSec.
        self.stall_timeout_s = stall_timeout_s if stall_timeout_s is not None else 10.0 * period_s
        self.overrun_limit = overrun_limit
        self.clock = clock
        self.last_cycle_end: float | None = None
        self.consecutive_overruns = 0
        self.last_ping: float | None = None
        self.pings = 0
        self.withheld = 0  # polls at which a ping was due but the loop was unhealthy

    @property
    def enabled(self) -> bool:
        return self.notifier.enabled and self.ping_interval_s is not None

    def cycle_completed(self, overrun: bool = False, now: float | None = None) -> None:
        self.last_cycle_end = self.clock() if now is None else now
        self.consecutive_overruns = self.consecutive_overruns + 1 if overrun else 0

    def healthy(self, now: float | None = None) -> bool:
        if self.last_cycle_end is None:
            return False
        now = self.clock() if now is None else now
        return (now - self.last_cycle_end <= self.stall_timeout_s
                and self.consecutive_overruns < self.overrun_limit)

    def poll(self, now: float | None = None) -> bool:
        """Send ``WATCHDOG=1`` if one is due and the loop is healthy; True when sent."""
        if not self.enabled:
            return False
        now = self.clock() if now is None else now
        if self.last_ping is not None and now - self.last_ping < self.ping_interval_s:
            return False
        if not self.healthy(now):
            self.withheld += 1
            return False
        if self.notifier.watchdog():
            self.last_ping = now
            self.pings += 1
            return True
        return False


class StatusFile:
    """``snapshot()`` written as JSON to ``path`` every ``interval_s`` (and once at ``stop()``).

    The thread runs at normal scheduling (it inherits the loop's otherwise). ``snapshot`` runs
    in that thread and must only read: it gets the loop's counters as they are. A write that
    fails is counted (``write_failures``, ``last_error``), never raised.
    """

    def __init__(self, path: str | os.PathLike, snapshot: Callable[[], Mapping[str, Any]],
                 interval_s: float = 1.0):
        self.path = Path(path)
        self.snapshot = snapshot
        self.interval_s = interval_s
        self.writes = 0
        self.write_failures = 0
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="status-file", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        leave_stop_signals_to_main_thread()
        set_thread_scheduling(0)
        while not self._stop.wait(self.interval_s):
            self.write()

    def write(self) -> bool:
        try:
            text = json.dumps(dict(self.snapshot(), unix_time_s=round(time.time(), 3)),
                              sort_keys=True, default=str)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            partial = self.path.with_name(self.path.name + ".part")
            partial.write_text(text + "\n", "utf-8")
            os.replace(partial, self.path)
        except (OSError, RuntimeError, ValueError) as exc:
            # RuntimeError: a counter dict resized by the loop while it was read; next time.
            self.write_failures += 1
            self.last_error = str(exc)
            return False
        self.writes += 1
        return True

    def stop(self) -> None:
        """The final state (the run's last word), then the thread ends."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2 * self.interval_s + 1.0)
        self.write()


def read_status_file(path: str | os.PathLike) -> dict:
    """A StatusFile's last object; OSError / ValueError when absent or unreadable."""
    return json.loads(Path(path).read_text("utf-8"))

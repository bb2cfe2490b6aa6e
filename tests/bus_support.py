"""Helpers the bus tests share: a usable udp_multicast group, and a Runner driven against demo
sensor traffic on a virtual channel while a watcher thread acts on what it sends."""
from __future__ import annotations

import math
import os
import signal
import threading

import can

from firmware_py.runner import DemoScenario
from firmware_py.types import ControlMode


def multicast_usable(group: str) -> str | None:
    """None when a udp_multicast bus opens on ``group`` here, else the reason it does not."""
    try:
        bus = can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False)
    except Exception as exc:   # noqa: BLE001 - any failure means: no multicast here
        return f"udp_multicast not usable here: {exc}"
    bus.shutdown()
    return None


def private_multicast_group(second_octet: int) -> str:
    """A group of this process's own: two test sessions on one host must not hear each other."""
    return f"239.{second_octet}.{(os.getpid() >> 8) % 256}.{os.getpid() % 250 + 2}"


def run_with_demo_sensors(runner, config, channel: str, watch, watch_timeout_s: float = 20.0) -> None:
    """``runner.run()`` (asserted to return 0) with the demo scenario's sensor frames on
    ``channel`` and ``watch(observer_bus)`` in a thread; ``watch`` must end the run with
    ``runner.request_stop``. The runner's SIGINT/SIGTERM handlers are undone afterwards."""
    handlers = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    with can.Bus(interface="virtual", channel=channel) as sensor_bus, \
            can.Bus(interface="virtual", channel=channel) as observer:
        sensors = DemoScenario(sensor_bus, ControlMode.SKYHOOK_RA, period_s=config.runtime.period_s,
                               dropout_at_s=math.inf)
        watcher = threading.Thread(target=watch, args=(observer,), daemon=True)
        sensors.start()
        watcher.start()
        try:
            assert runner.run() == 0
        finally:
            sensors.stop_event.set()
            sensors.join(timeout=2)
            watcher.join(timeout=watch_timeout_s)
            for signum, handler in handlers.items():
                signal.signal(signum, handler)

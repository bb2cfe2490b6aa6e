"""The runner reopens a bus whose device vanished (``ip link del``, an adapter unplugged).

On the host (no AF_CAN) a virtual-bus node stands for a socketcan socket, behaving as Linux's
CAN_RAW does when its netdev is unregistered (net/can/raw.c, NETDEV_UNREGISTER): the socket's
pending error is ENODEV (one failing recv), it is unbound afterwards (silent for good, even
once an interface of that name is created again: it has a new ifindex) and a send finds no
device (ENXIO). Opening a bus while the device is absent fails as socketcan's bind does.
"""
from __future__ import annotations

import errno
import os
import signal
import threading
import time
import uuid

import can
import pytest

from firmware_py.bus import BusOpenError
from firmware_py.codec import SUSP_STATUS, FrameDecoder
from firmware_py.config import load_config
from firmware_py.runner import Runner, build_parser, device_gone
from firmware_py.types import ControllerState

from bus_support import run_with_demo_sensors


class Device:
    """An interface that can be deleted and created again; buses opened on it die with it."""

    def __init__(self, channel: str):
        self.channel = channel
        self.present = True
        self.buses: list[VanishingBus] = []
        self.open_failures = 0
        self.lock = threading.Lock()

    def open(self, spec) -> "VanishingBus":
        with self.lock:
            if not self.present:
                self.open_failures += 1
                raise BusOpenError(f"cannot open CAN bus {spec.describe()}: "
                                   f"[Errno {errno.ENODEV}] {os.strerror(errno.ENODEV)}")
            bus = VanishingBus(self.channel)
            self.buses.append(bus)
            return bus

    def delete(self) -> None:
        with self.lock:
            self.present = False
            for bus in self.buses:
                bus.vanish()

    def create(self) -> None:
        with self.lock:
            self.present = True


class VanishingBus(can.BusABC):
    def __init__(self, channel: str, **kwargs):
        self._node = can.interface.Bus(interface="virtual", channel=channel)
        self._gone = threading.Event()
        self._error_pending = False
        self.recv_errors = 0
        self.send_errors = 0
        super().__init__(channel=channel)
        self.channel_info = f"vanishing test bus on virtual {channel}"

    def vanish(self) -> None:
        self._error_pending = True
        self._gone.set()

    def _recv_internal(self, timeout):
        if self._gone.is_set():
            if self._error_pending:
                self._error_pending = False
                self.recv_errors += 1
                raise can.CanOperationError(f"Error receiving: {os.strerror(errno.ENODEV)}", errno.ENODEV)
            time.sleep(timeout or 0.0)
            return None, False
        return self._node.recv(timeout=timeout), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._gone.is_set():
            self.send_errors += 1
            raise can.CanOperationError(f"Failed to transmit: {os.strerror(errno.ENXIO)}", errno.ENXIO)
        self._node.send(msg, timeout)

    def shutdown(self) -> None:
        self._node.shutdown()
        super().shutdown()


@pytest.mark.parametrize("exc, gone", [
    (can.CanOperationError("Error receiving: No such device", errno.ENODEV), True),
    (can.CanOperationError("Failed to transmit: No such device or address", errno.ENXIO), True),
    (OSError(errno.EBADF, "Bad file descriptor"), True),
    (can.CanOperationError("Error receiving: Network is down", errno.ENETDOWN), False),
    (can.CanOperationError("Failed to transmit: buffer full"), False),
])
def test_device_gone_only_for_a_vanished_device(exc, gone):
    """A link that is merely down keeps its socket (it reads again once up): no reopen for it."""
    assert device_gone(exc) is gone


def test_controller_reopens_a_deleted_and_recreated_interface(tmp_path):
    config = load_config()
    debounce = config.supervision.recovery_debounce_s
    channel = f"vanish-{uuid.uuid4().hex}"
    device = Device(channel)
    log_path = tmp_path / "controller.log"
    args = build_parser().parse_args(["--interface", "virtual", "--channel", channel, "--mode", "sky-ra",
                                      "--duration", "20", "--log", str(log_path), "-q"])
    runner = Runner(args, config, bus_factory=device.open)
    decoder = FrameDecoder()
    seen: dict = {}

    def delete_once_active_then_recreate_then_stop_once_active_again(observer):
        phase = "before"
        give_up = time.monotonic() + 15.0
        while time.monotonic() < give_up:
            msg = observer.recv(timeout=0.1)
            if phase == "deleted":
                # Long enough for at least one failed reopen attempt while it is absent.
                if runner.bus_reopen_failures >= 1:
                    device.create()
                    phase = "recreated"
                continue
            if msg is None or msg.arbitration_id != SUSP_STATUS:
                continue
            state = decoder.decode(SUSP_STATUS, bytes(msg.data))["State"]
            if phase == "before" and state == ControllerState.ACTIVE:
                device.delete()
                phase = "deleted"
            elif phase == "recreated" and state == ControllerState.ACTIVE:
                seen["active_again"] = True
                seen["receive_queue_stopped"] = runner.receiver._stopping.is_set()
                break
        runner.request_stop(signal.SIGTERM, None)

    run_with_demo_sensors(runner, config, channel, delete_once_active_then_recreate_then_stop_once_active_again)
    assert seen.get("active_again"), runner.core.transitions
    # One bus opened at the start, one reopened; the attempts in between failed and were counted.
    assert len(device.buses) == 2 and runner.bus_reopens == 1
    assert runner.bus_reopen_failures == device.open_failures >= 1
    first, second = device.buses
    assert first.recv_errors == 1 and first.send_errors >= 2
    assert runner.bus is second and second.send_errors == 0
    # The receive queue (its back-off still on) and the frame log outlived the first bus's reader.
    assert seen["receive_queue_stopped"] is False
    statuses = [(m.timestamp, decoder.decode(SUSP_STATUS, bytes(m.data))) for m in can.LogReader(str(log_path))
                if m.arbitration_id == SUSP_STATUS and not m.is_rx]
    assert statuses[-2][1]["State"] == ControllerState.ACTIVE and statuses[-1][1]["State"] == ControllerState.SAFE
    # ACTIVE -> SAFE on the bus error; ACTIVE again no sooner than the debounce; SAFE at shutdown.
    lost, back, shutdown = runner.core.transitions[-3:]
    assert (lost.from_state, lost.to_state) == (ControllerState.ACTIVE, ControllerState.SAFE)
    assert "bus error" in lost.cause
    assert (back.from_state, back.to_state) == (ControllerState.SAFE, ControllerState.ACTIVE)
    assert back.t_s - lost.t_s >= debounce - 1e-6
    assert shutdown.cause == "shutdown (SIGTERM)"
    assert any("No such device" in reason for reason in runner.core.stats.bus_errors)

"""HIL over a real Linux SocketCAN stack (vcan0): plant and controller as separate processes.

The ``socketcan``-marked tests need a vcan0: inside the qemu VM of ``hil.vcan_vm``
(``SUSP_IN_VCAN_VM=1``) or on a host whose kernel has one (``native_vcan_available``); elsewhere
they skip. ``test_socketcan_suite_in_vm`` (host side, not marked) boots the VM once and runs
them there. The plant's numba kernels are cached in ``plant_sim/__pycache__``, which the guest
shares; the guest CPU under TCG is not the host's, so both sides compile for
``NUMBA_CPU_NAME=generic`` (the host first, so the guest only loads the cache).
"""
from __future__ import annotations

import errno
import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameDecoder
from firmware_py.config import load_config
from firmware_py.runner import DemoScenario, ReceiveQueue, Runner, build_parser
from firmware_py.types import ControllerState, ControlMode
from hil import vcan_vm

REPO_ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "vcan0"
GENERIC_CPU = {"NUMBA_CPU_NAME": "generic"}
VM_TIMEOUT_S = 480.0


def _vcan_here() -> bool:
    return os.environ.get(vcan_vm.IN_VM_ENV) == "1" or vcan_vm.native_vcan_available(CHANNEL)


needs_vcan = pytest.mark.skipif(not _vcan_here(), reason="no vcan0 here (runs inside the vcan VM)")


@pytest.mark.socketcan
@needs_vcan
def test_lockstep_processes_over_vcan0_lose_nothing_and_log_for_can_utils(tmp_path):
    from firmware_py.codec import DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ
    out = tmp_path / "run"
    duration = 2.0
    run = subprocess.run([sys.executable, "-m", "hil", "run", "--bus", "socketcan", "--channel", CHANNEL,
                          "--controller", "sky-ra", "--track", "iso-smooth", "--duration", repr(duration),
                          "--out", str(out)], capture_output=True, text=True, timeout=400)
    assert run.returncode == 0, run.stdout + run.stderr + (out / "processes.log").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    n = round(duration / 0.01)
    plant = metrics["processes"]["plant"]
    assert plant["cycles"] == n and plant["command_timeouts"] == 0, metrics["processes"]
    assert plant["damper_cmd_accepted"] == n and plant["damper_cmd_discarded"] == 0
    assert metrics["processes"]["lockstep_sets"] == {"complete": n, "incomplete": 0, "resyncs": 0}
    sensor_ids = {STRUT_POS, IMU_ACCEL, IMU_RATE, SUSP_MODE_REQ}
    on_bus = [bytes(m.data) for m in can.LogReader(str(out / "can.log")) if m.arbitration_id in sensor_ids]
    at_controller = [bytes(m.data) for m in can.LogReader(str(out / "controller.log"))
                     if m.arbitration_id in sensor_ids]
    assert len(on_bus) == plant["sensor_frames_sent"] == 3 * n + n // 10
    assert sorted(at_controller) == sorted(on_bus)
    commands = [m for m in can.LogReader(str(out / "can.log")) if m.arbitration_id == DAMPER_CMD]
    assert len(commands) == n + 1                  # one per cycle and the fail-safe at shutdown
    assert metrics["states"].get("ACTIVE", 0.0) > 0.99
    # can-utils reads the capture (candump -L format): log2asc converts every frame
    if shutil.which("log2asc"):
        asc = tmp_path / "can.asc"
        conv = subprocess.run(["log2asc", "-I", str(out / "can.log"), "-O", str(asc), CHANNEL],
                              capture_output=True, text=True, timeout=60)
        assert conv.returncode == 0, conv.stderr
        frame_lines = [line for line in asc.read_text().splitlines() if " Rx " in line or " Tx " in line]
        assert len(frame_lines) == metrics["frames"]["total"]


# ------------------------------------------------------------------------------------------------
# Link down on the host: a python-can bus whose recv and send fail like socketcan's after
# `ip link set CH down` (ENETDOWN), so the runner's recovery is tested where no vcan exists.
# ------------------------------------------------------------------------------------------------
class LinkDownBus(can.BusABC):
    """A virtual-bus node with a link that can be set down and up again.

    While ``link_up`` is clear, ``recv`` raises at once on every call (harsher than socketcan,
    which reports ENETDOWN once and then just stays silent), ``send`` raises, and frames other
    nodes send meanwhile are lost (discarded, as the kernel never queues them on a down link).
    """

    def __init__(self, channel: str, **kwargs):
        self._node = can.interface.Bus(interface="virtual", channel=channel)
        self.link_up = threading.Event()
        self.link_up.set()
        self.recv_errors = 0
        self.send_errors = 0
        super().__init__(channel=channel)
        self.channel_info = f"link-down test bus on virtual {channel}"

    def _network_down(self, action: str) -> can.CanOperationError:
        return can.CanOperationError(f"{action}: [Errno {errno.ENETDOWN}] {os.strerror(errno.ENETDOWN)}",
                                     errno.ENETDOWN)

    def _recv_internal(self, timeout):
        msg = self._node.recv(timeout=0) if not self.link_up.is_set() else self._node.recv(timeout=timeout)
        if not self.link_up.is_set():
            while msg is not None:
                msg = self._node.recv(timeout=0)
            self.recv_errors += 1
            raise self._network_down("Error receiving")
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self.link_up.is_set():
            self.send_errors += 1
            raise self._network_down("Failed to transmit")
        self._node.send(msg, timeout)

    def shutdown(self) -> None:
        self._node.shutdown()
        super().shutdown()


def _max_errors_with_backoff(receiver, window_s: float) -> int:
    """Most failing recv calls that fit in window_s when each is followed by its back-off."""
    errors, spent = 0, 0.0
    while spent <= window_s:
        errors += 1
        spent += receiver.backoff_s(errors)
    return errors


def test_receive_thread_survives_failing_recv_and_reads_again_after_link_up():
    channel = f"linkdown-{uuid.uuid4().hex}"
    with LinkDownBus(channel) as bus, can.Bus(interface="virtual", channel=channel) as peer:
        receiver = ReceiveQueue(lambda msg: msg.timestamp)
        notifier = can.Notifier(bus, [receiver], timeout=0.01)
        try:
            bus.link_up.clear()
            down_started = time.monotonic()
            while bus.recv_errors < 1:
                time.sleep(0.01)
            peer.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))  # lost
            while bus.recv_errors < 3:
                time.sleep(0.01)
            down_s = time.monotonic() - down_started
            bus.link_up.set()
            peer.send(can.Message(arbitration_id=0x101, data=b"\x02", is_extended_id=False))
            received, errors = [], 0
            give_up = time.monotonic() + 5.0
            while not received and time.monotonic() < give_up:
                try:
                    stamp, item = receiver.queue.get(timeout=0.1)
                except queue.Empty:
                    continue
                if stamp is None:
                    errors += 1
                    assert isinstance(item, can.CanOperationError) and item.error_code == errno.ENETDOWN
                else:
                    received.append(item)
        finally:
            receiver.stop()
            notifier.stop()
    assert [m.arbitration_id for m in received] == [0x101]   # the frame sent while down is lost
    assert errors == bus.recv_errors == receiver.errors >= 3   # every failure reached the loop
    assert receiver.recoveries == 1
    # The back-off bounds the failures (an unthrottled thread makes thousands in this window).
    assert bus.recv_errors <= _max_errors_with_backoff(receiver, down_s + receiver.backoff_max_s)


def test_controller_goes_safe_on_link_down_and_recovers_after_the_debounce(tmp_path):
    config = load_config()
    debounce = config.supervision.recovery_debounce_s
    channel = f"linkdown-run-{uuid.uuid4().hex}"
    log_path = tmp_path / "controller.log"
    controller_buses: list[LinkDownBus] = []

    def open_controller_bus(spec):
        controller_buses.append(LinkDownBus(spec.channel))
        return controller_buses[-1]

    args = build_parser().parse_args(["--interface", "virtual", "--channel", channel, "--mode", "sky-ra",
                                      "--duration", "10", "--log", str(log_path), "-q"])
    runner = Runner(args, config, bus_factory=open_controller_bus)
    decoder = FrameDecoder()
    outage: dict = {}
    handlers = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    with can.Bus(interface="virtual", channel=channel) as sensor_bus, \
            can.Bus(interface="virtual", channel=channel) as observer:
        sensors = DemoScenario(sensor_bus, ControlMode.SKYHOOK_RA, period_s=config.runtime.period_s,
                               dropout_at_s=math.inf)

        def take_link_down_once_active_then_stop_once_active_again():
            phase = "before"
            give_up = time.monotonic() + 8.0
            while time.monotonic() < give_up:
                msg = observer.recv(timeout=0.1)
                if msg is None or msg.arbitration_id != SUSP_STATUS:
                    continue
                state = decoder.decode(SUSP_STATUS, bytes(msg.data))["State"]
                if phase == "before" and state == ControllerState.ACTIVE:
                    bus = controller_buses[0]
                    bus.link_up.clear()
                    time.sleep(0.3)
                    bus.link_up.set()
                    phase = "after"
                elif phase == "after" and state == ControllerState.ACTIVE:
                    outage["recovered"] = True
                    break
            runner.request_stop(signal.SIGTERM, None)

        watcher = threading.Thread(target=take_link_down_once_active_then_stop_once_active_again, daemon=True)
        sensors.start()
        watcher.start()
        try:
            assert runner.run() == 0
        finally:
            sensors.stop_event.set()
            sensors.join(timeout=2)
            watcher.join(timeout=10)
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
    assert outage.get("recovered"), runner.core.transitions
    bus = controller_buses[0]
    assert bus.recv_errors >= 1 and runner.receiver.errors == bus.recv_errors
    assert runner.receiver.recoveries >= 1
    # Every cycle's two frames (the fail-safe at shutdown is a cycle too) went out and are
    # logged, or failed and are not.
    sent = [m for m in can.LogReader(str(log_path)) if m.arbitration_id in (DAMPER_CMD, SUSP_STATUS)]
    assert runner.send_failures == bus.send_errors >= 2
    assert len(sent) + runner.send_failures == 2 * runner.core.stats.cycles
    assert any(reason.startswith("receive failed") for reason in runner.core.stats.bus_errors)
    statuses = [decoder.decode(SUSP_STATUS, bytes(m.data)) for m in sent if m.arbitration_id == SUSP_STATUS]
    assert any(s["FaultBusError"] and s["State"] == ControllerState.SAFE for s in statuses)
    assert statuses[-1]["State"] == ControllerState.SAFE      # the fail-safe at shutdown
    assert statuses[-2]["State"] == ControllerState.ACTIVE and not statuses[-2]["FaultBusError"]
    # ACTIVE -> SAFE on the outage, back to ACTIVE no sooner than the debounce, SAFE at shutdown
    outage_start, back, shutdown = runner.core.transitions[-3:]
    assert (outage_start.from_state, outage_start.to_state) == (ControllerState.ACTIVE, ControllerState.SAFE)
    assert "bus error: " in outage_start.cause
    assert (back.from_state, back.to_state) == (ControllerState.SAFE, ControllerState.ACTIVE)
    assert back.t_s - outage_start.t_s >= debounce - 1e-6
    assert shutdown.cause == "shutdown (SIGTERM)"


def _precompile_plant_for_generic_cpu() -> None:
    """One short plant run on the host with the guest's numba target, so the guest loads the
    kernels from the shared cache instead of compiling them under emulation."""
    probe = ("from firmware_py.config import load_config; from plant_sim.tracks import make_track; "
             "from plant_sim.vehicle import VehiclePlant; c = load_config(); "
             "p = VehiclePlant(c, make_track('iso-smooth', 1, 10.0), 10.0, 1); p.sensor_frames(0.0); p.advance(0.05)")
    subprocess.run([sys.executable, "-c", probe], cwd=REPO_ROOT, env=dict(os.environ, **GENERIC_CPU),
                   check=True, timeout=600)


# Opt-in until its guest run fits the CI budget: the first measured run (with a second VM
# competing for the host's two CPUs) did not finish within VM_TIMEOUT_S.
OPT_IN_ENV = "SUSP_HIL_VM"


def test_socketcan_suite_in_vm():
    if os.environ.get(OPT_IN_ENV) != "1":
        pytest.skip(f"set {OPT_IN_ENV}=1 to boot the vcan VM for the HIL process tests")
    available, reason = vcan_vm.vm_available()
    if not available:
        pytest.skip(reason)
    _precompile_plant_for_generic_cpu()
    scratch = Path(tempfile.mkdtemp(prefix=".vcan-hil-", dir=REPO_ROOT))
    try:
        # No coverage or other host pytest options inside: they would slow the guest down and
        # apply thresholds meant for the whole suite to this subset.
        env = dict(GENERIC_CPU, PYTEST_ADDOPTS="", TMPDIR=str(scratch))
        result = vcan_vm.run_in_vm([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "socketcan",
                                    "tests/test_socketcan_hil.py"], timeout_s=VM_TIMEOUT_S, workdir=REPO_ROOT,
                                   memory_mib=1024, env=env)
        report = f"status={result.status} rc={result.returncode} {result.detail}\n{result.output}"
        assert result.status == "ok" and result.returncode == 0, report
        assert " passed" in result.output and "skipped" not in result.output, report
        print(f"vcan VM HIL: boot {result.boot_s:.1f} s, total {result.total_s:.1f} s")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

"""HIL over a real Linux SocketCAN stack (vcan0), and the runner's recovery from a link that
goes down.

The ``socketcan``-marked tests need a vcan0: inside the qemu VM of ``hil.vcan_vm``
(``SUSP_IN_VCAN_VM=1``) or on a host whose kernel has one (``native_vcan_available``; the
link-down test also needs root); elsewhere they skip. They check: plant and controller as
separate processes in lockstep lose no frame and leave a capture can-utils and python-can read;
``ip link set vcan0 down`` mid-run is FaultBusError/SAFE once the link is back and ACTIVE again
after the recovery debounce; missed real-time deadlines are counted in SUSP_STATUS.

``test_socketcan_suite_in_vm`` (host side, not marked) boots the VM once and runs them there in
one pytest process (about 170 s on an idle 2-core host under TCG; ``SUSP_HIL_VM=0`` skips it).
The plant's numba kernels are cached in ``plant_sim/__pycache__``, which the guest shares; the
guest CPU under TCG is not the host's, so both sides compile for ``NUMBA_CPU_NAME=generic`` (the
host first, so the guest only loads the cache: the HIL test checks numba's cache log).

The host-side tests at the end run the runner on ``LinkDownBus``, a python-can bus whose recv
and send fail with ENETDOWN while its link is down.
"""
from __future__ import annotations

import errno
import json
import math
import os
import queue
import shutil
import signal
import socket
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
from firmware_py.control.estimator import HEAVE_WARM_UP_S
from firmware_py.runner import DemoScenario, ReceiveQueue, Runner, build_parser
from firmware_py.types import ControllerState, ControlMode
from hil import vcan_vm

from bus_support import run_with_demo_sensors

REPO_ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "vcan0"
GENERIC_CPU = {"NUMBA_CPU_NAME": "generic"}
VM_TIMEOUT_S = 900.0


def _vcan_here() -> bool:
    return os.environ.get(vcan_vm.IN_VM_ENV) == "1" or vcan_vm.native_vcan_available(CHANNEL)


needs_vcan = pytest.mark.skipif(not _vcan_here(), reason="no vcan0 here (runs inside the vcan VM)")


# ------------------------------------------------------------------------------------------------
# Inside the VM (or on a host with vcan0). Python under TCG is slow (an interpreter start with the
# controller's imports takes tens of seconds), so the controller processes of the link-down and
# overrun tests are forked from this already-initialised pytest process and run the same
# ``firmware_py.runner.main`` as ``python -m firmware_py run``; only the HIL run starts fresh
# interpreters (hil.processes spawns the controller and the plant).
# ------------------------------------------------------------------------------------------------
class _ReadySocket:
    """A private sd_notify socket: the controller's ``READY=1`` (its bus, log and loop are up)."""

    def __init__(self):
        self.name = f"@susp-vcan-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.sock.settimeout(0.5)

    def wait(self, pid: int, timeout_s: float) -> None:
        give_up = time.monotonic() + timeout_s
        while time.monotonic() < give_up:
            done, status = os.waitpid(pid, os.WNOHANG)
            assert done == 0, f"controller exited early (wait status {status})"
            try:
                if b"READY=1" in self.sock.recv(4096).split(b"\n"):
                    return
            except socket.timeout:
                continue
        raise AssertionError(f"controller not ready after {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


def _fork_controller(argv: list[str], output: Path, notify_name: str) -> int:
    """Pid of a child running ``python -m firmware_py run ARGV`` (stdout+stderr to ``output``)."""
    pid = os.fork()
    if pid:
        return pid
    code = 70
    try:
        with open(output, "w") as out:
            os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
            os.dup2(out.fileno(), 1)
            os.dup2(out.fileno(), 2)
            sys.stdout = open(1, "w", buffering=1, closefd=False)
            sys.stderr = open(2, "w", buffering=1, closefd=False)
            os.environ["NOTIFY_SOCKET"] = notify_name
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            from firmware_py.runner import main  # noqa: PLC0415
            code = main(argv)
    except BaseException:  # noqa: BLE001 - the child must never return into pytest
        import traceback  # noqa: PLC0415
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def _stop(pid: int, timeout_s: float = 60.0) -> int:
    """SIGTERM (the controller sends its fail-safe frame and exits); returns the exit status."""
    os.kill(pid, signal.SIGTERM)
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        time.sleep(0.05)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    raise AssertionError("controller did not exit after SIGTERM")


def _reap(pid: int) -> None:
    """SIGKILL and wait for a forked controller that may already be gone (a test's finally)."""
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


def _wait_exit(pid: int, timeout_s: float) -> int:
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        time.sleep(0.05)
    return _stop(pid)


class _IpLink:
    """``ip link set vcan0 up|down`` through one ``ip -batch -`` started beforehand: under TCG a
    fresh ``ip`` takes a tenth of a second or more to start, longer than some windows here."""

    IFF_UP = 0x1

    def __init__(self):
        self.process = subprocess.Popen(["ip", "-force", "-batch", "-"], stdin=subprocess.PIPE, text=True)

    @staticmethod
    def is_up() -> bool:
        return bool(int(Path(f"/sys/class/net/{CHANNEL}/flags").read_text(), 16) & _IpLink.IFF_UP)

    def set(self, state: str, timeout_s: float = 30.0) -> float:
        """Returns the wall seconds until the kernel shows the new state."""
        started = time.monotonic()
        self.process.stdin.write(f"link set {CHANNEL} {state}\n")
        self.process.stdin.flush()
        while self.is_up() != (state == "up"):
            assert time.monotonic() - started < timeout_s, f"{CHANNEL} not {state} after {timeout_s} s"
            time.sleep(0.001)
        return time.monotonic() - started

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=30)
        if not self.is_up():
            subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True, timeout=30)


def _open_test_bus() -> can.BusABC:
    from firmware_py.bus import set_receive_buffer  # noqa: PLC0415
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    set_receive_buffer(bus, load_config().bus.receive_buffer_bytes)
    return bus


class _LockstepSensors:
    """The test process as a lockstep plant: per cycle k one sensor set (firmware_py.lockstep's
    order, the demo scenario's plausible values), then the controller's DAMPER_CMD."""

    def __init__(self, bus: can.BusABC, mode: ControlMode, period_s: float):
        from firmware_py.codec import FrameEncoder  # noqa: PLC0415
        self.bus = bus
        self.values = DemoScenario(bus, mode, period_s=period_s, dropout_at_s=math.inf)
        self.encoder = FrameEncoder()
        self.decoder = FrameDecoder()
        # (cycle, SUSP_STATUS): the controller sends a cycle's status right after its command
        self.statuses: list[tuple[int, dict]] = []
        self.last_command_k = -1
        self.commands = 0
        self.recv_errors = 0        # the kernel reports a link that went down once per socket
        self.k = 0

    def set_frames(self, k: int) -> list[can.Message]:
        out = []
        for name, signals in self.values.frames_at(k):
            frame_id, data = self.encoder.encode(name, signals)
            out.append(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        return out

    def collect(self, until_command: bool, timeout_s: float) -> bool:
        give_up = time.monotonic() + timeout_s
        while time.monotonic() < give_up:
            try:
                msg = self.bus.recv(timeout=0.05 if not until_command else 0.5)
            except can.CanError:
                self.recv_errors += 1
                continue
            if msg is None:
                if not until_command:
                    return False
                continue
            if msg.arbitration_id == SUSP_STATUS:
                self.statuses.append((self.last_command_k, self.decoder.decode(SUSP_STATUS, bytes(msg.data))))
            elif msg.arbitration_id == DAMPER_CMD:
                self.commands += 1
                self.last_command_k = self.k
                if until_command:
                    return True
        return False

    def run_sets(self, count: int) -> None:
        for _ in range(count):
            for msg in self.set_frames(self.k):
                self.bus.send(msg, timeout=1.0)
            assert self.collect(until_command=True, timeout_s=30.0), f"no DAMPER_CMD for set {self.k}"
            self.k += 1


def _summary_value(text: str, pattern: str) -> int:
    import re  # noqa: PLC0415
    match = re.search(pattern, text)
    assert match, f"{pattern!r} not in the controller's output:\n{text}"
    return int(match.group(1))


def _sets_to_active(period: float) -> int:
    """Sensor sets a fresh controller needs to be ACTIVE: its estimates' warm-up (INIT lasts until
    the law is ready), with a margin of 20 sets."""
    return round(HEAVE_WARM_UP_S / period) + 20


@pytest.mark.socketcan
@needs_vcan
@pytest.mark.skipif(os.geteuid() != 0, reason="setting vcan0 down and up needs root")
def test_link_down_mid_run_reports_fault_bus_error_and_recovers_after_the_debounce(tmp_path):
    config = load_config()
    period, debounce = config.runtime.period_s, config.supervision.recovery_debounce_s
    ready = _ReadySocket()
    ctrl_log, ctrl_out = tmp_path / "controller.log", tmp_path / "controller.out"
    pid = _fork_controller(["--interface", "socketcan", "--channel", CHANNEL, "--mode", "sky-ra",
                            "--trigger", "lockstep", "--log", str(ctrl_log)], ctrl_out, ready.name)
    link_down_s = None
    ip_link = _IpLink()
    try:
        ready.wait(pid, timeout_s=120.0)
        with _open_test_bus() as bus:
            plant = _LockstepSensors(bus, ControlMode.SKYHOOK_RA, period)
            before = _sets_to_active(period)
            plant.run_sets(before)
            assert plant.statuses[-1][1]["State"] == ControllerState.ACTIVE, plant.statuses[-1]
            # Set `before` stays partial: the controller closes it on silence (lockstep rule 3,
            # 0.5 s) while the link is down, so that cycle's frames cannot be sent.
            partial = plant.set_frames(before)
            for msg in partial[:2]:
                bus.send(msg, timeout=1.0)
            time.sleep(0.1)      # in the controller's socket queue (kept there when the link goes down)
            link_down_s = ip_link.set("down")
            with pytest.raises(can.CanError, match="Network is down"):
                bus.send(partial[2], timeout=1.0)
            time.sleep(1.0)
            ip_link.set("up")
            plant.k = before + 1
            after = round(debounce / period) + 30
            plant.run_sets(after)
            code = _stop(pid)
            plant.collect(until_command=False, timeout_s=2.0)     # the fail-safe command
    finally:
        ready.close()
        ip_link.close()
        _reap(pid)
    output = ctrl_out.read_text()
    assert code == 0, output
    assert "Network is down" in output and "receiving again" in output, output
    assert _summary_value(output, r"receive errors: (\d+)") >= 1
    failures = _summary_value(output, r"send failures (\d+)")
    assert failures >= 2, f"the cycle run while the link was down was sent (down after {link_down_s:.3f} s)"
    # The controller's own log holds what it received and what it actually sent: the frames the
    # test could not send and the cycle's frames the controller could not send are not in it.
    logged = list(can.LogReader(str(ctrl_log)))
    commands_logged = sum(1 for m in logged if m.arbitration_id == DAMPER_CMD)
    assert commands_logged == plant.commands == before + after + 1
    strut_frames = sum(1 for m in logged if m.arbitration_id == 0x110)
    assert strut_frames == before + 1 + after
    # After the link is back: FaultBusError and SAFE first, ACTIVE again only after the debounce.
    after_outage = [(k, s) for k, s in plant.statuses if k > before]
    first_k, first = after_outage[0]
    assert first["FaultBusError"] == 1 and first["State"] == ControllerState.SAFE, first
    active_k = next(k for k, s in after_outage if s["State"] == ControllerState.ACTIVE)
    assert (active_k - before) * period >= debounce - 1e-9
    assert all(not s["FaultBusError"] for k, s in after_outage if k >= active_k)
    print(f"link down: vcan0 down {link_down_s * 1e3:.1f} ms after the command, {failures} frames not sent, "
          f"ACTIVE again {active_k - before} cycles after the outage began, "
          f"{plant.recv_errors} receive error(s) at the test's own socket")


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", *args], check=True, timeout=60)


@pytest.mark.socketcan
@needs_vcan
@pytest.mark.skipif(os.geteuid() != 0, reason="deleting and creating vcan0 needs root")
def test_interface_deleted_and_recreated_mid_run_is_reopened(tmp_path):
    """``ip link del vcan0`` unbinds every CAN_RAW socket on it (ENODEV, then silence; sends
    ENXIO), and a new vcan0 has a new ifindex: only a new socket hears it. The controller must
    go SAFE, reopen the bus once the interface is back and be ACTIVE again after the debounce."""
    config = load_config()
    period, debounce = config.runtime.period_s, config.supervision.recovery_debounce_s
    ready = _ReadySocket()
    ctrl_log, ctrl_out = tmp_path / "controller.log", tmp_path / "controller.out"
    pid = _fork_controller(["--interface", "socketcan", "--channel", CHANNEL, "--mode", "sky-ra",
                            "--trigger", "lockstep", "--log", str(ctrl_log)], ctrl_out, ready.name)
    try:
        ready.wait(pid, timeout_s=120.0)
        with _open_test_bus() as bus:
            plant = _LockstepSensors(bus, ControlMode.SKYHOOK_RA, period)
            before = _sets_to_active(period)
            plant.run_sets(before)
            assert plant.statuses[-1][1]["State"] == ControllerState.ACTIVE, plant.statuses[-1]
        _ip("del", CHANNEL)
        time.sleep(2.5)          # > 2 reopen attempts while it is absent
        _ip("add", CHANNEL, "type", "vcan")
        _ip("set", CHANNEL, "up")
        with _open_test_bus() as bus:
            plant2 = _LockstepSensors(bus, ControlMode.SKYHOOK_RA, period)
            plant2.k = before + 1
            # The controller's reader is on the old socket until its next reopen attempt: sets
            # sent before that are not heard (the controller closes none of them). Send until
            # commands come back, then through the debounce.
            give_up = time.monotonic() + 120.0
            while not plant2.commands:
                assert time.monotonic() < give_up, "no DAMPER_CMD after vcan0 was re-created"
                for msg in plant2.set_frames(plant2.k):
                    bus.send(msg, timeout=1.0)
                plant2.collect(until_command=True, timeout_s=1.0)
                plant2.k += 1
            plant2.run_sets(round(debounce / period) + 30)
            code = _stop(pid)
    finally:
        ready.close()
        if not Path(f"/sys/class/net/{CHANNEL}").exists():
            _ip("add", CHANNEL, "type", "vcan")
            _ip("set", CHANNEL, "up")
        _reap(pid)
    output = ctrl_out.read_text()
    assert code == 0, output
    assert "No such device" in output, output
    assert _summary_value(output, r"bus reopened: (\d+) time") == 1, output
    assert _summary_value(output, r"\((\d+) failed attempt") >= 1, output
    states = [s["State"] for _, s in plant2.statuses]
    first_active = states.index(ControllerState.ACTIVE)
    assert set(states[:first_active]) == {ControllerState.SAFE}, states
    assert plant2.statuses[0][1]["FaultBusError"] == 1
    assert set(states[first_active:]) == {ControllerState.ACTIVE}
    # The debounce runs from the bus error, reported on the controller's set clock one or two
    # cycles before the first status heard here.
    assert (first_active + 2) * period >= debounce - 1e-9
    print(f"interface re-created: ACTIVE again {first_active} cycles after commands came back")


@pytest.mark.socketcan
@needs_vcan
def test_overruns_are_detected_and_reported_in_susp_status(tmp_path):
    """Under TCG the guest cannot hold 100 Hz; a real-time claim would be false. What must hold:
    missed deadlines are counted and reported. A 0.3 s stall (SIGSTOP) forces at least 29."""
    config = load_config()
    period = config.runtime.period_s
    stall_s = 0.3
    ready = _ReadySocket()
    ctrl_log, ctrl_out = tmp_path / "clock.log", tmp_path / "clock.out"
    pid = _fork_controller(["--interface", "socketcan", "--channel", CHANNEL, "--mode", "sky-ra",
                            "--trigger", "clock", "--scenario", "demo", "--duration", "2.0",
                            "--log", str(ctrl_log)], ctrl_out, ready.name)
    try:
        ready.wait(pid, timeout_s=120.0)
        time.sleep(0.8)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(stall_s)
        os.kill(pid, signal.SIGCONT)
        code = _wait_exit(pid, timeout_s=60.0)
    finally:
        ready.close()
        _reap(pid)
    output = ctrl_out.read_text()
    assert code == 0, output
    decoder = FrameDecoder()
    statuses = [decoder.decode(SUSP_STATUS, bytes(m.data)) for m in can.LogReader(str(ctrl_log))
                if m.arbitration_id == SUSP_STATUS]
    counts = [s["OverrunCount"] for s in statuses]
    assert counts == sorted(counts)                           # saturating counter, never back
    overruns = _summary_value(output, r"overruns (\d+)")
    assert counts[-1] == min(overruns, 0xFFFF)
    assert counts[-1] >= math.floor(stall_s / period) - 1, output
    assert any(s["FaultOverrun"] for s in statuses)
    print(f"clock trigger in this machine: {overruns} deadlines missed in 2 s "
          f"(at least {math.floor(stall_s / period) - 1} from the {stall_s} s stall)")


@pytest.mark.socketcan
@needs_vcan
def test_lockstep_processes_over_vcan0_lose_nothing_and_log_for_can_utils(tmp_path, monkeypatch):
    from firmware_py.codec import IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ  # noqa: PLC0415
    from hil.harness import run_closed_loop  # noqa: PLC0415
    out = tmp_path / "run"
    duration = 1.0
    # The plant (a fresh interpreter) reports numba cache hits and misses on its stdout.
    monkeypatch.setenv("NUMBA_DEBUG_CACHE", "1")
    # already driving at t = 0 (no run-up from rest: the run stays 1 s under emulation)
    metrics = run_closed_loop(load_config(), "sky-ra", "iso-smooth", None, duration, 1, bus="socketcan",
                              channel=CHANNEL, out_dir=out, write_report=False, start_at_rest=False)
    processes_log = (out / "processes.log").read_text()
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
    # The plant's numba kernels came from the cache the host compiled for the generic CPU.
    if os.environ.get(vcan_vm.IN_VM_ENV) == "1":
        assert "data loaded from" in processes_log and "data saved to" not in processes_log, processes_log
    wall = json.loads((out / "timing_wallclock.json").read_text())
    print(f"HIL over vcan0: controller ready {wall.get('controller_ready_s')} s, "
          f"plant warm-up {wall.get('plant_warm_up_s')} s")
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


def test_demo_scenario_keeps_its_schedule_through_a_link_down():
    channel = f"linkdown-demo-{uuid.uuid4().hex}"
    with LinkDownBus(channel) as bus, can.Bus(interface="virtual", channel=channel) as controller_side:
        scenario = DemoScenario(bus, ControlMode.SKYHOOK_RA, dropout_at_s=math.inf)
        bus.link_up.clear()
        scenario.start()
        try:
            while bus.send_errors < 6:
                time.sleep(0.01)
            assert scenario.is_alive() and scenario.sent == 0
            bus.link_up.set()
            arrived = controller_side.recv(timeout=5.0)
        finally:
            scenario.stop_event.set()
            scenario.join(timeout=2)
    assert arrived is not None and scenario.sent > 0
    assert scenario.send_failures == bus.send_errors >= 6
    assert isinstance(scenario.error, can.CanOperationError)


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

    def take_link_down_once_active_then_stop_once_active_again(observer):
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

    run_with_demo_sensors(runner, config, channel, take_link_down_once_active_then_stop_once_active_again,
                          watch_timeout_s=10.0)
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
    """The plant's own warm-up (every kernel its run uses) on the host with the guest's numba
    target, so the guest loads the kernels from the shared cache instead of compiling them under
    emulation (the HIL test checks the cache hits)."""
    probe = ("from plant_sim.tracks import make_track; from plant_sim.vehicle import VehiclePlant; "
             "from plant_sim.__main__ import _warm_up; t = make_track('iso-smooth', 1, None); "
             "_warm_up(VehiclePlant('nominal', t, t.speed_kmh, 1, damper='semi-active', start_at_rest=False))")
    subprocess.run([sys.executable, "-c", probe], cwd=REPO_ROOT, env=dict(os.environ, **GENERIC_CPU),
                   check=True, timeout=600)


# The guest runs one pytest process; inside it only the HIL run starts fresh interpreters.
# Plugins are not auto-loaded there (hypothesis, pytest-cov: seconds of import each under TCG,
# and not used by these tests), and coverage's subprocess hook is switched off (the host's
# PYTEST_ADDOPTS/COVERAGE_* would otherwise measure the guest processes and write data files
# into the shared tree).
GUEST_ENV = dict(GENERIC_CPU, PYTEST_ADDOPTS="", PYTEST_DISABLE_PLUGIN_AUTOLOAD="1",
                 COVERAGE_PROCESS_START="", COVERAGE_PROCESS_CONFIG="")
SKIP_ENV = "SUSP_HIL_VM"


def test_socketcan_suite_in_vm():
    if os.environ.get(SKIP_ENV) == "0":
        pytest.skip(f"{SKIP_ENV}=0: the vcan VM HIL run is switched off")
    available, reason = vcan_vm.vm_available()
    if not available:
        pytest.skip(reason)
    _precompile_plant_for_generic_cpu()
    scratch = Path(tempfile.mkdtemp(prefix=".vcan-hil-", dir=REPO_ROOT))
    try:
        env = dict(GUEST_ENV, TMPDIR=str(scratch))
        result = vcan_vm.run_in_vm([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                                    "--durations=0", "-m", "socketcan", "tests/test_socketcan_hil.py"],
                                   timeout_s=VM_TIMEOUT_S, workdir=REPO_ROOT, memory_mib=1024, env=env)
        report = f"status={result.status} rc={result.returncode} {result.detail}\n{result.output}"
        assert result.status == "ok" and result.returncode == 0, report
        assert "4 passed" in result.output and "skipped" not in result.output, report
        print(result.output)
        print(f"vcan VM HIL: boot {result.boot_s:.1f} s, total {result.total_s:.1f} s")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

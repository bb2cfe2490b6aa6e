"""The controller's life at its edges: stopping on a signal or ``--duration`` whatever the bus
does, and every way out of the loop leaving the dampers at their fail-safe setting.

The stop tests run a real ``python -m firmware_py run`` on udp_multicast, let the bus go silent
and send a real SIGTERM/SIGINT; a python-can bus in this process hears what the controller sends.
"""
from __future__ import annotations

import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid

import can
import pytest

from firmware_py import runner
from firmware_py.bus import set_receive_buffer
from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameDecoder, FrameEncoder
from firmware_py.config import load_config
from firmware_py.types import ControllerState, ControlMode

from bus_support import multicast_usable, private_multicast_group

CONFIG = load_config()
FAIL_SAFE_A = CONFIG.damper.fail_safe_current_A
# Generous functional bounds (a loaded CI machine, python start-up): the point is "ends", not
# "ends fast"; the measured stop times are reported by the stop measurement, not asserted here.
EXIT_WITHIN_S = 10.0
READY_WITHIN_S = 120.0


# ------------------------------------------------------------------------------------------------
# the race itself, deterministically
# ------------------------------------------------------------------------------------------------
def _wait_with_slow_signal(handler, wait_s: float, rescue_s: float):
    """``SimpleQueue.get(timeout=wait_s)`` in the main thread, interrupted by SIGUSR1 whose
    handler (``handler(q)``) is slower than the wait. A put after ``rescue_s`` ends a wait that
    restarted forever. Returns (item, seconds waited)."""
    q = queue.SimpleQueue()

    def slow(signum, frame):
        time.sleep(3 * wait_s)       # returns well after the wait's deadline
        handler(q, signum, frame)

    previous = signal.signal(signal.SIGUSR1, slow)
    main = threading.main_thread().ident
    kick = threading.Timer(wait_s / 5, signal.pthread_kill, (main, signal.SIGUSR1))
    rescue = threading.Timer(rescue_s, q.put, ((None, "rescue"),))
    kick.start()
    rescue.start()
    started = time.monotonic()
    try:
        try:
            item = q.get(timeout=wait_s)
        except queue.Empty:
            item = None
        return item, time.monotonic() - started
    finally:
        rescue.cancel()
        kick.join()
        signal.signal(signal.SIGUSR1, previous)


def test_a_stop_request_ends_the_wait_that_a_slow_signal_handler_restarts_forever():
    wait_s, rescue_s = 0.05, 2.0
    # The premise: with a handler that only sets a flag, the wait outlives its timeout until
    # something else is put (here: the rescue). Without it this test would prove nothing.
    flag = []
    item, waited = _wait_with_slow_signal(lambda q, s, f: flag.append(s), wait_s, rescue_s)
    if item is None or item[1] != "rescue":
        pytest.skip("this interpreter's SimpleQueue.get does not restart its wait forever")
    assert flag and waited >= rescue_s - 0.05

    stop = runner.StopRequest()

    def request(q, signum, frame):
        stop.wake(q)
        stop.on_signal(signum, frame)

    item, waited = _wait_with_slow_signal(request, wait_s, rescue_s)
    assert item == (None, runner.STOP)
    assert waited < rescue_s / 2
    assert stop.requested and stop.reason == "SIGUSR1"


def test_a_stop_request_before_the_queue_exists_still_wakes_it():
    stop = runner.StopRequest()
    stop.request("early")
    stop.request("later")            # the first reason is kept
    q = queue.SimpleQueue()
    stop.wake(q)
    assert q.get_nowait() == (None, runner.STOP) and stop.reason == "early"


# ------------------------------------------------------------------------------------------------
# the Runner in this process: a silent bus, a signal whose handler is slower than the wait
# ------------------------------------------------------------------------------------------------
@pytest.fixture
def restore_signals():
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in handlers.items():
        signal.signal(s, h)


def _decoded(messages):
    decoder = FrameDecoder()
    return [(m.arbitration_id, decoder.decode(m.arbitration_id, bytes(m.data))) for m in messages]


def _is_fail_safe(frames) -> bool:
    """The last DAMPER_CMD commands the fail-safe current and the last SUSP_STATUS says SAFE."""
    cmds = [v for i, v in frames if i == DAMPER_CMD]
    status = [v for i, v in frames if i == SUSP_STATUS]
    return bool(cmds and status) and all(
        cmds[-1][f"Current_{w}"] == pytest.approx(FAIL_SAFE_A, abs=1e-3) for w in ("FL", "FR", "RL", "RR")
    ) and ControllerState(int(status[-1]["State"])) == ControllerState.SAFE


@pytest.mark.parametrize("trigger", ["clock", "frame", "lockstep"])
def test_a_signal_with_a_slow_handler_ends_every_loop_on_a_silent_bus(trigger, monkeypatch,
                                                                       restore_signals):
    channel = f"life-{uuid.uuid4().hex[:8]}"
    slow_s = 3 * CONFIG.runtime.period_s
    plain = runner.StopRequest.on_signal

    def slow_on_signal(self, signum, frame):
        time.sleep(slow_s)           # longer than any wait of the loops
        plain(self, signum, frame)

    monkeypatch.setattr(runner.StopRequest, "on_signal", slow_on_signal)
    args = runner.build_parser().parse_args(["--interface", "virtual", "--channel", channel,
                                             "--trigger", trigger, "-q"])
    r = runner.Runner(args, CONFIG)
    main = threading.main_thread().ident
    rescued = []

    def signal_then_rescue():
        time.sleep(0.5)
        signal.pthread_kill(main, signal.SIGTERM)
        time.sleep(EXIT_WITHIN_S)
        if r.receiver is not None:   # a hung wait: wake it so the test fails instead of hanging
            rescued.append(True)
            r.receiver.queue.put((None, can.CanError("rescue")))

    with can.Bus(interface="virtual", channel=channel) as observer:
        helper = threading.Thread(target=signal_then_rescue, daemon=True)
        helper.start()
        assert r.run() == 0
        heard = []
        while (msg := observer.recv(timeout=0.05)) is not None:
            heard.append(msg)
    assert not rescued
    assert r.stop_reason == "SIGTERM"
    assert _is_fail_safe(_decoded(heard))


# ------------------------------------------------------------------------------------------------
# a real process, real signals, a bus that has gone silent
# ------------------------------------------------------------------------------------------------
class ReadySocket:
    """A private sd_notify socket: the controller's READY=1 lands here."""

    def __init__(self):
        self.name = f"@susp-life-{os.getpid()}-{secrets.token_hex(4)}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.sock.bind("\0" + self.name[1:])

    def wait_ready(self, process: subprocess.Popen, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if process.poll() is not None:
                raise AssertionError(f"controller exited early ({process.returncode}): "
                                     f"{process.stderr.read()}")
            self.sock.settimeout(0.2)
            try:
                payload = self.sock.recv(4096)
            except socket.timeout:
                continue
            if "READY=1" in payload.decode("utf-8", "replace").splitlines():
                return
        raise AssertionError("controller not ready")

    def close(self) -> None:
        self.sock.close()


class Listener(threading.Thread):
    """Everything on the group, with this process's monotonic time of reception."""

    def __init__(self, bus: can.BusABC):
        super().__init__(daemon=True)
        self.bus = bus
        self.heard: list[tuple[float, can.Message]] = []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            msg = self.bus.recv(timeout=0.02)
            if msg is not None:
                self.heard.append((time.monotonic(), msg))


def sensor_sets(n: int):
    """n cycles of plausible sensor frames in lockstep set order (a driving vehicle)."""
    scenario = runner.DemoScenario(None, ControlMode.SKYHOOK_RA)
    encoder = FrameEncoder()
    for k in range(n):
        yield [encoder.encode(name, signals) for name, signals in scenario.frames_at(k)]


@pytest.fixture(scope="module")
def group():
    name = private_multicast_group(83)
    reason = multicast_usable(name)
    if reason:
        pytest.skip(reason)
    return name


def run_and_stop(group: str, trigger: str, *, signum: int | None, extra=(), tmp_path=None,
                 sensor_cycles: int = 60):
    """Starts the controller, plays ``sensor_cycles`` sensor sets, lets the bus go silent, then
    sends ``signum`` (None: waits for ``--duration`` to end it). Returns (process, stderr,
    [(t, msg) heard after the silence began], the signal's monotonic time)."""
    ready = ReadySocket()
    env = dict(os.environ, NOTIFY_SOCKET=ready.name, PYTHONPATH=os.getcwd())
    cmd = [sys.executable, "-m", "firmware_py", "run", "--interface", "udp_multicast",
           "--channel", group, "--trigger", trigger, *extra]
    with can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False) as bus:
        set_receive_buffer(bus, 0)   # this group only
        listener = Listener(bus)
        listener.start()
        process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                   text=True)
        try:
            ready.wait_ready(process, READY_WITHIN_S)
            for frames in sensor_sets(sensor_cycles):
                for frame_id, data in frames:
                    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
                time.sleep(CONFIG.runtime.period_s)
            silent_from = time.monotonic()
            time.sleep(0.5)          # silent: the loop now waits on an empty queue
            sent_at = time.monotonic()
            if signum is not None:
                process.send_signal(signum)
            out, err = process.communicate(timeout=EXIT_WITHIN_S + (0 if signum else 30))
        finally:
            if process.poll() is None:
                process.kill()
                process.communicate()
            ready.close()
            time.sleep(0.1)
            listener.done.set()
            listener.join(timeout=2)
    return process, out, err, [(t, m) for t, m in listener.heard if t >= silent_from], sent_at


@pytest.mark.parametrize("trigger,signum", [("clock", signal.SIGTERM), ("frame", signal.SIGTERM),
                                            ("lockstep", signal.SIGTERM), ("clock", signal.SIGINT),
                                            ("lockstep", signal.SIGINT)])
def test_a_real_signal_stops_a_real_process_on_a_silent_bus(group, trigger, signum):
    process, out, err, heard, sent_at = run_and_stop(group, trigger, signum=signum)
    assert process.returncode == 0, err
    name = signal.Signals(signum).name
    assert f"(ended by {name})" in out
    after = [m for t, m in heard if t >= sent_at]
    assert _is_fail_safe(_decoded(after)), [hex(m.arbitration_id) for m in after]
    assert f"fail-safe command sent ({name})" in err


@pytest.mark.parametrize("trigger", ["clock", "frame"])
def test_duration_ends_a_real_process_on_a_silent_bus(group, trigger):
    process, out, err, heard, _ = run_and_stop(group, trigger, signum=None,
                                               extra=("--duration", "3"))
    assert process.returncode == 0, err
    assert "(ended by duration)" in out
    assert _is_fail_safe(_decoded([m for _, m in heard]))

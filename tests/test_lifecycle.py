"""The controller's life at its edges: stopping on a signal or ``--duration`` whatever the bus
does, and every way out of the loop leaving the dampers at their fail-safe setting.

The stop tests run a real ``python -m firmware_py run`` on udp_multicast, let the bus go silent
and send a real SIGTERM/SIGINT; a python-can bus in this process hears what the controller sends.
"""
from __future__ import annotations

import errno
import io
import json
import logging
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

from rich.console import Console

from firmware_py import bus_session, canlog, learnt_state, monitor, runner, scheduler, sdnotify
from firmware_py.bus import set_receive_buffer
from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameDecoder, FrameEncoder
from firmware_py.config import load_config
from firmware_py.control.estimator import LearntState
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


@pytest.mark.parametrize("trigger", ["clock", "sensor", "frame", "lockstep"])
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
                                            ("lockstep", signal.SIGINT), ("sensor", signal.SIGTERM),
                                            ("sensor", signal.SIGINT)])
def test_a_real_signal_stops_a_real_process_on_a_silent_bus(group, trigger, signum):
    process, out, err, heard, sent_at = run_and_stop(group, trigger, signum=signum)
    assert process.returncode == 0, err
    name = signal.Signals(signum).name
    assert f"(ended by {name})" in out
    after = [m for t, m in heard if t >= sent_at]
    assert _is_fail_safe(_decoded(after)), [hex(m.arbitration_id) for m in after]
    assert f"fail-safe command sent ({name})" in err


@pytest.mark.parametrize("trigger", ["clock", "sensor", "frame", "lockstep"])
def test_duration_ends_a_real_process_on_a_silent_bus(group, trigger):
    # lockstep: 60 sensor sets are 0.6 s of simulation time, short of the 3 s; the silence of 3 s
    # of wall time ends it instead (a plant that has stopped never advances its clock)
    process, out, err, heard, _ = run_and_stop(group, trigger, signum=None,
                                               extra=("--duration", "3"))
    assert process.returncode == 0, err
    assert ("(ended by duration (bus silent for 3 s))" if trigger == "lockstep" else "(ended by duration)") in out
    assert _is_fail_safe(_decoded([m for _, m in heard]))


def test_lockstep_duration_counts_simulation_time_while_the_plant_sends(group):
    # 60 sensor sets of 10 ms: the run ends on the 0.3 s of simulation time, not on the bus silence
    process, out, err, heard, _ = run_and_stop(group, "lockstep", signum=None, extra=("--duration", "0.3"))
    assert process.returncode == 0, err
    assert "(ended by duration)" in out


def test_a_stop_during_start_up_is_a_clean_exit_before_the_bus_opens(monkeypatch, restore_signals, capsys):
    # a real SIGTERM while the configuration loads: main() installed the handlers first
    channel = f"life-{uuid.uuid4().hex[:8]}"
    plain = runner.load_config

    def load_config_interrupted(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return plain(*args, **kwargs)
    monkeypatch.setattr(runner, "load_config", load_config_interrupted)
    with can.Bus(interface="virtual", channel=channel) as observer:
        code = runner.main(["--interface", "virtual", "--channel", channel, "--scenario", "demo", "-q"])
        assert observer.recv(timeout=0.2) is None      # nothing was ever sent
    assert code == runner.EXIT_OK
    assert "(ended by SIGTERM)" in capsys.readouterr().out


def test_a_stop_while_the_bus_opens_ends_fail_safe_before_the_first_cycle(restore_signals, tmp_path):
    stop = runner.StopRequest()
    stop.install()

    def factory(spec):
        bus = runner.open_bus(spec)
        os.kill(os.getpid(), signal.SIGTERM)        # a real signal, in the middle of the start-up
        return bus
    r, code, heard, records = _demo_run(tmp_path, duration=5.0, bus_factory=factory, stop=stop)
    assert code == runner.EXIT_OK and r.stop_reason == "SIGTERM"
    assert r.core.stats.cycles == 0
    assert r.fail_safe_sends == 1 and _is_fail_safe(_decoded(heard))


# ------------------------------------------------------------------------------------------------
# every way out of the loop: fail-safe frames once, the log flushed
# ------------------------------------------------------------------------------------------------
class EnospcWriter(can.Listener):
    """A frame log on a full disk: every write fails as a write(2) would."""

    def __init__(self):
        self.attempts = 0
        self.stops = 0

    def on_message_received(self, msg):
        self.attempts += 1
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def stop(self):
        self.stops += 1


def _demo_run(tmp_path, *, log_name="run.log", duration=0.6, trigger="clock", extra=(), **runner_kwargs):
    """A Runner on a virtual bus with the demo sensors; returns (runner, exit status, frames
    heard on the bus, captured INFO records of the runner)."""
    channel = f"life-{uuid.uuid4().hex[:8]}"
    argv = ["--interface", "virtual", "--channel", channel, "--trigger", trigger, "--scenario", "demo",
            "--duration", str(duration), "-q", *extra]
    if log_name:
        argv += ["--log", str(tmp_path / log_name)]
    r = runner.Runner(runner.build_parser().parse_args(argv), CONFIG, **runner_kwargs)
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("firmware_py.runner")
    logger.addHandler(handler)
    old_level = logger.level
    logger.setLevel(logging.INFO)
    try:
        with can.Bus(interface="virtual", channel=channel) as observer:
            code = r.run()
            heard = []
            while (msg := observer.recv(timeout=0.05)) is not None:
                heard.append(msg)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
    return r, code, [m for m in heard if m.arbitration_id in (DAMPER_CMD, SUSP_STATUS)], records


def _fail_safe_records(records):
    return [rec for rec in records if getattr(rec, "fields", {}).get("event") == "fail_safe_sent"]


def _logged_sent(path):
    with can.LogReader(str(path)) as reader:
        return [m for m in reader if m.arbitration_id in (DAMPER_CMD, SUSP_STATUS)]


def _fail_after(n_calls, exc_type):
    plain = runner.ControllerCore.cycle
    calls = []

    def cycle(self, *args, **kwargs):
        calls.append(1)
        if len(calls) > n_calls:
            raise exc_type("injected")
        return plain(self, *args, **kwargs)
    return cycle


@pytest.mark.parametrize("trigger", ["clock", "sensor"])
@pytest.mark.parametrize("how, expected_code", [
    ("duration", runner.EXIT_OK),
    ("cycle raises", runner.EXIT_CRASH),
    ("frame handling raises", runner.EXIT_CRASH),
    ("KeyboardInterrupt", runner.EXIT_INTERRUPTED),
])
def test_every_way_out_sends_the_fail_safe_command_once_and_flushes_the_log(
        how, expected_code, trigger, tmp_path, monkeypatch, restore_signals):
    if how == "cycle raises":
        monkeypatch.setattr(runner.ControllerCore, "cycle", _fail_after(20, RuntimeError))
    elif how == "KeyboardInterrupt":
        monkeypatch.setattr(runner.ControllerCore, "cycle", _fail_after(20, KeyboardInterrupt))
    elif how == "frame handling raises":
        # the frame handling fails once the loop has run 20 cycles (counted, not timed: on a
        # loaded machine 50 frames can arrive before the first cycle runs)
        plain_on_frame, plain_cycle = runner.ControllerCore.on_frame, runner.ControllerCore.cycle
        cycles = []

        def cycle(self, *args, **kwargs):
            cycles.append(1)
            return plain_cycle(self, *args, **kwargs)

        def on_frame(self, *args, **kwargs):
            if len(cycles) > 20:
                raise ValueError("injected")
            return plain_on_frame(self, *args, **kwargs)
        monkeypatch.setattr(runner.ControllerCore, "cycle", cycle)
        monkeypatch.setattr(runner.ControllerCore, "on_frame", on_frame)
    state_file = tmp_path / "learnt-state.json"
    seeded_at = time.time() - 100.0
    store = learnt_state.LearntStateFile.from_config(CONFIG, state_file)
    store.clock = lambda: seeded_at
    store.save(LearntState(0.05, 60.0))
    r, code, heard, records = _demo_run(tmp_path, duration=2.0 if how != "duration" else 0.6,
                                        trigger=trigger, extra=("--state-file", str(state_file)))
    assert code == expected_code
    # the learnt state is written on this way out too, after the fail-safe frames
    assert json.loads(state_file.read_text())["written_unix_s"] > seeded_at
    assert learnt_state.LearntStateFile.from_config(CONFIG, state_file).load()[0] is not None
    assert r.fail_safe_sends == 1 and len(_fail_safe_records(records)) == 1
    assert _is_fail_safe(_decoded(heard))
    logged = _logged_sent(tmp_path / "run.log")           # flushed: the last frames are in it
    assert _is_fail_safe(_decoded(logged))
    assert [(m.arbitration_id, bytes(m.data)) for m in logged[-2:]] == \
        [(m.arbitration_id, bytes(m.data)) for m in heard[-2:]]
    shutdowns = [t for t in r.core.transitions if t.cause.startswith("shutdown")]
    assert len(shutdowns) <= 1                           # at most one entry into SAFE for it
    if expected_code == runner.EXIT_CRASH:
        assert r.crash is not None and "injected" in str(r.crash)


def test_a_full_disk_never_stops_the_loop_and_is_counted(tmp_path, restore_signals):
    writers = []

    def full_disk(path, logging_config):
        writers.append(EnospcWriter())
        return writers[-1]

    status_path = tmp_path / "run" / "status.json"
    r, code, heard, _ = _demo_run(tmp_path, duration=1.0, log_factory=full_disk,
                                  extra=("--status-file", str(status_path)))
    assert code == runner.EXIT_OK
    # the loop ran its cycles and sent its frames as on a healthy disk
    assert r.core.stats.cycles >= 0.9 / CONFIG.runtime.period_s
    assert r.core.state == ControllerState.SAFE and _is_fail_safe(_decoded(heard))
    (writer,) = writers
    assert writer.attempts > 100 and writer.stops == 1
    assert r.core.stats.log_write_failures == writer.attempts
    assert r.frame_log.last_error.startswith("ENOSPC")
    assert "write failure(s)" in r.summary(1.0, None, None)
    # ... and reported where an operator looks: the status file and the monitor's view of it
    status = sdnotify.read_status_file(status_path)
    assert status["running"] is False and status["fail_safe_sent"] is True
    (logged,) = status["logs"]
    assert logged["write_failures"] == writer.attempts and logged["last_error"].startswith("ENOSPC")
    state = monitor.MonitorState(title="t")
    state.load_process_status(status_path)
    text = _rendered(monitor.render(state, now_unix=status["unix_time_s"]))
    assert f"{writer.attempts} write failures (ENOSPC" in text and "not running (duration)" in text


def _rendered(renderable) -> str:
    console = Console(record=True, width=200, file=io.StringIO())
    console.print(renderable)
    return console.export_text()


def test_the_monitor_shows_a_missing_or_stale_status_file(tmp_path):
    state = monitor.MonitorState(title="t")
    state.load_process_status(tmp_path / "absent.json")
    assert "absent.json" in _rendered(monitor.render(state))
    path = tmp_path / "status.json"
    writer = sdnotify.StatusFile(path, lambda: {"pid": 7, "running": True, "logs": []})
    assert writer.write()
    state.load_process_status(path)
    now = sdnotify.read_status_file(path)["unix_time_s"]
    assert "pid 7, running" in _rendered(monitor.render(state, now_unix=now))
    stale = _rendered(monitor.render(state, now_unix=now + 10 * monitor.STATUS_FILE_STALE_S))
    assert "not running (silent 30 s)" in stale and "run without --log" in stale


def test_a_status_file_that_cannot_be_written_is_counted(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    writer = sdnotify.StatusFile(blocker / "status.json", lambda: {"pid": 1}, interval_s=0.01)
    writer.start()
    time.sleep(0.1)
    writer.stop()
    assert writer.writes == 0 and writer.write_failures >= 2 and writer.last_error


def test_the_loop_never_waits_for_the_disk():
    release, writing = threading.Event(), threading.Event()

    class StuckWriter(can.Listener):
        written = []

        def on_message_received(self, msg):
            writing.set()
            release.wait(10)
            self.written.append(msg)

    background = canlog.BackgroundLog(StuckWriter(), max_queued=5)
    msgs = [can.Message(arbitration_id=i, data=b"") for i in range(20)]
    background.on_message_received(msgs[0])
    assert writing.wait(5)                               # the writer is stuck on frame 0
    started = time.monotonic()
    for msg in msgs[1:]:
        background.on_message_received(msg)
    enqueue_s = time.monotonic() - started
    assert enqueue_s < 1.0                               # far below the writer's 10 s wait
    # one frame is with the writer, five wait in the queue, the rest are dropped and counted
    assert background.dropped == 20 - 5 - 1
    release.set()
    assert background.stop() and background.stop()       # stopping twice is harmless
    assert [m.arbitration_id for m in StuckWriter.written] == list(range(6))
    background.on_message_received(msgs[0])              # after the stop: ignored
    assert background.written == 6


def test_a_disk_that_fills_and_frees_again_loses_only_the_frames_in_between(caplog):
    class FillingDisk(can.Listener):
        def __init__(self):
            self.full, self.kept, self.stopped = False, [], 0

        def on_message_received(self, msg):
            if self.full:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.kept.append(msg.arbitration_id)

        def stop(self):
            self.stopped += 1
            raise OSError(errno.EIO, os.strerror(errno.EIO))   # the final flush fails too

    disk = FillingDisk()
    background = canlog.BackgroundLog(disk, name="frame log")
    for i in range(30):
        disk.full = 10 <= i < 20
        background.on_message_received(can.Message(arbitration_id=i, data=b""))
        give_up = time.monotonic() + 5
        while background.written + background.write_failures <= i and time.monotonic() < give_up:
            time.sleep(0.001)                             # one frame at a time
    with caplog.at_level(logging.WARNING, logger="firmware_py.canlog"):
        assert background.stop()
    assert disk.kept == list(range(10)) + list(range(20, 30)) and disk.stopped == 1
    assert background.write_failures == 10 + 1 and background.written == 20
    assert background.last_error.startswith("EIO")
    assert "written again" in caplog.text


def test_a_writer_stuck_for_good_does_not_hold_the_stop():
    release = threading.Event()

    class Stuck(can.Listener):
        def on_message_received(self, msg):
            release.wait(30)

    background = canlog.BackgroundLog(Stuck(), max_queued=1, stop_timeout_s=0.1)
    for i in range(3):
        background.on_message_received(can.Message(arbitration_id=i, data=b""))
    started = time.monotonic()
    assert background.stop() is False                     # said, within its timeout
    assert time.monotonic() - started < 5
    release.set()


def test_a_crashing_receive_listener_ends_the_run_fail_safe(restore_signals):
    receiver = runner.ReceiveQueue(lambda msg: msg.timestamp)

    class Broken(can.Listener):
        def on_message_received(self, msg):
            raise ZeroDivisionError("bug")

    channel = f"life-{uuid.uuid4().hex[:8]}"
    with can.Bus(interface="virtual", channel=channel) as bus, \
            can.Bus(interface="virtual", channel=channel) as peer:
        reader = bus_session.ReceiveThread(bus, receiver, Broken(), poll_s=0.01)
        reader.start()
        peer.send(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False))
        stamp, item = receiver.queue.get(timeout=5)       # the frame itself went to the queue
        assert stamp is not None
        stamp, item = receiver.queue.get(timeout=5)
        reader.join(5)
        assert stamp is None and isinstance(item, bus_session.ReceiveThreadCrashed)
        assert not reader.is_alive()
    r = runner.Runner(runner.build_parser().parse_args(["--interface", "virtual"]), CONFIG)
    with pytest.raises(bus_session.ReceiveThreadCrashed):
        r.handle_received(None, item)


# ------------------------------------------------------------------------------------------------
# the frame log in every format: stopped once, exit 0, read back
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_each_log_format_is_written_stopped_once_and_read_back(suffix, tmp_path, restore_signals,
                                                               capsys):
    code = runner.main(["--interface", "virtual", "--channel", f"life-{uuid.uuid4().hex[:8]}",
                        "--scenario", "demo", "--duration", "0.5", "--log", str(tmp_path / f"run{suffix}"),
                        "-q"])
    out = capsys.readouterr().out
    assert code == runner.EXIT_OK
    with can.LogReader(str(tmp_path / f"run{suffix}")) as reader:
        frames = list(reader)
    ids = {m.arbitration_id for m in frames}
    assert {0x110, 0x120, 0x121, DAMPER_CMD, SUSP_STATUS} <= ids
    sent = [m for m in frames if m.arbitration_id in (DAMPER_CMD, SUSP_STATUS)]
    assert len(sent) >= 2 * 0.4 / CONFIG.runtime.period_s
    assert _is_fail_safe(_decoded(sent))
    written = int(out.split("frame log: ")[1].split(" frames written")[0])
    assert written == len(frames)


@pytest.mark.parametrize("rotate", [False, True])
def test_a_blf_log_holds_the_frames_of_a_bus_whose_channel_name_ends_in_a_large_number(
        tmp_path, restore_signals, capsys, rotate):
    # python-can's BLF writer keeps a channel number in 16 bits; "...-20261218" is beyond that
    path = tmp_path / "run.blf"
    code = runner.main(["--interface", "virtual", "--channel", f"hil-{uuid.uuid4().hex[:4]}-20261218",
                        "--scenario", "demo", "--duration", "0.5", "--log", str(path), "-q",
                        *(["--log-rotate-bytes", str(10 ** 9)] if rotate else [])])
    out = capsys.readouterr().out
    assert code == runner.EXIT_OK
    with can.LogReader(str(path)) as reader:
        frames = list(reader)
    assert {0x110, DAMPER_CMD, SUSP_STATUS} <= {m.arbitration_id for m in frames}
    assert "write failure" not in out
    assert int(out.split("frame log: ")[1].split(" frames written")[0]) == len(frames)


class RaisingWriter(can.Listener):
    """A writer that cannot hold one frame (not a disk error: a format's own limit)."""

    def __init__(self):
        self.written = 0
        self.stops = 0

    def on_message_received(self, msg):
        if msg.arbitration_id == SUSP_STATUS:
            raise ValueError("cannot hold this frame")
        self.written += 1

    def stop(self):
        self.stops += 1


def test_a_frame_the_writer_cannot_hold_is_counted_and_the_log_goes_on(tmp_path, restore_signals):
    writers = []

    def factory(path, logging_config):
        writers.append(RaisingWriter())
        return writers[-1]

    r, code, heard, _ = _demo_run(tmp_path, duration=0.6, log_factory=factory)
    assert code == runner.EXIT_OK
    (writer,) = writers
    sent_status = sum(1 for m in heard if m.arbitration_id == SUSP_STATUS)
    assert writer.written > 100 and writer.stops == 1           # the writer thread went on
    assert r.core.stats.log_write_failures >= sent_status > 0   # every SUSP_STATUS counted
    assert r.frame_log.last_error == "ValueError: cannot hold this frame"


def test_the_rotation_option_rotates_the_log(tmp_path, restore_signals, capsys):
    code = runner.main(["--interface", "virtual", "--channel", f"life-{uuid.uuid4().hex[:8]}",
                        "--scenario", "demo", "--duration", "0.6", "--log", str(tmp_path / "run.log"),
                        "--log-rotate-bytes", "4096", "-q"])
    assert code == runner.EXIT_OK
    rotated = sorted(tmp_path.glob("run_*.log*"))
    assert rotated
    frames = [m for path in rotated + [tmp_path / "run.log"] for m in can.LogReader(str(path))]
    written = int(capsys.readouterr().out.split("frame log: ")[1].split(" frames written")[0])
    assert len(frames) == written


# ------------------------------------------------------------------------------------------------
# real-time habits
# ------------------------------------------------------------------------------------------------
class FullQueueBus(can.BusABC):
    """A bus whose transmit queue is full: send raises as socketcan's does, and tells the timeout."""

    def __init__(self, channel, **kwargs):
        self._node = can.Bus(interface="virtual", channel=channel)
        self.timeouts = []
        super().__init__(channel=channel)

    def _recv_internal(self, timeout):
        return self._node.recv(timeout=timeout), False

    def send(self, msg, timeout=None):
        self.timeouts.append(timeout)
        raise can.CanOperationError("Transmit buffer full")

    def shutdown(self):
        self._node.shutdown()
        super().shutdown()


def test_sending_in_the_cycle_never_waits_and_a_full_queue_is_a_bus_error(restore_signals, tmp_path):
    buses = []

    def factory(spec):
        buses.append(FullQueueBus(spec.channel) if not buses else can.Bus(interface="virtual",
                                                                           channel=spec.channel))
        return buses[-1]

    r, code, _, _ = _demo_run(tmp_path, log_name=None, duration=0.5, bus_factory=factory)
    assert code == runner.EXIT_OK
    timeouts = buses[0].timeouts
    # every cycle's send with timeout 0; only the fail-safe frames on the way out may wait
    assert timeouts[:-2] and set(timeouts[:-2]) == {0.0}
    assert timeouts[-2:] == [CONFIG.runtime.period_s] * 2
    assert r.send_failures == len(timeouts)
    assert any(reason.startswith("send failed: Transmit buffer full")
               for reason in r.core.stats.bus_errors)
    assert r.core.state == ControllerState.SAFE


def test_handlers_and_scheduling_come_before_any_thread(monkeypatch, restore_signals, tmp_path):
    seen = {}

    def record(priority, cpus):
        seen["threads"] = [t.name for t in threading.enumerate()]
        seen["handler"] = signal.getsignal(signal.SIGTERM)
        return []

    monkeypatch.setattr(runner, "apply_realtime", record)
    r, code, _, _ = _demo_run(tmp_path, duration=0.2)
    assert code == runner.EXIT_OK
    assert not {"can-receive", "demo-scenario"} & set(seen["threads"])
    assert not [n for n in seen["threads"] if n.startswith("canlog")]
    assert getattr(seen["handler"], "__self__", None) is r.stop


def test_the_receive_thread_runs_one_below_the_loop():
    assert scheduler.receive_priority(0) == 0
    assert scheduler.receive_priority(50) == 49
    assert scheduler.receive_priority(1) == 1


def _thread_policy(priority):
    out = {}

    def body():
        out["warning"] = scheduler.set_thread_scheduling(priority)
        out["policy"] = os.sched_getscheduler(0)
        out["priority"] = os.sched_getparam(0).sched_priority

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    return out


def test_a_thread_sets_its_own_scheduling():
    granted = _thread_policy(3)
    if granted["warning"]:
        assert "not applied" in granted["warning"]        # no CAP_SYS_NICE here: said, not raised
        assert granted["policy"] == os.SCHED_OTHER
    else:
        assert (granted["policy"], granted["priority"]) == (os.SCHED_FIFO, 3)
    normal = _thread_policy(0)
    assert normal["warning"] is None and normal["policy"] == os.SCHED_OTHER


def test_lock_memory_locks_or_says_why(tmp_path):
    """A real run with --lock-memory: the start-up report says whether mlockall succeeded."""
    log_path = tmp_path / "run.log"
    process = subprocess.run(
        [sys.executable, "-m", "firmware_py", "run", "--interface", "virtual", "--channel", "x",
         "--duration", "0.3", "--lock-memory", "--log", str(log_path), "-q"],
        capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=os.getcwd()))
    assert process.returncode == 0, process.stderr
    realtime = json.loads(canlog.meta_path(log_path).read_text())["realtime"]
    if os.geteuid() == 0:                                 # CAP_IPC_LOCK: the lock must succeed
        assert realtime["memory_locked"] is True and "memory_lock_warning" not in realtime
    elif not realtime["memory_locked"]:                   # RLIMIT_MEMLOCK too small: said why
        assert "mlockall failed" in realtime["memory_lock_warning"]
    without = subprocess.run(
        [sys.executable, "-m", "firmware_py", "run", "--interface", "virtual", "--channel", "x",
         "--duration", "0.1", "--log", str(tmp_path / "plain.log"), "-q"],
        capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=os.getcwd()))
    assert without.returncode == 0, without.stderr
    plain = json.loads(canlog.meta_path(tmp_path / "plain.log").read_text())["realtime"]
    assert plain["memory_locked"] is None                  # not asked for: not claimed


def _blocked_signals(thread: threading.Thread) -> int:
    for line in open(f"/proc/self/task/{thread.native_id}/status"):
        if line.startswith("SigBlk:"):
            return int(line.split()[1], 16)
    raise AssertionError("no SigBlk line")


def test_helper_threads_leave_the_stop_signals_to_the_main_thread():
    class Slow(can.Listener):
        def on_message_received(self, msg):
            pass

    background = canlog.BackgroundLog(Slow(), name="probe log")
    background.on_message_received(can.Message(arbitration_id=1, data=b""))
    while background.written < 1:
        time.sleep(0.001)
    (thread,) = [t for t in threading.enumerate() if t.name == "canlog-probe"]
    mask = _blocked_signals(thread)
    background.stop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        assert mask & (1 << (signum - 1))
    assert not _blocked_signals(threading.main_thread()) & (1 << (signal.SIGTERM - 1))


def test_stderr_logging_never_waits_for_its_reader():
    release = threading.Event()
    written = []

    class SlowJournal(logging.Handler):
        def emit(self, record):
            release.wait(10)
            written.append(record.getMessage())

    pump = runner.LogPump(SlowJournal(), max_records=3)
    logger = logging.getLogger("firmware_py.test_pump")
    logger.propagate = False
    logger.addHandler(pump.enqueue)
    try:
        started = time.monotonic()
        for i in range(10):
            logger.warning("record %d", i)
        assert time.monotonic() - started < 1.0
        assert 10 - 3 - 1 <= pump.dropped <= 10 - 3
        release.set()
        pump.stop()
    finally:
        logger.removeHandler(pump.enqueue)
    assert written[0] == "record 0" and len(written) == 10 - pump.dropped


def test_the_summary_says_when_the_transition_history_was_cut():
    r = runner.Runner(runner.build_parser().parse_args(["--interface", "virtual"]), CONFIG)
    r.core = runner.ControllerCore(CONFIG)
    machine = r.core.state_machine
    machine.history = 3
    for k in range(10):
        machine.enter(float(k), ControllerState.SAFE if k % 2 else ControllerState.ACTIVE, f"step {k}")
    text = r.summary(1.0, None, None)
    assert "(10 transitions in all; the last 3:)" in text
    assert "step 9" in text and "step 6" not in text


def test_the_sensor_trigger_runs_on_the_demo_sensors_and_reports_it(tmp_path, restore_signals):
    status_path = tmp_path / "status.json"
    r, code, heard, _ = _demo_run(tmp_path, duration=1.5, trigger="sensor",
                                  extra=("--status-file", str(status_path)))
    assert code == runner.EXIT_OK and _is_fail_safe(_decoded(heard))
    trigger = r.trigger
    # the demo's 150 ms dropout at 0.6 s runs fallback cycles on the tracked schedule; around
    # it, cycles start on the complete sensor set (how often depends on this machine's jitter)
    assert trigger.fallbacks >= 0.1 / CONFIG.runtime.period_s and trigger.sensor_cycles > 0
    assert r.core.stats.cycles == trigger.cycles
    text = r.summary(1.5, None, None)
    assert "trigger:    sensor-synchronous, " in text and f"{trigger.fallbacks} fallback(s)" in text
    status = sdnotify.read_status_file(status_path)
    assert status["trigger"]["locked"] is trigger.locked
    assert status["trigger"]["fallbacks"] == trigger.fallbacks
    state = monitor.MonitorState(title="t")
    state.load_process_status(status_path)
    shown = _rendered(monitor.render(state, now_unix=status["unix_time_s"]))
    assert "sensor sync" in shown and f"{trigger.fallbacks} fallback cycles" in shown


def test_a_receive_error_on_the_sensor_loop_is_a_bus_error_and_the_loop_goes_on(tmp_path, restore_signals):
    holder = {}

    def bus_factory(spec):
        bus = runner.open_bus(spec)
        runner_ = holder.get("runner")
        if runner_ is not None and "injector" not in holder:
            def inject():
                time.sleep(0.5)
                runner_.receiver.queue.put((None, can.CanError("injected receive failure")))
            holder["injector"] = threading.Thread(target=inject, daemon=True)
            holder["injector"].start()
        return bus

    channel = f"life-{uuid.uuid4().hex[:8]}"
    argv = ["--interface", "virtual", "--channel", channel, "--trigger", "sensor", "--scenario", "demo",
            "--duration", "1.0", "-q"]
    r = runner.Runner(runner.build_parser().parse_args(argv), CONFIG, bus_factory=bus_factory)
    holder["runner"] = r
    assert r.run() == runner.EXIT_OK
    assert any("injected receive failure" in reason for reason in r.core.stats.bus_errors)
    # the loop kept cycling after it: about one cycle per period over the whole run
    assert r.core.stats.cycles >= 0.8 / CONFIG.runtime.period_s and r.fail_safe_sends == 1

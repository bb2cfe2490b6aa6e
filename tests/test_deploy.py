"""Deployment: shadow mode, sd_notify watchdog, log rotation, start-up report, monitor, unit."""
from __future__ import annotations

import gzip
import hashlib
import io
import json
import shlex
import math
import os
import socket
import uuid
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
import pytest
from rich.console import Console

from dbc import dbc_path
from firmware_py import canlog, monitor, runner, sdnotify, service, startup
from firmware_py.codec import (DAMPER_CMD, SUSP_STATUS, FrameDecoder, FrameEncoder,
                               received_frame_ids, sent_frame_ids)
from firmware_py.config import ConfigError, load_config
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import FrameTrigger

PERIOD = 0.01


@pytest.fixture(scope="module")
def config():
    return load_config()


def sensor_frames(seconds: float, seed: int = 2, t0: float = 1_700_000_000.0,
                  gap: range = range(0)):
    """[(t, id, data)] of plausible sensor traffic; STRUT_POS missing in cycles ``gap``."""
    rng = np.random.default_rng(seed)
    encoder = FrameEncoder()
    out = []
    for k in range(int(round(seconds / PERIOD))):
        x = k * PERIOD
        t = round(t0 + x + 0.002, 6)
        s = [6.0 * math.sin(2 * math.pi * 1.3 * x + p) + rng.normal(0, 0.3) for p in range(4)]
        frames = [("STRUT_POS", {f"StrutDefl_{c}": v for c, v in zip(("FL", "FR", "RL", "RR"), s)}),
                  ("IMU_ACCEL", {"AccelX": rng.normal(0, 0.05), "AccelY": rng.normal(0, 0.05),
                                 "AccelZ": 9.81 + 0.4 * math.sin(2 * math.pi * 1.3 * x) + rng.normal(0, 0.05)}),
                  ("IMU_RATE", {"RollRate": 0.03 * math.sin(2 * math.pi * x) + rng.normal(0, 0.002),
                                "PitchRate": 0.02 * math.cos(2 * math.pi * x) + rng.normal(0, 0.002),
                                "YawRate": rng.normal(0, 0.002)})]
        if k % 10 == 0:
            frames.append(("SUSP_MODE_REQ", {"ModeReq": 2}))
        for j, (name, signals) in enumerate(frames):
            frame_id, data = encoder.encode(name, signals)
            if name == "STRUT_POS" and k in gap:
                continue
            out.append((round(t + 1e-4 * j, 6), frame_id, data))
    return out


# ------------------------------------------------------------------------------------------
# shadow mode
# ------------------------------------------------------------------------------------------
def _runner(config, channel: str, listen_only: bool) -> runner.Runner:
    argv = ["--interface", "virtual", "--channel", channel, "--trigger", "frame"]
    args = runner.build_parser().parse_args(argv + (["--listen-only"] if listen_only else []))
    r = runner.Runner(args, config)
    r.core = ControllerCore(config)
    return r


def _drive(r: runner.Runner, config, frames) -> None:
    """The runner's own send path, on a deterministic cycle sequence (FrameTrigger)."""
    trigger = FrameTrigger(r.core, config.runtime.period_s)
    for t, frame_id, data in frames:
        for t_cycle, out in trigger.feed(frame_id, data, t):
            r.send(out, t_cycle)


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := bus.recv(timeout=0.05)) is not None:
        got.append(msg)
    return got


def test_shadow_mode_sends_nothing_and_would_send_what_normal_mode_sends(config, tmp_path):
    frames = sensor_frames(2.0, gap=range(80, 90))  # a dropout: SAFE and back, not just ACTIVE
    normal_channel, shadow_channel = (f"deploy-{uuid.uuid4().hex}" for _ in range(2))

    normal = _runner(config, normal_channel, listen_only=False)
    with can.Bus(interface="virtual", channel=normal_channel) as bus, \
            can.Bus(interface="virtual", channel=normal_channel) as listener:
        normal.bus = bus
        _drive(normal, config, frames)
        sent = [(m.arbitration_id, bytes(m.data)) for m in _drain(listener)]

    shadow = _runner(config, shadow_channel, listen_only=True)
    shadow_path = canlog.shadow_log_path(tmp_path / "drive.log")     # as Runner.run opens it
    shadow.shadow_log = canlog.open_can_log(shadow_path, config.logging)
    with can.Bus(interface="virtual", channel=shadow_channel) as bus, \
            can.Bus(interface="virtual", channel=shadow_channel) as listener:
        shadow.bus = bus
        _drive(shadow, config, frames)
        assert _drain(listener) == []                  # nothing on the bus
    shadow.shadow_log.stop()
    would_send = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(shadow_path))]
    assert len(sent) > 300 and {i for i, _ in sent} == {DAMPER_CMD, SUSP_STATUS}
    assert would_send == sent                          # the same decisions, byte for byte
    assert shadow.would_send == len(sent)
    assert [t.to_state for t in shadow.core.transitions] == [t.to_state for t in normal.core.transitions]


def test_listen_only_run_on_a_virtual_bus_never_transmits(config, tmp_path):
    channel = f"deploy-run-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as listener:
        args = runner.build_parser().parse_args(
            ["--interface", "virtual", "--channel", channel, "--listen-only", "--scenario", "demo",
             "--duration", "0.5", "--log", str(tmp_path / "shadow.log"), "-q"])
        r = runner.Runner(args, config)
        assert r.run() == 0
        seen = {m.arbitration_id for m in _drain(listener)}
    assert seen and seen <= received_frame_ids()       # only the scenario's sensor frames
    assert not seen & sent_frame_ids()
    assert r.core.stats.frames_out[DAMPER_CMD] > 10 and r.would_send > 20
    logged = {m.arbitration_id for m in can.LogReader(str(tmp_path / "shadow.log"))}
    assert not logged & sent_frame_ids()                # the main log holds no sent frame either
    would = [m.arbitration_id for m in can.LogReader(str(canlog.shadow_log_path(tmp_path / "shadow.log")))]
    assert len(would) == r.would_send and set(would) == sent_frame_ids()   # the shadow log has them
    meta = json.loads(canlog.meta_path(tmp_path / "shadow.log").read_text())
    assert meta["event"] == "startup" and meta["bus"]["channel"] == channel


# ------------------------------------------------------------------------------------------
# sd_notify and the loop watchdog
# ------------------------------------------------------------------------------------------
@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.setblocking(False)
    yield str(path), sock
    sock.close()


def _datagrams(sock: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_notifier_speaks_the_sd_notify_protocol(notify_socket):
    path, sock = notify_socket
    with sdnotify.SdNotifier(env={"NOTIFY_SOCKET": path}) as notifier:
        assert notifier.ready(status="controller ACTIVE")
        assert notifier.status("two\nlines")
        assert notifier.watchdog() and notifier.stopping()
    assert _datagrams(sock) == ["READY=1\nSTATUS=controller ACTIVE", "STATUS=two lines",
                                "WATCHDOG=1", "STOPPING=1"]
    silent = sdnotify.SdNotifier(env={})
    assert not silent.enabled and not silent.ready()


def test_notifier_reaches_an_abstract_namespace_socket():
    name = f"susp-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    try:
        notifier = sdnotify.SdNotifier(env={"NOTIFY_SOCKET": "@" + name})
        assert notifier.ready()
        assert sock.recv(100) == b"READY=1"
        notifier.close()
    finally:
        sock.close()


def test_watchdog_timeout_comes_from_systemd_environment():
    assert sdnotify.watchdog_timeout_s({"WATCHDOG_USEC": "1000000"}) == 1.0
    assert sdnotify.watchdog_timeout_s({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}, pid=2) is None
    assert sdnotify.watchdog_timeout_s({}) is None


def test_watchdog_pings_stop_while_the_loop_stalls_and_resume_after(notify_socket):
    path, sock = notify_socket
    clock = FakeClock()
    notifier = sdnotify.SdNotifier(env={"NOTIFY_SOCKET": path})
    dog = sdnotify.LoopWatchdog(notifier, PERIOD, clock=clock,
                                env={"WATCHDOG_USEC": "200000"})   # WatchdogSec=0.2 s
    assert dog.ping_interval_s == pytest.approx(0.1)

    def run(seconds: float, cycling: bool, overrun: bool = False) -> int:
        for _ in range(round(seconds / PERIOD)):
            clock.t += PERIOD
            if cycling:
                dog.cycle_completed(overrun=overrun)
            dog.poll()
        return _datagrams(sock).count("WATCHDOG=1")

    healthy = run(1.0, cycling=True)
    assert 9 <= healthy <= 11                          # every 0.1 s
    stalled = run(1.0, cycling=False)                  # the loop hangs; poll runs elsewhere
    assert stalled <= 1 and dog.withheld > 0           # at most the one due before the stall showed
    assert not dog.healthy()
    assert 9 <= run(1.0, cycling=True) <= 11           # recovered: pings resume
    assert run(1.0, cycling=True, overrun=True) <= 1   # persistent overrun: withheld again
    assert 9 <= run(1.0, cycling=True) <= 11


def test_watchdog_is_silent_outside_systemd(notify_socket):
    path, sock = notify_socket
    dog = sdnotify.LoopWatchdog(sdnotify.SdNotifier(env={"NOTIFY_SOCKET": path}), PERIOD,
                                clock=FakeClock(), env={})
    dog.cycle_completed()
    assert not dog.enabled and not dog.poll() and _datagrams(sock) == []


# ------------------------------------------------------------------------------------------
# rotating CAN logs
# ------------------------------------------------------------------------------------------
def _write_frames(listener, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        listener.on_message_received(can.Message(timestamp=1_700_000_000.0 + i * 1e-3,
                                                 arbitration_id=0x110, is_extended_id=False,
                                                 data=i.to_bytes(4, "little") + bytes(4)))


def _frame_numbers(path: Path) -> list[int]:
    return [int.from_bytes(bytes(m.data[:4]), "little") for m in can.LogReader(str(path))]


@pytest.mark.parametrize("suffix,compress", [(".log", True), (".log", False), (".asc", True),
                                             (".blf", True)])
def test_rotation_keeps_every_frame_in_bounded_files(tmp_path, suffix, compress):
    max_bytes = 8192
    cfg = SimpleNamespace(rotate_max_bytes=max_bytes, rotate_count=1000, compress_rotated=compress)
    base = tmp_path / f"drive{suffix}"
    log = canlog.open_can_log(base, cfg)
    n = 5000 if suffix != ".blf" else 60000
    _write_frames(log, n)
    log.stop()
    rotated = log.rotated_files()
    assert len(rotated) >= 3
    if compress and suffix != ".blf":
        assert all(p.name.endswith(".gz") for p in rotated)
    numbers = [x for p in rotated + [base] for x in _frame_numbers(p)]
    assert numbers == list(range(n))                   # none lost, none doubled, in order
    line_bytes = 200 if suffix != ".blf" else 128 * 1024 + 4096  # one frame / one container
    for p in rotated:
        size = p.stat().st_size if not p.name.endswith(".gz") else len(gzip.decompress(p.read_bytes()))
        assert size <= max_bytes + line_bytes


def test_rotation_deletes_beyond_rotate_count_and_keeps_a_previous_run(tmp_path):
    cfg = SimpleNamespace(rotate_max_bytes=4096, rotate_count=3, compress_rotated=True)
    base = tmp_path / "drive.log"
    log = canlog.open_can_log(base, cfg)
    _write_frames(log, 3000)
    log.stop()
    rotated = log.rotated_files()
    assert len(rotated) == 3
    kept = [x for p in rotated + [base] for x in _frame_numbers(p)]
    assert kept == list(range(3000 - len(kept), 3000))  # the newest frames, contiguous
    last_run = _frame_numbers(base)

    again = canlog.open_can_log(base, cfg)             # a restart must not truncate drive.log
    _write_frames(again, 10, start=5000)
    again.stop()
    assert _frame_numbers(again.rotated_files()[-1]) == last_run
    assert _frame_numbers(base) == list(range(5000, 5010))
    assert len(again.rotated_files()) == 3


def test_unrotated_log_is_can_logger_and_keeps_a_previous_run(tmp_path):
    cfg = SimpleNamespace(rotate_max_bytes=0, rotate_count=5, compress_rotated=False)
    base = tmp_path / "drive.log"
    first = canlog.open_can_log(base, cfg)
    _write_frames(first, 10)
    first.stop()
    second = canlog.open_can_log(base, cfg)
    _write_frames(second, 5, start=100)
    second.stop()
    assert _frame_numbers(tmp_path / "drive_000001.log") == list(range(10))
    assert _frame_numbers(base) == list(range(100, 105))
    assert canlog.shadow_log_path(base) == tmp_path / "drive.shadow.log"


# ------------------------------------------------------------------------------------------
# start-up report
# ------------------------------------------------------------------------------------------
def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_startup_report_names_every_hash(tmp_path):
    user = tmp_path / "vehicle.toml"
    user.write_text("[runtime]\nrealtime_priority = 50\ncpu_affinity = [1]\n")
    cfg = load_config(user)
    rt = startup.current_realtime_info(cfg.runtime.realtime_priority, cfg.runtime.cpu_affinity)
    report = startup.startup_report(cfg, {"interface": "virtual", "channel": "vcan0", "bitrate": 500000}, rt)
    assert report["config"]["file"] == str(user)
    assert report["config"]["file_sha256"] == _sha(user)
    assert report["config"]["effective_sha256"] == cfg.sha256
    assert report["dbc"]["sha256"] == _sha(dbc_path())
    rcmap = startup.rcmap_path()
    assert report["rcmap"]["sha256"] == (_sha(rcmap) if rcmap.is_file() else None)
    assert report["bus"] == {"interface": "virtual", "channel": "vcan0", "bitrate": 500000}
    assert report["realtime"]["requested_priority"] == 50 and "policy" in report["realtime"]
    assert report["version"]["firmware_py"]

    line = startup.report_line(report)
    assert "\n" not in line and json.loads(line) == json.loads(json.dumps(report, default=str))
    sidecar = startup.write_sidecar(report, tmp_path / "logs" / "drive.log")
    assert sidecar == tmp_path / "logs" / "drive.log.meta.json"
    assert json.loads(sidecar.read_text()) == json.loads(line)


# ------------------------------------------------------------------------------------------
# monitor
# ------------------------------------------------------------------------------------------
def test_monitor_renders_real_controller_frames_without_a_terminal(config):
    frames = sensor_frames(1.5, gap=range(50, 60))     # SAFE at 0.53 s, not yet recovered
    core = ControllerCore(config)
    trigger = FrameTrigger(core, config.runtime.period_s)
    state = monitor.MonitorState(title="bench")
    for t, frame_id, data in frames:
        for t_cycle, out in trigger.feed(frame_id, data, t):
            for out_id, out_data in out:
                state.on_message(can.Message(timestamp=t_cycle, arbitration_id=out_id, data=out_data,
                                             is_extended_id=False))
        state.on_message(can.Message(timestamp=t, arbitration_id=frame_id, data=data, is_extended_id=False))
    state.on_message(can.Message(timestamp=frames[-1][0], arbitration_id=0x7AB, data=bytes(8),
                                 is_extended_id=False))
    console = Console(record=True, file=io.StringIO(), width=150)
    console.print(monitor.render(state))
    text = console.export_text()

    last_status = FrameDecoder().decode(SUSP_STATUS, core._encode(core.last_currents_A)[1][1])
    assert core.state.name in text and "ACTIVE → SAFE" in text
    assert f"{core.last_currents_A[0]:.3f} A" in text
    assert f"{last_status['CycleLatenessMax']:.2f} ms" in text
    assert "STRUT_POS" in text and "0x7AB" in text
    assert state.frames[SUSP_STATUS].count == core.stats.cycles   # every cycle's status seen
    assert state.rate_hz(DAMPER_CMD) == pytest.approx(100.0, rel=0.05)
    assert not state.stale(DAMPER_CMD)
    state.tick(frames[-1][0] + 1.5)                    # longer than the rate window
    assert state.stale(DAMPER_CMD) and state.rate_hz(DAMPER_CMD) == 0.0


# ------------------------------------------------------------------------------------------
# systemd unit
# ------------------------------------------------------------------------------------------
def test_unit_carries_the_service_contract(tmp_path):
    user = tmp_path / "vehicle.toml"
    user.write_text('[runtime]\nrealtime_priority = 60\ncpu_affinity = [2, 3]\n'
                    '[bus]\ninterface = "socketcan"\nchannel = "can1"\n')
    cfg = load_config(user)
    text = service.render_unit(cfg, config_path=user, log_path="/var/log/susp/can.log",
                               python="/opt/susp/venv/bin/python", listen_only=True)
    lines = set(text.splitlines())
    assert not service.PLACEHOLDER.search(text)
    for expected in ("Type=notify", "Restart=on-failure", "WatchdogSec=1s", "LimitRTPRIO=60",
                     "KillSignal=SIGTERM",
                     "CPUAffinity=2 3", "BindsTo=sys-subsystem-net-devices-can1.device",
                     f"ExecStart=/opt/susp/venv/bin/python -m firmware_py run --config {user} "
                     "--log /var/log/susp/can.log --trigger clock --listen-only "
                     f"--log-rotate-bytes {service.DEFAULT_SERVICE_ROTATE_BYTES} --lock-memory "
                     f"--status-file {service.STATUS_FILE_PATH} --state-file {service.LEARNT_STATE_PATH}",
                     "LimitMEMLOCK=infinity", "RuntimeDirectory=susp-controller",
                     "StateDirectory=susp-controller"):
        assert expected in lines, expected
    # The unit's command line is one the runner accepts, and it rotates and locks memory.
    exec_start = next(line for line in lines if line.startswith("ExecStart="))
    argv = shlex.split(exec_start.split("=", 1)[1])
    parsed = runner.build_parser().parse_args(argv[argv.index("run") + 1:])
    assert parsed.log_rotate_bytes == service.DEFAULT_SERVICE_ROTATE_BYTES and parsed.lock_memory
    assert parsed.status_file == service.STATUS_FILE_PATH
    assert parsed.state_file == service.LEARNT_STATE_PATH
    # The service runs the clock trigger unless told otherwise; the sensor trigger on request.
    assert parsed.trigger == service.SERVICE_TRIGGER == "clock"
    sensor_unit = service.render_unit(cfg, config_path=user, trigger="sensor")
    sensor_start = next(line for line in sensor_unit.splitlines() if line.startswith("ExecStart="))
    sensor_argv = shlex.split(sensor_start.split("=", 1)[1])
    assert runner.build_parser().parse_args(sensor_argv[sensor_argv.index("run") + 1:]).trigger == "sensor"
    with pytest.raises(ValueError):
        service.render_unit(cfg, config_path=user, trigger="lockstep")
    # A configuration that rotates on its own is left to do so.
    rotating = tmp_path / "rotating.toml"
    rotating.write_text(user.read_text() + "[logging]\nrotate_max_bytes = 1000000\n")
    text = service.render_unit(load_config(rotating), config_path=rotating)
    assert "--log-rotate-bytes" not in text and "--lock-memory" in text
    with pytest.raises(ValueError):
        service.render_unit(cfg, config_path=user, watchdog_s=0.05)

    unit_dir = tmp_path / "units"
    assert service.main(["install", "--config", str(user), "--unit-dir", str(unit_dir)]) == 0
    installed = (unit_dir / service.UNIT_NAME).read_text()
    assert "--listen-only" not in installed and "LimitRTPRIO=60" in installed
    assert " --trigger clock " in installed
    assert service.main(["install", "--config", str(user), "--unit-dir", str(unit_dir),
                         "--listen-only"]) == 0
    assert (unit_dir / (service.UNIT_NAME + ".previous")).read_text() == installed
    assert service.main(["install", "--config", str(user), "--unit-dir", str(unit_dir),
                         "--trigger", "sensor"]) == 0
    assert " --trigger sensor " in (unit_dir / service.UNIT_NAME).read_text()
    with pytest.raises(ConfigError):                   # no unit pointing to nothing
        service.main(["install", "--config", str(tmp_path / "missing.toml"),
                      "--unit-dir", str(tmp_path / "other")])


@pytest.mark.parametrize("interface", service.NON_VEHICLE_INTERFACES)
def test_install_refuses_a_bus_that_reaches_no_vehicle_and_print_warns(tmp_path, capsys, interface):
    user = tmp_path / "bench.toml"
    user.write_text(f'[bus]\ninterface = "{interface}"\nchannel = "vcan0"\n')
    unit_dir = tmp_path / "units"
    assert service.main(["install", "--config", str(user), "--unit-dir", str(unit_dir)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "[bus]" in err and interface in err
    assert not unit_dir.exists()                       # nothing written
    assert service.main(["print", "--config", str(user)]) == 0
    captured = capsys.readouterr()
    assert "warning" in captured.err and "[bus]" in captured.err
    assert captured.out.startswith("# systemd unit")   # the unit still prints, for inspection


def test_service_defaults_to_a_real_time_priority_and_a_pinned_core(tmp_path):
    user = tmp_path / "vehicle.toml"
    user.write_text('[bus]\ninterface = "socketcan"\nchannel = "can0"\n')
    cfg = load_config(user)
    assert cfg.runtime.realtime_priority == 0 and cfg.runtime.cpu_affinity == ()
    lines = set(service.render_unit(cfg, config_path=user, service_cpu=3).splitlines())
    priority = service.SERVICE_REALTIME_PRIORITY
    assert 0 < priority < 99
    for expected in ("CPUSchedulingPolicy=fifo", f"CPUSchedulingPriority={priority}",
                     f"LimitRTPRIO={priority}", "CPUAffinity=3"):
        assert expected in lines, expected
    # the default core is one this process may run on
    assert service.default_service_cpu() in os.sched_getaffinity(0)
    # the configuration's own values win, and the runner (not systemd) sets the priority then
    own = tmp_path / "own.toml"
    own.write_text(user.read_text() + "[runtime]\nrealtime_priority = 70\ncpu_affinity = [1]\n")
    lines = set(service.render_unit(load_config(own), config_path=own, service_cpu=3).splitlines())
    assert "LimitRTPRIO=70" in lines and "CPUAffinity=1" in lines
    assert not any(line.startswith("CPUSchedulingPolicy=") for line in lines)


# ------------------------------------------------------------------------------------------
# bus state polling
# ------------------------------------------------------------------------------------------
class _StateBus:
    def __init__(self, state):
        self.state = state


def test_bus_state_error_is_a_bus_error_polled_at_a_low_rate(config):
    r = _runner(config, f"deploy-{uuid.uuid4().hex}", listen_only=False)
    trigger = FrameTrigger(r.core, PERIOD)
    for t, frame_id, data in sensor_frames(1.0, t0=0.0):
        trigger.feed(frame_id, data, t)
    assert r.core.state.name == "ACTIVE"
    r.bus = _StateBus(can.BusState.ACTIVE)
    r.poll_bus_state(100.0)
    assert r.bus_state_errors == 0
    r.bus = _StateBus(can.BusState.ERROR)
    r.poll_bus_state(100.0 + runner.BUS_STATE_POLL_S / 2)   # not yet due: not asked
    assert r.bus_state_errors == 0
    r.poll_bus_state(100.0 + runner.BUS_STATE_POLL_S)
    assert r.bus_state_errors == 1 and sum(r.core.stats.bus_errors.values()) == 1
    r.core.cycle(trigger.next_cycle_time)
    assert r.core.state.name == "SAFE" and "bus state ERROR" in r.core.transitions[-1].cause


class _StatelessBus:
    """A backend whose adapter cannot be asked for its state."""
    def __init__(self):
        self.asked = 0

    @property
    def state(self):
        self.asked += 1
        raise can.CanOperationError("status query failed")


def test_a_backend_that_cannot_report_its_state_is_asked_once_and_is_no_bus_error(config):
    r = _runner(config, f"deploy-{uuid.uuid4().hex}", listen_only=False)
    bus = _StatelessBus()
    r.bus = bus
    for k in range(3):
        r.poll_bus_state(100.0 + k * runner.BUS_STATE_POLL_S)
    assert bus.asked == 1
    assert r.bus_state_errors == 0 and not r.core.stats.bus_errors

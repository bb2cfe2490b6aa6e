"""python-can's own bus arguments (-i/-c/-b/--fd/--data-bitrate/--bus-kwargs) on every command that
opens a bus, and the TOML [bus] table, reaching real python-can buses.

The udp_multicast ``port`` keyword makes the check observable across processes: a bus opened
with ``--bus-kwargs port=P`` (or ``[bus.kwargs] port = P``) talks on port P only, so a listener on
P hears it and one on python-can's default port hears nothing."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from bus_support import multicast_usable, private_multicast_group
from firmware_py.bus import set_receive_buffer
from firmware_py.codec import SUSP_STATUS

ROOT = Path(__file__).resolve().parents[1]
BUS_FLAGS = ("-i", "--interface", "-c", "--channel", "-b", "--bitrate", "--fd", "--data-bitrate",
             "--bus-kwargs")


def _env(**extra) -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", **extra)


def _port() -> int:
    return 40000 + os.getpid() % 20000


@pytest.fixture(scope="module")
def group():
    name = private_multicast_group(87)
    reason = multicast_usable(name)
    if reason:
        pytest.skip(reason)
    return name


class Sniffer(threading.Thread):
    """Counts the frames of one udp_multicast group and port (None: python-can's default)."""

    def __init__(self, group: str, port: int | None):
        super().__init__(daemon=True)
        kwargs = {} if port is None else {"port": port}
        self.bus = can.Bus(interface="udp_multicast", channel=group, receive_own_messages=False, **kwargs)
        set_receive_buffer(self.bus, 0)     # this group only (a wildcard bind hears every group)
        self.ids: list[int] = []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.ids.append(msg.arbitration_id)

    def stop(self) -> list[int]:
        self.done.set()
        self.join(timeout=5)
        self.bus.shutdown()
        return self.ids


@pytest.mark.parametrize("argv", [
    ("-m", "firmware_py", "run"), ("-m", "firmware_py", "monitor"), ("-m", "hil", "run"),
    ("-m", "plant_sim", "run")])
def test_every_bus_command_takes_python_cans_bus_arguments(argv):
    proc = subprocess.run([sys.executable, *argv, "-h"], capture_output=True, text=True, env=_env(),
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    words = set(proc.stdout.replace(",", " ").split())
    assert set(BUS_FLAGS) <= words, set(BUS_FLAGS) - words
    assert "--bus" not in words or argv[1] == "hil"       # the HIL's old spelling, hidden in help
    for interface in ("pcan", "kvaser", "vector", "slcan", "gs_usb", "socketcan"):
        assert interface in proc.stdout
    # -c is the channel, never --config
    assert not any(line.strip().startswith("-c") and "config" in line.split("  ")[0]
                   for line in proc.stdout.splitlines())


@pytest.mark.parametrize("where", ["command line", "configuration file"])
def test_bus_keyword_arguments_reach_the_controllers_bus(group, tmp_path, where):
    port = _port() + (where == "configuration file")
    if where == "command line":
        bus_args = ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]
    else:
        config = tmp_path / "bus.toml"
        config.write_text(f'[bus]\ninterface = "udp_multicast"\nchannel = "{group}"\n\n'
                          f'[bus.kwargs]\nport = {port}\n')
        bus_args = ["--config", str(config)]
    on_port, on_default = Sniffer(group, port), Sniffer(group, None)
    on_port.start()
    on_default.start()
    try:
        proc = subprocess.run([sys.executable, "-m", "firmware_py", "run", *bus_args, "--duration", "1", "-q"],
                              capture_output=True, text=True, env=_env(), cwd=tmp_path, timeout=120)
        time.sleep(0.2)
    finally:
        heard, heard_default = on_port.stop(), on_default.stop()
    assert proc.returncode == 0, proc.stderr
    assert SUSP_STATUS in heard
    assert SUSP_STATUS not in heard_default


def test_hil_gives_plant_controller_and_listener_the_same_bus_arguments(group, tmp_path):
    port = _port() + 2
    on_default = Sniffer(group, None)
    on_default.start()
    try:
        proc = subprocess.run([sys.executable, "-m", "hil", "run", "-i", "udp_multicast", "-c", group,
                               "--bus-kwargs", f"port={port}", "--controller", "sky-ra", "--track", "bump-sym",
                               "--duration", "0.3", "--out", str(tmp_path)],
                              capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=600)
    finally:
        heard_default = on_default.stop()
    assert proc.returncode == 0, proc.stderr
    processes = json.loads((tmp_path / "metrics.json").read_text())["processes"]
    plant = processes["plant"]
    # the controller answered every set on that port, and this process's listener heard the plant
    assert plant["damper_cmd_accepted"] == plant["cycles"] > 0 and plant["command_timeouts"] == 0
    assert processes["frames_logged"] >= plant["sensor_frames_sent"]
    assert heard_default == []                                  # nothing on the default port


def test_deprecated_bus_flag_still_selects_the_interface_with_a_warning(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hil", "run", "--bus", "socketcan", "--channel", "nosuchcan9",
                           "--controller", "passive", "--track", "iso-smooth", "--duration", "0.5",
                           "--out", str(tmp_path)], capture_output=True, text=True, env=_env(), cwd=ROOT,
                          timeout=120)
    assert proc.returncode == 3
    assert "--bus is deprecated: give --interface" in proc.stderr
    assert "socketcan:nosuchcan9" in proc.stderr and "Traceback" not in proc.stderr


def test_virtual_bus_keyword_arguments_reach_the_bus_in_process():
    import argparse

    from firmware_py.bus import add_bus_arguments, bus_spec_from_args, open_bus
    from firmware_py.config import load_config

    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    channel = f"busargs-{os.getpid()}"
    args = parser.parse_args(["-i", "virtual", "-c", channel, "--bus-kwargs", "receive_own_messages=True"])
    bus = open_bus(bus_spec_from_args(load_config(), args))
    try:
        bus.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
        echoed = bus.recv(timeout=1.0)         # only a bus opened with receive_own_messages hears itself
        assert echoed is not None and echoed.arbitration_id == 0x321
    finally:
        bus.shutdown()
    args = parser.parse_args(["-i", "virtual", "-c", channel])
    bus = open_bus(bus_spec_from_args(load_config(), args))
    try:
        bus.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
        assert bus.recv(timeout=0.2) is None
    finally:
        bus.shutdown()


def test_the_in_process_virtual_hil_says_it_ignores_adapter_arguments(tmp_path, capsys):
    from hil.__main__ import main
    assert main(["run", "-i", "virtual", "-b", "250000", "--bus-kwargs", "serial=1", "--controller", "passive",
                 "--track", "bump-sym", "--duration", "0.2", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "warning: --bitrate, --bus-kwargs: the in-process virtual run" in err

"""bus.py: where the bus spec comes from, opening errors, receive buffer sizing, drop counters."""
from __future__ import annotations

import socket
from pathlib import Path

import can
import pytest

from firmware_py import bus as busmod
from firmware_py.bus import (BusOpenError, BusSpec, bus_socket, drop_delta, open_bus,
                             read_drop_counters, resolve_bus_spec, set_receive_buffer)
from firmware_py.config import load_config


@pytest.fixture
def clean_python_can_config(monkeypatch, tmp_path):
    """No python-can configuration at all: empty can.rc, no CAN_* variables, an empty HOME."""
    monkeypatch.setattr(can, "rc", {})
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(tmp_path)
    return home


def _pc_config():
    """[bus] names no interface (the shipped default): python-can's configuration decides."""
    return load_config(overrides={"bus": {"channel": "tomlchan", "bitrate": 250000}})


def test_command_line_wins_over_every_configuration(clean_python_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    spec = resolve_bus_spec(_pc_config(), "virtual", "clichan")
    assert (spec.interface, spec.channel, spec.source) == ("virtual", "clichan", "command line")
    assert spec.kwargs == {"bitrate": 250000}
    # --interface alone keeps the TOML channel
    assert resolve_bus_spec(_pc_config(), "virtual").channel == "tomlchan"


def test_command_line_bus_options_stand_over_the_toml_ones(clean_python_can_config):
    config = load_config(overrides={"bus": {"interface": "virtual", "fd": True, "data_bitrate": 2_000_000,
                                            "kwargs": {"serial": 7, "app_name": "toml"}}})
    spec = resolve_bus_spec(config, bitrate=125000, bus_kwargs={"app_name": "cli", "preserve_timestamps": True})
    assert spec.source == "configuration file"
    assert spec.kwargs == {"bitrate": 125000, "fd": True, "data_bitrate": 2_000_000, "serial": 7,
                           "app_name": "cli", "preserve_timestamps": True}


def test_environment_variables_are_used_when_no_interface_is_configured(clean_python_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envchan")
    spec = resolve_bus_spec(_pc_config())
    assert (spec.interface, spec.channel, spec.source) == ("virtual", "envchan",
                                                           "python-can configuration")
    assert spec.kwargs["bitrate"] == 250000      # not named by python-can: the TOML's
    assert spec.describe() == "virtual:envchan (from python-can configuration)"
    # --channel alone still beats python-can's channel
    assert resolve_bus_spec(_pc_config(), channel="clichan").channel == "clichan"


@pytest.mark.parametrize("section", ["default", "susp-controller"])
def test_can_rc_in_home_is_read_and_its_extra_keys_pass_through(clean_python_can_config, section):
    (clean_python_can_config / ".canrc").write_text(
        f"[{section}]\ninterface = virtual\nchannel = rcchan\nbitrate = 125000\nreceive_own_messages = True\n")
    spec = resolve_bus_spec(_pc_config())
    assert (spec.interface, spec.channel) == ("virtual", "rcchan")
    assert spec.kwargs["bitrate"] == 125000 and spec.kwargs["receive_own_messages"] is True


def test_python_can_config_without_a_channel_falls_back_to_the_toml(clean_python_can_config, monkeypatch):
    monkeypatch.setattr(can, "rc", {"interface": "virtual"})
    spec = resolve_bus_spec(_pc_config())
    assert (spec.interface, spec.channel) == ("virtual", "tomlchan")


def test_python_can_config_is_not_read_when_the_toml_names_an_interface(clean_python_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    spec = resolve_bus_spec(load_config(overrides={"bus": {"interface": "virtual", "channel": "vcan0"}}))
    assert (spec.interface, spec.channel, spec.source) == ("virtual", "vcan0", "configuration file")


@pytest.mark.parametrize("interface, message", [(None, "no CAN interface given: give -i/--interface"),
                                                ("nosuchbackend", "python-can configuration .* is unusable")])
def test_unusable_python_can_config_is_one_configuration_error(clean_python_can_config, monkeypatch,
                                                               interface, message):
    from firmware_py.config import ConfigError
    if interface:
        monkeypatch.setenv("CAN_INTERFACE", interface)
    with pytest.raises(ConfigError, match=message):
        resolve_bus_spec(_pc_config())


def test_bus_argv_gives_a_child_process_the_same_bus():
    import argparse
    parser = argparse.ArgumentParser()
    busmod.add_bus_arguments(parser)
    options = {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 250000, "fd": True,
               "data_bitrate": 2000000, "bus_kwargs": {"auto_reset": True, "n": 3, "x": 0.5, "name": "a"}}
    assert busmod.bus_options(parser.parse_args(busmod.bus_argv(options))) == options
    timing = can.BitTiming(f_clock=8_000_000, brp=1, tseg1=5, tseg2=2, sjw=1)
    parsed = parser.parse_args(busmod.bus_argv({"interface": "kvaser", "timing": timing}))
    assert parsed.timing == timing and parsed.channel is None


def test_open_bus_errors_are_one_line_naming_the_bus():
    with pytest.raises(BusOpenError) as info:
        open_bus(BusSpec("nosuchbackend", "x", "test"))
    assert str(info.value).startswith("cannot open CAN bus nosuchbackend:x (from test):")
    assert "\n" not in str(info.value)


def test_open_bus_passes_the_options_and_overrides(tmp_path):
    bus = open_bus(BusSpec("virtual", "cov-open", "test", {"bitrate": 500000}),
                   receive_own_messages=True)
    try:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        echoed = bus.recv(timeout=1.0)
        assert echoed is not None and echoed.arbitration_id == 0x123
        assert bus_socket(bus) is None                 # a virtual bus has no OS socket
        assert set_receive_buffer(bus, 1 << 20) == (None, None)
    finally:
        bus.shutdown()


# ------------------------------------------------------------------------------------------
# receive buffer
# ------------------------------------------------------------------------------------------
class ScriptedSocket(socket.socket):
    """A real UDP socket whose setsockopt fails for the options named in ``refuse``."""

    def __init__(self, refuse=(), report=None):
        super().__init__(socket.AF_INET, socket.SOCK_DGRAM)
        self.refuse = set(refuse)
        self.report = report
        self.calls = []

    def setsockopt(self, level, option, value, *rest):
        self.calls.append((level, option, value))
        if option in self.refuse:
            raise OSError(1, "Operation not permitted")
        return super().setsockopt(level, option, value, *rest)

    def getsockopt(self, level, option, *rest):
        if self.report is not None and option == socket.SO_RCVBUF:
            return self.report
        return super().getsockopt(level, option, *rest)


class SocketBus:
    def __init__(self, sock):
        self.socket = sock


class MulticastBus:
    def __init__(self, sock):
        self._multicast = type("Multicast", (), {"_socket": sock})()


def test_forced_receive_buffer_is_granted_without_a_warning():
    with ScriptedSocket(report=2 * 65536) as sock:
        granted, warning = set_receive_buffer(SocketBus(sock), 65536)
    assert (granted, warning) == (2 * 65536, None)
    assert (socket.SOL_SOCKET, busmod.SO_RCVBUFFORCE, 65536) in sock.calls
    # an IPv4 socket is restricted to its own multicast group first
    assert sock.calls[0] == (socket.IPPROTO_IP, busmod.IP_MULTICAST_ALL, 0)


def test_without_force_the_capped_buffer_is_reported(caplog):
    with ScriptedSocket(refuse={busmod.SO_RCVBUFFORCE}, report=4096) as sock:
        granted, warning = set_receive_buffer(MulticastBus(sock), 1 << 20)
    assert granted == 4096
    assert "limited to 4096 bytes (asked 1048576)" in warning and "rmem_max" in warning
    assert (socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20) in sock.calls
    assert warning in caplog.text


def test_a_refused_buffer_is_reported_as_not_set():
    with ScriptedSocket(refuse={busmod.SO_RCVBUFFORCE, socket.SO_RCVBUF}) as sock:
        granted, warning = set_receive_buffer(SocketBus(sock), 1 << 20)
    assert granted > 0
    assert warning.startswith("receive buffer of 1048576 bytes not set:")


def test_a_refused_multicast_restriction_is_only_a_warning(caplog):
    with ScriptedSocket(refuse={busmod.IP_MULTICAST_ALL}, report=1 << 21) as sock:
        granted, warning = set_receive_buffer(SocketBus(sock), 1 << 20)
    assert (granted, warning) == (1 << 21, None)
    assert "cannot restrict the multicast socket to its own group" in caplog.text


def test_zero_bytes_leaves_the_buffer_alone():
    with ScriptedSocket() as sock:
        assert set_receive_buffer(SocketBus(sock), 0) == (None, None)
    assert all(option != socket.SO_RCVBUF for _, option, _ in sock.calls)


def test_a_non_ip_socket_is_not_restricted():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    with a, b:
        granted, _ = set_receive_buffer(SocketBus(a), 65536)
    assert granted >= 65536


# ------------------------------------------------------------------------------------------
# drop counters
# ------------------------------------------------------------------------------------------
def test_socketcan_drop_counters_come_from_sysfs(monkeypatch, tmp_path):
    stats = tmp_path / "net" / "can7" / "statistics"
    stats.mkdir(parents=True)
    (stats / "rx_dropped").write_text("5\n")
    (stats / "rx_over_errors").write_text("not a number\n")
    real_path = Path

    def fake_path(value, *more):
        if value == "/sys/class/net":
            return real_path(tmp_path / "net")
        return real_path(value, *more)

    monkeypatch.setattr(busmod, "Path", fake_path)
    assert read_drop_counters("socketcan", "can7") == {"rx_dropped": 5}
    assert read_drop_counters("socketcan", "nosuch") is None


def test_udp_multicast_drop_counter_is_the_systemwide_rcvbuf_errors(monkeypatch, tmp_path):
    snmp = tmp_path / "snmp"
    snmp.write_text("Ip: Forwarding\nIp: 1\nUdp: InDatagrams RcvbufErrors SndbufErrors\nUdp: 10 42 0\n")
    real_path = Path
    monkeypatch.setattr(busmod, "Path", lambda value, *more: real_path(
        snmp if value == "/proc/net/snmp" else value, *more))
    assert read_drop_counters("udp_multicast", "239.0.0.1") == {"udp_rcvbuf_errors_systemwide": 42}
    snmp.write_text("Udp: InDatagrams\nUdp: 10\n")
    assert read_drop_counters("udp_multicast", "239.0.0.1") is None
    snmp.unlink()
    assert read_drop_counters("udp_multicast", "239.0.0.1") is None


def test_virtual_bus_has_no_drop_counters_and_deltas_need_both_ends():
    assert read_drop_counters("virtual", "vcan0") is None
    assert drop_delta(None, {"a": 1}) is None and drop_delta({"a": 1}, None) is None
    assert drop_delta({"a": 1}, {"a": 4, "b": 2}) == {"a": 3, "b": 2}

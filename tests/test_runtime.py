"""ControllerCore over a python-can virtual bus, with the installed control law where present."""
from __future__ import annotations

import importlib.util
import uuid

import can
import pytest

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, E2EReceiver, FrameDecoder
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState, ControlMode
from test_runtime_support import PERIOD_S, SensorStream, make_config, run_cycles

HAVE_LAW = importlib.util.find_spec("firmware_py.control.law") is not None


def _send_all(bus, results):
    for _, frames in results:
        for frame_id, data in frames:
            bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))


def test_100_cycles_in_give_exactly_100_commands_and_statuses_out_all_e2e_valid():
    channel = f"runtime-test-{uuid.uuid4().hex}"
    sensors = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    ecu = can.Bus(interface="virtual", channel=channel)
    try:
        core = ControllerCore(make_config())
        trigger = FrameTrigger(core, PERIOD_S)
        stream = SensorStream(seed=8)
        for k in range(100):
            for frame_id, data, t in stream.frames(k):
                sensors.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                                         timestamp=t))
            while (msg := ecu.recv(timeout=0)) is not None:
                _send_all(ecu, trigger.feed_message(msg))
        _send_all(ecu, trigger.advance_to(100 * PERIOD_S))   # the cycle that sees frames of k = 99
        received = []
        while (msg := sensors.recv(timeout=0)) is not None:
            received.append(msg)
    finally:
        sensors.shutdown()
        ecu.shutdown()
    ids = [m.arbitration_id for m in received]
    assert ids.count(DAMPER_CMD) == 100 and ids.count(SUSP_STATUS) == 100
    assert ids[:2] == [DAMPER_CMD, SUSP_STATUS]           # command first in every cycle
    receiver = E2EReceiver()
    assert all(receiver.check(m.arbitration_id, bytes(m.data)).accepted for m in received)
    assert receiver.counters[DAMPER_CMD].ok == 100
    assert core.state == ControllerState.ACTIVE
    assert core.stats.cycles == 100


@pytest.mark.skipif(not HAVE_LAW, reason="control law (firmware_py/control/law.py) not installed")
def test_installed_law_controls_in_active_and_fail_safe_on_shutdown():
    cfg = make_config()
    core = ControllerCore(cfg, ControlMode.SKYHOOK_RA)
    assert core.control_law is not None, core.law_unavailable_reason
    trigger, stream = FrameTrigger(core, PERIOD_S), SensorStream(seed=9)
    results = run_cycles(trigger, stream, 0, 120)
    decoder = FrameDecoder()
    commands = [decoder.decode(*frames[0]) for _, frames in results]
    fail_safe = cfg.damper.fail_safe_current_A
    assert core.state == ControllerState.ACTIVE and core.active_mode == ControlMode.SKYHOOK_RA
    assert any(abs(c["Current_FL"] - fail_safe) > 0.01 for c in commands[-50:])
    assert core.last_output is not None and core.last_output.kinematics_ok
    cmd, status = core.safe_frames(1.3)
    assert all(v == pytest.approx(fail_safe) for k, v in decoder.decode(*cmd).items() if k.startswith("Current"))
    assert decoder.decode(*status)["State"] == ControllerState.SAFE
    assert core.transitions[-1].cause == "shutdown"


def test_bus_precedence_cli_then_toml_then_python_can_config(monkeypatch):
    from firmware_py.bus import resolve_bus_spec
    from firmware_py.config import load_config
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "239.1.2.3")
    toml = load_config(overrides={"bus": {"interface": "virtual", "channel": "vcan0"}})
    assert (resolve_bus_spec(toml).interface, resolve_bus_spec(toml).channel) == ("virtual", "vcan0")
    pc = load_config()     # [bus] interface = "": python-can's configuration names the bus
    spec = resolve_bus_spec(pc)
    assert (spec.interface, spec.channel, spec.source) == ("udp_multicast", "239.1.2.3", "python-can configuration")
    spec = resolve_bus_spec(pc, interface="virtual", channel="cli0")
    assert (spec.interface, spec.channel, spec.source) == ("virtual", "cli0", "command line")
    assert resolve_bus_spec(pc, channel="cli1").channel == "cli1"


def test_receive_buffer_is_requested_on_the_socket():
    from firmware_py.bus import BusOpenError, open_bus, resolve_bus_spec, set_receive_buffer
    cfg = make_config()
    spec = resolve_bus_spec(cfg, interface="udp_multicast", channel="239.74.163.9")
    try:
        bus = open_bus(spec)
    except BusOpenError as exc:   # no multicast route on this machine
        pytest.skip(f"udp_multicast unavailable here: {exc}")
    try:
        granted, warning = set_receive_buffer(bus, 1 << 20)
        assert granted is not None and (granted >= 1 << 20 or warning)
    finally:
        bus.shutdown()
    virtual = open_bus(resolve_bus_spec(cfg, interface="virtual", channel=uuid.uuid4().hex))
    try:
        assert set_receive_buffer(virtual, 1 << 20) == (None, None)   # no socket to size
    finally:
        virtual.shutdown()

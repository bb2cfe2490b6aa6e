"""Acceptance filters: the controller's bus passes only the frames the controller receives.

On socketcan python-can installs ``can_filters`` in the kernel; on the virtual bus used here it
applies the same filters in software inside the public ``recv``, so a bus opened by the
product's factory shows which frames reach the controller. ``--log-all`` opens the bus
without filters and the frame log gets every frame.
"""
from __future__ import annotations

import time
import uuid

import can
import cantools
import pytest

from firmware_py.bus import BusSpec, open_bus, receive_filters, with_receive_filters
from firmware_py.bus_session import BusSession, ReceiveQueue
from dbc import dbc_path
from firmware_py.config import load_config
from firmware_py.runner import build_parser

UNRELATED_ID = 0x7DF      # an OBD request: on every vehicle bus, never in the DBC


def dbc_received_ids() -> list[int]:
    """From the DBC file itself: every frame some node other than SUSP sends."""
    db = cantools.database.load_file(str(dbc_path()))
    return sorted(m.frame_id for m in db.messages if "SUSP" not in m.senders)


def dbc_sent_ids() -> list[int]:
    db = cantools.database.load_file(str(dbc_path()))
    return sorted(m.frame_id for m in db.messages if "SUSP" in m.senders)


def virtual_spec() -> BusSpec:
    return BusSpec("virtual", f"filters-{uuid.uuid4().hex}", "test")


def frames_for(ids) -> list[can.Message]:
    return [can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False) for i in ids]


def drain(bus: can.BusABC, timeout: float = 0.2) -> list[can.Message]:
    got = []
    while (msg := bus.recv(timeout=timeout)) is not None:
        got.append(msg)
    return got


def session_for(spec, *, log_path, log_all: bool) -> BusSession:
    config = load_config()
    return BusSession(spec, config, ReceiveQueue(lambda msg: msg.timestamp), bus_factory=open_bus,
                      log_path=str(log_path), log_all=log_all)


def test_the_filters_are_the_dbc_received_ids_exactly():
    ids = dbc_received_ids()
    assert ids, "the DBC has frames the controller receives"
    session = session_for(virtual_spec(), log_path="unused.log", log_all=False)
    filters = session.receive_filters()
    assert [f["can_id"] for f in filters] == ids
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in filters)
    assert not set(dbc_sent_ids()) & {f["can_id"] for f in filters}
    assert session_for(virtual_spec(), log_path="unused.log", log_all=True).receive_filters() is None


def test_a_filtered_bus_drops_unrelated_own_and_extended_frames():
    spec = virtual_spec()
    ids = dbc_received_ids()
    with open_bus(with_receive_filters(spec, receive_filters(ids))) as bus, \
            can.Bus(interface="virtual", channel=spec.channel) as sender:
        traffic = frames_for([UNRELATED_ID, *dbc_sent_ids(), *ids])
        traffic.append(can.Message(arbitration_id=ids[0], data=bytes(8), is_extended_id=True))
        for msg in traffic:
            sender.send(msg)
        got = drain(bus)
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(i, False) for i in ids]


def test_without_filters_the_same_bus_passes_everything():
    spec = virtual_spec()
    with open_bus(with_receive_filters(spec, None)) as bus, \
            can.Bus(interface="virtual", channel=spec.channel) as sender:
        for msg in frames_for([UNRELATED_ID, *dbc_received_ids()]):
            sender.send(msg)
        got = drain(bus)
    assert [m.arbitration_id for m in got] == [UNRELATED_ID, *dbc_received_ids()]


def test_reopening_keeps_the_filters():
    spec = with_receive_filters(virtual_spec(), receive_filters([0x100]))
    spec = with_receive_filters(spec, receive_filters([0x101]))   # replaced, not stacked
    assert spec.kwargs["can_filters"] == receive_filters([0x101])
    assert "can_filters" not in with_receive_filters(spec, None).kwargs


def wait_for(predicate, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


@pytest.mark.parametrize("log_all", [False, True])
def test_the_frame_log_gets_every_frame_only_with_log_all(tmp_path, log_all):
    spec = virtual_spec()
    log_path = tmp_path / "frames.log"
    session = session_for(spec, log_path=log_path, log_all=log_all)
    session.open()
    session.start_receiving()
    ids = dbc_received_ids()
    try:
        with can.Bus(interface="virtual", channel=spec.channel) as sender:
            for msg in frames_for([UNRELATED_ID, *ids]):
                sender.send(msg)
            expected = len(ids) + (1 if log_all else 0)
            wait_for(lambda: session.frame_log.written >= expected)
    finally:
        session.close()
    logged = [m.arbitration_id for m in can.LogReader(str(log_path))]
    assert logged == ([UNRELATED_ID] if log_all else []) + ids


def test_the_runner_flag_reaches_the_session():
    from firmware_py.runner import Runner

    config = load_config()
    assert Runner(build_parser().parse_args(["--log-all"]), config).session.log_all is True
    assert Runner(build_parser().parse_args([]), config).session.log_all is False

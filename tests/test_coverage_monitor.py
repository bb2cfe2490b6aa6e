"""monitor.py: the model's bookkeeping of odd frames, the view's fault/invalid/stale renderings
and the CLI (one snapshot on a virtual bus; the live loop until Ctrl-C)."""
from __future__ import annotations

import threading
import time
import uuid

import can
import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect
from rich.console import Console

from firmware_py import __main__ as cli
from firmware_py import monitor
from firmware_py.codec import (DAMPER_CMD, IMU_ACCEL, STRUT_POS, SUSP_MODE_REQ, SUSP_STATUS,
                               E2EStatus, FrameEncoder, load_database)
from firmware_py.monitor import MonitorState, render


def _text(state: MonitorState) -> str:
    console = Console(width=160, record=True, color_system=None)
    console.print(render(state))
    return console.export_text()


def _msg(frame_id, data, t, **kw):
    return can.Message(arbitration_id=frame_id, data=data, timestamp=t, is_extended_id=False, **kw)


def _status(encoder, state=1, mode=2, **flags):
    signals = {"State": state, "ActiveMode": mode, "FaultStrutTimeout": 0, "FaultImuTimeout": 0,
               "FaultE2E": 0, "FaultRange": 0, "FaultOverrun": 0, "FaultBusError": 0,
               "FaultKinematics": 0, "OverrunCount": 0, "CycleLatenessMax": 0.3}
    signals.update(flags)
    return encoder.encode("SUSP_STATUS", signals)[1]


def _raw_status(state_raw: int, counter: int) -> bytes:
    """A SUSP_STATUS with a State outside the DBC value table (3 bits hold up to 7), protected."""
    data = bytearray(8)
    data[1] = counter & 0x0F
    data[2] = state_raw & 0x7 | (2 << 3)
    e2e_p01_protect(data, SUSP_STATUS, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    return bytes(data)


def test_error_remote_extended_and_unknown_frames_are_counted_apart():
    state = MonitorState()
    state.on_message(can.Message(is_error_frame=True, timestamp=1.0))
    state.on_message(can.Message(arbitration_id=STRUT_POS, is_remote_frame=True, is_extended_id=False,
                                 timestamp=1.1))
    state.on_message(can.Message(arbitration_id=STRUT_POS, is_extended_id=True, data=b"\0" * 8,
                                 timestamp=1.2))
    state.on_message(_msg(0x7AB, b"\0", 1.3))
    assert (state.total, state.error_frames, state.remote_frames) == (4, 1, 1)
    assert state.unknown == {STRUT_POS: 1, 0x7AB: 1}
    assert state.frames[STRUT_POS].count == 0
    text = _text(state)
    assert "unknown IDs: 2 frames (0x110, 0x7AB)" in text or "unknown IDs: 2 frames (0x7AB, 0x110)" in text
    assert "error frames: 1" in text and "remote: 1" in text
    assert "no SUSP_STATUS received" in text
    assert "absent (default mode applies)" in text


def test_rejected_frames_are_counted_per_verdict_and_keep_no_signals():
    encoder = FrameEncoder()
    state = MonitorState()
    _, good = encoder.encode("SUSP_MODE_REQ", {"ModeReq": 1})
    state.on_message(_msg(SUSP_MODE_REQ, good, 1.0))
    state.on_message(_msg(SUSP_MODE_REQ, good, 1.1))                 # repeated counter
    state.on_message(_msg(SUSP_MODE_REQ, bytes([good[0] ^ 0xFF]) + good[1:], 1.2))
    state.on_message(_msg(SUSP_MODE_REQ, good[:4], 1.3))
    stats = state.frames[SUSP_MODE_REQ]
    assert stats.count == 4 and stats.accepted == 1
    assert stats.rejected == {E2EStatus.REPEATED: 1, E2EStatus.WRONG_CRC: 1, E2EStatus.WRONG_LENGTH: 1}
    assert stats.last_status == E2EStatus.WRONG_LENGTH
    text = _text(state)
    assert "1 / 0 / 1 / 1" in text          # crc / seq / rep / len
    assert "sky-cg" in text


def test_status_transitions_name_the_active_faults_and_track_lateness():
    encoder = FrameEncoder()
    state = MonitorState(title="test")
    state.on_message(_msg(SUSP_STATUS, _status(encoder, state=1, CycleLatenessMax=0.4), 10.0))
    state.on_message(_msg(SUSP_STATUS, _status(encoder, state=3, FaultImuTimeout=1, FaultE2E=1,
                                               OverrunCount=4, CycleLatenessMax=7.5), 10.01))
    state.on_message(_msg(SUSP_STATUS, _status(encoder, state=3, mode=9), 10.02))
    assert state.last_state.name == "SAFE"
    assert state.transitions[-1][1:] == (monitor.ControllerState.ACTIVE, monitor.ControllerState.SAFE,
                                         ["ImuTimeout", "E2E"])
    assert state.worst_lateness_ms == pytest.approx(7.5)
    text = _text(state)
    assert "ACTIVE → SAFE  (ImuTimeout, E2E)" in text
    assert "active mode" in text and " 9" in text          # an undefined ActiveMode is shown raw
    assert "worst seen 7.50 ms" in text


def test_status_with_an_undefined_state_is_shown_but_not_a_transition():
    state = MonitorState()
    state.on_message(_msg(SUSP_STATUS, _raw_status(6, 0), 5.0))
    assert state.frames[SUSP_STATUS].accepted == 1
    assert state.last_state is None and not state.transitions
    assert "6 ?" in _text(state)


def test_invalid_and_stale_inputs_render_dim_or_flagged():
    encoder = FrameEncoder()
    state = MonitorState()
    state.on_message(_msg(SUSP_MODE_REQ, encoder.encode("SUSP_MODE_REQ", {"ModeReq": 9})[1], 1.0))
    state.on_message(_msg(IMU_ACCEL, encoder.encode("IMU_ACCEL", {"AccelX": 0.1, "AccelY": -0.2,
                                                                  "AccelZ": 9.81})[1], 1.0))
    assert "9 INVALID" in _text(state)
    cycle = state.frames[IMU_ACCEL].cycle_s
    assert not state.stale(IMU_ACCEL)
    state.tick(1.0 + monitor.STALE_CYCLES * cycle + 1e-3)
    assert state.stale(IMU_ACCEL)
    assert state.rate_hz(IMU_ACCEL) > 0            # still inside the one-second window
    state.tick(1.0 + monitor.RATE_WINDOW_S + 0.5)
    assert state.rate_hz(IMU_ACCEL) == 0.0 and state.age_s(IMU_ACCEL) == pytest.approx(1.5)
    assert state.age_s(STRUT_POS) is None and state.stale(STRUT_POS)


def test_silent_controller_marks_status_and_commands_stale():
    encoder = FrameEncoder()
    state = MonitorState()
    state.on_message(_msg(SUSP_STATUS, _status(encoder), 2.0))
    currents = {f"Current_{c}": 0.5 for c in ("FL", "FR", "RL", "RR")}
    state.on_message(_msg(DAMPER_CMD, encoder.encode("DAMPER_CMD", currents)[1], 2.0))
    assert "STALE" not in _text(state)
    state.tick(3.0)
    text = _text(state)
    assert "(stale: controller silent?)" in text
    assert "damper commands (SUSP → dampers) STALE" in text
    assert "0.500 A" in text


def test_bar_is_proportional_and_clamped():
    assert str(monitor._bar(2.0, 4.0, width=8)) == "████····"
    assert str(monitor._bar(9.0, 4.0, width=8)) == "█" * 8
    assert str(monitor._bar(-1.0, 4.0, width=8)) == "·" * 8
    assert str(monitor._bar(1.0, 0.0, width=4)) == "····"


def test_pump_feeds_every_frame_received_before_the_deadline():
    channel = f"cov-mon-{uuid.uuid4().hex[:8]}"
    encoder = FrameEncoder()
    with can.Bus(interface="virtual", channel=channel) as listener, \
            can.Bus(interface="virtual", channel=channel) as sender:
        for k in range(3):
            _, data = encoder.encode("SUSP_MODE_REQ", {"ModeReq": 2})
            sender.send(can.Message(arbitration_id=SUSP_MODE_REQ, data=data, is_extended_id=False))
        state = MonitorState()
        monitor._pump(listener, state, time.monotonic() + 0.2)
    assert state.frames[SUSP_MODE_REQ].accepted == 3


def test_once_prints_one_snapshot_of_the_bus(capsys):
    channel = f"cov-mon-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()

    def talk():
        encoder = FrameEncoder()
        with can.Bus(interface="virtual", channel=channel) as bus:
            while not stop.is_set():
                _, data = encoder.encode("SUSP_MODE_REQ", {"ModeReq": 1})
                bus.send(can.Message(arbitration_id=SUSP_MODE_REQ, data=data, is_extended_id=False))
                stop.wait(0.01)

    sender = threading.Thread(target=talk, daemon=True)
    sender.start()
    try:
        assert cli.main(["monitor", "--interface", "virtual", "--channel", channel, "--once",
                         "--duration", "0.3"]) == 0
    finally:
        stop.set()
        sender.join(timeout=2)
    out = capsys.readouterr().out
    assert f"susp-controller monitor — virtual:{channel}" in out
    assert "SUSP_MODE_REQ" in out and "sky-cg" in out


def test_live_view_redraws_until_interrupted(monkeypatch, capsys):
    pumps = []

    def pump(bus, state, until):
        pumps.append(until)
        if len(pumps) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(monitor, "_pump", pump)
    channel = f"cov-mon-{uuid.uuid4().hex[:8]}"
    assert cli.main(["monitor", "--interface", "virtual", "--channel", channel,
                     "--refresh-hz", "50"]) == 130
    assert len(pumps) == 3
    assert "no SUSP_STATUS received" in capsys.readouterr().out


def test_every_dbc_frame_has_a_row():
    text = _text(MonitorState())
    for msg in load_database().messages:
        assert f"0x{msg.frame_id:03X}" in text and msg.name in text

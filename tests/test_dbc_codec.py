"""The DBC against the CAN matrix, codec round trips at the range limits, E2E Profile 1."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

from firmware_py.codec import (COUNTER_MODULO, E2EReceiver, E2EStatus, FrameDecoder, FrameEncoder,
                               load_database, received_frame_ids, sent_frame_ids)

MATRIX = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "CAN_MATRIX.md"


def _number(text: str) -> float:
    return float(text.replace("−", "-").replace("±", "").strip())


def parse_matrix(text: str) -> dict[int, dict]:
    """{frame_id: {name, sender, cycle_ms, signals: {name: row}}} from the two frame tables."""
    frames: dict[int, dict] = {}
    current = None
    for line in text.splitlines():
        if not line.startswith("|") or line.startswith("|---") or "| ID |" in line:
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 11:
            continue
        fid, name, sender, cycle, signal, bit, length, typ, factor, unit, rng = cells
        if fid:
            current = frames[int(fid, 16)] = {"name": name, "sender": sender,
                                              "cycle_ms": int(cycle.split()[0]), "signals": {}}
        names = [s.strip() for s in signal.split(",")]
        bits = [int(b) for b in bit.split(",")]
        lengths = [int(n) for n in length.split(",")]
        for i, sig in enumerate(names):
            current["signals"][sig] = {"bit": bits[i], "len": lengths[i], "type": typ,
                                       "factor": float(factor), "unit": unit,
                                       "range": rng if len(names) == 1 else ""}
    return frames


@pytest.fixture(scope="module")
def matrix():
    if not MATRIX.exists():
        pytest.skip(f"CAN matrix not found at {MATRIX} (the shared reference is not checked out)")
    frames = parse_matrix(MATRIX.read_text("utf-8"))
    assert len(frames) == 6
    return frames


def test_dbc_matches_can_matrix(matrix):
    db = load_database()
    assert {m.frame_id for m in db.messages} == set(matrix)
    for fid, spec in matrix.items():
        msg = db.get_message_by_frame_id(fid)
        assert msg.name == spec["name"]
        assert msg.senders == [spec["sender"]]
        assert msg.cycle_time == spec["cycle_ms"]
        assert msg.length == 8 and not msg.is_extended_frame
        assert {s.name for s in msg.signals} == set(spec["signals"]), msg.name
        receiver = "VEH" if spec["sender"] == "SUSP" else "SUSP"
        for sig in msg.signals:
            row = spec["signals"][sig.name]
            where = f"{msg.name}.{sig.name}"
            assert (sig.start, sig.length) == (row["bit"], row["len"]), where
            assert sig.byte_order == "little_endian", where
            assert sig.is_signed == (row["type"] == "s"), where
            assert sig.scale == pytest.approx(row["factor"]) and sig.offset == 0, where
            assert (sig.unit or "") == row["unit"], where
            assert sig.receivers == [receiver], where
            rng = row["range"]
            tables = re.findall(r"(\d+) ([A-Z_]+)", rng)
            if tables:
                assert {int(v): n for v, n in tables} == {int(k): str(v) for k, v in sig.choices.items()}, where
            elif "…" in rng:
                lo, hi = rng.split("…")
                assert (sig.minimum, sig.maximum) == (pytest.approx(_number(lo)), pytest.approx(_number(hi))), where
            elif rng.startswith("±"):
                assert (sig.minimum, sig.maximum) == (pytest.approx(-_number(rng)), pytest.approx(_number(rng))), where
            elif rng == "as ModeReq":
                mode = db.get_message_by_name("SUSP_MODE_REQ").get_signal_by_name("ModeReq")
                assert sig.choices == mode.choices, where


def test_received_and_sent_ids():
    assert received_frame_ids() == {0x110, 0x120, 0x121, 0x140}
    assert sent_frame_ids() == {0x200, 0x210}


def _limits():
    for msg in load_database().messages:
        for edge in ("minimum", "maximum"):
            yield pytest.param(msg.name, edge, id=f"{msg.name}-{edge}")


@pytest.mark.parametrize("name, edge", list(_limits()))
def test_codec_round_trip_at_range_limits(name, edge):
    db = load_database()
    msg = db.get_message_by_name(name)
    values = {s.name: getattr(s, edge) for s in msg.signals if not s.name.startswith("E2E")}
    encoder, decoder, receiver = FrameEncoder(db), FrameDecoder(db), E2EReceiver()
    frame_id, data = encoder.encode(name, values)
    assert frame_id == msg.frame_id and len(data) == 8
    assert receiver.check(frame_id, data) is E2EStatus.INITIAL
    decoded = decoder.decode(frame_id, data)
    for sig in msg.signals:
        if sig.name in values:
            assert decoded[sig.name] == pytest.approx(values[sig.name], abs=sig.scale / 2), sig.name
    # Independent check with autosar-e2e itself: data ID = CAN ID, mode BOTH.
    assert e2e_p01_check(bytearray(data), frame_id, data_id_mode=E2E_P01_DATAID_BOTH)


def test_codec_refuses_values_outside_the_dbc_range():
    with pytest.raises(Exception):
        FrameEncoder().encode("DAMPER_CMD", {"Current_FL": 4.2, "Current_FR": 0, "Current_RL": 0, "Current_RR": 0})


def _damper(encoder, current=1.0):
    return encoder.encode("DAMPER_CMD", {f"Current_{c}": current for c in ("FL", "FR", "RL", "RR")})


def test_e2e_counter_wraps_14_to_0_and_every_step_is_accepted():
    encoder, receiver = FrameEncoder(), E2EReceiver()
    counters, statuses = [], []
    for _ in range(3 * COUNTER_MODULO + 2):
        fid, data = _damper(encoder)
        counters.append(data[1] & 0x0F)
        statuses.append(receiver.check(fid, data))
    assert counters[:16] == list(range(15)) + [0]
    assert 15 not in counters
    assert statuses[0] is E2EStatus.INITIAL and set(statuses[1:]) == {E2EStatus.OK}
    assert receiver.counters[fid].ok == len(counters)


def test_e2e_repeat_jump_crc_length_and_data_id():
    encoder, receiver = FrameEncoder(), E2EReceiver()
    frames = [_damper(encoder, 0.5 + 0.1 * i) for i in range(20)]
    fid = frames[0][0]
    assert receiver.check(*frames[0]) is E2EStatus.INITIAL
    assert receiver.check(*frames[1]) is E2EStatus.OK
    assert receiver.check(*frames[1]) is E2EStatus.REPEATED
    # 14 -> 3 across the wrap is a jump of 4 (frames 15, 16, 17... counters 0, 1, 2 skipped).
    for f in frames[2:15]:
        assert receiver.check(*f) is E2EStatus.OK
    assert frames[14][1][1] & 0x0F == 14
    assert receiver.check(*frames[18]) is E2EStatus.WRONG_SEQUENCE
    assert receiver.counters[fid].lost == 3
    assert receiver.check(*frames[19]) is E2EStatus.OK      # resynchronised
    _, data = _damper(encoder)
    corrupted = bytearray(data)
    corrupted[3] ^= 0x10
    assert receiver.check(fid, bytes(corrupted)) is E2EStatus.WRONG_CRC
    assert receiver.check(fid, data[:6]) is E2EStatus.WRONG_LENGTH
    # The data ID is the CAN ID: the same bytes under another ID fail the CRC.
    assert E2EReceiver().check(0x210, data) is E2EStatus.WRONG_CRC
    c = receiver.counters[fid]
    assert (c.repeated, c.wrong_sequence, c.wrong_crc, c.wrong_length) == (1, 1, 1, 1)


def test_e2e_corrupt_frame_costs_only_itself():
    """A frame discarded for its CRC or length must not also cost the next good one: the next
    counter is allowed to step over exactly the corrupt frames, no further."""
    encoder, receiver = FrameEncoder(), E2EReceiver()
    frames = [_damper(encoder, 0.1 * i) for i in range(8)]
    fid = frames[0][0]
    assert receiver.check(*frames[0]) is E2EStatus.INITIAL
    corrupted = bytearray(frames[1][1])
    corrupted[4] ^= 0x01
    assert receiver.check(fid, bytes(corrupted)) is E2EStatus.WRONG_CRC
    assert receiver.check(fid, frames[2][1][:5]) is E2EStatus.WRONG_LENGTH
    assert receiver.check(*frames[3]) is E2EStatus.OK        # steps over the two corrupt frames
    assert receiver.check(*frames[4]) is E2EStatus.OK
    assert receiver.check(*frames[6]) is E2EStatus.WRONG_SEQUENCE  # a real gap is still a jump
    c = receiver.counters[fid]
    assert (c.ok, c.wrong_crc, c.wrong_length, c.wrong_sequence, c.lost) == (3, 1, 1, 1, 1)

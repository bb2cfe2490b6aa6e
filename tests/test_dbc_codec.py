"""The DBC against the CAN matrix, codec round trips at the range limits, E2E Profile 1."""
from __future__ import annotations

import re
from pathlib import Path

import cantools
import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

from dbc import dbc_path

from firmware_py.codec import (COUNTER_MODULO, E2EReceiver, E2EStatus, FrameDecoder, FrameEncoder,
                               load_database, received_frame_ids, sent_frame_ids)

import os


def _find_matrix() -> Path:
    """$CAN_MATRIX, else shared/reference/CAN_MATRIX.md beside the checkout or any folder above it
    (a worktree may sit deeper than the main checkout)."""
    if os.environ.get("CAN_MATRIX"):
        return Path(os.environ["CAN_MATRIX"])
    candidates = [d / "shared" / "reference" / "CAN_MATRIX.md"
                  for d in Path(__file__).resolve().parents[1].parents]
    return next((c for c in candidates if c.exists()), candidates[0])


MATRIX = _find_matrix()


def _number(text: str) -> float:
    return float(text.replace("−", "-").replace("±", "").strip())


def ascii_unit(unit: str) -> str:
    """The matrix's unit as the DBC spells it: DBC files are 8-bit text read as ASCII or cp1252
    depending on the tool, so the DBC writes exponents in ASCII (m/s^2 for m/s²)."""
    return unit.replace("²", "^2").replace("³", "^3")


def test_dbc_is_ascii():
    raw = dbc_path().read_bytes()
    assert raw.isascii(), sorted({chr(b) for b in raw if b > 127})
    units = {sig.unit for msg in cantools.database.load_file(dbc_path()).messages for sig in msg.signals}
    assert "m/s^2" in units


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
                                       "factor": float(factor), "unit": ascii_unit(unit),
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


# ------------------------------------------------------------------------------------------
# The generated codecs against cantools, bit for bit
# ------------------------------------------------------------------------------------------
import math  # noqa: E402

import cantools  # noqa: E402
from cantools.database.errors import EncodeError  # noqa: E402
from e2e.p01 import e2e_p01_protect  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from firmware_py.codec import (COUNTER_SIGNAL, CRC_SIGNAL, SUSP_STATUS, MessageCodec,  # noqa: E402
                               message_codecs)

# A second database with what the project's DBC lacks: big-endian (Motorola) signals, signed
# big-endian, offsets, a value table on a scaled signal, a message shorter than 8 bytes.
SYNTHETIC_DBC = '''VERSION ""
BU_: A B
BO_ 100 MIXED: 8 A
 SG_ E2E_CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ E2E_Counter : 8|4@1+ (1,0) [0|14] "" B
 SG_ BigU : 23|10@0+ (0.5,-20) [-20|491.5] "" B
 SG_ BigS : 29|13@0- (0.25,3) [-1021|1026.75] "" B
 SG_ LittleS : 44|7@1- (2,1) [-127|127] "" B
 SG_ Level : 51|5@1+ (0.1,0) [0|2] "" B
 SG_ Wide : 63|6@0+ (1,0) [0|63] "" B
BO_ 101 SHORT: 3 A
 SG_ Motor : 7|12@0- (0.01,0) [-20.48|20.47] "" B
 SG_ Flag : 16|1@1+ (1,0) [0|1] "" B
VAL_ 100 Level 31 "Invalid" 30 "Init" ;
'''


def _databases():
    return [load_database(), cantools.database.load_string(SYNTHETIC_DBC, database_format="dbc",
                                                           strict=True)]


def _all_messages():
    for db in _databases():
        for msg in db.messages:
            yield pytest.param(msg, id=msg.name)


def test_every_message_gets_generated_code():
    for db in _databases():
        for frame_id, codec in message_codecs(db).items():
            assert codec.unsupported_reason is None, codec.name
            assert "def encode_values" in codec.source and codec.frame_id == frame_id


def _raw_range(sig):
    """The raw integers cantools accepts for ``sig`` (its DBC limits, within the bit field)."""
    lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    scale, offset = sig.scale, sig.offset
    if sig.minimum is not None:
        lo = max(lo, math.ceil((sig.minimum - offset) / scale - 1e-9))
    if sig.maximum is not None:
        hi = min(hi, math.floor((sig.maximum - offset) / scale + 1e-9))
    return lo, hi


def _cantools_encode(msg, values: dict, counter: int) -> bytes:
    signals = dict(values)
    names = {s.name for s in msg.signals}
    if CRC_SIGNAL in names:
        signals[CRC_SIGNAL] = 0
    if COUNTER_SIGNAL in names:
        signals[COUNTER_SIGNAL] = counter
    return msg.encode(signals, scaling=True, padding=False, strict=True)


@pytest.mark.parametrize("msg", list(_all_messages()))
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_generated_decode_equals_cantools(msg, data):
    codec = MessageCodec(msg)
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length + 2))
    raw = msg.decode(payload, decode_choices=False, scaling=False)
    assert codec.decode_raw(payload) == tuple(raw[n] for n in codec.signal_names)
    scaled = msg.decode(payload, decode_choices=False, scaling=True)
    mine = codec.decode(payload)
    assert list(mine.items()) == list(scaled.items())
    assert [type(v) for v in mine.values()] == [type(v) for v in scaled.values()]


@pytest.mark.parametrize("msg", list(_all_messages()))
def test_generated_decode_refuses_short_data_like_cantools(msg):
    codec = MessageCodec(msg)
    with pytest.raises(cantools.database.errors.DecodeError):
        msg.decode(bytes(msg.length - 1), decode_choices=False)
    with pytest.raises(cantools.database.errors.DecodeError):
        codec.decode_raw(bytes(msg.length - 1))


def _physical_values(msg, draw, *, beyond: bool):
    """Per value signal: a DBC-grid value over the whole raw range, an arbitrary float inside
    the limits (exercises cantools' rounding), or (``beyond``) something outside them."""
    values = {}
    for sig in msg.signals:
        if sig.name in (CRC_SIGNAL, COUNTER_SIGNAL):
            continue
        lo, hi = _raw_range(sig)
        kind = draw(st.sampled_from(("grid", "float", "int", "beyond") if beyond
                                    else ("grid", "float", "int")))
        if kind == "grid":
            values[sig.name] = draw(st.integers(lo, hi)) * sig.scale + sig.offset
        elif kind == "int" and sig.scale == 1 and sig.offset == 0:
            values[sig.name] = draw(st.integers(lo, hi))
        elif kind == "beyond":
            span = (hi - lo + 2) * abs(sig.scale)
            values[sig.name] = draw(st.one_of(
                st.floats(sig.maximum, sig.maximum + span, allow_nan=False),
                st.floats(sig.minimum - span, sig.minimum, allow_nan=False)))
        else:
            values[sig.name] = draw(st.floats(sig.minimum, sig.maximum, allow_nan=False))
    return values


def _outcome(fn):
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - the kind of failure is compared, not its type
        return exc


@pytest.mark.parametrize("msg", list(_all_messages()))
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_generated_encode_equals_cantools_strict(msg, data):
    codec = MessageCodec(msg)
    values = _physical_values(msg, data.draw, beyond=data.draw(st.booleans()))
    counter = data.draw(st.integers(0, COUNTER_MODULO - 1))
    expected = _outcome(lambda: _cantools_encode(msg, values, counter))
    ordered = [values[n] for n in codec.value_names]
    got = _outcome(lambda: codec.encode_values(ordered, counter))
    by_name = _outcome(lambda: codec.encode_mapping(values, counter))
    if isinstance(expected, Exception):
        # cantools refuses (DBC range, or a raw value its bit field cannot hold): so does ours
        assert isinstance(got, Exception) and isinstance(by_name, Exception), (values, got)
    else:
        assert got == expected and by_name == expected, values


@pytest.mark.parametrize("msg", list(_all_messages()))
def test_generated_encode_at_the_exact_limits_and_just_beyond(msg):
    codec = MessageCodec(msg)
    for sig in msg.signals:
        if sig.name in (CRC_SIGNAL, COUNTER_SIGNAL):
            continue
        base = {n: (s.minimum if s.minimum is not None and s.minimum > 0 else
                    (s.maximum if s.maximum is not None and s.maximum < 0 else 0))
                for n, s in ((s.name, s) for s in msg.signals) if n in codec.value_names}
        tolerance = abs(sig.scale) * 1e-6
        for value, ok in ((sig.minimum, True), (sig.maximum, True),
                          (sig.minimum - tolerance / 2, True), (sig.maximum + tolerance / 2, True),
                          (sig.minimum - 2 * tolerance, None), (sig.maximum + 2 * tolerance, None),
                          (sig.minimum - abs(sig.scale), False), (sig.maximum + abs(sig.scale), False)):
            values = dict(base, **{sig.name: value})
            expected = _outcome(lambda: _cantools_encode(msg, values, 0))
            got = _outcome(lambda: codec.encode_mapping(values, 0))
            if isinstance(expected, Exception):
                assert isinstance(got, Exception), (sig.name, value)
            else:
                assert got == expected, (sig.name, value)
            if ok is not None:
                # a value table can make an out-of-range raw value legal: cantools decides
                assert isinstance(got, Exception) == (not ok and not isinstance(expected, bytes)), (sig.name, value)


def test_generated_encode_hands_names_and_bad_input_to_cantools():
    db = load_database()
    codec = message_codecs(db)[SUSP_STATUS]
    values = {n: 0 for n in codec.value_names}
    named = dict(values, State="SAFE", ActiveMode="SKYHOOK_RA")
    assert codec.encode_mapping(named, 3) == _cantools_encode(codec.message, named, 3)
    with pytest.raises(EncodeError):
        codec.encode_mapping(dict(values, Bogus=1), 0)          # unknown signal
    with pytest.raises(EncodeError):
        codec.encode_mapping({k: v for k, v in values.items() if k != "State"}, 0)  # missing
    with pytest.raises(EncodeError):
        codec.encode_values([0] * (len(codec.value_names) - 1), 0)                  # wrong count
    with pytest.raises(EncodeError):
        codec.encode_mapping(dict(values, State=None), 0)
    with pytest.raises(EncodeError):
        codec.encode_mapping(dict(values, OverrunCount=65536), 0)
    with pytest.raises(EncodeError):
        codec.encode_values([0] * len(codec.value_names), COUNTER_MODULO)            # counter 15
    with pytest.raises(ValueError):
        codec.encode_mapping(dict(values, CycleLatenessMax=math.nan), 0)           # as cantools


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from([m.name for m in load_database().messages]), data=st.data())
def test_frame_encoder_equals_cantools_plus_autosar_e2e(name, data):
    """The protected frame, counter by counter, as cantools + autosar-e2e with explicit
    arguments (data-ID mode BOTH, no counter increment) produce it."""
    db = load_database()
    msg = db.get_message_by_name(name)
    # two value sets in a drawn order: each frame is its own values' frame
    value_sets = [_physical_values(msg, data.draw, beyond=False) for _ in range(2)]
    encoder = FrameEncoder(db)
    start = data.draw(st.integers(0, COUNTER_MODULO - 1))
    encoder._counters[msg.frame_id] = start  # noqa: SLF001
    order = data.draw(st.lists(st.integers(0, 1), min_size=2 * COUNTER_MODULO + 2,
                               max_size=2 * COUNTER_MODULO + 2))
    for step, which in enumerate(order):
        values = value_sets[which]
        counter = (start + step) % COUNTER_MODULO
        reference = bytearray(_cantools_encode(msg, values, counter))
        e2e_p01_protect(reference, msg.frame_id, data_id_mode=E2E_P01_DATAID_BOTH,
                        increment_counter=False)
        frame_id, protected = (encoder.encode(name, values) if step % 2 else
                               (msg.frame_id, encoder.encode_values(
                                   msg.frame_id, [values[n] for n in encoder.codecs[msg.frame_id].value_names])))
        assert frame_id == msg.frame_id and protected == bytes(reference)


def test_decoder_and_receiver_accept_bytearray_and_memoryview():
    encoder, decoder = FrameEncoder(), FrameDecoder()
    frame_id, data = _damper(encoder, 2.5)
    for view in (bytearray(data), memoryview(data)):
        assert E2EReceiver().check(frame_id, view) is E2EStatus.INITIAL
        assert decoder.decode(frame_id, view) == decoder.decode(frame_id, data)
        assert decoder.decode_raw(frame_id, view) == decoder.decode_raw(frame_id, data)

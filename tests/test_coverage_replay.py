"""replay.py beyond the happy path: gzip input, every BLF damage the reader survives, generic
formats that cannot resume, odd frames and backwards time in the replay, --compare's difference
kinds and the CLI's exit codes and messages."""
from __future__ import annotations

import gzip
import json
import math
import sqlite3

import can
import pytest
from can.io.blf import LOG_CONTAINER, LOG_CONTAINER_STRUCT, OBJ_HEADER_BASE_STRUCT

from firmware_py import __main__ as cli
from firmware_py import replay as rp
from firmware_py.codec import DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ, SUSP_STATUS, FrameEncoder
from firmware_py.config import load_config

T0 = 1_700_000_000.0
PERIOD = 0.01


@pytest.fixture(scope="module")
def config():
    return load_config()


def sensor_frames(cycles: int, t0: float = T0):
    """[(t, id, data)]: a still vehicle, every sensor each cycle, ModeReq sky-cg every 10th."""
    encoder = FrameEncoder()
    out = []
    for k in range(cycles):
        t = t0 + k * PERIOD + 0.002
        out.append((t, *encoder.encode("STRUT_POS", {f"StrutDefl_{c}": 1.0 for c in ("FL", "FR", "RL", "RR")})))
        out.append((t + 1e-4, *encoder.encode("IMU_ACCEL", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": 9.81})))
        out.append((t + 2e-4, *encoder.encode("IMU_RATE", {"RollRate": 0.0, "PitchRate": 0.0, "YawRate": 0.0})))
        if k % 10 == 0:
            out.append((t + 3e-4, *encoder.encode("SUSP_MODE_REQ", {"ModeReq": 1})))
    return out


def candump_lines(frames, channel="vcan0"):
    return "".join(f"({t:.6f}) {channel} {i:03X}#{d.hex().upper()}\n" for t, i, d in frames)


def write_messages(path, frames, **kwargs):
    writer = rp.open_writer(path, frames[0][0], **kwargs)
    for t, frame_id, data in frames:
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=frame_id, data=data,
                                               is_extended_id=False, channel=0))
    writer.stop()
    return path


# ------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------
def test_gzipped_candump_reads_like_the_plain_file(tmp_path):
    frames = sensor_frames(20)
    plain = tmp_path / "in.log"
    plain.write_text(candump_lines(frames))
    packed = tmp_path / "in.log.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    a = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rp.read_log(plain)]
    b = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rp.read_log(packed)]
    assert a == b and len(a) == len(frames)
    assert rp._format_suffix(packed) == ".log" and rp._format_suffix(tmp_path / "noext") == ""


def test_candump_lines_for_python_can_and_blank_lines(tmp_path):
    path = tmp_path / "odd.log"
    path.write_text("(1700000000.000100) vcan0 110#R\n"            # remote frame: python-can parses it
                    "\n"
                    "(1700000000.000200) vcan0 20000080#0000000000000000\n"   # error frame
                    "(1700000000.000300) vcan0 12345678#01\n")   # extended: fast path
    report = rp.ReadReport()
    messages = list(rp.read_log(path, report))
    assert report.malformed_count == 0
    assert [m.is_remote_frame for m in messages] == [True, False, False]
    assert messages[1].is_error_frame and messages[2].is_extended_id


def _blf(tmp_path, frames, **kwargs):
    path = tmp_path / "in.blf"
    write_messages(path, frames, max_container_size=512, **kwargs)
    raw = bytearray(path.read_bytes())
    offsets = []
    offset = raw.find(b"LOBJ")
    while 0 <= offset < len(raw):
        size = OBJ_HEADER_BASE_STRUCT.unpack_from(raw, offset)[3]
        offsets.append(offset)
        offset += size + size % 4
    return raw, offsets


def _read_damaged(tmp_path, raw, name="damaged.blf"):
    path = tmp_path / name
    path.write_bytes(bytes(raw))
    report = rp.ReadReport()
    return [m.timestamp for m in rp.read_log(path, report)], report


def test_blf_with_a_corrupt_object_header_resyncs_on_the_next_object(tmp_path):
    frames = sensor_frames(30)
    raw, containers = _blf(tmp_path, frames, compression_level=0)
    assert len(containers) > 4
    # container 3 starts on an object boundary (see the report: a container that follows one
    # ending mid-object leaves a stale tail that is glued to the next surviving container)
    raw[containers[3]:containers[3] + 4] = b"XXXX"
    times, report = _read_damaged(tmp_path, raw)
    assert report.malformed[0].reason == "corrupt object header; skipped to the next object"
    assert report.malformed[0].position.startswith(f"BLF offset {containers[3]}")
    assert 0 < len(times) < len(frames)
    assert times[-1] == pytest.approx(frames[-1][0])
    assert set(times) <= {t for t, _, _ in frames}


def test_blf_corrupt_last_header_ends_the_read(tmp_path):
    frames = sensor_frames(30)
    raw, containers = _blf(tmp_path, frames, compression_level=0)
    raw[containers[-1]:containers[-1] + 4] = b"XXXX"
    times, report = _read_damaged(tmp_path, raw)
    assert report.malformed_count == 1 and 0 < len(times) < len(frames)


def test_blf_unknown_compression_and_corrupt_inner_object_are_skipped(tmp_path):
    frames = sensor_frames(30)
    raw, containers = _blf(tmp_path, frames, compression_level=0)
    method_at = containers[1] + OBJ_HEADER_BASE_STRUCT.size
    LOG_CONTAINER_STRUCT.pack_into(raw, method_at, 7, 0)
    assert set(_read_damaged(tmp_path, raw, "method.blf")[0]) <= {t for t, _, _ in frames}
    # the first object inside container 3 (uncompressed: its bytes are in the file as they are)
    inner = containers[3] + OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size
    inner = raw.find(b"LOBJ", inner)
    raw[inner:inner + 4] = b"BAD!"
    times, report = _read_damaged(tmp_path, raw)
    reasons = [m.reason for m in report.malformed]
    assert "unknown container compression 7; skipped" in reasons
    assert any(r.startswith("corrupt object") and "skipped to the next object" in r for r in reasons)
    assert 0 < len(times) < len(frames)


def test_blf_truncated_in_a_container_keeps_the_frames_up_to_the_cut(tmp_path):
    frames = sensor_frames(30)
    raw, containers = _blf(tmp_path, frames, compression_level=0)
    cut = containers[-1] + (len(raw) - containers[-1]) // 2
    times, report = _read_damaged(tmp_path, raw[:cut])
    assert report.malformed[-1].reason == "log container truncated at end of file; frames up to the cut kept"
    assert 0 < len(times) < len(frames)


def test_blf_with_trailing_garbage_and_a_truncated_foreign_object(tmp_path):
    frames = sensor_frames(10)
    raw, _ = _blf(tmp_path, frames)
    full = len(list(rp.read_log(tmp_path / "in.blf")))
    times, report = _read_damaged(tmp_path, raw + b"LOB", "tail.blf")
    assert len(times) == full
    assert report.malformed[-1].reason == "truncated object header at end of file"
    foreign = OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1, 400, LOG_CONTAINER + 1)
    times, report = _read_damaged(tmp_path, raw + foreign + b"\0" * 10, "foreign.blf")
    assert len(times) == full
    assert report.malformed[-1].reason == "truncated object at end of file"
    short = OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1,
                                        OBJ_HEADER_BASE_STRUCT.size + 4, LOG_CONTAINER)
    times, report = _read_damaged(tmp_path, raw + short + b"\0" * 4, "short.blf")
    assert len(times) == full and report.malformed[-1].reason == "truncated log container"


def test_blf_undecompressible_container_is_skipped(tmp_path):
    frames = sensor_frames(30)
    raw, containers = _blf(tmp_path, frames)
    start = containers[1] + OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size
    raw[start:start + 2] = b"\xff\xff"           # not a zlib header
    times, report = _read_damaged(tmp_path, raw)
    assert report.malformed[0].reason.startswith("log container not decompressible")
    assert 0 < len(times) < len(frames) and times[-1] == pytest.approx(frames[-1][0])


def test_csv_error_stops_the_read_and_says_so(tmp_path):
    frames = sensor_frames(5)
    path = write_messages(tmp_path / "in.csv", frames)
    lines = path.read_text().splitlines(keepends=True)
    lines.insert(4, "garbage,that,is,not,a,frame\n")
    path.write_text("".join(lines))
    report = rp.ReadReport()
    messages = list(rp.read_log(path, report))
    assert len(messages) == 3
    assert report.stopped_early and report.malformed_count == 1
    assert report.malformed[0].position == "record 4"
    assert "cannot resume this format" in report.malformed[0].reason


def test_convert_of_an_empty_log_writes_an_empty_output(tmp_path):
    src = tmp_path / "empty.log"
    src.write_text("")
    dst = tmp_path / "empty.asc"
    report = rp.convert_log(src, dst)
    assert report.malformed_count == 0 and dst.is_file()
    assert list(rp.read_log(dst)) == []


def test_candump_writer_clamps_backwards_timestamps(tmp_path):
    path = tmp_path / "out.log"
    writer = rp.CandumpFrameWriter(str(path))
    writer.write_frame(5.0, 0x200, b"\x01")
    writer.write_frame(4.0, 0x200, b"\x02")
    writer.stop()
    assert [m.timestamp for m in rp.read_log(path)] == [5.0, 5.0]


# ------------------------------------------------------------------------------------------
# replay
# ------------------------------------------------------------------------------------------
def test_replay_counts_odd_frames_and_clamps_backwards_time(tmp_path, config):
    frames = sensor_frames(40)
    text = candump_lines(frames)
    t = frames[59][0]
    odd = (f"({t + 1e-5:.6f}) vcan0 20000080#0000000000000000\n"      # error frame
           f"({t + 2e-5:.6f}) vcan0 110#R\n"                            # remote
           f"({t + 3e-5:.6f}) vcan0 1ABCDEF0#0102\n"                    # extended
           f"({t - 0.05:.6f}) vcan0 7AB#00\n"                           # backwards, unknown ID
           f"({t + 4e-5:.6f}) vcan0 {DAMPER_CMD:03X}#0000000000000000\n")  # own frame
    lines = text.splitlines(keepends=True)
    path = tmp_path / "in.log"
    path.write_text("".join(lines[:60]) + odd + "".join(lines[60:]))
    result = rp.replay(path, tmp_path / "out.log", config)
    assert (result.error_frames, result.remote_frames, result.extended_frames) == (1, 1, 1)
    assert result.own_frames_skipped == {DAMPER_CMD: 1}
    assert result.backwards_timestamps == 1
    assert any("before the previous" in m.reason and "clamped" in m.reason for m in result.read.malformed)
    assert result.frames_total == len(frames) + 5
    info = rp.summary(result, path, tmp_path / "out.log")
    assert info["frames"]["unknown_ids"] == {"0x7AB": 1}
    assert info["malformed"]["backwards_timestamps"] == 1
    assert sum(info["state_share"].values()) == pytest.approx(1.0)


def test_replay_without_output_and_of_an_empty_log(tmp_path, config):
    path = tmp_path / "in.log"
    path.write_text(candump_lines(sensor_frames(10)))
    result = rp.replay(path, None, config)
    assert result.cycles > 0
    assert result.frames_written == 2 * result.cycles      # counted, DAMPER_CMD + SUSP_STATUS
    assert list(tmp_path.iterdir()) == [path]              # ... but nothing written
    empty = tmp_path / "empty.log"
    empty.write_text("")
    out = tmp_path / "sub" / "out.log"
    result = rp.replay(empty, out, config)
    assert result.cycles == 0 and out.is_file() and out.read_text() == ""
    info = rp.summary(result, empty, out)
    assert info["log_time"] == {"first_s": None, "last_s": None, "duration_s": 0.0}


def test_replay_to_a_non_serialising_writer_writes_every_frame(tmp_path, config):
    path = tmp_path / "in.log"
    path.write_text(candump_lines(sensor_frames(20)))
    reference = rp.replay(path, tmp_path / "ref.log", config)
    out = tmp_path / "out.db"
    result = rp.replay(path, out, config)
    assert result.frames_written == reference.frames_written > 0
    with sqlite3.connect(out) as db:
        rows = db.execute("SELECT ts, arbitration_id, data FROM messages ORDER BY ts, rowid").fetchall()
    ref = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rp.read_log(tmp_path / "ref.log")]
    assert [(pytest.approx(t), i, bytes(d)) for t, i, d in rows] == ref


@pytest.mark.parametrize("name", ["in.log", "in.log.gz"])
def test_progress_bar_reaches_the_bytes_read(tmp_path, config, capsys, name):
    data = candump_lines(sensor_frames(10)).encode()
    path = tmp_path / name
    path.write_bytes(gzip.compress(data) if name.endswith(".gz") else data)
    result = rp.replay(path, None, config, progress=True)
    assert result.read.bytes_read == len(data)
    assert f"replay {name}" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------
# --compare
# ------------------------------------------------------------------------------------------
def _log(path, rows):
    path.write_text("".join(f"({t:.6f}) vcan0 {i:03X}#{d}\n" for t, i, d in rows))
    return path


def test_compare_names_each_kind_of_difference(tmp_path):
    encoder = FrameEncoder()
    _, cmd_a = encoder.encode("DAMPER_CMD", {f"Current_{c}": 1.0 for c in ("FL", "FR", "RL", "RR")})
    encoder.reset_counter(DAMPER_CMD)
    _, cmd_b = encoder.encode("DAMPER_CMD", {"Current_FL": 1.0, "Current_FR": 1.25, "Current_RL": 1.0,
                                             "Current_RR": 1.0})
    out = _log(tmp_path / "out.log", [(1.0, DAMPER_CMD, cmd_a.hex()), (2.0, DAMPER_CMD, cmd_a.hex()),
                                      (3.0, 0x7AB, "0102"), (4.0, SUSP_STATUS, "00" * 8),
                                      (5.0, 0x7AB, "01"), (6.0, 0x7AB, "01")])
    ref = _log(tmp_path / "ref.log", [(1.0, DAMPER_CMD, cmd_b.hex()), (2.5, DAMPER_CMD, cmd_a.hex()),
                                      (3.0, 0x7AB, "0103"), (4.0, DAMPER_CMD, "00" * 8),
                                      (5.0, 0x7AB, "0102")])
    n_out, n_ref, diffs = rp.compare_logs(out, ref)
    assert (n_out, n_ref) == (6, 5)
    kinds = [(d.index, d.signal) for d in diffs]
    # index 1: the current and, with it, the E2E CRC
    assert kinds == [(1, "E2E_CRC"), (1, "Current_FR"), (2, "<time>"), (3, "<data>"), (4, "<id>"),
                     (5, "<length>"), (6, "<frame>")]
    assert (diffs[1].out_value, diffs[1].ref_value) == (pytest.approx(1.0), pytest.approx(1.25))
    assert diffs[0].frame == "0x200 DAMPER_CMD" and diffs[3].frame == "0x7AB"
    assert (diffs[-1].out_value, diffs[-1].ref_value) == ("present", "missing")
    text = rp.format_differences(n_out, n_ref, diffs, out, ref)
    assert "DIFFERENT" in text and "frame count differs: 6 vs 5" in text and "Current_FR" in text
    # the reference longer than the output: the output's side is 'missing'
    _, _, diffs = rp.compare_logs(ref, out)
    assert (diffs[-1].out_value, diffs[-1].ref_value) == ("missing", "present")
    # only max_differences are kept, but every frame is counted
    n_out, n_ref, few = rp.compare_logs(out, ref, max_differences=2)
    assert (n_out, n_ref, len(few)) == (6, 5, 2)


def test_compare_within_half_an_lsb_is_identical(tmp_path):
    out = _log(tmp_path / "a.log", [(1.0, 0x7AB, "01")])
    ref = _log(tmp_path / "b.log", [(1.0 + 5e-7, 0x7AB, "01")])
    n_out, n_ref, diffs = rp.compare_logs(out, ref)
    assert (n_out, n_ref, diffs) == (1, 1, [])
    assert "identical within tolerance" in rp.format_differences(n_out, n_ref, diffs, out, ref)
    tolerances = rp.signal_tolerances()
    assert tolerances[(DAMPER_CMD, "Current_FL")] == pytest.approx(0.0005)


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------
def test_cli_missing_input_is_exit_2(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path / "nope.log"), "-o", str(tmp_path / "o.log")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.parametrize("name, content", [("in.xyz", b"whatever"), ("in.blf", b"not a blf header" * 20)])
def test_cli_unreadable_input_is_exit_2_with_one_error_line(tmp_path, capsys, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    assert cli.main(["replay", str(path), "-o", str(tmp_path / "o.log")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {path}:")


def test_cli_text_summary_warnings_and_compare(tmp_path, capsys):
    frames = sensor_frames(50)
    lines = candump_lines(frames).splitlines(keepends=True)
    garbage = [f"garbage line {i}\n" for i in range(rp.MALFORMED_SHOWN + 3)]
    path = tmp_path / "in.log"
    path.write_text("".join(lines[:10] + garbage + lines[10:]))
    out = tmp_path / "out.log"
    assert cli.main(["replay", str(path), "-o", str(out), "--mode", "safe"]) == 0
    err = capsys.readouterr().err
    assert err.count(f"warning: {path}: line ") == rp.MALFORMED_SHOWN
    assert "3 more malformed records" in err
    assert f"{len(frames)} frames" in err and "final state" in err

    ref = tmp_path / "ref.log"
    ref.write_bytes(out.read_bytes())
    assert cli.main(["replay", str(path), "-o", str(tmp_path / "again.log"), "--mode", "safe",
                     "--compare", str(ref)]) == 0
    assert "identical within tolerance" in capsys.readouterr().out

    # a reference one frame short: --compare fails with exit 1, its report on stderr with
    # --json so stdout stays one JSON document
    ref.write_text("".join(out.read_text().splitlines(keepends=True)[:-1]))
    assert cli.main(["replay", str(path), "-o", str(tmp_path / "other.log"), "--mode", "safe",
                     "--compare", str(ref), "--json"]) == 1
    captured = capsys.readouterr()
    info = json.loads(captured.out)
    assert info["malformed"]["count"] == len(garbage)
    assert len(info["malformed"]["first"]) == rp.MALFORMED_SHOWN
    assert "DIFFERENT" in captured.err


def test_summary_reports_the_fault_flags_by_name(tmp_path, config):
    # the loss after INIT (the estimates' warm-up), so that it is a fault of a running controller
    frames = [f for f in sensor_frames(100) if not (60 <= round((f[0] - T0) / PERIOD) < 70
                                                    and f[1] == IMU_RATE)]
    path = tmp_path / "in.log"
    path.write_text(candump_lines(frames))
    result = rp.replay(path, None, config)
    info = rp.summary(result, path, None)
    assert info["output"] is None
    assert info["faults"]["timeouts"].get(f"0x{IMU_RATE:03X}", 0) >= 1
    assert info["faults"]["status_flag_cycles"].get("IMU_TIMEOUT", 0) > 0 or any(
        "IMU" in name for name in info["faults"]["status_flag_cycles"])
    assert any(tr["to"] == "SAFE" for tr in info["transitions"])
    assert info["frames"]["received_by_id"][f"0x{STRUT_POS:03X}"] == 100
    assert info["frames"]["received_by_id"][f"0x{SUSP_MODE_REQ:03X}"] == 10
    assert info["frames"]["received_by_id"][f"0x{IMU_ACCEL:03X}"] == 100
    assert not math.isnan(info["log_time"]["duration_s"])


# ------------------------------------------------------------------------------------------
# python-can through its public API only
# ------------------------------------------------------------------------------------------
def test_replay_uses_no_private_python_can_reader_names():
    source = open(rp.__file__, encoding="utf-8").read()
    # the python-can reader and writer internals replay once used
    for name in ("_tail", "_parse_data", "_pos", "_extract_header", "_format_header_datetime"):
        assert f".{name}" not in source and f"def {name}" not in source, name


def _message_fields(m: can.Message) -> tuple:
    return (m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_rx, m.channel,
            m.is_error_frame, m.is_fd, m.dlc)


@pytest.mark.parametrize("compression_level", [0, -1])
def test_blf_frames_are_exactly_python_cans_with_objects_split_across_containers(tmp_path, compression_level):
    frames = sensor_frames(40)
    raw, containers = _blf(tmp_path, frames, compression_level=compression_level)
    assert len(containers) > 10            # 512-byte containers: many objects are split
    with can.BLFReader(str(tmp_path / "in.blf")) as reader:
        expected = [_message_fields(m) for m in reader]
    report = rp.ReadReport()
    got = [_message_fields(m) for m in rp.read_log(tmp_path / "in.blf", report)]
    assert got == expected and len(got) == len(frames)
    assert report.malformed_count == 0 and report.skipped_objects == 0


APP_TEXT = 65    # a BLF comment object: python-can makes no frame of it


def _foreign_object(obj_type: int = APP_TEXT) -> bytes:
    import struct
    v1 = struct.pack("<LHHQ", 1, 0, 0, 0)   # flags, client index, object version, timestamp
    payload = b"comment!"
    size = OBJ_HEADER_BASE_STRUCT.size + len(v1) + len(payload)
    return OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size + len(v1), 1, size,
                                       obj_type) + v1 + payload


def test_skipped_blf_objects_are_counted_inside_and_outside_containers(tmp_path, capsys):
    frames = sensor_frames(20)
    raw, containers = _blf(tmp_path, frames, compression_level=0)
    first, second = containers[0], containers[1]
    body_at = first + OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size
    data = bytes(raw[body_at:first + OBJ_HEADER_BASE_STRUCT.unpack_from(raw, first)[3]])
    inner = _foreign_object() + data            # a comment before the container's frames
    size = OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(inner)
    container = (OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1, size, LOG_CONTAINER)
                 + LOG_CONTAINER_STRUCT.pack(0, len(inner)) + inner + bytes(size % 4))
    outside = _foreign_object()                 # a comment between containers
    damaged = bytes(raw[:first]) + container + outside + bytes(raw[second:])
    path = tmp_path / "comments.blf"
    path.write_bytes(damaged)
    report = rp.ReadReport()
    times = [m.timestamp for m in rp.read_log(path, report)]
    assert len(times) == len(frames) and report.malformed_count == 0
    assert report.skipped_objects == 2 and report.skipped_object_types == {APP_TEXT: 2}
    assert cli.main(["replay", str(path), "-o", str(tmp_path / "o.log"), "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["malformed"]["blf_objects_skipped"] == 2
    assert f"warning: {path}: 2 BLF object(s) skipped (types {APP_TEXT}: 2)" in captured.err


def test_asc_reading_goes_on_after_bad_lines_with_the_header_state(tmp_path):
    path = tmp_path / "dec.asc"
    path.write_text(
        "date Mon Jan 01 00:00:10.000 2024\n"
        "base dec  timestamps absolute\n"
        "no internal events logged\n"
        "garbage before the first frame: python-can ignores it\n"
        "Begin Triggerblock Mon Jan 01 00:00:10.000 2024\n"
        " 0.010000 1  272             Rx   d 2 01 02\n"
        " 0.020000 1  272             Rx   d 2 ZZ 02\n"        # bad data byte
        " 0.030000 1  288             Rx   d 1 03\n"
        " 0.040000 1  272             Rx   d 2 ZZ 02\n"
        " 0.050000 1  289             Rx   d 1 04\n"
        "End TriggerBlock\n")
    clean = path.read_text().replace(" 0.020000 1  272             Rx   d 2 ZZ 02\n", "") \
                            .replace(" 0.040000 1  272             Rx   d 2 ZZ 02\n", "")
    clean_path = tmp_path / "clean.asc"
    clean_path.write_text(clean)
    with can.ASCReader(str(clean_path), relative_timestamp=False) as reader:
        expected = [_message_fields(m) for m in reader]
    report = rp.ReadReport()
    got = [_message_fields(m) for m in rp.read_log(path, report)]
    assert [m.position for m in report.malformed] == ["line 7", "line 9"]
    assert got == expected
    assert [f[1] for f in got] == [272, 288, 289]          # decimal IDs after each bad line too


def test_a_frame_object_python_can_cannot_decode_is_reported_and_the_others_kept(tmp_path):
    frames = sensor_frames(20)
    raw, containers = _blf(tmp_path, frames, compression_level=0)
    # the second object inside container 2 (uncompressed): an unknown header version, which
    # python-can's reader drops with a log line only
    inner = containers[2] + OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size
    first = raw.find(b"LOBJ", inner)
    second = raw.find(b"LOBJ", first + 4)
    raw[second + 6] = 9                       # header_version (after signature and header size)
    times, report = _read_damaged(tmp_path, raw)
    assert len(times) == len(frames) - 1
    assert report.malformed_count == 1
    assert "frame object python-can cannot decode (no frame from it)" in report.malformed[0].reason

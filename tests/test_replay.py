"""Offline replay: live equivalence, fault scenarios, determinism, formats, malformed input."""
from __future__ import annotations

import gzip
import json
import math
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_py import replay as rp
from firmware_py.codec import (DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS,
                               SUSP_STATUS, FrameDecoder, FrameEncoder)
from firmware_py.config import load_config
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState

T0 = 1_700_000_000.0      # a millisecond-aligned epoch start: ASC/BLF headers keep it exactly
PERIOD = 0.01
PHASE = 0.002             # sensor frames 2 ms after the cycle grid, 0.1 ms apart
CORNER_KEYS = ("FL", "FR", "RL", "RR")


@pytest.fixture(scope="module")
def config():
    return load_config()


def sensor_records(seconds: float, seed: int = 7, mode: int = 2):
    """[(k, name, signals)]: plausible body motion with noise, ModeReq every 10th cycle."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(round(seconds / PERIOD))):
        x = k * PERIOD
        struts = [8.0 * math.sin(2 * math.pi * 1.1 * x + p) + rng.normal(0.0, 0.3) for p in (0, 1, 2, 3)]
        out.append((k, "STRUT_POS", {f"StrutDefl_{c}": v for c, v in zip(CORNER_KEYS, struts)}))
        out.append((k, "IMU_ACCEL", {"AccelX": 0.3 * math.sin(x) + rng.normal(0, 0.05),
                                     "AccelY": 0.2 * math.cos(0.7 * x) + rng.normal(0, 0.05),
                                     "AccelZ": 9.81 + 0.5 * math.sin(2 * math.pi * 1.1 * x) + rng.normal(0, 0.05)}))
        out.append((k, "IMU_RATE", {"RollRate": 0.05 * math.sin(2 * math.pi * 0.9 * x) + rng.normal(0, 0.002),
                                    "PitchRate": 0.04 * math.cos(2 * math.pi * 1.2 * x) + rng.normal(0, 0.002),
                                    "YawRate": rng.normal(0, 0.003)}))
        if k % 10 == 0:
            out.append((k, "SUSP_MODE_REQ", {"ModeReq": mode}))
    return out


SLOT = {"STRUT_POS": 0, "IMU_ACCEL": 1, "IMU_RATE": 2, "SUSP_MODE_REQ": 3}


def frame_time(k: int, name: str) -> float:
    return round(T0 + k * PERIOD + PHASE + 1e-4 * SLOT[name], 6)


def encode_records(records, drop=lambda k, name: False, mutate=None):
    """[(t, id, data)] in time order; dropped frames still advance the sender's counter."""
    encoder = FrameEncoder()
    frames = []
    for k, name, signals in records:
        frame_id, data = encoder.encode(name, signals)
        if drop(k, name):
            continue
        if mutate is not None:
            data = mutate(k, name, data)
        frames.append((frame_time(k, name), frame_id, data))
    return frames


def write_log(path: Path, frames, **kwargs) -> Path:
    writer = rp.open_writer(path, frames[0][0], **kwargs)
    for t, frame_id, data in frames:
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=frame_id, data=data,
                                               is_extended_id=False, channel="vcan0"))
    writer.stop()
    return path


def statuses(path: Path) -> dict[int, dict]:
    """Cycle index (k, from T0) -> decoded SUSP_STATUS of the replay output."""
    decoder = FrameDecoder()
    out = {}
    for msg in rp.read_log(path):
        if msg.arbitration_id == SUSP_STATUS:
            out[round((msg.timestamp - T0) / PERIOD)] = decoder.decode(SUSP_STATUS, bytes(msg.data))
    return out


# ------------------------------------------------------------------------------------------
# live == replay
# ------------------------------------------------------------------------------------------
def test_live_run_and_replay_send_the_same_commands(tmp_path, config):
    records = sensor_records(4.0, seed=3)

    def corrupt(k, name, data):  # one CRC error and a 60 ms strut dropout below
        return bytes([data[0] ^ 0x5A]) + data[1:] if (k, name) == (150, "IMU_RATE") else data

    frames = encode_records(records, drop=lambda k, n: n == "STRUT_POS" and 200 <= k < 206,
                            mutate=corrupt)
    channel = f"replay-live-{uuid.uuid4().hex}"
    core = ControllerCore(config)
    trigger = FrameTrigger(core, config.runtime.period_s)
    sent = []
    with can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as sensors, \
            can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as controller, \
            can.Bus(interface="virtual", channel=channel) as recorder:
        for t, frame_id, data in frames:
            sensors.send(can.Message(timestamp=t, arbitration_id=frame_id, data=data,
                                     is_extended_id=False))
            received = controller.recv(timeout=1.0)
            assert received is not None
            for t_cycle, out in trigger.feed_message(received):
                for out_id, out_data in out:
                    controller.send(can.Message(timestamp=t_cycle, arbitration_id=out_id,
                                                data=out_data, is_extended_id=False))
                    sent.append((t_cycle, out_id, out_data))
        live_log = tmp_path / "live.log"
        writer = can.Logger(str(live_log))
        while (msg := recorder.recv(timeout=0.0)) is not None:
            writer.on_message_received(msg)
        writer.stop()
    assert any(tr.to_state == ControllerState.SAFE for tr in core.transitions)

    result = rp.replay(live_log, tmp_path / "replayed.log", config)
    replayed = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rp.read_log(tmp_path / "replayed.log")]
    assert [(i, d) for _, i, d in replayed] == [(i, d) for _, i, d in sent]
    assert all(abs(a[0] - b[0]) < 1e-6 for a, b in zip(replayed, sent))
    # the recorded log holds the controller's own frames: skipped as inputs, and counted
    assert result.own_frames_skipped[DAMPER_CMD] == result.own_frames_skipped[SUSP_STATUS] == len(sent) // 2
    assert [tr.to_state for tr in result.core.transitions] == [tr.to_state for tr in core.transitions]


# ------------------------------------------------------------------------------------------
# crafted faults
# ------------------------------------------------------------------------------------------
LOSS_K = range(100, 110)          # STRUT_POS missing
CRC_K = 250                       # STRUT_POS with a corrupted CRC
FROZEN_K = range(401, 421)        # IMU_ACCEL repeats frame 400 (frozen counter)
DLC_K = 550                       # IMU_RATE with 7 bytes
SATURATED_K = range(700, 710)     # StrutDefl_FL at its DBC minimum
FLOOD_K = 850                     # 2000 frames of an unknown ID after this cycle's sensors
INVALID_MODE_K = 1000             # ModeReq 7
MODE_CG_K = 1100                  # ModeReq 1 (SKYHOOK_CG)


def crafted_frames():
    records = sensor_records(12.5, seed=11)
    for i, (k, name, signals) in enumerate(records):
        if name == "STRUT_POS" and k in SATURATED_K:
            records[i] = (k, name, {**signals, "StrutDefl_FL": -204.8})
        if name == "SUSP_MODE_REQ" and k == INVALID_MODE_K:
            records[i] = (k, name, {"ModeReq": 7})
        if name == "SUSP_MODE_REQ" and k >= MODE_CG_K:
            records[i] = (k, name, {"ModeReq": 1})
    frozen = {}

    def mutate(k, name, data):
        if name == "STRUT_POS" and k == CRC_K:
            return bytes([data[0] ^ 0xFF]) + data[1:]
        if name == "IMU_ACCEL" and k == FROZEN_K.start - 1:
            frozen["data"] = data
        if name == "IMU_ACCEL" and k in FROZEN_K:
            return frozen["data"]
        if name == "IMU_RATE" and k == DLC_K:
            return data[:7]
        return data

    frames = encode_records(records, drop=lambda k, n: n == "STRUT_POS" and k in LOSS_K, mutate=mutate)
    flood_t = frame_time(FLOOD_K, "SUSP_MODE_REQ") + 1e-4
    flood = [(round(flood_t + i * 1e-6, 6), 0x7DF, bytes(8)) for i in range(2000)]
    return sorted(frames + flood, key=lambda f: f[0])


def _first(status, predicate, start):
    return next(k for k in sorted(status) if k >= start and predicate(status[k]))


def test_crafted_faults_give_the_expected_states_and_flags(tmp_path, config):
    log = write_log(tmp_path / "faults.log", crafted_frames())
    result = rp.replay(log, tmp_path / "out.log", config)
    status = statuses(tmp_path / "out.log")
    debounce_cycles = round(config.supervision.recovery_debounce_s / PERIOD)
    timeout = config.supervision.timeout_cycles
    active, safe, degraded = (int(s) for s in (ControllerState.ACTIVE, ControllerState.SAFE,
                                               ControllerState.DEGRADED))
    assert status[50]["State"] == active and status[50]["ActiveMode"] == 2

    # lost STRUT_POS: frame k-1 (used by cycle k) is the last; the cycle with `timeout` frames
    # missing goes SAFE with FaultStrutTimeout; back to ACTIVE after the debounce
    onset = LOSS_K.start + timeout
    assert status[onset - 1]["State"] == active and not status[onset - 1]["FaultStrutTimeout"]
    assert status[onset]["State"] == safe and status[onset]["FaultStrutTimeout"]
    back = _first(status, lambda s: s["State"] == active, onset)
    assert LOSS_K.stop + debounce_cycles - 1 <= back <= LOSS_K.stop + debounce_cycles + 1
    assert all(status[k]["State"] == safe for k in range(onset, back))

    # one corrupted CRC (plus the counter jump it causes): flagged, tolerated
    assert status[CRC_K + 1]["FaultE2E"] and status[CRC_K + 1]["State"] == active
    assert not status[CRC_K]["FaultE2E"]
    assert result.core.stats.e2e[STRUT_POS].wrong_crc == 1

    # frozen counter on IMU_ACCEL: repeated frames are discarded -> lost -> SAFE
    onset = FROZEN_K.start + timeout
    assert status[onset - 1]["State"] == active
    assert status[onset]["State"] == safe and status[onset]["FaultImuTimeout"]
    back = _first(status, lambda s: s["State"] == active, onset)
    assert FROZEN_K.stop + debounce_cycles - 1 <= back <= FROZEN_K.stop + 2 * debounce_cycles
    assert result.core.stats.e2e[IMU_ACCEL].repeated >= 10

    # wrong DLC: discarded and counted, tolerated like a single E2E error
    assert result.core.stats.e2e[IMU_RATE].wrong_length == 1
    assert status[DLC_K + 1]["FaultE2E"] and status[DLC_K + 1]["State"] == active

    # saturated strut: that corner is invalid -> DEGRADED with FaultRange, ACTIVE after debounce
    onset = SATURATED_K.start + 1
    assert status[onset]["State"] == degraded and status[onset]["FaultRange"]
    assert status[SATURATED_K.start]["State"] == active
    back = _first(status, lambda s: s["State"] == active, onset)
    # the first sample back is a rate fault (jump from the end stop): at most one more cycle
    assert SATURATED_K.stop + debounce_cycles - 1 <= back <= SATURATED_K.stop + debounce_cycles + 2
    assert result.core.stats.plausibility["saturation"] == len(SATURATED_K)

    # unknown-ID flood: ignored, counted, nothing changes
    assert result.core.stats.ignored_ids[0x7DF] == 2000
    assert all(status[k]["State"] == active for k in range(FLOOD_K - 5, FLOOD_K + 20))

    # invalid ModeReq: FaultRange while it is the latest request, mode kept, state ACTIVE
    window = range(INVALID_MODE_K + 1, INVALID_MODE_K + 11)
    assert all(status[k]["FaultRange"] and status[k]["ActiveMode"] == 2
               and status[k]["State"] == active for k in window)
    assert not status[INVALID_MODE_K + 11]["FaultRange"]
    assert result.core.stats.mode_req_invalid == 1

    # a valid request switches the mode at the next cycle
    assert status[MODE_CG_K]["ActiveMode"] == 2 and status[MODE_CG_K + 1]["ActiveMode"] == 1

    info = rp.summary(result, log, tmp_path / "out.log")
    assert info["frames"]["unknown_ids"] == {"0x7DF": 2000}
    assert info["faults"]["status_flag_cycles"]["STRUT_TIMEOUT"] > 0
    assert math.isclose(sum(info["state_share"].values()), 1.0)
    causes = [tr["cause"] for tr in info["transitions"] if tr["to"] == "SAFE"]
    assert any("STRUT_POS" in c for c in causes) and any("IMU_ACCEL" in c for c in causes)


# ------------------------------------------------------------------------------------------
# determinism, formats
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "in.log"
    frames = encode_records(sensor_records(2.0, seed=5),
                            drop=lambda k, n: n == "IMU_RATE" and 60 <= k < 65)
    return write_log(path, frames)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_two_replays_write_identical_bytes(tmp_path, config, small_log, suffix):
    a, b = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}"
    rp.replay(small_log, a, config)
    rp.replay(small_log, b, config)
    assert a.read_bytes() == b.read_bytes()
    assert rp.replay(small_log, None, config).frames_written == sum(1 for _ in rp.read_log(a))


def test_asc_output_header_is_the_log_start_not_the_wall_clock(tmp_path, config, small_log):
    out = tmp_path / "out.asc"
    rp.replay(small_log, out, config)
    lines = out.read_text().splitlines()
    date = lines[0].removeprefix("date ")
    trigger = next(line for line in lines if line.startswith("Begin Triggerblock"))
    assert trigger == f"Begin Triggerblock {date}"
    first = next(iter(rp.read_log(out)))
    without_weekday = date.split(" ", 1)[1]  # as python-can's reader parses it
    assert abs(can.ASCReader._datetime_to_timestamp(without_weekday) - first.timestamp) < 1e-3


def test_format_round_trips_give_the_same_commands(tmp_path, config, small_log):
    asc, blf, back = tmp_path / "in.asc", tmp_path / "in.blf", tmp_path / "back.log"
    rp.convert_log(small_log, asc)
    rp.convert_log(asc, blf)
    rp.convert_log(blf, back)
    outputs = {}
    for path in (small_log, asc, blf, back):
        out = tmp_path / f"out_{path.stem}_{path.suffix[1:]}.log"
        rp.replay(path, out, config)
        outputs[path.name] = [(round(m.timestamp, 6), m.arbitration_id, bytes(m.data))
                              for m in rp.read_log(out)]
    reference = outputs[small_log.name]
    assert len(reference) > 300
    assert all(v == reference for v in outputs.values())


# ------------------------------------------------------------------------------------------
# malformed input
# ------------------------------------------------------------------------------------------
def test_malformed_candump_lines_are_reported_and_skipped(tmp_path, config, small_log):
    lines = small_log.read_text().splitlines(keepends=True)
    garbage = {10: "(1700000000.1x) vcan0 110#00\n", 200: "this is not a frame\n",
               201: "(1700000000.5) vcan0 1G0#0011223344556677\n", 450: "(1700000001.0) vcan0\n"}
    for line_no in sorted(garbage):            # line numbers of the damaged file (1-based)
        lines.insert(line_no - 1, garbage[line_no])
    damaged = tmp_path / "damaged.log"
    damaged.write_text("".join(lines))
    clean_out, damaged_out = tmp_path / "clean.log", tmp_path / "damaged_out.log"
    rp.replay(small_log, clean_out, config)
    result = rp.replay(damaged, damaged_out, config)
    assert [m.position for m in result.read.malformed] == [f"line {n}" for n in sorted(garbage)]
    assert damaged_out.read_bytes() == clean_out.read_bytes()


def test_malformed_asc_lines_are_reported_and_skipped(tmp_path, config, small_log):
    asc = tmp_path / "in.asc"
    rp.convert_log(small_log, asc)
    lines = asc.read_text().splitlines(keepends=True)
    bad_line = " 0.100000 1  110             Rx   d 8 ZZ 00 00 00 00 00 00 00\n"
    lines.insert(99, bad_line)
    damaged = tmp_path / "damaged.asc"
    damaged.write_text("".join(lines))
    clean_out, damaged_out = tmp_path / "clean.log", tmp_path / "damaged_out.log"
    rp.replay(asc, clean_out, config)
    result = rp.replay(damaged, damaged_out, config)
    assert [m.position for m in result.read.malformed] == ["line 100"]
    assert damaged_out.read_bytes() == clean_out.read_bytes()


def test_corrupt_blf_container_is_reported_and_the_rest_replayed(tmp_path, config, small_log):
    blf = tmp_path / "in.blf"
    frames = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rp.read_log(small_log)]
    write_log(blf, frames, max_container_size=2048)
    total = sum(1 for _ in rp.read_log(blf))
    raw = bytearray(blf.read_bytes())
    containers = [i for i in range(len(raw)) if raw[i:i + 4] == b"LOBJ"]
    victim = containers[len(containers) // 2]
    raw[victim + 40: victim + 60] = bytes(20)  # inside the zlib stream of one container
    damaged = tmp_path / "damaged.blf"
    damaged.write_bytes(bytes(raw))
    report = rp.ReadReport()
    read = [m.timestamp for m in rp.read_log(damaged, report)]
    assert report.malformed_count >= 1 and "BLF offset" in report.malformed[0].position
    assert 0.8 * total < len(read) < total              # one container (a few dozen frames) lost
    assert read[-1] == pytest.approx(frames[-1][0])     # ... and the rest of the file read
    result = rp.replay(damaged, tmp_path / "out.log", config)
    assert result.cycles >= round((frames[-1][0] - frames[0][0]) / PERIOD) - 1


# ------------------------------------------------------------------------------------------
# CLI: --compare, --json
# ------------------------------------------------------------------------------------------
def test_compare_exits_0_on_the_same_and_1_on_a_modified_reference(tmp_path, small_log, capsys):
    reference = tmp_path / "ref.log"
    assert rp.main([str(small_log), "-o", str(reference)]) == 0
    assert rp.main([str(small_log), "-o", str(tmp_path / "out.log"), "--compare", str(reference)]) == 0

    # one DAMPER_CMD current 1 mA (one LSB) higher, re-protected so only the signal differs
    lines = reference.read_text().splitlines(keepends=True)
    target = next(i for i, line in enumerate(lines) if " 200#" in line and i > 100)
    stamp, chan, frame, direction = lines[target].split()
    data = bytes.fromhex(frame.split("#")[1])
    decoder = FrameDecoder()
    signals = decoder.decode(DAMPER_CMD, data)
    signals["Current_RL"] = round(signals["Current_RL"] + 0.001, 3)
    encoder = FrameEncoder()
    encoder._counters[DAMPER_CMD] = data[1] & 0x0F  # same alive counter as the original
    new = encoder.encode("DAMPER_CMD", {k: v for k, v in signals.items() if k.startswith("Current")})[1]
    lines[target] = f"{stamp} {chan} 200#{new.hex().upper()} {direction}\n"
    modified = tmp_path / "modified.log"
    modified.write_text("".join(lines))
    capsys.readouterr()
    assert rp.main([str(small_log), "-o", str(tmp_path / "out2.log"), "--compare", str(modified)]) == 1
    report = capsys.readouterr().out
    assert "Current_RL" in report and "DIFFERENT" in report and stamp.strip("()") in report
    assert "E2E_CRC" in report           # the CRC covers the changed signal

    shorter = tmp_path / "shorter.log"
    shorter.write_text("".join(lines[:-2]))
    assert rp.main([str(small_log), "-o", str(tmp_path / "out3.log"), "--compare", str(shorter)]) == 1


def test_json_summary_counts_frames_per_id(tmp_path, small_log, capsys):
    capsys.readouterr()
    assert rp.main([str(small_log), "-o", str(tmp_path / "out.blf"), "--json", "--mode", "sky-cg"]) == 0
    info = json.loads(capsys.readouterr().out)
    frames = [m for m in rp.read_log(small_log)]
    expected = {}
    for m in frames:
        key = f"0x{m.arbitration_id:03X}"
        expected[key] = expected.get(key, 0) + 1
    assert info["frames"]["received_by_id"] == expected
    assert info["frames"]["total"] == len(frames)
    assert info["cycles"] == info["frames"]["written"] // 2
    assert info["faults"]["timeouts"] == {"0x121": 1}
    assert [t["to"] for t in info["transitions"]][:3] == ["ACTIVE", "SAFE", "ACTIVE"]
    assert info["performance"]["frames_per_s"] > 0
    assert set(info["state_share"]) == {"INIT", "ACTIVE", "DEGRADED", "SAFE"}


# ------------------------------------------------------------------------------------------
# candump fast path: exactly python-can's CanutilsLogReader
# ------------------------------------------------------------------------------------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_HEX = "0123456789abcdefABCDEF"


def _python_can(line: str):
    """python-can's reader on one line: its Message, None (line skipped) or its exception."""
    import io  # noqa: PLC0415

    try:
        return next(iter(can.CanutilsLogReader(io.StringIO(line))), None)
    except Exception as exc:  # noqa: BLE001
        return exc


def _same_message(a: can.Message, b: can.Message) -> bool:
    names = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
             "is_fd", "is_rx", "bitrate_switch", "error_state_indicator", "dlc", "channel")
    return (all(getattr(a, n) == getattr(b, n) and type(getattr(a, n)) is type(getattr(b, n))
                for n in names) and bytes(a.data) == bytes(b.data) and type(a.data) is type(b.data))


_canonical_lines = st.builds(
    lambda sec, usec, channel, ident, data, direction, eol:
        f"({sec}.{usec:06d}) {channel} {ident}#{data}{direction}{eol}",
    st.integers(0, 2**33), st.integers(0, 999_999),
    st.sampled_from(["vcan0", "can1", "0", "12", "any_bus-1.x"]),
    st.one_of(st.text(_HEX, min_size=3, max_size=3), st.text(_HEX, min_size=8, max_size=8),
              st.sampled_from(["20000080", "2000007F", "A0000080", "1FFFFFFF"])),
    st.integers(0, 8).flatmap(lambda n: st.text(_HEX, min_size=2 * n, max_size=2 * n)),
    st.sampled_from(["", " R", " T", " r", " t"]), st.sampled_from(["\n", "\r\n", ""]))
# everything else a line may contain: what python-can accepts or refuses must not change
_odd_lines = st.one_of(
    st.lists(st.sampled_from(list(_HEX + "()#.Rr Tt\t\x1c\xa0x-+e_") + ["vcan0", "(1.5)"]),
             max_size=30).map("".join),
    _canonical_lines.map(lambda s: s.replace(" ", "  ", 1)),
    _canonical_lines.map(lambda s: " " + s),
    _canonical_lines.map(lambda s: s.replace("#", "##1", 1)),
    _canonical_lines.map(lambda s: s.replace("#", "#R", 1)),
    _canonical_lines.map(lambda s: s.rstrip("\r\n") + "0\n"),
    _canonical_lines.map(lambda s: s.replace(")", "e3)", 1)))


@settings(max_examples=400, deadline=None)
@given(line=st.one_of(_canonical_lines, _odd_lines))
def test_candump_reader_equals_python_can_line_by_line(tmp_path_factory, line):
    path = tmp_path_factory.mktemp("candump") / "one.log"
    path.write_bytes(line.encode("utf-8"))
    expected = _python_can(line)
    report = rp.ReadReport()
    got = list(rp.read_log(path, report))
    if isinstance(expected, Exception):
        assert got == [] and report.malformed_count == 1 and report.malformed[0].position == "line 1"
    elif expected is None:
        assert got == [] and report.malformed_count == 0
    else:
        assert report.malformed_count == 0 and len(got) == 1 and _same_message(got[0], expected)
        # and the replay's records carry the same frame
        (record,) = list(rp._records(path, rp.ReadReport()))  # noqa: SLF001
        assert record[:2] + record[3:] == (expected.timestamp, expected.arbitration_id,
                                           expected.is_extended_id, expected.is_error_frame,
                                           expected.is_remote_frame)
        assert bytes(record[2]) == bytes(expected.data)


@settings(max_examples=150, deadline=None)
@given(lines=st.lists(st.one_of(_canonical_lines, _odd_lines), min_size=1, max_size=12),
       chunk=st.sampled_from([1, 7, 64, 1 << 20]))
def test_candump_reader_equals_python_can_across_read_chunks(tmp_path_factory, lines, chunk):
    """Lines are matched in place in the read buffer: a line split across two reads, a last line
    without a newline and a gzip file give what python-can gives line by line."""
    text = "".join(line if line.endswith("\n") else line + "\n" for line in lines[:-1]) + lines[-1]
    expected = [_python_can(line + "\n") for line in text.split("\n")]
    if not text.endswith("\n"):
        expected[-1] = _python_can(text.split("\n")[-1])
    else:
        expected.pop()
    folder = tmp_path_factory.mktemp("chunks")
    plain, packed = folder / "many.log", folder / "many.log.gz"
    plain.write_bytes(text.encode("utf-8"))
    with gzip.open(packed, "wb") as f:
        f.write(text.encode("utf-8"))
    for path in (plain, packed):
        report = rp.ReadReport()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(rp, "_READ_CHUNK", chunk)
            got = list(rp.read_log(path, report))
        refused = [i + 1 for i, e in enumerate(expected) if isinstance(e, Exception)]
        assert [m.position for m in report.malformed] == [f"line {i}" for i in refused]
        wanted = [e for e in expected if isinstance(e, can.Message)]
        assert len(got) == len(wanted) and all(map(_same_message, got, wanted))
        assert report.bytes_read == plain.stat().st_size


def test_candump_output_is_byte_identical_to_python_cans_writer(tmp_path, config, small_log):
    """The replay's candump writer (no can.Message per frame) against can.Logger writing the
    same frames as can.Message objects."""
    out = tmp_path / "fast.log"
    result = rp.replay(small_log, out, config)
    assert result.frames_written > 100
    reference = tmp_path / "reference.log"
    writer = can.Logger(str(reference))
    for msg in can.LogReader(str(out)):
        writer.on_message_received(can.Message(timestamp=msg.timestamp,
                                               arbitration_id=msg.arbitration_id,
                                               data=msg.data, is_extended_id=False, is_rx=False))
    writer.stop()
    assert out.read_bytes() == reference.read_bytes()
    assert isinstance(rp.open_writer(tmp_path / "x.log", 0.0), rp.CandumpFrameWriter)


def test_a_blf_shorter_than_its_header_is_one_clear_error(tmp_path, capsys):
    from firmware_py.replay import main as replay_main
    short = tmp_path / "killed_logger.blf"
    short.write_bytes(b"LOGG\x90")
    assert replay_main([str(short), "-o", str(tmp_path / "out.log")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a BLF file" in err[0]

"""``python -m firmware_py replay IN -o OUT``: a recorded CAN log through the controller, offline.

The controller is the live one (``ControllerCore``) driven by the ``FrameTrigger``: its clock is
the log's timestamps, one cycle every ``runtime.period_s`` of log time (T_k = k * period), and
every received frame is handed over in log order, so it makes exactly the decisions the runtime
made (or would make) on the same frames. Frames the controller sends itself (DAMPER_CMD,
SUSP_STATUS) that a recorded log contains are not inputs: they are counted and skipped.

OUT receives what the controller sends (DAMPER_CMD then SUSP_STATUS each cycle, E2E-protected),
stamped with the cycle's log time, written by python-can's writer for OUT's extension (for
``.log`` its candump writer with a fast per-frame entry that writes the same bytes). The output
is byte-identical across runs for the same IN and configuration: the only wall-clock value
python-can writes (the ASC ``date`` header) is replaced by the log's first cycle time.

Reading is streamed (constant memory) and tolerant, per format:

- candump ``.log`` (also ``.log.gz``): a line in candump's own form (``(sec.usec) channel
  ID#DATA`` with an optional direction, classic data frame with a 3- or 8-digit ID) is parsed
  by a fast path that gives exactly what python-can's ``CanutilsLogReader`` gives for it; any
  other line goes to python-can's reader itself. A line that reader cannot parse is reported with
  its line number and skipped.
- ``.asc`` (also ``.asc.gz``): python-can's own reader runs on a line source that counts lines; a
  line the reader cannot parse is reported with its line number and skipped, and the same reader
  goes on with the next line (its header state, number base and trigger-block start time, is
  kept). Lines that are not frames (comments, statistics, unknown events) are ignored by
  python-can, not reported. ASC is read with absolute timestamps (the trigger block's start time
  + relative time), so a candump log converted to ASC keeps its cycle grid.
- ``.blf``: the file's objects are walked here with python-can's parser for each log container;
  a damaged container (bad zlib data) or object (bad signature, truncated) is reported with its
  file offset and the number of frames read so far, and reading resumes at the next ``LOBJ``
  signature. A damaged file header is fatal (no start time, no container layout).
- other python-can formats (``.csv``, ``.trc``, ``.mf4``, ``.db``): read with ``can.LogReader``;
  python-can cannot resume these after an error, so the first error is reported with the record
  index and the replay ends there with what was read.

Timestamps that go backwards (a merged or edited log) are reported and clamped to the previous
timestamp, as python-can's writers do: the live runtime never sees time run backwards.
"""
from __future__ import annotations

import argparse
import binascii
import collections
import datetime
import gzip
import io
import itertools
import json
import math
import os
import re
import struct
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import can
from can.io.blf import (BLFParseError, CAN_ERROR_EXT, CAN_FD_MESSAGE, CAN_FD_MESSAGE_64, CAN_MESSAGE,
                        CAN_MESSAGE2, LOG_CONTAINER, LOG_CONTAINER_STRUCT, NO_COMPRESSION,
                        OBJ_HEADER_BASE_STRUCT, ZLIB_DEFLATE)

from firmware_py import canlog
from firmware_py.codec import FrameDecoder, load_database, sent_frame_ids
from firmware_py.types import ControllerState, ControlMode

PROGRESS_EVERY_FRAMES = 4096
# Writers that serialise a message inside on_message_received and keep no reference to it: one
# Message object can be refilled for every output frame (Message() costs more than the write).
SERIALISING_WRITERS = frozenset((".log", ".asc", ".blf", ".csv", ".trc", ".txt"))
MALFORMED_SHOWN = 20
# BLF object types python-can's BLFReader turns into frames; every other object is skipped
FRAME_OBJECT_TYPES = frozenset((CAN_MESSAGE, CAN_MESSAGE2, CAN_FD_MESSAGE, CAN_FD_MESSAGE_64,
                                CAN_ERROR_EXT))


# ------------------------------------------------------------------------------------------
# Tolerant, streamed reading
# ------------------------------------------------------------------------------------------
@dataclass
class Malformed:
    position: str     # "line 17", "BLF offset 123456 (after frame 42)", "record 9"
    reason: str
    text: str = ""


@dataclass
class ReadReport:
    malformed: list[Malformed] = field(default_factory=list)
    malformed_count: int = 0
    stopped_early: bool = False   # a format python-can cannot resume
    bytes_read: int = 0
    # BLF objects that are not frames (outside log containers, or of a type python-can skips)
    skipped_objects: int = 0
    skipped_object_types: dict[int, int] = field(default_factory=dict)

    def skip_object(self, obj_type: int) -> None:
        self.skipped_objects += 1
        self.skipped_object_types[obj_type] = self.skipped_object_types.get(obj_type, 0) + 1

    def add(self, position: str, reason: str, text: str = "") -> None:
        self.malformed_count += 1
        # keep the first ones for the report; the count says how many there were
        if len(self.malformed) < 1000:
            self.malformed.append(Malformed(position, reason, text[:200]))


class _LineSource:
    """A text-file stand-in for python-can's text readers that counts lines and bytes.

    It hands out one persistent line iterator, so a reader made after a bad line continues
    after that line. Until the first frame it keeps the lines read (the header python-can
    parses: date, number base, timestamp format, trigger block), and it keeps the latest
    trigger-block line: a new reader fed these first is in the state the first one was in.
    """

    def __init__(self, binary_file, report: ReadReport):
        self._file = binary_file
        self._report = report
        self.line_no = 0
        self.last_line = ""
        self.prelude: list[str] = []   # the lines before the first frame
        self.in_prelude = True
        self.trigger_line = ""
        self._lines = self._iterate()

    def _iterate(self) -> Iterator[str]:
        report = self._report
        for raw in self._file:
            self.line_no += 1
            report.bytes_read += len(raw)
            line = raw.decode("utf-8", "replace")
            self.last_line = line
            if self.in_prelude:
                self.prelude.append(line)
            if line.lstrip()[:18].lower() == "begin triggerblock":
                self.trigger_line = line
            yield line

    def first_frame_read(self) -> None:
        """The line just read gave the first frame: the prelude is complete without it."""
        if self.in_prelude:
            self.in_prelude = False
            self.prelude.pop()

    def bad_line_read(self) -> None:
        """The line just read cannot be parsed: not part of what a new reader replays."""
        if self.in_prelude and self.prelude:
            self.prelude.pop()

    def restart(self) -> "_ReplayedLines":
        """Lines for a new reader: the prelude and trigger block again, then the rest."""
        replay = list(self.prelude)
        if self.trigger_line:
            replay.append(self.trigger_line)
        return _ReplayedLines(replay, self)

    def __iter__(self) -> Iterator[str]:
        return self._lines

    def __bool__(self) -> bool:  # python-can's ASCReader refuses a falsy file
        return True

    def close(self) -> None:
        self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed


class _ReplayedLines:
    """Some lines again (not counted), then the rest of a _LineSource."""

    def __init__(self, lines: list[str], source: _LineSource):
        self._lines = itertools.chain(lines, source)
        self._source = source

    def __iter__(self) -> Iterator[str]:
        return self._lines

    def __bool__(self) -> bool:
        return True

    def close(self) -> None:
        self._source.close()

    @property
    def closed(self) -> bool:
        return self._source.closed


def _open_binary(path: Path):
    if path.suffix.lower() == ".gz":
        return gzip.open(path, "rb")
    return open(path, "rb", buffering=1 << 20)


_format_suffix = canlog.format_suffix


# ------------------------------------------------------------------------------------------
# candump -L: fast path for canonical lines, python-can for the rest
# ------------------------------------------------------------------------------------------
# candump's own output: "(1700000000.123456) vcan0 110#0011223344556677" with an optional " R"
# or " T". Channel: printable ASCII without spaces (str.split() and bytes.split() agree on it).
# Nothing in the first branch but its final newline can match a newline, so it matches whole
# lines only; any other line is the second branch. One findall over a read buffer therefore
# gives every line in order, as a tuple of groups (no match object, no bytes object per line):
# a canonical line has its time stamp, any other line only its text (the last group).
_CANDUMP_LINES = re.compile(
    rb"\(([0-9]+\.[0-9]+)\) ([!-~]+) ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#((?:[0-9A-Fa-f]{2}){0,8})"
    rb"(?: ([RrTt]))?\r?\n|([^\n]*)\n")
_CAN_ERR_FLAG = 0x20000000
_CAN_ERR_BUSERROR = 0x00000080
_RX_MARKS = (b"", b"R", b"r")
_READ_CHUNK = 1 << 16


def _candump_slow(line: str) -> can.Message | None:
    """python-can's CanutilsLogReader on one line (None for a line it skips); raises what it
    raises."""
    reader = can.CanutilsLogReader(io.StringIO(line))
    try:
        return next(iter(reader), None)
    finally:
        reader.stop()


def _candump_message(stamp: bytes, channel_bytes: bytes, ident: bytes, data: bytes,
                     direction: bytes | None) -> can.Message:
    channel = channel_bytes.decode("ascii")
    payload = binascii.unhexlify(data)
    return can.Message(timestamp=float(stamp), arbitration_id=int(ident, 16) & 0x1FFFFFFF,
                       is_extended_id=len(ident) > 3, is_remote_frame=False, is_fd=False,
                       is_rx=direction in _RX_MARKS, bitrate_switch=False,
                       error_state_indicator=False, dlc=len(payload), data=bytearray(payload),
                       channel=int(channel) if channel.isdigit() else channel)


def _read_candump(path: Path, report: ReadReport, as_messages: bool) -> Iterator:
    """Messages (``as_messages``) or replay records (see ``_records``) of a candump log.

    A line in candump's own form is parsed here and gives exactly what python-can's
    ``CanutilsLogReader`` gives for it (tests/test_replay.py checks both line by line and across
    read chunks); error frames (ID with CAN_ERR_FLAG and CAN_ERR_BUSERROR) and every other line
    go to python-can's reader."""
    lines_of = _CANDUMP_LINES.findall
    unhexlify = binascii.unhexlify
    with _open_binary(path) as f:
        line_no = 0
        tail = b""
        while True:
            chunk = f.read(_READ_CHUNK)
            report.bytes_read += len(chunk)
            if chunk:
                buf = tail + chunk if tail else chunk
                end = buf.rfind(b"\n") + 1
                if not end:
                    tail = buf
                    continue
                tail = buf[end:]
            elif tail:
                # the last line has no newline: candump's form without one is still candump's
                buf, tail = tail + b"\n", b""
                end = len(buf)
            else:
                return
            for stamp, channel, ident, data, direction, other in lines_of(buf, 0, end):
                line_no += 1
                if stamp:
                    can_id = int(ident, 16)
                    if not (can_id & _CAN_ERR_FLAG and can_id & _CAN_ERR_BUSERROR):
                        if as_messages:
                            yield _candump_message(stamp, channel, ident, data, direction)
                        else:
                            yield (float(stamp), can_id & 0x1FFFFFFF, unhexlify(data),
                                   len(ident) > 3, False, False)
                        continue
                    # an error frame: python-can's reader makes the Message
                    text = f"({stamp.decode()}) {channel.decode()} {ident.decode()}#{data.decode()}"
                    text += f" {direction.decode()}\n" if direction else "\n"
                else:
                    text = other.decode("utf-8", "replace") + ("\n" if chunk else "")
                try:
                    msg = _candump_slow(text)
                except Exception as exc:  # noqa: BLE001 - any parse error of one line is that line's
                    report.add(f"line {line_no}", f"{type(exc).__name__}: {exc}", text.strip())
                    continue
                if msg is not None:
                    yield msg if as_messages else _record(msg)


def _record(msg: can.Message) -> tuple:
    return (msg.timestamp, msg.arbitration_id, msg.data or b"", msg.is_extended_id,
            msg.is_error_frame, msg.is_remote_frame)


def _read_text(path: Path, kind: str, report: ReadReport) -> Iterator[can.Message]:
    if kind == ".log":
        yield from _read_candump(path, report, as_messages=True)
        return
    source = _LineSource(_open_binary(path), report)
    lines = source
    while True:
        # After a bad line python-can's generator has ended: a new reader, given the header
        # and the trigger block again (its number base and start time), goes on after it.
        reader = can.ASCReader(lines, relative_timestamp=False)
        try:
            for msg in reader:
                if source.in_prelude:
                    source.first_frame_read()
                yield msg
            return
        except Exception as exc:  # noqa: BLE001 - any parse error of one line is that line's
            report.add(f"line {source.line_no}", f"{type(exc).__name__}: {exc}",
                       source.last_line.strip())
            source.bad_line_read()
        if source.closed:
            return
        lines = source.restart()


class _ResilientBLF:
    """Walks a BLF file's objects and its log containers' objects here; python-can's public
    ``BLFReader`` decodes the frames.

    Each run of intact objects of a container is handed to a ``can.BLFReader`` over an
    in-memory file: this file's own header and one uncompressed log container holding just
    those objects, so python-can computes the same timestamps as on the whole file and never
    sees a damaged object. An object split across containers is joined here; one python-can
    cannot decode is isolated (each object of that run on its own) and skipped with its offset.
    """

    def __init__(self, path: Path, report: ReadReport):
        self.report = report
        try:
            reader = can.BLFReader(str(path))  # parses (and validates) the file header
        except struct.error as exc:  # shorter than a file header: a logger killed before flushing
            raise BLFParseError(f"not a BLF file (header unreadable: {exc})") from None
        self.file = reader.file
        header_size = self.file.tell()
        self.file.seek(0)
        self.file_header = self.file.read(header_size)
        self._reader = reader
        self.frames = 0
        self.tail = b""            # the first part of an object that continues in the next container

    def _resync(self, start: int) -> bool:
        """Seek to the next b'LOBJ' at or after file offset ``start``; False at EOF."""
        self.file.seek(start)
        carry = b""
        offset = start
        while True:
            chunk = self.file.read(1 << 16)
            if not chunk:
                return False
            data = carry + chunk
            found = data.find(b"LOBJ")
            if found >= 0:
                self.file.seek(offset - len(carry) + found)
                return True
            carry = data[-3:]
            offset += len(chunk)

    def __iter__(self) -> Iterator[can.Message]:
        f = self.file
        base_size = OBJ_HEADER_BASE_STRUCT.size
        try:
            while True:
                object_start = f.tell()
                header = f.read(base_size)
                if not header:
                    return
                self.report.bytes_read = object_start + len(header)
                if len(header) < base_size:
                    self.report.add(f"BLF offset {object_start} (after frame {self.frames})",
                                    "truncated object header at end of file")
                    return
                signature, _, _, obj_size, obj_type = OBJ_HEADER_BASE_STRUCT.unpack(header)
                if signature != b"LOBJ" or obj_size < base_size:
                    self.report.add(f"BLF offset {object_start} (after frame {self.frames})",
                                    "corrupt object header; skipped to the next object")
                    self.tail = b""   # its second half is lost: no made-up frame from the first
                    if not self._resync(object_start + 1):
                        return
                    continue
                body = f.read(obj_size - base_size)
                f.read(obj_size % 4)
                truncated = len(body) < obj_size - base_size
                if obj_type != LOG_CONTAINER:
                    self.report.skip_object(obj_type)
                    if truncated:
                        self.report.add(f"BLF offset {object_start} (after frame {self.frames})",
                                        "truncated object at end of file")
                    continue
                yield from self._container(body, object_start, truncated)
        finally:
            self._reader.stop()

    def _container(self, body: bytes, offset: int, truncated: bool) -> Iterator[can.Message]:
        where = f"BLF offset {offset} (after frame {self.frames})"
        if len(body) < LOG_CONTAINER_STRUCT.size:
            self.report.add(where, "truncated log container")
            self.tail = b""
            return
        method, _ = LOG_CONTAINER_STRUCT.unpack_from(body)
        payload = body[LOG_CONTAINER_STRUCT.size:]
        if method == NO_COMPRESSION:
            data = payload
        elif method == ZLIB_DEFLATE:
            try:
                # a decompressobj returns what it can of a truncated stream
                data = zlib.decompressobj().decompress(payload)
            except zlib.error as exc:
                self.report.add(where, f"log container not decompressible ({exc}); skipped")
                self.tail = b""
                return
        else:
            self.report.add(where, f"unknown container compression {method}; skipped")
            self.tail = b""
            return
        if truncated:
            self.report.add(where, "log container truncated at end of file; frames up to the cut kept")
        yield from self._parse(data, where)

    def _parse(self, data: bytes, where: str) -> Iterator[can.Message]:
        """The container's complete objects, in runs of intact ones, through python-can; the
        last, incomplete one waits for the next container (as python-can's reader does)."""
        buffer = self.tail + data if self.tail else data
        base_size = OBJ_HEADER_BASE_STRUCT.size
        size = len(buffer)
        run: list[tuple[int, int, bool]] = []   # (start, end, is a frame) of the run's intact objects
        pos = 0
        while True:
            # padding between objects: python-can looks for the next signature within 8 bytes
            found = buffer.find(b"LOBJ", pos, pos + 8)
            if found < 0 and pos + 8 > size:
                break
            if found >= 0 and found + base_size > size:
                break                        # the object's header continues in the next container
            obj_size = OBJ_HEADER_BASE_STRUCT.unpack_from(buffer, found)[3] if found >= 0 else 0
            if found < 0 or obj_size < base_size:
                bad = pos if found < 0 else found
                self.report.add(f"{where}, object at container byte {bad}",
                                "corrupt object (bad signature or size); skipped to the next object")
                yield from self._decode_run(buffer, run, where)
                run = []
                nxt = buffer.find(b"LOBJ", bad + 1)
                if nxt < 0:
                    self.tail = b""
                    return
                pos = nxt
                continue
            end = found + obj_size
            if end > size:
                break                        # the object continues in the next container
            obj_type = OBJ_HEADER_BASE_STRUCT.unpack_from(buffer, found)[4]
            is_frame = obj_type in FRAME_OBJECT_TYPES
            if not is_frame:
                self.report.skip_object(obj_type)
            run.append((found, end, is_frame))
            pos = end
        yield from self._decode_run(buffer, run, where)
        self.tail = buffer[pos:]

    def _container_file(self, objects: bytes) -> io.BytesIO:
        size = OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(objects)
        return io.BytesIO(b"".join((
            self.file_header,
            OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1, size, LOG_CONTAINER),
            LOG_CONTAINER_STRUCT.pack(NO_COMPRESSION, len(objects)), objects, bytes(size % 4))))

    def _decode(self, objects: bytes) -> list[can.Message]:
        reader = can.BLFReader(self._container_file(objects))
        try:
            return list(reader)
        finally:
            reader.stop()

    def _decode_run(self, buffer: bytes, run: list[tuple[int, int, bool]],
                    where: str) -> Iterator[can.Message]:
        """One frame per frame object; when python-can raises or gives fewer (it drops an
        object it cannot unpack or whose header version it does not know), each object on its
        own, so the one it cannot decode is reported and the others kept."""
        if not run:
            return
        try:
            messages = self._decode(buffer[run[0][0]:run[-1][1]])
        except Exception:  # noqa: BLE001 - python-can's error on one of these objects: find it
            messages = None
        if messages is None or len(messages) != sum(is_frame for _, _, is_frame in run):
            messages = []
            for start, end, is_frame in run:
                try:
                    decoded = self._decode(buffer[start:end])
                except Exception as exc:  # noqa: BLE001 - that object's own error
                    decoded, reason = [], f"{type(exc).__name__}: {exc}"
                else:
                    reason = "no frame from it"
                if is_frame and not decoded:
                    self.report.add(f"{where}, object at container byte {start}",
                                    f"frame object python-can cannot decode ({reason}); skipped")
                messages.extend(decoded)
        self.frames += len(messages)
        yield from messages


def _read_generic(path: Path, report: ReadReport) -> Iterator[can.Message]:
    index = 0
    reader = can.LogReader(str(path))
    try:
        for msg in reader:
            index += 1
            yield msg
    except Exception as exc:  # noqa: BLE001
        report.add(f"record {index + 1}", f"{type(exc).__name__}: {exc}; python-can cannot "
                   "resume this format, the rest of the log is not read")
        report.stopped_early = True
    finally:
        reader.stop()


def _records(path: Path, report: ReadReport) -> Iterator[tuple]:
    """What the replay needs of each frame, as a tuple (timestamp, arbitration_id, data,
    is_extended, is_error_frame, is_remote_frame): candump lines on the fast path never become
    a can.Message (its construction costs more than the parse)."""
    kind = _format_suffix(path)
    if kind == ".log":
        return _read_candump(path, report, as_messages=False)
    return map(_record, read_log(path, report))


def read_log(path: str | os.PathLike, report: ReadReport | None = None) -> Iterator[can.Message]:
    """Messages of any python-can log, streamed; malformed input goes to ``report``."""
    path = Path(path)
    report = report if report is not None else ReadReport()
    kind = _format_suffix(path)
    if kind in (".log", ".asc"):
        return _read_text(path, kind, report)
    if kind == ".blf" and path.suffix.lower() == ".blf":
        return iter(_ResilientBLF(path, report))
    return _read_generic(path, report)


# ------------------------------------------------------------------------------------------
# Deterministic writers
# ------------------------------------------------------------------------------------------
class DeterministicASCWriter(can.ASCWriter):
    """python-can's ASC writer whose ``date`` header is the log's start time, not the wall
    clock, and whose trigger block starts on the first timestamp truncated to a millisecond
    (the header's resolution, written with three digits), so reading it back with absolute
    timestamps restores every timestamp to the microsecond."""

    def __init__(self, file, start_timestamp: float, **kwargs: Any):
        self._start_ms = math.floor(start_timestamp * 1000.0) / 1000.0
        self._header_date = datetime.datetime.fromtimestamp(self._start_ms)
        super().__init__(file, **kwargs)
        # python-can has written the ASC header with the wall clock's date: the same header
        # again, from the start of the file, with the log's start
        self.file.seek(0)
        self.file.truncate()
        self.file.write(f"date {self._start_text()}\nbase hex  timestamps absolute\n"
                        "internal events logged\n")

    def _start_text(self) -> str:
        # The milliseconds zero-padded (python-can 4.6 writes 2 ms as ".2", which its reader
        # and CANoe take as 200 ms).
        dt = self._header_date
        return dt.strftime(f"%a %b %d %H:%M:%S.{dt.microsecond // 1000:03d} %Y")

    def log_event(self, message: str, timestamp: float | None = None) -> None:
        if not self.header_written:
            self.header_written = True
            self.started = self.last_timestamp = self._start_ms
            self.file.write(f"Begin Triggerblock {self._start_text()}\n")
            super().log_event("Start of measurement", self._start_ms)
        super().log_event(message, timestamp)


class CandumpFrameWriter(can.CanutilsLogWriter):
    """python-can's candump writer with one more entry point for the replay's own frames:
    ``write_frame(t, id, data)`` writes exactly the line ``on_message_received`` writes for a
    standard data frame without channel, sent (is_rx False), but without a can.Message and its
    attribute traffic per frame (tests/test_replay.py checks the bytes against python-can)."""

    def write_frame(self, timestamp: float, frame_id: int, data: bytes) -> None:
        self.write_frames(timestamp, ((frame_id, data),))

    def write_frames(self, timestamp: float, frames) -> None:
        """``write_frame`` for each (id, data) of one cycle: the time is formatted once."""
        if self.last_timestamp is None:
            self.last_timestamp = timestamp or 0.0
        if timestamp < self.last_timestamp:
            timestamp = self.last_timestamp
        head = f"({timestamp:f}) {self.channel} "
        text = ""
        for frame_id, data in frames:
            text += f"{head}{frame_id:03X}#{data.hex().upper()} T\n"
        self.file.write(text)


def open_writer(path: str | os.PathLike, start_timestamp: float, **kwargs: Any) -> can.Listener:
    """python-can's writer for the suffix of ``path``; ASC gets the deterministic header."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if _format_suffix(path) == ".asc" and path.suffix.lower() == ".asc":
        return DeterministicASCWriter(str(path), start_timestamp, **kwargs)
    if path.suffix.lower() == ".log" and not kwargs:
        return CandumpFrameWriter(str(path))
    return can.Logger(str(path), **kwargs)


def convert_log(src: str | os.PathLike, dst: str | os.PathLike) -> ReadReport:
    """Copy every frame of ``src`` to ``dst`` (formats from the suffixes), streamed."""
    report = ReadReport()
    writer = None
    try:
        for msg in read_log(src, report):
            if writer is None:
                writer = open_writer(dst, msg.timestamp)
            writer.on_message_received(msg)
    finally:
        if writer is None:
            writer = open_writer(dst, 0.0)
        writer.stop()
    return report


# ------------------------------------------------------------------------------------------
# Replay
# ------------------------------------------------------------------------------------------
@dataclass
class ReplayResult:
    # plain dicts where the replay counts per frame or per cycle (a Counter increment costs
    # three times as much)
    frames_read: dict[int, int] = field(default_factory=dict)  # ID -> frames
    own_frames_skipped: collections.Counter = field(default_factory=collections.Counter)
    error_frames: int = 0
    remote_frames: int = 0
    extended_frames: int = 0
    backwards_timestamps: int = 0
    frames_written: int = 0
    cycles: int = 0
    first_timestamp: float | None = None
    last_timestamp: float | None = None
    status_flag_cycles: dict[int, int] = field(default_factory=dict)  # SUSP_STATUS fault bits -> cycles
    wall_time_s: float = 0.0
    read: ReadReport = field(default_factory=ReadReport)
    core: Any = None

    @property
    def frames_total(self) -> int:
        return (sum(self.frames_read.values()) + sum(self.own_frames_skipped.values())
                + self.error_frames + self.remote_frames + self.extended_frames)


def _progress_bar(path: Path, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm  # noqa: PLC0415 - only for terminals
    except ImportError:        # tqdm comes with the [sim] extra; a base install replays without a bar
        return None

    total = path.stat().st_size if path.suffix.lower() != ".gz" else None
    return tqdm(total=total, unit="B", unit_scale=True, desc=f"replay {path.name}",
                file=sys.stderr, dynamic_ncols=True)


def replay(in_path: str | os.PathLike, out_path: str | os.PathLike | None, config,
           mode: ControlMode | None = None, *, progress: bool = False,
           core_factory: Callable | None = None) -> ReplayResult:
    """Replay ``in_path`` through a fresh controller; write its frames to ``out_path``
    (None: do not write). Returns counts, the core (state, transitions, stats) and timing."""
    from firmware_py.runtime import ControllerCore  # noqa: PLC0415
    from firmware_py.scheduler import FrameTrigger  # noqa: PLC0415

    in_path = Path(in_path)
    result = ReplayResult()
    core = (core_factory or ControllerCore)(config, mode)
    result.core = core
    trigger = FrameTrigger(core, config.runtime.period_s)
    own_ids = sent_frame_ids(core.db)
    records = _records(in_path, result.read)
    feed = trigger.feed
    core_on_frame = core.on_frame
    next_cycle_t = None
    bar = _progress_bar(in_path, progress)
    writer = None
    candump = None
    reuse = False
    out_msg = None
    make_message = can.Message
    frames_read = result.frames_read
    flag_cycles = result.status_flag_cycles
    last_t = -math.inf
    n = 0
    wall = time.perf_counter()
    try:
        for t, frame_id, data, extended, error, remote in records:
            n += 1
            if bar is not None and n % PROGRESS_EVERY_FRAMES == 0:
                bar.update(result.read.bytes_read - bar.n)
            if error or remote or extended:
                if error:
                    result.error_frames += 1
                elif remote:
                    result.remote_frames += 1
                else:
                    result.extended_frames += 1
            elif frame_id in own_ids:
                # not an input; its time stamp (cycle time or reception) is not checked
                result.own_frames_skipped[frame_id] += 1
                continue
            else:
                try:
                    frames_read[frame_id] += 1
                except KeyError:
                    frames_read[frame_id] = 1
            if t < last_t:
                result.backwards_timestamps += 1
                if result.backwards_timestamps <= MALFORMED_SHOWN:
                    result.read.add(f"frame {n}", f"timestamp {t:.6f} before the previous "
                                    f"{last_t:.6f}; clamped")
                t = last_t
            last_t = t
            if result.first_timestamp is None:
                result.first_timestamp = t
            if next_cycle_t is not None and next_cycle_t > t:
                # FrameTrigger.feed's common case (no cycle due before this frame), inline
                core_on_frame(frame_id, data, t, extended, error, remote)
                continue
            cycles = feed(frame_id, data, t, extended, error, remote)
            next_cycle_t = trigger.next_cycle_time
            if not cycles:
                continue
            if writer is None and out_path is not None:
                writer = open_writer(out_path, cycles[0][0])
                reuse = _format_suffix(Path(out_path)) in SERIALISING_WRITERS
                out_msg = make_message(arbitration_id=0, is_extended_id=False, is_rx=False,
                                       check=False)
                candump = writer if isinstance(writer, CandumpFrameWriter) else None
            for t_cycle, frames in cycles:
                flags = int(core.faults)
                try:
                    flag_cycles[flags] += 1
                except KeyError:
                    flag_cycles[flags] = 1
                if candump is not None:
                    candump.write_frames(t_cycle, frames)
                elif writer is not None:
                    for frame_id, data in frames:
                        if reuse:
                            out_msg.timestamp = t_cycle
                            out_msg.arbitration_id = frame_id
                            out_msg.data = data
                            out_msg.dlc = len(data)
                            writer.on_message_received(out_msg)
                        else:
                            writer.on_message_received(make_message(
                                timestamp=t_cycle, arbitration_id=frame_id, data=data,
                                is_extended_id=False, is_rx=False, check=False))
                result.frames_written += len(frames)
            result.cycles += len(cycles)
    finally:
        result.last_timestamp = last_t if last_t > -math.inf else None
        if writer is None and out_path is not None:
            # an empty log still gives an (empty) output, so scripts find the file they asked for
            writer = open_writer(out_path, result.first_timestamp or 0.0)
        if writer is not None:
            writer.stop()
        if bar is not None:
            bar.update(result.read.bytes_read - bar.n)
            bar.close()
        result.wall_time_s = time.perf_counter() - wall
    return result


# ------------------------------------------------------------------------------------------
# Summary
# ------------------------------------------------------------------------------------------
def _hex_counter(counter) -> dict[str, int]:
    return {f"0x{k:03X}": v for k, v in sorted(counter.items())}


def summary(result: ReplayResult, in_path: str | os.PathLike, out_path) -> dict:
    """The ``--json`` object."""
    from firmware_py.runtime import Fault  # noqa: PLC0415

    core = result.core
    stats = core.stats
    flag_cycles: dict[str, int] = collections.Counter()
    for value, count in result.status_flag_cycles.items():
        for bit in Fault:
            if value & bit:
                flag_cycles[bit.name] += count
    total_cycles = max(1, result.cycles)
    duration = ((result.last_timestamp - result.first_timestamp)
                if result.first_timestamp is not None and result.last_timestamp is not None else 0.0)
    frames = result.frames_total
    e2e = {f"0x{k:03X}": {name: getattr(c, name) for name in
                          ("ok", "repeated", "wrong_sequence", "lost", "wrong_crc", "wrong_length")}
           for k, c in sorted(stats.e2e.items())}
    return {
        "input": str(in_path),
        "output": str(out_path) if out_path is not None else None,
        "frames": {
            "total": frames,
            "received_by_id": _hex_counter(result.frames_read),
            "unknown_ids": _hex_counter(stats.ignored_ids),
            "unknown_id_frames": sum(stats.ignored_ids.values()),
            "own_frames_skipped": _hex_counter(result.own_frames_skipped),
            "error_frames": result.error_frames,
            "remote_frames": result.remote_frames,
            "extended_frames": result.extended_frames,
            "written": result.frames_written,
        },
        "malformed": {
            "count": result.read.malformed_count,
            "stopped_early": result.read.stopped_early,
            "first": [{"position": m.position, "reason": m.reason, "text": m.text}
                      for m in result.read.malformed[:MALFORMED_SHOWN]],
            "backwards_timestamps": result.backwards_timestamps,
            "blf_objects_skipped": result.read.skipped_objects,
            "blf_objects_skipped_by_type": {str(k): v for k, v in
                                            sorted(result.read.skipped_object_types.items())},
        },
        "log_time": {"first_s": result.first_timestamp, "last_s": result.last_timestamp,
                     "duration_s": duration},
        "cycles": result.cycles,
        "faults": {
            "status_flag_cycles": dict(sorted(flag_cycles.items())),
            "e2e": e2e,
            "timeouts": _hex_counter(stats.timeouts),
            "plausibility": dict(sorted(stats.plausibility.items())),
            "plausibility_by_signal": {f"{s}:{k}": v for (s, k), v in
                                       sorted(stats.plausibility_by_signal.items())},
            "bus_errors": dict(stats.bus_errors),
            "overruns": stats.overruns,
            "mode_req_invalid": stats.mode_req_invalid,
            "mode_req_lost": stats.mode_req_lost,
            "control_law_errors": stats.law_errors,
        },
        "state_share": {state.name: stats.state_cycles.get(state, 0) / total_cycles
                        for state in ControllerState},
        "final": {"state": core.state.name, "active_mode": core.active_mode.cli_name},
        "transitions": [{"t_s": tr.t_s, "from": tr.from_state.name, "to": tr.to_state.name,
                         "cause": tr.cause} for tr in core.transitions],
        "performance": {
            "wall_time_s": result.wall_time_s,
            "frames_per_s": frames / result.wall_time_s if result.wall_time_s > 0 else None,
            "realtime_factor": duration / result.wall_time_s if result.wall_time_s > 0 else None,
        },
    }


# ------------------------------------------------------------------------------------------
# Compare
# ------------------------------------------------------------------------------------------
@dataclass
class Difference:
    index: int
    time_s: float | None
    frame: str
    signal: str
    out_value: Any
    ref_value: Any


def signal_tolerances(db=None) -> dict[tuple[int, str], float]:
    """Half an LSB of every signal's DBC scaling: the tolerance of ``--compare``."""
    db = db or load_database()
    return {(m.frame_id, s.name): 0.5 * abs(s.scale) for m in db.messages for s in m.signals}


def compare_logs(out_path, ref_path, *, time_tolerance_s: float = 1e-6,
                 max_differences: int = 10) -> tuple[int, int, list[Difference]]:
    """(frames in OUT, frames in REF, first differences). Frames must match one to one in
    order and ID; signals within half an LSB; times within ``time_tolerance_s``."""
    db = load_database()
    decoder = FrameDecoder(db)
    tolerance = signal_tolerances(db)
    diffs: list[Difference] = []
    n_out = n_ref = 0
    out_iter = read_log(out_path)
    ref_iter = read_log(ref_path)
    sentinel = object()
    index = 0
    while True:
        a = next(out_iter, sentinel)
        b = next(ref_iter, sentinel)
        if a is sentinel and b is sentinel:
            break
        index += 1
        if a is not sentinel:
            n_out += 1
        if b is not sentinel:
            n_ref += 1
        if len(diffs) >= max_differences:
            continue  # keep counting frames for the totals
        if a is sentinel or b is sentinel:
            present = b if a is sentinel else a
            diffs.append(Difference(index, present.timestamp, _frame_name(decoder, present),
                                    "<frame>", "missing" if a is sentinel else "present",
                                    "present" if a is sentinel else "missing"))
            continue
        diffs.extend(_compare_frames(index, a, b, decoder, tolerance, time_tolerance_s))
    return n_out, n_ref, diffs[:max_differences]


def _frame_name(decoder: FrameDecoder, msg: can.Message) -> str:
    m = decoder.message(msg.arbitration_id)
    return f"0x{msg.arbitration_id:03X} {m.name}" if m else f"0x{msg.arbitration_id:03X}"


def _compare_frames(index, a, b, decoder, tolerance, time_tolerance_s) -> list[Difference]:
    name = _frame_name(decoder, a)
    if a.arbitration_id != b.arbitration_id:
        return [Difference(index, a.timestamp, name, "<id>", f"0x{a.arbitration_id:03X}",
                           f"0x{b.arbitration_id:03X}")]
    out: list[Difference] = []
    if abs(a.timestamp - b.timestamp) > time_tolerance_s:
        out.append(Difference(index, a.timestamp, name, "<time>", f"{a.timestamp:.6f}",
                              f"{b.timestamp:.6f}"))
    data_a, data_b = bytes(a.data), bytes(b.data)
    if len(data_a) != len(data_b):
        out.append(Difference(index, a.timestamp, name, "<length>", len(data_a), len(data_b)))
        return out
    values_a = decoder.decode(a.arbitration_id, data_a) if decoder.message(a.arbitration_id) else None
    if values_a is None:
        if data_a != data_b:
            out.append(Difference(index, a.timestamp, name, "<data>", data_a.hex(), data_b.hex()))
        return out
    values_b = decoder.decode(b.arbitration_id, data_b)
    for signal, va in values_a.items():
        vb = values_b[signal]
        if abs(float(va) - float(vb)) > tolerance[(a.arbitration_id, signal)]:
            out.append(Difference(index, a.timestamp, name, signal, va, vb))
    return out


def format_differences(n_out: int, n_ref: int, diffs: list[Difference], out_path, ref_path) -> str:
    lines = [f"compare {out_path} ({n_out} frames) with {ref_path} ({n_ref} frames): "
             + ("identical within tolerance" if not diffs and n_out == n_ref else "DIFFERENT")]
    if n_out != n_ref:
        lines.append(f"  frame count differs: {n_out} vs {n_ref}")
    if diffs:
        lines.append("  first differences (tolerance: half an LSB of the DBC scaling):")
        lines.append(f"  {'#':>7}  {'time [s]':>18}  {'frame':<18} {'signal':<20} {'out':>14} {'ref':>14}")
        for d in diffs:
            t = f"{d.time_s:.6f}" if d.time_s is not None else "—"
            lines.append(f"  {d.index:>7}  {t:>18}  {d.frame:<18} {d.signal:<20} "
                         f"{d.out_value!s:>14} {d.ref_value!s:>14}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------
EXIT_OK = 0          # replayed (and, with --compare, identical within tolerance)
EXIT_DIFFERENT = 1   # --compare found differences
EXIT_USAGE = 2       # bad arguments or configuration: a missing input, a suffix python-can
                     # cannot read or write, an optional package the format needs, a damaged file
EXIT_IO = 3          # the input cannot be read or the output written (permissions, disk, ...)

class ReplayUsageError(ValueError):
    """A bad input the user can fix; its text is the one line to print."""


def _check_format(path: Path, role: str, supported) -> None:
    """Refuses, before anything is read or written, a suffix python-can has no reader or writer
    for and a format whose optional package is missing."""
    problem = canlog.log_format_problem(path, role, supported)
    if problem is not None:
        raise ReplayUsageError(problem)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m firmware_py replay",
        description="Replay a recorded CAN log through the controller (log time, 100 Hz cycles).",
        epilog="exit status: 0 ok, 1 --compare found differences, 2 usage or configuration "
               "(missing input, unknown suffix, missing optional package, damaged file), "
               "3 I/O error reading the input or writing the output")
    parser.add_argument("input", help="CAN log (candump -L .log, .asc, .blf, ... ; .gz for text)")
    parser.add_argument("-o", "--output", required=True,
                        help="frames the controller sends, format from the extension")
    parser.add_argument("--config", help="configuration file (merged over the defaults)")
    parser.add_argument("--mode", choices=("sky-cg", "sky-ra", "comfort-ra", "safe"),
                        help="mode until the log's first ModeReq (default: controller.default_mode)")
    parser.add_argument("--compare", metavar="REF",
                        help="compare OUTPUT with a reference output; exit 1 when they differ")
    parser.add_argument("--time-tolerance", type=float, default=1e-6,
                        help="allowed timestamp difference for --compare (s, default 1e-6)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="on an error, show the traceback too")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return _main(args)
    except ReplayUsageError as exc:
        if args.verbose:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _main(args: argparse.Namespace) -> int:
    from firmware_py.config import load_config  # noqa: PLC0415
    from can.io.logger import MESSAGE_WRITERS  # noqa: PLC0415
    from can.io.player import MESSAGE_READERS  # noqa: PLC0415

    config = load_config(args.config)
    mode = ControlMode.from_cli(args.mode) if args.mode else None
    in_path = Path(args.input)
    out_path = Path(args.output)
    if not in_path.is_file():
        raise ReplayUsageError(f"{in_path}: no such file: give the path of a recorded CAN log")
    _check_format(in_path, "input", MESSAGE_READERS)
    _check_format(out_path, "output", MESSAGE_WRITERS)
    if args.compare:
        _check_format(Path(args.compare), "reference", MESSAGE_READERS)
        if not Path(args.compare).is_file():
            raise ReplayUsageError(f"{args.compare}: no such file: give --compare the path of a "
                                   "reference output")
    try:
        result = replay(in_path, out_path, config, mode, progress=sys.stderr.isatty())
    except BLFParseError as exc:
        raise ReplayUsageError(f"{in_path}: {exc}: the file is damaged or not a BLF log") from exc
    except OSError as exc:
        if args.verbose:
            raise
        # exc.filename says which side failed: the input or the output (its directory)
        where = exc.filename or in_path
        print(f"error: {where}: {exc.strerror or exc}: check that the input is readable and the "
              "output's directory writable", file=sys.stderr)
        return EXIT_IO
    except ValueError as exc:
        raise ReplayUsageError(f"{in_path}: {exc}") from exc
    for m in result.read.malformed[:MALFORMED_SHOWN]:
        print(f"warning: {in_path}: {m.position}: {m.reason}"
              + (f": {m.text!r}" if m.text else ""), file=sys.stderr)
    if result.read.malformed_count > MALFORMED_SHOWN:
        print(f"warning: {in_path}: {result.read.malformed_count - MALFORMED_SHOWN} more malformed "
              "records", file=sys.stderr)
    if result.read.skipped_objects:
        print(f"warning: {in_path}: {result.read.skipped_objects} BLF object(s) skipped (types "
              f"{_type_counts(result.read.skipped_object_types)}): not CAN frames",
              file=sys.stderr)
    info = summary(result, in_path, args.output)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        perf = info["performance"]
        print(f"{in_path}: {info['frames']['total']} frames, {result.cycles} cycles, "
              f"{result.frames_written} frames written to {args.output}; final state "
              f"{info['final']['state']}; {len(info['transitions'])} transitions; "
              f"{perf['frames_per_s'] or 0:.0f} frames/s", file=sys.stderr)
    if args.compare:
        try:
            n_out, n_ref, diffs = compare_logs(args.output, args.compare,
                                               time_tolerance_s=args.time_tolerance)
        except OSError as exc:
            if args.verbose:
                raise
            print(f"error: {exc.filename or args.compare}: {exc.strerror or exc}", file=sys.stderr)
            return EXIT_IO
        print(format_differences(n_out, n_ref, diffs, args.output, args.compare),
              file=sys.stderr if args.json else sys.stdout)
        if diffs or n_out != n_ref:
            return EXIT_DIFFERENT
    return EXIT_OK


def _type_counts(types: dict[int, int]) -> str:
    return ", ".join(f"{t}: {n}" for t, n in sorted(types.items()))

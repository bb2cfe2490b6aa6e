"""Frame codecs generated from the DBC, with AUTOSAR E2E Profile 1 on every frame.

cantools does the bit layout (never hand-packed bytes); ``autosar-e2e`` computes the CRC-8
(SAE J1850) over all 8 bytes with data ID = CAN ID, mode BOTH. The transmitter owns one alive
counter per frame ID (0..14); the receiver checks length, CRC and the counter sequence per ID.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from functools import lru_cache
import cantools
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from dbc import dbc_path

COUNTER_MODULO = 15  # Profile 1 alive counter runs 0..14; 15 is never sent
CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"

STRUT_POS = 0x110
IMU_ACCEL = 0x120
IMU_RATE = 0x121
SUSP_MODE_REQ = 0x140
DAMPER_CMD = 0x200
SUSP_STATUS = 0x210


@lru_cache(maxsize=4)
def load_database(path: str | None = None) -> cantools.database.can.Database:
    """The project's DBC (or another file with the same contract, for tools and tests)."""
    return cantools.database.load_file(str(path or dbc_path()), strict=True)


def received_frame_ids(db=None) -> frozenset[int]:
    """Frames the controller (node SUSP) receives: sent by anyone else."""
    db = db or load_database()
    return frozenset(m.frame_id for m in db.messages if "SUSP" not in m.senders)


def sent_frame_ids(db=None) -> frozenset[int]:
    db = db or load_database()
    return frozenset(m.frame_id for m in db.messages if "SUSP" in m.senders)


def cycle_time_s(frame_id: int, db=None) -> float:
    db = db or load_database()
    return db.get_message_by_frame_id(frame_id).cycle_time / 1000.0


class E2EStatus(enum.Enum):
    OK = "ok"                    # accepted
    INITIAL = "initial"          # accepted: first frame of this ID (no sequence to check yet)
    REPEATED = "repeated"        # discarded: same counter as the last accepted frame
    WRONG_SEQUENCE = "wrong_sequence"  # discarded: counter jumped; the lost frames are counted
    WRONG_CRC = "wrong_crc"      # discarded
    WRONG_LENGTH = "wrong_length"  # discarded

    @property
    def accepted(self) -> bool:
        return self in (E2EStatus.OK, E2EStatus.INITIAL)


class FrameEncoder:
    """Encodes and E2E-protects the frames of one sender; one alive counter per frame ID."""

    def __init__(self, db=None):
        self.db = db or load_database()
        self._messages = {m.name: m for m in self.db.messages}
        self._counters: dict[int, int] = {}

    def encode(self, name: str, signals: dict[str, float]) -> tuple[int, bytes]:
        """Returns (frame_id, 8 protected bytes). Signals outside their DBC range raise."""
        msg = self._messages[name]
        counter = self._counters.get(msg.frame_id, 0)
        self._counters[msg.frame_id] = (counter + 1) % COUNTER_MODULO
        values = dict(signals)
        values[CRC_SIGNAL] = 0
        values[COUNTER_SIGNAL] = counter
        data = bytearray(msg.encode(values, scaling=True, padding=False, strict=True))
        e2e_p01_protect(data, msg.frame_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        return msg.frame_id, bytes(data)

    def reset_counter(self, frame_id: int) -> None:
        self._counters.pop(frame_id, None)


@dataclass
class E2ECounters:
    ok: int = 0
    repeated: int = 0
    wrong_sequence: int = 0
    lost: int = 0
    wrong_crc: int = 0
    wrong_length: int = 0


@dataclass
class E2EReceiver:
    """Per-ID E2E Profile 1 check with counter sequence supervision (discard and count)."""

    expected_length: int = 8
    last_counter: dict[int, int] = field(default_factory=dict)
    counters: dict[int, E2ECounters] = field(default_factory=dict)
    # Frames of an ID discarded for CRC or length since its last accepted frame: their counters
    # are unknown, so the next good frame may legitimately be that many steps further on.
    corrupt_since_accept: dict[int, int] = field(default_factory=dict)

    def check(self, frame_id: int, data: bytes | bytearray) -> E2EStatus:
        stats = self.counters.get(frame_id)
        if stats is None:
            stats = self.counters[frame_id] = E2ECounters()
        if len(data) != self.expected_length:
            stats.wrong_length += 1
            self._note_corrupt(frame_id)
            return E2EStatus.WRONG_LENGTH
        # autosar-e2e wants a writable buffer even for the check
        if not e2e_p01_check(bytearray(data), frame_id, data_id_mode=E2E_P01_DATAID_BOTH):
            stats.wrong_crc += 1
            self._note_corrupt(frame_id)
            return E2EStatus.WRONG_CRC
        counter = data[1] & 0x0F
        last = self.last_counter.get(frame_id)
        self.last_counter[frame_id] = counter
        corrupt = self.corrupt_since_accept.pop(frame_id, 0)
        if last is None:
            stats.ok += 1
            return E2EStatus.INITIAL
        delta = (counter - last) % COUNTER_MODULO
        if 1 <= delta <= 1 + corrupt:
            # The gap is exactly the frames already discarded (and counted) as corrupt: this
            # frame continues the sequence; the corrupt ones must not cost a second good frame.
            stats.ok += 1
            return E2EStatus.OK
        if delta == 0:
            stats.repeated += 1
            return E2EStatus.REPEATED
        # A jump: the frame is discarded, the gap is counted as lost frames, and the sequence is
        # resynchronised on this counter so the next consecutive frame is accepted again.
        stats.wrong_sequence += 1
        stats.lost += delta - 1
        return E2EStatus.WRONG_SEQUENCE

    def _note_corrupt(self, frame_id: int) -> None:
        if frame_id in self.last_counter:
            self.corrupt_since_accept[frame_id] = self.corrupt_since_accept.get(frame_id, 0) + 1

    def forget(self, frame_id: int) -> None:
        """After a timeout the sender may restart its counter anywhere: re-initialise."""
        self.last_counter.pop(frame_id, None)
        self.corrupt_since_accept.pop(frame_id, None)


class FrameDecoder:
    """Decodes the frames the DBC defines (physical values); returns None for unknown IDs."""

    def __init__(self, db=None):
        self.db = db or load_database()
        self._by_id = {m.frame_id: m for m in self.db.messages}

    def message(self, frame_id: int):
        return self._by_id.get(frame_id)

    def decode(self, frame_id: int, data: bytes) -> dict[str, float] | None:
        msg = self._by_id.get(frame_id)
        if msg is None:
            return None
        return msg.decode(data, decode_choices=False, scaling=True)

"""The vehicle side of the CAN interface, straight from ``dbc/suspension.dbc``: cantools encodes
and decodes (strict: a value outside its DBC range raises), autosar-e2e protects and checks
(Profile 1, CRC-8 SAE J1850 over the 8 bytes, data ID = CAN ID, mode BOTH, alive counter 0..14
per frame ID). The plant shares the DBC with the controller and nothing else.

A damper driver accepts a DAMPER_CMD whose length and CRC are right and whose alive counter
follows the last one by one, or by one more per frame discarded for its CRC or length since
(their counters are unknown); the first frame, and the first after a discarded jump, start a new
sequence. A repeated counter or a jump is discarded, as a driver that supervises its sender does.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping

import cantools
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from dbc import dbc_path

CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"
COUNTER_MODULO = 15
FRAME_LENGTH = 8


@lru_cache(maxsize=2)
def database(path: str | None = None) -> cantools.database.can.Database:
    return cantools.database.load_file(str(path or dbc_path()), strict=True)


def frame_id(name: str) -> int:
    return database().get_message_by_name(name).frame_id


def mode_request_value(name: str) -> int:
    """SUSP_MODE_REQ.ModeReq's raw value for a name of its DBC value table (e.g. SKYHOOK_RA)."""
    sig = database().get_message_by_name("SUSP_MODE_REQ").get_signal_by_name("ModeReq")
    for value, label in sig.choices.items():
        if str(label) == name:
            return int(value)
    raise ValueError(f"unknown mode request {name!r} (DBC: {', '.join(str(v) for v in sig.choices.values())})")


def mode_request_names() -> tuple[str, ...]:
    sig = database().get_message_by_name("SUSP_MODE_REQ").get_signal_by_name("ModeReq")
    return tuple(str(v) for _, v in sorted(sig.choices.items()))


def signal_range(message: str, signal: str) -> tuple[float, float]:
    sig = database().get_message_by_name(message).get_signal_by_name(signal)
    return float(sig.minimum), float(sig.maximum)


class VehicleEncoder:
    """Encodes and E2E-protects the vehicle's frames; one alive counter per frame ID."""

    def __init__(self):
        self._messages = {m.name: m for m in database().messages}
        self._counters: dict[int, int] = {}

    def encode(self, name: str, signals: Mapping[str, float]) -> tuple[int, bytes]:
        message = self._messages[name]
        counter = self._counters.get(message.frame_id, 0)
        self._counters[message.frame_id] = (counter + 1) % COUNTER_MODULO
        data = bytearray(message.encode({**signals, CRC_SIGNAL: 0, COUNTER_SIGNAL: counter},
                                        scaling=True, padding=False, strict=True))
        e2e_p01_protect(data, message.frame_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        return message.frame_id, bytes(data)


@dataclass
class CommandCheck:
    """E2E check of one received frame ID; counts what it accepted and why it discarded."""
    accepted: int = 0
    repeated: int = 0
    wrong_sequence: int = 0
    wrong_crc: int = 0
    wrong_length: int = 0
    _last: int | None = field(default=None, repr=False)
    _corrupt: int = field(default=0, repr=False)

    def check(self, frame_id: int, data: bytes) -> bool:
        if len(data) != FRAME_LENGTH:
            self.wrong_length += 1
            self._corrupt += 1
            return False
        if not e2e_p01_check(bytearray(data), frame_id, data_id_mode=E2E_P01_DATAID_BOTH):
            self.wrong_crc += 1
            self._corrupt += 1
            return False
        counter = data[1] & 0x0F
        last, self._last = self._last, counter
        corrupt, self._corrupt = self._corrupt, 0
        if last is None or 1 <= (counter - last) % COUNTER_MODULO <= 1 + corrupt:
            self.accepted += 1
            return True
        if counter == last:
            self.repeated += 1
        else:
            self.wrong_sequence += 1
        return False


def decode(frame_id_: int, data: bytes) -> dict[str, float]:
    return database().decode_message(frame_id_, bytes(data), decode_choices=False, scaling=True)

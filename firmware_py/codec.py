"""Frame codecs generated from the DBC, with AUTOSAR E2E Profile 1 on every frame.

The bit layout comes from the DBC only, never from hand-packed bytes: at load time every message
gets a ``MessageCodec`` whose encode/decode functions are generated from its cantools signals
(start bit, length, byte order, signedness, scale, offset, minimum, maximum, value table) as
straight-line Python (shifts and masks on one ``int.from_bytes`` integer). They give exactly the
bytes and values of cantools' ``Message.encode(strict=True)`` / ``Message.decode`` (proved bit for
bit over every message and the full signal ranges in tests/test_dbc_codec.py), at a fraction of
the cost; encoding keeps cantools' strict semantics: the raw value is cantools' own
``round((value - offset) / scale)``, a value outside [minimum, maximum] (with cantools' tolerance
of 1e-6 LSB) that is not in the signal's value table raises ``EncodeError``, and so does a raw
value that does not fit its bit field. Anything the generated code does not handle (choice names
or ``NamedSignalValue`` instead of numbers, missing or unknown signals, multiplexed, float or
container messages) goes to cantools itself, so behaviour is cantools' in every case.

``autosar-e2e`` computes the CRC-8 (SAE J1850) over all 8 bytes with data ID = CAN ID, mode BOTH.
The transmitter owns one alive counter per frame ID (0..14); the receiver checks length, CRC and
the counter sequence per ID.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import cantools
from cantools.database.conversion import (IdentityConversion, LinearConversion,
                                          LinearIntegerConversion)
from cantools.database.errors import EncodeError
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from dbc import dbc_path

COUNTER_MODULO = 15  # Profile 1 alive counter runs 0..14; 15 is never sent
CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"
E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)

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


# ------------------------------------------------------------------------------------------
# Codecs generated from the DBC
# ------------------------------------------------------------------------------------------
class _SignalLayout:
    """Where one signal's raw value sits in the message integer, and how it converts."""

    def __init__(self, signal, length_bytes: int, index: int):
        self.name = signal.name
        self.index = index
        self.length = signal.length
        self.signed = bool(signal.is_signed)
        self.big_endian = signal.byte_order == "big_endian"
        if self.big_endian:
            # cantools numbers big-endian bits in "sawtooth" order; the MSB of the signal is at
            # this position counted from the MSB of the message (its start_bit()).
            msb = 8 * (signal.start // 8) + (7 - signal.start % 8)
            self.shift = 8 * length_bytes - msb - signal.length
        else:
            self.shift = signal.start
        self.mask = (1 << signal.length) - 1
        self.field_min = -(1 << (signal.length - 1)) if self.signed else 0
        self.field_max = (1 << (signal.length - 1)) - 1 if self.signed else self.mask
        conversion = signal.conversion
        # NamedSignalConversion delegates numbers to a plain conversion it holds
        self.plain = getattr(conversion, "_conversion", conversion)
        self.scale = conversion.scale
        self.offset = conversion.offset
        self.choices = frozenset(conversion.choices) if conversion.choices else frozenset()
        tolerance = abs(conversion.scale) * 1e-6
        # the very expressions of cantools' Message._assert_signal_values_valid
        self.lower = None if signal.minimum is None else signal.minimum - tolerance
        self.upper = None if signal.maximum is None else signal.maximum + tolerance
        self.minimum, self.maximum = signal.minimum, signal.maximum
        if not (0 <= self.shift and self.shift + self.length <= 8 * length_bytes):
            raise ValueError(f"signal {signal.name} does not fit its message")

    def range_fits_field(self) -> bool:
        """True when every value the range check lets through has a raw value inside the bit
        field (then the field check is provably redundant and is not generated): the raw value
        is monotonic in the value, so the limits' raw values bound it; value-table entries must
        fit too."""
        if self.lower is None or self.upper is None:
            return False
        raws = (self.plain.numeric_scaled_to_raw(self.lower),
                self.plain.numeric_scaled_to_raw(self.upper))
        if not all(self.field_min <= r <= self.field_max for r in raws):
            return False
        return all(self.field_min <= c <= self.field_max for c in self.choices)


def _generated_supported(message) -> str | None:
    """None when the generated code covers the message, else why cantools must do it."""
    if message.is_container:
        return "container message"
    if message.is_multiplexed():
        return "multiplexed message"
    for sig in message.signals:
        if sig.conversion.is_float:
            return f"float signal {sig.name}"
        if not isinstance(getattr(sig.conversion, "_conversion", sig.conversion),
                          (IdentityConversion, LinearConversion, LinearIntegerConversion)):
            return f"signal {sig.name} has an unknown conversion"
    return None


class MessageCodec:
    """Encode/decode of one DBC message, generated from its cantools signals at load time.

    ``value_names``: the signals a sender supplies (all but the E2E CRC and counter), DBC order;
    ``signal_names``: every signal, DBC order. The generated functions:

    - ``decode_raw(data) -> tuple`` raw integers in ``signal_names`` order
      (as cantools ``decode(scaling=False)``);
    - ``decode(data) -> dict`` physical values (as cantools ``decode(decode_choices=False)``);
    - ``encode_values(values, counter) -> bytes``: ``values`` in ``value_names`` order, physical,
      the E2E CRC left 0 and the counter in its signal (as cantools ``encode(strict=True)``).

    ``source`` keeps the generated Python for inspection.
    """

    def __init__(self, message):
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.signal_names = tuple(s.name for s in message.signals)
        self.value_names = tuple(n for n in self.signal_names if n not in E2E_SIGNALS)
        self._value_name_set = frozenset(self.value_names)
        self.unsupported_reason = _generated_supported(message)
        if self.unsupported_reason is not None:
            self.source = ""
            self.decode_raw = self._cantools_decode_raw
            self.decode = self._cantools_decode
            self.encode_values = self._cantools_encode_values
            return
        layouts = [_SignalLayout(s, message.length, i) for i, s in enumerate(message.signals)]
        self.layouts = {lay.name: lay for lay in layouts}
        namespace = {"EncodeError": EncodeError, "cantools_encode": self._cantools_encode_values,
                     "DecodeError": cantools.database.errors.DecodeError}
        source = "\n".join((self._decode_source(layouts, raw=True),
                            self._decode_source(layouts, raw=False),
                            self._encode_source(layouts, namespace)))
        self.source = source
        exec(compile(source, f"<codec {message.name}>", "exec"), namespace)  # noqa: S102
        self.decode_raw: Callable = namespace["decode_raw"]
        self.decode: Callable = namespace["decode"]
        self.encode_values: Callable = namespace["encode_values"]

    # -- generation ---------------------------------------------------------------------------
    def _unpack_lines(self, layouts) -> list[str]:
        n = self.length
        lines = [f"    if len(data) != {n}:",
                 f"        if len(data) < {n}:",
                 f"            raise DecodeError(f'Wrong data size: {{len(data)}} instead of {n} bytes')",
                 f"        data = data[:{n}]"]   # cantools' allow_excess=True: extra bytes ignored
        if any(not lay.big_endian for lay in layouts):
            lines.append("    le = int.from_bytes(data, 'little')")
        if any(lay.big_endian for lay in layouts):
            lines.append("    be = int.from_bytes(data, 'big')")
        for lay in layouts:
            word = "be" if lay.big_endian else "le"
            expr = f"({word} >> {lay.shift}) & {lay.mask:#x}" if lay.shift else f"{word} & {lay.mask:#x}"
            if lay.signed:
                sign = 1 << (lay.length - 1)
                expr = f"(({expr}) ^ {sign:#x}) - {sign:#x}"
            lines.append(f"    r{lay.index} = {expr}")
        return lines

    def _decode_source(self, layouts, raw: bool) -> str:
        lines = [f"def {'decode_raw' if raw else 'decode'}(data):"] + self._unpack_lines(layouts)
        if raw:
            items = ", ".join(f"r{lay.index}" for lay in layouts)
            lines.append(f"    return ({items},)")
        else:
            items = []
            for lay in layouts:
                if isinstance(lay.plain, IdentityConversion):
                    items.append(f"{lay.name!r}: r{lay.index}")
                else:   # Linear(Integer)Conversion.raw_to_scaled: raw * scale + offset
                    items.append(f"{lay.name!r}: r{lay.index} * {lay.scale!r} + {lay.offset!r}")
            lines.append("    return {" + ", ".join(items) + "}")
        return "\n".join(lines) + "\n"

    def _encode_source(self, layouts, namespace) -> str:
        values = [lay for lay in layouts if lay.name not in E2E_SIGNALS]
        args = ", ".join(f"v{lay.index}" for lay in values)
        lines = ["def encode_values(values, counter=0):"]
        if values:
            lines += ["    try:",
                      f"        {args}{',' if len(values) == 1 else ''} = values"]
        body = []
        for lay in values:
            i = lay.index
            # the raw value exactly as cantools' numeric_scaled_to_raw computes it
            if isinstance(lay.plain, IdentityConversion):
                body.append(f"r{i} = round(v{i})")
            elif isinstance(lay.plain, LinearConversion):
                body.append(f"r{i} = round((v{i} - {lay.offset!r}) / {lay.scale!r})")
            else:   # integer scale and offset: cantools' exact-division logic, called as is
                namespace[f"to_raw{i}"] = lay.plain.numeric_scaled_to_raw
                body.append(f"r{i} = to_raw{i}(v{i})")
            checks = []
            if lay.lower is not None:
                checks.append(f"v{i} < {lay.lower!r}")
            if lay.upper is not None:
                checks.append(f"v{i} > {lay.upper!r}")
            if len(checks) == 2:
                # the raw value is computed first (NaN and inf raise there, as in cantools), so
                # the chained comparison is the same test as the two above
                checks = [f"not {lay.lower!r} <= v{i} <= {lay.upper!r}"]
            if checks:
                condition = " or ".join(checks)
                if lay.choices:
                    namespace[f"choices{i}"] = lay.choices
                    condition = f"({condition}) and r{i} not in choices{i}"
                body += [f"if {condition}:",
                         f"    raise EncodeError(f'Expected signal \"{lay.name}\" value within "
                         f"[{lay.minimum}, {lay.maximum}] in message \"{self.name}\", but got {{v{i}}}.')"]
            if not lay.range_fits_field():
                body += [f"if not {lay.field_min} <= r{i} <= {lay.field_max}:",
                         f"    raise EncodeError(f'Signal \"{lay.name}\" raw value {{r{i}}} does not "
                         f"fit {lay.length} bits in message \"{self.name}\"')"]
        counter_layout = next((lay for lay in layouts if lay.name == COUNTER_SIGNAL), None)
        if counter_layout is not None:
            low = max(counter_layout.field_min, 0 if counter_layout.minimum is None
                      else counter_layout.minimum)
            high = min(counter_layout.field_max, counter_layout.field_max
                       if counter_layout.maximum is None else counter_layout.maximum)
            body += [f"if not {low!r} <= counter <= {high!r}:",
                     f"    raise EncodeError(f'alive counter {{counter}} outside [{low}, {high}] "
                     f"in message \"{self.name}\"')"]
        le_terms, be_terms = [], []
        for lay in layouts:
            if lay.name == CRC_SIGNAL:
                continue
            raw = "counter" if lay.name == COUNTER_SIGNAL else f"r{lay.index}"
            if lay.signed:
                raw = f"({raw} & {lay.mask:#x})"
            term = f"{raw} << {lay.shift}" if lay.shift else raw
            (be_terms if lay.big_endian else le_terms).append(term)
        n = self.length
        le = " | ".join(le_terms) or "0"
        if be_terms:
            be = " | ".join(be_terms)
            body.append(f"return (int.from_bytes(({be}).to_bytes({n}, 'big'), 'little') | {le})"
                        f".to_bytes({n}, 'little')")
        else:
            body.append(f"return ({le}).to_bytes({n}, 'little')")
        if not values:
            return "\n".join(lines + [f"    {line}" for line in body]) + "\n"
        lines += [f"        {line}" for line in body]
        # Choice names, NamedSignalValue, None, a wrong count, numpy integers (no to_bytes):
        # cantools decides, and raises what it raises.
        lines += ["    except (TypeError, ValueError, AttributeError, OverflowError):",
                  "        return cantools_encode(values, counter)"]
        return "\n".join(lines) + "\n"

    # -- cantools itself (what the generated code must equal; the path for everything else) ---
    def _cantools_decode_raw(self, data) -> tuple:
        values = self.message.decode(data, decode_choices=False, scaling=False)
        return tuple(values[n] for n in self.signal_names)

    def _cantools_decode(self, data) -> dict:
        return self.message.decode(data, decode_choices=False, scaling=True)

    def _cantools_encode_values(self, values, counter: int = 0) -> bytes:
        if isinstance(values, Mapping):
            signals = dict(values)
        else:
            values = list(values)
            if len(values) != len(self.value_names):
                raise EncodeError(f"{self.name}: {len(values)} values for {len(self.value_names)} "
                                  "signals")
            signals = dict(zip(self.value_names, values))
        if CRC_SIGNAL in self.signal_names:
            signals[CRC_SIGNAL] = 0
        if COUNTER_SIGNAL in self.signal_names:
            signals[COUNTER_SIGNAL] = counter
        return self.message.encode(signals, scaling=True, padding=False, strict=True)

    def encode_mapping(self, signals: Mapping[str, float], counter: int = 0) -> bytes:
        """``signals`` by name: exactly ``value_names`` (else cantools decides, and refuses)."""
        if signals.keys() == self._value_name_set:
            return self.encode_values([signals[n] for n in self.value_names], counter)
        return self._cantools_encode_values(signals, counter)


@lru_cache(maxsize=8)
def _codecs_for(db) -> dict[int, MessageCodec]:
    return {m.frame_id: MessageCodec(m) for m in db.messages}


def message_codecs(db=None) -> dict[int, MessageCodec]:
    """frame ID -> MessageCodec for every message of ``db`` (built once per database)."""
    return _codecs_for(db or load_database())


# ------------------------------------------------------------------------------------------
# E2E
# ------------------------------------------------------------------------------------------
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


_STATUS_OK = E2EStatus.OK
_STATUS_INITIAL = E2EStatus.INITIAL


def _library_defaults_usable() -> bool:
    """autosar-e2e parses keyword arguments slowly (~1 µs a call, more than the CRC). Its
    defaults are what this project uses (data-ID mode BOTH; the counter in the low nibble of
    byte 1, incremented mod 15 by protect), so the hot path calls it without keywords: protect
    writes counter-1 and lets the library step it. Verified here for every counter value and a
    few IDs against the explicit call; if a library version differs, the explicit call is used."""
    for frame_id in (0x000, 0x110, 0x210, 0x7FF):
        for counter in range(COUNTER_MODULO):
            explicit = bytearray(b"\x00" + bytes([0xA0 | counter]) + bytes(range(0x31, 0x37)))
            e2e_p01_protect(explicit, frame_id, data_id_mode=E2E_P01_DATAID_BOTH,
                            increment_counter=False)
            implicit = bytearray(explicit)
            implicit[0] = 0
            implicit[1] = 0xA0 | (counter - 1) % COUNTER_MODULO
            e2e_p01_protect(implicit, frame_id)
            if implicit != explicit or not e2e_p01_check(bytearray(explicit), frame_id):
                return False
    return True


_LIBRARY_DEFAULTS = _library_defaults_usable()


class FrameEncoder:
    """Encodes and E2E-protects the frames of one sender; one alive counter per frame ID."""

    def __init__(self, db=None):
        self.db = db or load_database()
        self._messages = {m.name: m for m in self.db.messages}
        self.codecs = message_codecs(self.db)
        self._by_name = {c.name: c for c in self.codecs.values()}
        self._counters: dict[int, int] = {}

    def encode(self, name: str, signals: Mapping[str, float]) -> tuple[int, bytes]:
        """Returns (frame_id, 8 protected bytes). Signals outside their DBC range raise."""
        codec = self._by_name[name]
        counter = self._next_counter(codec.frame_id)
        return codec.frame_id, self._protect(codec.frame_id, codec.encode_mapping(signals, counter))

    def encode_values(self, frame_id: int, values: Sequence[float]) -> bytes:
        """Physical values in ``codecs[frame_id].value_names`` order: the protected 8 bytes.
        The hot path of the runtime: no dictionary, one generated function."""
        counter = self._next_counter(frame_id)
        return self._protect(frame_id, self.codecs[frame_id].encode_values(values, counter))

    def _next_counter(self, frame_id: int) -> int:
        counters = self._counters
        counter = counters.get(frame_id, 0)
        counters[frame_id] = counter + 1 if counter + 1 < COUNTER_MODULO else 0
        return counter

    @staticmethod
    def _protect(frame_id: int, payload: bytes) -> bytes:
        data = bytearray(payload)
        if _LIBRARY_DEFAULTS and len(data) == 8:
            counter = data[1] & 0x0F
            data[1] = (data[1] & 0xF0) | (counter - 1 if counter else COUNTER_MODULO - 1)
            e2e_p01_protect(data, frame_id)      # steps the counter back to `counter`
        else:
            e2e_p01_protect(data, frame_id, data_id_mode=E2E_P01_DATAID_BOTH,
                            increment_counter=False)
        return bytes(data)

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
    # autosar-e2e wants a writable buffer even for the check: one reused, not one per frame
    _buffer: bytearray = field(default_factory=lambda: bytearray(8), repr=False, compare=False)

    def check(self, frame_id: int, data: bytes | bytearray) -> E2EStatus:
        stats = self.counters.get(frame_id)
        if stats is None:
            stats = self.counters[frame_id] = E2ECounters()
        if len(data) != self.expected_length:
            stats.wrong_length += 1
            self._note_corrupt(frame_id)
            return E2EStatus.WRONG_LENGTH
        buffer = self._buffer
        if len(buffer) != len(data):
            buffer = self._buffer = bytearray(len(data))
        buffer[:] = data
        if not (e2e_p01_check(buffer, frame_id) if _LIBRARY_DEFAULTS else
                e2e_p01_check(buffer, frame_id, data_id_mode=E2E_P01_DATAID_BOTH)):
            stats.wrong_crc += 1
            self._note_corrupt(frame_id)
            return E2EStatus.WRONG_CRC
        counter = data[1] & 0x0F
        last = self.last_counter.get(frame_id)
        self.last_counter[frame_id] = counter
        corrupt = self.corrupt_since_accept.pop(frame_id, 0) if self.corrupt_since_accept else 0
        if last is None:
            stats.ok += 1
            return _STATUS_INITIAL
        delta = (counter - last) % COUNTER_MODULO
        if 1 <= delta <= 1 + corrupt:
            # The gap is exactly the frames already discarded (and counted) as corrupt: this
            # frame continues the sequence; the corrupt ones must not cost a second good frame.
            stats.ok += 1
            return _STATUS_OK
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
        self.codecs = message_codecs(self.db)

    def message(self, frame_id: int):
        return self._by_id.get(frame_id)

    def decode(self, frame_id: int, data: bytes) -> dict[str, float] | None:
        codec = self.codecs.get(frame_id)
        if codec is None:
            return None
        return codec.decode(data)

    def decode_raw(self, frame_id: int, data: bytes) -> tuple | None:
        """Raw integers in the DBC's signal order (``codecs[frame_id].signal_names``)."""
        codec = self.codecs.get(frame_id)
        if codec is None:
            return None
        return codec.decode_raw(data)

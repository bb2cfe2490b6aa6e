"""Fault catalogue for closed-loop runs: a fault-injection tap plus the evaluation of its effect.

A fault is written ``KIND@T[+DURATION]`` (seconds of simulation time; without a duration it lasts
to the end of the run), e.g. ``loss-strut@1.0+0.5`` or ``strut-stuck-fl@1.2+1.5``.
``parse_fault`` turns that into a ``FaultSpec``; ``FaultInjector(faults)`` is a ``hil.tap`` tap
(``tap(direction, msg, t_s) -> list[can.Message]``) that applies every active fault to the frames
on their way between plant and controller, and watches the controller's SUSP_STATUS frames going
to the plant so the reaction can be timed. ``fault_report(faults, status)`` gives the
``metrics.json`` ``faults`` list.

How frames are modified:

- signal faults (saturated, stuck, jumping sensor values, an invalid ModeReq) decode the frame
  with cantools, change the physical values and re-encode them through the DBC and E2E Profile 1
  with the frame's *own* alive counter: the corrupted frame is E2E-valid, exactly what a broken
  sensor behind a healthy transmitter sends;
- counter faults re-encode the same signals with a frozen (``counter-repeat``) or doubly
  incremented (``counter-skip``) alive counter and a correct CRC;
- ``crc`` and ``dlc`` are byte-level corruptions (CRC byte inverted; the frame cut to 7 bytes);
- losses drop frames; ``unknown-flood`` adds frames with IDs the controller does not receive
  (11- and 29-bit, data and remote) at 1 kHz; ``cmd-loss``/``cmd-crc`` act on DAMPER_CMD on its
  way to the plant (the controller cannot see it: the damper drivers' hold-then-de-energise is
  the safety net);
- ``send-fail`` is not a wire fault: ``FaultInjector.controller_bus(bus)`` wraps the
  controller's bus so that ``send`` raises ``can.CanOperationError`` while the fault is active
  (the harness must wrap its controller bus and report the failure to the core, as
  ``firmware_py.runner.Runner.send`` does);
- ``kill-restart`` (the controller process killed with SIGKILL at T and a new one started at
  T + DURATION) acts on processes, not frames: ``hil.processes`` carries it out on separate-process
  buses (``--interface udp_multicast`` or ``socketcan``), the virtual harness (``hil.harness``) drops its
  in-process controller and starts a fresh one, and ``kill_restart_report`` evaluates it; the
  frame injector refuses it.

Expected reactions (``KINDS[kind].expect``) follow CAN_MATRIX.md and the runtime's documented
state machine: a lost or invalid essential input -> SAFE, one strut corner implausible ->
DEGRADED, unknown IDs ignored, an invalid or lost ModeReq keeps the mode (ACTIVE).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import can
import numpy as np
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect

from firmware_py.codec import (COUNTER_MODULO, COUNTER_SIGNAL, CRC_SIGNAL, DAMPER_CMD, IMU_ACCEL,
                               IMU_RATE, STRUT_POS, SUSP_MODE_REQ, SUSP_STATUS, load_database,
                               received_frame_ids)
from firmware_py.types import CORNERS, ControllerState
from hil.tap import TO_CONTROLLER, TO_PLANT

ESSENTIAL_IDS = (STRUT_POS, IMU_ACCEL, IMU_RATE)
STRUT_SIGNALS = tuple(f"StrutDefl_{c.upper()}" for c in CORNERS)
IMU_SIGNALS = ("AccelX", "AccelY", "AccelZ", "RollRate", "PitchRate", "YawRate")
STATUS_FLAGS = ("FaultStrutTimeout", "FaultImuTimeout", "FaultE2E", "FaultRange", "FaultOverrun",
                "FaultBusError", "FaultKinematics")

# A strut jump of 80 mm within one 10 ms frame is 8 m/s of strut speed: beyond
# supervision.strut_rate_max_mm_per_s (5 m/s) and still inside the plausible +-200 mm.
STRUT_JUMP_MM = 80.0
# Accelerometer jumps cannot exceed the rate limit within the DBC range (20 000 m/s^3 x 10 ms =
# 200 m/s^2 > 32.767), so the IMU jump is a gyro jump: 2.5 rad/s in 10 ms = 250 rad/s^2 > 200.
IMU_JUMP = {"RollRate": 2.5}
# The ModeReq value sent by mode-invalid: 4..15 are invalid (CAN_MATRIX.md).
INVALID_MODE_REQ = 7
UNKNOWN_FLOOD_PERIOD_S = 0.001
DLC_WRONG = 7


@dataclass(frozen=True)
class Expectation:
    """What the controller must do: the state while the fault acts and the SUSP_STATUS flag that
    reports it (None: nothing on the wire reports it, by design)."""
    state: ControllerState
    flag: str | None
    note: str = ""


@dataclass(frozen=True)
class FaultKind:
    name: str
    description: str
    expect: Expectation
    ids: tuple[int, ...] = ()           # frame IDs it acts on
    signals: tuple[str, ...] = ()       # signals it changes (signal faults)
    virtual_only: bool = True           # False: needs separate processes


def _kinds() -> dict[str, FaultKind]:
    safe, degraded, active = ControllerState.SAFE, ControllerState.DEGRADED, ControllerState.ACTIVE
    out: dict[str, FaultKind] = {}

    def add(name, description, state, flag, ids=(), signals=(), note="", virtual_only=True):
        out[name] = FaultKind(name, description, Expectation(state, flag, note), tuple(ids),
                              tuple(signals), virtual_only)

    add("loss-strut", "STRUT_POS not delivered", safe, "FaultStrutTimeout", [STRUT_POS])
    add("loss-imu-accel", "IMU_ACCEL not delivered", safe, "FaultImuTimeout", [IMU_ACCEL])
    add("loss-imu-rate", "IMU_RATE not delivered", safe, "FaultImuTimeout", [IMU_RATE])
    add("loss-mode", "SUSP_MODE_REQ not delivered", active, None, [SUSP_MODE_REQ],
        note="the mode is kept; the loss is an internal flag (Fault.MODE_REQ_TIMEOUT), not a "
             "SUSP_STATUS bit")
    e2e_targets = {"": ESSENTIAL_IDS + (SUSP_MODE_REQ,), "-strut": (STRUT_POS,),
                   "-imu-accel": (IMU_ACCEL,), "-imu-rate": (IMU_RATE,)}
    for base, text in (("crc", "CRC byte inverted"), ("counter-repeat", "alive counter frozen"),
                       ("counter-skip", "alive counter advancing by 2"),
                       ("dlc", f"frame cut to {DLC_WRONG} bytes")):
        for suffix, ids in e2e_targets.items():
            target = "every received frame" if not suffix else suffix[1:]
            add(base + suffix, f"{text} ({target})", safe, "FaultE2E", ids)
    for kind, description, value_text in (("saturated", "pinned at its DBC maximum", ""),
                                          ("stuck", "frozen at its value at onset", ""),
                                          ("jump", f"stepped by +{STRUT_JUMP_MM:g} mm", "")):
        add(f"strut-{kind}", f"all four strut signals {description}", safe, "FaultRange",
            [STRUT_POS], STRUT_SIGNALS)
        for corner, signal in zip(CORNERS, STRUT_SIGNALS):
            add(f"strut-{kind}-{corner}", f"{signal} {description}", degraded, "FaultRange",
                [STRUT_POS], (signal,))
    add("imu-saturated", "AccelZ pinned at its DBC maximum", safe, "FaultRange", [IMU_ACCEL],
        ("AccelZ",))
    add("imu-stuck", "every IMU signal frozen at its value at onset", safe, "FaultRange",
        [IMU_ACCEL, IMU_RATE], IMU_SIGNALS)
    add("imu-jump", f"RollRate stepped by +{IMU_JUMP['RollRate']:g} rad/s", safe, "FaultRange",
        [IMU_RATE], tuple(IMU_JUMP))
    add("unknown-flood", "frames with IDs SUSP does not receive, 1 kHz", active, None,
        note="ignored by design: no state change, no flag")
    add("mode-invalid", f"ModeReq = {INVALID_MODE_REQ} (invalid)", active, "FaultRange",
        [SUSP_MODE_REQ], ("ModeReq",), note="the mode is kept")
    add("cmd-loss", "DAMPER_CMD not delivered to the dampers", active, None, [DAMPER_CMD],
        note="invisible to the controller; the drivers hold the last command for "
             "damper.command_hold_s, then de-energise")
    add("cmd-crc", "DAMPER_CMD CRC byte inverted on its way to the dampers", active, None,
        [DAMPER_CMD], note="discarded by the drivers; hold, then de-energise")
    add("send-fail", "the controller's bus raises can.CanOperationError on send", safe,
        "FaultBusError", note="needs the harness to wrap its controller bus (controller_bus)")
    add("kill-restart", "controller process killed (SIGKILL) and restarted", safe, None,
        virtual_only=False,
        note="a process SIGKILLed across processes, the in-process controller dropped on the "
             "virtual bus; nothing is left to send a flag: the damper drivers detect the silence "
             "(hold for damper.command_hold_s, then de-energise) and the new instance starts in INIT")
    return out


KINDS: dict[str, FaultKind] = _kinds()

_SPEC_RE = re.compile(r"^\s*(?P<kind>[a-z0-9-]+)@(?P<start>[^+\s]+)(?:\+(?P<dur>[^\s]+))?\s*$")


class FaultSpecError(ValueError):
    """A fault specification that cannot be parsed; names the spec and the known kinds."""


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    start_s: float
    duration_s: float | None = None      # None: until the end of the run
    text: str = ""

    @property
    def end_s(self) -> float:
        return math.inf if self.duration_s is None else self.start_s + self.duration_s

    @property
    def info(self) -> FaultKind:
        return KINDS[self.kind]

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


def _number(spec: str, what: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault {spec!r}: {what} {text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value < 0:
        raise FaultSpecError(f"fault {spec!r}: {what} must be a finite number >= 0 s, got {text!r}")
    return value


def parse_fault(spec: str) -> FaultSpec:
    """``KIND@T[+DURATION]`` -> FaultSpec; a clear FaultSpecError (a ValueError) otherwise."""
    match = _SPEC_RE.match(spec) if isinstance(spec, str) else None
    known = ", ".join(KINDS)
    if match is None:
        raise FaultSpecError(f"fault {spec!r}: expected KIND@T[+DURATION] (seconds), e.g. "
                             f"loss-strut@1.0+0.5; known kinds: {known}")
    kind = match["kind"]
    if kind not in KINDS:
        raise FaultSpecError(f"fault {spec!r}: unknown kind {kind!r}; known kinds: {known}")
    start = _number(spec, "start", match["start"])
    duration = None if match["dur"] is None else _number(spec, "duration", match["dur"])
    if duration == 0.0:
        raise FaultSpecError(f"fault {spec!r}: duration must be > 0 s (omit it for 'until the end')")
    return FaultSpec(kind, start, duration, spec.strip())


# --------------------------------------------------------------------------------------------
# the injector
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class StatusSample:
    """One SUSP_STATUS as the controller sent it."""
    t_s: float
    state: ControllerState
    active_mode: int
    flags: frozenset
    on_wire: bool = True     # False: the controller tried to send it and the bus refused


def decode_status(db, data: bytes, t_s: float, on_wire: bool = True) -> StatusSample | None:
    """SUSP_STATUS bytes -> StatusSample; None for a frame that is not 8 bytes."""
    if len(data) != 8:
        return None
    values = db.get_message_by_frame_id(SUSP_STATUS).decode(data, decode_choices=False, scaling=True)
    if int(values["State"]) not in ControllerState._value2member_map_:
        return None
    flags = frozenset(name for name in STATUS_FLAGS if int(values[name]))
    return StatusSample(float(t_s), ControllerState(int(values["State"])),
                        int(values["ActiveMode"]), flags, on_wire)


def read_status(log_path: str | Path, db=None) -> list[StatusSample]:
    """Every SUSP_STATUS the controller sent (Tx) in a candump log, in log order. Frames with
    that ID received from elsewhere (a foreign node, an injected flood) are not the controller's."""
    db = db or load_database()
    out = []
    for msg in can.LogReader(str(log_path)):
        if (msg.arbitration_id == SUSP_STATUS and not msg.is_rx and not msg.is_extended_id
                and not msg.is_error_frame and not msg.is_remote_frame):
            sample = decode_status(db, bytes(msg.data), msg.timestamp)
            if sample is not None:
                out.append(sample)
    return out


class SendFailBus:
    """A python-can bus proxy whose ``send`` raises while a ``send-fail`` fault is active."""

    def __init__(self, bus: can.BusABC, injector: "FaultInjector"):
        self._bus = bus
        self._injector = injector
        self.refused = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        t = float(msg.timestamp)
        if any(f.active(t) for f in self._injector.faults if f.kind == "send-fail"):
            self.refused += 1
            self._injector._observe(msg, t, on_wire=False)
            self._injector.counts["send-fail"] = self._injector.counts.get("send-fail", 0) + 1
            raise can.CanOperationError(f"send-fail fault injected at t={t:.3f} s")
        self._bus.send(msg, timeout=timeout)

    def __getattr__(self, name):
        return getattr(self._bus, name)


class FaultInjector:
    """The tap. Deterministic for a given seed (the unknown-flood payloads are its only random
    numbers). ``status`` collects every SUSP_STATUS the controller sent (the tap sees them on their
    way to the plant), ``counts`` the frames each fault acted on."""

    def __init__(self, faults: Iterable[FaultSpec | str], *, seed: int = 0, db=None):
        self.faults: list[FaultSpec] = [f if isinstance(f, FaultSpec) else parse_fault(f) for f in faults]
        for f in self.faults:
            if not f.info.virtual_only:
                raise FaultSpecError(
                    f"fault {(f.text or f.kind)!r} acts on the controller, not on frames: pass it to "
                    "hil.harness.run_closed_loop as process_faults")
        self.db = db or load_database()
        self._messages = {m.frame_id: m for m in self.db.messages}
        self._received = received_frame_ids(self.db)
        self.rng = np.random.default_rng(seed)
        self.status: list[StatusSample] = []
        self.counts: dict[str, int] = {}
        self._frozen_counter: dict[tuple[int, int], int] = {}   # (fault index, id) -> counter
        self._skip_counter: dict[tuple[int, int], int] = {}
        self._stuck: dict[tuple[int, str], float] = {}
        self._flood_next_t: dict[int, float] = {}
        self._unknown_ids = self._pick_unknown_ids()

    # ---- public -------------------------------------------------------------------------------
    def __call__(self, direction: str, msg: can.Message, t_s: float) -> list[can.Message]:
        if direction == TO_PLANT:
            self._observe(msg, t_s, on_wire=True)
        frames = [msg]
        for index, fault in enumerate(self.faults):
            if fault.kind == "unknown-flood":
                if direction == TO_CONTROLLER and fault.active(t_s):
                    frames = frames + self._flood(index, fault, t_s)
                continue
            if fault.kind == "send-fail":
                continue
            out = []
            for m in frames:
                if self._applies(fault, direction, m, t_s):
                    self.counts[fault.kind] = self.counts.get(fault.kind, 0) + 1
                    out.extend(self._apply(index, fault, m))
                else:
                    out.append(m)
            frames = out
        return frames

    def controller_bus(self, bus: can.BusABC) -> can.BusABC:
        """The controller's bus, failing its sends during ``send-fail`` faults (else ``bus``)."""
        if any(f.kind == "send-fail" for f in self.faults):
            return SendFailBus(bus, self)
        return bus

    def summary(self) -> dict:
        return {"faults": [f.text or f.kind for f in self.faults], "frames_modified": dict(self.counts)}

    # ---- internals ----------------------------------------------------------------------------
    def _observe(self, msg: can.Message, t_s: float, *, on_wire: bool) -> None:
        if msg.arbitration_id == SUSP_STATUS and not msg.is_extended_id:
            sample = decode_status(self.db, bytes(msg.data), msg.timestamp, on_wire)
            if sample is not None:
                self.status.append(sample)

    def _applies(self, fault: FaultSpec, direction: str, msg: can.Message, t_s: float) -> bool:
        if not fault.active(float(msg.timestamp)):
            return False
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        wanted = TO_PLANT if fault.kind.startswith("cmd-") else TO_CONTROLLER
        return direction == wanted and msg.arbitration_id in fault.info.ids

    def _apply(self, index: int, fault: FaultSpec, msg: can.Message) -> list[can.Message]:
        kind = fault.kind
        fid = msg.arbitration_id
        data = bytes(msg.data)
        if kind.startswith("loss-") or kind == "cmd-loss":
            return []
        if kind.startswith("crc") or kind == "cmd-crc":
            return [_copy(msg, bytes([data[0] ^ 0xFF]) + data[1:])]
        if kind.startswith("dlc"):
            return [_copy(msg, data[:DLC_WRONG])]
        signals = self._decode(fid, data)
        counter = int(signals.pop(COUNTER_SIGNAL))
        signals.pop(CRC_SIGNAL)
        if kind.startswith("counter-repeat"):
            # Frozen at the last counter sent before the fault: the first faulted frame already
            # repeats it.
            counter = self._frozen_counter.setdefault((index, fid), (counter - 1) % COUNTER_MODULO)
        elif kind.startswith("counter-skip"):
            # Each frame two counts after the previous one sent: never the expected +1.
            previous = self._skip_counter.get((index, fid), (counter - 1) % COUNTER_MODULO)
            counter = (previous + 2) % COUNTER_MODULO
            self._skip_counter[(index, fid)] = counter
        elif kind == "mode-invalid":
            signals["ModeReq"] = INVALID_MODE_REQ
        else:
            self._modify_signals(index, fault, fid, signals)
        return [_copy(msg, self._encode(fid, signals, counter))]

    def _modify_signals(self, index: int, fault: FaultSpec, fid: int, signals: dict) -> None:
        message = self._messages[fid]
        kind = fault.kind
        for name in fault.info.signals:
            if name not in signals:
                continue
            sig = message.get_signal_by_name(name)
            if "-saturated" in kind:
                signals[name] = sig.maximum
            elif "-stuck" in kind:
                signals[name] = self._stuck.setdefault((index, name), signals[name])
            elif kind.startswith("strut-jump"):
                signals[name] = min(sig.maximum, signals[name] + STRUT_JUMP_MM)
            elif kind == "imu-jump":
                signals[name] = min(sig.maximum, signals[name] + IMU_JUMP[name])

    def _decode(self, fid: int, data: bytes) -> dict:
        return dict(self._messages[fid].decode(data, decode_choices=False, scaling=True))

    def _encode(self, fid: int, signals: dict, counter: int) -> bytes:
        """cantools (DBC layout and scaling) + E2E Profile 1 with the given alive counter."""
        message = self._messages[fid]
        values = dict(signals)
        values[CRC_SIGNAL] = 0
        values[COUNTER_SIGNAL] = counter
        data = bytearray(message.encode(values, scaling=True, padding=False, strict=True))
        e2e_p01_protect(data, fid, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        return bytes(data)

    def _pick_unknown_ids(self) -> list[tuple[int, bool]]:
        """(ID, extended) pairs the controller must ignore: neighbours of the received IDs, the
        IDs SUSP itself sends, the ends of both ID ranges and the received IDs as 29-bit IDs."""
        ids = set()
        for fid in self._received:
            ids.update({(fid - 1, False), (fid + 1, False), (fid, True)})
        for m in self.db.messages:
            if m.frame_id not in self._received:
                ids.add((m.frame_id, False))
        ids.update({(0x000, False), (0x7FF, False), (0x1FFFFFFF, True), (0x18FF0010, True)})
        return sorted(i for i in ids if not (not i[1] and i[0] in self._received))

    def _flood(self, index: int, fault: FaultSpec, t_s: float) -> list[can.Message]:
        """Flood frames on the 1 ms grid up to one control period ahead of this frame."""
        # The 1 kHz grid starts at the onset (at most one period before the first frame seen).
        next_t = self._flood_next_t.get(index, max(fault.start_s, t_s - 0.01))
        horizon = min(fault.end_s, t_s + 0.01)
        out = []
        while next_t < horizon:
            fid, extended = self._unknown_ids[int(self.rng.integers(len(self._unknown_ids)))]
            remote = bool(self.rng.integers(8) == 0)
            length = int(self.rng.integers(0, 9))
            payload = b"" if remote else bytes(self.rng.integers(0, 256, length, dtype=np.uint8))
            out.append(can.Message(arbitration_id=fid, is_extended_id=extended, data=payload,
                                   is_remote_frame=remote, dlc=length, timestamp=next_t,
                                   channel=None))
            next_t = round(next_t + UNKNOWN_FLOOD_PERIOD_S, 9)
        self._flood_next_t[index] = next_t
        self.counts["unknown-flood"] = self.counts.get("unknown-flood", 0) + len(out)
        return out


def _copy(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=data, dlc=len(data),
                       is_extended_id=msg.is_extended_id, timestamp=msg.timestamp,
                       channel=msg.channel, is_rx=msg.is_rx)


# --------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------
_LEAVES_ACTIVE = (ControllerState.SAFE, ControllerState.DEGRADED)


def fault_report(faults: Sequence[FaultSpec], status: Sequence[StatusSample],
                 run_end_s: float | None = None) -> list[dict]:
    """The ``faults`` list of metrics.json: per fault its timing as SUSP_STATUS shows it.

    - ``detected_s``: onset -> first status carrying the kind's flag (None: no such status, or
      the kind has no flag);
    - ``safe_or_degraded_s``: onset -> first status in the kind's expected SAFE/DEGRADED state
      (None for kinds whose expected state is ACTIVE, or when it was never reached);
    - ``recovered_s``: end -> first ACTIVE status after the end, counted only when the controller
      had left ACTIVE because of the fault (None otherwise or when it did not recover by the end);
    - ``worst_state``: the most severe state between onset and the end of the run (SAFE > DEGRADED
      > ACTIVE), to show e.g. that an ignored fault never left ACTIVE;
    - ``status_frames``: SUSP_STATUS frames between onset and end (the bus never went silent).
    """
    samples = sorted(status, key=lambda s: s.t_s)
    last_t = samples[-1].t_s if samples else None
    end_of_run = run_end_s if run_end_s is not None else last_t
    out = []
    for fault in faults:
        expect = fault.info.expect
        start, end = fault.start_s, fault.end_s
        during = [s for s in samples if s.t_s >= start]
        detected = next((s.t_s - start for s in during if expect.flag in s.flags), None) \
            if expect.flag else None
        reached = None
        if expect.state in _LEAVES_ACTIVE:
            reached = next((s.t_s - start for s in during if s.state == expect.state), None)
        left_active = any(s.state in _LEAVES_ACTIVE for s in during if s.t_s < end)
        recovered = None
        if left_active and math.isfinite(end):
            recovered = next((s.t_s - end for s in samples
                              if s.t_s >= end and s.state == ControllerState.ACTIVE), None)
        severity = {ControllerState.ACTIVE: 0, ControllerState.DEGRADED: 1, ControllerState.SAFE: 2,
                    ControllerState.INIT: 3}
        worst = max((s.state for s in during), key=lambda st: severity[st], default=None)
        out.append({
            "kind": fault.kind,
            "spec": fault.text or fault.kind,
            "start": start,
            "end": None if not math.isfinite(end) else end,
            "expected_state": expect.state.name,
            "flag": expect.flag,
            "detected_s": _rounded(detected),
            "safe_or_degraded_s": _rounded(reached),
            "recovered_s": _rounded(recovered),
            "worst_state": None if worst is None else worst.name,
            "status_frames": sum(1 for s in during if s.t_s < min(end, end_of_run or end) and s.on_wire),
            "note": expect.note,
        })
    return out


def _rounded(x: float | None) -> float | None:
    return None if x is None else round(float(x), 6)


def process_faults(specs: Iterable[FaultSpec | str]) -> list[FaultSpec]:
    """The faults a separate-process run can carry out (``kill-restart``); any other kind is a
    FaultSpecError naming it (the frame-level faults need the in-process tap: ``--interface virtual``)."""
    out = [f if isinstance(f, FaultSpec) else parse_fault(f) for f in specs]
    for f in out:
        if f.info.virtual_only:
            raise FaultSpecError(f"fault {(f.text or f.kind)!r}: frame-level faults are injected by the "
                                 "in-process tap; use --interface virtual (across processes only "
                                 "kill-restart is available)")
    return out


def kill_restart_report(events: Sequence[dict], cmd_t: Sequence[float], status_t: Sequence[float],
                        status_state: Sequence[str], driver_timeouts: Sequence[Sequence[float]],
                        hold_s: float) -> list[dict]:
    """The ``faults`` entries of ``kill-restart`` faults (simulation seconds).

    ``events`` are hil.processes' record of what was done (``killed_at_s``, ``restarted_at_s``);
    ``cmd_t``/``status_t``/``status_state`` the controller's DAMPER_CMD and SUSP_STATUS frames
    as logged; ``driver_timeouts`` the plant's (last command, de-energised) pairs. Per fault:

    - ``commands_stopped_s``: kill -> the last DAMPER_CMD before the silence (> 0: frames already
      on their way when the signal landed);
    - ``detected_s`` = ``safe_or_degraded_s``: kill -> the drivers' de-energise (the only
      receiver left to notice; ``damper.command_hold_s`` after the last command);
    - ``restart_first_status_s`` and ``restart_first_state``: restart -> the new process's first
      SUSP_STATUS, and the state it reports (INIT: a fresh controller trusts nothing yet);
    - ``recovered_s``: restart -> its first ACTIVE SUSP_STATUS; ``outage_s``: the last command
      of the killed process -> the first of the new one;
    - ``status_frames_during_outage``: SUSP_STATUS frames between the two (0: nothing spoke for
      the dead controller).
    """
    cmd = np.asarray(cmd_t, float)
    st = np.asarray(status_t, float)
    out = []
    for event in events:
        entry = {"fault": event["fault"], "kind": "kill-restart", "start_s": event["start_s"],
                 "duration_s": event["duration_s"], "expected_state": "SAFE", "expected_flag": None,
                 "killed_at_s": event.get("killed_at_s"), "restarted_at_s": event.get("restarted_at_s"),
                 "commands_stopped_s": None, "detected_s": None, "safe_or_degraded_s": None,
                 "drivers_hold_s": hold_s, "restart_first_status_s": None, "restart_first_state": None,
                 "recovered_s": None, "outage_s": None, "status_frames_during_outage": None}
        killed = event.get("killed_at_s")
        if killed is None:
            out.append(entry)
            continue
        # The silence is the first driver timeout at or after the kill (one period of slack: the
        # listener counts a set as it arrives, the plant's time is that set's).
        timeout = next(((last, off) for last, off in driver_timeouts if off >= killed - hold_s), None)
        if timeout is not None:
            last, off = timeout
            entry["commands_stopped_s"] = round(last - killed, 6)
            entry["detected_s"] = entry["safe_or_degraded_s"] = round(off - killed, 6)
        restarted = event.get("restarted_at_s")
        if restarted is not None:
            after = np.flatnonzero(st >= restarted)
            if after.size:
                entry["restart_first_status_s"] = round(float(st[after[0]]) - restarted, 6)
                entry["restart_first_state"] = status_state[int(after[0])]
            active = [i for i in after if status_state[int(i)] == "ACTIVE"]
            if active:
                entry["recovered_s"] = round(float(st[active[0]]) - restarted, 6)
            if timeout is not None:
                new_cmd = cmd[cmd > timeout[1]]
                if new_cmd.size:
                    entry["outage_s"] = round(float(new_cmd[0]) - timeout[0], 6)
                    entry["status_frames_during_outage"] = int(np.count_nonzero(
                        (st > timeout[0]) & (st < new_cmd[0])))
        out.append(entry)
    return out

"""What the controller says on the bus: the fault flags and the DAMPER_CMD / SUSP_STATUS frames.

``Fault`` bits 0..6 are the SUSP_STATUS fault signals (bits 24..30) in order; the higher bits are
internal (stats, logs, monitor) and never on the wire. ``StatusEncoder`` fills both frames from
typed values through the DBC's generated codecs (``codec.FrameEncoder``).
"""
from __future__ import annotations

import enum

from firmware_py.codec import DAMPER_CMD, SUSP_STATUS, FrameEncoder
from firmware_py.stats import OVERRUN_COUNT_MAX
from firmware_py.types import CORNERS, ControllerState, ControlMode

LATENESS_MAX_MS = 655.35      # CycleLatenessMax saturates at its DBC maximum
CURRENT_MAX_A = 4.095         # Current_xx at its DBC maximum


class Fault(enum.IntFlag):
    """Bits 0..6 are SUSP_STATUS bits 24..30 in order; the rest are internal."""
    STRUT_TIMEOUT = 1 << 0
    IMU_TIMEOUT = 1 << 1
    E2E = 1 << 2
    RANGE = 1 << 3
    OVERRUN = 1 << 4
    BUS_ERROR = 1 << 5
    KINEMATICS = 1 << 6
    MODE_REQ_TIMEOUT = 1 << 8
    MODE_UNAVAILABLE = 1 << 9
    CONTROL_LAW_ERROR = 1 << 10


STATUS_FAULT_SIGNALS = (
    (Fault.STRUT_TIMEOUT, "FaultStrutTimeout"), (Fault.IMU_TIMEOUT, "FaultImuTimeout"),
    (Fault.E2E, "FaultE2E"), (Fault.RANGE, "FaultRange"), (Fault.OVERRUN, "FaultOverrun"),
    (Fault.BUS_ERROR, "FaultBusError"), (Fault.KINEMATICS, "FaultKinematics"))

_FAULT_BY_VALUE: dict[int, Fault] = {}


def fault_of(bits: int) -> Fault:
    """The Fault for an int of bits, built once per distinct value (an IntFlag construction
    costs microseconds; a cycle makes one)."""
    fault = _FAULT_BY_VALUE.get(bits)
    if fault is None:
        fault = _FAULT_BY_VALUE[bits] = Fault(bits)
    return fault


class StatusEncoder:
    """DAMPER_CMD and SUSP_STATUS from currents, state, mode, faults and timing."""

    def __init__(self, encoder: FrameEncoder):
        self.encoder = encoder
        command_names = encoder.codecs[DAMPER_CMD].value_names
        order = tuple(command_names.index(f"Current_{c.upper()}") for c in CORNERS)
        self._command_order = None if order == (0, 1, 2, 3) else order
        status_names = encoder.codecs[SUSP_STATUS].value_names
        self._values: list[float] = [0] * len(status_names)
        self._flags: int | None = None   # the fault bits _values holds
        self._fault_slots = tuple((int(bit), status_names.index(name))
                                  for bit, name in STATUS_FAULT_SIGNALS)
        self._state = status_names.index("State")
        self._mode = status_names.index("ActiveMode")
        self._overruns = status_names.index("OverrunCount")
        self._lateness = status_names.index("CycleLatenessMax")
        if len(status_names) != len(self._fault_slots) + 4:
            raise ValueError(f"SUSP_STATUS signals {status_names} are not the ones this runtime "
                             "fills")

    def encode(self, currents, state: ControllerState, mode: ControlMode, faults: int,
               overrun_count: int, lateness_max_s: float) -> list[tuple[int, bytes]]:
        encoder = self.encoder
        command = currents if self._command_order is None else [currents[i] for i in self._command_order]
        cmd = (DAMPER_CMD, encoder.encode_values(DAMPER_CMD, command))
        values = self._values
        if faults != self._flags:
            self._flags = faults
            for bit, index in self._fault_slots:
                values[index] = 1 if faults & bit else 0
        values[self._state] = int(state)
        values[self._mode] = int(mode)
        values[self._overruns] = min(OVERRUN_COUNT_MAX, overrun_count)
        values[self._lateness] = min(LATENESS_MAX_MS, max(0.0, lateness_max_s * 1e3))
        return [cmd, (SUSP_STATUS, encoder.encode_values(SUSP_STATUS, values))]

"""Shared enums and typed records exchanged between the runtime, the control law and the tools."""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

CORNERS = ("fl", "fr", "rl", "rr")


class ControllerState(enum.IntEnum):
    """SUSP_STATUS.State (DBC value table ControllerState)."""
    INIT = 0
    ACTIVE = 1
    DEGRADED = 2
    SAFE = 3


class ControlMode(enum.IntEnum):
    """SUSP_MODE_REQ.ModeReq / SUSP_STATUS.ActiveMode (DBC value table ControlMode)."""
    SAFE = 0
    SKYHOOK_CG = 1
    SKYHOOK_RA = 2
    COMFORT_RA = 3

    @classmethod
    def from_cli(cls, name: str) -> "ControlMode":
        return _MODE_BY_CLI_NAME[name]

    @property
    def cli_name(self) -> str:
        return _CLI_NAME_BY_MODE[self]


_CLI_NAME_BY_MODE = {ControlMode.SAFE: "safe", ControlMode.SKYHOOK_CG: "sky-cg",
                     ControlMode.SKYHOOK_RA: "sky-ra", ControlMode.COMFORT_RA: "comfort-ra"}
_MODE_BY_CLI_NAME = {name: mode for mode, name in _CLI_NAME_BY_MODE.items()}
MODE_CLI_NAMES = tuple(_CLI_NAME_BY_MODE.values())


@dataclass(slots=True)
class SupervisedInputs:
    """What the control law sees in one cycle: the latest accepted, plausible sensor values.

    Values are SI (strut deflection in m, compression positive; specific force in m/s² at the
    IMU, body axes, gravity included; body rates in rad/s). ``strut_valid[i]`` is False for a
    corner whose strut signal is implausible; the runtime only calls the control law while the
    IMU and at least three struts are valid. ``accel_xy_valid`` is False while AccelX or AccelY
    is faulted: both are then 0.0, so that the vertical projection of the specific force uses
    AccelZ and the attitude only (the runtime runs DEGRADED).
    """
    t_s: float
    strut_defl_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    strut_valid: list[bool] = field(default_factory=lambda: [True, True, True, True])
    accel_m_per_s2: list[float] = field(default_factory=lambda: [0.0, 0.0, 9.81])
    rate_rad_per_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    accel_xy_valid: bool = True

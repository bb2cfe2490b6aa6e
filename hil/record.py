"""What one run leaves behind, in the harness's own normalised form.

``RunRecord`` holds the plant's physical signals (from the plant's recorder); ``BusTrace`` holds
the frames on the wire, read back from ``can.log`` so that every bus variant (virtual lockstep,
separate processes over udp_multicast or socketcan) is analysed by the same code, from the same
file a user gets.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from firmware_py.codec import DAMPER_CMD, IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_STATUS, FrameDecoder
from firmware_py.types import ControllerState


@dataclass
class RunRecord:
    """Plant signals sampled at ``fs_hz`` (corner order fl, fr, rl, rr; SI units)."""
    t: np.ndarray                    # (n,) s
    fs_hz: float
    heave_acc: np.ndarray            # (n,) body heave acceleration at the CG, m/s^2
    pitch_acc: np.ndarray            # (n,) rad/s^2
    roll_acc: np.ndarray             # (n,) rad/s^2
    sf_cg: np.ndarray                # (n, 3) specific force at the CG, body axes, m/s^2
    sf_seat: np.ndarray              # (n, 3) specific force at the seat point
    tire_force_N: np.ndarray         # (n, 4) vertical tire load (>= 0)
    tire_static_N: np.ndarray        # (4,)
    strut_defl_m: np.ndarray         # (n, 4) compression +
    free_bump_m: np.ndarray          # (4,) strut deflection to the bump stop
    free_rebound_m: np.ndarray       # (4,) strut extension to the rebound stop
    end_stop_contact: np.ndarray     # (n, 4) bool, strut on a stop
    lift_off: np.ndarray             # (n, 4) bool, tire off the ground
    current_delivered_A: np.ndarray  # (n, 4) current at the damper after the actuator
    seat_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    end_stop_hits: np.ndarray | None = None  # (4,) the plant's own count, when it keeps one


@dataclass
class BusTrace:
    """Frames as logged (controller's view: Rx = from the vehicle, Tx = from the controller)."""
    sensor_t: dict[int, np.ndarray] = field(default_factory=dict)   # frame id -> timestamps
    cmd_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cmd_current_A: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    status_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status_state: list[str] = field(default_factory=list)
    status_overrun_count: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status_lateness_max_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    frames_per_id: dict[str, int] = field(default_factory=dict)
    total_frames: int = 0


def read_bus_trace(log_path: Path, time_origin_s: float = 0.0) -> BusTrace:
    """Parse a candump log written by the harness (python-can ``can.LogReader``, cantools decode).
    ``time_origin_s`` is subtracted from every timestamp (a wall-clock capture onto simulation
    time)."""
    decoder = FrameDecoder()
    sensor: dict[int, list[float]] = {STRUT_POS: [], IMU_ACCEL: [], IMU_RATE: []}
    cmd_t, cmd_i, st_t, st_s, st_ov, st_late = [], [], [], [], [], []
    per_id: dict[str, int] = {}
    total = 0
    for msg in can.LogReader(str(log_path)):
        msg.timestamp -= time_origin_s
        total += 1
        key = f"0x{msg.arbitration_id:03X}"
        per_id[key] = per_id.get(key, 0) + 1
        fid = msg.arbitration_id
        # Only well-formed 11-bit data frames of the contract are signals; a flood of foreign or
        # malformed frames (fault injection) is counted above and nothing more.
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or len(msg.data) != 8:
            continue
        if fid in sensor:
            sensor[fid].append(msg.timestamp)
        elif msg.is_rx:
            # DAMPER_CMD/SUSP_STATUS are the controller's own (T) frames; the same IDs arriving
            # from elsewhere (an ID flood) are foreign traffic, not its commands.
            continue
        elif fid == DAMPER_CMD:
            sig = decoder.decode(fid, bytes(msg.data))
            cmd_t.append(msg.timestamp)
            cmd_i.append([sig["Current_FL"], sig["Current_FR"], sig["Current_RL"], sig["Current_RR"]])
        elif fid == SUSP_STATUS:
            sig = decoder.decode(fid, bytes(msg.data))
            st_t.append(msg.timestamp)
            st_s.append(ControllerState(int(sig["State"])).name)
            st_ov.append(sig["OverrunCount"])
            st_late.append(sig["CycleLatenessMax"])
    return BusTrace(
        sensor_t={k: np.asarray(v) for k, v in sensor.items()},
        cmd_t=np.asarray(cmd_t), cmd_current_A=np.asarray(cmd_i).reshape(-1, 4),
        status_t=np.asarray(st_t), status_state=st_s,
        status_overrun_count=np.asarray(st_ov), status_lateness_max_ms=np.asarray(st_late),
        frames_per_id=dict(sorted(per_id.items())), total_frames=total)


def first_sensor_time(log_path: Path) -> float | None:
    """Timestamp of the first STRUT_POS in a log (where a wall-clock capture's cycle 0 is)."""
    for msg in can.LogReader(str(log_path)):
        if msg.arbitration_id == STRUT_POS:
            return msg.timestamp
    return None

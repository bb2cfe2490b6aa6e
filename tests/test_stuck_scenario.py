"""Stuck detection against the project's plant: no false alarm from a healthy IMU whose noise is
below one LSB on a smooth straight road, and the faults it is for still found.

The plant drives the controller in lockstep (frames encoded with the real DBC scaling); the IMU
noise is set to a tenth of an LSB, so the quantised channels of an axis the road does not excite
sit on one code for the whole drive.
"""
from __future__ import annotations

import can
import numpy as np
import pytest

from firmware_py.codec import IMU_ACCEL, FrameDecoder, FrameEncoder
from firmware_py.config import load_config
from firmware_py.runtime import ControllerCore
from firmware_py.scheduler import FrameTrigger
from firmware_py.types import ControllerState, ControlMode
from hil.harness import resolve_run
from plant_sim.params import load_vehicle
from plant_sim.vehicle import VehiclePlant

P = 0.01
QUIET_IMU = {"accel_noise_m_per_s2": 0.0001, "gyro_noise_rad_per_s": 0.00001,   # 0.1 LSB
             "strut_noise_mm": 0.05}                                             # 0.5 LSB


def _drive(track: str, duration_s: float, *, freeze=(), freeze_at_s=0.0, plant=None):
    """(core, longest same-code run per signal, heave velocity estimate per cycle)."""
    config = load_config(overrides={"plant": dict(QUIET_IMU, **(plant or {}))})
    track_obj, speed, _ = resolve_run(track, None, duration_s, 1)
    vehicle = VehiclePlant(load_vehicle(overrides={"sensors": dict(QUIET_IMU, **(plant or {}))}), track_obj, speed, 1,
                           damper="semi-active", record_hz=0.0, mode_request=int(ControlMode.SKYHOOK_RA),
                           start_at_rest=False)
    core = ControllerCore(config, ControlMode.SKYHOOK_RA)
    assert core.control_law is not None, core.law_unavailable_reason
    trigger = FrameTrigger(core, P)
    decoder, encoder = FrameDecoder(), FrameEncoder()
    frozen: dict[str, float] = {}
    longest = dict.fromkeys(core.supervisor.signals, 0)
    heave = []
    for k in range(int(round(duration_s / P))):
        for msg in vehicle.sensor_frames(k * P):
            data = bytes(msg.data)
            if freeze and msg.arbitration_id == IMU_ACCEL:
                # every IMU_ACCEL through one encoder: its alive counter runs on unbroken
                values = {n: v for n, v in decoder.decode(IMU_ACCEL, data).items()
                          if not n.startswith("E2E")}
                if k * P >= freeze_at_s:
                    for name in freeze:
                        values[name] = frozen.setdefault(name, values[name])
                _, data = encoder.encode("IMU_ACCEL", values)
            trigger.feed(msg.arbitration_id, data, msg.timestamp)
        for t_cycle, frames in trigger.advance_to((k + 1) * P):
            for frame_id, payload in frames:
                vehicle.on_frame(can.Message(arbitration_id=frame_id, data=payload,
                                             is_extended_id=False, timestamp=t_cycle))
        for name, m in core.supervisor.signals.items():
            longest[name] = max(longest[name], m.same_count)
        heave.append(core.last_output.heave_velocity_m_per_s if core.last_output else 0.0)
    return core, longest, np.array(heave)


@pytest.mark.parametrize("track, strut_noise_mm", [("nf-heave", 0.0), ("washboard-sym", 0.0),
                                                   ("nf-heave", 0.05), ("iso8608-A", 0.05)])
def test_quiet_healthy_imu_on_a_smooth_straight_road_is_never_stuck(track, strut_noise_mm):
    core, longest, _ = _drive(track, 8.0, plant={"strut_noise_mm": strut_noise_mm})
    stuck_cycles = core.config.supervision.stuck_cycles
    assert not [key for key in core.stats.plausibility_by_signal if key[1] == "stuck"]
    assert core.stats.state_cycles[ControllerState.SAFE] == 0
    assert core.stats.state_cycles[ControllerState.DEGRADED] == 0
    if track != "iso8608-A":
        # heave and pitch are excited on these roads, so their channels keep moving
        assert longest["AccelZ"] < stuck_cycles and longest["PitchRate"] < stuck_cycles
    if track != "iso8608-A" and strut_noise_mm == 0.0:
        # the scenario that matters: left = right, so roll is not excited and a roll channel holds
        # one code longer than stuck_cycles while the heave and pitch channels move (the rule
        # "stuck while any other signal moves" called it stuck). With strut noise the law's roll
        # commands shake the body by a few LSB now and then, so how long a roll code holds there
        # depends on the estimator and the law; that case only checks that no alarm is raised.
        assert max(longest["RollRate"], longest["AccelY"]) > stuck_cycles
    if strut_noise_mm == 0.0:
        # noise-free struts: the law commands no roll at all, the roll channels never move
        assert min(longest["RollRate"], longest["AccelY"]) > 3 * stuck_cycles


def test_frozen_vertical_accel_is_still_found_and_goes_safe():
    core, _, _ = _drive("nf-heave", 5.0, freeze=("AccelZ",), freeze_at_s=2.0)
    assert core.stats.plausibility_by_signal.get(("AccelZ", "stuck"), 0) > 0
    safe = [tr for tr in core.transitions if tr.to_state is ControllerState.SAFE]
    stuck_s = core.config.supervision.stuck_cycles * P
    assert safe and "AccelZ stuck" in safe[0].cause
    assert 2.0 + stuck_s - P <= safe[0].t_s <= 2.0 + stuck_s + 0.5


def test_frozen_horizontal_accels_degrade_and_the_fallback_keeps_the_heave_estimate():
    healthy_core, _, healthy = _drive("nf-heave", 8.0)
    core, _, degraded = _drive("nf-heave", 8.0, freeze=("AccelX",), freeze_at_s=2.0)
    stuck_s = core.config.supervision.stuck_cycles * P
    assert core.stats.plausibility_by_signal.get(("AccelX", "stuck"), 0) > 0
    assert core.stats.state_cycles[ControllerState.SAFE] == 0
    entered = [tr for tr in core.transitions if tr.to_state is ControllerState.DEGRADED]
    assert entered and "AccelX stuck" in entered[0].cause
    assert entered[0].t_s <= 2.0 + stuck_s + 0.5
    assert core.state is ControllerState.DEGRADED
    # the vertical from AccelZ and the attitude: the heave velocity the law controls with stays
    # within a few per cent of the healthy run's
    window = slice(int(4.0 / P), None)
    error = np.sqrt(np.mean((degraded[window] - healthy[window]) ** 2))
    scale = np.sqrt(np.mean(healthy[window] ** 2))
    assert scale > 0.005 and error < 0.05 * scale, (error, scale)
    assert healthy_core.stats.state_cycles[ControllerState.DEGRADED] == 0

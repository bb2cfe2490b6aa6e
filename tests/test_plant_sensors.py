"""The plant's CAN side: sensor frames per the CAN matrix, DAMPER_CMD reception."""
from __future__ import annotations

import can
import numpy as np
import pytest

from firmware_py.codec import (IMU_ACCEL, IMU_RATE, STRUT_POS, SUSP_MODE_REQ, E2EReceiver,
                               FrameDecoder, FrameEncoder)
from plant_sim.params import load_vehicle
from firmware_py.types import ControlMode
from plant_sim.tracks import make_track
from plant_sim.vehicle import VehiclePlant

STRUT_LSB_MM, ACCEL_LSB, GYRO_LSB = 0.1, 0.001, 0.0001


def _plant(overrides=None, **kw):
    vehicle = load_vehicle(overrides=overrides)
    kw.setdefault("start_at_rest", False)
    return VehiclePlant(vehicle, make_track("iso-rough", seed=2), seed=3, damper="passive", **kw)


QUIET = {"sensors": {"strut_noise_mm": 0.0, "accel_noise_m_per_s2": 0.0, "gyro_noise_rad_per_s": 0.0,
                   "accel_bias_m_per_s2": [0.0, 0.0, 0.0], "gyro_bias_rad_per_s": [0.0, 0.0, 0.0]}}


def test_level_vehicle_at_rest_reads_plus_g():
    plant = _plant(QUIET)
    frames = plant.sensor_frames(0.0)
    accel = FrameDecoder().decode(IMU_ACCEL, bytes(frames[1].data))
    assert accel["AccelZ"] == pytest.approx(9.81, abs=ACCEL_LSB)
    assert abs(accel["AccelX"]) <= ACCEL_LSB and abs(accel["AccelY"]) <= ACCEL_LSB


def test_frames_decode_to_the_true_state_within_quantisation():
    plant = _plant(QUIET)
    decoder, e2e = FrameDecoder(), E2EReceiver()
    worst = np.zeros(3)
    for k in range(300):
        frames = plant.sensor_frames(k * 0.01)
        true = plant.true_sensors()
        ids = [m.arbitration_id for m in frames]
        assert ids[:3] == [STRUT_POS, IMU_ACCEL, IMU_RATE]
        assert (SUSP_MODE_REQ in ids) == (k % 10 == 0)
        phase = plant.vehicle.sensors.sensor_phase_s
        assert all(k * 0.01 + phase <= m.timestamp < (k + 1) * 0.01 for m in frames)
        for m in frames:
            assert e2e.check(m.arbitration_id, bytes(m.data)).accepted
        strut = decoder.decode(STRUT_POS, bytes(frames[0].data))
        accel = decoder.decode(IMU_ACCEL, bytes(frames[1].data))
        rate = decoder.decode(IMU_RATE, bytes(frames[2].data))
        s = np.array([strut[f"StrutDefl_{c}"] for c in ("FL", "FR", "RL", "RR")]) - true["strut_defl_m"] * 1e3
        a = np.array([accel[f"Accel{c}"] for c in "XYZ"]) - true["accel_m_per_s2"]
        r = np.array([rate[n] for n in ("RollRate", "PitchRate", "YawRate")]) - true["rate_rad_per_s"]
        worst = np.maximum(worst, [np.max(np.abs(s)), np.max(np.abs(a)), np.max(np.abs(r))])
    assert worst[0] <= STRUT_LSB_MM / 2 + 1e-9
    assert worst[1] <= ACCEL_LSB / 2 + 1e-9
    assert worst[2] <= GYRO_LSB / 2 + 1e-9
    assert plant.recorder.strut_defl.std() > 1e-3  # the road moved the struts


def test_noise_and_bias_stay_within_their_configured_size():
    plant = _plant()
    pc = plant.vehicle.sensors
    decoder = FrameDecoder()
    errors = []
    for k in range(400):
        frames = plant.sensor_frames(k * 0.01)
        true = plant.true_sensors()
        accel = decoder.decode(IMU_ACCEL, bytes(frames[1].data))
        errors.append(np.array([accel[f"Accel{c}"] for c in "XYZ"]) - true["accel_m_per_s2"])
    errors = np.array(errors)
    np.testing.assert_allclose(errors.mean(axis=0), pc.accel_bias_m_per_s2, atol=4 * pc.accel_noise_m_per_s2 / 20 + ACCEL_LSB)
    assert np.all(np.abs(errors - pc.accel_bias_m_per_s2) <= 5 * pc.accel_noise_m_per_s2 + ACCEL_LSB)
    assert errors.std(axis=0) == pytest.approx([pc.accel_noise_m_per_s2] * 3, rel=0.2)


def test_mode_request_is_configurable():
    plant = _plant(mode_request=ControlMode.SKYHOOK_CG)
    frames = plant.sensor_frames(0.0)
    mode = FrameDecoder().decode(SUSP_MODE_REQ, bytes(frames[3].data))
    assert mode["ModeReq"] == int(ControlMode.SKYHOOK_CG)


def _command(encoder, currents):
    frame_id, data = encoder.encode("DAMPER_CMD", {f"Current_{c}": v for c, v in zip(("FL", "FR", "RL", "RR"), currents)})
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=0.0)


def test_corrupted_damper_cmd_is_discarded_and_a_valid_one_applied():
    plant = VehiclePlant("nominal", make_track("iso-rough", seed=2), damper="semi-active", record_hz=1000.0,
                         start_at_rest=False)
    encoder = FrameEncoder()
    good = _command(encoder, [2.0, 2.0, 2.0, 2.0])
    assert plant.on_frame(good, t_s=0.0)
    bad = _command(encoder, [0.5, 0.5, 0.5, 0.5])
    corrupted = bytearray(bad.data)
    corrupted[3] ^= 0x10
    bad.data = corrupted
    assert not plant.on_frame(bad, t_s=0.005)
    assert plant.stats["damper_cmd_discarded"] == 1
    assert plant.stats["damper_cmd_accepted"] == 1
    plant.advance(0.025)
    delivered = plant.recorder.current_delivered[-1]
    assert np.all(delivered > 1.5)  # still heading for 2 A: the corrupted 0.5 A never arrived
    other = can.Message(arbitration_id=0x210, data=bytes(8), is_extended_id=False, timestamp=0.0)
    assert not plant.on_frame(other)
    assert plant.stats["damper_cmd_discarded"] == 1

"""Estimator laws on simulated sample sequences (no wall time): heave tracking and drift,
lever-arm compensation, attitude signs, strut velocity sign and lag."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.control.estimator import (HEAVE_WARM_UP_S, NO_CORNER_LOST, SEVERAL_CORNERS_LOST, BodyStateEstimator,
                                           StrutVelocityEstimator, attitude_plane_operator, lost_corner_index)
from firmware_py.control.filters import first_order_response

T = 0.01
G = 9.81
ARM_X = (1.5, 1.5, -1.5, -1.5)
ARM_Y = (1.2, -1.2, 1.2, -1.2)
HEAVE_CORNER_HZ = 0.05
IMU = (0.2, 0.0, -0.4)


def make_body(imu=IMU):
    return BodyStateEstimator(gravity=G, imu_position_m=imu, design_arm_x=ARM_X, design_arm_y=ARM_Y, period_s=T,
                              heave_corner_hz=HEAVE_CORNER_HZ, attitude_corner_hz=0.1, derivative_corner_hz=20.0)


def fit_sinusoid(t, y, f):
    """Complex amplitude of the f-component of y(t) (least squares on sin/cos)."""
    basis = np.column_stack([np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t)])
    (c, s), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return complex(c, -s)  # y = Re(A e^{j w t})


def predicted_heave_ratio(f):
    """Estimated / true velocity of the discretised s/(s+w)² chain at frequency f."""
    hp = first_order_response(1.0, 0.0, HEAVE_CORNER_HZ, T, f)
    leaky = first_order_response(0.0, 1.0, HEAVE_CORNER_HZ, T, f)
    return hp * leaky * complex(0.0, 2 * math.pi * f)


@pytest.mark.parametrize("frequency_hz", [0.94, 1.5, 4.0])
def test_heave_velocity_tracks_a_sinusoid(frequency_hz):
    amplitude = 0.02
    body = make_body()
    omega = 2 * math.pi * frequency_hz
    n = 6000
    t = np.arange(n) * T
    estimate = np.empty(n)
    for k in range(n):
        z = amplitude * math.sin(omega * t[k])
        accel_z = G - amplitude * omega * omega * math.sin(omega * t[k])
        body.update((0.0, 0.0, accel_z), (0.0, 0.0, 0.0), (-z, -z, -z, -z), NO_CORNER_LOST)
        estimate[k] = body.heave_velocity
    last = t >= 40.0
    measured = fit_sinusoid(t[last], estimate[last], frequency_hz)
    true = complex(amplitude * omega, 0.0)  # ż = A w cos(w t)
    ratio = measured / true
    assert abs(abs(ratio) - 1.0) < 0.05
    # Documented phase: lead 2 atan(w_h / W) of s/(s+w_h)^2 (6.1 deg at 0.94 Hz), reproduced to 0.2 deg.
    lead_deg = math.degrees(math.atan2(ratio.imag, ratio.real))
    assert lead_deg == pytest.approx(math.degrees(2 * math.atan(HEAVE_CORNER_HZ / frequency_hz)), abs=0.2)
    predicted = predicted_heave_ratio(frequency_hz)
    assert abs(ratio - predicted) < 2e-3


def test_heave_velocity_does_not_drift_with_sensor_bias():
    rng = np.random.default_rng(20240601)
    body = make_body()
    minutes = 10
    n = minutes * 6000
    accel_bias = np.array([0.05, -0.03, 0.05])
    gyro_bias = np.array([0.002, -0.001, 0.0005])
    accel = accel_bias + np.array([0.0, 0.0, G]) + rng.normal(0.0, 0.02, (n, 3))
    rates = gyro_bias + rng.normal(0.0, 0.001, (n, 3))
    travel = rng.normal(0.0, 1e-4, (n, 4))
    velocity = np.empty(n)
    for k in range(n):
        body.update(accel[k].tolist(), rates[k].tolist(), travel[k].tolist(), NO_CORNER_LOST)
        velocity[k] = body.heave_velocity
    per_minute = velocity.reshape(minutes, 6000).mean(axis=1)
    # A plain integrator would be at 0.05 m/s² x 600 s = 30 m/s; a leaky one at b / w = 0.16 m/s.
    assert np.all(np.abs(per_minute[1:]) < 1e-3)
    assert np.max(np.abs(velocity[n // 2:])) < 0.015
    assert abs(np.mean(velocity[-6000:])) < 1e-3


def _pitch_oscillation(body, amplitude_rad, frequency_hz, seconds):
    """Pure pitch about the CG (CG fixed in space), IMU off the CG; returns estimated heave velocities."""
    w = 2 * math.pi * frequency_hz
    rx, ry, rz = IMU
    out = []
    for k in range(int(seconds / T)):
        t = k * T
        theta = amplitude_rad * math.sin(w * t)
        q = amplitude_rad * w * math.cos(w * t)
        qdot = -amplitude_rad * w * w * math.sin(w * t)
        # IMU acceleration in body axes: w_dot x r + w x (w x r) with w = (0, q, 0).
        ax = qdot * rz - q * q * rx
        az = -qdot * rx - q * q * rz
        fx, fz = ax - G * math.sin(theta), az + G * math.cos(theta)
        travel = [x * theta for x in ARM_X]  # nose down (theta > 0): front wheels in bump
        body.update((fx, 0.0, fz), (0.0, q, 0.0), travel, NO_CORNER_LOST)
        out.append(body.heave_velocity)
    return np.array(out)


def test_lever_arm_and_attitude_are_compensated():
    compensated = _pitch_oscillation(make_body(), 0.02, 1.0, 60.0)[-2000:]
    naive = _pitch_oscillation(make_body(imu=(0.0, 0.0, 0.0)), 0.02, 1.0, 60.0)[-2000:]
    # Uncompensated, the tangential acceleration 0.2 m x 0.79 rad/s² reads as 25 mm/s of heave.
    assert np.max(np.abs(naive)) > 0.02
    assert np.max(np.abs(compensated)) < 0.1 * np.max(np.abs(naive))


def test_attitude_signs_follow_iso_8855():
    body = make_body()
    theta, phi = 0.01, -0.02
    # Body pitched nose down by theta and rolled (left up) by phi over level wheels:
    # body corner height relative to the wheel = -travel = -x theta + y phi.
    travel = [x * theta - y * phi for x, y in zip(ARM_X, ARM_Y)]
    for _ in range(3000):
        f = (-G * math.sin(theta), G * math.sin(phi) * math.cos(theta), G * math.cos(phi) * math.cos(theta))
        body.update(f, (0.0, 0.0, 0.0), travel, NO_CORNER_LOST)
    assert body.pitch == pytest.approx(theta, abs=1e-9)
    assert body.roll == pytest.approx(phi, abs=1e-9)
    assert abs(body.heave_velocity) < 1e-9


@pytest.mark.parametrize("lost", [0, 1, 2, 3, NO_CORNER_LOST])
def test_attitude_plane_from_three_or_four_corners(lost):
    pitch_row, roll_row = attitude_plane_operator(ARM_X, ARM_Y, lost)
    z, theta, phi = 0.013, 0.004, -0.007
    travel = [-(z - x * theta + y * phi) for x, y in zip(ARM_X, ARM_Y)]
    travel_seen = [99.0 if j == lost else travel[j] for j in range(4)]  # a lost corner must not count
    assert sum(a * b for a, b in zip(pitch_row, travel_seen)) == pytest.approx(theta, abs=1e-12)
    assert sum(a * b for a, b in zip(roll_row, travel_seen)) == pytest.approx(phi, abs=1e-12)


def test_start_up_takes_the_first_samples_for_motion_not_for_a_steady_state():
    body = make_body()
    struts = StrutVelocityEstimator(period_s=T, corner_hz=20.0)
    body.update((0.3, -0.2, G + 0.4), (0.05, -0.03, 0.02), (0.01, 0.02, -0.01, 0.0), NO_CORNER_LOST)
    struts.update((0.03, -0.02, 0.05, 0.0), (True, True, True, True))
    # The first vertical acceleration is motion over the first half period (no sensor offset,
    # no velocity before it), not the accelerometer's offset.
    assert 0.0 < body.heave_velocity < body.vertical_accel * T
    assert body.roll != 0.0  # strut attitude, not p / w_a
    assert body.roll == pytest.approx(body.roll_strut)
    assert struts.deflection_rate == [0.0, 0.0, 0.0, 0.0] and not struts.ready
    struts.update((0.031, -0.02, 0.05, 0.0), (True, True, True, True))
    assert struts.ready
    assert struts.deflection_rate[0] == pytest.approx(0.1, rel=1e-9)   # the finite difference, at once
    assert not body.ready


def test_ready_after_the_warm_up():
    body = make_body()
    n = round(HEAVE_WARM_UP_S / T)
    for k in range(n):
        assert not body.ready
        body.update((0.0, 0.0, G), (0.0, 0.0, 0.0), (0.0,) * 4, NO_CORNER_LOST)
    assert body.ready
    body.reset()
    assert not body.ready


def _heave_oscillation(body, k_range, phase, amplitude=0.02, frequency_hz=1.0):
    omega = 2 * math.pi * frequency_hz
    true, estimate = [], []
    for k in k_range:
        arg = omega * k * T + phase
        z = amplitude * math.sin(arg)
        body.update((0.0, 0.0, G - amplitude * omega * omega * math.sin(arg)), (0.0, 0.0, 0.0), (-z,) * 4,
                    NO_CORNER_LOST)
        true.append(amplitude * omega * math.cos(arg))
        estimate.append(body.heave_velocity)
    return np.array(true), np.array(estimate)


@pytest.mark.parametrize("phase", [math.pi / 2, 1.0, 0.0, -2.0])
def test_started_mid_oscillation_the_heave_estimate_is_good_within_2_s(phase):
    # Started at the peak acceleration (phase pi/2), the former start-up took 0.79 m/s² for the
    # accelerometer's offset: 7 times the velocity amplitude of error over 2...4 s.
    amplitude_v = 0.02 * 2 * math.pi
    reference = make_body()
    _heave_oscillation(reference, range(-6000, 0), phase)
    true, joined = _heave_oscillation(make_body(), range(0, 400), phase)
    _, uninterrupted = _heave_oscillation(reference, range(0, 400), phase)
    error = np.sqrt(np.mean((joined[200:] - true[200:]) ** 2))
    error_uninterrupted = np.sqrt(np.mean((uninterrupted[200:] - true[200:]) ** 2))
    assert error < 0.2 * amplitude_v
    assert error < 2.0 * error_uninterrupted


def test_a_joined_estimator_becomes_the_uninterrupted_one():
    # Steady state: the nominal filter, bit for bit in its coefficients; the start only leaves a
    # transient that decays with the double corner.
    reference = make_body()
    _heave_oscillation(reference, range(-6000, 0), 1.0)
    _, joined = _heave_oscillation(make_body(), range(0, 9000), 1.0)
    _, uninterrupted = _heave_oscillation(reference, range(0, 9000), 1.0)
    assert abs(joined[-1] - uninterrupted[-1]) < 1e-6 * 0.02 * 2 * math.pi


def test_strut_velocity_sign_amplitude_and_lag():
    struts = StrutVelocityEstimator(period_s=T, corner_hz=20.0)
    f, amp, mr = 2.0, 0.03, 0.69
    w = 2 * math.pi * f
    n = 1000
    t = np.arange(n) * T
    v_rel = np.empty(n)
    out = [0.0] * 4
    for k in range(n):
        d = amp * math.sin(w * t[k])
        struts.update((d, d, d, d), (True, True, True, True))
        struts.relative_velocity((mr, mr, mr, mr), out)
        v_rel[k] = out[0]
    measured = fit_sinusoid(t[200:], v_rel[200:], f)
    # Compression rate amp w cos(w t) -> v_rel = -(amp w / mr) cos(w t) (extension +).
    ratio = measured / complex(-amp * w / mr, 0.0)
    assert abs(ratio) == pytest.approx(1.0, abs=0.01)
    lag_s = -math.atan2(ratio.imag, ratio.real) / w
    assert lag_s == pytest.approx(math.atan(2 / T * math.tan(w * T / 2) / (2 * math.pi * 20.0)) / w, rel=1e-3)
    assert 0.0075 < lag_s < 0.0081  # ~8 ms: 1 / (2 pi 20 Hz)


def test_invalid_corner_holds_and_restarts_without_kick():
    struts = StrutVelocityEstimator(period_s=T, corner_hz=20.0)
    valid, invalid = (True,) * 4, (True, False, True, True)
    for k in range(20):
        struts.update((0.01,) * 4, valid)
    struts.update((0.01, 0.5, 0.01, 0.01), invalid)
    assert struts.deflection_held[1] == 0.01 and struts.deflection_rate[1] == 0.0
    struts.update((0.01, 0.04, 0.01, 0.01), valid)  # back, 3 cm away from the held value
    assert struts.deflection_rate[1] == 0.0
    assert struts.deflection_held[1] == 0.04


def test_lost_corner_index():
    assert lost_corner_index((True, True, True, True)) == NO_CORNER_LOST
    assert lost_corner_index((True, True, False, True)) == 2
    assert lost_corner_index((False, True, False, True)) == SEVERAL_CORNERS_LOST

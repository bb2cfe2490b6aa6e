"""Control options beyond the reference's pure skyhook (THEORY §10): degressive range, ground-hook
blend, coefficient smoothing; and the passive "real" damper's shape (THEORY §6)."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import load_config
from firmware_py.control import ControlLaw
from firmware_py.control import skyhook
from firmware_py.control.filters import bilinear_first_order, first_order_response
from firmware_py.control.semiactive import SemiActiveRealiser
from firmware_py.damper import DamperCharacteristic
from firmware_py.kinematics.rcmap import RollCentreMap
from firmware_py.types import ControlMode, SupervisedInputs
from plant_sim.vehicle import DegressivePassiveDamper

CONFIG = load_config()
RC_MAP = RollCentreMap.load_default(CONFIG)
DAMPER = DamperCharacteristic.from_config(CONFIG.damper)
G = CONFIG.vehicle.gravity_m_per_s2
RA = ControlMode.SKYHOOK_RA
NO_SKY = {"zeta_heave": 0.0, "zeta_pitch": 0.0, "zeta_roll": 0.0}


def law_with(**controller):
    return ControlLaw(load_config(overrides={"controller": controller}), RC_MAP)


def inputs(defl, accel=(0.0, 0.0, G), rates=(0.0, 0.0, 0.0)):
    return SupervisedInputs(0.0, list(defl), [True] * 4, list(accel), list(rates))


# --- degressive range --------------------------------------------------------------------------
KNEE = 0.15
PLAIN = SemiActiveRealiser(DAMPER, CONFIG.controller.v_eps_m_per_s)
DEGRESSIVE = SemiActiveRealiser(DAMPER, CONFIG.controller.v_eps_m_per_s, KNEE)


@settings(max_examples=400, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False), st.floats(-3.0, 3.0, allow_nan=False))
def test_degressive_range_caps_the_force_beyond_the_knee_and_is_plain_below(force, v_rel):
    c = DEGRESSIVE.coefficient_for_force(force, v_rel)
    plain = PLAIN.coefficient_for_force(force, v_rel)
    assert DAMPER.c_min_wheel <= c <= plain
    if abs(v_rel) <= KNEE:
        assert c == plain
    else:
        # largest force: (c_max - c_min) v_knee + c_min |v_rel| (slope c_min beyond the knee)
        span = DAMPER.c_max_wheel - DAMPER.c_min_wheel
        assert c * abs(v_rel) <= span * KNEE + DAMPER.c_min_wheel * abs(v_rel) + 1e-6
        assert c == pytest.approx(min(plain, DEGRESSIVE.coefficient_cap(v_rel)), rel=1e-12)


def test_degressive_cap_is_continuous_at_the_knee_and_zero_knee_is_the_linear_range():
    assert DEGRESSIVE.coefficient_cap(KNEE) == DAMPER.c_max_wheel
    assert DEGRESSIVE.coefficient_cap(KNEE * (1 + 1e-9)) == pytest.approx(DAMPER.c_max_wheel, rel=1e-8)
    assert PLAIN.coefficient_cap(5.0) == DAMPER.c_max_wheel
    with pytest.raises(ValueError):
        SemiActiveRealiser(DAMPER, 0.01, -0.1)


# --- ground-hook -------------------------------------------------------------------------------
def _wheel_moving_up(law, strut_rate=0.2, cycles=60):
    """Body still (no acceleration, no rates), every strut compressing at strut_rate: the wheels
    move up at strut_rate / MR."""
    out = None
    for k in range(cycles):
        d = 0.01 + strut_rate * k * 0.01
        out = law.step(inputs((d, d, d, d)), RA)
    return out


def test_groundhook_alone_resists_the_wheel_motion_with_its_gain():
    zeta_g = 0.4
    law = law_with(groundhook_zeta=zeta_g, **NO_SKY)
    out = _wheel_moving_up(law)
    s, v = CONFIG.suspension, CONFIG.vehicle
    c_w = skyhook.critical_wheel(s.spring_rate_wheel_front_N_per_m, s.tire_stiffness_N_per_m, v.mass_wheel_front_kg)
    assert c_w == pytest.approx(2.0 * math.sqrt((s.spring_rate_wheel_front_N_per_m + s.tire_stiffness_N_per_m)
                                                * v.mass_wheel_front_kg))
    for j in range(4):
        v_rel = out.v_rel_m_per_s[j]
        assert v_rel < 0.0                                  # compression: the wheel comes up
        wheel = law.wheel_velocity_m_per_s[j]
        assert wheel == pytest.approx(-v_rel, rel=1e-6)     # the body is still: zdot1 = -v_rel
        assert out.force_demand_N[j] == pytest.approx(zeta_g * c_w * wheel, rel=1e-9)
        # the damper resists the compression with the ground-hook coefficient (inside the range)
        assert out.coefficient_wheel[j] == pytest.approx(min(max(zeta_g * c_w, DAMPER.c_min_wheel),
                                                             DAMPER.c_max_wheel), rel=1e-6)


def test_groundhook_off_is_the_pure_skyhook():
    pure = law_with(groundhook_zeta=0.0)
    blended = law_with(groundhook_zeta=0.3)
    a, b = _wheel_moving_up(pure), _wheel_moving_up(blended)
    assert max(abs(f) for f in a.force_demand_N) < 1e-3       # body still: no skyhook demand
    assert all(f > 0.0 for f in b.force_demand_N)             # wheel up: push the body up


# --- coefficient smoothing ---------------------------------------------------------------------
def test_coefficient_filter_is_a_first_order_low_pass_of_the_demand():
    corner_hz = 5.0
    period = CONFIG.runtime.period_s
    plain = law_with(groundhook_zeta=0.4, **NO_SKY)
    smooth = law_with(groundhook_zeta=0.4, coefficient_filter_hz=corner_hz, **NO_SKY)
    # A demand that steps from c_min (struts at rest) to the ground-hook coefficient.
    rows = []
    for k in range(80):
        d = 0.01 + (0.2 * (k - 20) * 0.01 if k >= 20 else 0.0)
        rows.append((plain.step(inputs((d, d, d, d)), RA).coefficient_wheel[0],
                     smooth.step(inputs((d, d, d, d)), RA).coefficient_wheel[0]))
    # Reproduce the smoothed sequence with the documented filter from the unsmoothed one.
    n0, n1, d1 = bilinear_first_order(0.0, 2 * math.pi * corner_hz, 2 * math.pi * corner_hz, period)
    y, x_prev = rows[0][0], rows[0][0]
    for x, got in rows[1:]:
        y = n0 * x + n1 * x_prev - d1 * y
        x_prev = x
        assert got == pytest.approx(y, rel=1e-12)
    assert rows[-1][1] == pytest.approx(rows[-1][0], rel=1e-3)   # unit DC gain: it settles on the demand
    assert abs(first_order_response(0.0, 2 * math.pi * corner_hz, corner_hz, period, 9.0)) < 0.6


# --- the passive "real" damper ---------------------------------------------------------------
def test_passive_damper_is_degressive_rebound_stiffer_and_continuous():
    d = DegressivePassiveDamper.for_vehicle(29850.0, CONFIG.damper.motion_ratio)
    assert d.bump_high_Ns_per_m < d.bump_low_Ns_per_m and d.rebound_high_Ns_per_m < d.rebound_low_Ns_per_m
    for v in (0.05, 0.1, 0.3, 1.0):
        assert -d.force(-v) > d.force(v) > 0.0                      # rebound stiffer than bump
    for knee, sign in ((d.knee_bump_m_per_s, 1.0), (d.knee_rebound_m_per_s, -1.0)):
        assert d.force(sign * knee * (1 + 1e-9)) == pytest.approx(d.force(sign * knee), rel=1e-6)
    speeds = [0.01 * k for k in range(1, 150)]
    slopes = [(d.force(b) - d.force(a)) / (b - a) for a, b in zip(speeds, speeds[1:])]
    assert all(s2 <= s1 + 1e-6 for s1, s2 in zip(slopes, slopes[1:]))   # force concave in speed

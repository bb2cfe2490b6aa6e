"""Semi-active realisation: bounds, dissipativity, continuity through v_rel = 0, inverse map, slew."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import load_config
from firmware_py.control.semiactive import SemiActiveRealiser, slew_limit
from firmware_py.damper import DamperCharacteristic

CONFIG = load_config()
DAMPER = DamperCharacteristic.from_config(CONFIG.damper)
V_EPS = CONFIG.controller.v_eps_m_per_s
REALISER = SemiActiveRealiser(DAMPER, V_EPS)
C_MIN, C_MAX = DAMPER.c_min_wheel, DAMPER.c_max_wheel

forces = st.floats(-1e6, 1e6, allow_nan=False)
velocities = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=500, deadline=None)
@given(forces, velocities)
def test_coefficient_within_range(force, v_rel):
    c = REALISER.coefficient_for_force(force, v_rel)
    assert C_MIN <= c <= C_MAX


@settings(max_examples=500, deadline=None)
@given(forces, velocities)
def test_delivered_force_is_dissipative_and_never_exceeds_a_dissipative_demand(force, v_rel):
    c = REALISER.coefficient_for_force(force, v_rel)
    delivered = -c * v_rel
    assert delivered * v_rel <= 0.0  # power into the damper is never negative
    if force * v_rel < 0.0 and abs(v_rel) >= V_EPS and C_MIN * abs(v_rel) <= abs(force) <= C_MAX * abs(v_rel):
        assert delivered == pytest.approx(force, rel=1e-12)  # realisable demand: met exactly


@settings(max_examples=500, deadline=None)
@given(forces, st.floats(1e-9, 1.0), st.floats(0.0, 1.0))
def test_command_continuous_through_zero(force, delta, fraction):
    v_before, v_after = delta * fraction, -delta * (1.0 - fraction)
    jump = abs(REALISER.coefficient_for_force(force, v_before) - REALISER.coefficient_for_force(force, v_after))
    assert jump <= (C_MAX - C_MIN) * REALISER.blend_weight(delta) + 1e-9


def test_no_slam_to_c_max_before_the_reversal():
    # A firm demand just before the stroke reverses: the plain ratio -F/v would be c_max.
    for v in (1e-4, 1e-3, 0.3 * V_EPS):
        assert -(-2000.0) / v > C_MAX
        assert REALISER.coefficient_for_force(-2000.0, v) < C_MIN + 0.25 * (C_MAX - C_MIN)
    assert REALISER.coefficient_for_force(-2000.0, 0.0) == C_MIN


def test_blend_is_monotone_and_smooth():
    weights = [REALISER.blend_weight(k * V_EPS / 100.0) for k in range(0, 151)]
    assert weights[0] == 0.0 and weights[-1] == 1.0
    assert all(b >= a for a, b in zip(weights, weights[1:]))
    assert weights[1] - weights[0] < 1e-3  # zero slope at v = 0
    assert weights[100] - weights[99] < 1e-3  # zero slope at the band edge


@settings(max_examples=300, deadline=None)
@given(st.floats(0.0, 2.0), st.floats(0.5, 0.9))
def test_inverse_after_forward_is_identity_within_resolution(current, motion_ratio):
    c_wheel = REALISER.delivered_wheel_coefficient(current, motion_ratio)
    back = REALISER.current_for_coefficient(c_wheel, motion_ratio)
    assert abs(back - current) <= 0.001
    assert abs(DAMPER.current_for_wheel_coefficient(DAMPER.coefficient_wheel(current)) - current) <= 0.001


@settings(max_examples=300, deadline=None)
@given(st.floats(C_MIN, C_MAX), st.floats(0.5, 0.9))
def test_forward_after_inverse_is_identity_where_reachable(c_wheel, motion_ratio):
    current = REALISER.current_for_coefficient(c_wheel, motion_ratio)
    assert DAMPER.current_min_A <= current <= DAMPER.current_max_A
    c_damper = c_wheel / motion_ratio ** 2
    reachable = DAMPER.coefficient_damper(DAMPER.current_min_A) <= c_damper <= DAMPER.coefficient_damper(
        DAMPER.current_max_A)
    if reachable:
        assert REALISER.delivered_wheel_coefficient(current, motion_ratio) == pytest.approx(c_wheel, rel=1e-9)


def test_slew_limit():
    assert slew_limit(2.0, 0.0, 0.1) == 0.1
    assert slew_limit(-2.0, 0.0, 0.1) == -0.1
    assert slew_limit(0.05, 0.0, 0.1) == 0.05
    assert slew_limit(2.0, 0.0, 0.0) == 2.0


def test_rejects_non_positive_band():
    with pytest.raises(ValueError):
        SemiActiveRealiser(DAMPER, 0.0)

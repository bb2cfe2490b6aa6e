"""ControlLaw: RA == CG at equilibrium, skyhook signs, bounds, degraded and fail-safe corners,
determinism, no start-up kick, kinematic range flag."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import load_config
from firmware_py.control import ControlLaw
from firmware_py.control.allocation import fill_allocation_matrix
from firmware_py.kinematics.rcmap import RollCentreMap
from firmware_py.types import ControlMode, SupervisedInputs

CONFIG = load_config()
RC_MAP = RollCentreMap.load_default(CONFIG)
G = CONFIG.vehicle.gravity_m_per_s2
RA, CG = ControlMode.SKYHOOK_RA, ControlMode.SKYHOOK_CG


def make_law(overrides=None):
    config = load_config(overrides=overrides) if overrides else CONFIG
    return ControlLaw(config, RC_MAP)


def inputs(defl=(0.0, 0.0, 0.0, 0.0), accel=(0.0, 0.0, G), rates=(0.0, 0.0, 0.0), valid=(True,) * 4, t=0.0):
    return SupervisedInputs(t, list(defl), list(valid), list(accel), list(rates))


def random_sequence(seed, n, deflection_amplitude):
    rng = np.random.default_rng(seed)
    for k in range(n):
        defl = rng.uniform(-deflection_amplitude, deflection_amplitude, 4) if deflection_amplitude else np.zeros(4)
        accel = np.array([0.0, 0.0, G]) + rng.normal(0.0, 1.5, 3)
        rates = rng.normal(0.0, 0.2, 3)
        yield inputs(defl.tolist(), accel.tolist(), rates.tolist(), t=k * 0.01)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_ra_equals_cg_at_equilibrium(seed):
    ra, cg = make_law(), make_law()
    for sample in random_sequence(seed, 40, 0.0):
        out_ra = ra.step(sample, RA).copy()
        out_cg = cg.step(sample, CG)
        scale = sum(abs(f) for f in out_cg.force_demand_N) + 1e-9
        for f_ra, f_cg in zip(out_ra.force_demand_N, out_cg.force_demand_N):
            assert abs(f_ra - f_cg) <= 1e-9 * scale
        assert out_ra.currents_A == pytest.approx(out_cg.currents_A, abs=1e-9)


def _drive(law, mode, heave_accel, strut_rate, cycles=50):
    """At rest for 5 cycles, then the body accelerates upwards (heave_accel) while every strut
    deflects at strut_rate (m/s)."""
    out = None
    for k in range(cycles):
        moving = k >= 5
        d = 0.02 + (strut_rate * (k - 5) * 0.01 if moving else 0.0)
        out = law.step(inputs((d, d, d, d), (0.0, 0.0, G + (heave_accel if moving else 0.0))), mode)
    return out


@pytest.mark.parametrize("mode", [RA, CG])
def test_one_mass_skyhook_signs(mode):
    # Body moving up, struts extending (v_rel > 0): skyhook pushes the body down, dissipatively.
    out = _drive(make_law(), mode, heave_accel=2.0, strut_rate=-0.2)
    assert out.heave_velocity_m_per_s > 0.5  # ~2 m/s² x 0.45 s
    assert out.heave_demand_N < 0.0
    assert all(f < 0.0 for f in out.force_demand_N)
    assert all(v > 0.0 for v in out.v_rel_m_per_s)
    c_min = make_law().realiser.c_min
    for f, c, v in zip(out.force_demand_N, out.coefficient_wheel, out.v_rel_m_per_s):
        assert c > c_min
        assert -c * v < 0.0  # the damper's force on the body: downward, as demanded
    # Body moving up, struts compressing: the demand cannot be delivered, the damper goes soft.
    law = make_law()
    out = _drive(law, mode, heave_accel=2.0, strut_rate=+0.2)
    assert all(v < 0.0 for v in out.v_rel_m_per_s)
    assert out.coefficient_wheel == [c_min] * 4
    # c_min at the wheel through the instantaneous motion ratio: the bottom of the current range.
    for j in range(4):
        assert out.currents_A[j] == law.realiser.current_for_coefficient(c_min, law.lookup_result.motion_ratio[j])
        assert out.currents_A[j] < 0.05


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([RA, CG]))
def test_commands_within_damper_range(seed, mode):
    law = make_law()
    c_min, c_max = law.damper.c_min_wheel, law.damper.c_max_wheel
    for sample in random_sequence(seed, 60, 0.1):
        out = law.step(sample, mode)
        assert all(c_min <= c <= c_max for c in out.coefficient_wheel)
        assert all(law.damper.current_min_A <= i <= law.damper.current_max_A for i in out.currents_A)
        assert all(math.isfinite(f) for f in out.force_demand_N)


@pytest.mark.parametrize("mode", [RA, CG])
@pytest.mark.parametrize("lost", [0, 1, 2, 3])
def test_degraded_corner_fail_safe_and_least_squares(mode, lost):
    law = make_law()
    valid = [j != lost for j in range(4)]
    out = None
    for sample in random_sequence(7, 30, 0.05):
        sample.strut_valid = list(valid)
        out = law.step(sample, mode)
    assert out.lost_corner == lost
    assert out.currents_A[lost] == CONFIG.damper.fail_safe_current_A
    assert out.force_demand_N[lost] == 0.0
    arm_x, arm_y = (law.frame.arm_x, law.frame.arm_y) if mode == RA else (law.design_arm_x, law.design_arm_y)
    a = [[0.0] * 4 for _ in range(4)]
    fill_allocation_matrix(arm_x, arm_y, CONFIG.controller.roll_couple_split_front, a)
    rhs = (out.heave_demand_N, out.pitch_demand_Nm, out.roll_demand_Nm, 0.0)
    w2 = [w * w for w in law.allocator.row_weights]
    residual = [w2[k] * (sum(a[k][j] * out.force_demand_N[j] for j in range(4)) - rhs[k]) for k in range(4)]
    # Gradient scale: the demands as equivalent corner forces (moments over the design half track).
    scale = abs(rhs[0]) + (abs(rhs[1]) + abs(rhs[2])) / law.design_arm_y[0]
    for j in range(4):
        if j != lost:
            assert abs(sum(a[k][j] * residual[k] for k in range(4))) <= 1e-9 * scale


def test_fail_safe_for_safe_mode_and_several_lost_corners():
    law = make_law()
    fail_safe = CONFIG.damper.fail_safe_current_A
    out = law.step(inputs(), ControlMode.SAFE)
    assert out.currents_A == [fail_safe] * 4
    out = law.step(inputs(valid=(False, True, False, True)), RA)
    assert out.currents_A == [fail_safe] * 4 and out.force_demand_N == [0.0] * 4


def test_deterministic_and_reset_reproduces():
    law_a, law_b = make_law(), make_law()
    first = [law_a.step(s, RA).copy() for s in random_sequence(3, 50, 0.08)]
    second = [law_b.step(s, RA).copy() for s in random_sequence(3, 50, 0.08)]
    law_a.reset()
    again = [law_a.step(s, RA).copy() for s in random_sequence(3, 50, 0.08)]
    for x, y, z in zip(first, second, again):
        assert x.currents_A == y.currents_A == z.currents_A
        assert x.force_demand_N == y.force_demand_N == z.force_demand_N


def test_no_start_up_kick():
    law = make_law()
    out = law.step(inputs((0.05, -0.03, 0.02, 0.04), (0.5, -0.3, G + 1.0), (0.0, 0.0, 0.0)), RA)
    assert not law.ready
    assert out.v_rel_m_per_s == [0.0] * 4
    # the first acceleration (about 1 m/s²) is motion over half a period, not a steady state
    assert 0.0 < out.heave_velocity_m_per_s < 1.1 * law.period_s / 2


def test_observe_keeps_filters_warm():
    warm, cold = make_law(), make_law()
    samples = list(random_sequence(11, 40, 0.05))
    for s in samples[:-1]:
        warm.observe(s)
        cold.step(s, RA)
    assert warm.step(samples[-1], RA).force_demand_N == cold.step(samples[-1], RA).force_demand_N


def test_slew_limit_applies_per_cycle():
    law = make_law({"damper": {"current_slew_A_per_s": 10.0}})
    step_max = 10.0 * CONFIG.runtime.period_s
    previous = None
    for s in random_sequence(5, 60, 0.1):
        out = law.step(s, RA)
        if previous is not None:
            assert all(abs(a - b) <= step_max + 1e-12 for a, b in zip(out.currents_A, previous))
        previous = list(out.currents_A)


def test_kinematics_flag_outside_the_map():
    law = make_law()
    assert law.step(inputs((0.0, 0.0, 0.0, 0.0)), RA).kinematics_ok
    out = law.step(inputs((0.0, 0.5, 0.0, 0.0)), RA)
    assert not out.kinematics_ok
    assert all(math.isfinite(i) for i in out.currents_A)


def test_ra_arms_and_inertias_follow_the_map():
    law = make_law()
    for _ in range(3):
        law.step(inputs((0.08, -0.06, 0.03, -0.02)), RA)
    assert law.frame.arm_y[0] != pytest.approx(law.design_arm_y[0], abs=1e-4)
    assert law.frame.inertia_xx != pytest.approx(law.design_inertia_xx, rel=1e-6)

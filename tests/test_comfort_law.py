"""COMFORT_RA: laws of the comfort law (dissipative, bounded, mirror-symmetric, deterministic,
falls back as the skyhook modes do), of its guards and of the saturation-aware allocation, and
the mode's availability through the runtime."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import load_config
from firmware_py.control import ControlLaw
from firmware_py.control.allocation import ForceAllocator, SaturationAwareAllocator, fill_allocation_matrix
from firmware_py.control.comfort import (end_stop_firmness, force_bounds, lift_off_weight,
                                         mixed_sh_add_signal, roll_critical_with_bars, wheel_hop_weight)
from firmware_py.control import skyhook
from firmware_py.kinematics.rcmap import RollCentreMap
from firmware_py.types import ControlMode, SupervisedInputs

CONFIG = load_config()
RC_MAP = RollCentreMap.load_default(CONFIG)
G = CONFIG.vehicle.gravity_m_per_s2
COMFORT, RA = ControlMode.COMFORT_RA, ControlMode.SKYHOOK_RA


def make_law(comfort=None, **sections):
    overrides = dict(sections)
    if comfort:
        overrides["controller"] = {"comfort": comfort}
    config = load_config(overrides=overrides) if overrides else CONFIG
    return ControlLaw(config, RC_MAP)


def inputs(defl=(0.0, 0.0, 0.0, 0.0), accel=(0.0, 0.0, G), rates=(0.0, 0.0, 0.0), valid=(True,) * 4, t=0.0):
    return SupervisedInputs(t, list(defl), list(valid), list(accel), list(rates))


def random_sequence(seed, n, deflection_amplitude, valid=(True,) * 4):
    """A rough ride: random strut deflections (a random walk, so the strut speeds are of rough
    terrain's order) and random IMU signals."""
    rng = np.random.default_rng(seed)
    defl = np.zeros(4)
    for k in range(n):
        defl = np.clip(defl + rng.normal(0.0, 0.25 * deflection_amplitude, 4), -deflection_amplitude,
                       deflection_amplitude)
        accel = np.array([0.0, 0.0, G]) + rng.normal(0.0, 1.5, 3)
        rates = rng.normal(0.0, 0.2, 3)
        yield inputs(defl.tolist(), accel.tolist(), rates.tolist(), valid=valid, t=k * 0.01)


def mirrored(sample: SupervisedInputs) -> SupervisedInputs:
    """Left <-> right: corners fl<->fr, rl<->rr; y components and the roll and yaw rates flip."""
    d, v = sample.strut_defl_m, sample.strut_valid
    a, w = sample.accel_m_per_s2, sample.rate_rad_per_s
    return inputs((d[1], d[0], d[3], d[2]), (a[0], -a[1], a[2]), (-w[0], w[1], -w[2]),
                  (v[1], v[0], v[3], v[2]), sample.t_s)


MIRROR = (1, 0, 3, 2)
ADD_ON = {"add_crossover_hz_heave": 1.5, "add_crossover_hz_pitch": 2.0, "add_crossover_hz_roll": 2.0}
# The wheel-hop guard on whatever the ratio (an unscheduled ground-hook), and scheduled.
GROUNDHOOK_ALWAYS = {"groundhook_zeta": 0.5, "groundhook_fraction_onset": 0.0, "groundhook_fraction_full": 0.0}
GROUNDHOOK_SCHEDULED = {"groundhook_zeta": 0.5}
NO_WHEEL_HOP_GUARD = {"groundhook_zeta": 0.0}


# ---------------------------------------------------------------------------------- the law
@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, {"saturation_aware": True}, {"add_crossover_hz_heave": 0.0},
                                                   GROUNDHOOK_ALWAYS, {**GROUNDHOOK_ALWAYS, "saturation_aware": True}]))
def test_dissipative_and_within_bounds(seed, comfort):
    law = make_law(comfort)
    c_min, c_max = law.damper.c_min_wheel, law.damper.c_max_wheel
    for sample in random_sequence(seed, 80, 0.1):
        out = law.step(sample, COMFORT)
        assert out.mode == COMFORT
        for f, c, v, i in zip(out.force_demand_N, out.coefficient_wheel, out.v_rel_m_per_s, out.currents_A):
            assert c_min - 1e-9 <= c <= c_max + 1e-9
            assert law.damper.current_min_A <= i <= law.damper.current_max_A
            assert math.isfinite(f)
            assert f * v <= 1e-9                        # the force on the body opposes v_rel
            # ... and is what the commanded coefficient delivers: F = −c v (or c_min at rest)
            assert f == pytest.approx(-c * v, rel=1e-9, abs=1e-6)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([{}, GROUNDHOOK_ALWAYS]))
def test_left_right_mirror_symmetric(seed, guard):
    law, twin = make_law({**ADD_ON, **guard}), make_law({**ADD_ON, **guard})
    for sample in random_sequence(seed, 60, 0.08):
        out = law.step(sample, COMFORT).copy()
        mir = twin.step(mirrored(sample), COMFORT)
        scale = 1.0 + max(abs(f) for f in out.force_demand_N)
        for j in range(4):
            m = MIRROR[j]
            assert mir.force_demand_N[m] == pytest.approx(out.force_demand_N[j], abs=1e-8 * scale)
            assert mir.currents_A[m] == pytest.approx(out.currents_A[j], abs=1e-9)
        assert mir.heave_demand_N == pytest.approx(out.heave_demand_N, abs=1e-8 * scale)
        assert mir.roll_demand_Nm == pytest.approx(-out.roll_demand_Nm, abs=1e-8 * scale)


@pytest.mark.parametrize("guard", [{}, GROUNDHOOK_SCHEDULED])
def test_deterministic_and_reset_reproduces(guard):
    law_a, law_b = make_law({**ADD_ON, **guard}), make_law({**ADD_ON, **guard})
    first = [law_a.step(s, COMFORT).copy() for s in random_sequence(3, 60, 0.08)]
    second = [law_b.step(s, COMFORT).copy() for s in random_sequence(3, 60, 0.08)]
    law_a.reset()
    again = [law_a.step(s, COMFORT).copy() for s in random_sequence(3, 60, 0.08)]
    for x, y, z in zip(first, second, again):
        assert x.currents_A == y.currents_A == z.currents_A
        assert x.force_demand_N == y.force_demand_N == z.force_demand_N


def test_skyhook_modes_unchanged_by_the_comfort_law():
    """The same inputs give S-A RA the same commands whether or not COMFORT_RA ran in between
    on another instance, and whatever the comfort section says."""
    plain, tuned = make_law(), make_law({"zeta_heave": 3.0, "add_crossover_hz_heave": 4.0, "saturation_aware": False})
    for sample in random_sequence(5, 40, 0.08):
        assert plain.step(sample, RA).copy().currents_A == tuned.step(sample, RA).currents_A


def test_fail_safe_for_several_lost_corners_and_degraded_for_one():
    law = make_law()
    fail_safe = CONFIG.damper.fail_safe_current_A
    out = law.step(inputs(valid=(False, True, False, True)), COMFORT)
    assert out.currents_A == [fail_safe] * 4 and out.force_demand_N == [0.0] * 4
    for lost in range(4):
        law = make_law(ADD_ON)
        valid = tuple(j != lost for j in range(4))
        for sample in random_sequence(7, 30, 0.05, valid=valid):
            out = law.step(sample, COMFORT)
            assert out.lost_corner == lost
            assert out.currents_A[lost] == fail_safe and out.force_demand_N[lost] == 0.0
            for j in range(4):
                assert out.force_demand_N[j] * out.v_rel_m_per_s[j] <= 1e-9


def test_no_kick_when_the_mode_is_entered():
    """Entering COMFORT_RA restarts its derivative filters: the first comfort cycle sees no
    modal acceleration from the jump between 'no history' and the current velocity."""
    law = make_law(ADD_ON)
    for sample in random_sequence(9, 30, 0.05):
        law.step(sample, RA)
    law.step(inputs((0.01, 0.01, 0.01, 0.01)), COMFORT)
    assert law.comfort.acceleration == [0.0, 0.0, 0.0]


def test_skyhook_demand_at_equilibrium_and_add_switch():
    # Below the crossover (slow motion) the mode's signal is the velocity, above it α a.
    assert mixed_sh_add_signal(0.3, 0.1, 1.0 / (2 * math.pi * 1.5), 1.0) == 0.3
    alpha = 1.0 / (2 * math.pi * 1.5)
    assert mixed_sh_add_signal(0.01, 2.0, alpha, 1.0) == pytest.approx(alpha * 2.0)
    assert mixed_sh_add_signal(0.01, 2.0, alpha, 3.0) == pytest.approx(3.0 * alpha * 2.0)
    assert mixed_sh_add_signal(0.01, 2.0, 0.0, 1.0) == 0.01           # no crossover: skyhook
    assert mixed_sh_add_signal(-0.01, -2.0, alpha, 1.0) == -mixed_sh_add_signal(0.01, 2.0, alpha, 1.0)
    # a quiet mode: α a below the noise floor stays skyhook, above it switches
    assert mixed_sh_add_signal(0.001, 0.05, alpha, 1.0, 0.01) == 0.001
    assert mixed_sh_add_signal(0.001, 0.5, alpha, 1.0, 0.01) == pytest.approx(alpha * 0.5)


def test_roll_critical_damping_includes_the_bars():
    law = make_law()
    susp, veh = CONFIG.suspension, CONFIG.vehicle
    frame = law.design_frame
    springs = skyhook.critical_roll(law.corner_rates, frame.arm_y, frame.inertia_xx)
    with_bars = roll_critical_with_bars(law.comfort.roll_rates, frame.arm_y, frame.inertia_xx,
                                        veh.mass_body_kg * G * -frame.origin[2], law.corner_rates)
    # Roll stiffness: springs alone ~513 kN m/rad, with bars (in series with the tires) and the
    # gravity moment about the roll axis ~700: the damping is sqrt(700 / 513) ~ 1.17 x higher.
    k_springs = (springs / 2.0) ** 2 / frame.inertia_xx
    k_bars = (with_bars / 2.0) ** 2 / frame.inertia_xx
    assert 480e3 < k_springs < 540e3
    assert 650e3 < k_bars < 750e3
    assert susp.anti_roll_bar_rate_front_N_per_m > 0.0
    without = make_law({"anti_roll_bars_in_roll_damping": False})
    assert without.comfort.roll_rates == law.corner_rates


# ---------------------------------------------------------------------------------- guards
def test_end_stop_guard_firms_as_the_stroke_runs_out():
    free, zone, horizon = 0.12, 0.03, 0.05
    assert end_stop_firmness(0.0, 0.1, free, free, zone, horizon) == 0.0
    assert end_stop_firmness(0.119, 0.5, free, free, zone, horizon) == 1.0
    # monotonic in deflection towards the bump stop, and in speed towards it
    weights = [end_stop_firmness(d, 0.2, free, free, zone, horizon) for d in np.linspace(0.0, 0.12, 30)]
    assert all(b >= a for a, b in zip(weights, weights[1:]))
    assert end_stop_firmness(0.09, 0.4, free, free, zone, horizon) > end_stop_firmness(0.09, 0.1, free, free, zone, horizon)
    # moving away from the near stop: no guard; towards the rebound stop: mirror image
    assert end_stop_firmness(0.11, -0.3, free, free, zone, horizon) == 0.0
    assert end_stop_firmness(-0.11, -0.3, free, free, zone, horizon) == end_stop_firmness(0.11, 0.3, free, free, zone, horizon)
    assert end_stop_firmness(0.119, 0.5, free, free, 0.0, horizon) == 0.0   # zone 0: off


def test_end_stop_guard_in_the_law_raises_the_damping():
    """A strut racing into its bump stop gets a firm damper even where the comfort demand is soft."""
    guarded, free_run = make_law(NO_WHEEL_HOP_GUARD), make_law({**NO_WHEEL_HOP_GUARD, "end_stop_zone_m": 0.0})
    out_g = out_f = None
    for k in range(12):
        d = 0.05 + 0.006 * k      # 0.6 m/s of compression, ending 4 mm before the 120 mm stop
        out_g = guarded.step(inputs((d, 0.0, 0.0, 0.0)), COMFORT).copy()
        out_f = free_run.step(inputs((d, 0.0, 0.0, 0.0)), COMFORT)
    assert guarded.comfort.end_stop[0] == 1.0
    assert out_g.coefficient_wheel[0] == pytest.approx(guarded.damper.c_max_wheel)
    assert out_f.coefficient_wheel[0] < out_g.coefficient_wheel[0]


def test_lift_off_weight_schedule():
    static = 27e3
    assert lift_off_weight(0.0, static, 0.6, 0.9) == 0.0
    assert lift_off_weight(-0.5 * static, static, 0.6, 0.9) == 0.0
    assert 0.0 < lift_off_weight(-0.75 * static, static, 0.6, 0.9) < 1.0
    assert lift_off_weight(-0.95 * static, static, 0.6, 0.9) == 1.0
    assert lift_off_weight(-0.95 * static, static, 0.6, 0.6) == 0.0       # full <= onset: off


def test_lift_off_guard_in_the_law_is_ground_hook():
    """With the guard fully on at any unloading: firm where the damper opposes the wheel's
    velocity, soft where it would push the wheel along (end-stop guard off, outside v_eps)."""
    law = make_law({"lift_off_onset": 0.0, "lift_off_full": 1e-3, "end_stop_zone_m": 0.0})
    c_min, c_max, v_eps = law.realiser.c_min, law.realiser.c_max, law.realiser.v_eps
    seen = {"firm": 0, "soft": 0}
    for sample in random_sequence(13, 120, 0.1):
        out = law.step(sample, COMFORT)
        comfort = law.comfort
        for j in range(4):
            v = out.v_rel_m_per_s[j]
            if comfort.lift_off[j] < 1.0 or abs(v) < v_eps:
                continue
            if comfort.wheel_velocity[j] * v < 0.0:
                assert out.coefficient_wheel[j] == pytest.approx(c_max)
                seen["firm"] += 1
            else:
                assert out.coefficient_wheel[j] == pytest.approx(c_min)
                seen["soft"] += 1
    assert seen["firm"] > 0 and seen["soft"] > 0


def test_wheel_hop_weight_schedule():
    fast = 0.1 ** 2                            # strut r.m.s. 0.1 m/s: above the speed gate
    assert wheel_hop_weight(0.3 * fast, fast, 0.55, 0.7, 0.04) == 0.0
    assert 0.0 < wheel_hop_weight(0.6 * fast, fast, 0.55, 0.7, 0.04) < 1.0
    assert wheel_hop_weight(0.8 * fast, fast, 0.55, 0.7, 0.04) == 1.0
    weights = [wheel_hop_weight(f * fast, fast, 0.55, 0.7, 0.04) for f in np.linspace(0.0, 1.0, 41)]
    assert all(b >= a for a, b in zip(weights, weights[1:]))               # monotone in the share
    slow = 0.015 ** 2                          # sensor noise on a flat road: broadband but slow
    assert wheel_hop_weight(0.97 * slow, slow, 0.55, 0.7, 0.04) == 0.0
    gated = [wheel_hop_weight(0.9 * r * r, r * r, 0.55, 0.7, 0.04) for r in np.linspace(0.0, 0.05, 26)]
    assert all(b >= a for a, b in zip(gated, gated[1:])) and gated[-1] == 1.0  # monotone in the speed
    assert wheel_hop_weight(0.0, fast, 0.55, 0.55, 0.04) == 1.0            # full <= onset: always on
    assert wheel_hop_weight(0.0, 0.0, 0.55, 0.7, 0.0) == 0.0               # no motion at all: off


def wheel_hop_sequence(n, amplitude_m=0.002, frequency_hz=9.0):
    """The wheels hopping in phase at 9 Hz under a still body (the IMU reads gravity only)."""
    for k in range(n):
        d = amplitude_m * math.sin(2.0 * math.pi * frequency_hz * k * 0.01)
        yield inputs((d, d, d, d), t=k * 0.01)


def body_motion_sequence(n, amplitude_m=0.01, frequency_hz=1.2):
    """Body heave at 1.2 Hz on its springs: the struts move with the body (wheels still), the
    IMU sees the body's acceleration."""
    w = 2.0 * math.pi * frequency_hz
    for k in range(n):
        t = k * 0.01
        d = amplitude_m * math.sin(w * t)
        yield inputs((d, d, d, d), accel=(0.0, 0.0, G + amplitude_m * w * w * math.sin(w * t)), t=t)


def test_wheel_hop_guard_engages_at_wheel_hop_and_adds_ground_hook():
    """Wheels hopping under a still body: the guard engages on every corner (at 9 Hz about 0.76 of
    the strut velocity's mean square is above the 5 Hz high-pass: most of the way from onset to
    full), and the corner force moves by the weighted ground-hook term (within the bounds)."""
    guarded, plain = make_law(GROUNDHOOK_SCHEDULED), make_law(NO_WHEEL_HOP_GUARD)
    c_min, c_max, v_eps = guarded.realiser.c_min, guarded.realiser.c_max, guarded.realiser.v_eps
    gain = guarded.comfort.groundhook_gain
    differed = 0
    for k, sample in enumerate(wheel_hop_sequence(400)):
        out = guarded.step(sample, COMFORT)
        ref = plain.step(sample, COMFORT)
        if k < 300:
            continue
        comfort = guarded.comfort
        assert all(w > 0.5 for w in comfort.wheel_hop)
        assert comfort.wheel_hop[1] == comfort.wheel_hop[0]                   # the same on either side
        assert comfort.wheel_hop[3] == comfort.wheel_hop[2]
        for j in range(4):
            v = out.v_rel_m_per_s[j]
            if abs(v) < v_eps:
                continue
            assert c_min - 1e-9 <= out.coefficient_wheel[j] <= c_max + 1e-9
            wanted = ref.force_demand_N[j] + comfort.wheel_hop[j] * gain[j] * comfort.wheel_velocity[j]
            lo, hi = comfort.force_lo[j], comfort.force_hi[j]
            assert out.force_demand_N[j] == pytest.approx(min(max(wanted, lo), hi), rel=1e-9, abs=1e-6)
            differed += out.coefficient_wheel[j] != ref.coefficient_wheel[j]
    assert differed > 0


def test_wheel_hop_guard_stays_off_while_the_body_moves():
    """Body motion on its springs (the wheel-to-body ratio is small): the guard's weight stays 0
    and the commands are bit-identical to the law without the guard."""
    guarded, plain = make_law(GROUNDHOOK_SCHEDULED), make_law(NO_WHEEL_HOP_GUARD)
    for k, sample in enumerate(body_motion_sequence(400)):
        out = guarded.step(sample, COMFORT)
        ref = plain.step(sample, COMFORT)
        if k >= 50:
            assert guarded.comfort.wheel_hop == [0.0] * 4
            assert out.currents_A == ref.currents_A
            assert out.force_demand_N == ref.force_demand_N


def test_force_bounds_are_the_damper_range_and_blend_to_zero():
    c_lo, c_hi, inv_eps = 6000.0, 18000.0, 100.0
    assert force_bounds(0.5, c_lo, c_hi, inv_eps) == (-c_hi * 0.5, -c_lo * 0.5)
    assert force_bounds(-0.5, c_lo, c_hi, inv_eps) == (c_lo * 0.5, c_hi * 0.5)
    lo, hi = force_bounds(0.0, c_lo, c_hi, inv_eps)
    assert lo == hi == 0.0
    lo, hi = force_bounds(0.005, c_lo, c_hi, inv_eps)   # within v_eps: the upper coefficient blends down
    assert -c_hi * 0.005 < lo < -c_lo * 0.005 + 1e-12 and hi == pytest.approx(-c_lo * 0.005)


# ------------------------------------------------------------------ saturation-aware allocation
def _allocators():
    law = make_law()
    allocator = ForceAllocator(law.design_arm_x, law.design_arm_y, 0.5, 1e8, 0.0)
    return law, allocator, SaturationAwareAllocator(allocator, law.design_arm_x, law.design_arm_y)


def _rows(arm_x, arm_y, forces):
    a = [[0.0] * 4 for _ in range(4)]
    fill_allocation_matrix(arm_x, arm_y, 0.5, a)
    return [sum(a[k][j] * forces[j] for j in range(4)) for k in range(4)]


def test_within_bounds_it_is_the_plain_allocation():
    law, allocator, sat = _allocators()
    ax, ay = law.design_arm_x, law.design_arm_y
    plain, bounded = [0.0] * 4, [0.0] * 4
    allocator.allocate(ax, ay, -4000.0, 1500.0, -2000.0, plain)
    sat.allocate(ax, ay, -4000.0, 1500.0, -2000.0, [-1e6] * 4, [1e6] * 4, bounded)
    assert bounded == plain and sat.saturated == 0


@settings(max_examples=60, deadline=None)
@given(st.floats(-3e4, 3e4), st.floats(-2e4, 2e4), st.floats(-2e4, 2e4), st.integers(0, 3),
       st.floats(0.05, 0.95))
def test_a_clipped_corner_is_reallocated_with_warp_zero_and_the_moments_kept(heave, pitch, roll, corner, frac):
    law, allocator, sat = _allocators()
    ax, ay = law.design_arm_x, law.design_arm_y
    plain = [0.0] * 4
    allocator.allocate(ax, ay, heave, pitch, roll, plain)
    if abs(plain[corner]) < 100.0:
        return
    # That corner can deliver only a fraction of its force; the others are unbounded.
    lo, hi = [-1e7] * 4, [1e7] * 4
    if plain[corner] > 0.0:
        hi[corner] = frac * plain[corner]
    else:
        lo[corner] = frac * plain[corner]
    forces = [0.0] * 4
    sat.allocate(ax, ay, heave, pitch, roll, lo, hi, forces)
    assert lo[corner] <= forces[corner] <= hi[corner]
    assert forces[corner] == pytest.approx(frac * plain[corner])
    heave_got, pitch_got, roll_got, warp = _rows(ax, ay, forces)
    scale = abs(heave) + abs(pitch) + abs(roll) + 1.0
    assert abs(warp) <= 1e-9 * scale          # warp zero first, exactly
    # The rigid-body rows in the weighted least-squares sense over the warp-zero forces with
    # that corner clipped: the same optimum as an independent solve (numpy, null space of warp).
    a = np.zeros((4, 4))
    fill_allocation_matrix(ax, ay, 0.5, a_list := [[0.0] * 4 for _ in range(4)])
    a[:] = a_list
    free = [j for j in range(4) if j != corner]
    w = np.array(allocator.row_weights[:3])
    d = np.array([heave, pitch, roll]) - a[:3, corner] * forces[corner]
    split = a[3, free]
    f0 = -split * (a[3, corner] * forces[corner]) / (split @ split)   # warp row met, min norm
    null = np.linalg.svd(split[None, :])[2][1:].T                    # 3 x 2
    t = np.linalg.lstsq(w[:, None] * (a[:3][:, free] @ null), w * (d - a[:3][:, free] @ f0), rcond=None)[0]
    expected = f0 + null @ t
    assert np.allclose([forces[j] for j in free], expected, rtol=1e-9, atol=1e-6 * scale)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4), st.floats(-3e4, 3e4), st.floats(-2e4, 2e4),
       st.floats(-2e4, 2e4))
def test_saturation_aware_forces_always_within_bounds(v_rel, heave, pitch, roll):
    law, allocator, sat = _allocators()
    c_min, c_max = law.realiser.c_min, law.realiser.c_max
    bounds = [force_bounds(v, c_min, c_max, 100.0) for v in v_rel]
    lo, hi = [b[0] for b in bounds], [b[1] for b in bounds]
    forces = [0.0] * 4
    sat.allocate(law.design_arm_x, law.design_arm_y, heave, pitch, roll, lo, hi, forces)
    for j in range(4):
        assert lo[j] - 1e-9 <= forces[j] <= hi[j] + 1e-9


# ----------------------------------------------------------------------- mode availability
def test_the_installed_law_provides_comfort_ra():
    assert COMFORT in ControlLaw.supported_modes
    assert {ControlMode.SKYHOOK_CG, ControlMode.SKYHOOK_RA} <= set(ControlLaw.supported_modes)


def test_mode_request_3_runs_comfort_ra_with_the_law_installed():
    from firmware_py.runtime import ControllerCore
    core = ControllerCore(CONFIG, mode=COMFORT)
    assert COMFORT in core.available_modes
    assert core.active_mode == COMFORT

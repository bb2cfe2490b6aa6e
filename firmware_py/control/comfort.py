"""COMFORT_RA: the comfort law beyond skyhook, in the roll-axis frame with warp-zero allocation.

Per cycle (``ComfortLaw.step``; the estimators have already run for this sample):

1. Frame and velocities as S-A RA: the RA frame from the current roll centres and tire
   contacts, body velocities at the RA origin (heave ż, pitch θ̇, roll φ̇).
2. Modal accelerations: the band-limited derivative ``w s / (s + w)`` of those velocities
   (``acceleration_filter_hz``), restarted (no kick) when the mode is entered.
3. Modal demands, mixed skyhook / acceleration-driven damping per mode (THEORY §11, Savaresi &
   Spelta 2007): with the crossover f_x of the mode and α = 1 / (2π f_x),

       s = v           while v² ≥ α² a²   (below the crossover: skyhook)
       s = g_add α a   otherwise          (above it: acceleration-driven damping)

   and the demand −ζ C_cr s. At the crossover |α a| = |v| at the body mode's frequency, so the
   two branches ask for the same magnitude (g_add = 1); ``f_x = 0`` is pure skyhook in that mode.
   The clip of the semi-active realisation turns −K a into ADD's two-state rule (firm when the
   damper force opposes the body acceleration, i.e. a v > 0).
4. Critical damping: heave and pitch as S-A RA; roll includes the anti-roll bars and the
   gravity moment about the roll axis (``roll_critical_with_bars``), so a configured ζ_roll
   means that ratio on the vehicle's real roll stiffness.
5. Guards, as per-corner coefficient bounds [c_lo, c_hi] within [c_min, c_max]:
   * end stop: firm (c_lo up) as the predicted remaining stroke (remaining stroke in the
     direction of motion minus speed x horizon) falls into the last ``end_stop_zone_m`` of it;
   * lift-off: with the estimated dynamic tire load ΔF = m_c z̈2 + m_w z̈1 (body-corner mass on
     its corner acceleration, wheel mass on the wheel acceleration, both from the estimates), as
     the unloading −ΔF / F_static goes from ``lift_off_onset`` to ``lift_off_full`` the corner
     goes to ground-hook two-state damping (firm where the damper opposes the wheel velocity,
     ż1 v < 0, soft where it would push the wheel along).
   * wheel hop (``groundhook_zeta`` > 0): while the strut moves mostly in the wheel-hop band
     (``wheel_hop_weight``: the share of v_rel's mean square above ``groundhook_highpass_hz``,
     gated on v_rel's r.m.s. so that broadband sensor noise on a flat road does not count), the
     corner's force gets the ground-hook term + w ζ_g C_w ż1 (C_w = 2 √((k + k_t) m_w), ż1 the
     estimated wheel velocity): the skyhook modes' optional ground-hook, here only where the
     body has little to gain from the corner; the force bounds still apply, so it stays passive.
6. Allocation: the four conditions (heave, pitch, roll, warp zero), then each corner's force
   bounded by what its damper can deliver at the current v_rel and bounds (``force_bounds``).
   With ``saturation_aware`` a clipped corner's residual is re-allocated over the others with
   warp zero first (``allocation.SaturationAwareAllocator``); it measured worse in heave and
   roll on iso-rough 10 km/h (default_config.toml has the figures), so the shipped
   configuration keeps the per-corner clip. One corner lost: the
   3-corner weighted least squares of the skyhook modes, then the bounds.
7. Realisation: c = −F / v_rel within [c_lo, c_hi] (the force already lies within the bounds,
   so this is exact), the blend to c_lo within ``v_eps`` of v_rel = 0 is already part of the
   bounds; motion ratio and inverse damper map as the skyhook modes; the caller applies the slew
   limit.

The skyhook modes' options ``controller.groundhook_zeta`` and ``coefficient_filter_hz`` do not
apply here (the lift-off and wheel-hop guards are this mode's road-holding terms). Pure functions over the law's
typed state: no I/O, no clocks, deterministic.
"""
from __future__ import annotations

import math

from firmware_py.control import skyhook
from firmware_py.control.allocation import SaturationAwareAllocator
from firmware_py.control.estimator import NO_CORNER_LOST
from firmware_py.control.filters import FirstOrderFilter
from firmware_py.kinematics.linkage import KinematicsError
from firmware_py.kinematics.rollaxis import roll_axis_frame, velocities_at_ra


def smoothstep(u: float) -> float:
    """3u² − 2u³ on [0, 1], 0 below, 1 above (C¹)."""
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


def mixed_sh_add_signal(velocity: float, acceleration: float, alpha_s: float, add_gain: float,
                        floor: float = 0.0) -> float:
    """The signal the mode's demand opposes: the velocity (skyhook) while v² ≥ α² a² or
    |α a| < ``floor`` (sensor noise, differentiated, must not switch a quiet mode), else
    ``add_gain`` α a (acceleration-driven). ``alpha_s = 0``: always skyhook."""
    scaled = alpha_s * acceleration
    if velocity * velocity >= scaled * scaled or -floor < scaled < floor:
        return velocity
    return add_gain * scaled


def roll_critical_with_bars(roll_rates, arm_y, inertia_xx: float, gravity_moment_Nm_per_rad: float,
                            spring_only_rates) -> float:
    """2 √(K_roll I_xx) with K_roll = Σ k_r,i y_i² − m g h: the corner rates in roll (spring plus
    twice the bar's wheel rate, in series with the tire) and the body weight acting h above the
    roll axis. Never below the springs-only value's 1/4 (a degenerate h cannot zero the demand)."""
    k = roll_rates
    stiffness = (k[0] * arm_y[0] * arm_y[0] + k[1] * arm_y[1] * arm_y[1]
                 + k[2] * arm_y[2] * arm_y[2] + k[3] * arm_y[3] * arm_y[3]) - gravity_moment_Nm_per_rad
    s = spring_only_rates
    floor = 0.25 * (s[0] * arm_y[0] * arm_y[0] + s[1] * arm_y[1] * arm_y[1]
                    + s[2] * arm_y[2] * arm_y[2] + s[3] * arm_y[3] * arm_y[3])
    return 2.0 * math.sqrt(max(stiffness, floor) * inertia_xx)


def end_stop_firmness(deflection_m: float, deflection_rate_m_per_s: float, free_bump_m: float,
                      free_rebound_m: float, zone_m: float, horizon_s: float) -> float:
    """0 ... 1: how firm the end-stop guard wants the corner. Deflection is compression +; the
    remaining stroke in the direction of motion, less the distance covered within ``horizon_s``,
    entering the last ``zone_m`` before the stop raises it smoothly to 1."""
    if zone_m <= 0.0:
        return 0.0
    if deflection_rate_m_per_s >= 0.0:
        remaining = free_bump_m - deflection_m - deflection_rate_m_per_s * horizon_s
    else:
        remaining = free_rebound_m + deflection_m + deflection_rate_m_per_s * horizon_s
    return smoothstep(1.0 - remaining / zone_m)


def lift_off_weight(dynamic_load_N: float, static_load_N: float, onset: float, full: float) -> float:
    """0 ... 1 as the unloading −ΔF / F_static goes from ``onset`` to ``full`` (0 when off)."""
    if full <= onset:
        return 0.0
    return smoothstep((-dynamic_load_N / static_load_N - onset) / (full - onset))


def wheel_hop_weight(band_mean_square: float, mean_square: float, onset: float, full: float,
                     min_speed_m_per_s: float) -> float:
    """0 ... 1: the share ``band_mean_square / mean_square`` of the strut velocity in the
    wheel-hop band going from ``onset`` to ``full``, times a gate rising from 0 at half of
    ``min_speed_m_per_s`` (r.m.s.) to 1 at it; ``full <= onset``: always 1 (unscheduled)."""
    if full <= onset:
        return 1.0
    if mean_square <= 0.0:
        return 0.0
    gate = 1.0 if min_speed_m_per_s <= 0.0 else smoothstep(2.0 * math.sqrt(mean_square) / min_speed_m_per_s - 1.0)
    if gate == 0.0:
        return 0.0
    share = band_mean_square / mean_square
    return gate * smoothstep((share - onset) / (full - onset))


def force_bounds(v_rel: float, c_lo: float, c_hi: float, inv_v_eps: float) -> tuple[float, float]:
    """Forces on the body a damper between c_lo and c_hi can deliver at ``v_rel`` (extension +):
    F = −c v. Within ``1 / inv_v_eps`` of v_rel = 0 the upper coefficient is blended down to
    c_lo (smoothstep), as the skyhook realisation does, so the command is continuous through a
    zero crossing."""
    u = abs(v_rel) * inv_v_eps
    if u < 1.0:
        c_hi = c_lo + (c_hi - c_lo) * (u * u * (3.0 - 2.0 * u))
    if v_rel >= 0.0:
        return -c_hi * v_rel, -c_lo * v_rel
    return -c_lo * v_rel, -c_hi * v_rel


class ComfortLaw:
    """COMFORT_RA's own state and parameters; ``step`` reads the host law's estimates."""

    def __init__(self, config, law):
        cc = config.controller.comfort
        veh, susp = config.vehicle, config.suspension
        self.params = cc
        period = law.period_s
        self.zeta = (cc.zeta_heave, cc.zeta_pitch, cc.zeta_roll)
        self.alpha = tuple(0.0 if f <= 0.0 else 1.0 / (2.0 * math.pi * f)
                           for f in (cc.add_crossover_hz_heave, cc.add_crossover_hz_pitch, cc.add_crossover_hz_roll))
        self.add_gain = cc.add_gain
        self.floor = (cc.add_floor_heave_m_per_s, cc.add_floor_pitch_rad_per_s, cc.add_floor_roll_rad_per_s)
        self.saturation_aware = cc.saturation_aware
        kt = susp.tire_stiffness_N_per_m
        if cc.anti_roll_bars_in_roll_damping:
            rf = skyhook.series_rate(susp.spring_rate_wheel_front_N_per_m + 2.0 * susp.anti_roll_bar_rate_front_N_per_m, kt)
            rr = skyhook.series_rate(susp.spring_rate_wheel_rear_N_per_m + 2.0 * susp.anti_roll_bar_rate_rear_N_per_m, kt)
            self.roll_rates = (rf, rf, rr, rr)
            self.gravity_weight_N = veh.mass_body_kg * veh.gravity_m_per_s2
        else:
            self.roll_rates = law.corner_rates
            self.gravity_weight_N = 0.0
        self.accel_filters = tuple(FirstOrderFilter.derivative(cc.acceleration_filter_hz, period) for _ in range(3))
        self.corner_lag = tuple(FirstOrderFilter.low_pass(config.controller.strut_velocity_filter_hz, period)
                                for _ in range(4))
        self.wheel_accel_filters = tuple(FirstOrderFilter.derivative(cc.acceleration_filter_hz, period)
                                         for _ in range(4))
        a, b = veh.cg_to_front_axle_m, veh.cg_to_rear_axle_m
        corner_front = 0.5 * veh.mass_body_kg * b / (a + b)
        corner_rear = 0.5 * veh.mass_body_kg * a / (a + b)
        self.corner_mass = (corner_front, corner_front, corner_rear, corner_rear)
        self.wheel_mass = (veh.mass_wheel_front_kg, veh.mass_wheel_front_kg, veh.mass_wheel_rear_kg,
                           veh.mass_wheel_rear_kg)
        g = veh.gravity_m_per_s2
        kw = susp.tire_stiffness_N_per_m
        self.groundhook_gain = tuple(cc.groundhook_zeta * skyhook.critical_wheel(k, kw, m) for k, m in (
            (susp.spring_rate_wheel_front_N_per_m, veh.mass_wheel_front_kg),
            (susp.spring_rate_wheel_front_N_per_m, veh.mass_wheel_front_kg),
            (susp.spring_rate_wheel_rear_N_per_m, veh.mass_wheel_rear_kg),
            (susp.spring_rate_wheel_rear_N_per_m, veh.mass_wheel_rear_kg)))
        self.groundhook = cc.groundhook_zeta > 0.0
        # Mean squares by a one-pole average (never negative, unlike a bilinear low-pass primed on
        # a ramp): m += k (x² − m), k = 1 − exp(−2π f T).
        self.envelope_gain = 1.0 - math.exp(-2.0 * math.pi * cc.groundhook_envelope_hz * period)
        self.hop_band = tuple(FirstOrderFilter.high_pass(cc.groundhook_highpass_hz, period) for _ in range(4))
        self.band_mean_square = [0.0] * 4
        self.strut_mean_square = [0.0] * 4
        self.static_load_N = tuple((self.corner_mass[j] + self.wheel_mass[j]) * g for j in range(4))
        geometry = config.geometry
        if geometry is not None:
            self.free_bump = (geometry.front.free_stroke_bump_m,) * 2 + (geometry.rear.free_stroke_bump_m,) * 2
            self.free_rebound = (geometry.front.free_stroke_rebound_m,) * 2 + (geometry.rear.free_stroke_rebound_m,) * 2
        else:
            self.free_bump = self.free_rebound = (cc.end_stop_zone_m * 4.0,) * 4
        self.saturation = SaturationAwareAllocator(law.allocator, law.design_arm_x, law.design_arm_y)
        self.c_lo = [0.0] * 4
        self.c_hi = [0.0] * 4
        self.force_lo = [0.0] * 4
        self.force_hi = [0.0] * 4
        self.acceleration = [0.0, 0.0, 0.0]        # heave, pitch, roll at the RA origin
        self.dynamic_tire_load_N = [0.0] * 4
        self.wheel_velocity = [0.0] * 4            # estimated ż1 per corner (m/s, up +)
        self.end_stop = [0.0] * 4                  # guard weights of the last cycle (diagnostics)
        self.lift_off = [0.0] * 4
        self.wheel_hop = [0.0] * 4
        self.primed = False

    def reset(self) -> None:
        """The next comfort cycle restarts the derivative and lag filters (no kick)."""
        self.primed = False

    # --------------------------------------------------------------------------------------
    def step(self, law, out) -> None:
        """Fill ``out`` (forces, coefficients, currents, demands) for this cycle."""
        lk, body, p = law.lookup_result, law.body, self.params
        try:
            frame = roll_axis_frame(lk.rc_front, lk.rc_rear, lk.tc, law.mass, law.inertia_cg_diag, out=law.frame)
        except KinematicsError:
            frame = law.design_frame
            out.kinematics_ok = False
        zdot, roll_rate, pitch_rate = velocities_at_ra(frame, body.heave_velocity, body.roll_rate,
                                                       body.pitch_rate, body.yaw_rate)
        arm_x, arm_y = frame.arm_x, frame.arm_y
        filters, acc = self.accel_filters, self.acceleration
        primed = self.primed
        for k, v in enumerate((zdot, pitch_rate, roll_rate)):
            acc[k] = filters[k].update(v) if primed else filters[k].restart(v)

        c_heave = law.c_crit_heave
        c_pitch = skyhook.critical_pitch(law.corner_rates, arm_x, frame.inertia_yy)
        h = -frame.origin[2]
        c_roll = roll_critical_with_bars(self.roll_rates, arm_y, frame.inertia_xx,
                                         self.gravity_weight_N * h, law.corner_rates)
        alpha, gain, zeta = self.alpha, self.add_gain, self.zeta
        heave_N = -zeta[0] * c_heave * mixed_sh_add_signal(zdot, acc[0], alpha[0], gain, self.floor[0])
        pitch_Nm = -zeta[1] * c_pitch * mixed_sh_add_signal(pitch_rate, acc[1], alpha[1], gain, self.floor[1])
        roll_Nm = -zeta[2] * c_roll * mixed_sh_add_signal(roll_rate, acc[2], alpha[2], gain, self.floor[2])
        out.heave_velocity_m_per_s, out.pitch_rate_rad_per_s, out.roll_rate_rad_per_s = zdot, pitch_rate, roll_rate
        out.heave_demand_N, out.pitch_demand_Nm, out.roll_demand_Nm = heave_N, pitch_Nm, roll_Nm

        # Guards -> coefficient bounds -> force bounds.
        realiser = law.realiser
        c_min, c_max = realiser.c_min, realiser.c_max
        span = c_max - c_min
        v_rel = out.v_rel_m_per_s
        struts = law.struts
        defl, rate = struts.deflection_held, struts.deflection_rate
        c_lo, c_hi, f_lo, f_hi = self.c_lo, self.c_hi, self.force_lo, self.force_hi
        lags, wheel_acc, dyn = self.corner_lag, self.wheel_accel_filters, self.dynamic_tire_load_N
        inv_v_eps = 1.0 / realiser.v_eps
        for j in range(4):
            body_corner_v = zdot - arm_x[j] * pitch_rate + arm_y[j] * roll_rate
            body_corner_a = acc[0] - arm_x[j] * acc[1] + arm_y[j] * acc[2]
            lagged = lags[j].update(body_corner_v) if primed else lags[j].restart(body_corner_v)
            wheel_v = lagged - v_rel[j]
            self.wheel_velocity[j] = wheel_v
            wheel_a = wheel_acc[j].update(wheel_v) if primed else wheel_acc[j].restart(wheel_v)
            dyn[j] = self.corner_mass[j] * body_corner_a + self.wheel_mass[j] * wheel_a
            stop = end_stop_firmness(defl[j], rate[j], self.free_bump[j], self.free_rebound[j],
                                     p.end_stop_zone_m, p.end_stop_horizon_s)
            lift = lift_off_weight(dyn[j], self.static_load_N[j], p.lift_off_onset, p.lift_off_full)
            self.end_stop[j], self.lift_off[j] = stop, lift
            if self.groundhook:
                v = v_rel[j]
                k = self.envelope_gain
                band_ms, strut_ms = self.band_mean_square, self.strut_mean_square
                if primed:
                    hp = self.hop_band[j].update(v)
                    band_ms[j] += k * (hp * hp - band_ms[j])
                    strut_ms[j] += k * (v * v - strut_ms[j])
                else:                                # no history: count nothing as wheel hop
                    self.hop_band[j].restart(v)
                    band_ms[j], strut_ms[j] = 0.0, v * v
                self.wheel_hop[j] = wheel_hop_weight(band_ms[j], strut_ms[j], p.groundhook_fraction_onset,
                                                     p.groundhook_fraction_full, p.groundhook_min_speed_m_per_s)
            lo, hi = c_min, realiser.coefficient_cap(v_rel[j])
            if lift > 0.0:
                if wheel_v * v_rel[j] < 0.0:
                    lo = c_min + lift * span    # damper force opposes the wheel's motion: firm
                else:
                    hi = hi - lift * (hi - c_min)  # it would push the wheel along: soft
            if stop > 0.0:
                lo = max(lo, c_min + stop * span)
            if hi < lo:
                hi = lo
            c_lo[j], c_hi[j] = lo, hi
            f_lo[j], f_hi[j] = force_bounds(v_rel[j], lo, hi, inv_v_eps)
        self.primed = True

        forces = out.force_demand_N
        lost = out.lost_corner
        allocator = law.allocator
        if lost != NO_CORNER_LOST:
            out.allocation_fallback = allocator.allocate_degraded(arm_x, arm_y, lost, heave_N, pitch_Nm, roll_Nm,
                                                                  forces)
            for j in range(4):
                f = forces[j]
                forces[j] = f_lo[j] if f < f_lo[j] else f_hi[j] if f > f_hi[j] else f
        elif self.saturation_aware:
            out.allocation_fallback = self.saturation.allocate(arm_x, arm_y, heave_N, pitch_Nm, roll_Nm,
                                                               f_lo, f_hi, forces)
        else:
            out.allocation_fallback = allocator.allocate(arm_x, arm_y, heave_N, pitch_Nm, roll_Nm, forces)
            for j in range(4):
                f = forces[j]
                forces[j] = f_lo[j] if f < f_lo[j] else f_hi[j] if f > f_hi[j] else f
        out.allocation_condition = allocator.condition
        if self.groundhook:
            gain, hop, wheel = self.groundhook_gain, self.wheel_hop, self.wheel_velocity
            for j in range(4):
                if hop[j] > 0.0:
                    f = forces[j] + hop[j] * gain[j] * wheel[j]
                    forces[j] = f_lo[j] if f < f_lo[j] else f_hi[j] if f > f_hi[j] else f

        ratio = lk.motion_ratio
        coefficient, currents = out.coefficient_wheel, out.currents_A
        for j in range(4):
            if j == lost:
                coefficient[j] = law.fail_safe_coefficient_wheel
                currents[j] = law.fail_safe_current_A
                forces[j] = 0.0
                continue
            v = v_rel[j]
            lo, hi = c_lo[j], c_hi[j]
            u = abs(v) * inv_v_eps
            if u < 1.0:
                hi = lo + (hi - lo) * (u * u * (3.0 - 2.0 * u))
            c = -forces[j] / v if v != 0.0 else lo
            c = lo if c < lo else hi if c > hi else c
            coefficient[j] = c
            currents[j] = realiser.current_for_coefficient(c, ratio[j])

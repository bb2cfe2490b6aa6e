"""The control law: estimation, S-A CG / S-A RA skyhook, warp-zero allocation, damper currents.

``ControlLaw.step(inputs, mode)`` is a pure function of the supervised inputs and the law's own
filter state: no I/O, no clocks, deterministic; the live runtime, the replay and the tests call it
identically, once per control period (``runtime.period_s``; its filters assume every sample).

Per cycle:
1. Kinematic map at the four strut deflections (an invalid corner holds its last valid value):
   wheel travel, motion ratio, tire contacts, roll centres; ``kinematics_ok`` is False when a
   deflection lies outside the map grid (values are then clamped to its edge).
2. Estimation (``estimator``): body rates, heave velocity at the CG, v_rel per corner.
3. Demands (``skyhook``):
   * S-A CG: velocities at the CG, fixed arms (±a / −b, ±t: the tire contacts at design,
     symmetrised per axle), inertias about the roll axes at design (as [T] did, for a fair
     comparison); critical damping computed once.
   * S-A RA: RA frame from the current roll centres and tire contacts every cycle
     (``rollaxis.roll_axis_frame``), velocities at the RA origin (``velocities_at_ra``), arms,
     inertias and critical damping from that frame. When the roll centres give no axis the cycle
     runs on the design frame and ``kinematics_ok`` is False.
4. Allocation (``allocation``): four conditions, guarded 4x4 inverse; one corner lost: weighted
   least squares over the three remaining corners.
5. Ground-hook blend (optional, ``controller.groundhook_zeta`` > 0; THEORY §10): each corner's
   force on the body gets + ζ_g C_w ż1, the reaction of a damper C_w ζ_g between the wheel and
   the ground (C_w = 2 √((k + k_t) m_w), the wheel-hop critical damping). The wheel velocity is
   ż1 = ż2 − v_rel with the body corner velocity ż2 = ż − x_i θ̇ + y_i φ̇ (CG values, design
   arms), passed through the strut-velocity filter's lag w_s / (s + w_s) so that both terms of
   the difference carry the same delay (v_rel comes from the band-limited derivative w_s s /
   (s + w_s) of the deflection).
6. Realisation (``semiactive``): c = −F / v_rel clipped to [c_min, c_max] (capped above a
   degressive knee if configured) with the smooth blend to c_min near v_rel = 0; optional
   first-order low-pass on c (``controller.coefficient_filter_hz``); wheel -> damper side with
   the instantaneous motion ratio, inverse damper map, slew limit
   (``damper.current_slew_A_per_s`` > 0).

The returned ``ControlOutput`` is owned by the law and overwritten in place by the next call
(no per-cycle allocation); use ``ControlOutput.copy()`` to keep one.
"""
from __future__ import annotations

from firmware_py.config import Config
from firmware_py.control import skyhook
from firmware_py.control.comfort import ComfortLaw
from firmware_py.control.allocation import ForceAllocator
from firmware_py.control.filters import FirstOrderFilter
from firmware_py.control.estimator import (NO_CORNER_LOST, SEVERAL_CORNERS_LOST, BodyStateEstimator, LearntState,
                                           StrutVelocityEstimator, lost_corner_index)
from firmware_py.control.semiactive import SemiActiveRealiser, slew_limit
from firmware_py.damper import DamperCharacteristic
from firmware_py.kinematics.linkage import KinematicsError
from firmware_py.kinematics.rcmap import MapLookup, RollCentreMap
from firmware_py.kinematics.rollaxis import RollAxisFrame, roll_axis_frame, velocities_at_ra
from firmware_py.types import ControlMode, SupervisedInputs

# Enum members as module constants: attribute access on an Enum class costs ~0.2 µs each.
_SKYHOOK_RA = ControlMode.SKYHOOK_RA
_SKYHOOK_CG = ControlMode.SKYHOOK_CG
_COMFORT_RA = ControlMode.COMFORT_RA


class ControlOutput:
    """One cycle's commands and diagnostics (corner order fl, fr, rl, rr)."""
    __slots__ = ("currents_A", "force_demand_N", "coefficient_wheel", "v_rel_m_per_s", "kinematics_ok",
                 "heave_demand_N", "pitch_demand_Nm", "roll_demand_Nm", "heave_velocity_m_per_s",
                 "pitch_rate_rad_per_s", "roll_rate_rad_per_s", "mode", "lost_corner",
                 "allocation_fallback", "allocation_condition")

    def __init__(self) -> None:
        self.currents_A = [0.0, 0.0, 0.0, 0.0]        # commanded damper currents (A)
        self.force_demand_N = [0.0, 0.0, 0.0, 0.0]    # allocated corner forces on the body, up + (N)
        self.coefficient_wheel = [0.0, 0.0, 0.0, 0.0]  # commanded wheel-side coefficients (N s/m)
        self.v_rel_m_per_s = [0.0, 0.0, 0.0, 0.0]     # estimated ż2 − ż1 at the wheel, extension +
        self.kinematics_ok = True
        self.heave_demand_N = 0.0                     # skyhook demands in the control frame
        self.pitch_demand_Nm = 0.0
        self.roll_demand_Nm = 0.0
        self.heave_velocity_m_per_s = 0.0             # velocities the demands were computed from
        self.pitch_rate_rad_per_s = 0.0
        self.roll_rate_rad_per_s = 0.0
        self.mode = ControlMode.SAFE
        self.lost_corner = NO_CORNER_LOST             # -1 none, 0..3 one corner, 4 several
        self.allocation_fallback = False              # True: design arms used (degenerate geometry)
        self.allocation_condition = 0.0               # 1-norm condition number of the solve

    def copy(self) -> "ControlOutput":
        dup = ControlOutput()
        for name in self.__slots__:
            value = getattr(self, name)
            setattr(dup, name, list(value) if isinstance(value, list) else value)
        return dup

    def __repr__(self) -> str:
        fields = ", ".join(f"{name}={getattr(self, name)!r}" for name in self.__slots__)
        return f"ControlOutput({fields})"


class ControlLaw:
    # COMFORT_RA: firmware_py/control/comfort.py (the runtime offers what a law lists here)
    supported_modes = (ControlMode.SKYHOOK_CG, ControlMode.SKYHOOK_RA, ControlMode.COMFORT_RA)

    def __init__(self, config: Config, rc_map: RollCentreMap):
        ctl, veh, susp, dmp = config.controller, config.vehicle, config.suspension, config.damper
        self.config = config
        self.rc_map = rc_map
        self.period_s = config.runtime.period_s
        self.damper = DamperCharacteristic.from_config(dmp)
        self.mass = veh.mass_body_kg
        self.inertia_cg_diag = (veh.inertia_xx_kg_m2, veh.inertia_yy_kg_m2, veh.inertia_zz_kg_m2)
        self.zeta_heave, self.zeta_pitch, self.zeta_roll = ctl.zeta_heave, ctl.zeta_pitch, ctl.zeta_roll
        k_front = skyhook.series_rate(susp.spring_rate_wheel_front_N_per_m, susp.tire_stiffness_N_per_m)
        k_rear = skyhook.series_rate(susp.spring_rate_wheel_rear_N_per_m, susp.tire_stiffness_N_per_m)
        self.corner_rates = (k_front, k_front, k_rear, k_rear)

        # Design (equilibrium) kinematics: the S-A CG arms and inertias, and the fallback frame.
        design = rc_map.lookup(0.0, 0.0, 0.0, 0.0)
        a = 0.5 * (design.tc[0][0] + design.tc[1][0])
        b = -0.5 * (design.tc[2][0] + design.tc[3][0])
        t_front = 0.5 * (design.tc[0][1] - design.tc[1][1])
        t_rear = 0.5 * (design.tc[2][1] - design.tc[3][1])
        self.design_arm_x = (a, a, -b, -b)
        self.design_arm_y = (t_front, -t_front, t_rear, -t_rear)
        self.design_frame = roll_axis_frame(design.rc_front, design.rc_rear, design.tc, self.mass,
                                            self.inertia_cg_diag)
        self.design_inertia_xx = self.design_frame.inertia_xx
        self.design_inertia_yy = self.design_frame.inertia_yy
        self.c_crit_heave = skyhook.critical_heave(self.corner_rates, self.mass)
        self.c_crit_pitch_design = skyhook.critical_pitch(self.corner_rates, self.design_arm_x, self.design_inertia_yy)
        self.c_crit_roll_design = skyhook.critical_roll(self.corner_rates, self.design_arm_y, self.design_inertia_xx)

        self.allocator = ForceAllocator(self.design_arm_x, self.design_arm_y, ctl.roll_couple_split_front,
                                        ctl.allocation_condition_max, ctl.degraded_warp_weight)
        self.realiser = SemiActiveRealiser(self.damper, ctl.v_eps_m_per_s, ctl.degressive_knee_m_per_s)
        # Ground-hook: per-corner wheel-hop critical damping 2 sqrt((k + k_t) m_w) times zeta_g.
        kt = susp.tire_stiffness_N_per_m
        wheel_hop_front = skyhook.critical_wheel(susp.spring_rate_wheel_front_N_per_m, kt, veh.mass_wheel_front_kg)
        wheel_hop_rear = skyhook.critical_wheel(susp.spring_rate_wheel_rear_N_per_m, kt, veh.mass_wheel_rear_kg)
        self.groundhook_gain = tuple(ctl.groundhook_zeta * c for c in
                                     (wheel_hop_front, wheel_hop_front, wheel_hop_rear, wheel_hop_rear))
        self.groundhook = ctl.groundhook_zeta > 0.0
        self._corner_velocity_lag = tuple(FirstOrderFilter.low_pass(ctl.strut_velocity_filter_hz, self.period_s)
                                          for _ in range(4))
        self.wheel_velocity_m_per_s = [0.0, 0.0, 0.0, 0.0]
        self.coefficient_filtered = ctl.coefficient_filter_hz > 0.0
        self._coefficient_lp = tuple(FirstOrderFilter.low_pass(ctl.coefficient_filter_hz, self.period_s)
                                     for _ in range(4)) if self.coefficient_filtered else ()
        self.body = BodyStateEstimator(
            gravity=veh.gravity_m_per_s2, imu_position_m=veh.imu_position_m,
            design_arm_x=self.design_arm_x, design_arm_y=self.design_arm_y, period_s=self.period_s,
            heave_corner_hz=ctl.heave_velocity_corner_hz, attitude_corner_hz=ctl.attitude_corner_hz,
            derivative_corner_hz=ctl.strut_velocity_filter_hz)
        self.struts = StrutVelocityEstimator(period_s=self.period_s, corner_hz=ctl.strut_velocity_filter_hz)

        self.fail_safe_current_A = dmp.fail_safe_current_A
        self.fail_safe_coefficient_wheel = self.damper.coefficient_wheel(dmp.fail_safe_current_A)
        self.current_step_max_A = dmp.current_slew_A_per_s * self.period_s

        self.lookup_result = MapLookup()
        self.frame = RollAxisFrame()
        self.output = ControlOutput()
        self._previous_current = [self.fail_safe_current_A] * 4
        self._have_previous = False
        self._lost = NO_CORNER_LOST
        self.comfort = ComfortLaw(config, self)

    @property
    def ready(self) -> bool:
        """The estimates are trustworthy: no filter output rests on a start-up assumption any
        more (the runtime stays in INIT until then)."""
        return self.body.ready and self.struts.ready

    def learnt_state(self) -> LearntState | None:
        """What a restart should start from (``estimator.LearntState``); None until learnt."""
        return self.body.learnt_state()

    def start_from(self, learnt: LearntState) -> None:
        """Start the estimates from a stored ``LearntState`` (a restart; INIT still lasts the
        warm-up)."""
        self.body.start_from(learnt)

    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all filter state: the next sample initialises the filters (no start-up kick)."""
        self.body.reset()
        self.struts.reset()
        for f in self._corner_velocity_lag + self._coefficient_lp:
            f.reset()
        self._have_previous = False
        self._lost = NO_CORNER_LOST
        self.comfort.reset()

    def observe(self, inputs: SupervisedInputs, applied_currents_A=None) -> None:
        """Update the estimators without producing a command (cycles in which the runtime sends
        something else). ``applied_currents_A`` is what the dampers were commanded instead
        (default: the fail-safe current); the slew limit continues from it."""
        self._estimate(inputs)
        self.comfort.reset()
        for f in self._coefficient_lp:
            f.reset()   # the dampers ran on another command: the next active sample starts afresh
        previous = self._previous_current
        for j in range(4):
            previous[j] = self.fail_safe_current_A if applied_currents_A is None else applied_currents_A[j]
        self._have_previous = True

    def _estimate(self, inputs: SupervisedInputs) -> None:
        struts = self.struts
        struts.update(inputs.strut_defl_m, inputs.strut_valid)
        held = struts.deflection_held
        lk = self.rc_map.lookup(held[0], held[1], held[2], held[3], out=self.lookup_result)
        valid = inputs.strut_valid
        self._lost = lost = (NO_CORNER_LOST if valid[0] and valid[1] and valid[2] and valid[3]
                             else lost_corner_index(valid))
        self.body.update(inputs.accel_m_per_s2, inputs.rate_rad_per_s, lk.wheel_travel_m, lost)
        v_rel = self.output.v_rel_m_per_s
        struts.relative_velocity(lk.motion_ratio, v_rel)
        if self.groundhook:
            body = self.body
            zdot, p, q = body.heave_velocity, body.roll_rate, body.pitch_rate
            arm_x, arm_y, lag, wheel = self.design_arm_x, self.design_arm_y, self._corner_velocity_lag, self.wheel_velocity_m_per_s
            for j in range(4):
                wheel[j] = lag[j].update(zdot - arm_x[j] * q + arm_y[j] * p) - v_rel[j]

    # ------------------------------------------------------------------------------------------
    def step(self, inputs: SupervisedInputs, mode: ControlMode) -> ControlOutput:
        self._estimate(inputs)
        out = self.output
        lk = self.lookup_result
        body = self.body
        lost = self._lost
        out.mode = mode
        out.lost_corner = lost
        out.kinematics_ok = lk.in_range
        if mode == _COMFORT_RA and lost != SEVERAL_CORNERS_LOST:
            self.comfort.step(self, out)
            self._apply_slew(out.currents_A)
            return out
        self.comfort.reset()
        if lost == SEVERAL_CORNERS_LOST or not (mode == _SKYHOOK_RA or mode == _SKYHOOK_CG):
            return self._fail_safe_output(out)

        zdot_cg = body.heave_velocity
        ra_mode = mode == _SKYHOOK_RA
        if ra_mode:
            try:
                frame = roll_axis_frame(lk.rc_front, lk.rc_rear, lk.tc, self.mass, self.inertia_cg_diag,
                                        out=self.frame)
            except KinematicsError:
                frame = self.design_frame
                out.kinematics_ok = False
            zdot, roll_rate, pitch_rate = velocities_at_ra(frame, zdot_cg, body.roll_rate, body.pitch_rate,
                                                           body.yaw_rate)
            arm_x, arm_y = frame.arm_x, frame.arm_y
            rates = self.corner_rates
            c_pitch = skyhook.critical_pitch(rates, arm_x, frame.inertia_yy)
            c_roll = skyhook.critical_roll(rates, arm_y, frame.inertia_xx)
        else:
            zdot, roll_rate, pitch_rate = zdot_cg, body.roll_rate, body.pitch_rate
            arm_x, arm_y = self.design_arm_x, self.design_arm_y
            c_pitch, c_roll = self.c_crit_pitch_design, self.c_crit_roll_design
        heave_N = -self.zeta_heave * self.c_crit_heave * zdot
        pitch_Nm = -self.zeta_pitch * c_pitch * pitch_rate
        roll_Nm = -self.zeta_roll * c_roll * roll_rate
        out.heave_velocity_m_per_s = zdot
        out.pitch_rate_rad_per_s = pitch_rate
        out.roll_rate_rad_per_s = roll_rate
        out.heave_demand_N, out.pitch_demand_Nm, out.roll_demand_Nm = heave_N, pitch_Nm, roll_Nm

        allocator = self.allocator
        forces = out.force_demand_N
        if lost != NO_CORNER_LOST:
            out.allocation_fallback = allocator.allocate_degraded(arm_x, arm_y, lost, heave_N, pitch_Nm, roll_Nm,
                                                                  forces)
        elif ra_mode:
            out.allocation_fallback = allocator.allocate(arm_x, arm_y, heave_N, pitch_Nm, roll_Nm, forces)
        else:
            allocator.allocate_design(heave_N, pitch_Nm, roll_Nm, forces)
            out.allocation_fallback = False
        out.allocation_condition = allocator.condition

        if self.groundhook:
            gain, wheel = self.groundhook_gain, self.wheel_velocity_m_per_s
            for j in range(4):
                forces[j] += gain[j] * wheel[j]

        realiser = self.realiser
        v_rel, ratio = out.v_rel_m_per_s, lk.motion_ratio
        coefficient, currents = out.coefficient_wheel, out.currents_A
        smooth = self._coefficient_lp
        for j in range(4):
            if j == lost:
                coefficient[j] = self.fail_safe_coefficient_wheel
                currents[j] = self.fail_safe_current_A
                if smooth:
                    smooth[j].reset()
            else:
                c = realiser.coefficient_for_force(forces[j], v_rel[j])
                if smooth:
                    c = smooth[j].update(c)
                coefficient[j] = c
                currents[j] = realiser.current_for_coefficient(c, ratio[j])
        self._apply_slew(currents)
        return out

    def _fail_safe_output(self, out: ControlOutput) -> ControlOutput:
        for f in self._coefficient_lp:
            f.reset()
        for j in range(4):
            out.currents_A[j] = self.fail_safe_current_A
            out.coefficient_wheel[j] = self.fail_safe_coefficient_wheel
            out.force_demand_N[j] = 0.0
        out.heave_demand_N = out.pitch_demand_Nm = out.roll_demand_Nm = 0.0
        out.heave_velocity_m_per_s = self.body.heave_velocity
        out.pitch_rate_rad_per_s = self.body.pitch_rate
        out.roll_rate_rad_per_s = self.body.roll_rate
        out.allocation_fallback = False
        out.allocation_condition = 0.0
        self._apply_slew(out.currents_A)
        return out

    def _apply_slew(self, currents: list[float]) -> None:
        previous = self._previous_current
        step_max = self.current_step_max_A
        if self._have_previous and step_max > 0.0:
            for j in range(4):
                currents[j] = previous[j] = slew_limit(currents[j], previous[j], step_max)
        else:
            previous[:] = currents
        self._have_previous = True

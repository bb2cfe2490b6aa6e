"""State estimation from the CAN-matrix signals only (strut deflections, IMU specific force and
body rates).

Body (``BodyStateEstimator``)
-----------------------------
* Rates: p, q, r are the gyro signals (a rigid body has one angular velocity everywhere). Gyro
  bias is not estimated (nothing in the CAN matrix observes it).
* Attitude (roll φ, pitch θ), needed only to project the specific force on the vertical: a
  complementary filter. Low frequencies come from the strut-derived body attitude relative to the
  wheel-contact plane (least-squares plane through the wheel travels at the design arms; three
  valid corners determine it exactly), high frequencies from the Euler-angle rates
  φ̇ = p + tanθ (q sinφ + r cosφ), θ̇ = q cosφ − r sinφ. One first-order low-pass at
  ``attitude_corner_hz`` (w_a) realises both: φ̂ = w_a/(s + w_a) · (φ_strut + φ̇ / w_a). A gyro bias
  b leaves a constant attitude error b / w_a; a road grade appears as attitude error. Both only
  change the vertical projection to second order (1 − cos) or by a constant, which the heave
  high-pass removes.
* Lever arm: the IMU at r (``vehicle.imu_position_m``) measures f_imu = f_cg + ω̇×r + ω×(ω×r)
  (rigid body, body axes). Both terms are removed; ω̇ is the band-limited derivative of the gyro
  signals (same filter as the strut velocity, so its lag is the one stated there). Neglected: the
  lag of ω̇, IMU misalignment to the body axes, and the body's flexibility.
* Heave velocity at the CG (vertical, world z, up +): a_v = u·f_cg − g with
  u = (−sinθ, sinφ cosθ, cosφ cosθ) the world vertical in body axes, then
  ż = s / (s + w_h)² · a_v: a first-order high-pass followed by a leaky integrator, both at
  ``heave_velocity_corner_hz`` (w_h). The double corner makes a constant accelerometer bias (and
  any gravity mismatch) produce *zero* steady-state velocity, not b / w_h. Response to body
  motion at frequency W: gain W² / (W² + w_h²), phase lead 2 atan(w_h / W) (0.05 Hz corner:
  gain 0.9972 and lead 6.1° at the 0.94 Hz heave mode, 0.9975 and 5.7° at 1 Hz).

Corners (``StrutVelocityEstimator``)
------------------------------------
Strut deflection rate by the band-limited derivative w_s s / (s + w_s) at
``strut_velocity_filter_hz`` (Tustin, low-frequency lag 1 / w_s = 8.0 ms at 20 Hz; 2.9° at
1 Hz, 27° at 10 Hz). Damper relative velocity at the wheel, extension positive:
v_rel = ż2 − ż1 = −(d defl / dt) / MR (deflection is compression +, MR = strut travel per wheel
travel from the kinematic map). An invalid corner holds its last value; when it returns its filter
restarts on the first valid sample (no derivative kick from the gap): its rate reads 0 on that
sample and the finite difference from the next (``filters``: no rest assumption).

Start-up (joining a vehicle that already drives)
------------------------------------------------
Nothing may be taken for a steady state at the first sample. Formerly every filter started "as if
its input had been constant forever": the heave high-pass took the first vertical acceleration
(about 1 m/s² on a rough road) for the accelerometer's offset and the 0.05 Hz leaky integrator
integrated it for seconds. Closed loop (``hil.join``: iso-rough seeds 1-3, joins at 6, 11, 16 s,
window [join + 2 s, join + 6 s]) that gave 1.18 m/s RMS of heave-velocity error (0.06-3.2)
against 0.15 m/s of true heave velocity, and a correlation with the ideal skyhook decision of
0.06 (-0.14...0.42) against 0.45 uninterrupted; with the start-up below: 0.086 m/s (0.045-0.12)
against 0.064 m/s uninterrupted, and 0.42 (0.35-0.51) against 0.45.

* Derivatives and low-passes (rates, ω̇, attitude): primed on the ramp through their first two
  samples (``FirstOrderFilter``); the attitude starts at the strut attitude.
* Heave chain (``HeaveVelocityFilter``): the nominal filters from the prior "no offset, no
  velocity" (their input and output zero before the first sample): the first acceleration is
  motion. What the joined estimate then lacks is the memory an uninterrupted one has, its low-
  frequency velocity (the body follows the road's long waves) and its learnt offset; that
  difference decays with the double corner (e^(−w_h t): 53 % after 2 s). Measured (replay of the
  same drives, iso-rough seeds 1-3, 18 joins, ideal-decision correlation / heave error in
  [join + 2 s, join + 4 s]): 0.483 / 0.076 m/s against 0.497 / 0.064 m/s uninterrupted. A
  fast-then-slow warm-up corner (both filters from 0.1...4 Hz down to 0.05 Hz over 0.8...5 s,
  or the high-pass alone) and a least-squares estimate of the initial velocity over the first
  0.5...2 s (zero-mean velocity) both measured worse in that window (0.41-0.48 / 0.08-0.14 m/s):
  a high corner hands its distorted state to the slow one, and the velocity is not zero-mean over
  a second or two. The prior is the best of those measured.
* Learnt offset (``LearntState``, kept by the runtime in its state file, ``firmware_py.learnt_state``).
  What the prior lacks above costs little on a rough road but much on a smooth one, where the
  body moves little and the offset transient b t e^(-w_h t) (0.059 m/s at its peak for the plant's
  0.05 m/s2) outweighs the motion: iso-smooth 15 km/h, seeds 1-3, 9 joins, window [join + 2 s,
  join + 6 s]: 0.333 against 0.412 uninterrupted, heave error 0.056 against 0.023 m/s. The offset
  is therefore also averaged (the mean of a_v, up to ``OFFSET_AVERAGE_S``) and a restart starts
  the high-pass from the stored mean: 0.426 and 0.015 m/s (rough: 0.427 / 0.078 m/s against
  0.449 / 0.064). A gap in the samples (``reset``) keeps the learnt offset too. A bounded-prior
  estimate without a stored value (the high-pass's offset pinned to the running mean of a_v with
  the weight of a 2 s prior of 0 for the first 10 s) measured 0.36 / 0.42 / 0.30 on seed 1
  (cold prior: 0.31 / 0.40 / 0.30, stored: 0.44 / 0.49 / 0.38, uninterrupted 0.42 / 0.47 / 0.38)
  and, on iso-rough seed 1, 0.36 / 0.32 / 0.41 (cold prior 0.42 / 0.37 / 0.38): within 2 s the
  mean of an acceleration knows the offset only to the velocity change over 2 s divided by 2 s,
  no better than the zero prior on a 0.05 m/s2 offset, and much worse on a rough road.
* ``ready``: the derivatives have their second sample and the heave chain ``HEAVE_WARM_UP_S``
  (0.4 s) of samples: measured as above, the ungated decisions correlate 0.29 with the ideal in
  the first 0.2 s after a join and 0.43 in 0.2-0.4 s (uninterrupted: 0.43, 0.51), from 0.4 s on
  within 0.035 of the uninterrupted ones. The runtime stays in INIT, at the fail-safe current,
  until the control law is ready (``ControlLaw.ready``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.control.allocation import invert_in_place
from firmware_py.control.filters import FirstOrderFilter

# Samples (as time) from the first one until the estimates count as trustworthy (module docstring,
# "Start-up": measured on joins while driving).
HEAVE_WARM_UP_S = 0.4
# The offset kept across restarts (``LearntState``) is the mean of a_v: worth storing after 10 s
# (error: the velocity change over 10 s / 10 s, about 0.01 m/s2 on a smooth road), averaged over
# at most 60 s (exponentially beyond: an offset drifts with temperature over minutes).
OFFSET_LEARNT_S = 10.0
OFFSET_AVERAGE_S = 60.0

NO_CORNER_LOST = -1
SEVERAL_CORNERS_LOST = 4


def lost_corner_index(valid) -> int:
    """-1 when all four are valid, the corner index when exactly one is invalid, else 4."""
    lost = NO_CORNER_LOST
    for j in range(4):
        if not valid[j]:
            if lost != NO_CORNER_LOST:
                return SEVERAL_CORNERS_LOST
            lost = j
    return lost


def attitude_plane_operator(arm_x, arm_y, lost: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Rows (pitch, roll) mapping the four wheel travels to the body attitude relative to the
    wheel-contact plane, by least squares on ``−w_i = z − x_i θ + y_i φ`` (the lost corner gets
    weight 0)."""
    use = [j != lost for j in range(4)]
    rows = [(1.0, -arm_x[j], arm_y[j]) for j in range(4)]
    normal = [[sum(rows[j][p] * rows[j][q] for j in range(4) if use[j]) for q in range(3)] for p in range(3)]
    inverse = [[0.0] * 3 for _ in range(3)]
    if not invert_in_place(normal, inverse, 3):
        raise ValueError(f"design arms x={list(arm_x)} y={list(arm_y)} do not span a plane")
    # (z, θ, φ) = N^-1 A^T (−w)
    op = [[-(sum(inverse[p][q] * rows[j][q] for q in range(3))) if use[j] else 0.0 for j in range(4)]
          for p in range(3)]
    return tuple(op[1]), tuple(op[2])


@dataclass(frozen=True)
class LearntState:
    """What the estimates learn slowly and a restart would otherwise have to learn again (the
    runtime keeps it in a state file, ``firmware_py.learnt_state``).

    ``heave_accel_offset_m_per_s2``: the DC part of the vertical acceleration a_v (accelerometer
    offset projected on the vertical, plus any gravity and projection mismatch), the mean of a_v
    over the last ``averaged_s`` of samples (at most ``OFFSET_AVERAGE_S``). Only the vertical is
    kept: AccelX/AccelY offsets enter a_v through the attitude (second order)."""
    heave_accel_offset_m_per_s2: float
    averaged_s: float


class HeaveVelocityFilter:
    """ż = s / (s + w_h)² · a_v: a high-pass then a leaky integrator, both at the nominal corner,
    started from the prior "no velocity" and an offset prior (0, a stored ``LearntState``, or
    after a gap in the samples the offset learnt so far; module docstring, "Start-up").
    ``ready`` after ``warm_up_s`` of samples.

    Beside the chain, the offset is averaged for keeping (``learnt_state``): the mean of a_v over
    the samples seen, a running mean up to ``OFFSET_AVERAGE_S`` and an exponential one beyond (the
    offset drifts with temperature). The mean of an acceleration over t is the offset plus the
    velocity change over t divided by t, so it is far closer to the offset than what the 0.05 Hz
    high-pass removes (its low-pass part carries w_h times the body's velocity: 0.016 m/s2 on a
    smooth road). A stored value starts the mean with the weight of the time it averaged (a
    bounded prior: its variance shrinks as 1 / samples)."""

    __slots__ = ("_hp", "_int", "_n_warm_up", "_n_learnt", "_n_average", "samples", "offset_mean",
                 "offset_weight")

    def __init__(self, corner_hz: float, period_s: float, warm_up_s: float):
        self._hp = FirstOrderFilter.high_pass(corner_hz, period_s)
        self._int = FirstOrderFilter.leaky_integrator(corner_hz, period_s)
        self._n_warm_up = int(round(warm_up_s / period_s))
        self._n_learnt = OFFSET_LEARNT_S / period_s
        self._n_average = OFFSET_AVERAGE_S / period_s
        self.offset_mean = 0.0
        self.offset_weight = 0.0     # samples behind offset_mean (<= OFFSET_AVERAGE_S / period)
        self.samples = 0
        self._start(0.0)

    @property
    def ready(self) -> bool:
        return self.samples >= self._n_warm_up

    @property
    def offset_learnt(self) -> bool:
        return self.offset_weight >= self._n_learnt

    def learnt_state(self) -> LearntState | None:
        if not self.offset_learnt:
            return None
        return LearntState(self.offset_mean, self.offset_weight * self._hp.period_s)

    def start_from(self, learnt: LearntState) -> None:
        """Start afresh, the offset from a stored value (a restart)."""
        self.offset_mean = float(learnt.heave_accel_offset_m_per_s2)
        self.offset_weight = min(max(float(learnt.averaged_s), 0.0) / self._hp.period_s, self._n_average)
        self._start(self.offset_mean)

    def reset(self) -> None:
        # A gap in the samples: the motion is forgotten, the offset (a property of the sensor)
        # is not, once learnt.
        self._start(self.offset_mean if self.offset_learnt else 0.0)

    def _start(self, offset_prior: float) -> None:
        # Input and output zero "before" the first sample, less the offset prior: the first
        # acceleration is motion (beyond the known offset), and the body starts at the mean
        # velocity of a drive, 0.
        self._hp.set_state(offset_prior, 0.0)
        self._int.set_state(0.0, 0.0)
        self.samples = 0

    def update(self, a_v: float) -> float:
        if self.samples < self._n_warm_up:
            self.samples += 1
        weight = self.offset_weight + 1.0
        if weight > self._n_average:
            weight = self._n_average
        self.offset_weight = weight
        self.offset_mean += (a_v - self.offset_mean) / weight
        return self._int.update(self._hp.update(a_v))


class BodyStateEstimator:
    __slots__ = ("gravity", "imu_x", "imu_y", "imu_z", "_attitude_w", "_plane_ops",
                 "_dp", "_dq", "_dr", "_roll_lp", "_pitch_lp", "_heave",
                 "roll_rate", "pitch_rate", "yaw_rate", "roll", "pitch", "roll_strut", "pitch_strut",
                 "vertical_accel", "heave_velocity", "_primed")

    def __init__(self, *, gravity: float, imu_position_m, design_arm_x, design_arm_y, period_s: float,
                 heave_corner_hz: float, attitude_corner_hz: float, derivative_corner_hz: float,
                 heave_warm_up_s: float = HEAVE_WARM_UP_S):
        self.gravity = float(gravity)
        self.imu_x, self.imu_y, self.imu_z = (float(v) for v in imu_position_m)
        self._attitude_w = 2.0 * math.pi * attitude_corner_hz
        self._plane_ops = tuple(attitude_plane_operator(design_arm_x, design_arm_y, lost)
                                for lost in (0, 1, 2, 3, NO_CORNER_LOST))
        self._dp = FirstOrderFilter.derivative(derivative_corner_hz, period_s)
        self._dq = FirstOrderFilter.derivative(derivative_corner_hz, period_s)
        self._dr = FirstOrderFilter.derivative(derivative_corner_hz, period_s)
        self._roll_lp = FirstOrderFilter.low_pass(attitude_corner_hz, period_s)
        self._pitch_lp = FirstOrderFilter.low_pass(attitude_corner_hz, period_s)
        self._heave = HeaveVelocityFilter(heave_corner_hz, period_s, heave_warm_up_s)
        self.reset()

    def reset(self) -> None:
        for f in (self._dp, self._dq, self._dr, self._roll_lp, self._pitch_lp, self._heave):
            f.reset()
        self.roll_rate = self.pitch_rate = self.yaw_rate = 0.0
        self.roll = self.pitch = self.roll_strut = self.pitch_strut = 0.0
        self.vertical_accel = self.heave_velocity = 0.0
        self._primed = False

    @property
    def ready(self) -> bool:
        """The estimates no longer rest on start-up assumptions: the heave chain has run its
        warm-up and the rate derivatives (lever arm) have their second sample."""
        return self._heave.ready and self._dp.ready

    def learnt_state(self) -> LearntState | None:
        """The slowly learnt state worth keeping across a restart; None while it still rests on
        the start-up prior."""
        return self._heave.learnt_state()

    def start_from(self, learnt: LearntState) -> None:
        """Start afresh from a stored ``LearntState`` (the warm-up still runs)."""
        self.reset()
        self._heave.start_from(learnt)

    def update(self, accel, rates, wheel_travel, lost: int) -> None:
        """One sample: specific force at the IMU (3), body rates (3), wheel travels (4, bump +),
        index of the one invalid strut (-1 none; 4 = several: the strut attitude is held)."""
        p, q, r = rates[0], rates[1], rates[2]
        self.roll_rate, self.pitch_rate, self.yaw_rate = p, q, r

        if lost != SEVERAL_CORNERS_LOST:
            pitch_row, roll_row = self._plane_ops[lost]
            w0, w1, w2, w3 = wheel_travel[0], wheel_travel[1], wheel_travel[2], wheel_travel[3]
            self.pitch_strut = pitch_row[0] * w0 + pitch_row[1] * w1 + pitch_row[2] * w2 + pitch_row[3] * w3
            self.roll_strut = roll_row[0] * w0 + roll_row[1] * w1 + roll_row[2] * w2 + roll_row[3] * w3
        inv_w = 1.0 / self._attitude_w
        if self._primed:
            sin_roll, cos_roll = math.sin(self.roll), math.cos(self.roll)
            roll_dot = p + math.tan(self.pitch) * (q * sin_roll + r * cos_roll)
            pitch_dot = q * cos_roll - r * sin_roll
            roll = self._roll_lp.update(self.roll_strut + roll_dot * inv_w)
            pitch = self._pitch_lp.update(self.pitch_strut + pitch_dot * inv_w)
        else:
            # Start at the strut attitude: the rate part of the filter input must not be taken
            # for a steady state (that would be a start-up kick of p / w_a).
            roll, pitch = self.roll_strut, self.pitch_strut
            self._roll_lp.set_state(roll + p * inv_w, roll)
            self._pitch_lp.set_state(pitch + q * inv_w, pitch)
            self._primed = True
        self.roll, self.pitch = roll, pitch

        pd, qd, rd = self._dp.update(p), self._dq.update(q), self._dr.update(r)
        rx, ry, rz = self.imu_x, self.imu_y, self.imu_z
        w_dot_r = p * rx + q * ry + r * rz
        w_sq = p * p + q * q + r * r
        fx = accel[0] - (qd * rz - rd * ry) - (p * w_dot_r - rx * w_sq)
        fy = accel[1] - (rd * rx - pd * rz) - (q * w_dot_r - ry * w_sq)
        fz = accel[2] - (pd * ry - qd * rx) - (r * w_dot_r - rz * w_sq)
        cos_pitch = math.cos(pitch)
        a_v = (-math.sin(pitch) * fx + math.sin(roll) * cos_pitch * fy + math.cos(roll) * cos_pitch * fz
               - self.gravity)
        self.vertical_accel = a_v
        self.heave_velocity = self._heave.update(a_v)


class StrutVelocityEstimator:
    __slots__ = ("_filters", "_was_valid", "deflection_rate", "deflection_held")

    def __init__(self, *, period_s: float, corner_hz: float):
        self._filters = tuple(FirstOrderFilter.derivative(corner_hz, period_s) for _ in range(4))
        self._was_valid = [False, False, False, False]
        self.deflection_rate = [0.0, 0.0, 0.0, 0.0]
        self.deflection_held = [0.0, 0.0, 0.0, 0.0]

    @property
    def ready(self) -> bool:
        """Every corner valid now has a deflection rate from two samples (not a start-up 0)."""
        was_valid, filters = self._was_valid, self._filters
        return all(filters[j].ready for j in range(4) if was_valid[j])

    def reset(self) -> None:
        for j in range(4):
            self._filters[j].reset()
            self._was_valid[j] = False
            self.deflection_rate[j] = 0.0
            self.deflection_held[j] = 0.0

    def update(self, deflection_m, valid) -> None:
        """Deflection rates (compression +, m/s); invalid corners keep their last deflection and
        report rate 0."""
        filters, was_valid, rate, held = self._filters, self._was_valid, self.deflection_rate, self.deflection_held
        for j in range(4):
            if valid[j]:
                d = deflection_m[j]
                held[j] = d
                rate[j] = filters[j].update(d) if was_valid[j] else filters[j].restart(d)
                was_valid[j] = True
            else:
                rate[j] = 0.0
                was_valid[j] = False

    def relative_velocity(self, motion_ratio, out: list[float]) -> None:
        """v_rel = ż2 − ż1 (extension +) at the wheel = −(d defl/dt) / MR."""
        rate = self.deflection_rate
        for j in range(4):
            out[j] = -rate[j] / motion_ratio[j]

"""Semi-active realisation: desired corner force -> wheel-side coefficient -> damper current.

A damper only dissipates: its force on the body is ``F = −c v_rel`` with ``v_rel = ż2 − ż1``
(extension +) and ``c >= 0``. The coefficient that delivers a desired force is ``c = −F / v_rel``;
where it is below ``c_min`` (in particular negative: the demand would need energy) the damper
goes to ``c_min``, above ``c_max`` it saturates.

As ``v_rel -> 0`` the ratio blows up, and a plain clip slams the damper to ``c_max`` just before
the stroke reverses (THEORY §5, [T §2.4.4]). The command is therefore blended towards ``c_min``
inside the band ``|v_rel| < v_eps``:

    c = c_min + (c_clipped − c_min) β(|v_rel| / v_eps),   β(u) = 3u² − 2u³ (u < 1), 1 (u >= 1)

β is C¹ (zero slope at both ends of the band), so the command is a continuous function of
``v_rel`` through zero: both sides of a zero crossing tend to ``c_min``, and a step that moves
``v_rel`` by δ across zero changes the command by at most (c_max − c_min) β(δ / v_eps).

Degressive range (optional, THEORY §10: [T] proposes a degressive semi-active range): with a knee
``v_k > 0`` the commanded coefficient is capped at

    c_cap(|v_rel|) = c_min + (c_max − c_min) min(1, v_k / |v_rel|)

so the largest force the controller asks for is (c_max − c_min) v_k + c_min |v_rel|: linear up to
the knee, slope c_min beyond it, like a passive damper's blow-off. Impacts at high damper speed
(wheel hop, sharp bumps) are then not met with c_max. ``v_k = 0`` is the full linear range.

Wheel side to damper side: ``c_damper = c_wheel / MR²`` with the instantaneous motion ratio from
the kinematic map; the damper characteristic's inverse gives the current, clamped to the damper's
current range (which also covers an instantaneous MR that makes the nominal wheel-side range
unreachable).
"""
from __future__ import annotations

from firmware_py.damper import DamperCharacteristic


class SemiActiveRealiser:
    __slots__ = ("damper", "c_min", "c_max", "v_eps", "_inv_v_eps", "_c_span", "degressive_knee", "_span_force",
                 "_mr_nominal", "_current_for_wheel_coefficient")

    def __init__(self, damper: DamperCharacteristic, v_eps_m_per_s: float, degressive_knee_m_per_s: float = 0.0):
        if not v_eps_m_per_s > 0.0:
            raise ValueError(f"v_eps must be positive, got {v_eps_m_per_s}")
        if degressive_knee_m_per_s < 0.0:
            raise ValueError(f"the degressive knee must be >= 0, got {degressive_knee_m_per_s}")
        self.damper = damper
        self.c_min = damper.c_min_wheel
        self.c_max = damper.c_max_wheel
        self.v_eps = float(v_eps_m_per_s)
        self._inv_v_eps = 1.0 / self.v_eps
        self._c_span = self.c_max - self.c_min
        self.degressive_knee = float(degressive_knee_m_per_s)
        self._span_force = self._c_span * self.degressive_knee
        # the damper is frozen: its nominal ratio and inverse map are bound once
        self._mr_nominal = damper.motion_ratio_nominal
        self._current_for_wheel_coefficient = damper.current_for_wheel_coefficient

    def coefficient_cap(self, v_rel: float) -> float:
        """Largest coefficient commanded at this v_rel (c_max without a degressive knee)."""
        speed = abs(v_rel)
        if speed <= self.degressive_knee or self.degressive_knee == 0.0:
            return self.c_max
        return self.c_min + self._span_force / speed

    def blend_weight(self, v_rel: float) -> float:
        u = abs(v_rel) * self._inv_v_eps
        if u >= 1.0:
            return 1.0
        return u * u * (3.0 - 2.0 * u)

    def coefficient_for_force(self, force_N: float, v_rel: float) -> float:
        """Wheel-side coefficient in [c_min, c_max] for the desired force on the body."""
        c_min = self.c_min
        if v_rel == 0.0:
            return c_min
        c = -force_N / v_rel
        if c <= c_min:
            return c_min
        if c > self.c_max:
            c = self.c_max
        knee = self.degressive_knee
        if knee > 0.0:
            speed = v_rel if v_rel > 0.0 else -v_rel
            if speed > knee:
                cap = self.c_min + self._span_force / speed
                if c > cap:
                    c = cap
        u = abs(v_rel) * self._inv_v_eps
        if u >= 1.0:
            return c
        return c_min + (c - c_min) * (u * u * (3.0 - 2.0 * u))

    def current_for_coefficient(self, c_wheel: float, motion_ratio: float) -> float:
        """Current for a wheel-side coefficient at the instantaneous motion ratio (clamped)."""
        # damper.current_for_damper_coefficient(c_wheel / MR²), one call level less
        mr = self._mr_nominal
        return self._current_for_wheel_coefficient(c_wheel / (motion_ratio * motion_ratio) * mr * mr)

    def delivered_wheel_coefficient(self, current_A: float, motion_ratio: float) -> float:
        """Forward map: wheel-side coefficient that a current gives at the motion ratio."""
        return self.damper.coefficient_damper(current_A) * motion_ratio * motion_ratio


def slew_limit(target: float, previous: float, max_step: float) -> float:
    """Move from ``previous`` towards ``target`` by at most ``max_step`` (no limit if <= 0)."""
    if max_step <= 0.0:
        return target
    if target > previous + max_step:
        return previous + max_step
    if target < previous - max_step:
        return previous - max_step
    return target

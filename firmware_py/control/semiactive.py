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

Wheel side to damper side: ``c_damper = c_wheel / MR²`` with the instantaneous motion ratio from
the kinematic map; the damper characteristic's inverse gives the current, clamped to the damper's
current range (which also covers an instantaneous MR that makes the nominal wheel-side range
unreachable).
"""
from __future__ import annotations

from firmware_py.damper import DamperCharacteristic


class SemiActiveRealiser:
    __slots__ = ("damper", "c_min", "c_max", "v_eps", "_inv_v_eps", "_c_span")

    def __init__(self, damper: DamperCharacteristic, v_eps_m_per_s: float):
        if not v_eps_m_per_s > 0.0:
            raise ValueError(f"v_eps must be positive, got {v_eps_m_per_s}")
        self.damper = damper
        self.c_min = damper.c_min_wheel
        self.c_max = damper.c_max_wheel
        self.v_eps = float(v_eps_m_per_s)
        self._inv_v_eps = 1.0 / self.v_eps
        self._c_span = self.c_max - self.c_min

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
        u = abs(v_rel) * self._inv_v_eps
        if u >= 1.0:
            return c
        return c_min + (c - c_min) * (u * u * (3.0 - 2.0 * u))

    def current_for_coefficient(self, c_wheel: float, motion_ratio: float) -> float:
        """Current for a wheel-side coefficient at the instantaneous motion ratio (clamped)."""
        return self.damper.current_for_damper_coefficient(c_wheel / (motion_ratio * motion_ratio))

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

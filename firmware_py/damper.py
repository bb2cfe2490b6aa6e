"""The semi-active damper characteristic, defined once and shared by the controller's inverse map
and the plant's forward model.

The configuration tabulates, per coil current, the damping coefficient *seen at the wheel* at the
nominal motion ratio MR0 (low damper speed). At the damper itself the coefficient is
``c_wheel(I) / MR0²``; at any other instantaneous motion ratio MR the wheel sees
``c_damper(I) · MR²``. Between breakpoints the curve is piecewise linear, so the inverse is exact
and monotone.
"""
from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass

from firmware_py.config import DamperConfig


@dataclass(frozen=True)
class DamperCharacteristic:
    current_A: tuple[float, ...]
    coefficient_wheel_Ns_per_m: tuple[float, ...]
    motion_ratio_nominal: float

    @classmethod
    def from_config(cls, damper: DamperConfig) -> "DamperCharacteristic":
        return cls(tuple(damper.current_A), tuple(damper.coefficient_wheel_Ns_per_m), damper.motion_ratio)

    @property
    def current_min_A(self) -> float:
        return self.current_A[0]

    @property
    def current_max_A(self) -> float:
        return self.current_A[-1]

    @property
    def c_min_wheel(self) -> float:
        return self.coefficient_wheel_Ns_per_m[0]

    @property
    def c_max_wheel(self) -> float:
        return self.coefficient_wheel_Ns_per_m[-1]

    def coefficient_wheel(self, current_A: float) -> float:
        """Wheel-side coefficient at the nominal motion ratio for a delivered current (clamped)."""
        xs, ys = self.current_A, self.coefficient_wheel_Ns_per_m
        if current_A <= xs[0]:
            return ys[0]
        if current_A >= xs[-1]:
            return ys[-1]
        i = bisect_right(xs, current_A) - 1
        return ys[i] + (ys[i + 1] - ys[i]) * (current_A - xs[i]) / (xs[i + 1] - xs[i])

    def coefficient_damper(self, current_A: float) -> float:
        """Coefficient at the damper (force per damper speed)."""
        mr = self.motion_ratio_nominal
        return self.coefficient_wheel(current_A) / (mr * mr)

    def current_for_wheel_coefficient(self, c_wheel: float) -> float:
        """Inverse map at the nominal motion ratio: the current that delivers ``c_wheel``, clamped
        to the damper's range."""
        xs, ys = self.current_A, self.coefficient_wheel_Ns_per_m
        if c_wheel <= ys[0]:
            return xs[0]
        if c_wheel >= ys[-1]:
            return xs[-1]
        i = bisect_right(ys, c_wheel) - 1
        return xs[i] + (xs[i + 1] - xs[i]) * (c_wheel - ys[i]) / (ys[i + 1] - ys[i])

    def current_for_damper_coefficient(self, c_damper: float) -> float:
        mr = self.motion_ratio_nominal
        return self.current_for_wheel_coefficient(c_damper * mr * mr)

    def damper_force(self, current_A: float, damper_velocity_m_per_s: float) -> float:
        """Force of the damper along the strut, opposing its extension velocity (extension +)."""
        return -self.coefficient_damper(current_A) * damper_velocity_m_per_s

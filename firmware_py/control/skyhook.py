"""Skyhook demands: critical damping of the body modes (THEORY §5).

With per-corner wheel rates k_i (the spring at the wheel in series with the tire: the rate the
body sees on its way to the road) and the corner force points (x_i, y_i) in the control frame:

    K_heave = Σ k_i          C_cr,heave = 2 √(K_heave m)
    K_pitch = Σ k_i x_i²     C_cr,pitch = 2 √(K_pitch I_yy)
    K_roll  = Σ k_i y_i²     C_cr,roll  = 2 √(K_roll  I_xx)

For four equal rates, a = b and equal tracks these are THEORY's 4√(k m), 4a√(k I_yy),
4t√(k I_xx); the sums are the generalisation to a ≠ b, unequal front/rear rates and unequal or
moving arms (the roll-axis controller evaluates them with the current arms and inertias).
Demands oppose the absolute body velocities:
F_h = −ζ_h C_cr,heave ż, M_p = −ζ_p C_cr,pitch θ̇, M_r = −ζ_r C_cr,roll φ̇.
"""
from __future__ import annotations

import math


def series_rate(spring_N_per_m: float, tire_N_per_m: float) -> float:
    """Spring and tire in series (per corner, at the wheel)."""
    return spring_N_per_m * tire_N_per_m / (spring_N_per_m + tire_N_per_m)


def critical_wheel(spring_N_per_m: float, tire_N_per_m: float, wheel_mass_kg: float) -> float:
    """Critical damping of one wheel's hop mode against spring and tire (body held still):
    2 √((k + k_t) m_w)."""
    return 2.0 * math.sqrt((spring_N_per_m + tire_N_per_m) * wheel_mass_kg)


def critical_heave(corner_rates, mass_kg: float) -> float:
    return 2.0 * math.sqrt((corner_rates[0] + corner_rates[1] + corner_rates[2] + corner_rates[3]) * mass_kg)


def critical_pitch(corner_rates, arm_x, inertia_yy: float) -> float:
    k = corner_rates
    stiffness = (k[0] * arm_x[0] * arm_x[0] + k[1] * arm_x[1] * arm_x[1]
                 + k[2] * arm_x[2] * arm_x[2] + k[3] * arm_x[3] * arm_x[3])
    return 2.0 * math.sqrt(stiffness * inertia_yy)


def critical_roll(corner_rates, arm_y, inertia_xx: float) -> float:
    k = corner_rates
    stiffness = (k[0] * arm_y[0] * arm_y[0] + k[1] * arm_y[1] * arm_y[1]
                 + k[2] * arm_y[2] * arm_y[2] + k[3] * arm_y[3] * arm_y[3])
    return 2.0 * math.sqrt(stiffness * inertia_xx)

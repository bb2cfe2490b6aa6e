"""The roll-axis (RA) frame of THEORY.md §4, evaluated every controller cycle (100 Hz hot path).

Plain Python floats, no numpy, and no allocation beyond the result: pass ``out=`` to reuse one
``RollAxisFrame`` every cycle (its lists are then updated in place).

- RA x axis: rear roll centre -> front roll centre, projected into the body x-y plane.
- RA z axis: the body z axis; RA y axis = z × x.
- RA origin: the point of that projected line closest to the CG (in x-y), at the roll-axis
  height there (linear between the two roll-centre heights along the line).
- Arms: each corner's force point (tire contact) relative to the RA origin, on the RA x/y axes.
- Effective inertias: the body's diagonal CG inertia turned onto the RA x/y axes, then moved to
  the RA origin by the parallel-axis rule.
All coordinates are body (CG) coordinates, m; the CG is the origin.
"""
from __future__ import annotations

import math
from typing import Sequence

from .linkage import KinematicsError

# Roll centres closer than this in x-y give no direction for the roll axis (1 mm on a 3 m
# wheelbase: only a corrupted input comes near it).
_MIN_AXIS_LENGTH_M = 1e-3


class RollAxisFrame:
    """The RA frame at one instant. Vectors are lists in body (CG) coordinates."""
    __slots__ = ("origin", "ex", "ey", "ez", "arm_x", "arm_y", "inertia_xx", "inertia_yy", "cg_in_ra")

    def __init__(self) -> None:
        self.origin = [0.0, 0.0, 0.0]       # RA origin relative to the CG (m)
        self.ex = [1.0, 0.0, 0.0]           # RA axes as unit vectors (body coordinates)
        self.ey = [0.0, 1.0, 0.0]
        self.ez = [0.0, 0.0, 1.0]
        self.arm_x = [0.0, 0.0, 0.0, 0.0]   # corner force points on the RA x axis (fl fr rl rr, m)
        self.arm_y = [0.0, 0.0, 0.0, 0.0]   # ... on the RA y axis (m)
        self.inertia_xx = 0.0               # roll inertia about the RA x axis (kg m²)
        self.inertia_yy = 0.0               # pitch inertia about the RA y axis through the origin
        self.cg_in_ra = [0.0, 0.0, 0.0]     # the CG in RA coordinates (m)

    def __repr__(self) -> str:
        return (f"RollAxisFrame(origin={self.origin}, ex={self.ex}, ey={self.ey}, arm_x={self.arm_x}, "
                f"arm_y={self.arm_y}, inertia_xx={self.inertia_xx}, inertia_yy={self.inertia_yy})")


def roll_axis_frame(rc_front: Sequence[float], rc_rear: Sequence[float],
                    force_points: Sequence[Sequence[float]], mass: float,
                    inertia_cg_diag: Sequence[float], out: RollAxisFrame | None = None) -> RollAxisFrame:
    """The RA frame from the two roll centres, the four corner force points (fl fr rl rr) and the
    body's mass and diagonal CG inertia (Ixx, Iyy, Izz). Raises ``KinematicsError`` when the roll
    centres coincide in x-y (no roll axis)."""
    frame = RollAxisFrame() if out is None else out
    xr, yr, zr = rc_rear[0], rc_rear[1], rc_rear[2]
    dx, dy = rc_front[0] - xr, rc_front[1] - yr
    length = math.sqrt(dx * dx + dy * dy)
    if not length > _MIN_AXIS_LENGTH_M:  # also catches NaN
        raise KinematicsError(f"roll centres {tuple(rc_front)} and {tuple(rc_rear)} do not define a roll axis")
    exx, exy = dx / length, dy / length
    # Along the projected axis from the rear roll centre to the foot of the CG's perpendicular.
    s = -(xr * exx + yr * exy)
    ox, oy = xr + s * exx, yr + s * exy
    oz = zr + (rc_front[2] - zr) * (s / length)
    eyx, eyy = -exy, exx  # ey = ez × ex with ez = (0, 0, 1)

    origin = frame.origin
    origin[0], origin[1], origin[2] = ox, oy, oz
    ex, ey, ez = frame.ex, frame.ey, frame.ez
    ex[0], ex[1], ex[2] = exx, exy, 0.0
    ey[0], ey[1], ey[2] = eyx, eyy, 0.0
    ez[0], ez[1], ez[2] = 0.0, 0.0, 1.0

    arm_x, arm_y = frame.arm_x, frame.arm_y
    for i in range(4):
        p = force_points[i]
        px, py = p[0] - ox, p[1] - oy
        arm_x[i] = px * exx + py * exy
        arm_y[i] = px * eyx + py * eyy

    # CG (the body origin) in RA coordinates; its x is 0 up to rounding by construction of the origin.
    cg_x = -(ox * exx + oy * exy)
    cg_y = -(ox * eyx + oy * eyy)
    cg_z = -oz
    cg = frame.cg_in_ra
    cg[0], cg[1], cg[2] = cg_x, cg_y, cg_z

    ixx, iyy = inertia_cg_diag[0], inertia_cg_diag[1]
    # e_z components are zero for both axes, so Izz does not enter.
    frame.inertia_xx = exx * exx * ixx + exy * exy * iyy + mass * (cg_y * cg_y + cg_z * cg_z)
    frame.inertia_yy = eyx * eyx * ixx + eyy * eyy * iyy + mass * (cg_x * cg_x + cg_z * cg_z)
    return frame


def velocities_at_ra(frame: RollAxisFrame, zdot_cg: float, p: float, q: float, r: float
                     ) -> tuple[float, float, float]:
    """Body velocities at the RA origin from those at the CG: (ż_RA, φ̇_RA, θ̇_RA).

    ż_RA = ż_CG + (ω × r)_z with r = RA origin - CG, ω = (p, q, r) body rates (rad/s);
    φ̇_RA = ω · e_x,RA; θ̇_RA = ω · e_y,RA (both axes lie in the body x-y plane, so yaw rate r
    does not enter them).
    """
    o, ex, ey = frame.origin, frame.ex, frame.ey
    zdot_ra = zdot_cg + p * o[1] - q * o[0]
    return (zdot_ra, p * ex[0] + q * ex[1] + r * ex[2], p * ey[0] + q * ey[1] + r * ey[2])

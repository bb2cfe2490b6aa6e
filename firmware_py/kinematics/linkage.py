"""Direct kinematics of the double wishbone (THEORY.md §3, steps 1-6).

From one strut deflection to the wheel carrier's pose (SL, LBJ, UBJ, TC) and the instant centre
IC of a corner, and from the two corners of an axle to its roll centre. Plain Python floats: this
runs offline (map building, checks, validation) and in the plant, never in the controller's hot
path, which uses the lookup map (``rcmap``).

The right corner is the exact mirror image of the left one (the geometry is mirror-symmetric),
so it is solved on the left and mirrored: symmetric travel then puts the roll centre on the
centre plane to the last bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from .geometry import AxleGeometry, Point


class KinematicsError(ValueError):
    """A strut length the linkage cannot take (no intersection, or outside the possible stroke)."""


@dataclass(frozen=True, slots=True)
class CornerPose:
    """Positions of one corner's moving points (body/CG coordinates, m)."""
    SL: Point
    LBJ: Point
    UBJ: Point
    TC: Point
    IC: Point


# ------------------------------------------------------------------------------------------
# Vector helpers (3-tuples; no numpy so the same code serves the plant's fixed-step loop)
# ------------------------------------------------------------------------------------------
def _sub(a: Point, b: Point) -> Point:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a: Point, b: Point) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Point, b: Point) -> Point:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a: Point, what: str) -> Point:
    n = math.sqrt(_dot(a, a))
    if n < 1e-12:
        raise KinematicsError(f"degenerate {what}: zero-length direction")
    return (a[0] / n, a[1] / n, a[2] / n)


def _combine(origin: Point, ex: Point, ey: Point, ez: Point, local: Point) -> Point:
    return (origin[0] + local[0] * ex[0] + local[1] * ey[0] + local[2] * ez[0],
            origin[1] + local[0] * ex[1] + local[1] * ey[1] + local[2] * ez[1],
            origin[2] + local[0] * ex[2] + local[1] * ey[2] + local[2] * ez[2])


def _to_local(origin: Point, ex: Point, ey: Point, ez: Point, p: Point) -> Point:
    d = _sub(p, origin)
    return (_dot(d, ex), _dot(d, ey), _dot(d, ez))


def _mirror(p: Point) -> Point:
    return (p[0], -p[1], p[2])


# ------------------------------------------------------------------------------------------
# Three-sphere intersection
# ------------------------------------------------------------------------------------------
# A negative squared height this small relative to r1² is rounding at a tangency, not a miss.
_TANGENT_TOLERANCE = 1e-12


def sphere_frame(c1: Point, c2: Point, c3: Point) -> tuple[Point, Point, Point]:
    """Orthonormal frame of three sphere centres: ex along c1->c2, ey towards c3 in their plane."""
    ex = _unit(_sub(c2, c1), "sphere centres c1, c2 (coincident)")
    d13 = _sub(c3, c1)
    i = _dot(ex, d13)
    ey = _unit((d13[0] - i * ex[0], d13[1] - i * ex[1], d13[2] - i * ex[2]),
               "sphere centres (collinear)")
    return ex, ey, _cross(ex, ey)


def intersect_three_spheres(c1: Point, r1: float, c2: Point, r2: float, c3: Point, r3: float,
                            branch: float, what: str) -> Point:
    """The point at distances r1, r2, r3 from c1, c2, c3 on the ``branch`` side (+1/-1 along ex × ey).

    The two solutions are mirror images about the plane of the centres; ``branch`` picks one.
    No intersection raises ``KinematicsError`` naming ``what``.
    """
    ex, ey, ez = sphere_frame(c1, c2, c3)
    d = math.dist(c1, c2)
    d13 = _sub(c3, c1)
    i = _dot(ex, d13)
    j = _dot(ey, d13)
    x = (r1 * r1 - r2 * r2 + d * d) / (2.0 * d)
    y = (r1 * r1 - r3 * r3 + i * i + j * j) / (2.0 * j) - i * x / j
    h2 = r1 * r1 - x * x - y * y
    if h2 < 0.0:
        if h2 < -_TANGENT_TOLERANCE * r1 * r1:
            raise KinematicsError(f"{what}: the three spheres do not intersect, the links cannot "
                                  f"close the loop (imaginary height {math.sqrt(-h2) * 1e3:.3f} mm)")
        h2 = 0.0
    return _combine(c1, ex, ey, ez, (x, y, branch * math.sqrt(h2)))


def _branch_of(c1: Point, c2: Point, c3: Point, p: Point) -> float:
    """Which of the two intersections ``p`` is (+1 or -1), from its side of the centres' plane."""
    _, _, ez = sphere_frame(c1, c2, c3)
    return 1.0 if _dot(_sub(p, c1), ez) >= 0.0 else -1.0


# ------------------------------------------------------------------------------------------
# Prepared (design-derived) constants per axle
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class _Prepared:
    r_sl_lf: float
    r_sl_lr: float
    branch_sl: float
    lower_axis: Point          # unit LR -> LF
    lbj_in_lower: Point        # LBJ in the lower wishbone frame (origin LR)
    r_kingpin: float
    r_ubj_uf: float
    r_ubj_ur: float
    branch_ubj: float
    tc_in_carrier: Point       # TC in the wheel carrier frame (origin LBJ)


def _lower_frame(axle: AxleGeometry, axis: Point, sl: Point) -> tuple[Point, Point, Point]:
    """Lower wishbone frame (§3 step 2): x along LR->LF, SL in its x-y plane."""
    d = _sub(sl, axle.LR)
    along = _dot(d, axis)
    ey = _unit((d[0] - along * axis[0], d[1] - along * axis[1], d[2] - along * axis[2]),
               "lower wishbone (SL on the pivot axis)")
    return axis, ey, _cross(axis, ey)


_BODY_X = (1.0, 0.0, 0.0)


def _carrier_frame(lbj: Point, ubj: Point) -> tuple[Point, Point, Point]:
    """Wheel carrier frame (§3 step 4): x along UBJ->LBJ, y in the body y-z plane towards the wheel.

    y = body-x × x is perpendicular to both the kingpin and the body x axis, so the carrier keeps
    its heading (no steer, caster change neglected [T]); for the left corner it points to +y.
    """
    ex = _unit(_sub(lbj, ubj), "kingpin (UBJ = LBJ)")
    ey = _unit(_cross(_BODY_X, ex), "kingpin parallel to the body x axis")
    return ex, ey, _cross(ex, ey)


@lru_cache(maxsize=64)
def _prepare(axle: AxleGeometry) -> _Prepared:
    axis = _unit(_sub(axle.LF, axle.LR), "lower wishbone pivot axis (LF = LR)")
    lower = _lower_frame(axle, axis, axle.SL)
    carrier = _carrier_frame(axle.LBJ, axle.UBJ)
    tc_in_carrier = _to_local(axle.LBJ, *carrier, axle.TC)
    return _Prepared(
        r_sl_lf=math.dist(axle.SL, axle.LF),
        r_sl_lr=math.dist(axle.SL, axle.LR),
        branch_sl=_branch_of(axle.LF, axle.LR, axle.SU, axle.SL),
        lower_axis=axis,
        lbj_in_lower=_to_local(axle.LR, *lower, axle.LBJ),
        r_kingpin=math.dist(axle.LBJ, axle.UBJ),
        r_ubj_uf=math.dist(axle.UBJ, axle.UF),
        r_ubj_ur=math.dist(axle.UBJ, axle.UR),
        branch_ubj=_branch_of(axle.LBJ, axle.UF, axle.UR, axle.UBJ),
        tc_in_carrier=tc_in_carrier,
    )


@lru_cache(maxsize=64)
def _tc_z_design(axle: AxleGeometry) -> float:
    # Travel is zero where the strut sensor reads zero (the design strut length), by definition.
    return _solve_left(axle, 0.0).TC[2]


# ------------------------------------------------------------------------------------------
# Direct kinematics
# ------------------------------------------------------------------------------------------
def _line_intersection_yz(p1: Point, p2: Point, q1: Point, q2: Point, what: str) -> tuple[float, float]:
    """Intersection (y, z) of line p1-p2 with line q1-q2, both projected on the body y-z plane."""
    dpy, dpz = p2[1] - p1[1], p2[2] - p1[2]
    dqy, dqz = q2[1] - q1[1], q2[2] - q1[2]
    det = dqy * dpz - dpy * dqz
    scale = math.hypot(dpy, dpz) * math.hypot(dqy, dqz)
    if abs(det) <= 1e-12 * scale:
        raise KinematicsError(f"{what}: the lines are parallel (intersection at infinity)")
    ry, rz = q1[1] - p1[1], q1[2] - p1[2]
    s = (dqy * rz - ry * dqz) / det
    return p1[1] + s * dpy, p1[2] + s * dpz


def _point_on_axis_at_x(a: Point, b: Point, x: float) -> Point:
    s = (x - b[0]) / (a[0] - b[0])
    return (b[0] + s * (a[0] - b[0]), b[1] + s * (a[1] - b[1]), b[2] + s * (a[2] - b[2]))


def _solve_left(axle: AxleGeometry, strut_defl_m: float) -> CornerPose:
    prep = _prepare(axle)
    strut_length = axle.design_strut_length_m - strut_defl_m
    # Step 1: SL from its fixed distances to LF, LR (rigid wishbone) and SU (the strut length).
    sl = intersect_three_spheres(axle.LF, prep.r_sl_lf, axle.LR, prep.r_sl_lr, axle.SU, strut_length,
                                 prep.branch_sl, "strut lower joint SL")
    # Step 2: LBJ is fixed in the lower wishbone frame.
    lbj = _combine(axle.LR, *_lower_frame(axle, prep.lower_axis, sl), prep.lbj_in_lower)
    # Step 3: UBJ from the kingpin length and the upper wishbone.
    ubj = intersect_three_spheres(lbj, prep.r_kingpin, axle.UF, prep.r_ubj_uf, axle.UR, prep.r_ubj_ur,
                                  prep.branch_ubj, "upper ball joint UBJ")
    # Step 4: TC is fixed in the wheel carrier frame.
    tc = _combine(lbj, *_carrier_frame(lbj, ubj), prep.tc_in_carrier)
    # Step 5: instant centre, in the transverse plane at TC's x.
    ld = _point_on_axis_at_x(axle.LF, axle.LR, lbj[0])
    ud = _point_on_axis_at_x(axle.UF, axle.UR, ubj[0])
    ic_y, ic_z = _line_intersection_yz(lbj, ld, ubj, ud, "instant centre (wishbone lines)")
    return CornerPose(SL=sl, LBJ=lbj, UBJ=ubj, TC=tc, IC=(tc[0], ic_y, ic_z))


def _check_deflection(axle: AxleGeometry, strut_defl_m: float) -> None:
    if not math.isfinite(strut_defl_m):
        raise KinematicsError(f"strut deflection {strut_defl_m!r} is not a finite number")
    lo, hi = axle.deflection_min_m, axle.deflection_max_m
    if not lo <= strut_defl_m <= hi:
        raise KinematicsError(
            f"strut deflection {strut_defl_m * 1e3:.2f} mm is outside the possible stroke "
            f"[{lo * 1e3:.1f}, {hi * 1e3:.1f}] mm (free stroke plus end-stop margin)")


def solve_corner(axle: AxleGeometry, strut_defl_m: float, side: int) -> CornerPose:
    """Pose of one corner at a strut deflection (compression +, m); ``side`` +1 left, -1 right."""
    if side not in (1, -1):
        raise ValueError(f"side must be +1 (left) or -1 (right), not {side!r}")
    _check_deflection(axle, strut_defl_m)
    pose = _solve_left(axle, strut_defl_m)
    if side == 1:
        return pose
    return CornerPose(SL=_mirror(pose.SL), LBJ=_mirror(pose.LBJ), UBJ=_mirror(pose.UBJ),
                      TC=_mirror(pose.TC), IC=_mirror(pose.IC))


def roll_centre(left: CornerPose, right: CornerPose) -> Point:
    """Roll centre of an axle (§3 step 6): where the lines IC-TC of both corners meet (y-z plane).

    Its x is on the line joining the two tire contacts in the x-y plane, at the roll centre's y.
    """
    y, z = _line_intersection_yz(left.TC, left.IC, right.TC, right.IC, "roll centre (IC-TC lines)")
    tl, tr = left.TC, right.TC
    x = tl[0] + (y - tl[1]) * (tr[0] - tl[0]) / (tr[1] - tl[1])
    return (x, y, z)


def wheel_travel(axle: AxleGeometry, strut_defl_m: float) -> float:
    """Vertical travel of the tire contact relative to the body (bump +, m; 0 at design)."""
    _check_deflection(axle, strut_defl_m)
    return _solve_left(axle, strut_defl_m).TC[2] - _tc_z_design(axle)


# Central-difference step for the motion ratio: truncation ~h²·f''' (< 1e-9 relative for this
# linkage) stays well above the rounding of ~1e-16/h.
_DIFF_STEP_M = 1e-5


def motion_ratio(axle: AxleGeometry, strut_defl_m: float) -> float:
    """Strut travel per wheel travel, d(deflection)/d(wheel travel), at a strut deflection."""
    _check_deflection(axle, strut_defl_m)
    h = _DIFF_STEP_M
    dz = _solve_left(axle, strut_defl_m + h).TC[2] - _solve_left(axle, strut_defl_m - h).TC[2]
    if dz <= 0.0:
        raise KinematicsError(f"at strut deflection {strut_defl_m * 1e3:.2f} mm the wheel does not rise "
                              "when the strut compresses (linkage folded over)")
    return 2.0 * h / dz


def strut_deflection_for_travel(axle: AxleGeometry, wheel_travel_m: float, tol_m: float = 1e-12) -> float:
    """Inverse of ``wheel_travel``: the strut deflection giving a wheel travel (Newton, m)."""
    lo, hi = axle.deflection_min_m, axle.deflection_max_m
    travel_lo, travel_hi = wheel_travel(axle, lo), wheel_travel(axle, hi)
    if not travel_lo <= wheel_travel_m <= travel_hi:
        raise KinematicsError(f"wheel travel {wheel_travel_m * 1e3:.2f} mm is outside the possible range "
                              f"[{travel_lo * 1e3:.1f}, {travel_hi * 1e3:.1f}] mm")
    defl = wheel_travel_m * motion_ratio(axle, 0.0)
    for _ in range(50):
        defl = min(max(defl, lo), hi)
        error = wheel_travel(axle, defl) - wheel_travel_m
        if abs(error) <= tol_m:
            return defl
        defl -= error * motion_ratio(axle, defl)
    raise KinematicsError(f"no convergence inverting wheel travel {wheel_travel_m!r} m")

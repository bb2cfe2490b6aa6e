"""Double-wishbone suspension geometry: the ``[geometry]`` configuration section.

Every point is in body (CG) coordinates, metres, ISO 8855 (x forward, y left, z up, origin at
the centre of gravity), and describes the LEFT corner of an axle at the design position (static
load, strut deflection 0). The right corner is its mirror image (y -> -y). Names follow
THEORY.md §1: LF/LR lower wishbone body pivots, UF/UR upper wishbone body pivots, SU strut top,
SL strut lower joint on the lower wishbone, LBJ/UBJ lower/upper ball joints on the wheel carrier,
TC tire contact point.

Strut deflection is compression positive, measured from the design length; the free stroke is the
deflection to the bump stop (``free_stroke_bump_m``) and to the rebound stop
(``free_stroke_rebound_m``). ``stroke_margin_m`` is how far past either stop the elastomer end
stops let the strut go; the kinematics are solved (and the lookup map sampled) over the free
stroke widened by that margin, and a deflection outside it is physically impossible.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from dataclasses import dataclass

from firmware_py.schema import ConfigError, spec

Point = tuple[float, float, float]

# Points lie within a few metres of the CG for any road vehicle.
_POINT_LIMIT_M = 10.0
# Two hard points closer than this are the same joint: a link of (near) zero length.
MIN_LINK_LENGTH_M = 0.01
# The design points must be reproduced by the solver at zero deflection to this accuracy; a larger
# residual means the stated points are not one rigid configuration of the linkage.
DESIGN_TOLERANCE_M = 1e-6
# The strut length given in the file must match |SU - SL| to this accuracy (0.1 mm: what a
# drawing states; far below anything the kinematics resolve).
STRUT_LENGTH_TOLERANCE_M = 1e-4
# Sample count along the extended stroke for the solvability check of validate().
_STROKE_SAMPLES = 41
# Accepted range of the motion ratio anywhere along the stroke: outside it the strut is nearly
# perpendicular to the wheel's path (ratio -> 0) or the linkage is folding over.
MOTION_RATIO_RANGE = (0.2, 2.0)


def _point(doc: str) -> Point:
    return spec(-_POINT_LIMIT_M, _POINT_LIMIT_M, length=3, doc=doc)


@dataclass(frozen=True)
class AxleGeometry:
    """One axle's left-corner hard points (CG coordinates, m) and strut data."""
    LF: Point = _point("lower wishbone, front body pivot")
    LR: Point = _point("lower wishbone, rear body pivot")
    UF: Point = _point("upper wishbone, front body pivot")
    UR: Point = _point("upper wishbone, rear body pivot")
    SU: Point = _point("strut top mount on the body")
    SL: Point = _point("strut lower joint on the lower wishbone, design position")
    LBJ: Point = _point("lower ball joint on the wheel carrier, design position")
    UBJ: Point = _point("upper ball joint on the wheel carrier, design position")
    TC: Point = _point("tire contact point, design position")
    design_strut_length_m: float = spec(0.05, 5.0, doc="|SU - SL| at the design position")
    free_stroke_bump_m: float = spec(0.005, 1.0, doc="strut compression from design to the bump stop")
    free_stroke_rebound_m: float = spec(0.005, 1.0, doc="strut extension from design to the rebound stop")
    stroke_margin_m: float = spec(0.0, 0.2, doc="end-stop compression beyond the free stroke")
    tire_radius_m: float = spec(0.1, 2.0, doc="loaded tire radius, wheel centre above TC")

    @property
    def deflection_min_m(self) -> float:
        """Most negative (rebound) strut deflection that is still kinematically possible."""
        return -(self.free_stroke_rebound_m + self.stroke_margin_m)

    @property
    def deflection_max_m(self) -> float:
        """Largest (bump) strut deflection that is still kinematically possible."""
        return self.free_stroke_bump_m + self.stroke_margin_m

    @property
    def wheel_centre(self) -> Point:
        """Wheel centre at the design position (above TC by the tire radius)."""
        return (self.TC[0], self.TC[1], self.TC[2] + self.tire_radius_m)

    def check(self, prefix: str) -> None:
        """Raise ConfigError (naming ``prefix.KEY``) when this geometry cannot be a working linkage."""
        problem = _axle_problem(self, prefix)
        if problem is not None:
            raise ConfigError(problem.key, problem.value, problem.allowed)


@dataclass(frozen=True)
class GeometryConfig:
    """``[geometry]``: the front and rear axle (left corners; right corners mirrored)."""
    front: AxleGeometry = spec(doc="front axle, left corner")
    rear: AxleGeometry = spec(doc="rear axle, left corner")

    def validate(self) -> None:
        self.front.check("geometry.front")
        self.rear.check("geometry.rear")
        if self.front.TC[0] <= self.rear.TC[0]:
            raise ConfigError("geometry.front.TC", list(self.front.TC),
                              f"front tire contact must be ahead of the rear one (x > {self.rear.TC[0]})")


def geometry_hash(geometry: GeometryConfig) -> str:
    """sha256 of the geometry's values (canonical JSON): the identity a lookup map is built for."""
    plain = dataclasses.asdict(geometry)
    text = json.dumps(plain, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _distance(a: Point, b: Point) -> float:
    return math.dist(a, b)


@functools.lru_cache(maxsize=64)
def _axle_problem(axle: AxleGeometry, prefix: str) -> ConfigError | None:
    """The linkage check's verdict, remembered per (frozen, hashable) axle: it runs the linkage
    solver over the whole stroke (~10 ms), and every configuration load checks the same axles."""
    try:
        _check_axle(axle, prefix)
    except ConfigError as exc:
        return exc
    return None


def _check_axle(axle: AxleGeometry, prefix: str) -> None:
    # Imported here: linkage imports this module for the dataclasses.
    from .linkage import KinematicsError, motion_ratio, solve_corner  # noqa: PLC0415

    links = (("LR", "LF", "lower wishbone pivot axis"), ("UR", "UF", "upper wishbone pivot axis"),
             ("SL", "SU", "strut"), ("UBJ", "LBJ", "kingpin"), ("LBJ", "LF", "lower wishbone front arm"),
             ("LBJ", "LR", "lower wishbone rear arm"), ("UBJ", "UF", "upper wishbone front arm"),
             ("UBJ", "UR", "upper wishbone rear arm"), ("SL", "LF", "lower wishbone to strut joint"),
             ("SL", "LR", "lower wishbone to strut joint"))
    for a, b, what in links:
        length = _distance(getattr(axle, a), getattr(axle, b))
        if length < MIN_LINK_LENGTH_M:
            raise ConfigError(f"{prefix}.{a}", list(getattr(axle, a)),
                              f"{what} {a}-{b} has length {length:.4g} m (< {MIN_LINK_LENGTH_M} m)")
    for axis_a, axis_b in (("LF", "LR"), ("UF", "UR")):
        dx = getattr(axle, axis_a)[0] - getattr(axle, axis_b)[0]
        if dx <= MIN_LINK_LENGTH_M:
            raise ConfigError(f"{prefix}.{axis_a}", list(getattr(axle, axis_a)),
                              f"pivot {axis_a} must lie ahead of {axis_b} by more than {MIN_LINK_LENGTH_M} m "
                              f"(the instant-centre construction needs a longitudinal pivot axis; dx = {dx:.4g} m)")
    for name in ("SL", "LBJ", "UBJ", "TC"):
        if getattr(axle, name)[1] <= 0.0:
            raise ConfigError(f"{prefix}.{name}", list(getattr(axle, name)),
                              "must have y > 0: the geometry describes the left corner")
    strut = _distance(axle.SU, axle.SL)
    if abs(strut - axle.design_strut_length_m) > STRUT_LENGTH_TOLERANCE_M:
        raise ConfigError(f"{prefix}.design_strut_length_m", axle.design_strut_length_m,
                          f"must equal |SU - SL| = {strut:.6f} m at the design position "
                          f"(within {STRUT_LENGTH_TOLERANCE_M} m)")
    if axle.free_stroke_bump_m + axle.stroke_margin_m >= axle.design_strut_length_m - MIN_LINK_LENGTH_M:
        raise ConfigError(f"{prefix}.free_stroke_bump_m", axle.free_stroke_bump_m,
                          f"bump stroke plus margin must leave a strut longer than {MIN_LINK_LENGTH_M} m "
                          f"(design length {axle.design_strut_length_m} m)")
    if not axle.TC[2] < axle.LBJ[2] < axle.TC[2] + 2.0 * axle.tire_radius_m:
        raise ConfigError(f"{prefix}.LBJ", list(axle.LBJ),
                          f"the lower ball joint must sit inside the wheel, between TC z = {axle.TC[2]} m "
                          f"and the tire top z = {axle.TC[2] + 2.0 * axle.tire_radius_m} m")
    if not axle.LBJ[2] < axle.UBJ[2] < axle.TC[2] + 2.0 * axle.tire_radius_m:
        raise ConfigError(f"{prefix}.UBJ", list(axle.UBJ),
                          "the upper ball joint must sit above the lower one and inside the wheel")

    try:
        design = solve_corner(axle, 0.0, +1)
    except KinematicsError as exc:
        raise ConfigError(f"{prefix}.SU", list(axle.SU), f"design position not solvable: {exc}") from None
    for name in ("SL", "LBJ", "UBJ", "TC"):
        error = _distance(getattr(design, name), getattr(axle, name))
        if error > DESIGN_TOLERANCE_M:
            raise ConfigError(f"{prefix}.{name}", list(getattr(axle, name)),
                              f"not reproduced by the linkage at the design strut length (off by {error:.3g} m)")

    lo, hi = axle.deflection_min_m, axle.deflection_max_m
    lo_mr, hi_mr = MOTION_RATIO_RANGE
    for k in range(_STROKE_SAMPLES):
        defl = lo + (hi - lo) * k / (_STROKE_SAMPLES - 1)
        try:
            solve_corner(axle, defl, +1)
            ratio = motion_ratio(axle, defl)
        except KinematicsError as exc:
            key = "free_stroke_bump_m" if defl > 0 else "free_stroke_rebound_m"
            raise ConfigError(f"{prefix}.{key}", getattr(axle, key),
                              f"the strut cannot reach deflection {defl * 1e3:.1f} mm (free stroke plus "
                              f"stroke_margin_m): {exc}") from None
        if not lo_mr <= ratio <= hi_mr:
            raise ConfigError(f"{prefix}.SL", list(axle.SL),
                              f"motion ratio {ratio:.3f} at deflection {defl * 1e3:.1f} mm is outside "
                              f"{MOTION_RATIO_RANGE}: the strut does not follow the wheel")

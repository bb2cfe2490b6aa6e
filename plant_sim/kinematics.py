"""The plant's own double-wishbone kinematics: closed form per corner, vectorised over strokes.

Each wishbone is a rigid body turning about its body pivot axis, so a point of it moves on a
circle: P(a) = C + r (cos a u + sin a v), C the point's foot on the axis, (u, v) an orthonormal
pair normal to the axis with u towards the design position (a = 0 at design). Loop closure is
then one trigonometric equation per wishbone, solved in closed form:

* lower wishbone: |SU - SL(a)| = strut length  ->  A cos a + B sin a = c, with
  A = r d.u, B = r d.v, c = (|d|^2 + r^2 - L^2) / 2 (d = SU - C):
  a = atan2(B, A) - sign * acos(c / hypot(A, B)), the sign picked so a = 0 at design;
* upper wishbone: |UBJ(b) - LBJ(a)| = kingpin length, the same equation about the upper axis;
* wheel carrier: rigid on the kingpin UBJ -> LBJ, without steer (its lateral axis stays normal to
  the body x axis); the tire contact TC is fixed in it.

The instant centre IC (front view, in the transverse plane at TC's x) is the velocity pole of the
carrier: the intersection of the normals to the projected velocities of LBJ and UBJ (each turns
about its wishbone axis, velocity = axis x (P - C)), Aronhold-Kennedy. The roll centre is where
the lines TC-IC of the two corners of an axle meet (its x on the line joining the contacts).

Nothing here is shared with the controller: the cross-check against its roll-centre map is a test
(tests/test_plant_kinematics_crosscheck.py). Everything is numpy over arrays of deflections;
``axle`` is a ``plant_sim.params.Axle``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class LinkageError(ValueError):
    """A strut length the linkage cannot reach."""


@dataclass(frozen=True)
class CornerPoses:
    """Left-corner positions over an array of strut deflections (n, 3 each; IC: (n, 3) at TC's x)."""
    deflection_m: np.ndarray
    SL: np.ndarray
    LBJ: np.ndarray
    UBJ: np.ndarray
    TC: np.ndarray
    IC: np.ndarray


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass(frozen=True)
class _Circle:
    """A point of a rigid arm turning about the axis (origin o, unit e)."""
    e: np.ndarray
    centre: np.ndarray
    u: np.ndarray
    v: np.ndarray
    radius: float

    @classmethod
    def of(cls, axis_a, axis_b, point) -> "_Circle":
        a, b, p = (np.asarray(x, float) for x in (axis_a, axis_b, point))
        e = _unit(a - b)
        centre = b + np.dot(p - b, e) * e
        radial = p - centre
        radius = float(np.linalg.norm(radial))
        u = radial / radius
        return cls(e, centre, u, np.cross(e, u), radius)

    def at(self, angle: np.ndarray) -> np.ndarray:
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        return self.centre + self.radius * (c * self.u + s * self.v)

    def angle_at_distance(self, target: np.ndarray, distance: np.ndarray, what: str) -> np.ndarray:
        """Angle(s) where the point is ``distance`` from ``target`` ((n, 3) or (3,)), on the
        branch through angle 0 when target and distance are the design ones."""
        d = np.broadcast_to(np.asarray(target, float) - self.centre, (len(distance), 3))
        A = self.radius * (d @ self.u)
        B = self.radius * (d @ self.v)
        c = 0.5 * (np.einsum("ij,ij->i", d, d) + self.radius ** 2 - distance ** 2)
        rho = np.hypot(A, B)
        ratio = c / rho
        if np.any(np.abs(ratio) > 1.0):
            raise LinkageError(f"{what}: the links cannot close the loop at some strut length")
        return np.arctan2(B, A), np.arccos(ratio)


def _pick_branch(phi: np.ndarray, gamma: np.ndarray, phi0: float, gamma0: float) -> np.ndarray:
    """a = phi - sign gamma with the sign for which the design solution is 0."""
    sign = 1.0 if abs(np.angle(np.exp(1j * (phi0 - gamma0)))) <= abs(np.angle(np.exp(1j * (phi0 + gamma0)))) else -1.0
    return phi - sign * gamma


def _carrier_frame(lbj: np.ndarray, ubj: np.ndarray):
    ex = _unit(lbj - ubj)
    ey = _unit(np.cross(np.array([1.0, 0.0, 0.0]), ex))
    return ex, ey, np.cross(ex, ey)


def _normal_2d(point: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line through point normal to velocity, in the y-z plane: (origin (n, 2), direction (n, 2))."""
    return point[:, 1:], np.stack([-velocity[:, 2], velocity[:, 1]], axis=1)


def _intersect_2d(p, dp, q, dq) -> np.ndarray:
    det = dp[:, 0] * dq[:, 1] - dp[:, 1] * dq[:, 0]
    if np.any(np.abs(det) < 1e-12):
        raise LinkageError("parallel lines: the instant centre is at infinity")
    r = q - p
    s = (r[:, 0] * dq[:, 1] - r[:, 1] * dq[:, 0]) / det
    return p + s[:, None] * dp


def solve(axle, deflection_m) -> CornerPoses:
    """Left-corner poses at strut deflections (compression +, m; array-like)."""
    defl = np.atleast_1d(np.asarray(deflection_m, float))
    if np.any(defl < axle.deflection_min_m - 1e-12) or np.any(defl > axle.deflection_max_m + 1e-12):
        raise LinkageError(f"strut deflection outside the possible stroke [{axle.deflection_min_m}, "
                           f"{axle.deflection_max_m}] m")
    lower = _Circle.of(axle.LF, axle.LR, axle.SL)
    lbj_arm = _Circle.of(axle.LF, axle.LR, axle.LBJ)
    upper = _Circle.of(axle.UF, axle.UR, axle.UBJ)
    su = np.asarray(axle.SU, float)
    design_length = float(np.linalg.norm(su - np.asarray(axle.SL, float)))
    kingpin = float(np.linalg.norm(np.asarray(axle.UBJ, float) - np.asarray(axle.LBJ, float)))
    # Lower wishbone angle from the strut length (SL and LBJ share the wishbone's angle).
    phi0, gamma0 = lower.angle_at_distance(su, np.array([design_length]), "strut lower joint")
    phi, gamma = lower.angle_at_distance(su, design_length - defl, "strut lower joint")
    a = _pick_branch(phi, gamma, float(phi0[0]), float(gamma0[0]))
    # LBJ turns with SL: one rigid wishbone, one angle about the common axis.
    sl = lower.at(a)
    lbj = lbj_arm.at(a)
    # Upper wishbone angle from the kingpin length.
    phi0, gamma0 = upper.angle_at_distance(np.asarray(axle.LBJ, float), np.array([kingpin]), "upper ball joint")
    phi, gamma = upper.angle_at_distance(lbj, np.full(len(defl), kingpin), "upper ball joint")
    b = _pick_branch(phi, gamma, float(phi0[0]), float(gamma0[0]))
    ubj = upper.at(b)
    # Carrier: TC fixed in the kingpin frame.
    e0 = _carrier_frame(np.asarray(axle.LBJ, float)[None], np.asarray(axle.UBJ, float)[None])
    local = np.array([float(np.dot(np.asarray(axle.TC, float) - np.asarray(axle.LBJ, float), e[0])) for e in e0])
    ex, ey, ez = _carrier_frame(lbj, ubj)
    tc = lbj + local[0] * ex + local[1] * ey + local[2] * ez
    # Velocity pole: LBJ and UBJ turn about their wishbone axes.
    v_lbj = np.cross(lower.e, lbj - lower.centre)
    v_ubj = np.cross(upper.e, ubj - upper.centre)
    ic_yz = _intersect_2d(*_normal_2d(lbj, v_lbj), *_normal_2d(ubj, v_ubj))
    ic = np.column_stack([tc[:, 0], ic_yz])
    return CornerPoses(defl, sl, lbj, ubj, tc, ic)


def wheel_travel(axle, deflection_m) -> np.ndarray:
    """Tire-contact height change relative to the body (bump +, m; 0 at design)."""
    design = solve(axle, [0.0]).TC[0, 2]
    return solve(axle, deflection_m).TC[:, 2] - design


def roll_centre(tc_left, ic_left, tc_right, ic_right) -> np.ndarray:
    """Roll centre(s) (n, 3) where the lines TC-IC of the left and right corners meet (y-z plane),
    x on the line joining the two contacts."""
    tl, il, tr, ir = (np.atleast_2d(np.asarray(x, float)) for x in (tc_left, ic_left, tc_right, ic_right))
    yz = _intersect_2d(tl[:, 1:], il[:, 1:] - tl[:, 1:], tr[:, 1:], ir[:, 1:] - tr[:, 1:])
    x = tl[:, 0] + (yz[:, 0] - tl[:, 1]) * (tr[:, 0] - tl[:, 0]) / (tr[:, 1] - tl[:, 1])
    return np.column_stack([x, yz])


def mirrored(points: np.ndarray) -> np.ndarray:
    """The right corner's points from the left's (y -> -y)."""
    out = np.array(points, float)
    out[..., 1] = -out[..., 1]
    return out

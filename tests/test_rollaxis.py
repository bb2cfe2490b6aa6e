"""The roll-axis frame (THEORY.md §4) against the lumped model and direct numpy computations."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.kinematics.linkage import KinematicsError, roll_centre, solve_corner
from firmware_py.kinematics.rollaxis import RollAxisFrame, roll_axis_frame, velocities_at_ra

CFG = load_config()
V = CFG.vehicle
INERTIA = (V.inertia_xx_kg_m2, V.inertia_yy_kg_m2, V.inertia_zz_kg_m2)


def kinematic_inputs(d_fl, d_fr, d_rl, d_rr):
    g = CFG.geometry
    poses = [solve_corner(g.front, d_fl, 1), solve_corner(g.front, d_fr, -1),
             solve_corner(g.rear, d_rl, 1), solve_corner(g.rear, d_rr, -1)]
    return roll_centre(poses[0], poses[1]), roll_centre(poses[2], poses[3]), [p.TC for p in poses]


def test_at_design_the_frame_reduces_to_the_lumped_arms_at_roll_axis_height():
    rc_f, rc_r, tcs = kinematic_inputs(0.0, 0.0, 0.0, 0.0)
    frame = roll_axis_frame(rc_f, rc_r, tcs, V.mass_body_kg, INERTIA)
    a, b, t = V.cg_to_front_axle_m, V.cg_to_rear_axle_m, CFG.geometry.front.TC[1]
    # 1e-9: the design strut length is stated to 1e-10 m in the configuration.
    assert frame.arm_x == pytest.approx([a, a, -b, -b], abs=1e-9)
    assert frame.arm_y == pytest.approx([t, -t, t, -t], abs=1e-9)
    assert frame.ex == pytest.approx([1.0, 0.0, 0.0], abs=1e-15)
    assert frame.ey == pytest.approx([0.0, 1.0, 0.0], abs=1e-15)
    # Roll-axis height at the CG's x: linear between the rear (x = -b) and front (x = a) centres.
    z_axis = rc_r[2] + (rc_f[2] - rc_r[2]) * b / (a + b)
    assert frame.origin == pytest.approx([0.0, 0.0, z_axis], abs=1e-12)
    m = V.mass_body_kg
    assert frame.inertia_xx == pytest.approx(INERTIA[0] + m * z_axis ** 2, rel=1e-12)
    assert frame.inertia_yy == pytest.approx(INERTIA[1] + m * z_axis ** 2, rel=1e-12)


@pytest.mark.parametrize("d_front, d_rear", [(0.1, -0.05), (-0.12, 0.12), (0.03, 0.03)])
def test_equal_travel_per_axle_gives_longitudinal_axis_and_contact_point_arms(d_front, d_rear):
    rc_f, rc_r, tcs = kinematic_inputs(d_front, d_front, d_rear, d_rear)
    frame = roll_axis_frame(rc_f, rc_r, tcs, V.mass_body_kg, INERTIA)
    assert frame.ex == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    assert frame.arm_x == pytest.approx([p[0] for p in tcs], abs=1e-12)
    assert frame.arm_y == pytest.approx([p[1] for p in tcs], abs=1e-12)
    # Left and right arms are mirror images: the lumped ±t, moved by the tire's scrub.
    assert frame.arm_y[0] == pytest.approx(-frame.arm_y[1], abs=1e-12)
    assert frame.arm_y[2] == pytest.approx(-frame.arm_y[3], abs=1e-12)


def random_inputs(rng):
    rc_f = (1.5 + rng.uniform(-0.05, 0.05), rng.uniform(-0.3, 0.3), rng.uniform(-1.1, -0.7))
    rc_r = (-1.5 + rng.uniform(-0.05, 0.05), rng.uniform(-0.3, 0.3), rng.uniform(-1.1, -0.7))
    tcs = [(sx * 1.5 + rng.uniform(-0.02, 0.02), sy * 1.2 + rng.uniform(-0.05, 0.05), -1.3 + rng.uniform(-0.2, 0.2))
           for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
    inertia = tuple(rng.uniform(1000.0, 50000.0, size=3))
    return rc_f, rc_r, tcs, rng.uniform(1000.0, 20000.0), inertia


def test_effective_inertias_agree_with_tensor_rotation_and_parallel_axis():
    rng = np.random.default_rng(11)
    for _ in range(100):
        rc_f, rc_r, tcs, mass, inertia = random_inputs(rng)
        frame = roll_axis_frame(rc_f, rc_r, tcs, mass, inertia)
        rot = np.array([frame.ex, frame.ey, frame.ez])           # rows: RA axes in body coordinates
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        tensor_ra = rot @ np.diag(inertia) @ rot.T              # about the CG, RA axes
        d = rot @ (np.zeros(3) - np.array(frame.origin))        # CG relative to RA origin, RA axes
        tensor_origin = tensor_ra + mass * (d @ d * np.eye(3) - np.outer(d, d))
        assert frame.inertia_xx == pytest.approx(tensor_origin[0, 0], rel=1e-12)
        assert frame.inertia_yy == pytest.approx(tensor_origin[1, 1], rel=1e-12)
        np.testing.assert_allclose(frame.cg_in_ra, d, atol=1e-12)


def test_origin_is_on_the_projected_axis_closest_to_the_cg_at_axis_height():
    rng = np.random.default_rng(5)
    for _ in range(100):
        rc_f, rc_r, tcs, mass, inertia = random_inputs(rng)
        frame = roll_axis_frame(rc_f, rc_r, tcs, mass, inertia)
        o = np.array(frame.origin)
        axis = np.array(rc_f[:2]) - np.array(rc_r[:2])
        # On the line: (O - RC_rear) parallel to the axis in x-y.
        rel = o[:2] - np.array(rc_r[:2])
        assert abs(rel[0] * axis[1] - rel[1] * axis[0]) < 1e-12
        # Closest to the CG: the CG-origin vector is perpendicular to the axis.
        assert abs(np.dot(o[:2], axis)) < 1e-12
        s = np.dot(rel, axis) / np.dot(axis, axis)
        assert o[2] == pytest.approx(rc_r[2] + s * (rc_f[2] - rc_r[2]), abs=1e-12)
        # Arms reconstruct the force points' x-y from the origin and the RA axes.
        for i, p in enumerate(tcs):
            xy = o[:2] + frame.arm_x[i] * np.array(frame.ex[:2]) + frame.arm_y[i] * np.array(frame.ey[:2])
            np.testing.assert_allclose(xy, p[:2], atol=1e-12)


def test_velocities_at_ra_are_the_rigid_body_velocities_of_the_origin():
    rng = np.random.default_rng(9)
    for _ in range(100):
        rc_f, rc_r, tcs, mass, inertia = random_inputs(rng)
        frame = roll_axis_frame(rc_f, rc_r, tcs, mass, inertia)
        omega = rng.uniform(-1.0, 1.0, size=3)
        zdot = rng.uniform(-1.0, 1.0)
        v_origin = np.array([0.0, 0.0, zdot]) + np.cross(omega, np.array(frame.origin))
        got = velocities_at_ra(frame, zdot, *map(float, omega))
        assert got[0] == pytest.approx(v_origin[2], abs=1e-12)
        assert got[1] == pytest.approx(float(np.dot(omega, frame.ex)), abs=1e-12)
        assert got[2] == pytest.approx(float(np.dot(omega, frame.ey)), abs=1e-12)


def test_out_frame_is_reused_in_place():
    rng = np.random.default_rng(2)
    rc_f, rc_r, tcs, mass, inertia = random_inputs(rng)
    out = RollAxisFrame()
    lists = [out.origin, out.ex, out.ey, out.ez, out.arm_x, out.arm_y, out.cg_in_ra]
    got = roll_axis_frame(rc_f, rc_r, tcs, mass, inertia, out=out)
    assert got is out
    assert all(a is b for a, b in zip(lists, [out.origin, out.ex, out.ey, out.ez, out.arm_x, out.arm_y, out.cg_in_ra]))
    fresh = roll_axis_frame(rc_f, rc_r, tcs, mass, inertia)
    for name in RollAxisFrame.__slots__:
        assert getattr(out, name) == getattr(fresh, name)
    assert all(isinstance(v, float) for v in out.arm_x + out.arm_y + out.origin)


def test_roll_centres_without_a_roll_axis_are_refused():
    _, rc_r, tcs = kinematic_inputs(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(KinematicsError):
        roll_axis_frame(rc_r, rc_r, tcs, 1.0, INERTIA)
    with pytest.raises(KinematicsError):
        roll_axis_frame((math.nan, 0.0, 0.0), rc_r, tcs, 1.0, INERTIA)

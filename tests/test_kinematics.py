"""Direct double-wishbone kinematics: laws of the linkage, symmetry, solver cross-check, errors."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from firmware_py.config import ConfigError, load_config
from firmware_py.kinematics.geometry import AxleGeometry, GeometryConfig, geometry_hash
from firmware_py.kinematics.linkage import (KinematicsError, intersect_three_spheres, motion_ratio,
                                            roll_centre, solve_corner, strut_deflection_for_travel,
                                            wheel_travel)

CFG = load_config()
AXLES = {"front": CFG.geometry.front, "rear": CFG.geometry.rear}


def mirror(p):
    return (p[0], -p[1], p[2])


def stroke(axle: AxleGeometry, n: int = 41) -> np.ndarray:
    return np.linspace(axle.deflection_min_m, axle.deflection_max_m, n)


@pytest.mark.parametrize("name", AXLES)
@pytest.mark.parametrize("side", [1, -1])
def test_link_lengths_are_preserved_along_the_whole_stroke(name, side):
    axle = AXLES[name]
    pts = {k: getattr(axle, k) if side == 1 else mirror(getattr(axle, k)) for k in ("LF", "LR", "UF", "UR", "SU")}
    design = solve_corner(axle, 0.0, side)
    rigid = [("SL", "LF"), ("SL", "LR"), ("LBJ", "LF"), ("LBJ", "LR"), ("LBJ", "SL"), ("UBJ", "UF"),
             ("UBJ", "UR"), ("UBJ", "LBJ"), ("TC", "LBJ"), ("TC", "UBJ")]

    def where(pose, key):
        return getattr(pose, key) if key in ("SL", "LBJ", "UBJ", "TC") else pts[key]

    for defl in stroke(axle):
        pose = solve_corner(axle, float(defl), side)
        for a, b in rigid:
            assert math.dist(where(pose, a), where(pose, b)) == pytest.approx(
                math.dist(where(design, a), where(design, b)), abs=1e-9), (a, b, defl)
        assert math.dist(pose.SL, pts["SU"]) == pytest.approx(axle.design_strut_length_m - defl, abs=1e-9)


@pytest.mark.parametrize("name", AXLES)
def test_design_deflection_reproduces_the_configured_points(name):
    axle = AXLES[name]
    pose = solve_corner(axle, 0.0, 1)
    for key in ("SL", "LBJ", "UBJ", "TC"):
        assert math.dist(getattr(pose, key), getattr(axle, key)) < 1e-9
    assert wheel_travel(axle, 0.0) == 0.0


@pytest.mark.parametrize("name", AXLES)
def test_right_corner_is_the_mirror_image_of_the_left(name):
    axle = AXLES[name]
    for defl in stroke(axle, 9):
        left, right = solve_corner(axle, float(defl), 1), solve_corner(axle, float(defl), -1)
        for key in ("SL", "LBJ", "UBJ", "TC", "IC"):
            assert getattr(right, key) == mirror(getattr(left, key))


@pytest.mark.parametrize("name", AXLES)
def test_symmetric_travel_puts_the_roll_centre_on_the_centre_plane(name):
    axle = AXLES[name]
    for defl in stroke(axle):
        rc = roll_centre(solve_corner(axle, float(defl), 1), solve_corner(axle, float(defl), -1))
        assert abs(rc[1]) < 1e-12


@pytest.mark.parametrize("name", AXLES)
def test_swapping_left_and_right_travel_mirrors_the_roll_centre(name):
    axle = AXLES[name]
    rng = np.random.default_rng(7)
    for d_left, d_right in rng.uniform(axle.deflection_min_m, axle.deflection_max_m, size=(50, 2)):
        a = roll_centre(solve_corner(axle, d_left, 1), solve_corner(axle, d_right, -1))
        b = roll_centre(solve_corner(axle, d_right, 1), solve_corner(axle, d_left, -1))
        assert b[0] == pytest.approx(a[0], abs=1e-12)
        assert b[1] == pytest.approx(-a[1], abs=1e-12)
        assert b[2] == pytest.approx(a[2], abs=1e-12)


@pytest.mark.parametrize("name", AXLES)
def test_roll_centre_lies_on_both_instant_centre_lines(name):
    axle = AXLES[name]
    for d_left, d_right in ((0.1, -0.05), (-0.12, 0.12), (0.0, 0.03)):
        left, right = solve_corner(axle, d_left, 1), solve_corner(axle, d_right, -1)
        rc = roll_centre(left, right)
        for pose in (left, right):
            # Collinear in y-z: cross product of (IC - TC) and (RC - TC) vanishes.
            a = (pose.IC[1] - pose.TC[1], pose.IC[2] - pose.TC[2])
            b = (rc[1] - pose.TC[1], rc[2] - pose.TC[2])
            assert abs(a[0] * b[1] - a[1] * b[0]) < 1e-12


@pytest.mark.parametrize("name", AXLES)
def test_roll_centre_is_above_ground_and_moves_with_travel(name):
    axle = AXLES[name]
    ground = axle.TC[2]

    def height(defl):
        return roll_centre(solve_corner(axle, defl, 1), solve_corner(axle, defl, -1))[2] - ground

    assert 0.2 < height(0.0) < 0.7
    assert height(-axle.free_stroke_rebound_m) - height(axle.free_stroke_bump_m) > 0.05


@pytest.mark.parametrize("name", AXLES)
def test_three_sphere_solution_matches_a_numerical_loop_closure(name):
    """SL, LBJ, UBJ from scipy least squares on the loop-closure residuals (all link lengths)."""
    axle = AXLES[name]
    lengths = {k: math.dist(getattr(axle, a), getattr(axle, b)) for k, (a, b) in {
        "sl_lf": ("SL", "LF"), "sl_lr": ("SL", "LR"), "lbj_lf": ("LBJ", "LF"), "lbj_lr": ("LBJ", "LR"),
        "lbj_sl": ("LBJ", "SL"), "kingpin": ("UBJ", "LBJ"), "ubj_uf": ("UBJ", "UF"),
        "ubj_ur": ("UBJ", "UR")}.items()}
    lf, lr, uf, ur, su = (np.array(getattr(axle, k)) for k in ("LF", "LR", "UF", "UR", "SU"))

    for defl in (-0.14, -0.07, 0.05, 0.13):
        strut = axle.design_strut_length_m - defl

        def residuals(v):
            sl, lbj, ubj = v[0:3], v[3:6], v[6:9]
            n = np.linalg.norm
            return [n(sl - lf) - lengths["sl_lf"], n(sl - lr) - lengths["sl_lr"], n(sl - su) - strut,
                    n(lbj - lf) - lengths["lbj_lf"], n(lbj - lr) - lengths["lbj_lr"],
                    n(lbj - sl) - lengths["lbj_sl"], n(ubj - lbj) - lengths["kingpin"],
                    n(ubj - uf) - lengths["ubj_uf"], n(ubj - ur) - lengths["ubj_ur"]]

        start = np.concatenate([axle.SL, axle.LBJ, axle.UBJ])
        sol = least_squares(residuals, start, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        assert max(abs(r) for r in sol.fun) < 1e-12
        pose = solve_corner(axle, defl, 1)
        np.testing.assert_allclose(np.concatenate([pose.SL, pose.LBJ, pose.UBJ]), sol.x, atol=1e-8)


def test_three_sphere_solver_recovers_random_points_on_both_branches():
    rng = np.random.default_rng(3)
    for _ in range(200):
        centres = rng.uniform(-1.0, 1.0, size=(3, 3))
        target = rng.uniform(-1.0, 1.0, size=3)
        radii = np.linalg.norm(centres - target, axis=1)
        normal = np.cross(centres[1] - centres[0], centres[2] - centres[0])
        if abs(np.dot(target - centres[0], normal)) < 1e-3 * np.linalg.norm(normal):
            continue  # target too near the centres' plane: the two branches nearly coincide
        branch = 1.0 if np.dot(target - centres[0], normal) > 0 else -1.0
        c1, c2, c3 = (tuple(map(float, c)) for c in centres)
        got = intersect_three_spheres(c1, radii[0], c2, radii[1], c3, radii[2], branch, "test")
        np.testing.assert_allclose(got, target, atol=1e-9)
        other = intersect_three_spheres(c1, radii[0], c2, radii[1], c3, radii[2], -branch, "test")
        np.testing.assert_allclose(np.linalg.norm(centres - np.array(other), axis=1), radii, atol=1e-9)


def test_spheres_that_do_not_meet_raise_instead_of_nan():
    with pytest.raises(KinematicsError, match="do not intersect"):
        intersect_three_spheres((0.0, 0.0, 0.0), 1.0, (1.0, 0.0, 0.0), 1.0, (0.0, 1.0, 0.0), 5.0, 1.0, "test")
    with pytest.raises(KinematicsError, match="collinear"):
        intersect_three_spheres((0.0, 0.0, 0.0), 1.0, (1.0, 0.0, 0.0), 1.0, (2.0, 0.0, 0.0), 1.0, 1.0, "test")


@pytest.mark.parametrize("name", AXLES)
def test_impossible_strut_lengths_raise_kinematics_error(name):
    axle = AXLES[name]
    for defl in (axle.deflection_max_m + 1e-4, axle.deflection_min_m - 1e-4, 2.0, float("nan"), float("inf")):
        for call in (lambda d: solve_corner(axle, d, 1), lambda d: solve_corner(axle, d, -1),
                     lambda d: wheel_travel(axle, d), lambda d: motion_ratio(axle, d)):
            with pytest.raises(KinematicsError):
                call(defl)
    # The ends of the possible stroke themselves are solvable.
    for defl in (axle.deflection_min_m, axle.deflection_max_m):
        assert math.isfinite(solve_corner(axle, defl, 1).TC[2])


def test_a_strut_that_cannot_reach_raises_kinematics_error():
    # Strut top 1.5 m above its design place: no deflection inside the stroke can close the loop.
    axle = AXLES["front"]
    far = dataclasses.replace(axle, SU=(axle.SU[0], axle.SU[1], axle.SU[2] + 1.5))
    with pytest.raises(KinematicsError, match="SL"):
        solve_corner(far, 0.0, 1)


@pytest.mark.parametrize("name", AXLES)
def test_motion_ratio_integrates_to_the_strut_stroke(name):
    """Σ MR · Δtravel over the stroke equals the strut deflection covered (trapezoid rule)."""
    axle = AXLES[name]
    grid = stroke(axle, 201)
    travel = np.array([wheel_travel(axle, float(d)) for d in grid])
    ratio = np.array([motion_ratio(axle, float(d)) for d in grid])
    integral = float(np.sum(0.5 * (ratio[1:] + ratio[:-1]) * np.diff(travel)))
    assert integral == pytest.approx(grid[-1] - grid[0], abs=1e-6)
    assert np.all(np.diff(travel) > 0.0)


@pytest.mark.parametrize("name", AXLES)
def test_design_motion_ratio_matches_the_damper_configuration(name):
    assert motion_ratio(AXLES[name], 0.0) == pytest.approx(CFG.damper.motion_ratio, abs=0.005)


@pytest.mark.parametrize("name", AXLES)
def test_strut_deflection_for_travel_inverts_wheel_travel(name):
    axle = AXLES[name]
    for defl in stroke(axle, 13):
        assert strut_deflection_for_travel(axle, wheel_travel(axle, float(defl))) == pytest.approx(defl, abs=1e-10)
    with pytest.raises(KinematicsError):
        strut_deflection_for_travel(axle, 1.0)


def test_geometry_hash_identifies_the_values():
    g = CFG.geometry
    assert geometry_hash(g) == geometry_hash(load_config().geometry)
    moved = dataclasses.replace(g, rear=dataclasses.replace(g.rear, tire_radius_m=g.rear.tire_radius_m + 1e-6))
    assert geometry_hash(moved) != geometry_hash(g)
    assert len(geometry_hash(g)) == 64


def _override(axle: str, **values):
    return {"geometry": {axle: values}}


@pytest.mark.parametrize("overrides, key", [
    (_override("front", design_strut_length_m=0.9), "geometry.front.design_strut_length_m"),
    (_override("rear", LF=list(CFG.geometry.rear.LR)), "geometry.rear.LR"),
    (_override("front", UBJ=list(CFG.geometry.front.LBJ)), "geometry.front.UBJ"),
    (_override("front", free_stroke_rebound_m=0.6), "geometry.front.free_stroke_rebound_m"),
    (_override("rear", free_stroke_bump_m=0.8), "geometry.rear.free_stroke_bump_m"),
    (_override("front", TC=[1.5, -1.2, -1.3]), "geometry.front.TC"),
    (_override("front", LBJ=[1.5, 1.02, -1.5]), "geometry.front.LBJ"),
    (_override("rear", tire_radius_m=-0.6), "geometry.rear.tire_radius_m"),
    (_override("front", SU=[1.5, 0.8]), "geometry.front.SU"),
    (_override("front", strut_length_m=0.8), "geometry.front.strut_length_m"),
])
def test_broken_geometry_config_names_the_key(overrides, key):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=overrides)
    assert info.value.key == key


def test_rebound_stroke_the_linkage_cannot_reach_is_refused():
    # 0.6 m of extension leaves the strut longer than the wishbone can follow.
    with pytest.raises(ConfigError, match="cannot reach"):
        load_config(overrides=_override("front", free_stroke_rebound_m=0.6))


def test_geometry_section_is_the_configured_dataclass():
    assert isinstance(CFG.geometry, GeometryConfig)
    assert isinstance(CFG.geometry.front, AxleGeometry) and isinstance(CFG.geometry.rear, AxleGeometry)
    # Tire contacts where the vehicle section puts the axles and the ground.
    v = CFG.vehicle
    assert CFG.geometry.front.TC[0] == pytest.approx(v.cg_to_front_axle_m)
    assert CFG.geometry.rear.TC[0] == pytest.approx(-v.cg_to_rear_axle_m)
    for axle in AXLES.values():
        assert axle.TC[2] == pytest.approx(-v.cg_height_m)

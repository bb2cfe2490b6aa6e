"""The roll-centre lookup map: identity of the shipped file, accuracy, symmetry, range, CLI."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.kinematics import cli
from firmware_py.kinematics.geometry import geometry_hash
from firmware_py.kinematics.linkage import KinematicsError, motion_ratio, roll_centre, solve_corner, wheel_travel
from firmware_py.kinematics.rcmap import (MapData, MapLookup, RollCentreMap, build_map, check_map,
                                          default_map_path)

CFG = load_config()


@pytest.fixture(scope="module")
def shipped() -> RollCentreMap:
    return RollCentreMap.load_default(CFG)


def test_shipped_map_matches_the_shipped_geometry(shipped):
    assert shipped.geometry_hash == geometry_hash(CFG.geometry)
    assert shipped.metadata["error"]["max_rc_error_mm"] <= cli.TARGET_MAX_RC_ERROR_MM
    for name in ("front", "rear"):
        axle = getattr(CFG.geometry, name)
        assert shipped.grid[name]["min_m"] == pytest.approx(axle.deflection_min_m, abs=1e-12)
        assert shipped.grid[name]["max_m"] == pytest.approx(axle.deflection_max_m, abs=1e-12)


def test_shipped_map_is_what_the_build_produces_today(shipped):
    rebuilt = build_map(CFG.geometry, random_points=50)
    for name in ("front", "rear"):
        np.testing.assert_allclose(rebuilt.grids[name], shipped.data.grids[name], rtol=0, atol=1e-15)
        np.testing.assert_allclose(rebuilt.wheels[name], shipped.data.wheels[name], rtol=0, atol=1e-12)
        np.testing.assert_allclose(rebuilt.rcs[name], shipped.data.rcs[name], rtol=0, atol=1e-12)


def test_map_for_another_geometry_is_refused():
    other = load_config(overrides={"geometry": {"rear": {"tire_radius_m": 0.61}}})
    with pytest.raises(KinematicsError, match="rebuild"):
        RollCentreMap.load_default(other)


def test_check_targets_are_met(shipped):
    report = check_map(shipped, CFG.geometry, seed=4, random_points=300)
    assert report["max_rc_error_mm"] <= cli.TARGET_MAX_RC_ERROR_MM
    assert report["max_symmetric_rc_y_mm"] <= cli.TARGET_MAX_SYMMETRIC_RC_Y_MM
    assert report["map_geometry_matches"]


def test_grid_nodes_reproduce_the_direct_kinematics(shipped):
    g = CFG.geometry
    out = MapLookup()
    for name, index in (("front", 0), ("rear", 1)):
        axle, grid = getattr(g, name), shipped.data.grids[name]
        for i in (0, 7, grid.size // 2, grid.size - 1):
            for j in (0, 11, grid.size - 1):
                d_left, d_right = float(grid[i]), float(grid[j])
                defl = [0.0] * 4
                defl[2 * index], defl[2 * index + 1] = d_left, d_right
                shipped.lookup(*defl, out=out)
                assert out.in_range
                left, right = solve_corner(axle, d_left, 1), solve_corner(axle, d_right, -1)
                rc = out.rc_front if index == 0 else out.rc_rear
                np.testing.assert_allclose(rc, roll_centre(left, right), atol=1e-12)
                np.testing.assert_allclose(out.tc[2 * index], left.TC, atol=1e-12)
                np.testing.assert_allclose(out.tc[2 * index + 1], right.TC, atol=1e-12)
                assert out.wheel_travel_m[2 * index] == pytest.approx(wheel_travel(axle, d_left), abs=1e-12)
                assert out.motion_ratio[2 * index + 1] == pytest.approx(motion_ratio(axle, d_right), abs=1e-12)


def test_lookup_symmetry_laws(shipped):
    rng = np.random.default_rng(21)
    lo, hi = CFG.geometry.front.deflection_min_m, CFG.geometry.front.deflection_max_m
    for a, b, c, d in rng.uniform(lo, hi, size=(200, 4)):
        x = shipped.lookup(a, b, c, d)
        y = shipped.lookup(b, a, d, c)
        for p, q in ((x.rc_front, y.rc_front), (x.rc_rear, y.rc_rear)):
            assert q[0] == pytest.approx(p[0], abs=1e-12)
            assert q[1] == pytest.approx(-p[1], abs=1e-12)
            assert q[2] == pytest.approx(p[2], abs=1e-12)
        for left, right in ((0, 1), (2, 3)):
            assert y.tc[right] == pytest.approx([x.tc[left][0], -x.tc[left][1], x.tc[left][2]], abs=1e-15)
            assert y.motion_ratio[right] == x.motion_ratio[left]
        s = shipped.lookup(a, a, c, c)
        assert abs(s.rc_front[1]) < 1e-12 and abs(s.rc_rear[1]) < 1e-12


def test_out_of_grid_is_flagged_and_clamped(shipped):
    hi = CFG.geometry.front.deflection_max_m
    lo = CFG.geometry.rear.deflection_min_m
    edge = shipped.lookup(hi, 0.02, lo, -0.01)
    assert edge.in_range
    beyond = shipped.lookup(hi + 0.05, 0.02, lo - 1.0, -0.01)
    assert not beyond.in_range
    # Equal to rounding: the edge itself is found by arithmetic on the grid spacing.
    for name in ("rc_front", "rc_rear", "wheel_travel_m", "motion_ratio"):
        assert getattr(beyond, name) == pytest.approx(getattr(edge, name), abs=1e-12)
    for corner in range(4):
        assert beyond.tc[corner] == pytest.approx(edge.tc[corner], abs=1e-12)
    nan = shipped.lookup(math.nan, 0.0, 0.0, 0.0)
    assert not nan.in_range
    assert all(math.isfinite(v) for v in nan.rc_front + nan.tc[0] + nan.motion_ratio)


def test_lookup_with_out_updates_in_place(shipped):
    out = MapLookup()
    containers = [out.rc_front, out.rc_rear, out.tc, *out.tc, out.wheel_travel_m, out.motion_ratio]
    got = shipped.lookup(0.01, 0.02, -0.03, 0.04, out=out)
    assert got is out
    after = [out.rc_front, out.rc_rear, out.tc, *out.tc, out.wheel_travel_m, out.motion_ratio]
    assert all(a is b for a, b in zip(containers, after))
    fresh = shipped.lookup(0.01, 0.02, -0.03, 0.04)
    for name in MapLookup.__slots__:
        assert getattr(out, name) == getattr(fresh, name)


def test_map_file_round_trip_and_corrupt_file(tmp_path, shipped):
    path = tmp_path / "map.npz"
    shipped.data.save(path)
    again = RollCentreMap.load(path, CFG.geometry)
    assert again.lookup(0.01, 0.0, 0.0, -0.01).rc_front == shipped.lookup(0.01, 0.0, 0.0, -0.01).rc_front
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a map")
    with pytest.raises(KinematicsError):
        MapData.load(bad)


def test_cli_build_check_and_plot(tmp_path, capsys):
    out = tmp_path / "map.npz"
    assert cli.main(["build", "-o", str(out), "--step-mm", "10"]) == 0
    capsys.readouterr()
    assert cli.main(["check", "--map", str(out), "--json", "--points", "100"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("max_rc_error_mm", "max_symmetric_rc_y_mm", "grid", "geometry_hash"):
        assert key in report
    assert report["geometry_hash"] == geometry_hash(CFG.geometry)
    assert report["grid"]["front"]["nodes"] == 30
    png = tmp_path / "map.png"
    assert cli.main(["plot", "--map", str(out), "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_check_refuses_a_foreign_map(tmp_path, capsys):
    cfg_file = tmp_path / "geometry.toml"
    cfg_file.write_text("[geometry.front]\ntire_radius_m = 0.62\n")
    assert cli.main(["check", "--config", str(cfg_file), "--map", str(default_map_path()), "--json"]) == 1
    assert "rebuild" in json.loads(capsys.readouterr().out)["error"]


def test_map_file_bytes_are_deterministic(tmp_path):
    data = build_map(CFG.geometry, random_points=20)
    data.save(tmp_path / "a.npz")
    data.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    reloaded = MapData.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(reloaded.rcs["front"], data.rcs["front"])

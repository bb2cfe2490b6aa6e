"""The plant's tabulated kinematics and roll-axis frame agree with the direct solver."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.kinematics.linkage import motion_ratio, roll_centre, solve_corner, wheel_travel
from firmware_py.kinematics.rollaxis import roll_axis_frame
from plant_sim import dynamics as dyn
from plant_sim.params import load_vehicle
from plant_sim.kintables import Q_ICY, Q_ICZ, Q_S, Q_TCX, Q_TCY, TABLE_STEP_M, build_tables, evaluate


@pytest.fixture(scope="module")
def setup():
    config = load_config()
    return config, build_tables(load_vehicle().geometry)


def test_table_samples_the_solver_at_half_a_millimetre_or_finer(setup):
    config, tables = setup
    assert TABLE_STEP_M <= 0.5e-3
    for table in tables:
        assert np.max(np.diff(table.travel_nodes)) <= 0.5e-3


def test_tables_agree_with_solve_corner(setup):
    config, tables = setup
    rng = np.random.default_rng(1)
    for axle, table in zip((config.geometry.front, config.geometry.rear), tables):
        for defl in rng.uniform(axle.deflection_min_m, axle.deflection_max_m, 40):
            pose = solve_corner(axle, float(defl), +1)
            travel = wheel_travel(axle, float(defl))
            s, mr = evaluate(table, Q_S, travel)
            assert s == pytest.approx(defl, abs=1e-8)
            assert mr == pytest.approx(motion_ratio(axle, float(defl)), abs=1e-6)
            assert evaluate(table, Q_TCX, travel)[0] == pytest.approx(pose.TC[0], abs=1e-8)
            assert evaluate(table, Q_TCY, travel)[0] == pytest.approx(pose.TC[1], abs=1e-8)
            assert evaluate(table, Q_ICY, travel)[0] == pytest.approx(pose.IC[1], abs=1e-6)
            assert evaluate(table, Q_ICZ, travel)[0] == pytest.approx(pose.IC[2], abs=1e-6)


def test_kernel_roll_axis_frame_equals_the_rollaxis_module(setup):
    config, tables = setup
    geometry = config.geometry
    deflections = [0.03, -0.05, 0.08, -0.02]
    axles = (geometry.front, geometry.front, geometry.rear, geometry.rear)
    sides = (1, -1, 1, -1)
    poses = [solve_corner(a, d, s) for a, d, s in zip(axles, deflections, sides)]
    rc_f, rc_r = roll_centre(poses[0], poses[1]), roll_centre(poses[2], poses[3])
    v = config.vehicle
    frame = roll_axis_frame(rc_f, rc_r, [p.TC for p in poses], v.mass_body_kg,
                            (v.inertia_xx_kg_m2, v.inertia_yy_kg_m2, v.inertia_zz_kg_m2))
    travels = np.array([wheel_travel(a, d) for a, d in zip(axles, deflections)])
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415
    from plant_sim.tracks import make_track  # noqa: PLC0415
    plant = VehiclePlant("nominal", make_track("bump-sym"), record_hz=0.0)
    args = plant._kernel_args()
    M = np.zeros((3, 3))
    ra = np.zeros(5)
    dyn._mass_matrix_at(travels, args[0], args[1], M, ra)
    np.testing.assert_allclose(ra[:3], frame.origin, atol=1e-6)
    assert ra[3] == pytest.approx(frame.inertia_xx, rel=1e-6)
    assert ra[4] == pytest.approx(frame.inertia_yy, rel=1e-6)
    # The body mass matrix is the RA kinetic energy: zdot_RA, phidot_RA, thetadot_RA of rollaxis.
    from firmware_py.kinematics.rollaxis import velocities_at_ra  # noqa: PLC0415
    qd = np.array([0.3, -0.2, 0.1])
    zr, pr, tr = velocities_at_ra(frame, qd[0], qd[1], qd[2], 0.0)
    kinetic = 0.5 * (v.mass_body_kg * zr ** 2 + frame.inertia_xx * pr ** 2 + frame.inertia_yy * tr ** 2)
    assert 0.5 * qd @ M @ qd == pytest.approx(kinetic, rel=1e-6)


def test_analytic_mass_matrix_derivative_equals_its_central_difference(setup):
    """Lagrange's velocity terms use dM/dw from forward-mode derivatives of the roll-centre
    construction; they must be the derivative of the very M the kinetic energy uses."""
    config, _ = setup
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415
    from plant_sim.tracks import make_track  # noqa: PLC0415
    plant = VehiclePlant("nominal", make_track("bump-sym"), record_hz=0.0)
    P, kin = plant._kernel_args()[:2]
    rng = np.random.default_rng(3)
    h = 1e-5
    for _ in range(10):
        w = rng.uniform(-0.15, 0.15, 4)
        dM = np.zeros((4, 3, 3))
        dyn.mass_matrix_travel_derivatives(w, P, kin, dM)
        for i in range(4):
            plus, minus, ra = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(5)
            step = np.zeros(4)
            step[i] = h
            dyn._mass_matrix_at(w + step, P, kin, plus, ra)
            dyn._mass_matrix_at(w - step, P, kin, minus, ra)
            central = (plus - minus) / (2.0 * h)
            assert np.max(np.abs(dM[i])) > 1e3   # the roll axis really moves with the travel
            np.testing.assert_allclose(dM[i], central, rtol=0.0, atol=1e-7 * np.max(np.abs(dM[i])))
            np.testing.assert_array_equal(dM[i], dM[i].T)

"""The plant's closed-form linkage (plant_sim.kinematics) against the controller's: its
three-sphere solver and its roll-centre map (firmware_py/data/rcmap.npz). Two methods, one
vehicle: they must agree to 0.5 mm in wheel travel <-> strut length over the whole stroke and to
1 mm in roll-centre height."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.kinematics import linkage
from firmware_py.kinematics.rcmap import RollCentreMap
from plant_sim import kinematics
from plant_sim.params import load_vehicle

TRAVEL_TOLERANCE_M = 0.5e-3
RC_HEIGHT_TOLERANCE_M = 1e-3
AXLES = ("front", "rear")


@pytest.fixture(scope="module")
def both():
    return load_config(), load_vehicle()


@pytest.mark.parametrize("axle", AXLES)
def test_wheel_travel_against_strut_length_over_the_stroke(both, axle):
    config, vehicle = both
    ours, theirs = getattr(vehicle.geometry, axle), getattr(config.geometry, axle)
    defl = np.linspace(ours.deflection_min_m, ours.deflection_max_m, 291)   # 1 mm apart
    travel = kinematics.wheel_travel(ours, defl)
    reference = np.array([linkage.wheel_travel(theirs, float(d)) for d in defl])
    assert np.max(np.abs(travel - reference)) <= TRAVEL_TOLERANCE_M
    # and the inverse: the strut deflection the controller infers from the plant's travel
    back = np.array([linkage.strut_deflection_for_travel(theirs, float(w)) for w in travel[5:-5:10]])
    assert np.max(np.abs(back - defl[5:-5:10])) <= TRAVEL_TOLERANCE_M


@pytest.mark.parametrize("axle", AXLES)
def test_roll_centre_height_against_the_controllers_map(both, axle):
    config, vehicle = both
    ours = getattr(vehicle.geometry, axle)
    rc_map = RollCentreMap.load_default(config)
    rng = np.random.default_rng(17)
    left = rng.uniform(ours.deflection_min_m, ours.deflection_max_m, 400)
    right = rng.uniform(ours.deflection_min_m, ours.deflection_max_m, 400)
    pl, pr = kinematics.solve(ours, left), kinematics.solve(ours, right)
    rc = kinematics.roll_centre(pl.TC, pl.IC, kinematics.mirrored(pr.TC), kinematics.mirrored(pr.IC))
    errors = []
    for k, (dl, dr) in enumerate(zip(left, right)):
        args = (dl, dr, 0.0, 0.0) if axle == "front" else (0.0, 0.0, dl, dr)
        found = rc_map.lookup(*args)
        z_map = (found.rc_front if axle == "front" else found.rc_rear)[2]
        errors.append(rc[k, 2] - z_map)
    assert np.max(np.abs(errors)) <= RC_HEIGHT_TOLERANCE_M


def test_symmetric_travel_puts_the_roll_centre_on_the_centre_plane(both):
    _, vehicle = both
    axle = vehicle.geometry.front
    defl = np.linspace(axle.deflection_min_m, axle.deflection_max_m, 21)
    p = kinematics.solve(axle, defl)
    rc = kinematics.roll_centre(p.TC, p.IC, kinematics.mirrored(p.TC), kinematics.mirrored(p.IC))
    assert np.max(np.abs(rc[:, 1])) < 1e-12


def test_a_strut_length_the_linkage_cannot_take_is_refused(both):
    _, vehicle = both
    with pytest.raises(kinematics.LinkageError):
        kinematics.solve(vehicle.geometry.front, [vehicle.geometry.front.deflection_max_m + 0.01])

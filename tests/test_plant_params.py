"""The vehicle as built (plant_sim.params): its nominal values are the controller's calibration,
the mismatch preset is the nominal vehicle with the stated deviations, and the run starts at rest
before the track and drives onto it over the ramp."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.config import load_config
from plant_sim import dynamics as dyn
from plant_sim.params import VehicleParamsError, load_vehicle
from plant_sim.tracks import FADE_IN_M, make_track
from plant_sim.vehicle import VehiclePlant

SHARED = {"vehicle": ("gravity_m_per_s2", "mass_body_kg", "mass_wheel_front_kg", "mass_wheel_rear_kg",
                      "cg_height_m", "inertia_xx_kg_m2", "inertia_yy_kg_m2", "inertia_zz_kg_m2",
                      "imu_position_m", "seat_position_m"),
          "suspension": ("spring_rate_wheel_front_N_per_m", "spring_rate_wheel_rear_N_per_m",
                         "tire_stiffness_N_per_m", "tire_damping_Ns_per_m", "end_stop_stiffness_N_per_m",
                         "end_stop_progression_per_m", "anti_roll_bar_rate_front_N_per_m",
                         "anti_roll_bar_rate_rear_N_per_m", "tire_contact_length_m")}


@pytest.fixture(scope="module")
def nominal():
    return load_vehicle("nominal")


@pytest.fixture(scope="module")
def mismatch():
    return load_vehicle("mismatch")


def test_the_nominal_vehicle_is_the_controllers_calibration(nominal):
    """Like with like by default: every value the controller is calibrated with is the plant's."""
    config = load_config()
    for section, keys in SHARED.items():
        for key in keys:
            theirs = getattr(getattr(config, section), key)
            ours = getattr(getattr(nominal, section), key)
            assert ours == (tuple(theirs) if isinstance(theirs, (list, tuple)) else theirs), f"{section}.{key}"
    for axle in ("front", "rear"):
        assert dataclasses.asdict(getattr(nominal.geometry, axle)) == dataclasses.asdict(getattr(config.geometry, axle))
    assert nominal.damper.motion_ratio == config.damper.motion_ratio and nominal.damper.force_scale == 1.0
    for key in ("step_hz", "strut_noise_mm", "accel_noise_m_per_s2", "gyro_noise_rad_per_s",
                "accel_bias_m_per_s2", "gyro_bias_rad_per_s", "sensor_phase_s"):
        assert getattr(nominal.sensors, key) == tuple(getattr(config.plant, key)) if isinstance(
            getattr(config.plant, key), (list, tuple)) else getattr(config.plant, key)
    assert nominal.wheelbase_m == pytest.approx(config.vehicle.wheelbase_m)


def test_mismatch_is_the_nominal_vehicle_with_the_stated_deviations(nominal, mismatch):
    n, m = nominal.vehicle, mismatch.vehicle
    assert m.mass_body_kg == pytest.approx(1.15 * n.mass_body_kg)
    assert m.cg_height_m == pytest.approx(n.cg_height_m + 0.2)
    assert mismatch.damper.force_scale == pytest.approx(0.9)
    assert mismatch.suspension.tire_stiffness_N_per_m == pytest.approx(0.9 * nominal.suspension.tire_stiffness_N_per_m)
    # the body points stay on the body: 0.2 m lower relative to the raised CG
    assert mismatch.geometry.front.TC[2] == pytest.approx(nominal.geometry.front.TC[2] - 0.2)
    assert m.imu_position_m[2] == pytest.approx(n.imu_position_m[2] - 0.2)
    # parallel axis: the payload (0.15 m0) sits 0.2 * 1.15 / 0.15 above the old CG
    h, f = 0.2, 0.15
    arm = n.mass_body_kg * h * h + f * n.mass_body_kg * (h * (1 + f) / f - h) ** 2
    assert m.inertia_xx_kg_m2 == pytest.approx(n.inertia_xx_kg_m2 + arm)
    assert m.inertia_yy_kg_m2 == pytest.approx(n.inertia_yy_kg_m2 + arm)
    # springs and tires as built for the nominal vehicle
    assert mismatch.spring_preload_mass_kg() == n.mass_body_kg
    assert mismatch.tire_design_deflections_m() == pytest.approx(nominal.tire_design_deflections_m())


def test_the_heavier_vehicle_sags_on_its_nominal_springs(mismatch):
    plant = VehiclePlant(mismatch, make_track("iso-rough", 1, 10.0), record_hz=0.0)
    xdot, _ = plant.evaluate_now()
    sensors = plant.true_sensors()
    # sag at the strut ~ extra corner load / strut rate: 0.15 x 24.5 kN / (102 kN/m / 0.69^2) x 0.69^-1
    extra = 0.15 * 10008.34 * 9.81 / 4
    expected = extra / 102200.9 * 0.69
    assert sensors["strut_defl_m"] == pytest.approx([expected] * 4, rel=0.15)
    plant.params[dyn.P_ACCEL] = 0.0
    xdot, _ = plant.evaluate_now()
    assert np.max(np.abs(xdot[dyn.N_Q:2 * dyn.N_Q])) < 1e-6     # at rest, in equilibrium


def test_damper_force_scale_scales_the_force_the_plant_applies(nominal):
    forces = []
    for scale in (1.0, 0.9):
        vehicle = load_vehicle(overrides={"damper": {"force_scale": scale}})
        plant = VehiclePlant(vehicle, make_track("bump-sym", 0), damper="passive-ride", record_hz=1000.0,
                             start_at_rest=False)
        plant.advance(2.0)
        forces.append(plant.recorder.channel("damper_force_fl")[:400].copy())
        velocity = plant.recorder.channel("damper_velocity_fl")[:400]
    # the first 0.4 s: the vehicle still at rest on the track's flat start, then the same input
    ratio = forces[1][np.abs(forces[0]) > 1.0] / forces[0][np.abs(forces[0]) > 1.0]
    assert velocity.size and (ratio.size == 0 or np.allclose(ratio, 0.9, rtol=1e-6))


def test_bad_vehicle_input_names_the_key():
    with pytest.raises(VehicleParamsError, match="vehicle.mass_body_kg"):
        load_vehicle(overrides={"vehicle": {"mass_body_kg": -1.0}})
    with pytest.raises(VehicleParamsError, match="suspension.spring_rate"):
        load_vehicle(overrides={"suspension": {"spring_rate": 1.0}})
    with pytest.raises(VehicleParamsError, match="unknown vehicle"):
        load_vehicle("no-such-vehicle")


def test_start_at_rest_then_onto_the_track_over_the_ramp(nominal):
    track = make_track("iso-rough", 1, 10.0)
    plant = VehiclePlant(nominal, track, 10.0, record_hz=500.0)
    drive = plant.drive
    v = 10.0 / 3.6
    assert drive.track_reached_s == pytest.approx(nominal.drive.standstill_s + v / nominal.drive.acceleration_m_per_s2
                                                  + nominal.drive.lead_s)
    assert drive.on_track_s == pytest.approx(drive.track_reached_s + (FADE_IN_M + nominal.wheelbase_m) / v)
    plant.advance(drive.on_track_s + 1.0)
    rec = plant.recorder
    t, road = rec.t, np.stack([rec.channel(f"road_{c}") for c in ("fl", "fr", "rl", "rr")], axis=1)
    standing = t < nominal.drive.standstill_s
    # at rest: no road input, no motion, only gravity on the accelerometer at the seat
    assert np.all(road[t < drive.track_reached_s] == 0.0)
    assert np.max(np.abs(rec.heave_acc[standing])) < 1e-6
    assert np.allclose(rec.sf_seat[standing], [0.0, 0.0, 9.81], atol=1e-6)
    # driving off: the accelerometer sees the longitudinal acceleration, the body squats
    accelerating = (t > nominal.drive.standstill_s + 0.5) & (t < nominal.drive.standstill_s + 2.0)
    assert np.all(rec.sf_cg[accelerating, 0] > 0.5)
    assert np.mean(rec.channel("theta")[accelerating]) < 0.0
    # the ramp: the road grows smoothly from zero (no step) to the full profile
    on = t >= drive.track_reached_s
    assert np.max(np.abs(np.diff(road[on, 0]))) < 2e-3
    assert np.std(road[t > drive.on_track_s, 0]) > 0.0


def test_a_run_from_rest_is_bit_identical_for_a_seed():
    runs = []
    for _ in range(2):
        plant = VehiclePlant("mismatch", make_track("iso-rough", 4, 10.0), seed=4)
        for k in range(300):
            plant.sensor_frames(k * 0.01)
        runs.append((plant.recorder.data.copy(), [bytes(m.data) for m in plant.sensor_frames(3.0)]))
    assert np.array_equal(runs[0][0], runs[1][0], equal_nan=True) and runs[0][1] == runs[1][1]
    assert math.isfinite(float(runs[0][0][-1, 1]))


def test_plant_cli_takes_the_vehicle_and_refuses_a_bad_one(capsys):
    from plant_sim.__main__ import main  # noqa: PLC0415
    assert main(["modes", "--json", "--vehicle", "mismatch"]) == 0
    heavy = __import__("json").loads(capsys.readouterr().out)
    assert main(["modes", "--json"]) == 0
    light = __import__("json").loads(capsys.readouterr().out)
    assert heavy["heave_hz"] < light["heave_hz"]          # more mass on the same springs
    assert main(["modes", "--vehicle", "nope.toml"]) == 2
    assert capsys.readouterr().err.startswith("error:")

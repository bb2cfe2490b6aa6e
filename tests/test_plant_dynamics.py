"""Laws of the plant's dynamics: equilibrium, modes, energy, symmetry, end stops, lift-off."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.params import load_vehicle
from plant_sim import dynamics as dyn
from plant_sim.modes import natural_frequencies
from plant_sim.tracks import Track, make_step_track, make_track
from plant_sim.vehicle import VehiclePlant, actuator_natural_frequency_rad_s

TARGETS = {"heave_hz": 0.94, "pitch_hz": 0.87, "roll_hz": 1.33}
WHEEL_HOP_HZ = 8.95


@pytest.fixture(scope="module")
def config():
    return load_vehicle()


@pytest.fixture(scope="module")
def undamped_config():
    return load_vehicle(overrides={"suspension": {"tire_damping_Ns_per_m": 0.0}})


@pytest.fixture(scope="module")
def modes(config):
    return natural_frequencies(config)


def flat_track() -> Track:
    z = np.zeros(8)
    return Track("flat", 0.0, 10.0, z, z, 70.0, 10.0, "flat")


def sine_track(amplitude_m: float, wavelength_m: float, antisymmetric: bool) -> Track:
    x = np.arange(0.0, 120.0, 0.02)
    fade = np.clip(x / 8.0, 0.0, 1.0)
    fade = 0.5 - 0.5 * np.cos(math.pi * fade)
    z = amplitude_m * np.sin(2 * math.pi * x / wavelength_m) * fade
    return Track("sine", 0.0, 0.02, z, -z if antisymmetric else z, 120.0, 10.0, "sine")


def test_static_equilibrium_is_at_the_design_deflection(config):
    plant = VehiclePlant(config, flat_track(), damper="passive", start_at_rest=False)
    plant.advance(2.0)
    rec = plant.recorder
    assert np.max(np.abs(rec.strut_defl)) < 0.5e-3
    np.testing.assert_allclose(rec.tire_force[-1], plant.static_tire_load, rtol=1e-6)
    # Static tire load ~27 kN [T §7], the body a tenth heavier than the wheel on each corner.
    assert plant.static_tire_load == pytest.approx([27e3] * 4, rel=0.01)


def test_modes_match_the_reference_within_5_percent(modes):
    for key, target in TARGETS.items():
        assert modes[key] == pytest.approx(target, rel=0.05), key
    assert len(modes["wheel_hop_hz"]) == 4
    for f in modes["wheel_hop_hz"]:
        assert f == pytest.approx(WHEEL_HOP_HZ, rel=0.05)


def _decay_frequency(t: np.ndarray, y: np.ndarray) -> float:
    """Frequency from the upward zero crossings of a decay (linear interpolation)."""
    y = y - np.mean(y)
    idx = np.nonzero((y[:-1] < 0.0) & (y[1:] >= 0.0))[0]
    crossings = t[idx] - y[idx] * (t[idx + 1] - t[idx]) / (y[idx + 1] - y[idx])
    return (len(crossings) - 1) / (crossings[-1] - crossings[0])


@pytest.mark.parametrize("dof,key", [(0, "heave_hz"), (1, "roll_hz"), (2, "pitch_hz")])
def test_free_decay_frequencies_equal_the_modes(undamped_config, modes, dof, key):
    plant = VehiclePlant(undamped_config, flat_track(), damper="none", record_hz=1000.0, start_at_rest=False)
    # Perturb the body alone, with the wheels moved along so the wheel modes stay quiet.
    plant.state[dof] = 1e-3
    if dof == 0:
        plant.state[3:7] = 1e-3 * 0.87
    plant.advance(8.0)
    rec = plant.recorder
    column = {0: "z", 1: "phi", 2: "theta"}[dof]
    freq = _decay_frequency(rec.t, rec.channel(column))
    assert freq == pytest.approx(modes[key], rel=0.01)


def test_energy_never_increases_with_passive_dampers(config):
    plant = VehiclePlant(config, flat_track(), damper="passive", record_hz=1000.0, record_energy=True, start_at_rest=False)
    plant.state[0], plant.state[1], plant.state[2] = 0.02, 0.01, -0.005
    plant.state[3:7] = [0.01, -0.005, 0.0, 0.008]
    plant.state[7:10] = [0.1, -0.05, 0.05]
    initial = plant.total_energy()
    plant.advance(3.0)
    energy = plant.recorder.energy
    assert initial > 100.0
    assert energy[-1] < 0.05 * initial
    # Integration error of RK4 at 1 kHz is far below this; any physical inconsistency is not.
    assert np.max(np.diff(np.concatenate([[initial], energy]))) <= 1e-6 * initial


def test_symmetric_road_excites_no_roll(config):
    plant = VehiclePlant(config, sine_track(0.005, 3.0, False), speed_kmh=10.0, damper="passive", start_at_rest=False)
    plant.advance(10.0)
    rec = plant.recorder
    assert np.max(np.abs(rec.heave_acc)) > 0.05
    assert np.max(np.abs(rec.roll_acc)) < 1e-9 * np.max(np.abs(rec.heave_acc))


def test_antisymmetric_road_excites_no_heave_in_the_small_amplitude_limit(config):
    ratios = []
    for amplitude in (0.004, 0.0004):
        # Linear dampers: the real damper's bump/rebound asymmetry turns roll into heave at first order.
        plant = VehiclePlant(config, sine_track(amplitude, 3.0, True), speed_kmh=14.4, damper="passive-ride", start_at_rest=False)
        plant.advance(10.0)
        rec = plant.recorder
        ratios.append(np.sqrt(np.mean(rec.heave_acc ** 2)) / np.sqrt(np.mean(rec.roll_acc ** 2)))
    # Heave from an antisymmetric input is of second order: it vanishes relative to roll
    # in proportion to the amplitude.
    assert ratios[0] < 0.05
    assert ratios[1] < 0.2 * ratios[0]


def test_road_step_beyond_the_stroke_hits_the_bump_stop(config):
    # A point contact, so the 0.3 m ramp reaches the wheel as the sharp edge it is (a real tire
    # would round it over its contact patch and the body would partly follow).
    from dataclasses import replace
    point_contact = replace(config, suspension=replace(config.suspension, tire_contact_length_m=0.0))
    plant = VehiclePlant(point_contact, make_step_track(0.30, ramp_m=0.3), speed_kmh=5.0, damper="passive", start_at_rest=False)
    plant.advance(6.0)
    rec = plant.recorder
    bump_travel = plant.params[dyn.P_WBUMP_F]
    assert rec.end_stop_hit[:, 0].any() and rec.end_stop_hit[:, 1].any()
    # The stop holds the wheel within a few centimetres of the stop instead of letting it through.
    assert np.max(rec.wheel_travel[:, :2]) < bump_travel + 0.04
    assert np.max(rec.end_stop_force) > 10e3


def test_road_falling_away_faster_than_free_fall_lifts_the_wheels(config):
    plant = VehiclePlant(config, make_step_track(-0.25, ramp_m=0.05), speed_kmh=10.0, damper="passive", start_at_rest=False)
    plant.advance(9.0)
    rec = plant.recorder
    assert rec.lift_off[:, 0].any() and rec.lift_off[:, 2].any()
    assert np.min(rec.tire_force) >= 0.0
    # and the vehicle lands again on the lower level
    np.testing.assert_allclose(rec.tire_force[-1], plant.static_tire_load, rtol=0.02)


def test_same_seed_gives_bit_identical_trajectories(config):
    runs = []
    for _ in range(2):
        plant = VehiclePlant(config, make_track("iso-rough", seed=7), seed=7, damper="semi-active")
        for k in range(1, 200):
            plant.sensor_frames(k * 0.01)
            plant.apply_currents([0.5 + 0.4 * math.sin(k), 1.0, 1.5, 0.2], k * 0.01 + 0.003)
        runs.append((plant.recorder.data.copy(), [bytes(m.data) for m in plant.sensor_frames(2.0)]))
    assert np.array_equal(runs[0][0], runs[1][0], equal_nan=True)
    assert runs[0][1] == runs[1][1]


def test_actuator_is_minus_3_db_at_its_bandwidth(config):
    bandwidth = 30.0
    wn = actuator_natural_frequency_rad_s(bandwidth)
    w = 2 * math.pi * bandwidth
    gain = abs(wn ** 2 / (1j * w + wn) ** 2)
    assert gain == pytest.approx(1 / math.sqrt(2), rel=1e-12)


def test_actuator_step_has_no_overshoot_and_driver_deenergises_after_the_hold(config):
    plant = VehiclePlant(config, flat_track(), damper="semi-active", record_hz=1000.0, start_at_rest=False)
    plant.apply_currents([2.0, 2.0, 2.0, 2.0], 0.1)
    plant.advance(0.5)
    rec = plant.recorder
    delivered = rec.current_delivered[:, 0]
    hold = plant.plant_damper.command_hold_s
    during = (rec.t > 0.1) & (rec.t <= 0.1 + hold)
    assert np.max(delivered) <= 2.0 + 1e-9
    assert delivered[during][-1] > 1.0
    assert delivered[-1] == pytest.approx(plant.plant_damper.deenergised_current_A, abs=1e-3)

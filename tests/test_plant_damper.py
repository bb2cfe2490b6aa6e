"""Laws of the plant's own semi-active valve damper (plant_sim.damper) and its dyno."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.config import load_config
from plant_sim.damper import (DamperConfigError, friction_force, load_plant_damper,
                              plant_damper_from_dict, steady_force, valve_flow)
from plant_sim.dyno import CSV_COLUMNS, run_bench, stroke, sweep, write_csv
from plant_sim.tracks import Track
from plant_sim.vehicle import VehiclePlant

DAMPER = load_plant_damper()
D = DAMPER.params()
CURRENTS = np.linspace(DAMPER.current_min_A, DAMPER.current_max_A, 9)
SPEEDS = np.concatenate([np.geomspace(1e-3, 2.0, 60)])


def _flat_track() -> Track:
    z = np.zeros(4)
    return Track("flat", 0.0, 1.0, z, z, 3.0, 1.0, "flat road")


def _loop_area(x, y):
    """Shoelace area of the closed polygon (x, y)."""
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# --------------------------------------------------------------------------------------------
# backbone (steady) characteristic
# --------------------------------------------------------------------------------------------
def test_backbone_force_opposes_the_motion_at_every_speed_and_current():
    for i in CURRENTS:
        for v in np.concatenate([SPEEDS, -SPEEDS]):
            assert steady_force(v, i, D) * v > 0.0
    assert steady_force(0.0, 1.0, D) == 0.0


def test_force_grows_with_speed_and_with_current():
    for i in CURRENTS:
        f = [steady_force(v, i, D) for v in np.linspace(-2.0, 2.0, 201)]
        assert np.all(np.diff(f) > 0.0)
    for v in (-1.0, -0.3, -0.05, 0.05, 0.3, 1.0):
        f = np.abs([steady_force(v, i, D) for i in CURRENTS])
        assert np.all(np.diff(f) > 0.0), v


def test_rebound_is_firmer_than_compression_as_configured():
    for i in CURRENTS:
        for v in SPEEDS:
            assert -steady_force(-v, i, D) > steady_force(v, i, D)
    # At vanishing speed (friction off) the ratio is that of the configured bleed orifices.
    no_friction = dataclasses.replace(DAMPER, friction_N=0.0).params()
    ratio = DAMPER.rebound.bleed_Ns_per_m[0] / DAMPER.compression.bleed_Ns_per_m[0]
    assert -steady_force(-1e-6, 0.0, no_friction) / steady_force(1e-6, 0.0, no_friction) == pytest.approx(ratio, rel=1e-3)


def _slope(v, i, params, dv=1e-4):
    return (steady_force(v + dv, i, params) - steady_force(v - dv, i, params)) / (2 * dv)


@pytest.mark.parametrize("direction", ["compression", "rebound"])
def test_the_curve_turns_degressive_at_the_blow_off(direction):
    no_friction = dataclasses.replace(DAMPER, friction_N=0.0)
    params = no_friction.params()
    sign = 1.0 if direction == "compression" else -1.0
    stage = getattr(DAMPER, direction)
    from plant_sim.damper import current_shape  # noqa: PLC0415
    for i in (0.0, 1.0, 2.0):
        s = current_shape(i, params)
        f_bo = stage.blowoff_force_N[0] + (stage.blowoff_force_N[1] - stage.blowoff_force_N[0]) * s
        v_knee = abs(valve_flow(sign * f_bo, s, params))
        assert 0.05 < v_knee < 0.2   # the knee of a ride damper: ~0.1 m/s
        below = _slope(sign * (v_knee - 2e-3), i, params)
        above = [_slope(sign * v, i, params) for v in np.linspace(v_knee + 2e-3, 2.0, 40)]
        # Progressive up to the knee (turbulent bleed), then the slope drops below its value there.
        assert _slope(sign * 0.2 * v_knee, i, params) < below
        assert max(above) < 0.75 * below
        # Over the operating range (damper speeds up to ~1 m/s on rough terrain, THEORY.md §6) the
        # force per speed falls; beyond it the opened valve is a plain orifice again.
        secant = [steady_force(sign * v, i, params) / (sign * v) for v in np.linspace(v_knee, 1.0, 40)]
        assert np.all(np.diff(secant) < 0.0)


def test_mid_speed_force_is_about_the_controllers_map_so_its_calibration_is_plausible():
    cfg = load_config().damper
    mr = cfg.motion_ratio
    for i, c_wheel in zip(cfg.current_A, cfg.coefficient_wheel_Ns_per_m):
        mean = 0.5 * (steady_force(0.3, i, D) - steady_force(-0.3, i, D))
        assert mean / 0.3 == pytest.approx(c_wheel / mr ** 2, rel=0.15)


# --------------------------------------------------------------------------------------------
# dynamic behaviour on the bench
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("current", [0.0, 1.0, 2.0])
@pytest.mark.parametrize("frequency, amplitude", [(1.5, 0.025), (7.0, 0.025), (4.0, 0.01)])
def test_a_steady_cycle_dissipates_and_never_returns_more_than_the_compliance_stored(current, frequency, amplitude):
    s = stroke(DAMPER, current, frequency, amplitude, samples_per_cycle=400)
    t, x, v, f = s.samples.T
    assert s.energy_per_cycle_J > 0.0
    # Passivity with storage F_valve^2 / 2k: the work done on the damper from the cycle start
    # never falls below the change of that store (friction and the valve only take energy).
    valve = f - np.array([friction_force(vi, D) for vi in v])
    power = f * v
    work = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * np.diff(t))])
    stored = (valve ** 2 - valve[0] ** 2) / (2.0 * DAMPER.series_stiffness_N_per_m)
    assert np.all(work - stored >= -1e-4 * np.max(np.abs(f)) * amplitude)
    # and the cycle is steady: the force returns to its start
    assert f[-1] == pytest.approx(f[0], abs=0.02 * np.max(np.abs(f)))


def test_dissipated_energy_per_cycle_grows_with_current():
    for frequency, amplitude in ((0.5, 0.01), (4.0, 0.025)):
        energy = [stroke(DAMPER, i, frequency, amplitude).energy_per_cycle_J for i in CURRENTS]
        assert np.all(np.diff(energy) > 0.0)


def test_force_velocity_loop_has_area_and_it_vanishes_as_the_stroke_slows():
    # The same peak velocity (0.3 m/s) at decreasing frequency: the force lag's loop closes.
    areas = []
    for frequency in (8.0, 2.0, 0.5, 0.05):
        amplitude = 0.3 / (2 * math.pi * frequency)
        s = stroke(DAMPER, 1.0, frequency, amplitude, samples_per_cycle=800, settle_cycles=1)
        v, f = s.samples[:, 2], s.samples[:, 3]
        areas.append(_loop_area(v, f) / (np.ptp(v) * np.ptp(f)))
    assert areas[0] > 0.02
    assert np.all(np.diff(areas) < 0.0)
    assert areas[-1] < 0.01 * areas[0]


@pytest.mark.parametrize("start, end", [(0.0, 2.0), (2.0, 0.0), (0.8, 1.2), (0.0, 0.5)])
def test_valve_force_step_waits_the_dead_time_then_reaches_90_percent_in_10_to_20_ms(start, end):
    h, t_cmd = 1e-5, 0.1
    out = run_bench(DAMPER, duration_s=0.2, h=h, velocity_m_s=0.3, commands=((t_cmd, end),),
                    initial_current_A=start)
    t, force, valve_current = out[:, 0], out[:, 3], out[:, 4]
    before = force[np.searchsorted(t, t_cmd - 1e-3)]
    after = force[-1]
    assert abs(after - before) > 0.1 * abs(before)
    dead_end = t_cmd + DAMPER.dead_time_s
    during_dead = (t >= t_cmd - 1e-3) & (t <= dead_end - h)
    assert np.all(force[during_dead] == force[during_dead][0])
    assert np.all(valve_current[t <= dead_end] == start)
    progress = np.where(t >= t_cmd, (force - before) / (after - before), 0.0)
    reached = t[np.argmax(progress >= 0.9)] - dead_end
    assert 0.010 <= reached <= 0.020
    # The valve current itself reaches 90 % of its step in the configured rise time.
    current_90 = t[np.argmax((t >= t_cmd) & ((valve_current - start) / (end - start) >= 0.9))] - dead_end
    assert current_90 == pytest.approx(DAMPER.rise_time_90_s, abs=2 * h)


def test_vehicle_valve_step_dead_time_rise_hold_and_de_energise():
    plant = VehiclePlant("nominal", _flat_track(), speed_kmh=0.0, damper="semi-active", record_hz=1000.0)
    t_cmd = 0.1
    plant.apply_currents([2.0] * 4, t_cmd)
    plant.advance(0.4)
    rec = plant.recorder
    t, delivered = rec.t, rec.current_delivered[:, 0]
    dead, rise, hold = DAMPER.dead_time_s, DAMPER.rise_time_90_s, DAMPER.command_hold_s
    off = DAMPER.deenergised_current_A
    assert np.all(delivered[t <= t_cmd + dead + 1e-9] == off)
    assert delivered[np.searchsorted(t, t_cmd + dead + rise + 1e-3 - 1e-9)] >= 0.9 * 2.0
    assert delivered[np.searchsorted(t, t_cmd + dead + 0.5 * rise - 1e-9)] < 0.9 * 2.0
    # The drivers held the command for their hold time, then de-energised (seen a dead time later).
    assert plant.stats["driver_timeouts"] == [(t_cmd, round(t_cmd + hold, 9))]
    peak_at = t[np.argmax(delivered)]
    assert peak_at == pytest.approx(t_cmd + hold + dead, abs=1.5e-3)
    assert delivered[-1] == pytest.approx(off, abs=1e-3)
    assert np.max(delivered) <= 2.0 + 1e-9


def test_fixed_current_is_held_whatever_the_bus_says():
    plant = VehiclePlant("nominal", _flat_track(), speed_kmh=0.0, damper="semi-active", record_hz=1000.0,
                         fixed_current_A=1.25)
    plant.apply_currents([0.0] * 4, 0.05)
    plant.advance(0.3)
    np.testing.assert_array_equal(plant.recorder.current_delivered, 1.25)
    assert plant.stats["driver_timeouts"] == []
    with pytest.raises(ValueError, match="outside the drivers' range"):
        VehiclePlant("nominal", _flat_track(), speed_kmh=0.0, fixed_current_A=5.0)


def test_the_vehicle_dampers_take_energy_out_of_a_rough_ride():
    from plant_sim.tracks import make_track  # noqa: PLC0415
    plant = VehiclePlant("nominal", make_track("iso-rough", 1, 10.0), 10.0, 1, damper="semi-active",
                         record_hz=1000.0, fixed_current_A=1.0, start_at_rest=False)
    plant.advance(3.0)
    rec = plant.recorder
    for c in ("fl", "fr", "rl", "rr"):
        power = rec.channel(f"damper_force_{c}") * rec.channel(f"damper_velocity_{c}")
        assert np.sum(power) / rec.sample_rate_hz > 100.0   # J: the ride is damped, not driven
    assert np.all(np.isfinite(rec.data[:, :-1]))


def test_a_weaker_damper_is_weaker_by_its_factor():
    weak = DAMPER.scaled(0.9).params()
    for v in (-0.5, 0.05, 0.8):
        assert steady_force(v, 1.0, weak) == pytest.approx(0.9 * steady_force(v, 1.0, D), rel=1e-9)


# --------------------------------------------------------------------------------------------
# configuration and dyno output
# --------------------------------------------------------------------------------------------
def test_bad_damper_file_is_one_clear_line(tmp_path):
    with pytest.raises(DamperConfigError, match="not found"):
        load_plant_damper(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("current_max_A = 2.0\n")
    with pytest.raises(DamperConfigError, match=r"\[compression\]"):
        load_plant_damper(bad)
    import tomllib  # noqa: PLC0415
    from plant_sim.damper import DAMPER_TOML  # noqa: PLC0415
    data = tomllib.loads(DAMPER_TOML.read_text())
    data["rebound"]["blowoff_force_N"] = [9000.0, 100.0]
    with pytest.raises(DamperConfigError, match="rebound.blowoff_force_N must satisfy"):
        plant_damper_from_dict(data)
    data = tomllib.loads(DAMPER_TOML.read_text())
    data["valve"]["rise_time_90_s"] = 0.0
    with pytest.raises(DamperConfigError, match="valve.rise_time_90_s must be > 0"):
        plant_damper_from_dict(data)


def test_dyno_csv_is_deterministic_and_has_the_documented_columns(tmp_path):
    strokes = sweep(DAMPER, currents=(0.0, 2.0), frequencies=(1.5,), amplitudes=(0.01,))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_csv(strokes, a)
    write_csv(sweep(DAMPER, currents=(0.0, 2.0), frequencies=(1.5,), amplitudes=(0.01,)), b)
    assert a.read_bytes() == b.read_bytes()
    header, *rows = a.read_text().splitlines()
    assert tuple(header.split(",")) == CSV_COLUMNS
    assert len(rows) == sum(len(s.samples) for s in strokes)


def test_damper_dyno_verb_writes_csv_and_plot(tmp_path):
    from plant_sim.__main__ import main  # noqa: PLC0415
    assert main(["damper-dyno", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "damper_dyno.csv").stat().st_size > 100_000
    assert (tmp_path / "damper_dyno.png").stat().st_size > 10_000
    assert main(["damper-dyno", "--out", str(tmp_path), "--damper", str(tmp_path / "nope.toml")]) == 2

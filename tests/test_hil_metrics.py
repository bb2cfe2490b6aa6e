"""Metric functions of the HIL harness against analytic cases and the ISO 2631-1 tables."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hil import iso2631
from hil.metrics import (count_rising_edges, dynamic_tire_load_rms, lift_off, rattlespace, rms,
                         sensor_to_command_latency_s, state_shares, weighted_triplet, window)

# ISO 2631-1:1997 Table 3, weighting factors x 1000 at the nominal one-third-octave frequencies
# (the standard computes them at the nominal, not the exact 10^(n/10), frequency).
TABLE3 = {
    # f [Hz]: (Wk, Wd)
    0.1: (31.2, 62.4),
    0.25: (182.0, 365.0),
    0.5: (418.0, 853.0),
    1.0: (482.0, 1011.0),
    2.0: (531.0, 890.0),
    3.15: (804.0, 642.0),
    4.0: (967.0, 512.0),
    6.3: (1054.0, 323.0),
    8.0: (1036.0, 253.0),
    10.0: (988.0, 202.0),
    16.0: (768.0, 125.0),
    31.5: (405.0, 63.2),
    63.0: (186.0, 29.5),
    80.0: (132.0, 21.1),
}
# ISO 8041 (human-response vibration instruments) tolerance on a frequency weighting: +-1 dB
# (about +12 % / -11 %) over the weighting's nominal frequency range.
TOLERANCE_DB = 1.0


def _db(ratio):
    return 20.0 * np.log10(ratio)


@pytest.mark.parametrize("name, column", [("Wk", 0), ("Wd", 1)])
@pytest.mark.parametrize("fs_hz", [1000.0, 2000.0])
def test_iso_weighting_gain_matches_table3(name, column, fs_hz):
    f = np.array(sorted(TABLE3))
    table = np.array([TABLE3[k][column] for k in f]) / 1000.0
    analog = iso2631.analog_response(name, f)
    digital = iso2631.digital_response(name, fs_hz, f)
    assert np.max(np.abs(_db(analog / table))) < TOLERANCE_DB
    assert np.max(np.abs(_db(digital / table))) < TOLERANCE_DB
    # The table is printed to three digits (and Q1 = 0.71 is rounded): we reproduce it within 1 %.
    assert np.max(np.abs(analog / table - 1.0)) < 0.01


def test_wk_has_the_upward_step_and_wd_falls_off():
    # Wk: 0.5 below the step (f5/f6)^2, unit gain 4..8 Hz; Wd: unit at 1 Hz, 1/f above 2 Hz.
    assert iso2631.analog_response("Wk", 1.0) == pytest.approx((2.37 / 3.35) ** 2, rel=0.05)
    assert iso2631.analog_response("Wk", 6.3) == pytest.approx(1.0, abs=0.06)
    ratio = iso2631.analog_response("Wd", 16.0) / iso2631.analog_response("Wd", 8.0)
    assert ratio == pytest.approx(0.5, rel=0.02)


def test_weighting_refuses_a_rate_below_the_band_limit():
    with pytest.raises(ValueError):
        iso2631.digital_sos("Wk", 150.0)


@pytest.mark.parametrize("fs_hz", [200.0, 1000.0])
def test_weighted_rms_of_a_sine_is_gain_times_amplitude_over_sqrt2(fs_hz):
    f0, amp = 4.0, 2.0
    t = np.arange(0, 20.0, 1.0 / fs_hz)
    x = amp * np.sin(2 * np.pi * f0 * t) + 9.81  # a DC offset (gravity) does not count
    got = iso2631.weighted_rms("Wk", x, fs_hz, settle_s=5.0)
    expected = iso2631.analog_response("Wk", f0) * amp / math.sqrt(2)
    assert got == pytest.approx(expected, rel=0.01)


def test_weighted_triplet_uses_wd_horizontally_and_wk_vertically():
    fs = 1000.0
    t = np.arange(0, 12.0, 1.0 / fs)
    s = np.sin(2 * np.pi * 8.0 * t)
    sf = np.column_stack([s, s, s])
    out = weighted_triplet(sf, fs, settle_s=4.0)
    assert out["x"] == pytest.approx(out["y"])
    assert out["x"] == pytest.approx(iso2631.analog_response("Wd", 8.0) / math.sqrt(2), rel=0.01)
    assert out["z"] == pytest.approx(iso2631.analog_response("Wk", 8.0) / math.sqrt(2), rel=0.01)
    assert out["total"] == pytest.approx(math.sqrt(out["x"] ** 2 + out["y"] ** 2 + out["z"] ** 2))


def test_rms_of_a_sine_over_whole_periods():
    t = np.arange(0, 2.0, 1e-3)
    assert rms(3.0 * np.sin(2 * np.pi * 5 * t)) == pytest.approx(3.0 / math.sqrt(2), rel=1e-9)
    assert rms(np.full(10, -2.0)) == 2.0
    with pytest.raises(ValueError):
        rms(np.zeros(0))


def test_window_drops_the_settling_time():
    t = np.arange(0, 5.0, 0.01)
    w = window(t, 1.0)
    assert t[w][0] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        window(t, 10.0)


def test_dynamic_tire_load_of_a_known_series():
    static = 27000.0
    t = np.arange(0, 1.0, 1e-3)
    force = static + 1500.0 * np.sin(2 * np.pi * 10 * t)
    assert dynamic_tire_load_rms(force, static) == pytest.approx(1500.0 / math.sqrt(2), rel=1e-9)
    # a wheel in the air for half the time: variation -static then, 0 otherwise
    lifted = np.where(t < 0.5, 0.0, static)
    assert dynamic_tire_load_rms(lifted, static) == pytest.approx(static / math.sqrt(2), rel=1e-9)


def test_lift_off_time_and_flag():
    flags = np.zeros((100, 4), dtype=bool)
    assert not lift_off(flags, 0.01).occurred
    flags[10:20, 0] = True
    flags[15:25, 3] = True
    lo = lift_off(flags, 0.01)
    assert lo.occurred
    assert lo.duration_s == pytest.approx(0.15)  # union of 10..20 and 15..25
    assert lo.per_corner_s == pytest.approx((0.10, 0.0, 0.0, 0.10))


def test_rattlespace_of_a_known_trajectory():
    t = np.arange(0, 1.0, 1e-3)
    defl = 0.01 + 0.03 * np.sin(2 * np.pi * t)  # -0.02 .. +0.04 m
    r = rattlespace(defl, free_bump_m=0.10, free_rebound_m=0.10)
    assert r.used_m == pytest.approx(0.06, rel=1e-6)
    assert r.pct == pytest.approx(30.0, rel=1e-6)
    assert r.bump_pct == pytest.approx(40.0, rel=1e-6)
    assert r.rebound_pct == pytest.approx(20.0, rel=1e-6)


def test_end_stop_contacts_are_counted_once_each():
    f = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1], dtype=bool)
    assert count_rising_edges(f) == 3
    assert count_rising_edges(np.ones(5, dtype=bool)) == 1
    assert count_rising_edges(np.zeros(0, dtype=bool)) == 0


def test_latency_is_age_of_newest_preceding_sensor_frame():
    sensors = np.arange(0.002, 1.0, 0.01)
    cmds = np.arange(0.01, 1.0, 0.01)
    lat = sensor_to_command_latency_s(sensors, cmds)
    assert lat == pytest.approx(np.full(lat.size, 0.008))
    assert sensor_to_command_latency_s(np.array([0.5]), np.array([0.1])).size == 0


def test_state_shares_sum_to_one_and_hold_until_the_next_report():
    shares = state_shares([0.0, 1.0, 3.0], ["INIT", "ACTIVE", "SAFE"], 0.0, 4.0)
    assert shares == {"ACTIVE": 0.5, "INIT": 0.25, "SAFE": 0.25}
    assert sum(state_shares([0.0, 2.5], ["A", "B"], 1.0, 4.0).values()) == pytest.approx(1.0)

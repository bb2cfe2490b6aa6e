"""Test tracks: reproducible, start flat, the stated shapes."""
from __future__ import annotations

import numpy as np
import pytest

from plant_sim.tracks import ISO8608_GD_N0, TRACKS, make_track


def test_every_listed_track_is_reproducible_and_starts_flat():
    x = np.linspace(-5.0, 60.0, 3000)
    for name in TRACKS:
        a, b = make_track(name, seed=5), make_track(name, seed=5)
        za, zb = a.profile(x), b.profile(x)
        assert np.array_equal(za[0], zb[0]) and np.array_equal(za[1], zb[1])
        assert np.all(za[0][x <= 0] == 0.0) and np.all(za[1][x <= 0] == 0.0)
        assert a.default_duration_s() > 0.0
        assert a.speed_kmh == pytest.approx(TRACKS[name].default_speed_kmh)


def test_seeds_differ_for_random_tracks():
    x = np.linspace(10.0, 90.0, 500)
    assert not np.array_equal(make_track("iso-rough", 1).profile(x)[0], make_track("iso-rough", 2).profile(x)[0])


def test_slope_is_the_derivative_of_the_profile():
    track = make_track("iso-smooth", 3)
    x = np.linspace(1.0, 150.0, 2000)
    h = 1e-5
    numeric = (track.profile(x + h)[0] - track.profile(x - h)[0]) / (2 * h)
    # the Hermite interpolant is C1: the central difference only sees the curvature jump at knots
    np.testing.assert_allclose(track.dprofile(x)[0], numeric, atol=1e-4)


def test_symmetry_of_the_washboards_and_nf_tracks():
    x = np.linspace(0.0, 100.0, 4000)
    left, right = make_track("washboard-sym").profile(x)
    assert np.array_equal(left, right)
    left, right = make_track("washboard-asym").profile(x)
    late = x > 10.0
    # right = sum of the same sinusoids shifted by pi = the negated left (after the fade-in)
    np.testing.assert_allclose(right[late] - right[late].mean(), -(left[late] - left[late].mean()), atol=1e-3)
    left, right = make_track("nf-roll").profile(x)
    np.testing.assert_allclose(right, -left, atol=1e-15)


def test_iso8608_class_scales_the_psd_by_four_per_class():
    x = np.linspace(10.0, 99.0, 20000)
    variances = [np.var(make_track(f"iso8608-{c}", 4).profile(x)[0]) for c in "BCD"]
    assert variances[1] / variances[0] == pytest.approx(4.0, rel=1e-9)
    assert variances[2] / variances[1] == pytest.approx(4.0, rel=1e-9)
    assert ISO8608_GD_N0["H"] / ISO8608_GD_N0["A"] == pytest.approx(4.0 ** 7)


# --- tire enveloping (moving average over the contact length) ---------------------------------
from plant_sim.tracks import Track, envelope_profile  # noqa: E402


def _gain_through_envelope(wavelength_m: float, contact_length_m: float, dx: float = 0.02) -> float:
    x = np.arange(0.0, 60.0, dx)
    wave = np.sin(2 * np.pi * x / wavelength_m)
    out = envelope_profile(wave, dx, contact_length_m)
    inner = (x > 5.0) & (x < 55.0)
    basis = np.stack([np.sin(2 * np.pi * x / wavelength_m), np.cos(2 * np.pi * x / wavelength_m)], axis=1)[inner]
    coef, *_ = np.linalg.lstsq(basis, out[inner], rcond=None)
    return float(np.hypot(*coef))


@pytest.mark.parametrize("contact_length_m", [0.3, 0.426, 0.5])
@pytest.mark.parametrize("wavelength_m", [0.25, 0.6, 1.0, 2.0, 5.0, 20.0])
def test_envelope_gain_follows_the_moving_average_law(wavelength_m, contact_length_m):
    u = np.pi * contact_length_m / wavelength_m
    law = abs(np.sin(u) / u)
    # the grid cells add the nearest-sample average's own sinc(pi dx / lambda) (>= 0.989 here)
    assert _gain_through_envelope(wavelength_m, contact_length_m) == pytest.approx(law, abs=0.012)


def test_envelope_blocks_the_contact_length_and_passes_long_waves_and_constants():
    assert _gain_through_envelope(0.426, 0.426) < 0.01
    assert _gain_through_envelope(30.0, 0.426) == pytest.approx(1.0, abs=1e-3)
    z = np.full((2, 500), 0.037)
    np.testing.assert_allclose(envelope_profile(z, 0.02, 0.426), z, rtol=1e-14)
    np.testing.assert_array_equal(envelope_profile(z, 0.02, 0.0), z)


def test_enveloped_track_filters_the_road_not_an_already_filtered_profile():
    raw = make_track("iso-rough", 3, contact_length_m=0.0)
    a = raw.enveloped(0.426)
    b = raw.enveloped(0.2).enveloped(0.426)
    x = np.linspace(0.0, 99.0, 5000)
    np.testing.assert_array_equal(a.profile(x)[0], b.profile(x)[0])
    assert a.enveloped(0.426) is a
    np.testing.assert_array_equal(a.road_profile(x)[0], raw.road_profile(x)[0])
    # a sharp road (class F up to 10 cycles/m) loses its short waves: less slope, same long waves
    assert np.std(a.dprofile(x)[0]) < 0.8 * np.std(raw.dprofile(x)[0])
    assert np.std(a.profile(x)[0]) == pytest.approx(np.std(raw.profile(x)[0]), rel=0.02)


def test_make_track_applies_the_configured_contact_length():
    from plant_sim.params import load_vehicle  # noqa: PLC0415
    length = load_vehicle().suspension.tire_contact_length_m
    assert make_track("washboard-sym", 1).contact_length_m == length
    assert make_track("washboard-sym", 1, contact_length_m=0.0).contact_length_m == 0.0
    assert isinstance(make_track("bump-sym"), Track)


def test_plant_envelopes_the_road_with_the_configured_contact_length():
    from plant_sim.params import load_vehicle
    from plant_sim.tracks import make_track
    from plant_sim.vehicle import VehiclePlant
    config = load_vehicle(overrides={"suspension": {"tire_contact_length_m": 0.2}})
    track = make_track("iso-rough", seed=3)
    plant = VehiclePlant(config, track, seed=3)
    assert plant.track.contact_length_m == 0.2
    assert plant.track.contact_length_m != track.contact_length_m

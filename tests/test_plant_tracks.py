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

"""Discretisation of the first-order filters against scipy's bilinear transform; a start-up that
neither kicks nor assumes rest (primed on the motion of the first two samples)."""
from __future__ import annotations

import math

import pytest
from scipy import signal

from firmware_py.control.filters import FirstOrderFilter, bilinear_first_order, first_order_response

T = 0.01


@pytest.mark.parametrize("b1, b0, corner_hz", [(0.0, 1.0, 0.05), (1.0, 0.0, 0.05), (2 * math.pi * 20, 0.0, 20.0),
                                                (0.0, 2 * math.pi * 0.1, 0.1), (0.3, 2.0, 5.0)])
def test_coefficients_equal_scipy_bilinear(b1, b0, corner_hz):
    w = 2 * math.pi * corner_hz
    n0, n1, d1 = bilinear_first_order(b1, b0, w, T)
    num, den = signal.bilinear([b1, b0], [1.0, w], fs=1.0 / T)
    num, den = list(num) + [0.0] * (2 - len(num)), list(den)
    assert n0 == pytest.approx(num[0] / den[0], rel=1e-12, abs=1e-15)
    assert n1 == pytest.approx(num[1] / den[0], rel=1e-12, abs=1e-15)
    assert d1 == pytest.approx(den[1] / den[0], rel=1e-12)


def test_no_start_up_kick():
    for make, expected in ((FirstOrderFilter.derivative, 0.0), (FirstOrderFilter.high_pass, 0.0),
                           (FirstOrderFilter.low_pass, 0.37)):
        f = make(20.0, T)
        outputs = [f.update(0.37) for _ in range(50)]
        assert all(abs(y - expected) < 1e-12 for y in outputs)


def test_derivative_of_a_ramp_and_its_lag():
    f = FirstOrderFilter.derivative(20.0, T)
    ys = [f.update(0.5 * k * T) for k in range(200)]
    assert ys[-1] == pytest.approx(0.5, rel=1e-9)  # exact slope: no prewarping
    response = first_order_response(2 * math.pi * 20.0, 0.0, 20.0, T, 1.0)
    ideal = complex(0.0, 2 * math.pi * 1.0)
    lag_s = -math.atan2((response / ideal).imag, (response / ideal).real) / (2 * math.pi)
    assert lag_s == pytest.approx(1.0 / (2 * math.pi * 20.0), rel=0.01)  # 8.0 ms


def test_restart_after_gap():
    f = FirstOrderFilter.derivative(20.0, T)
    for _ in range(10):
        f.update(0.01)
    assert f.restart(0.05) == 0.0
    assert f.update(0.05) == 0.0


def test_corner_above_nyquist_is_refused():
    with pytest.raises(ValueError):
        bilinear_first_order(0.0, 1.0, 2 * math.pi * 60.0, T)


# --- start-up without a rest assumption ---------------------------------------------------------

def _steady_ramp_output(make, corner_hz, x, slope):
    """Output of a filter that has seen the ramp forever (run from far back)."""
    f = make(corner_hz, T)
    n = 4000
    for k in range(-n, 1):
        y = f.update(x + slope * k * T)
    return y


@pytest.mark.parametrize("make", [FirstOrderFilter.derivative, FirstOrderFilter.low_pass])
def test_primed_on_the_ramp_of_its_first_two_samples(make):
    x0, slope = 0.3, -0.5
    f = make(20.0, T)
    f.update(x0)
    assert not f.ready                     # one sample shows no motion yet
    y1 = f.update(x0 + slope * T)
    assert f.ready
    # From the second sample on, exactly the filter that had seen this ramp forever.
    assert y1 == pytest.approx(_steady_ramp_output(make, 20.0, x0 + slope * T, slope), abs=1e-9)
    for k in range(2, 50):
        x = x0 + slope * k * T
        assert f.update(x) == pytest.approx(_steady_ramp_output(make, 20.0, x, slope), abs=1e-9)


def test_derivative_started_in_motion_reads_the_motion_at_once():
    # A strut moving at 0.4 m/s when the controller starts: the old constant prime said 0 m/s
    # and took 1 / w (8 ms) per e-fold to learn otherwise.
    f = FirstOrderFilter.derivative(20.0, T)
    f.update(0.01)
    assert f.update(0.01 + 0.4 * T) == pytest.approx(0.4, rel=1e-12)


@pytest.mark.parametrize("make, corner_hz", [(FirstOrderFilter.derivative, 20.0), (FirstOrderFilter.low_pass, 20.0),
                                             (FirstOrderFilter.low_pass, 2.0)])
@pytest.mark.parametrize("phase", [0.0, 1.0, 2.5])
def test_started_on_a_sine_it_settles_fast_onto_the_filter_that_ran_all_along(make, corner_hz, phase):
    f_hz, amp, offset = 1.5, 0.02, 0.05
    signal_at = lambda k: offset + amp * math.sin(2 * math.pi * f_hz * k * T + phase)  # noqa: E731
    reference = make(corner_hz, T)
    for k in range(-3000, 0):
        reference.update(signal_at(k))
    joined = make(corner_hz, T)
    differences = []
    for k in range(0, 300):
        x = signal_at(k)
        differences.append(abs(joined.update(x) - reference.update(x)))
    w = 2 * math.pi * corner_hz
    settle = int(math.ceil(5.0 / (w * T))) + 2       # five time constants after the two priming samples
    size = amp * 2 * math.pi * f_hz if make is FirstOrderFilter.derivative else amp   # output amplitude
    assert max(differences[settle:]) < 0.02 * size
    # Same coefficients once primed: the difference decays geometrically to rounding level.
    assert differences[-1] < 1e-9


def test_ready_again_only_after_a_reset_has_seen_two_samples():
    f = FirstOrderFilter.derivative(20.0, T)
    f.update(0.0)
    f.update(0.001)
    assert f.ready
    f.reset()
    assert not f.ready
    f.update(0.002)
    assert not f.ready
    f.update(0.003)
    assert f.ready

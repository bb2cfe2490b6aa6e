"""Discretisation of the first-order filters against scipy's bilinear transform; kick-free start."""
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

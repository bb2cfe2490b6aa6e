"""ISO 2631-1:1997 frequency weightings Wk (vertical, z) and Wd (horizontal, x and y).

Source: ISO 2631-1:1997 *Mechanical vibration and shock — Evaluation of human exposure to
whole-body vibration — Part 1: General requirements*, Annex A (normative), clause A.2
("Frequency weighting definitions"), with the parameters of Table A.2. Each weighting is the
product of four analog transfer functions in the Laplace variable s = j 2 pi f:

    band limiting, high-pass   H_h(s) = s^2 / (s^2 + w1 s / Q1 + w1^2)
    band limiting, low-pass    H_l(s) = w2^2 / (s^2 + w2 s / Q2 + w2^2)     (Q2 = Q1)
    a-v transition             H_t(s) = (1 + s / w3) / (1 + s / (Q4 w4) + (s / w4)^2)
    upward step                H_s(s) = (1 + s / (Q5 w5) + (s / w5)^2) / (1 + s / (Q6 w6) + (s / w6)^2)
                                        * (w5 / w6)^2

with w_i = 2 pi f_i. Table A.2 (f in Hz):

    weighting   f1    f2    Q1    f3     f4     Q4     f5     Q5     f6     Q6
    Wk          0.4   100   0.71  12.5   12.5   0.63   2.37   0.91   3.35   0.91
    Wd          0.4   100   0.71  2.0    2.0    0.63   (no upward step)

Our check against the tabulated weighting factors (ISO 2631-1 Table 3) lives in
``tests/test_hil_metrics.py``.

Discretisation: every section is mapped separately with the bilinear transform, pre-warped so
that the section's own characteristic frequency is exact (scipy.signal.bilinear_zpk with the
equivalent sampling rate w0 / (2 tan(w0 / (2 fs)))). Pre-warping per section keeps every corner
frequency exact, which a single global pre-warp cannot. The 100 Hz low-pass needs a sampling rate
well above 200 Hz; slower signals are first resampled (polyphase, exact rational factor) to at
least ``MIN_FILTER_RATE_HZ`` so the whole weighting is realised, not just the part below Nyquist.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from scipy import signal

# Sampling rate the weighting runs at: the 100 Hz band limit then sits at 1/10 of Nyquist, where
# the pre-warped bilinear section is within 0.1 dB of the analog one over the whole passband.
MIN_FILTER_RATE_HZ = 2000.0


@dataclass(frozen=True)
class WeightingParameters:
    """One row of ISO 2631-1:1997 Table A.2 (frequencies in Hz; None = section absent)."""
    name: str
    f1: float
    f2: float
    q1: float
    f3: float
    f4: float
    q4: float
    f5: float | None = None
    q5: float | None = None
    f6: float | None = None
    q6: float | None = None


WK = WeightingParameters("Wk", f1=0.4, f2=100.0, q1=0.71, f3=12.5, f4=12.5, q4=0.63,
                         f5=2.37, q5=0.91, f6=3.35, q6=0.91)
WD = WeightingParameters("Wd", f1=0.4, f2=100.0, q1=0.71, f3=2.0, f4=2.0, q4=0.63)
WEIGHTINGS = {"Wk": WK, "Wd": WD}

# ISO 2631-1 clause 8.2.2 / Table 1 (seated person, comfort and health): Wd for x and y, Wk for z.
AXIS_WEIGHTING = {"x": "Wd", "y": "Wd", "z": "Wk"}


def _w(f_hz: float) -> float:
    return 2.0 * math.pi * f_hz


def analog_sections(p: WeightingParameters) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The weighting's analog sections as (numerator, denominator, pre-warp frequency in Hz),
    polynomials in s with the highest power first (scipy convention)."""
    w1, w2, w3, w4 = _w(p.f1), _w(p.f2), _w(p.f3), _w(p.f4)
    sections = [
        (np.array([1.0, 0.0, 0.0]), np.array([1.0, w1 / p.q1, w1 * w1]), p.f1),
        (np.array([w2 * w2]), np.array([1.0, w2 / p.q1, w2 * w2]), p.f2),
        # (1 + s/w3) / (1 + s/(Q4 w4) + s^2/w4^2), multiplied through by w4^2
        (np.array([w4 * w4 / w3, w4 * w4]), np.array([1.0, w4 / p.q4, w4 * w4]), p.f4),
    ]
    if p.f5 is not None:
        w5, w6 = _w(p.f5), _w(p.f6)
        # (w5/w6)^2 (1 + s/(Q5 w5) + s^2/w5^2) / (1 + s/(Q6 w6) + s^2/w6^2): unit gain at high
        # frequency, (f5/f6)^2 = 0.5 below the step; multiplied through by w6^2 it is monic.
        sections.append((np.array([1.0, w5 / p.q5, w5 * w5]),
                         np.array([1.0, w6 / p.q6, w6 * w6]), math.sqrt(p.f5 * p.f6)))
    return sections


def analog_response(name: str, f_hz: np.ndarray | float) -> np.ndarray:
    """|H(j 2 pi f)| of the analog weighting (the standard's definition)."""
    s = 1j * 2.0 * np.pi * np.asarray(f_hz, dtype=float)
    h = np.ones_like(s)
    for num, den, _ in analog_sections(WEIGHTINGS[name]):
        h = h * np.polyval(num, s) / np.polyval(den, s)
    return np.abs(h)


def digital_sos(name: str, fs_hz: float) -> np.ndarray:
    """Second-order sections of the weighting at ``fs_hz`` (per-section pre-warped bilinear)."""
    if fs_hz <= 2.0 * WEIGHTINGS[name].f2:
        raise ValueError(f"{name} needs a sampling rate above {2 * WEIGHTINGS[name].f2} Hz, got {fs_hz}")
    sos_rows = []
    for num, den, f_warp in analog_sections(WEIGHTINGS[name]):
        w0 = _w(f_warp)
        fs_equivalent = w0 / (2.0 * math.tan(w0 / (2.0 * fs_hz)))
        z, p, k = signal.tf2zpk(num, den)
        zd, pd, kd = signal.bilinear_zpk(z, p, k, fs_equivalent)
        sos_rows.append(signal.zpk2sos(zd, pd, kd))
    return np.vstack(sos_rows)


def digital_response(name: str, fs_hz: float, f_hz: np.ndarray | float) -> np.ndarray:
    """|H| of the discretised weighting at the given frequencies."""
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    _, h = signal.sosfreqz(digital_sos(name, fs_hz), worN=f, fs=fs_hz)
    return np.abs(h)


def _upsampling_factor(fs_hz: float) -> Fraction:
    if fs_hz >= MIN_FILTER_RATE_HZ:
        return Fraction(1)
    up = math.ceil(MIN_FILTER_RATE_HZ / fs_hz)
    return Fraction(up)


def weight(name: str, x: np.ndarray, fs_hz: float) -> tuple[np.ndarray, float]:
    """Filter ``x`` (m/s^2, sampled at ``fs_hz``) with the weighting; returns (weighted signal,
    its sampling rate). Slow signals are resampled up by an integer factor first."""
    x = np.asarray(x, dtype=float)
    # The weighting has no DC gain; removing the mean first (gravity in the specific force) keeps
    # the 0.4 Hz high-pass from ringing for seconds after a step from zero at the record start.
    x = x - np.mean(x)
    factor = _upsampling_factor(fs_hz)
    if factor != 1:
        x = signal.resample_poly(x, factor.numerator, factor.denominator)
        fs_hz = fs_hz * float(factor)
    return signal.sosfilt(digital_sos(name, fs_hz), x), fs_hz


def weighted_rms(name: str, x: np.ndarray, fs_hz: float, settle_s: float = 0.0) -> float:
    """ISO 2631-1 clause 6.1 (basic evaluation method): r.m.s. of the weighted acceleration.

    The filter runs over the whole record (its transients die out during the settling time);
    the r.m.s. is taken from ``settle_s`` on.
    """
    y, fs = weight(name, x, fs_hz)
    start = int(round(settle_s * fs))
    tail = y[start:]
    if tail.size == 0:
        raise ValueError("no samples after the settling time")
    return float(np.sqrt(np.mean(tail * tail)))

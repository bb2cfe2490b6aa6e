"""First-order discrete filters for the fixed control period.

Every filter here is a continuous first-order prototype ``H(s) = (b1 s + b0) / (s + w)``
discretised with the bilinear (Tustin) transform ``s = (2/T)(1 − z⁻¹)/(1 + z⁻¹)``, deliberately
*without* prewarping: the bilinear map then keeps the low-frequency behaviour exact (the unit DC
gain of a low-pass, the slope of a derivative or integrator), which is what the estimates need;
prewarping a 20 Hz derivative at 100 Hz would cost 13.5 % of its gain at body frequencies. The
price is a slightly lower discrete corner, ``f_d = atan(π f_c T) / (π T)``: 20 Hz -> 17.86 Hz,
5 Hz -> 4.96 Hz, 1 Hz and below < 0.04 %. The discrete response at frequency f is exactly the
continuous one at ``(2/T) tan(π f T)``, so phases and lags follow in closed form. The difference
equation is

    y_k = n0 x_k + n1 x_{k-1} - d1 y_{k-1}

The first sample initialises the state as if the input had been constant at that value forever
(output = DC gain x first input), so a filter never produces a start-up kick: a derivative or a
high-pass starts at 0, a low-pass at the input.

The objects are small (``__slots__``), allocated once and updated in place on the hot path.
"""
from __future__ import annotations

import math


def bilinear_first_order(b1: float, b0: float, corner_rad_per_s: float,
                         period_s: float) -> tuple[float, float, float]:
    """Coefficients ``(n0, n1, d1)`` of ``(b1 s + b0) / (s + w)``, Tustin with ``K = 2/T``."""
    w = corner_rad_per_s
    if not (w > 0.0 and period_s > 0.0):
        raise ValueError(f"corner ({w} rad/s) and period ({period_s} s) must be positive")
    if w * period_s / 2.0 >= math.pi / 2.0:
        raise ValueError(f"corner {w / (2 * math.pi):.4g} Hz is at or above the Nyquist frequency "
                         f"{0.5 / period_s:.4g} Hz")
    k = 2.0 / period_s
    den = k + w
    return (b1 * k + b0) / den, (b0 - b1 * k) / den, (w - k) / den


class FirstOrderFilter:
    """``y_k = n0 x_k + n1 x_{k-1} - d1 y_{k-1}`` with a kick-free first sample."""

    __slots__ = ("n0", "n1", "d1", "dc_gain", "x_prev", "y", "primed")

    def __init__(self, b1: float, b0: float, corner_hz: float, period_s: float):
        w = 2.0 * math.pi * corner_hz
        self.n0, self.n1, self.d1 = bilinear_first_order(b1, b0, w, period_s)
        self.dc_gain = b0 / w
        self.x_prev = 0.0
        self.y = 0.0
        self.primed = False

    @classmethod
    def low_pass(cls, corner_hz: float, period_s: float) -> "FirstOrderFilter":
        """``w / (s + w)``: unit DC gain; group delay 1/w at low frequency."""
        return cls(0.0, 2.0 * math.pi * corner_hz, corner_hz, period_s)

    @classmethod
    def high_pass(cls, corner_hz: float, period_s: float) -> "FirstOrderFilter":
        """``s / (s + w)``: removes a constant; phase lead atan(w / W) at frequency W."""
        return cls(1.0, 0.0, corner_hz, period_s)

    @classmethod
    def leaky_integrator(cls, corner_hz: float, period_s: float) -> "FirstOrderFilter":
        """``1 / (s + w)``: an integrator above the corner, a gain 1/w below it."""
        return cls(0.0, 1.0, corner_hz, period_s)

    @classmethod
    def derivative(cls, corner_hz: float, period_s: float) -> "FirstOrderFilter":
        """``w s / (s + w)``: a derivative band-limited at ``w``; lag 1/w at low frequency."""
        return cls(2.0 * math.pi * corner_hz, 0.0, corner_hz, period_s)

    def reset(self) -> None:
        self.x_prev = 0.0
        self.y = 0.0
        self.primed = False

    def update(self, x: float) -> float:
        if self.primed:
            y = self.n0 * x + self.n1 * self.x_prev - self.d1 * self.y
        else:
            y = self.dc_gain * x
            self.primed = True
        self.x_prev = x
        self.y = y
        return y

    def set_state(self, x_prev: float, y: float) -> None:
        """Start from a given previous input and output (an initial condition other than DC)."""
        self.x_prev = x_prev
        self.y = y
        self.primed = True

    def restart(self, x: float) -> float:
        """Re-initialise on ``x`` as on a first sample (after a gap in a signal)."""
        self.primed = False
        return self.update(x)


def first_order_response(b1: float, b0: float, corner_hz: float, period_s: float,
                         frequency_hz: float) -> complex:
    """Frequency response of the discretised filter at ``frequency_hz`` (for documentation/tests)."""
    n0, n1, d1 = bilinear_first_order(b1, b0, 2.0 * math.pi * corner_hz, period_s)
    z_inv = complex(math.cos(2.0 * math.pi * frequency_hz * period_s),
                    -math.sin(2.0 * math.pi * frequency_hz * period_s))
    return (n0 + n1 * z_inv) / (1.0 + d1 * z_inv)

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

Start-up (no filter assumes rest). A filter started on a signal already in motion knows nothing
of its past. ``FirstOrderFilter`` starts from the steady state of the motion its first samples
show: the first sample gives the constant-input output ``H(0) x`` (provisional), the second
re-primes on the ramp through both samples, ``y = H(0) x + H'(0) r`` with ``r`` their slope and
``H'(0) = (b1 w - b0) / w^2`` (the Tustin filter's exact steady state on a ramp): a derivative
starts at the finite difference, a low-pass at the input minus its lag ``r / w``. ``ready`` is
True from the second sample. Filters whose corner lies far below the motion (the heave chain's
high-pass and leaky integrator) must not take any sample for a steady state: the estimator
starts them from an explicit prior state (``set_state``).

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
    """``y_k = n0 x_k + n1 x_{k-1} - d1 y_{k-1}``, primed on its first two samples (see above)."""

    __slots__ = ("n0", "n1", "d1", "dc_gain", "ramp_gain", "period_s", "x_prev", "y", "stage")

    def __init__(self, b1: float, b0: float, corner_hz: float, period_s: float):
        w = 2.0 * math.pi * corner_hz
        self.n0, self.n1, self.d1 = bilinear_first_order(b1, b0, w, period_s)
        self.dc_gain = b0 / w
        self.ramp_gain = (b1 * w - b0) / (w * w)
        self.period_s = float(period_s)
        self.x_prev = 0.0
        self.y = 0.0
        self.stage = 0     # samples seen, up to 2 (primed)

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

    @property
    def ready(self) -> bool:
        """True once the output no longer rests on a start-up assumption."""
        return self.stage >= 2

    def reset(self) -> None:
        self.x_prev = 0.0
        self.y = 0.0
        self.stage = 0

    def update(self, x: float) -> float:
        if self.stage >= 2:
            y = self.n0 * x + self.n1 * self.x_prev - self.d1 * self.y
        elif self.stage == 0:
            y = self.dc_gain * x
            self.stage = 1
        else:
            y = self.dc_gain * x + self.ramp_gain * (x - self.x_prev) / self.period_s
            self.stage = 2
        self.x_prev = x
        self.y = y
        return y

    def set_state(self, x_prev: float, y: float) -> None:
        """Start from a given previous input and output (an initial condition known otherwise)."""
        self.x_prev = x_prev
        self.y = y
        self.stage = 2

    def restart(self, x: float) -> float:
        """Re-initialise on ``x`` as on a first sample (after a gap in a signal)."""
        self.stage = 0
        return self.update(x)


def first_order_response(b1: float, b0: float, corner_hz: float, period_s: float,
                         frequency_hz: float) -> complex:
    """Frequency response of the discretised filter at ``frequency_hz`` (for documentation/tests)."""
    n0, n1, d1 = bilinear_first_order(b1, b0, 2.0 * math.pi * corner_hz, period_s)
    z_inv = complex(math.cos(2.0 * math.pi * frequency_hz * period_s),
                    -math.sin(2.0 * math.pi * frequency_hz * period_s))
    return (n0 + n1 * z_inv) / (1.0 + d1 * z_inv)

"""The plant's semi-active valve damper as built: its own physics and parameters, apart from the
controller's damper map (which is a calibration of this damper, see ``plant_sim.dyno``).

Damper side, compression +; the force resists the motion (positive in compression).

* Valve, per flow direction (rebound and compression differ): a bleed orifice, laminar plus
  turbulent, F = c_b u + r_b u |u|, in parallel with a blow-off valve that opens at F_bo and then
  passes (|F| - F_bo) / c_o more flow. Flow velocity from force, so no inversion is needed:
  u = h(F, I). Progressive below the blow-off, degressive above it. The coil current I sets
  every valve parameter through the pilot's saturating shape s(I) (``current_shape``).
* Hysteresis: a Maxwell element. The oil and the top mount are a spring k in series with the
  valve, dF/dt = k (v - h(F, I)); the force lags the valve's steady force by tau = c_local / k,
  and the power in is F v = F h(F) + d/dt (F^2 / 2k) with F h(F) >= 0: passive, the loop area
  vanishes as the stroke slows down. Plus seal friction F_f tanh(v / v_f) (rate-independent).
* Valve response: the driver's command reaches the valve after ``dead_time_s``; the pilot stage
  then follows as a critically damped second order reaching 90 % in ``rise_time_90_s``.
* Driver: holds the last command ``command_hold_s``, then de-energises (``plant_sim.vehicle``).

Parameters: ``plant_sim/data/damper.toml`` (``load_plant_damper``). The kernels below work on the
packed vector ``PlantDamper.params()`` and are shared by the vehicle's integrator
(``plant_sim.dynamics``) and the damper dyno, so the dyno measures exactly what the vehicle has.
numba's cache checks only the file of the function it compiled: after editing a kernel here,
touch ``plant_sim/dynamics.py`` (or remove ``plant_sim/__pycache__``) so the vehicle's
integrator is compiled with it.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_sim.jit import njit

DAMPER_TOML = Path(__file__).resolve().parent / "data" / "damper.toml"

# Packed parameter vector (``PlantDamper.params``). Per stage (compression, rebound) and per end of
# the current range (soft, firm): bleed c_b, bleed r_b, blow-off force, blow-off coefficient.
DP_K, DP_FRICTION, DP_FRICTION_V, DP_I_MIN, DP_I_MAX, DP_I_SAT = range(6)
DP_STAGES = 6
STAGE_WIDTH = 8          # (c_b, r_b, F_bo, c_o) x (soft, firm)
N_DAMPER_PARAMS = DP_STAGES + 2 * STAGE_WIDTH
COMPRESSION, REBOUND = 0, 1
# 1 - (1 + x) e^-x = 0.9: a critically damped second order reaches 90 % at omega_n t = this.
CRITICAL_90_PERCENT_WN_T = 3.8897201698674291


class DamperConfigError(ValueError):
    """A bad plant damper file: one line naming the key and the fix."""


@dataclass(frozen=True)
class ValveStage:
    """One flow direction; each pair is (soft: lowest current, firm: highest current)."""
    bleed_Ns_per_m: tuple[float, float]
    bleed_quadratic_Ns2_per_m2: tuple[float, float]
    blowoff_force_N: tuple[float, float]
    blowoff_Ns_per_m: tuple[float, float]

    def scaled(self, factor: float) -> "ValveStage":
        return ValveStage(*(tuple(factor * v for v in pair) for pair in dataclasses.astuple(self)))


@dataclass(frozen=True)
class PlantDamper:
    compression: ValveStage
    rebound: ValveStage
    current_min_A: float = 0.0
    current_max_A: float = 2.0
    current_saturation_A: float = 0.8
    series_stiffness_N_per_m: float = 1.5e7
    friction_N: float = 80.0
    friction_velocity_m_per_s: float = 0.005
    dead_time_s: float = 0.004
    rise_time_90_s: float = 0.014
    command_hold_s: float = 0.03
    deenergised_current_A: float = 0.0

    @property
    def valve_natural_frequency_rad_s(self) -> float:
        return CRITICAL_90_PERCENT_WN_T / self.rise_time_90_s

    def scaled(self, factor: float) -> "PlantDamper":
        """The same damper with every force ``factor`` times as large (a damper out of tolerance)."""
        return dataclasses.replace(self, compression=self.compression.scaled(factor),
                                   rebound=self.rebound.scaled(factor), friction_N=self.friction_N * factor)

    def params(self) -> np.ndarray:
        p = np.zeros(N_DAMPER_PARAMS)
        p[DP_K] = self.series_stiffness_N_per_m
        p[DP_FRICTION], p[DP_FRICTION_V] = self.friction_N, self.friction_velocity_m_per_s
        p[DP_I_MIN], p[DP_I_MAX], p[DP_I_SAT] = self.current_min_A, self.current_max_A, self.current_saturation_A
        for k, stage in enumerate((self.compression, self.rebound)):
            base = DP_STAGES + k * STAGE_WIDTH
            for j, pair in enumerate(dataclasses.astuple(stage)):
                p[base + 2 * j], p[base + 2 * j + 1] = pair
        return p

    def steady_force(self, velocity_m_per_s: float, current_A: float) -> float:
        """Force after a long stroke at constant velocity and current (no lag left), friction
        included: the damper's backbone curve."""
        return steady_force(velocity_m_per_s, current_A, self.params())


def _pair(table: dict, key: str, where: str) -> tuple[float, float]:
    value = table.get(key)
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise DamperConfigError(f"{where}.{key} must be [soft, firm], two numbers (got {value!r})")
    soft, firm = float(value[0]), float(value[1])
    # Every valve parameter grows with the current (so does the force); only the turbulent
    # bleed term may be absent.
    least = 0.0 if key == "bleed_quadratic_Ns2_per_m2" else math.ulp(0.0)
    if not (least <= soft <= firm and math.isfinite(firm)):
        raise DamperConfigError(f"{where}.{key} must satisfy {'0 <=' if least == 0.0 else '0 <'} soft <= firm "
                                f"(got {value!r})")
    return soft, firm


def _positive(table: dict, key: str, where: str, *, zero_ok: bool = False) -> float:
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DamperConfigError(f"{where}{key} must be a number (got {value!r})")
    if value < 0.0 or (value == 0.0 and not zero_ok):
        raise DamperConfigError(f"{where}{key} must be {'>= 0' if zero_ok else '> 0'} (got {value!r})")
    return float(value)


def plant_damper_from_dict(data: dict) -> PlantDamper:
    stages = []
    for name in ("compression", "rebound"):
        table = data.get(name)
        if not isinstance(table, dict):
            raise DamperConfigError(f"the plant damper needs a [{name}] table")
        stages.append(ValveStage(*(_pair(table, f.name, name) for f in dataclasses.fields(ValveStage))))
    hyst, valve, driver = (data.get(k, {}) for k in ("hysteresis", "valve", "driver"))
    damper = PlantDamper(
        *stages,
        current_min_A=_positive(data, "current_min_A", "", zero_ok=True),
        current_max_A=_positive(data, "current_max_A", ""),
        current_saturation_A=_positive(data, "current_saturation_A", ""),
        series_stiffness_N_per_m=_positive(hyst, "series_stiffness_N_per_m", "hysteresis."),
        friction_N=_positive(hyst, "friction_N", "hysteresis.", zero_ok=True),
        friction_velocity_m_per_s=_positive(hyst, "friction_velocity_m_per_s", "hysteresis."),
        dead_time_s=_positive(valve, "dead_time_s", "valve.", zero_ok=True),
        rise_time_90_s=_positive(valve, "rise_time_90_s", "valve."),
        command_hold_s=_positive(driver, "command_hold_s", "driver.", zero_ok=True),
        deenergised_current_A=_positive(driver, "deenergised_current_A", "driver.", zero_ok=True))
    if damper.current_max_A <= damper.current_min_A:
        raise DamperConfigError("current_max_A must be above current_min_A")
    if not damper.current_min_A <= damper.deenergised_current_A <= damper.current_max_A:
        raise DamperConfigError("driver.deenergised_current_A must lie in [current_min_A, current_max_A]")
    return damper


def load_plant_damper(path: str | Path | None = None) -> PlantDamper:
    """The plant damper of ``path`` (default: the shipped ``data/damper.toml``)."""
    p = Path(path) if path is not None else DAMPER_TOML
    try:
        data = tomllib.loads(p.read_text("utf-8"))
    except FileNotFoundError:
        raise DamperConfigError(f"plant damper file {p} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise DamperConfigError(f"plant damper file {p}: {exc}") from None
    return plant_damper_from_dict(data)


# --------------------------------------------------------------------------------------------
# kernels (numba; inlined into the vehicle's integrator)
# --------------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy", inline="always")
def current_shape(current, D):
    """Pilot pressure fraction s in [0, 1] at a valve current (clamped to the driver's range)."""
    lo, hi, sat = D[DP_I_MIN], D[DP_I_MAX], D[DP_I_SAT]
    i = min(max(current, lo), hi)
    return (1.0 - math.exp(-(i - lo) / sat)) / (1.0 - math.exp(-(hi - lo) / sat))


@njit(cache=True, error_model="numpy", inline="always")
def valve_flow(force, shape, D):
    """Valve flow velocity u (m/s, compression +) that the force ``force`` drives through the
    valve at pilot fraction ``shape``: odd and strictly increasing in force."""
    f = abs(force)
    base = DP_STAGES + (COMPRESSION if force >= 0.0 else REBOUND) * STAGE_WIDTH
    c_b = D[base] + (D[base + 1] - D[base]) * shape
    r_b = D[base + 2] + (D[base + 3] - D[base + 2]) * shape
    f_bo = D[base + 4] + (D[base + 5] - D[base + 4]) * shape
    c_o = D[base + 6] + (D[base + 7] - D[base + 6]) * shape
    # Root of r_b u^2 + c_b u = f in the form without cancellation.
    u = 2.0 * f / (c_b + math.sqrt(c_b * c_b + 4.0 * r_b * f))
    if f > f_bo:
        u += (f - f_bo) / c_o
    return u if force >= 0.0 else -u


@njit(cache=True, error_model="numpy", inline="always")
def friction_force(velocity, D):
    return D[DP_FRICTION] * math.tanh(velocity / D[DP_FRICTION_V])


@njit(cache=True, error_model="numpy", inline="always")
def valve_force_rate(valve_force, velocity, current, D):
    """d/dt of the force on the valve (the Maxwell element's spring force)."""
    return D[DP_K] * (velocity - valve_flow(valve_force, current_shape(current, D), D))


@njit(cache=True, error_model="numpy")
def bench_run(D, wn, h, n_steps, amplitude, omega, drift, cmd_times, cmd_values, state, out):
    """The damper alone on a bench: stroke x = drift t + amplitude sin(omega t) (compression +;
    amplitude 0 and drift v: a constant velocity v), valve current commands cmd_values[k] acting from cmd_times[k] (already at the valve, i.e. after
    the dead time). RK4 with step h over n_steps from t = 0; ``state`` = (valve force, valve
    current, its rate) is updated in place. out[n] = (t, x, v, force, valve current) for
    n = 0..n_steps."""
    n_cmd = cmd_times.shape[0]
    k = 0
    ks = np.zeros((4, 3))
    xs = np.zeros(3)
    for n in range(n_steps + 1):
        t = n * h
        while k + 1 < n_cmd and cmd_times[k + 1] <= t + 1e-12:
            k += 1
        i_cmd = cmd_values[k]
        v = drift + amplitude * omega * math.cos(omega * t)
        out[n, 0] = t
        out[n, 1] = drift * t + amplitude * math.sin(omega * t)
        out[n, 2] = v
        out[n, 3] = state[0] + friction_force(v, D)
        out[n, 4] = state[1]
        if n == n_steps:
            break
        for stage in range(4):
            c = 0.0 if stage == 0 else (h if stage == 3 else 0.5 * h)
            for j in range(3):
                xs[j] = state[j] + (c * ks[stage - 1, j] if stage > 0 else 0.0)
            ts = t + c
            vs = drift + amplitude * omega * math.cos(omega * ts)
            ks[stage, 0] = valve_force_rate(xs[0], vs, xs[1], D)
            ks[stage, 1] = xs[2]
            ks[stage, 2] = wn * wn * (i_cmd - xs[1]) - 2.0 * wn * xs[2]
        for j in range(3):
            state[j] += h / 6.0 * (ks[0, j] + 2.0 * ks[1, j] + 2.0 * ks[2, j] + ks[3, j])


def steady_force(velocity: float, current: float, D: np.ndarray) -> float:
    """Backbone force (valve + friction) at constant velocity and current: h(F) = v solved for F
    (h is odd and strictly increasing, so the bracket [0, F_hi] holds the root)."""
    from scipy.optimize import brentq  # noqa: PLC0415
    v = float(velocity)
    friction = float(friction_force(v, D))
    if v == 0.0:
        return friction
    s = float(current_shape(current, D))
    target = abs(v)
    sign = 1.0 if v > 0.0 else -1.0
    hi = 1.0
    while abs(valve_flow(sign * hi, s, D)) < target:
        hi *= 2.0
    f = brentq(lambda f: abs(valve_flow(sign * f, s, D)) - target, 0.0, hi, xtol=1e-9, rtol=1e-14)
    return sign * f + friction

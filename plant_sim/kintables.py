"""Per-wheel kinematics of the plant: its closed-form linkage (``plant_sim.kinematics``),
tabulated once at start-up.

Every per-wheel quantity depends on that wheel's own strut deflection only, so each axle's left
corner is solved with ``plant_sim.kinematics.solve`` at strut deflections
``TABLE_STEP_M`` (0.25 mm) apart over the whole possible stroke (free stroke plus end-stop
margin), and interpolated with not-a-knot cubic splines *in wheel travel* w (bump +), the plant's
coordinate (re-sampled on a uniform 0.25 mm travel grid for an O(1) lookup). Tabulated: strut deflection s(w), tire contact TC_x(w), TC_y(w) (TC_z = TC_z0 + w
by the definition of wheel travel) and the instant centre IC_y(w), IC_z(w). The motion ratio is
the spline's derivative ds/dw, so spring force and spring energy are exactly consistent.
The right corner is the mirror image (y -> -y), as in the linkage module.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from plant_sim import kinematics
from plant_sim.params import Axle, Geometry

TABLE_STEP_M = 0.25e-3
QUANTITIES = ("s", "tc_x", "tc_y", "ic_y", "ic_z")
Q_S, Q_TCX, Q_TCY, Q_ICY, Q_ICZ = range(5)


# The splines through the solver's samples are re-sampled on a uniform travel grid of this step
# (the kernel then finds its interval in O(1)); the resampling error is O(h^4) ~ 1e-14 m.
UNIFORM_STEP_M = 0.25e-3


@dataclass(frozen=True)
class AxleTable:
    travel_nodes: np.ndarray   # uniform travel grid w (increasing), m
    coef: np.ndarray           # (len(QUANTITIES), 4, n - 1) piecewise-cubic coefficients
    tc_design: tuple[float, float, float]
    travel_at_bump_stop: float     # w where the strut reaches free_stroke_bump_m
    travel_at_rebound_stop: float  # w where the strut reaches -free_stroke_rebound_m


def _samples(axle: Axle) -> np.ndarray:
    lo, hi = axle.deflection_min_m, axle.deflection_max_m
    n = int(np.ceil((hi - lo) / TABLE_STEP_M)) + 1
    return np.linspace(lo, hi, n)


def build_axle_table(axle: Axle) -> AxleTable:
    defl = _samples(axle)
    poses = kinematics.solve(axle, defl)
    design = kinematics.solve(axle, [0.0]).TC[0]
    travel = poses.TC[:, 2] - design[2]
    if np.any(np.diff(travel) <= 0.0):
        raise ValueError("wheel travel is not monotonic in strut deflection: the linkage folds over")
    values = np.array([defl, poses.TC[:, 0], poses.TC[:, 1], poses.IC[:, 1], poses.IC[:, 2]])
    n_uniform = int(np.ceil((travel[-1] - travel[0]) / UNIFORM_STEP_M)) + 1
    uniform = np.linspace(travel[0], travel[-1], n_uniform)
    coef = np.stack([CubicSpline(uniform, CubicSpline(travel, v)(uniform)).c for v in values])
    to_travel = CubicSpline(defl, travel)
    return AxleTable(travel_nodes=uniform, coef=np.ascontiguousarray(coef), tc_design=tuple(float(x) for x in design),
                     travel_at_bump_stop=float(to_travel(axle.free_stroke_bump_m)),
                     travel_at_rebound_stop=float(to_travel(-axle.free_stroke_rebound_m)))


def build_tables(geometry: Geometry) -> tuple[AxleTable, AxleTable]:
    return build_axle_table(geometry.front), build_axle_table(geometry.rear)


def evaluate(table: AxleTable, quantity: int, travel_m: float) -> tuple[float, float]:
    """(value, d value / d travel) of one tabulated quantity (Python mirror of the kernel's
    lookup; linear extrapolation from the end node outside the table)."""
    x = table.travel_nodes
    k = int(np.clip(np.searchsorted(x, travel_m) - 1, 0, len(x) - 2))
    c = table.coef[quantity, :, k]
    if travel_m < x[0] or travel_m > x[-1]:
        edge = x[0] if travel_m < x[0] else x[-1]
        k = 0 if travel_m < x[0] else len(x) - 2
        c = table.coef[quantity, :, k]
        d = edge - x[k]
        v = ((c[0] * d + c[1]) * d + c[2]) * d + c[3]
        g = (3 * c[0] * d + 2 * c[1]) * d + c[2]
        return v + g * (travel_m - edge), g
    d = travel_m - x[k]
    return ((c[0] * d + c[1]) * d + c[2]) * d + c[3], (3 * c[0] * d + 2 * c[1]) * d + c[2]


def pack_for_kernel(tables: tuple[AxleTable, AxleTable]) -> tuple[np.ndarray, list[tuple[float, float, float, int]]]:
    """The two axles' tables in the layout of ``dynamics`` (kin[axle, interval, :]: every
    quantity's four cubic coefficients, then the interval's first node; one interval's data is
    contiguous, so a lookup of all quantities touches a few cache lines) and per axle the grid
    (first node, last node, 1 / step, number of intervals)."""
    n_int = max(t.coef.shape[2] for t in tables)
    n_q = len(QUANTITIES)
    kin = np.zeros((len(tables), n_int, 4 * n_q + 1))
    grids = []
    for axle, table in enumerate(tables):
        m = table.coef.shape[2]
        kin[axle, :m, :4 * n_q] = table.coef.transpose(2, 0, 1).reshape(m, 4 * n_q)
        kin[axle, :m, 4 * n_q] = table.travel_nodes[:-1]
        x = table.travel_nodes
        grids.append((float(x[0]), float(x[-1]), (len(x) - 1) / (float(x[-1]) - float(x[0])), m))
    return kin, grids

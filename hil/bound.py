"""The clairvoyant semi-active bound (THEORY.md §11): the damper commands that minimise a comfort
cost with the whole road known in advance, within the damper's real limits, and what that
command sequence achieves on the full plant.

``python -m hil bound --track T --speed-kmh V --seed N --out DIR`` (``run_bound``) writes
``metrics.json`` (the replay through the full plant, the same metrics code as ``hil run``),
``bound.json`` (cost, solver status, iterations, model error) and ``commands.csv`` (the optimal
command sequence) into DIR.

Model (``BoundModel``), 28 states:

* Body and wheels: the plant's own equations (``plant_sim.dynamics``) linearised at its static
  equilibrium by central differences of the plant's derivative (the same kinematics, roll-axis
  mass matrix, springs, anti-roll bars and tires, read from the very plant object that is then
  driven), 14 states q, qdot. The strut force enters through the plant's own input: the
  derivative with respect to the damper's valve force state.
* Damper, as built (``plant_sim.damper``): force along the strut F = c(v, s) v + F_f tanh(v / v_f),
  v the strut velocity (compression +). c(v, s) > 0 is the valve's steady force over velocity
  (bleed and blow-off per flow direction, so rebound and compression differ), tabulated from the
  plant damper's own flow law over v and the pilot fraction s and fitted per flow direction, soft
  and firm, by a rational function of |v| with positive coefficients, linear in s between them;
  s = current_shape(I) is the plant's pilot shape of the delivered current. Since c > 0
  the force only dissipates (F v >= 0): passivity holds by construction. The series compliance
  (0.5 ... 4 ms lag) is left out; the replay measures what that costs.
* Valve response: the command u_k (held over control period k, as the controller's DAMPER_CMD)
  reaches the pilot after the plant's dead time, then the critically damped second order of the
  plant (8 states: delivered current and its rate per corner).
* ISO 2631-1 Wk of the seat's vertical acceleration (small-angle z + y phi - x theta at the seat
  point) as a state-space realisation (6 states): Wk's band limiting high-pass, a-v transition
  and upward step (``hil.iso2631.analog_sections``); the 100 Hz band-limiting low-pass is left
  out (it is far above the body and wheel modes and would be the only stiff part).

Discretisation: the linear part (bodies, wheels, valve response, Wk) exactly over each 2 ms step
(matrix exponential), with the valve force and the command held over the step and the road linear
between its samples; the force of a step is the damper law at the step's start state.

Cost (the mean over the drive, integrand at every 2 ms integration node):
    J = mean(zdd^2 + (l_pitch thetadd)^2 + (l_roll phidd)^2 + a_wk,seat^2)
        + W_LIFT mean(sigma_tire^2) + W_STOP mean(sigma_stop^2)
with l_pitch = half the wheelbase and l_roll = half the track (angular accelerations as the
vertical accelerations they make at the wheels), sigma_tire the tire's tension (the linear tire
pulling, i.e. lift-off, in metres of deflection) and sigma_stop the travel beyond a stop, both as
slacks of soft constraints at every period's start (a road on which every damper lifts a wheel
stays feasible).

Constraints: the command in the drivers' current range [current_min_A, current_max_A]; the
valve response, passivity and the cost's soft constraints as above.

Optimiser: CasADi/IPOPT (MUMPS, exact Hessian), direct multiple shooting with a node at every
integration step (``WindowSolver``): the states, the valve forces (lifted: the damper law is an
equality constraint) and the commands are the variables, so the dynamics are linear constraints,
the cost is quadratic and the only curvature is the damper law's, one 2 x 2 block per corner
and step. Over the drive it is a receding horizon with full preview: windows of ``window_s`` of
which the first ``commit_s`` are kept, the next window starting from the model's state there
(the preview beyond the committed part is the overlap); every window is the same NLP with the
start state, the previous command and the road as parameters, built once per vehicle and
process. A window over a flat road from rest is skipped (the model does not move whatever the
commands). The kept sequence is evaluated once more over the whole drive (``model_cost``), which
is the cost reported, and checked for feasibility (currents in range, force x velocity >= 0).
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CORNERS = ("fl", "fr", "rl", "rr")
N_MECH = 14
N_VALVE = 8
# Weights of the soft constraints (cost units per m^2 of mean squared violation): a 1 cm
# violation held throughout costs 10 (m/s^2)^2, an order above any comfort cost here.
W_LIFT = 1.0e5
W_STOP = 1.0e5
# Substeps of the integrator per control period (10 ms -> 2 ms, the plant's recorder rate).
SUBSTEPS = 5
DEFAULT_WINDOW_S = 2.0
DEFAULT_COMMIT_S = 1.5
BOUND_CONTROLLER = "bound"
IPOPT_MAX_ITER = 300
IPOPT_TOL = 1e-7
# The optimiser's unit of the valve force (N): forces of order one, like the other variables.
FORCE_SCALE_N = 1.0e3


class BoundError(ValueError):
    """A bound request that cannot be met: one line naming the fix."""


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------
@dataclass
class BoundModel:
    """Linearised plant + valve damper + valve response + seat Wk (see the module docstring)."""
    A: np.ndarray            # (14, 14) d(qdot, qddot)/d(q, qdot) at the static equilibrium
    B_force: np.ndarray      # (14, 4) d(...)/d(strut force), compression +
    B_road: np.ndarray       # (14, 8) d(...)/d(road height 4, road vertical speed 4)
    C_vel: np.ndarray        # (4, 14) strut velocity, compression +
    C_travel: np.ndarray     # (4, 14) wheel travel, bump +
    C_tire: np.ndarray       # (4, 14) tire force / kt (deflection, m) from the state ...
    D_tire: np.ndarray       # (4, 8) ... and from the road
    tire_static_m: np.ndarray  # (4,) static tire deflection
    travel_bump_m: np.ndarray  # (4,) travel at the bump stop
    travel_rebound_m: np.ndarray  # (4,) travel at the rebound stop (negative)
    seat_xy: tuple[float, float]
    l_pitch: float
    l_roll: float
    wn: float                # valve natural frequency (rad/s)
    dead_time_s: float
    current_min: float
    current_max: float
    current_sat: float
    friction_N: float
    friction_v: float
    valve_fit: np.ndarray    # (2 soft/firm, 2 compression/rebound, 7) log-coefficients of F / v
    valve_fit_error: dict
    wk_A: np.ndarray
    wk_B: np.ndarray
    wk_C: np.ndarray
    period_s: float
    substeps: int

    @property
    def n_state(self) -> int:
        return N_MECH + N_VALVE + self.wk_A.shape[0]

    @property
    def h(self) -> float:
        return self.period_s / self.substeps

    @property
    def dead_substeps(self) -> int:
        return int(round(self.dead_time_s / self.h))

    def shape(self, current):
        """The plant's pilot fraction of a delivered current (``plant_sim.damper.current_shape``
        without the clamp: the delivered current stays in range)."""
        lo, hi, sat = self.current_min, self.current_max, self.current_sat
        return (1.0 - np.exp(-(current - lo) / sat)) / (1.0 - math.exp(-(hi - lo) / sat))


def _wk_state_space():
    """Wk without its 100 Hz band-limiting low-pass, as (A, B, C) (strictly proper)."""
    from scipy import signal  # noqa: PLC0415
    from hil.iso2631 import WK, analog_sections  # noqa: PLC0415
    sections = analog_sections(WK)
    keep = [sec for k, sec in enumerate(sections) if k != 1]
    num, den = np.array([1.0]), np.array([1.0])
    for n, d, _ in keep:
        num, den = np.polymul(num, n), np.polymul(den, d)
    A, B, C, D = signal.tf2ss(num, den)
    if np.any(np.abs(D) > 1e-12):
        raise AssertionError("the Wk realisation must be strictly proper")
    return A, B[:, 0], C[0]


def _damper_table(damper_params: np.ndarray):
    """c(v, s) = valve force / v on a grid (v in m/s, strut side, compression +; s pilot fraction),
    from the plant damper's own flow law (friction apart)."""
    from scipy.optimize import brentq  # noqa: PLC0415
    from plant_sim.damper import DP_STAGES, STAGE_WIDTH, valve_flow  # noqa: PLC0415
    mags = np.concatenate([[0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075], np.arange(0.1, 0.5, 0.05),
                           np.arange(0.5, 1.0, 0.1), [1.0, 1.25, 1.5, 2.0, 3.0]])
    v_grid = np.concatenate([-mags[::-1], [0.0], mags])
    s_grid = np.linspace(0.0, 1.0, 11)
    table = np.zeros((v_grid.size, s_grid.size))
    for j, s in enumerate(s_grid):
        for i, v in enumerate(v_grid):
            if v == 0.0:
                # Limit of F / v at v -> 0: the bleed's laminar coefficient of the flow direction
                # (the mean of both: the direction is undecided at rest).
                c = [DP_STAGES + k * STAGE_WIDTH for k in (0, 1)]
                table[i, j] = 0.5 * sum(damper_params[b] + (damper_params[b + 1] - damper_params[b]) * s
                                        for b in c)
                continue
            sign = 1.0 if v > 0 else -1.0
            hi = 1.0
            while abs(valve_flow(sign * hi, s, damper_params)) < abs(v):
                hi *= 2.0
            f = brentq(lambda f: abs(valve_flow(sign * f, s, damper_params)) - abs(v), 0.0, hi,
                       xtol=1e-9, rtol=1e-13)
            table[i, j] = f / abs(v)
    return v_grid, s_grid, table


# Rational form of a valve's F / v in |v| (numerator cubic, denominator cubic with unit constant):
# positive coefficients, so positive for every velocity (passivity), progressive then degressive
# like the bleed and the blow-off.
RATIONAL_ORDER = 3
# Flow direction blend width and the smoothing of |v| at rest (m/s).
DIRECTION_BLEND_M_PER_S = 0.01
ABS_SMOOTHING_M_PER_S = 1e-3


def _rational(log_coeffs, a):
    e = np.exp(np.asarray(log_coeffs, float))
    n = RATIONAL_ORDER + 1
    num = sum(e[k] * a ** k for k in range(n))
    den = 1.0 + sum(e[n + k] * a ** (k + 1) for k in range(RATIONAL_ORDER))
    return num / den


def fit_valve(v_grid, s_grid, table) -> tuple[np.ndarray, dict]:
    """Log-coefficients (soft/firm x compression/rebound, 2 x 2 x 7) of the rational F / v fitted
    to the plant damper's table by least squares on the relative error, and the fit's errors."""
    from scipy.optimize import least_squares  # noqa: PLC0415
    coeffs = np.zeros((2, 2, 2 * RATIONAL_ORDER + 1))
    errors = {}
    for e, j in enumerate((0, len(s_grid) - 1)):
        for d, sign in enumerate((1.0, -1.0)):
            keep = np.sign(v_grid) == sign
            a, y = np.abs(v_grid[keep]), table[keep, j]
            start = np.log([y[0], 1e5, 1e6, 1e5, 10.0, 10.0, 10.0])
            res = least_squares(lambda p: (_rational(p, a) - y) / y, start)
            coeffs[e, d] = res.x
            errors[f"{('soft', 'firm')[e]}_{('compression', 'rebound')[d]}"] = {
                "max_rel": float(np.max(np.abs(res.fun))), "rms_rel": float(np.sqrt(np.mean(res.fun ** 2)))}
    # Between soft and firm the plant's valve scales every parameter with the pilot fraction;
    # F / v is then linear in s to this error (the blow-off force scales a little more).
    lin = table[:, :1] + s_grid[None, :] * (table[:, -1:] - table[:, :1])
    errors["linear_in_s_max_rel"] = float(np.max(np.abs(lin - table) / table))
    return coeffs, errors


def linearise_plant(plant, period_s: float, substeps: int = SUBSTEPS) -> BoundModel:
    """The bound's model of ``plant`` (a ``plant_sim.vehicle.VehiclePlant``): its equations
    linearised at the static equilibrium (state 0), its damper, its valve, its geometry."""
    from plant_sim import dynamics as dyn  # noqa: PLC0415
    from plant_sim.damper import DP_FRICTION  # noqa: PLC0415
    P, kin, D, road = plant._kernel_args()
    D0 = D.copy()
    D0[DP_FRICTION] = 0.0   # friction is modelled apart (tanh); the linearisation sees none
    flat = np.zeros((2, 2, road.shape[2]))   # a flat road: the road enters as inputs below
    x0 = np.zeros(dyn.N_STATE)
    zero_cmd = np.zeros(4)

    def evaluate(x):
        xd, diag = np.zeros(dyn.N_STATE), np.zeros(dyn.N_DIAG)
        dyn.derivative(0.0, x, xd, P, kin, D0, flat, zero_cmd, diag)
        return np.concatenate([xd[:N_MECH], diag])

    def jac(indices, eps):
        cols = []
        for j in indices:
            xp, xm = x0.copy(), x0.copy()
            xp[j] += eps
            xm[j] -= eps
            cols.append((evaluate(xp) - evaluate(xm)) / (2.0 * eps))
        return np.array(cols).T

    j_state = jac(range(N_MECH), 1e-6)
    j_force = jac(range(dyn.X_VALVE_FORCE, dyn.X_VALVE_FORCE + 4), 1.0)
    A, B_force = j_state[:N_MECH], j_force[:N_MECH]
    dg = N_MECH
    C_vel = j_state[dg + dyn.D_DVEL:dg + dyn.D_DVEL + 4]
    C_travel = j_state[dg + dyn.D_TRAVEL:dg + dyn.D_TRAVEL + 4]
    kt, ct = P[dyn.P_KT], P[dyn.P_CT]
    C_tire = j_state[dg + dyn.D_TIRE:dg + dyn.D_TIRE + 4] / kt
    mw = np.array([P[dyn.P_MW_F], P[dyn.P_MW_F], P[dyn.P_MW_R], P[dyn.P_MW_R]])
    B_road = np.zeros((N_MECH, 8))
    D_tire = np.zeros((4, 8))
    for i in range(4):
        B_road[10 + i, i] = kt / mw[i]
        B_road[10 + i, 4 + i] = ct / mw[i]
        D_tire[i, i] = 1.0
        D_tire[i, 4 + i] = ct / kt
    tdef = np.array([P[dyn.P_TDEF_F]] * 2 + [P[dyn.P_TDEF_R]] * 2)
    pd = plant.plant_damper
    valve_fit, fit_error = fit_valve(*_damper_table(D))
    wk_A, wk_B, wk_C = _wk_state_space()
    tc = P[dyn.P_TC0:dyn.P_TC0 + 6]
    return BoundModel(
        A=A, B_force=B_force, B_road=B_road, C_vel=C_vel, C_travel=C_travel, C_tire=C_tire,
        D_tire=D_tire, tire_static_m=tdef,
        travel_bump_m=np.array([P[dyn.P_WBUMP_F]] * 2 + [P[dyn.P_WBUMP_R]] * 2),
        travel_rebound_m=np.array([P[dyn.P_WREB_F]] * 2 + [P[dyn.P_WREB_R]] * 2),
        seat_xy=(float(P[dyn.P_SEAT]), float(P[dyn.P_SEAT + 1])),
        l_pitch=0.5 * float(tc[0] - tc[3]), l_roll=float(abs(tc[1])),
        wn=float(P[dyn.P_WN]), dead_time_s=float(pd.dead_time_s),
        current_min=float(pd.current_min_A), current_max=float(pd.current_max_A),
        current_sat=float(pd.current_saturation_A),
        friction_N=float(pd.friction_N), friction_v=float(pd.friction_velocity_m_per_s),
        valve_fit=valve_fit, valve_fit_error=fit_error, wk_A=wk_A, wk_B=wk_B, wk_C=wk_C,
        period_s=float(period_s), substeps=int(substeps))


def road_samples(plant, n_intervals: int, model: BoundModel) -> np.ndarray:
    """Road heights and vertical speeds under the four wheels (8 values) at every half substep:
    (n_intervals * substeps * 2 + 1, 8), from the plant's own road evaluation."""
    from plant_sim import dynamics as dyn  # noqa: PLC0415
    P, _, _, road = plant._kernel_args()
    half = 0.5 * model.h
    n = n_intervals * model.substeps * 2 + 1
    # the plant's road lookup also returns the longitudinal acceleration (out[8]): not modelled
    out = np.zeros((n, 9))
    for k in range(n):
        dyn._road(k * half, road, P, out[k])
    return np.ascontiguousarray(out[:, :8])


# --------------------------------------------------------------------------------------------
# The discrete model and its CasADi functions
# --------------------------------------------------------------------------------------------
def _continuous(m: BoundModel):
    """The model's linear part as xdot = Ac x + Bw (F, u, r), with its outputs
    y = (zdd, phidd, thdd, seat, a_wk) = Cy x + Dy (F, u, r); the valve force F enters as an
    input, which the damper law then closes."""
    nwk = m.wk_A.shape[0]
    nx = m.n_state
    Ac = np.zeros((nx, nx))
    Bw = np.zeros((nx, 16))          # inputs: force 4, command 4, road 8
    iv = slice(N_MECH, N_MECH + N_VALVE)
    iw = slice(N_MECH + N_VALVE, nx)
    Ac[:N_MECH, :N_MECH] = m.A
    Bw[:N_MECH, 0:4] = m.B_force
    Bw[:N_MECH, 8:16] = m.B_road
    # valve: current' = rate, rate' = wn^2 (u - current) - 2 wn rate
    Ac[N_MECH:N_MECH + 4, N_MECH + 4:N_MECH + 8] = np.eye(4)
    Ac[N_MECH + 4:N_MECH + 8, N_MECH:N_MECH + 4] = -m.wn ** 2 * np.eye(4)
    Ac[N_MECH + 4:N_MECH + 8, N_MECH + 4:N_MECH + 8] = -2.0 * m.wn * np.eye(4)
    Bw[N_MECH + 4:N_MECH + 8, 4:8] = m.wn ** 2 * np.eye(4)
    # body accelerations (rows 7, 8, 9 of qddot: heave, roll, pitch) and the seat's
    acc = np.zeros((3, nx + 16))
    acc[:, :nx] = Ac[7:10]
    acc[:, nx:] = Bw[7:10]
    xs, ys = m.seat_xy
    seat = acc[0] + ys * acc[1] - xs * acc[2]
    Ac[iw, iw] = m.wk_A
    Ac[iw, :] += np.outer(m.wk_B, seat[:nx])
    Bw[iw, :] = np.outer(m.wk_B, seat[nx:])
    out = np.zeros((5, nx + 16))
    out[:3] = acc
    out[3] = seat
    out[4, iw] = m.wk_C
    del iv
    return Ac, Bw, out[:, :nx], out[:, nx:]


def _discretise(Ac, Bw, h):
    """Exact discretisation over one step h: force and command held (zero-order hold), the road
    linear between its samples (first-order hold). x1 = Phi x0 + G0 w0 + G1 (r1 - r0) / h."""
    from scipy.linalg import expm  # noqa: PLC0415
    nx, nw = Bw.shape
    M = np.zeros((nx + nw + 8, nx + nw + 8))
    M[:nx, :nx] = Ac
    M[:nx, nx:nx + nw] = Bw
    M[nx + 8:nx + 16, nx + nw:] = np.eye(8)     # the road's rate drives the road inputs
    E = expm(M * h)
    return E[:nx, :nx], E[:nx, nx:nx + nw], E[:nx, nx + nw:]


class _Functions:
    """The model's symbolic pieces (CasADi SX): the damper law, one integration step of the
    discrete model, and that step accumulated over a drive (``simulate``)."""

    def __init__(self, model: BoundModel):
        import casadi as ca  # noqa: PLC0415
        self.ca = ca
        m = model
        self.model = m
        nx = m.n_state
        Ac, Bw, Cy, Dy = _continuous(m)
        Phi, G0, G1 = _discretise(Ac, Bw, m.h)
        self.Phi, self.G0, self.G1, self.Cy, self.Dy = Phi, G0, G1, Cy, Dy
        # The damper law: F = c(v, s) v + F_f tanh(v / v_f), c > 0 (passive by construction).
        v = ca.SX.sym("v", 4)
        current = ca.SX.sym("i", 4)
        s = (1.0 - ca.exp(-(current - m.current_min) / m.current_sat)) / (
            1.0 - math.exp(-(m.current_max - m.current_min) / m.current_sat))
        a = ca.sqrt(v * v + ABS_SMOOTHING_M_PER_S ** 2)
        compression = 0.5 * (1.0 + ca.tanh(v / DIRECTION_BLEND_M_PER_S))

        def ratio(end):
            comp = self._rational_sx(m.valve_fit[end, 0], a)
            reb = self._rational_sx(m.valve_fit[end, 1], a)
            return compression * comp + (1.0 - compression) * reb

        soft, firm = ratio(0), ratio(1)
        coeff = soft + s * (firm - soft)
        force = coeff * v + m.friction_N * ca.tanh(v / m.friction_v)
        self.damper = ca.Function("damper", [v, current], [force])
        # One step: the force from the state at the step's start (held over the step).
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", 4)
        r0 = ca.SX.sym("r0", 8)
        r1 = ca.SX.sym("r1", 8)
        vel = ca.mtimes(ca.DM(m.C_vel), x[:N_MECH])
        f_step = self.damper(vel, x[N_MECH:N_MECH + 4])
        w = ca.vertcat(f_step, u, r0)
        x_next = ca.mtimes(ca.DM(Phi), x) + ca.mtimes(ca.DM(G0), w) + ca.mtimes(ca.DM(G1), (r1 - r0) / m.h)
        y = ca.mtimes(ca.DM(Cy), x) + ca.mtimes(ca.DM(Dy), w)
        comfort = y[0] ** 2 + (m.l_pitch * y[2]) ** 2 + (m.l_roll * y[1]) ** 2 + y[4] ** 2
        self.step = ca.Function("step", [x, u, r0, r1], [x_next, ca.vertcat(y, f_step, vel, comfort)])
        self._sims = {}

    def simulate(self, x_init, u_steps, road_nodes):
        """The model from x_init over len(u_steps) steps (u_steps: (N, 4) the command acting over
        each step, road_nodes: (N + 1, 8)); returns the states (N + 1, nx) and per step
        (N, 14) the outputs: zdd, phidd, thdd, seat, a_wk, force 4, velocity 4, comfort."""
        n = u_steps.shape[0]
        sim = self._sims.get(n)
        if sim is None:
            sim = self._sims[n] = self.step.mapaccum(n)
        xs, sig = sim(self.ca.DM(x_init), self.ca.DM(u_steps.T), self.ca.DM(road_nodes[:-1].T),
                      self.ca.DM(road_nodes[1:].T))
        states = np.hstack([np.asarray(x_init, float).reshape(-1, 1), np.asarray(xs)]).T
        return states, np.asarray(sig).T

    @staticmethod
    def _rational_sx(log_coeffs, a):
        e = np.exp(np.asarray(log_coeffs, float))
        n = RATIONAL_ORDER + 1
        num = sum(float(e[k]) * a ** k for k in range(n))
        den = 1.0 + sum(float(e[n + k]) * a ** (k + 1) for k in range(RATIONAL_ORDER))
        return num / den

    def violations(self, tire, travel):
        """Soft-constraint slacks that a state needs: tire tension, travel beyond a stop (m)."""
        m = self.model
        tire = np.asarray(tire)
        travel = np.asarray(travel)
        return (np.maximum(0.0, -tire),
                np.maximum(0.0, np.maximum(travel - m.travel_bump_m, m.travel_rebound_m - travel)))

    def tire_and_travel(self, mech, road):
        """Tire deflection (m, positive = compressed) and wheel travel at states ``mech`` (n, 14)
        over road samples ``road`` (n, 8)."""
        m = self.model
        return (mech @ m.C_tire.T + road @ m.D_tire.T + m.tire_static_m, mech @ m.C_travel.T)


def _sparse(ca, matrix):
    """A constant matrix as a sparse DM (its exact zeros structural): the symbolic products then
    skip them."""
    return ca.sparsify(ca.DM(np.atleast_2d(np.asarray(matrix, float))))


def step_commands(model: BoundModel, commands: np.ndarray, u_before) -> np.ndarray:
    """The command acting over every integration step: period k's command from the dead time
    into period k on, the command before (``u_before``) until then."""
    n = commands.shape[0]
    d = model.dead_substeps
    idx = np.arange(n * model.substeps) - d
    full = np.vstack([np.asarray(u_before, float).reshape(1, 4), commands])
    return full[np.floor_divide(idx, model.substeps) + 1]


def _road_nodes(road: np.ndarray, k0: int, n: int, substeps: int) -> np.ndarray:
    """The road at the integration nodes of periods k0 .. k0 + n - 1 and the end: (n substeps + 1, 8)."""
    a = 2 * substeps * k0
    return road[a:a + 2 * substeps * n + 1:2]


@dataclass
class Evaluation:
    """A command sequence on the model: cost (and its parts) and the trajectory."""
    cost: float
    comfort: float
    lift_penalty: float
    stop_penalty: float
    states: np.ndarray       # (n + 1, nx) at the control period boundaries
    accel: np.ndarray        # (n * substeps, 5) zdd, phidd, thdd, seat, a_wk at every substep
    force: np.ndarray        # (n * substeps, 4) strut force
    velocity: np.ndarray     # (n * substeps, 4) strut velocity


def model_cost(fun: _Functions, road: np.ndarray, commands: np.ndarray, u_before=None,
               x_init=None) -> Evaluation:
    """The cost of ``commands`` ((n, 4), A, period k's command) on the model, from rest (or
    ``x_init``); ``u_before`` is the command acting before the first (default: the first).
    The soft constraints count at every period's start but the first (as the optimiser)."""
    m = fun.model
    commands = np.asarray(commands, float)
    n = commands.shape[0]
    x = np.zeros(m.n_state) if x_init is None else np.asarray(x_init, float).copy()
    if x_init is None:
        x[N_MECH:N_MECH + 4] = commands[0] if u_before is None else u_before
    u_prev = commands[0] if u_before is None else np.asarray(u_before, float)
    nodes = _road_nodes(road, 0, n, m.substeps)
    states, sig = fun.simulate(x, step_commands(m, commands, u_prev), nodes)
    period_states = states[::m.substeps]
    tire, travel = fun.tire_and_travel(period_states[1:n, :N_MECH], nodes[m.substeps:n * m.substeps:m.substeps])
    st, ss = fun.violations(tire, travel)
    comfort = float(np.sum(sig[:, 13])) * m.h / (n * m.period_s)
    lift = W_LIFT / n * float(np.sum(st ** 2))
    stop = W_STOP / n * float(np.sum(ss ** 2))
    return Evaluation(comfort + lift + stop, comfort, lift, stop, period_states, sig[:, :5],
                      sig[:, 5:9], sig[:, 9:13])


@dataclass
class WindowResult:
    commands: np.ndarray
    states: np.ndarray       # (n + 1, nx) at the period boundaries
    status: str
    iterations: int
    objective: float


class WindowSolver:
    """The NLP of one receding-horizon window of n control periods, built once and solved for any
    start state, previous command and road (its parameters).

    Variables: the state at every integration node, the valve force at every step, the commands,
    and the soft constraints' slacks at every period's start but the first. The dynamics are the
    exact discretisation of the linear part (equality constraints, linear), the damper law
    F = c(v, s) v + friction is the only non-linear constraint (elementwise, in each corner's
    strut velocity and current), and the cost is quadratic: the Hessian of the Lagrangian is
    block-diagonal with one 2 x 2 block per corner and step, and IPOPT's Newton steps are exact
    and cheap."""

    def __init__(self, fun: _Functions, n: int):
        ca = fun.ca
        m = fun.model
        self.fun, self.n = fun, n
        nx, ns = m.n_state, m.substeps
        N = n * ns
        self.N = N
        T = n * m.period_s        # the window's mean: the same scale whatever the drive's length
        X = ca.SX.sym("X", nx, N + 1)
        F = ca.SX.sym("F", 4, N)
        U = ca.SX.sym("U", 4, n)
        nslack = n - 1
        St = ca.SX.sym("St", 4, nslack)
        Ss = ca.SX.sym("Ss", 4, nslack)
        x_init = ca.SX.sym("x_init", nx)
        u_before = ca.SX.sym("u_before", 4)
        R = ca.SX.sym("R", 8, N + 1)
        # command over every step (the dead time delays each period's command)
        full = ca.horzcat(u_before, U)
        idx = np.floor_divide(np.arange(N) - m.dead_substeps, ns) + 1
        Usteps = ca.horzcat(*[full[:, int(i)] for i in idx])
        W = ca.vertcat(FORCE_SCALE_N * F, Usteps, R[:, :N])
        Xn = (ca.mtimes(_sparse(ca, fun.Phi), X[:, :N]) + ca.mtimes(_sparse(ca, fun.G0), W)
              + ca.mtimes(_sparse(ca, fun.G1), (R[:, 1:] - R[:, :N]) / m.h))
        g_dyn = ca.vec(X[:, 1:] - Xn)
        vel = ca.mtimes(_sparse(ca, m.C_vel), X[:N_MECH, :N])
        cur = X[N_MECH:N_MECH + 4, :N]
        g_force = ca.vec(F - fun.damper.map(N)(vel, cur) / FORCE_SCALE_N)
        g_init = X[:, 0] - x_init
        Y = ca.mtimes(_sparse(ca, fun.Cy), X[:, :N]) + ca.mtimes(_sparse(ca, fun.Dy), W)
        comfort = (ca.sumsqr(Y[0, :]) + m.l_pitch ** 2 * ca.sumsqr(Y[2, :]) + m.l_roll ** 2 * ca.sumsqr(Y[1, :])
                   + ca.sumsqr(Y[4, :]))
        objective = comfort * m.h / T + W_LIFT / n * ca.sumsqr(St) + W_STOP / n * ca.sumsqr(Ss)
        g_list = [g_init, g_dyn, g_force]
        lbg = [np.zeros(nx), np.zeros(nx * N), np.zeros(4 * N)]
        ubg = [np.zeros(nx), np.zeros(nx * N), np.zeros(4 * N)]
        if nslack > 0:
            cols = [k * ns for k in range(1, n)]
            mech = X[:N_MECH, cols]
            tire = ca.mtimes(_sparse(ca, m.C_tire), mech) + ca.mtimes(_sparse(ca, m.D_tire), R[:, cols]) + ca.repmat(ca.DM(m.tire_static_m), 1, nslack)
            travel = ca.mtimes(_sparse(ca, m.C_travel), mech)
            bump = ca.repmat(ca.DM(m.travel_bump_m), 1, nslack)
            reb = ca.repmat(ca.DM(m.travel_rebound_m), 1, nslack)
            g_list += [ca.vec(tire + St), ca.vec(travel - bump - Ss), ca.vec(reb - travel - Ss)]
            lbg += [np.zeros(4 * nslack), np.full(4 * nslack, -np.inf), np.full(4 * nslack, -np.inf)]
            ubg += [np.full(4 * nslack, np.inf), np.zeros(4 * nslack), np.zeros(4 * nslack)]
        w = ca.vertcat(ca.vec(X), ca.vec(F), ca.vec(U), ca.vec(St), ca.vec(Ss))
        p = ca.vertcat(x_init, u_before, ca.vec(R))
        self._sizes = (nx * (N + 1), 4 * N, 4 * n, 4 * nslack)
        lbw = np.concatenate([np.full(nx * (N + 1) + 4 * N, -np.inf), np.full(4 * n, m.current_min),
                              np.zeros(8 * nslack)])
        ubw = np.concatenate([np.full(nx * (N + 1) + 4 * N, np.inf), np.full(4 * n, m.current_max),
                              np.full(8 * nslack, np.inf)])
        self._bounds = {"lbx": lbw, "ubx": ubw, "lbg": np.concatenate(lbg), "ubg": np.concatenate(ubg)}
        self.solver = ca.nlpsol("bound_window", "ipopt", {"x": w, "f": objective, "g": ca.vertcat(*g_list), "p": p},
                                {"print_time": False,
                                 "ipopt": {"print_level": 0, "sb": "yes", "max_iter": IPOPT_MAX_ITER,
                                           "tol": IPOPT_TOL, "acceptable_iter": 0, "linear_solver": "mumps",
                                           "mu_strategy": "adaptive"}})

    def solve(self, road: np.ndarray, k0: int, x_init, u_before, guess_u: np.ndarray) -> WindowResult:
        fun, m, n, N = self.fun, self.fun.model, self.n, self.N
        nodes = _road_nodes(road, k0, n, m.substeps)
        if nodes.shape[0] != N + 1:
            raise BoundError("the road samples end before the window")
        guess_u = np.clip(np.asarray(guess_u, float), m.current_min, m.current_max)
        # The start guess: the model's own trajectory under the guessed commands (feasible).
        states, sig = fun.simulate(x_init, step_commands(m, guess_u, u_before), nodes)
        nslack = n - 1
        tire, travel = fun.tire_and_travel(states[m.substeps:N:m.substeps, :N_MECH], nodes[m.substeps:N:m.substeps])
        st, ss = fun.violations(tire, travel)
        w0 = np.concatenate([states.ravel(), sig[:, 5:9].ravel() / FORCE_SCALE_N, guess_u.ravel(),
                             st.ravel() if nslack else [], ss.ravel() if nslack else []])
        p = np.concatenate([np.asarray(x_init, float), np.asarray(u_before, float), nodes.ravel()])
        sol = self.solver(x0=w0, p=p, **self._bounds)
        stats = self.solver.stats()
        wopt = np.asarray(sol["x"]).ravel()
        nX, nF, nU, _ = self._sizes
        x_opt = wopt[:nX].reshape(N + 1, m.n_state)
        u_opt = np.clip(wopt[nX + nF:nX + nF + nU].reshape(n, 4), m.current_min, m.current_max)
        return WindowResult(u_opt, x_opt[::m.substeps], str(stats.get("return_status")),
                            int(stats.get("iter_count", 0)), float(sol["f"]))


_SOLVERS: dict = {}


def window_solver(fun: _Functions, n: int) -> WindowSolver:
    """The window NLP of n periods for this model, built once per process: it depends only on
    the vehicle's model (not on the road, the seed or the start), and building it is the costly
    part of a short drive."""
    m = fun.model
    key = (n, m.substeps, m.dead_substeps, m.period_s, m.current_min, m.current_max, m.current_sat,
           m.friction_N, m.friction_v, m.l_pitch, m.l_roll,
           *(np.asarray(a, float).tobytes() for a in (fun.Phi, fun.G0, fun.G1, fun.Cy, fun.Dy, m.C_vel,
                                                      m.C_tire, m.D_tire, m.C_travel, m.tire_static_m,
                                                      m.travel_bump_m, m.travel_rebound_m, m.valve_fit)))
    solver = _SOLVERS.get(key)
    if solver is None:
        solver = _SOLVERS[key] = WindowSolver(fun, n)
    return solver


def solve_window(fun: _Functions, road: np.ndarray, k0: int, n: int, x_init: np.ndarray,
                 u_before: np.ndarray, guess_u: np.ndarray) -> WindowResult:
    """One window on its own (a solver built for it): control periods k0 .. k0 + n - 1 from
    state x_init, the command u_before acting before k0 (fixed). The cost is normalised as in
    ``model_cost`` over the window."""
    return window_solver(fun, n).solve(
        road, k0, x_init, u_before, guess_u)


def _simulate_states(fun: _Functions, road, commands, k0, x_init, u_before):
    """Period-boundary states of the model under ``commands`` from period k0 on."""
    m = fun.model
    n = commands.shape[0]
    states, _ = fun.simulate(x_init, step_commands(m, np.asarray(commands, float), u_before),
                             _road_nodes(road, k0, n, m.substeps))
    return states[::m.substeps]


def optimise(fun: _Functions, road: np.ndarray, n_total: int, *, window: int, commit: int,
             initial_current: float, progress=None) -> dict:
    """Receding horizon with full preview over the whole drive: windows of ``window`` periods,
    ``commit`` of them kept each time, the next window starting from the model's state at the
    end of the kept part and from the solved tail as its start guess. Every window has the same
    length (one NLP): the last one previews the road past the drive's end, so ``road`` must reach
    ``n_total + window`` periods. A window over a flat road from rest is not solved: there the
    model does not move whatever the commands, which stay at ``initial_current``."""
    m = fun.model
    if not 0 < commit <= window:
        raise BoundError("the committed part of a window must be positive and not longer than the window")
    if road.shape[0] < 2 * m.substeps * (n_total + window) + 1:
        raise BoundError("the road samples must reach one window past the drive's end")
    nx = m.n_state
    commands = np.zeros((n_total, 4))
    x = np.zeros(nx)
    u_before = np.full(4, float(m.current_min))   # the drivers start de-energised (softest)
    x[N_MECH:N_MECH + 4] = u_before
    guess = np.full((n_total + window, 4), float(initial_current))
    windows = []
    k0 = 0
    while k0 < n_total:
        keep = min(commit, n_total - k0)
        nodes = _road_nodes(road, k0, window, m.substeps)
        if not np.any(nodes) and not np.any(x[:N_MECH]) and not np.any(x[N_MECH + N_VALVE:]):
            res = WindowResult(guess[k0:k0 + window].copy(), None, "flat_road_at_rest", 0, 0.0)
        else:
            res = window_solver(fun, window).solve(road, k0, x, u_before, guess[k0:k0 + window])
        commands[k0:k0 + keep] = res.commands[:keep]
        # The solved tail is the next window's start guess.
        guess[k0 + keep:k0 + window] = res.commands[keep:]
        x = _simulate_states(fun, road, res.commands[:keep], k0, x, u_before)[-1]
        u_before = res.commands[keep - 1]
        windows.append({"start_s": round(k0 * m.period_s, 6), "periods": window, "kept": keep,
                        "status": res.status, "iterations": res.iterations})
        if progress is not None:
            progress(windows[-1])
        k0 += keep
    return {"commands": commands, "windows": windows}


# --------------------------------------------------------------------------------------------
# The full plant
# --------------------------------------------------------------------------------------------
def make_plant(vehicle, track_obj, speed: float, seed: int, record_hz: float):
    """The full plant with its own semi-active damper, starting at rest as ``hil run`` does;
    ``vehicle``: a ``plant_sim.params`` preset name, TOML file or VehicleParams."""
    from firmware_py.types import ControlMode  # noqa: PLC0415
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415
    return VehiclePlant(vehicle, track_obj, speed, seed, damper="semi-active", record_hz=record_hz,
                        mode_request=int(ControlMode.SAFE), start_at_rest=True)


def replay_in_plant(plant, commands: np.ndarray, period_s: float):
    """Drive the full plant with ``commands`` (period k's command reaching the drivers at k P,
    as a controller's DAMPER_CMD would) to the end; returns the plant."""
    for k, cmd in enumerate(commands):
        plant.apply_currents(cmd, k * period_s)
    plant.advance(commands.shape[0] * period_s)
    return plant


def model_vs_plant(evaluation: Evaluation, record, model: BoundModel, settle_s: float) -> dict:
    """R.m.s. of the model's minus the plant's body accelerations at the plant's record instants
    (the model's substeps are the plant's 2 ms record grid), from ``settle_s`` on."""
    t_model = np.arange(evaluation.accel.shape[0]) * model.h
    t_plant = np.asarray(record.t)
    out = {}
    for name, col, plant_sig in (("heave", 0, record.heave_acc), ("roll", 1, record.roll_acc),
                                 ("pitch", 2, record.pitch_acc)):
        mod = np.interp(t_plant, t_model, evaluation.accel[:, col])
        keep = t_plant >= settle_s
        err = mod[keep] - np.asarray(plant_sig)[keep]
        ref = float(np.sqrt(np.mean(np.asarray(plant_sig)[keep] ** 2)))
        e = float(np.sqrt(np.mean(err ** 2)))
        out[f"{name}_rms_error"] = e
        out[f"{name}_rms_error_rel"] = e / ref if ref > 0 else None
        out[f"{name}_rms_model"] = float(np.sqrt(np.mean(mod[keep] ** 2)))
        out[f"{name}_rms_plant"] = ref
    return out


# --------------------------------------------------------------------------------------------
# The verb
# --------------------------------------------------------------------------------------------
def run_bound(config, track: str, speed_kmh: float | None, seed: int, out_dir: Path | str, *,
              duration_s: float | None = None, window_s: float = DEFAULT_WINDOW_S,
              commit_s: float = DEFAULT_COMMIT_S, initial_current_A: float | None = None,
              settle_s: float | None = None, vehicle: str = "nominal", progress=None) -> dict:
    """The bound of one case: writes metrics.json (replay in the full plant), bound.json and
    commands.csv into out_dir; returns bound.json's content."""
    from hil import metrics as metrics_mod  # noqa: PLC0415
    from hil.harness import (DEFAULT_SETTLE_S, RECORD_HZ, metrics_window, record_from_plant,  # noqa: PLC0415
                             resolve_run, track_is_flat_over)
    from hil.record import BusTrace  # noqa: PLC0415
    from plant_sim.params import load_vehicle  # noqa: PLC0415
    from plant_sim.vehicle import drive_profile  # noqa: PLC0415

    wall0 = time.perf_counter()
    out_dir = Path(out_dir)
    track_obj, speed, on_track = resolve_run(track, speed_kmh, duration_s, seed)
    period = float(config.runtime.period_s)
    vehicle_params = load_vehicle(vehicle)
    drive = drive_profile(vehicle_params, speed, True)
    settle = DEFAULT_SETTLE_S if settle_s is None else float(settle_s)
    # the same metrics window and run length as hil run
    window = metrics_window(drive, on_track, settle, ramp_is_flat=track_is_flat_over(track_obj, drive.ramp_m))
    duration = round(window["end_s"] / period) * period
    window["end_s"] = duration
    if window_s <= 0 or commit_s <= 0 or commit_s > window_s:
        raise BoundError("--window and --commit must be > 0 s with --commit <= --window")
    n_total = int(round(duration / period))
    if n_total < 2:
        raise BoundError(f"a drive of {duration} s is shorter than two control periods")
    plant = make_plant(vehicle_params, track_obj, speed, seed, RECORD_HZ)
    model = linearise_plant(plant, period)
    if abs(model.dead_substeps * model.h - model.dead_time_s) > 1e-9:
        raise BoundError(f"the valve dead time {model.dead_time_s} s is not a multiple of the model step {model.h} s")
    fun = _Functions(model)
    window_periods = max(1, int(round(window_s / period)))
    road = road_samples(plant, n_total + window_periods, model)
    start = 0.5 * (model.current_min + model.current_max) if initial_current_A is None else float(initial_current_A)
    opt = optimise(fun, road, n_total, window=window_periods,
                   commit=max(1, int(round(commit_s / period))), initial_current=start, progress=progress)
    commands = opt["commands"]
    u0 = np.full(4, model.current_min)
    ev = model_cost(fun, road, commands, u_before=u0)
    _check_feasible(model, commands, ev)
    solve_s = time.perf_counter() - wall0

    replay_in_plant(plant, commands, period)
    record = record_from_plant(plant, config)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = metrics_mod.run_metrics(
        record, BusTrace(), controller=BOUND_CONTROLLER, track=track, speed_kmh=speed,
        duration_s=on_track, seed=seed, settle_s=settle, window=window,
        timing_basis="no bus: the optimal command sequence drives the plant's damper drivers in "
                     "process, each period's command at the period's start",
        cycle_lateness_s=[], overruns=0)
    result["vehicle"] = vehicle_params.name
    result["simulated_s"] = round(duration, 9)
    result["bus"] = "none"
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=1) + "\n", "utf-8")
    with open(out_dir / "commands.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s"] + [f"current_{c}_A" for c in CORNERS])
        for k, cmd in enumerate(commands):
            w.writerow([f"{k * period:.6f}"] + [f"{v:.9g}" for v in cmd])
    statuses = sorted({w["status"] for w in opt["windows"]})
    bound = {
        "track": track, "speed_kmh": speed, "seed": seed, "vehicle": vehicle_params.name,
        "duration_s": on_track, "simulated_s": duration, "window": window,
        "cost": ev.cost, "cost_comfort": ev.comfort, "cost_lift_off": ev.lift_penalty,
        "cost_end_stop": ev.stop_penalty,
        "model_rms": {"heave": _rms(ev.accel[:, 0]), "roll": _rms(ev.accel[:, 1]),
                      "pitch": _rms(ev.accel[:, 2]), "seat_wk": _rms(ev.accel[:, 4])},
        "solver": {"name": "casadi/ipopt (mumps), direct multiple shooting, receding horizon with full preview",
                   "status": statuses[0] if len(statuses) == 1 else ",".join(statuses),
                   "all_windows_solved": all(w["status"] == "Solve_Succeeded" for w in opt["windows"]),
                   "iterations": int(sum(w["iterations"] for w in opt["windows"])),
                   "windows": opt["windows"], "window_s": window_s, "commit_s": commit_s,
                   "initial_current_A": start, "wall_s": round(solve_s, 1)},
        "model_error": model_vs_plant(ev, record, model, window["start_s"]),
        "plant": {k: result[k] for k in ("heave_rms", "pitch_rms", "roll_rms", "aw_seat", "lift_off_s",
                                         "end_stop_hits_total", "rattlespace_max_pct")},
        "constraints": {"current_range_A": [model.current_min, model.current_max],
                        "command_min_A": float(commands.min()), "command_max_A": float(commands.max()),
                        "passivity_min_force_times_velocity_W": float(np.min(ev.force * ev.velocity)),
                        "max_tire_tension_m": float(ev.lift_penalty), "valve_dead_time_s": model.dead_time_s,
                        "valve_wn_rad_s": model.wn, "period_s": period},
        "definitions": {
            "cost": "mean over the drive of zdd^2 + (l_pitch thetadd)^2 + (l_roll phidd)^2 + a_wk,seat^2 "
                    f"[(m/s^2)^2], l_pitch = {model.l_pitch:g} m (half wheelbase), l_roll = {model.l_roll:g} m "
                    f"(half track), + {W_LIFT:g} mean(tire tension^2) + {W_STOP:g} mean(travel beyond a stop^2) [m^2]",
            "model": "the plant linearised at its static equilibrium + its valve damper c(v, s) v + friction "
                     "(no series compliance) + valve dead time and 2nd-order response + seat Wk (no 100 Hz "
                     "low-pass); see hil/bound.py",
            "model_error": "r.m.s. of model minus plant body accelerations, same commands, t >= settle",
        },
    }
    bound = _json_clean(bound)
    bound["solver"]["wall_s"] = round(solve_s, 1)
    (out_dir / "bound.json").write_text(json.dumps(bound, indent=1) + "\n", "utf-8")
    return bound


def _check_feasible(model: BoundModel, commands: np.ndarray, ev: Evaluation) -> None:
    if commands.min() < model.current_min - 1e-9 or commands.max() > model.current_max + 1e-9:
        raise AssertionError("the bound's commands left the current range")
    if np.min(ev.force * ev.velocity) < 0.0:
        raise AssertionError("the bound's model damper produced power")


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


def _json_clean(obj):
    if isinstance(obj, dict):
        return {k: _json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(f"{float(obj):.6g}")
    if isinstance(obj, np.integer):
        return int(obj)
    return obj

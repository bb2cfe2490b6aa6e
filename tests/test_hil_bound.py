"""The clairvoyant bound (hil.bound): feasibility, optimality against feasible points of the same
problem (fixed settings, sky-ra's own commands), determinism and independence of the start.

Kept short: one 0.15 s window 1 s after the vehicle is on iso-rough at 10 km/h, started from the model's state under
a fixed 1 A setting."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("casadi")

from firmware_py.config import load_config  # noqa: E402
from hil import bound  # noqa: E402
from hil.harness import RECORD_HZ, resolve_run, run_closed_loop  # noqa: E402
from hil.record import read_bus_trace  # noqa: E402

from plant_sim.params import load_vehicle  # noqa: E402
from plant_sim.vehicle import drive_profile  # noqa: E402

PERIOD = 0.01
# window start: 1 s after both axles are on the track (the vehicle drives off from rest first)
K0 = int(round((drive_profile(load_vehicle("nominal"), 10.0, True).on_track_s + 1.0) / PERIOD))
N = 15            # window length (control periods)


@pytest.fixture(scope="module")
def problem():
    config = load_config(None)
    track, speed, _ = resolve_run("iso-rough", 10.0, None, 1)
    plant = bound.make_plant("nominal", track, speed, 1, RECORD_HZ)
    model = bound.linearise_plant(plant, PERIOD)
    fun = bound._Functions(model)
    road = bound.road_samples(plant, K0 + N + 1, model)
    u_before = np.full(4, 1.0)
    x0 = np.zeros(model.n_state)
    x0[bound.N_MECH:bound.N_MECH + 4] = 1.0
    x_init = bound._simulate_states(fun, road, np.full((K0, 4), 1.0), 0, x0, u_before)[-1]
    return {"config": config, "plant": plant, "model": model, "fun": fun, "road": road, "x_init": x_init, "u_before": u_before}


def _window_cost(p, commands):
    """The window's cost on the model: the cost the solver minimises, for any command sequence."""
    fun, road, m = p["fun"], p["road"], p["model"]
    # the road from the window's start on: model_cost counts periods from its first row
    return bound.model_cost(fun, road[2 * m.substeps * K0:], commands, u_before=p["u_before"], x_init=p["x_init"])


def _solve(p, start_current):
    return bound.solve_window(p["fun"], p["road"], K0, N, p["x_init"], p["u_before"],
                              np.full((N, 4), start_current))


@pytest.fixture(scope="module")
def solution(problem):
    return _solve(problem, 1.0)


def test_valve_law_only_dissipates_and_fits_the_plant_damper(problem):
    fun, m = problem["fun"], problem["model"]
    for current in (0.0, 0.7, 2.0):
        for v in np.linspace(-1.5, 1.5, 61):
            force = np.asarray(fun.damper(np.full(4, v), np.full(4, current))).ravel()
            assert np.all(force * v >= 0.0)
    for name, err in m.valve_fit_error.items():
        if isinstance(err, dict):
            assert err["rms_rel"] < 0.05, name


def test_discrete_model_matches_the_continuous_one_at_a_finer_step(problem):
    """The exact discretisation with the force held over a step: halving the step changes a
    fixed setting's cost by little (the held force is not what decides the bound)."""
    m = problem["model"]
    fine = bound._Functions(bound.BoundModel(**{**m.__dict__, "substeps": 2 * m.substeps}))
    coarse_cost = _window_cost(problem, np.full((N, 4), 1.0)).cost
    road = bound.road_samples(problem["plant"], K0 + N + 1, fine.model)
    fine_cost = bound.model_cost(fine, road[4 * m.substeps * K0:], np.full((N, 4), 1.0),
                                 u_before=problem["u_before"], x_init=problem["x_init"]).cost
    assert abs(fine_cost - coarse_cost) <= 0.05 * coarse_cost


def test_the_linearised_plant_has_its_body_and_wheel_modes(problem):
    freqs = np.abs(np.linalg.eigvals(problem["model"].A).imag) / (2 * np.pi)
    assert np.any((freqs > 0.7) & (freqs < 1.5))      # body modes
    assert np.any((freqs > 7.0) & (freqs < 12.0))     # wheel hop


def test_bound_is_feasible(problem, solution):
    m = problem["model"]
    assert solution.commands.shape == (N, 4)
    assert solution.commands.min() >= m.current_min and solution.commands.max() <= m.current_max
    ev = _window_cost(problem, solution.commands)
    assert np.min(ev.force * ev.velocity) >= 0.0


def test_bound_no_worse_than_any_fixed_setting(problem, solution):
    opt = _window_cost(problem, solution.commands).cost
    for current in (0.0, 0.5, 1.0, 1.5, 2.0):
        fixed = _window_cost(problem, np.full((N, 4), current)).cost
        assert opt <= fixed * (1 + 1e-6), current


@pytest.mark.parametrize("controller", ["sky-ra", "comfort-ra"])
def test_bound_no_worse_than_a_shipped_controller_on_the_same_model(problem, solution, tmp_path_factory,
                                                                     controller):
    out = tmp_path_factory.mktemp(controller)
    run_closed_loop(problem["config"], controller, "iso-rough", 10.0, (K0 + N + 2) * PERIOD, 1,
                    out_dir=out, write_report=False)
    trace = read_bus_trace(out / "can.log")
    # A command stamped k P acts as period k's command.
    index = np.rint(trace.cmd_t / PERIOD).astype(int)
    sky = np.zeros((K0 + N + 2, 4))
    for k, cmd in zip(index, trace.cmd_current_A):
        sky[k:] = cmd
    sky_window = sky[K0:K0 + N]
    assert np.ptp(sky_window) > 0.0       # the controller really switched in this window
    opt = _window_cost(problem, solution.commands).cost
    assert opt <= _window_cost(problem, sky_window).cost * (1 + 1e-6)


def test_same_problem_same_result(problem, solution):
    again = _solve(problem, 1.0)
    assert np.array_equal(again.commands, solution.commands)


def test_two_starting_points_reach_the_same_cost(problem, solution):
    low = _window_cost(problem, _solve(problem, 0.2).commands).cost
    high = _window_cost(problem, _solve(problem, 1.8).commands).cost
    assert abs(low - high) <= 0.02 * min(low, high)

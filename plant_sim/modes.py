"""Undamped natural frequencies of the plant linearised at its static equilibrium.

The Jacobian of the plant's own equations of motion (``dynamics.derivative``, dampers and tire
damping off, actuator ignored) with respect to the seven positions is taken by central
differences at the equilibrium (zero velocity, so Lagrange's velocity terms vanish); the
eigenvalues of -d qddot / dq are omega^2 (scipy eig). Each mode is named by where its kinetic
energy sits: body heave, roll or pitch, or the wheels (wheel hop, four modes).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from plant_sim import dynamics as dyn
from plant_sim.params import VehicleParams
from plant_sim.tracks import Track

# Positions are perturbed by this much (m or rad): far inside the linear range, far above rounding.
JACOBIAN_STEP = 1e-6


def _flat_track() -> Track:
    z = np.zeros(4)
    return Track("flat", 0.0, 1.0, z, z, 3.0, 1.0, "flat road")


def linearised_stiffness(vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, M_kin): A = d qddot / dq (7 x 7) at the equilibrium, and the kinetic-energy weights
    used to classify modes (diagonal of the mass matrix)."""
    from plant_sim.vehicle import VehiclePlant  # noqa: PLC0415 (vehicle imports this module's users)

    plant = VehiclePlant(vehicle, _flat_track(), speed_kmh=0.0, damper="none", record_hz=0.0, start_at_rest=False)
    plant.params[dyn.P_CT] = 0.0
    x0 = plant.state.copy()
    args = plant._kernel_args()
    xdot = np.zeros(dyn.N_STATE)
    diag = np.zeros(dyn.N_DIAG)
    currents = np.zeros(4)
    A = np.zeros((dyn.N_Q, dyn.N_Q))
    for j in range(dyn.N_Q):
        cols = []
        for sign in (1.0, -1.0):
            x = x0.copy()
            x[j] += sign * JACOBIAN_STEP
            dyn.derivative(0.0, x, xdot, *args, currents, diag)
            cols.append(xdot[dyn.N_Q:2 * dyn.N_Q].copy())
        A[:, j] = (cols[0] - cols[1]) / (2.0 * JACOBIAN_STEP)
    M = np.zeros((3, 3))
    ra = np.zeros(5)
    dyn._mass_matrix_at(np.zeros(4), args[0], args[1], M, ra)
    v = vehicle.vehicle
    weights = np.array([M[0, 0], M[1, 1], M[2, 2], v.mass_wheel_front_kg, v.mass_wheel_front_kg,
                        v.mass_wheel_rear_kg, v.mass_wheel_rear_kg])
    return A, weights


def natural_frequencies(vehicle: VehicleParams) -> dict:
    """{heave_hz, pitch_hz, roll_hz, wheel_hop_hz (list of 4, ascending), all_hz}."""
    A, weights = linearised_stiffness(vehicle)
    eigvals, vecs = scipy.linalg.eig(-A)
    omega2 = eigvals.real
    if np.any(omega2 <= 0.0):
        raise ValueError(f"the linearised plant is not stable at its equilibrium: omega^2 = {omega2}")
    freqs = np.sqrt(omega2) / (2.0 * math.pi)
    energy = weights[:, None] * np.abs(vecs.real) ** 2
    share = energy / energy.sum(axis=0)
    body = {"heave_hz": 0, "roll_hz": 1, "pitch_hz": 2}
    result: dict = {}
    taken = set()
    for key, dof in body.items():
        order = np.argsort(-share[dof])
        mode = next(int(k) for k in order if int(k) not in taken)
        taken.add(mode)
        result[key] = float(freqs[mode])
    hop = sorted(float(freqs[k]) for k in range(len(freqs)) if k not in taken)
    result["wheel_hop_hz"] = hop
    result["all_hz"] = sorted(float(f) for f in freqs)
    return result

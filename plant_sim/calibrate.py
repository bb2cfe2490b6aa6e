"""Calibration of spring, tire and inertias to the reference's natural frequencies (THEORY.md §7).

Unknowns: wheel spring rate k (front = rear), tire stiffness k_t, body inertias I_xx and I_yy
about the CG. Targets: heave 0.94 Hz, pitch 0.87 Hz, roll 1.33 Hz and the in-phase wheel hop
8.95 Hz of the virtual prototype, from ``modes.natural_frequencies`` of THIS plant (so the roll
axis, the linkage's contact-point motion and the anti-roll bars are included). Masses, geometry
and anti-roll bars stay as configured. ``python -m plant_sim calibrate`` prints the result.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize

from plant_sim.modes import natural_frequencies
from plant_sim.params import VehicleParams

TARGETS_HZ = {"heave_hz": 0.94, "pitch_hz": 0.87, "roll_hz": 1.33, "wheel_hop_hz": 8.95}


def _with(config: VehicleParams, k: float, kt: float, ixx: float, iyy: float) -> VehicleParams:
    susp = dataclasses.replace(config.suspension, spring_rate_wheel_front_N_per_m=k,
                               spring_rate_wheel_rear_N_per_m=k, tire_stiffness_N_per_m=kt)
    veh = dataclasses.replace(config.vehicle, inertia_xx_kg_m2=ixx, inertia_yy_kg_m2=iyy)
    return dataclasses.replace(config, suspension=susp, vehicle=veh)


def _frequencies(config: VehicleParams) -> np.ndarray:
    f = natural_frequencies(config)
    # the in-phase wheel-hop modes are the two lowest (the anti-roll bars stiffen the others)
    return np.array([f["heave_hz"], f["pitch_hz"], f["roll_hz"], float(np.mean(f["wheel_hop_hz"][:2]))])


def calibrate(config: VehicleParams) -> dict:
    target = np.array(list(TARGETS_HZ.values()))
    s, v = config.suspension, config.vehicle
    x0 = np.log([s.spring_rate_wheel_front_N_per_m, s.tire_stiffness_N_per_m, v.inertia_xx_kg_m2, v.inertia_yy_kg_m2])

    def residual(logx):
        k, kt, ixx, iyy = np.exp(logx)
        return _frequencies(_with(config, k, kt, ixx, iyy)) / target - 1.0

    sol = scipy.optimize.least_squares(residual, x0, xtol=1e-10, ftol=1e-10)
    k, kt, ixx, iyy = (float(x) for x in np.exp(sol.x))
    calibrated = _with(config, k, kt, ixx, iyy)
    return {"spring_rate_wheel_N_per_m": k, "tire_stiffness_N_per_m": kt, "inertia_xx_kg_m2": ixx,
            "inertia_yy_kg_m2": iyy, "frequencies": natural_frequencies(calibrated)}

"""The plant's truth at the control rate: what the controller should have known, sampled where it
sampled its sensors.

``TruthRecorder.sample(plant)`` is called once per control period in the lockstep harness, right
after the plant was advanced to that cycle's sensor sampling instant (``plant.sensor_frames``),
so row k holds the physical state the controller's cycle k + 1 measured. It reads the plant
in-process through its public state (``VehiclePlant.state``, ``evaluate_now()``, ``tc_design``
and the layout constants of ``plant_sim.dynamics``); nothing travels through the controller's
code. ``hil run`` writes it as ``truth.npz`` beside ``metrics.json``.

Keys of ``truth.npz`` (SI units; (n,) per cycle, (n, 4) per corner in ``corners`` order
fl, fr, rl, rr; world z up +; names follow the plant's recorder channels where it has one):

=============================  ==========  =====================================================
``t``                          (n,)        sampling instant of the cycle's sensors, s
``z``                          (n,)        body CG height change from the static equilibrium, m
``phi``, ``theta``             (n,)        body roll and pitch (ISO 8855), rad
``zdot``                       (n,)        body CG heave velocity, m/s
``phidot``, ``thetadot``       (n,)        roll and pitch angle rates, rad/s
``body_rate``                  (n, 3)      body angular velocity in body axes (p, q, r), rad/s
``z1``, ``z1dot``              (n, 4)      wheel (tire contact point) height change and velocity
``wheel_travel``               (n, 4)      wheel travel, bump +, m
``strut_defl``                 (n, 4)      strut deflection, compression +, m
``body_corner_velocity``       (n, 4)      vertical velocity of the body point above each design
                                           tire contact (rigid body: zdot + d/dt(R3 . r_i)), m/s
``relative_velocity``          (n, 4)      body_corner_velocity - z1dot (wheel side, extension +:
                                           the sign of the skyhook decision), m/s
``damper_velocity``            (n, 4)      damper (strut) velocity, compression +, m/s
``damper_force``               (n, 4)      damper force along the strut, + resisting compression, N
``tire_force``                 (n, 4)      vertical tire load (>= 0), N
``current_commanded``          (n, 4)      current command in force at the drivers, A
``current_delivered``          (n, 4)      current in the damper valves (after the actuator), A
``corners``                    (4,)        corner names
``period_s``                   ()          control period, s
=============================  ==========  =====================================================

``ideal_skyhook_decision(truth)`` is the reference every join-while-driving score uses: the
semi-active skyhook wants damping at a corner exactly when the body corner velocity and the
relative velocity have the same sign (the damper force then opposes the body's motion).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

CORNERS = ("fl", "fr", "rl", "rr")
SCALAR_KEYS = ("t", "z", "phi", "theta", "zdot", "phidot", "thetadot")
CORNER_KEYS = ("z1", "z1dot", "wheel_travel", "strut_defl", "body_corner_velocity",
               "relative_velocity", "damper_velocity", "damper_force", "tire_force",
               "current_commanded", "current_delivered")
VECTOR_KEYS = ("body_rate",)
KEYS = SCALAR_KEYS + VECTOR_KEYS + CORNER_KEYS


class TruthRecorder:
    """Rows of the plant's truth, one per control period (see the module docstring for keys)."""

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self._rows: list[np.ndarray] = []
        self._contacts: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self._rows)

    def sample(self, plant) -> None:
        """One row from the plant's current state (call after ``plant.sensor_frames``)."""
        from plant_sim import dynamics as dyn  # noqa: PLC0415  (the plant is optional for hil)
        if self._contacts is None:
            front, rear = np.asarray(plant.tc_design, float)
            # design tire contacts relative to the CG, body axes; the right side mirrors y
            self._contacts = np.array([front, front * (1, -1, 1), rear, rear * (1, -1, 1)])
        x = plant.state
        xdot, diag = plant.evaluate_now()
        nq = dyn.N_Q
        z, phi, theta = x[0], x[1], x[2]
        zdot, phidot, thetadot = x[nq], x[nq + 1], x[nq + 2]
        sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
        # d/dt of the third row of R = R_y(theta) R_x(phi): (-st, ct sp, ct cp)
        d_row = np.array([-ct * thetadot,
                          -st * sp * thetadot + ct * cp * phidot,
                          -st * cp * thetadot - ct * sp * phidot])
        corner_velocity = zdot + self._contacts @ d_row
        wheel_velocity = x[nq + 3:nq + 7]
        row = np.concatenate((
            [plant.time_s, z, phi, theta, zdot, phidot, thetadot],
            [phidot, thetadot * cp, -thetadot * sp],
            x[3:7], wheel_velocity,
            diag[dyn.D_TRAVEL:dyn.D_TRAVEL + 4], diag[dyn.D_DEFL:dyn.D_DEFL + 4],
            corner_velocity, corner_velocity - wheel_velocity,
            diag[dyn.D_DVEL:dyn.D_DVEL + 4], diag[dyn.D_DFORCE:dyn.D_DFORCE + 4],
            diag[dyn.D_TIRE:dyn.D_TIRE + 4],
            plant.commanded_currents_A, x[14:18]))
        self._rows.append(row)

    def arrays(self) -> dict[str, np.ndarray]:
        data = np.array(self._rows, float).reshape(len(self._rows), -1)
        out: dict[str, np.ndarray] = {}
        col = 0
        for key in SCALAR_KEYS:
            out[key] = data[:, col].copy()
            col += 1
        out["body_rate"] = data[:, col:col + 3].copy()
        col += 3
        for key in CORNER_KEYS:
            out[key] = data[:, col:col + 4].copy()
            col += 4
        out["corners"] = np.array(CORNERS)
        out["period_s"] = np.array(self.period_s)
        return out

    def save(self, path: Path | str) -> None:
        np.savez_compressed(path, **self.arrays())


def load_truth(path: Path | str) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {name: data[name] for name in data.files}


def ideal_skyhook_decision(truth: dict) -> np.ndarray:
    """(n, 4): +1 where the skyhook wants the damper firm (body corner velocity and relative
    velocity of the same sign), -1 where it wants it soft, 0 where either velocity is zero."""
    return np.sign(truth["body_corner_velocity"] * truth["relative_velocity"])

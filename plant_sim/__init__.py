"""Plant simulator: full vehicle with linkage kinematics, unilateral tires, end stops, semi-active
dampers and the vehicle's CAN sensors, on synthetic test tracks (THEORY.md §2, §6-8).

The names below are imported on first use: ``python -m plant_sim --version`` (and the
missing-extra message) must work without the [sim] extra's numba and scipy."""
from __future__ import annotations

import importlib

_EXPORTS = {"TRACKS": "plant_sim.tracks", "Track": "plant_sim.tracks", "make_track": "plant_sim.tracks",
            "VehiclePlant": "plant_sim.vehicle"}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'plant_sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)

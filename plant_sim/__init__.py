"""Plant simulator: full vehicle with linkage kinematics, unilateral tires, end stops, semi-active
dampers and the vehicle's CAN sensors, on synthetic test tracks (THEORY.md §2, §6-8)."""
from plant_sim.tracks import TRACKS, Track, make_track
from plant_sim.vehicle import VehiclePlant

__all__ = ["TRACKS", "Track", "make_track", "VehiclePlant"]

"""Control law of the semi-active suspension: estimation, skyhook (S-A CG / S-A RA), warp-zero
allocation and damper currents. Entry point: ``firmware_py.control.law.ControlLaw``."""
from firmware_py.control.law import ControlLaw, ControlOutput

__all__ = ["ControlLaw", "ControlOutput"]

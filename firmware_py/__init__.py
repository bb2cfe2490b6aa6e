"""Semi-active suspension controller runtime: roll-axis skyhook over CAN."""
__version__ = "0.1.0"

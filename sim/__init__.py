"""The simulated world: the single-process mission simulator (and, later, MAVLink vehicles)."""

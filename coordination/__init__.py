"""pacekeeper's pure core: coordination and avoidance laws, paths, graphs, faults, mission schema.

No I/O and no clock here: agents, the ground station and the simulator all call these
functions with their own clock and transport.
"""

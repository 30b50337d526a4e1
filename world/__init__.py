"""The simulated world of a networked run: the processes that stand in for the real one. The
MAVLink 2 vehicle (``vehicle``: SITL-like, an ArduPilot or PX4 persona, real sockets, signed),
the non-cooperative obstacle (``obstacle``) and its ADS-B transponder (``traffic``)."""

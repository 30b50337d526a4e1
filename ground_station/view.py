"""What the ground station shows of the fleet while a run goes: one frame every few ticks, for a
live view (the command line serves it on a Foxglove WebSocket: pacekeeper/report/foxglove_view.py).
Pure data; the station never waits on whoever watches."""

from __future__ import annotations

from dataclasses import dataclass, field

VIEW_EVERY = 5  # ticks between two frames (10 Hz of mission time at 50 Hz)


@dataclass(frozen=True)
class FleetFrame:
    t_s: float  # mission time
    positions_enu_m: dict  # vehicle -> (x, y, z): its own telemetry, or its plan at its gamma without MAVLink
    gammas: dict  # vehicle -> gamma [s], the virtual leaders' included
    pace: float
    pace_o: float | None  # the obstacle's estimated pace (eq. 14)
    obstacle_enu_m: tuple | None  # where the trusted obstacle report puts it
    events: list = field(default_factory=list)  # fleet events since the last frame
    truth: bool = True  # False: positions are plans (no vehicle telemetry to read)

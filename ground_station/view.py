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


def fleet_frame(mission, remote: list[str], snap, d, gammas: dict, obstacle_meas, events: list) -> FleetFrame:
    """One frame from a tick's snapshot and decision: the vehicles where their own telemetry puts
    them (their plans at their gammas without it), ``gammas`` (every vehicle's, the virtual
    leaders' and the proxies' included), the pace, the trusted obstacle report, the new events."""
    t_s = snap.t_s
    pos = {}
    for vid in remote:
        seen = snap.truth.get(vid) if snap.truth is not None else None
        if seen is not None:
            pos[vid] = tuple(float(x) for x in seen.pos_enu_m)
        elif snap.truth is None and vid in gammas:
            pos[vid] = tuple(float(x) for x in mission.vehicle(vid).trajectory.position_enu_m(gammas[vid])[0])
    return FleetFrame(t_s, pos, gammas, d.pace.pace, d.estimate.pace_o if d.estimate else None,
                      tuple(float(x) for x in obstacle_meas.pos_enu_m) if obstacle_meas is not None else None,
                      list(events), truth=snap.truth is not None)

"""The ground station's pace decision for one tick: schedule, avoidance law, eq. 19-20 limits.

Shared by the single-process simulator and the networked ground station so the two cannot drift.
"""

from __future__ import annotations

from dataclasses import dataclass

from .avoidance import PaceState, avoidance_pace, combine_paces, limit_pace
from .law import pace_reduction
from .mission import Mission
from .obstacle import Conflict, ObstacleEstimate, gamma_delta_s


@dataclass(frozen=True)
class PaceDecision:
    raw_pace: float  # before eq. 19-20
    gamma_delta_s: dict  # vehicle id -> gamma_leader - gamma_o for every guarded conflict
    avoidance_active: bool


def decide_pace(
    mission: Mission,
    conflicts: dict[str, Conflict],
    t_s: float,
    gamma_leader_s: float,
    estimate: ObstacleEstimate | None,
    avoidance_on: bool,
    gamma_by_vehicle_s: dict | None = None,
    lag_m=None,
    pair_terms=None,
) -> PaceDecision:
    """Raw mission pace at ``t_s``: the schedule, capped (case 2) or floored (case 1) by avoidance.

    ``gamma_by_vehicle_s``: where each protected vehicle really is in virtual time, when that is
    known and may differ from the leader's (a vehicle that rejoined behind the fleet meets the
    obstacle later than its plan says); without it, every vehicle is taken at the leader's gamma,
    as the paper does for a coordinated fleet. ``lag_m``: each vehicle's along-path lag behind
    its target (``law.along_path_lag_m``), for Remark 4's tracking-error term: the pace drops
    with the worst lag beyond a dead zone, so a vehicle that cannot keep up slows the fleet.
    ``pair_terms``: the vehicles off their schedule, as obstacles to the others
    (``vehicle_conflicts.pair_terms``); the most restrictive of them and the obstacle's wins."""
    schedule_pace = mission.pace.target(t_s) - pace_reduction(lag_m, mission.tracking)
    deltas: dict[str, float] = {}
    pair_terms = list(pair_terms or ())
    if (estimate is None or not conflicts) and not pair_terms:
        return PaceDecision(schedule_pace, deltas, False)
    av = mission.avoidance
    active = avoidance_on and (av.switch_off_s is None or t_s < av.switch_off_s)
    paces, cases = [], []
    for vid, c in (conflicts.items() if estimate is not None else ()):
        gamma = gamma_leader_s if gamma_by_vehicle_s is None else gamma_by_vehicle_s.get(vid, gamma_leader_s)
        deltas[vid] = gamma_delta_s(gamma, estimate.s_s, c)
        if active:
            paces.append(float(avoidance_pace(deltas[vid], estimate.pace_o, c.gamma_safe_s, av.epsilon_s, av.eta, c.case)))
            cases.append(c.case)
    law_active = bool(paces)  # the obstacle's law is on (whatever it asks for)
    limiting = [t for t in pair_terms if t.pace != 1.0]  # a pair that asks for nothing changes nothing
    paces += [t.pace for t in limiting]
    cases += [t.case for t in limiting]
    if not paces:
        return PaceDecision(schedule_pace, deltas, False)
    adjust = combine_paces(paces, cases)
    if adjust < 1.0:
        raw = min(schedule_pace, adjust)
    elif adjust > 1.0:
        raw = max(schedule_pace, adjust)
    else:
        raw = schedule_pace
    return PaceDecision(raw, deltas, law_active or bool(limiting))


def next_pace(mission: Mission, prev: PaceState, decision: PaceDecision, ticks: int = 1) -> PaceState:
    """The pace ``ticks`` periods after ``prev`` (more than one after skipped ticks: the rate
    limit of eq. 20 is on time, so a ground station that skips does not also ramp slower)."""
    return limit_pace(prev, decision.raw_pace, mission.bounds, mission.dt_s * ticks)

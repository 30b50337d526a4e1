"""The ground station's pace decision for one tick: schedule, avoidance law, eq. 19-20 limits.

``decide_pace`` is the networked ground station's, one tick of one mission; ``decide_paces`` is
the same decision for every run of a batched simulation at once (arrays, one entry per run or
per conflict). The two are tested against each other entry for entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .avoidance import PaceState, avoidance_pace, avoidance_paces, check_parameters, combine_paces, limit_pace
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


@dataclass(frozen=True)
class ConflictTable:
    """The guarded conflicts of several runs, flattened: entry ``j`` is run ``run[j]``'s conflict
    for the vehicle at ``vehicle[j]`` (an index into the batch's vehicles)."""

    run: np.ndarray  # int
    vehicle: np.ndarray  # int
    gamma_o0_s: np.ndarray  # gamma_* - t_* (eq. 14)
    gamma_safe_s: np.ndarray
    case: np.ndarray  # 1 or 2

    @classmethod
    def build(cls, entries: list[tuple[int, int, Conflict, float, float]]) -> "ConflictTable":
        """From ``(run, vehicle index, conflict, epsilon_s, eta)`` (each conflict's parameters checked
        here, as ``avoidance_pace`` checks them on every call)."""
        for _, _, c, eps, eta in entries:
            check_parameters(c.gamma_safe_s, eps, eta, c.case)
        return cls(np.array([e[0] for e in entries], dtype=np.int64), np.array([e[1] for e in entries], dtype=np.int64),
                   np.array([e[2].gamma_o0_s for e in entries]), np.array([e[2].gamma_safe_s for e in entries]),
                   np.array([e[2].case for e in entries], dtype=np.int64))


def decide_paces(table: ConflictTable, schedule_pace, gamma_leader_s, s_obstacle_s, pace_o, active, epsilon_s, eta):
    """``decide_pace`` for many runs at once, without pair terms or per-vehicle gammas (the
    simulator's fleets keep to their schedule). Per run: ``schedule_pace``, the leader's gamma,
    the obstacle estimate (``s_obstacle_s``, ``pace_o``), whether the law is ``active`` (avoidance
    on and before its switch-off), ``epsilon_s`` and ``eta``. Returns (raw pace per run,
    gamma_delta per conflict, whether the law acted per run)."""
    schedule_pace = np.asarray(schedule_pace, dtype=float)
    n_runs = schedule_pace.shape[0]
    run = table.run
    deltas = gamma_leader_s[run] - (s_obstacle_s[run] + table.gamma_o0_s)  # eq. 13, as gamma_delta_s
    on = active[run]
    paces = avoidance_paces(deltas, pace_o[run], table.gamma_safe_s, epsilon_s[run], eta[run], table.case)
    asking = on & (paces != 1.0)  # a conflict whose pace is 1 asks for nothing (combine_paces)

    def reduce(mask, ufunc, empty):
        out = np.full(n_runs, empty)
        ufunc.at(out, run[mask], paces[mask])
        return out, np.bincount(run[mask], minlength=n_runs) > 0

    slowest2, any2 = reduce(asking & (table.case == 2), np.minimum, np.inf)
    fastest1, any1 = reduce(asking & (table.case == 1), np.maximum, -np.inf)
    slow, any_slow = reduce(asking & (table.case == 2) & (paces < 1.0), np.minimum, np.inf)
    fast, any_fast = reduce(asking & (table.case == 1) & (paces > 1.0), np.maximum, -np.inf)
    both = np.where(any_slow, slow, np.where(any_fast, fast, 1.0))  # slow-down wins, then speed-up
    adjust = np.where(any2 & ~any1, slowest2, np.where(any1 & ~any2, fastest1, np.where(any1 & any2, both, 1.0)))
    raw = np.where(adjust < 1.0, np.minimum(schedule_pace, adjust),
                   np.where(adjust > 1.0, np.maximum(schedule_pace, adjust), schedule_pace))
    law_active = np.bincount(run[on], minlength=n_runs) > 0
    return raw, deltas, law_active

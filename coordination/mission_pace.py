"""The ground station's pace decision for one tick: schedule, avoidance law, eq. 19-20 limits.

``decide_paces`` is the decision for every run of a batched simulation at once (arrays, one
entry per run or per conflict); ``decide_pace``, the networked ground station's, one tick of one
mission, is the same function on one run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .avoidance import (PaceState, avoidance_paces, check_parameters, combine_paces, combine_paces_by_run,
                        limit_pace)
from .law import pace_reduction
from .mission import Mission
from .obstacle import Conflict, ObstacleEstimate, gamma_deltas_s
from .vec import FLOATS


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
    table: "ConflictTable | None" = None,
) -> PaceDecision:
    """Raw mission pace at ``t_s``: the schedule, capped (case 2) or floored (case 1) by avoidance.
    ``decide_paces`` on one run: the same code, not a twin of it.

    ``gamma_by_vehicle_s``: where each protected vehicle really is in virtual time, when that is
    known and may differ from the leader's (a vehicle that rejoined behind the fleet meets the
    obstacle later than its plan says); without it, every vehicle is taken at the leader's gamma,
    as the paper does for a coordinated fleet. ``lag_m``: each vehicle's along-path lag behind
    its target (``law.along_path_lag_m``), for Remark 4's tracking-error term: the pace drops
    with the worst lag beyond a dead zone, so a vehicle that cannot keep up slows the fleet.
    ``pair_terms``: the vehicles off their schedule, as obstacles to the others
    (``vehicle_conflicts.pair_terms``); the most restrictive of them and the obstacle's wins.
    ``table``: ``conflict_table(mission, conflicts)``, for a caller that decides every tick on the
    same conflicts (built here otherwise)."""
    schedule_pace = mission.pace.target(t_s) - pace_reduction(lag_m, mission.tracking)
    pair_terms = list(pair_terms or ())
    if (estimate is None or not conflicts) and not pair_terms:
        return PaceDecision(schedule_pace, {}, False)
    av = mission.avoidance
    active = avoidance_on and (av.switch_off_s is None or t_s < av.switch_off_s)
    vids = list(conflicts) if estimate is not None else []
    if vids and table is None:
        table = conflict_table(mission, conflicts)
    if len(vids) + len(pair_terms) > FLOATS_UP_TO:
        return _decide_on_arrays(mission, table, t_s, schedule_pace, gamma_leader_s, estimate, active, vids,
                                 gamma_by_vehicle_s, pair_terms)
    # decide_paces on one run, entry by entry on floats: its eq. 13 (``gamma_deltas_s``), its
    # avoidance law (``avoidance_paces``), its combination and its choice (``_raw_pace``); a
    # float gives the array entry's bits (tests/test_avoidance.py), for a tenth of the cost
    deltas, paces, cases = [], [], []
    for j, v in enumerate(vids):
        g = gamma_leader_s if gamma_by_vehicle_s is None else gamma_by_vehicle_s.get(v, gamma_leader_s)
        d = gamma_deltas_s(float(g), estimate.s_s, table.gamma_o0_list[j])
        deltas.append(d)
        case = table.case_list[j]
        paces.append(avoidance_paces(d, estimate.pace_o, table.gamma_safe_list[j], av.epsilon_s, av.eta, case, FLOATS)
                     if active else 1.0)  # a conflict whose law is off asks for nothing, as one whose pace is 1
        cases.append(case)
    paces += [float(t.pace) for t in pair_terms]
    cases += [int(t.case) for t in pair_terms]
    raw = _raw_pace(schedule_pace, combine_paces(paces, cases), FLOATS)
    law_active = (active and bool(vids)) or any(t.pace != 1.0 for t in pair_terms)
    return PaceDecision(float(raw), dict(zip(vids, deltas)), law_active)


# entries (conflicts and pair terms) up to which one run is decided on floats: beyond, numpy's
# call cost is shared by enough of them that arrays are cheaper (24 entries: 52 us either way)
FLOATS_UP_TO = 16


def _decide_on_arrays(mission, table, t_s, schedule_pace, gamma_leader_s, estimate, active, vids, gamma_by_vehicle_s,
                      pair_terms) -> PaceDecision:
    """``decide_pace`` for a large fleet: ``decide_paces`` itself, on a batch of one run."""
    av = mission.avoidance
    if not vids:
        table = conflict_table(mission, {})
    gammas = np.array([gamma_leader_s if gamma_by_vehicle_s is None else gamma_by_vehicle_s.get(v, gamma_leader_s)
                       for v in vids], dtype=float)
    one = np.zeros(1, dtype=np.int64)
    raw, deltas, law_active = decide_paces(
        table, np.array([schedule_pace]), np.array([gamma_leader_s], dtype=float),
        np.array([estimate.s_s if estimate is not None else 0.0]),
        np.array([estimate.pace_o if estimate is not None else 1.0]), np.array([active]),
        np.array([av.epsilon_s]), np.array([av.eta]), gamma_entry_s=gammas,
        extra=(np.repeat(one, len(pair_terms)), np.array([t.pace for t in pair_terms], dtype=float),
               np.array([t.case for t in pair_terms], dtype=np.int64)))
    return PaceDecision(float(raw[0]), {v: float(d) for v, d in zip(vids, deltas)}, bool(law_active[0]))


def conflict_table(mission: Mission, conflicts: dict[str, Conflict]) -> "ConflictTable":
    """One run's conflicts as ``decide_paces`` takes them, in the order of ``conflicts``."""
    av = mission.avoidance
    return ConflictTable.build([(0, i, c, av.epsilon_s, av.eta) for i, c in enumerate(conflicts.values())])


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

    def __post_init__(self) -> None:  # the same, as floats and ints (a networked tick's, entry by entry)
        for name in ("gamma_o0_s", "gamma_safe_s", "case"):
            object.__setattr__(self, name.removesuffix("_s") + "_list", getattr(self, name).tolist())

    @classmethod
    def build(cls, entries: list[tuple[int, int, Conflict, float, float]]) -> "ConflictTable":
        """From ``(run, vehicle index, conflict, epsilon_s, eta)`` (each conflict's parameters checked
        here, as ``avoidance_pace`` checks them on every call)."""
        for _, _, c, eps, eta in entries:
            check_parameters(c.gamma_safe_s, eps, eta, c.case)
        return cls(np.array([e[0] for e in entries], dtype=np.int64), np.array([e[1] for e in entries], dtype=np.int64),
                   np.array([e[2].gamma_o0_s for e in entries]), np.array([e[2].gamma_safe_s for e in entries]),
                   np.array([e[2].case for e in entries], dtype=np.int64))


def decide_paces(table: ConflictTable, schedule_pace, gamma_leader_s, s_obstacle_s, pace_o, active, epsilon_s, eta,
                 *, gamma_entry_s=None, extra=None):
    """The pace decision for many runs at once (the simulator's batch; ``decide_pace`` is one
    run of it). Per run: ``schedule_pace``, the leader's gamma, the obstacle estimate
    (``s_obstacle_s``, ``pace_o``), whether the law is ``active`` (avoidance on and before its
    switch-off), ``epsilon_s`` and ``eta``. ``gamma_entry_s``: each conflict's vehicle's own
    gamma (default: its run's leader's, as for a coordinated fleet). ``extra``: further limiting
    terms ``(run, pace, case)`` (vehicles off their schedule, ``vehicle_conflicts.pair_terms``).
    Returns (raw pace per run, gamma_delta per conflict, whether a law acted per run)."""
    schedule_pace = np.asarray(schedule_pace, dtype=float)
    n_runs = schedule_pace.shape[0]
    run = table.run
    gamma = gamma_leader_s[run] if gamma_entry_s is None else np.asarray(gamma_entry_s, dtype=float)
    deltas = gamma_deltas_s(gamma, s_obstacle_s[run], table.gamma_o0_s)
    on = active[run]
    paces = avoidance_paces(deltas, pace_o[run], table.gamma_safe_s, epsilon_s[run], eta[run], table.case)
    # a conflict whose law is off asks for nothing, as one whose pace is 1
    paces, cases = np.where(on, paces, 1.0), table.case
    law_active = np.bincount(run[on], minlength=n_runs) > 0  # the obstacle's law is on, whatever it asks
    if extra is not None and len(extra[0]):
        x_run, x_pace, x_case = (np.asarray(a) for a in extra)
        run, paces, cases = np.concatenate([run, x_run]), np.concatenate([paces, x_pace]), np.concatenate([cases, x_case])
        law_active = law_active | (np.bincount(x_run[x_pace != 1.0], minlength=n_runs) > 0)
    adjust = combine_paces_by_run(paces, cases, run, n_runs)
    return _raw_pace(schedule_pace, adjust, np), deltas, law_active


def _raw_pace(schedule_pace, adjust, xp):
    """The schedule, capped by a slow-down (case 2) or floored by a speed-up (case 1)."""
    return xp.where(adjust < 1.0, xp.minimum(schedule_pace, adjust),
                    xp.where(adjust > 1.0, xp.maximum(schedule_pace, adjust), schedule_pace))

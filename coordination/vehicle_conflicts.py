"""Vehicles off their schedule as obstacles to the others (beyond the paper's Remark 2;
docs/law.md, "Several obstacles").

A vehicle ``j`` that leaves its schedule (braked, parked, lagging: where it is on its own path,
``s_j``, differs from the fleet's virtual time by more than ``safety.off_schedule_s``) is, to
every other vehicle ``i``, an obstacle on a known path: its own ``p_j(s)``, at its measured pace
``s_j'`` (its speed along the path over the path's nominal speed there). The conflict regions of
``i`` against ``j`` are eq. 12's with ``p_j`` in the place of ``p_hat_o``; a coordinated fleet has
``gamma_i = s_j`` (zero gap), which eq. 1's deconfliction keeps clear of every region. So the
paper's law applies unchanged, with ``gamma_delta_ij = gamma_i - (s_j + gamma_* - t_*)`` (eq. 13)
and ``pace_o = s_j'`` (eq. 14), and the fleet's pace is the most restrictive of the obstacle's and
all of these (``avoidance.combine_paces``), rate-limited by eq. 19-20 as the paper's is.

A region counts only if ``j`` can be in it and ``i`` can reach it within the look-ahead: a
parked ``j`` (``s_j' = 0``) threatens only the regions at its own ``s_j``, and for those the case-2
law asks for the slowest pace there is (eq. 22 with ``pace_o = 0``); the safe state does the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .avoidance import avoidance_pace
from .mission import Mission
from .obstacle import ConflictRegion, conflict_regions, gamma_delta_s

GRID_STEP_S = 0.1  # the pair regions' grid: coarser than the obstacle's, there are N(N-1) of them


@dataclass(frozen=True)
class OffSchedule:
    """A vehicle away from the fleet's schedule, as the ground station measures it."""

    vid: str
    s_s: float  # where it is on its own path (virtual time)
    pace: float  # how fast it progresses along it (virtual seconds per second, >= 0)


@dataclass(frozen=True)
class PairTerm:
    """One vehicle's avoidance of one off-schedule vehicle, as the pace law sees it."""

    vehicle: str
    other: str
    pace: float
    case: int
    gamma_delta_s: float


def pair_regions(mission: Mission, other: str) -> dict[str, list[ConflictRegion]]:
    """Every region where each other real vehicle's path comes within ``d_safe`` of ``other``'s
    (the vehicle's virtual time against ``other``'s)."""
    path_o = mission.vehicle(other).trajectory
    end = mission.duration_s * (1 + mission.bounds.gamma_dot_max)
    out = {}
    for v in mission.vehicles:
        if v.virtual or v.id == other:
            continue
        regions = conflict_regions(v.id, v.trajectory, path_o, mission.d_safe_m, gamma_end_s=end, t_end_s=end,
                                   step_s=GRID_STEP_S)
        if regions:
            out[v.id] = regions
    return out


def relevant(region: ConflictRegion, gamma_s: float, off: OffSchedule, look_ahead_s: float,
             gamma_rate_max: float) -> bool:
    """Can ``off`` be in the region, and the vehicle (at ``gamma_s``) reach it, within the look-ahead?"""
    (g_lo, g_hi), (t_lo, t_hi) = region.gamma_range_s, region.t_range_s
    s_reach = off.s_s + max(off.pace, 0.0) * look_ahead_s
    g_reach = gamma_s + gamma_rate_max * look_ahead_s
    slack = GRID_STEP_S
    return t_lo - slack <= s_reach and t_hi + slack >= off.s_s and g_lo - slack <= g_reach and g_hi + slack >= gamma_s


def pair_terms(mission: Mission, regions: dict[str, dict[str, list[ConflictRegion]]], off: list[OffSchedule],
               gamma_by_vehicle_s: dict[str, float], look_ahead_s: float) -> list[PairTerm]:
    """The avoidance pace each vehicle asks for against each off-schedule vehicle, from the
    nearest relevant region (the one it would enter first)."""
    av, b = mission.avoidance, mission.bounds
    out = []
    for o in off:
        for vid, regs in regions.get(o.vid, {}).items():
            g = gamma_by_vehicle_s.get(vid)
            if g is None:
                continue
            near = [r for r in regs if relevant(r, g, o, look_ahead_s, b.gamma_dot_high)]
            if not near:
                continue
            r = min(near, key=lambda r: r.gamma_range_s[0])
            c = r.conflict
            delta = gamma_delta_s(g, o.s_s, c)
            pace = float(avoidance_pace(delta, o.pace, c.gamma_safe_s, av.epsilon_s, av.eta, c.case))
            out.append(PairTerm(vid, o.vid, pace if np.isfinite(pace) else 1.0 - b.pace_dot_max, c.case, delta))
    return out

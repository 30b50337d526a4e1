"""The conflicts the avoidance law protects against: for every protected vehicle whose path
meets the obstacle's, the conflict it is to keep clear of, with the mission's case and
``gamma_safe`` applied. Shared by the simulator, the ground station and ``check``."""

from __future__ import annotations

from .mission import Mission
from .obstacle import Conflict, find_conflicts, select_conflict


class ConflictError(ValueError):
    """The mission's avoidance settings contradict the geometry of its conflicts."""


def conflicts_for(mission: Mission, only: set | None = None) -> dict[str, Conflict]:
    """The selected conflict of every protected vehicle (of ``only``, if given) whose path meets
    the obstacle's."""
    out: dict[str, Conflict] = {}
    if mission.obstacle is None:
        return out
    ob = mission.obstacle
    for vid in mission.avoidance.protect:
        if only is not None and vid not in only:
            continue
        v = mission.vehicle(vid)
        found = find_conflicts(vid, v.trajectory, ob.trajectory, mission.d_safe_m,
                               gamma_end_s=mission.duration_s * (1 + mission.bounds.gamma_dot_max),
                               t_end_s=ob.horizon_s)
        chosen = select_conflict(found)
        if chosen is None:
            continue
        case, gs = mission.avoidance.for_vehicle(vid)
        if case is not None or gs is not None:
            case = case or (2 if gs < 0 else 1)
            if gs is None:
                if case != chosen.case:
                    raise ConflictError(
                        f"vehicle {vid}: the geometry gives case {chosen.case}, the mission asks case {case}; "
                        "give gamma_safe_s for it explicitly"
                    )
                gs = chosen.gamma_safe_s
            chosen = Conflict(**{**chosen.__dict__, "case": case, "gamma_safe_s": gs})
        out[vid] = chosen
    return out

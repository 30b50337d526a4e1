"""Vehicles off their schedule as obstacles to the others (beyond the paper's Remark 2;
docs/law.md, "Several obstacles").

A vehicle ``j`` that leaves its schedule (braked, parked, lagging: where it is on its own path,
``s_j``, differs from the fleet's virtual time by more than ``safety.off_schedule_s``) is, to
every other vehicle ``i``, an obstacle on a known path: its own ``p_j(s)``, at its measured pace
``s_j'`` (its speed along the path over the path's nominal speed there). Its conflict with ``i``
is eq. 12's region ``{(gamma, s): ||p_i(gamma) - p_j(s)|| <= d_safe}`` with ``p_j`` in the place of
``p_hat_o``, restricted to what can happen within the look-ahead ``H``: ``gamma`` from ``gamma_i``
to ``gamma_i + H gamma_dot_high``, ``s`` from ``s_j`` to ``s_j + H s_j'`` (a parked ``j`` is at one
``s``). In that window the region is reduced as the paper reduces the obstacle's: its closest
point gives ``gamma_* - t_*``, its span of the gap ``gamma - s`` gives the case (ahead of the
current gap: case 2, stay behind; behind it: case 1, stay ahead) and ``gamma_safe`` (its edge,
pushed out one grid step). The paper's law (eq. 22 / section 5.2.2) then applies unchanged with
``gamma_delta = gamma_i - (s_j + gamma_* - t_*)`` (eq. 13) and ``pace_o = s_j'`` (eq. 14).

Two things differ from the paper's obstacle, and both are stated: a region that enters the
window would make the raw pace jump, so each pair's slow-down fades in over the far half of the
window (the cubic ``rho`` of eq. 22 again, C1); and a parked ``j`` (``s_j' = 0``) makes eq. 22 ask
for the slowest pace there is, which the eq. 19-20 limits turn into a ramp down to
``1 - pace_dot_max`` (the pace cannot stop anyone: the safe state does the rest).

A pair counts only where the two vehicles' predicted motion within the look-ahead brings them
inside ``d_safe + safety.margin_m`` (``predicted_closest_m``): ``j`` at its measured pace, ``i``
at its own measured rate and at the schedule's pace (the motion the fleet resumes once the term
is gone, so a slow-down the term asked for does not switch the term off). Two vehicles whose
paths meet, but never at the same time, leave the pace the paper's, to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .avoidance import avoidance_pace
from .mission import Mission
from .obstacle import grid_distance_m
from .progress import gamma_from_position, progress_rate

GRID_STEP_S = 0.1  # virtual seconds between the samples of both paths in the window
S_SAMPLES_MAX = 60
PREDICT_STEP_S = 0.025  # seconds between the samples of the predicted motion (2.5 cm at 1 m/s each)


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
    pace: float  # raw, before eq. 19-20
    case: int
    gamma_delta_s: float
    gamma_safe_s: float
    entry_s: float  # virtual seconds until the vehicle would reach the region at pace 1


def local_conflict(path_i, gamma_s: float, path_j, off: OffSchedule, d_safe_m: float, look_ahead_s: float,
                   gamma_rate_max: float):
    """``(case, gamma_o0, gamma_safe, entry)`` of the pair's conflict within the look-ahead, or None."""
    gammas = np.arange(gamma_s, gamma_s + gamma_rate_max * look_ahead_s + 0.5 * GRID_STEP_S, GRID_STEP_S)
    span = max(off.pace, 0.0) * look_ahead_s
    n_s = int(min(S_SAMPLES_MAX, np.ceil(span / GRID_STEP_S))) + 1
    ss = off.s_s + np.linspace(0.0, span, n_s)
    dist = grid_distance_m(path_i.position_enu_m(gammas), path_j.position_enu_m(ss))
    unsafe = dist <= d_safe_m
    if not unsafe.any():
        return None
    gap = gammas[:, None] - ss[None, :]
    ig, js = np.unravel_index(np.argmin(np.where(unsafe, dist, np.inf)), dist.shape)
    centre = float(gap[ig, js])
    gaps = gap[unsafe]
    now_gap = gamma_s - off.s_s
    entry = float(gammas[np.flatnonzero(unsafe.any(axis=1))[0]] - gamma_s)
    step = max(GRID_STEP_S, span / max(n_s - 1, 1))
    if gaps.min() > now_gap:  # the region lies ahead in the gap: i is catching up with j
        return 2, centre, min(float(gaps.min()) - centre - step, -1e-6), entry
    if gaps.max() < now_gap:  # behind: j is catching up with i
        return 1, centre, max(float(gaps.max()) - centre + step, 1e-6), entry
    return 2, centre, min(float(gaps.min()) - centre - step, -1e-6), entry  # already inside: slow down


def predicted_closest_m(path_i, gamma_s: float, rates_i, path_j, s_s: float, pace_j: float,
                        look_ahead_s: float, step_s: float = PREDICT_STEP_S) -> float:
    """A lower bound of the closest the two vehicles come within ``look_ahead_s`` seconds, ``i``
    moving along its path at each of ``rates_i`` (virtual seconds per second) and ``j`` along its
    own at ``pace_j``: the smallest sampled distance less the most the distance can shrink between
    two samples, half a step at the largest relative speed the paths allow (their
    ``speed_bound_mps`` times the rates)."""
    t = np.arange(0.0, look_ahead_s + 0.5 * step_s, step_s)
    pace_j = max(float(pace_j), 0.0)
    s_j = s_s + pace_j * t
    pos_j = path_j.position_enu_m(s_j)
    speed_j = _speed_bound_mps(path_j, s_j)
    closest = np.inf
    for rate in rates_i:
        rate = max(float(rate), 0.0)
        g = gamma_s + rate * t
        d = pos_j - path_i.position_enu_m(g)
        gap = float(np.sqrt(np.min(np.einsum("ij,ij->i", d, d))))
        closest = min(closest, gap - 0.5 * step_s * (_speed_bound_mps(path_i, g) * rate + speed_j * pace_j))
    return closest


def _speed_bound_mps(path, gammas: np.ndarray) -> float:
    """The path's bound on ``|dp/dgamma|``, or where it has none (a Bezier) the largest on the
    samples, a tenth more for what lies between them."""
    bound = path.speed_bound_mps()
    if bound is not None:
        return float(bound)
    v = path.velocity_enu_mps(gammas)
    return 1.1 * float(np.sqrt(np.max(np.einsum("ij,ij->i", v, v))))


def fade(entry_s: float, look_ahead_s: float) -> float:
    """1 over the near half of the look-ahead, down to 0 at its end, C1 (eq. 22's cubic)."""
    x = float(np.clip((entry_s - 0.5 * look_ahead_s) / (0.5 * look_ahead_s), 0.0, 1.0))
    return 1.0 - 3.0 * x * x + 2.0 * x * x * x


def pair_terms(mission: Mission, off: list[OffSchedule], gamma_by_vehicle_s: dict[str, float],
               look_ahead_s: float, rate_by_vehicle: dict[str, float] | None = None,
               pace_nominal: float = 1.0) -> list[PairTerm]:
    """The raw pace each real vehicle asks for against each off-schedule vehicle whose predicted
    motion comes within ``d_safe + safety.margin_m`` of its own within the look-ahead
    (``predicted_closest_m``; ``rate_by_vehicle``: each vehicle's measured rate along its path,
    ``pace_nominal``: the schedule's pace now)."""
    av, b = mission.avoidance, mission.bounds
    reach_m = mission.d_safe_m + mission.safety.margin_m
    rates = rate_by_vehicle or {}
    out = []
    for o in off:
        path_j = mission.vehicle(o.vid).trajectory
        for vid, g in gamma_by_vehicle_s.items():
            if vid == o.vid or mission.vehicle(vid).virtual:
                continue
            path_i = mission.vehicle(vid).trajectory
            rates_i = (pace_nominal,) if vid not in rates else (rates[vid], pace_nominal)
            if predicted_closest_m(path_i, g, rates_i, path_j, o.s_s, o.pace, look_ahead_s) > reach_m:
                continue  # their paths may meet, but not at the same time: the pace is the paper's
            found = local_conflict(path_i, g, path_j, o, mission.d_safe_m, look_ahead_s,
                                   b.gamma_dot_high)
            if found is None:
                continue
            case, gamma_o0, gamma_safe, entry = found
            delta = g - (o.s_s + gamma_o0)
            law = float(avoidance_pace(delta, o.pace, gamma_safe, av.epsilon_s, av.eta, case))
            pace = 1.0 + (law - 1.0) * fade(entry, look_ahead_s)
            out.append(PairTerm(vid, o.vid, pace, case, delta, gamma_safe, entry))
    return out


def off_schedule_look(mission: Mission, truth: dict, guesses: dict, gamma_leader_s: float
                      ) -> tuple[dict[str, float], list[OffSchedule], dict[str, float]]:
    """Where each vehicle's own telemetry puts it on its path (``truth``: vid -> its
    ``(pos_enu_m, vel_enu_mps)``; ``guesses``: vid -> the gamma to look near), those more than
    ``safety.off_schedule_s`` off the leader's gamma, with the pace they progress at, and every
    vehicle's rate along its path: the ground station's look, every PAIR_EVERY ticks, and the
    simulator's."""
    where, off, rates = {}, [], {}
    for vid, (pos, vel) in truth.items():
        spec = mission.vehicle(vid)
        g, _ = gamma_from_position(spec.trajectory, pos, guesses[vid], window_s=5.0, gamma_min_s=spec.gamma0_s)
        where[vid] = g
        rates[vid] = progress_rate(spec.trajectory, g, vel, mission.bounds.gamma_dot_high)
        if abs(g - gamma_leader_s) > mission.safety.off_schedule_s:
            off.append(OffSchedule(vid, g, rates[vid]))
    return where, off, rates


def off_schedule_mask(gamma_s, gamma_leader_s, off_schedule_s) -> np.ndarray:
    """Which protected vehicles are off the leader's gamma by more than ``off_schedule_s`` (their
    own gamma decides their conflicts then; everyone with the leader: judged as the paper does),
    for arrays of vehicles of one fleet or of a batch of runs: the station's rule and the
    simulator's."""
    return np.abs(np.asarray(gamma_s, dtype=float) - gamma_leader_s) > off_schedule_s

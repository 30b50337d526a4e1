"""The last resort when the pace cannot help (docs/law.md, "Safe state"): from the vehicles'
measured positions and velocities, which vehicles must hold so that no predicted separation
falls below ``d_safe``.

The pace law moves every virtual target together and never below ``1 - gamma_dot_max``: it
cannot stop a vehicle behind one that is parked on their shared path (its agent dead, frozen or
restarting). Prediction here is constant velocity over a short horizon, on the truth (the
vehicles' own telemetry), not on the plans or on what the agents say.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .vec import clip, row_norms


def closest_approach_m(dp: np.ndarray, dv: np.ndarray, horizon_s: float) -> np.ndarray:
    """Min over ``tau`` in ``[0, horizon]`` of ``|dp + dv tau|``, for rows of relative position
    and velocity (closed form: the unconstrained minimiser clipped to the horizon)."""
    vv = np.einsum("ij,ij->i", dv, dv)
    moving = vv > 1e-12
    tau = np.where(moving, -np.einsum("ij,ij->i", dp, dv) / np.where(moving, vv, 1.0), 0.0)
    tau = clip(tau, 0.0, horizon_s)
    return row_norms(dp + dv * tau[:, None])


@functools.lru_cache(maxsize=64)
def pairs_of(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of ``n`` rows, ``np.triu_indices(n, 1)``, made once per fleet size (read-only:
    shared by every call)."""
    iu, ju = np.triu_indices(n, 1)
    iu.flags.writeable = ju.flags.writeable = False
    return iu, ju


_UNRANKED = np.iinfo(np.int64).max  # a row with no reason yet (np.iinfo costs microseconds a call)
CLOSING_MPS2 = 1e-9  # a vehicle's own motion closes a gap when v . gap exceeds this [m^2/s]


@dataclass(frozen=True)
class HoldNeeds:
    """Which vehicles must hold, per vehicle row, by the two rules of the measured motion:

    - against another vehicle: ``pair_other`` (its row, -1: none), ``pair_m`` (the predicted
      closest approach) and ``pair_rank`` (the order the reasons are reported in: each pair in
      its order, a vehicle's own motion first, then a held vehicle's resume motion in row order);
    - against the obstacle: ``obstacle_m`` (the predicted closest approach, NaN: no hold)."""

    pair_other: np.ndarray
    pair_m: np.ndarray
    pair_rank: np.ndarray
    obstacle_m: np.ndarray

    @property
    def need(self) -> np.ndarray:
        return (self.pair_other >= 0) | np.isfinite(self.obstacle_m)

    def pair_reasons(self, ids: list[str], horizon_s: float) -> dict[str, str]:
        """Vehicle id -> why it holds for another vehicle, in the order of the reasons."""
        rows = np.nonzero(self.pair_other >= 0)[0]
        if not rows.size:  # most ticks
            return {}
        return {ids[i]: f"{ids[self.pair_other[i]]} predicted {self.pair_m[i]:.2f} m away within {horizon_s:g} s"
                for i in sorted(rows.tolist(), key=lambda i: self.pair_rank[i])}

    def obstacle_reasons(self, ids: list[str], horizon_s: float) -> dict[str, str]:
        """Vehicle id -> why it holds for the obstacle, in row order."""
        rows = np.nonzero(np.isfinite(self.obstacle_m))[0]
        return {ids[i]: f"the obstacle predicted {self.obstacle_m[i]:.2f} m away within {horizon_s:g} s"
                for i in rows.tolist()} if rows.size else {}


def _pick(values, keep):
    v = np.asarray(values)
    return v[keep] if v.ndim else v


def hold_needs(pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, pairs: tuple[np.ndarray, np.ndarray], *,
               horizon_s, threshold_m, resume_enu_mps: np.ndarray | None = None, holding: np.ndarray | None = None,
               obstacle_enu_m: np.ndarray | None = None, obstacle_vel_enu_mps: np.ndarray | None = None,
               obstacle_threshold_m=None, obstacle_horizon_s=None, all_finite: bool = False) -> HoldNeeds:
    """The safe state's decision for rows of vehicles, of one fleet or of a batch of runs
    (``pairs``: the row pairs ``(a, b)`` that may meet, each run's within itself, in order).

    A vehicle of a pair whose predicted closest approach within ``horizon_s`` (constant velocity,
    ``closest_approach_m``) is below ``threshold_m`` holds if its own velocity closes the gap: one
    that moves away or stands still does not (holding it would not help, and a parked vehicle is
    the very thing the others hold for). A vehicle that is ``holding`` is judged again on
    ``resume_enu_mps``, the motion it would resume with, among the others as they move: it goes
    only when that is safe. Against the obstacle (its position and velocity per row, NaN rows:
    none), which never holds, the same rule with ``obstacle_threshold_m``. Thresholds and
    horizons are one for all or one per pair (per row for the obstacle). Rows with a non-finite
    position or velocity (no telemetry) take no part; ``all_finite``: the caller's rows are all finite
    (a simulator's models), so none is looked for."""
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_mps, dtype=float)
    n = pos.shape[0]
    fin = np.ones(n, dtype=bool) if all_finite else _rows_finite(pos) & _rows_finite(vel)
    other, dist, rank = _filled(n, -1, np.int64), _filled(n, np.nan, float), _filled(n, _UNRANKED, np.int64)
    a, b = pairs
    if a.size:
        keep = None if all_finite else fin[a] & fin[b]
        if keep is not None and not keep.all():
            a, b, horizon_s, threshold_m = a[keep], b[keep], _pick(horizon_s, keep), _pick(threshold_m, keep)
        gap = pos[b] - pos[a]
        d = closest_approach_m(gap, vel[b] - vel[a], horizon_s)
        close = np.flatnonzero(d < threshold_m)
        if close.size:  # my own motion closes the gap: v_a . gap > 0, v_b . (-gap) > 0
            g = gap[close]
            _first(other, dist, rank, a[close], b[close], d[close], 2 * close,
                   np.einsum("ij,ij->i", vel[a[close]], g) > CLOSING_MPS2)
            _first(other, dist, rank, b[close], a[close], d[close], 2 * close + 1,
                   -np.einsum("ij,ij->i", vel[b[close]], g) > CLOSING_MPS2)
        if holding is not None and resume_enu_mps is not None:
            res = np.asarray(resume_enu_mps, dtype=float)
            judge = np.asarray(holding, dtype=bool) & (other < 0) & _rows_finite(res)
            if judge.any():
                # ranked after every pair's own reason, by row, then by the pair that stops it first
                n_pairs = a.size
                for me, you, sign in ((a, b, 1.0), (b, a, -1.0)):
                    sel = np.flatnonzero(judge[me])
                    if not sel.size:
                        continue
                    g = sign * gap[sel]  # from me to you
                    d_res = closest_approach_m(g, vel[you[sel]] - res[me[sel]], _pick(horizon_s, sel))
                    closes = (d_res < _pick(threshold_m, sel)) & (np.einsum("ij,ij->i", res[me[sel]], g) > CLOSING_MPS2)
                    key = (2 * n_pairs + me[sel]) * (n_pairs + 1) + sel
                    _first(other, dist, rank, me[sel], you[sel], d_res, key, closes)
    ob_m = _filled(n, np.nan, float)
    if obstacle_enu_m is not None:  # one row for all (3,), or one per row (n, 3)
        ob_p = np.asarray(obstacle_enu_m, dtype=float)
        ob_v = np.asarray(obstacle_vel_enu_mps, dtype=float)
        rows = np.flatnonzero(fin & _rows_finite(ob_p) & _rows_finite(ob_v))
        if rows.size:
            if ob_p.ndim == 2:
                ob_p, ob_v = ob_p[rows], ob_v[rows]
            to_ob = ob_p - pos[rows]
            d = closest_approach_m(to_ob, ob_v - vel[rows], _pick(obstacle_horizon_s, rows))
            hit = (d < _pick(obstacle_threshold_m, rows)) & (np.einsum("ij,ij->i", vel[rows], to_ob) > CLOSING_MPS2)
            ob_m[rows[hit]] = d[hit]
    return HoldNeeds(other, dist, rank, ob_m)


BROAD_SLACK = 1e-9  # relative: far above the round-off of either side of surely_clear's bound


def surely_clear(pos_enu_m: list, vel_enu_mps: list, *, horizon_s: float, threshold_m: float,
                 resume_enu_mps: list | None = None, obstacle_enu_m=None, obstacle_vel_enu_mps=None,
                 obstacle_threshold_m=()) -> bool:
    """True only where ``hold_needs`` on the same rows finds nobody to hold: a broad phase on a
    few vehicles' floats (lists of 3-vectors) that lets a quiet tick skip the exact rule. False
    says nothing: the caller asks ``hold_needs``.

    The closest approach over the horizon is ``min |dp + dv tau| >= |dp| - |dv| horizon`` (the
    triangle inequality), so a pair whose bound clears its threshold by more than the round-off
    of both sides (``BROAD_SLACK``) has a computed closest approach above it, and is not close;
    the same for each vehicle and the obstacle (``obstacle_threshold_m``: one per vehicle). A
    holding vehicle (``resume_enu_mps[i]`` not None: the motion it would resume with) is judged
    as ``hold_needs`` judges it, on that motion too, against the others as they move. A
    non-finite row never clears (its comparisons are false): ``hold_needs`` decides on it."""
    n = len(pos_enu_m)
    resume = resume_enu_mps or (None,) * n
    for i in range(n):
        px, py, pz = pos_enu_m[i]
        vx, vy, vz = vel_enu_mps[i]
        for j in range(i + 1, n):
            qx, qy, qz = pos_enu_m[j]
            wx, wy, wz = vel_enu_mps[j]
            dx, dy, dz = qx - px, qy - py, qz - pz
            if not _beyond(dx, dy, dz, wx - vx, wy - vy, wz - vz, horizon_s, threshold_m):
                return False
            if resume[i] is not None:
                rx, ry, rz = resume[i]
                if not _beyond(dx, dy, dz, wx - rx, wy - ry, wz - rz, horizon_s, threshold_m):
                    return False
            if resume[j] is not None:
                rx, ry, rz = resume[j]
                if not _beyond(dx, dy, dz, rx - vx, ry - vy, rz - vz, horizon_s, threshold_m):
                    return False
        if obstacle_enu_m is not None:
            (ox, oy, oz), (ux, uy, uz) = obstacle_enu_m, obstacle_vel_enu_mps
            if not _beyond(ox - px, oy - py, oz - pz, ux - vx, uy - vy, uz - vz, horizon_s, obstacle_threshold_m[i]):
                return False
    return True


def _beyond(dx, dy, dz, ux, uy, uz, horizon_s, threshold_m) -> bool:
    gap_m = math.sqrt(dx * dx + dy * dy + dz * dz)
    reach_m = math.sqrt(ux * ux + uy * uy + uz * uz) * horizon_s
    return gap_m - reach_m > threshold_m + BROAD_SLACK * (1.0 + gap_m + reach_m + threshold_m)


def _rows_finite(a: np.ndarray):
    """Each row's entries all finite (``np.isfinite(a).all(axis=-1)``, without its method's call cost)."""
    return np.logical_and.reduce(np.isfinite(a), axis=-1)


def _filled(n: int, value, dtype) -> np.ndarray:
    """``np.full(n, value, dtype)``, at a third of its call's cost."""
    a = np.empty(n, dtype=dtype)
    a.fill(value)
    return a


def _first(other, dist, rank, me, you, d, key, closes) -> None:
    """For each row ``me`` whose motion ``closes``, keep the reason of the lowest ``key``."""
    idx = np.flatnonzero(closes)
    for j in idx[np.argsort(key[idx], kind="stable")]:
        m = int(me[j])
        if key[j] < rank[m]:
            rank[m], other[m], dist[m] = key[j], int(you[j]), float(d[j])


SAFE_RELEASE_S = 0.5  # mission seconds a hold stays after it was last needed (no chatter at the edge)


def update_holds(last_needed_s: np.ndarray, need: np.ndarray, t_s: float,
                 release_s: float = SAFE_RELEASE_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The holds after a decision: ``last_needed_s`` per row (the mission time its hold was last
    needed, NaN: not holding), ``need`` this tick's. A hold stays ``release_s`` after it was last
    needed, so it does not chatter at the edge. Returns ``(last_needed_s, began, released)``."""
    holding = np.isfinite(last_needed_s)
    need = np.asarray(need, dtype=bool)
    released = holding & ~need & (t_s - last_needed_s >= release_s)
    last = np.where(need, t_s, np.where(released, np.nan, last_needed_s))
    return last, need & ~holding, released


def vehicles_to_hold(ids: list[str], pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, *, horizon_s: float,
                     threshold_m: float) -> dict[str, str]:
    """``hold_needs`` between the vehicles of one fleet, as vehicle id -> why it holds (in the
    order of the reasons). ``vel_enu_mps`` of a vehicle that is holding is the velocity it would
    have if it resumed, so a hold is only released when resuming is safe."""
    pos = np.asarray(pos_enu_m, dtype=float)
    h = hold_needs(pos, vel_enu_mps, pairs_of(pos.shape[0]), horizon_s=horizon_s, threshold_m=threshold_m)
    return h.pair_reasons(ids, horizon_s)


def vehicles_to_hold_for_obstacle(ids: list[str], pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, obstacle_pos_enu_m,
                                  obstacle_vel_enu_mps, *, horizon_s: float, threshold_m) -> dict[str, str]:
    """``hold_needs`` against the non-cooperative obstacle (one position and velocity for all),
    as vehicle id -> why it holds; ``threshold_m``: one for all, or one per vehicle."""
    h = hold_needs(pos_enu_m, vel_enu_mps, _NO_PAIRS, horizon_s=horizon_s, threshold_m=np.inf,
                   obstacle_enu_m=obstacle_pos_enu_m, obstacle_vel_enu_mps=obstacle_vel_enu_mps,
                   obstacle_threshold_m=threshold_m, obstacle_horizon_s=horizon_s)
    return h.obstacle_reasons(ids, horizon_s)


_NO_PAIRS = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))


def obstacle_s_bounds(s_est: float, pace_o: float, age_s, pace_ddot_max: float,
                      pace_max: float):
    """Where the obstacle can be ``age_s`` after an estimate ``(s, pace_o)``, if its pace changes by
    at most ``pace_ddot_max`` per second (eq. 15's bound) and stays in ``[0, pace_max]``: the
    uncertainty the last estimate carries grows quadratically with its age. ``age_s`` may be an
    array (one bound per age, in one pass: the ground station asks for 200 of them a tick)."""
    a = max(pace_ddot_max, 1e-9)
    p0 = min(max(pace_o, 0.0), pace_max)
    if isinstance(age_s, (float, int)):  # one age (a sensor check's): the same arithmetic on floats
        return _reach(s_est, p0, a, pace_max, max(float(age_s), 0.0), _pick_one)
    low, high = _reach(s_est, p0, a, pace_max, np.maximum(np.asarray(age_s, dtype=float), 0.0), np.where)
    if low.ndim == 0:
        return float(low), float(high)
    return low, high


def _reach(s_est, p0, a, pace_max, tau, where):
    """``obstacle_s_bounds``' formula, once for floats and arrays (``where``: how to choose); each
    IEEE operation is the same on both, so a float gives an array entry's bits."""
    t_stop = p0 / a  # slowing as hard as it may, it stops then
    low = s_est + where(tau < t_stop, p0 * tau - 0.5 * a * tau * tau, p0 * p0 / (2 * a))
    t_top = (pace_max - p0) / a
    high = s_est + where(tau < t_top, p0 * tau + 0.5 * a * tau * tau,
                         p0 * t_top + 0.5 * a * t_top * t_top + pace_max * (tau - t_top))
    return low, high


def _pick_one(cond: bool, if_true: float, if_false: float) -> float:
    return if_true if cond else if_false


def hold_clearances_m(d_safe_m: float, margin_m: float, *, holding: bool) -> tuple[float, float]:
    """``(flying_on, standing)`` thresholds of ``hold_without_ground_station``, with hysteresis so
    the hold does not chatter at the edge: holding, flying on must be clearly safe to leave
    (twice the margin), and where it stands need only stay clear by half the margin to stay (one
    widened threshold for both tests let a vehicle go and took it again every look at 0.52 m)."""
    return (d_safe_m + margin_m * (2.0 if holding else 1.0), d_safe_m + margin_m * (0.5 if holding else 1.0))


def hold_without_ground_station(path, gamma_s: float, rate: float, obstacle_path, reach, *, clearance_m: float,
                                look_ahead_s: float, step_s: float = 0.1, samples: int = 40,
                                standing_clearance_m: float | None = None) -> tuple[bool, float, str]:
    """A protected vehicle that has lost the ground station (nobody senses the obstacle now).

    ``reach(tau)`` gives ``(s_low, s_high)``: where the obstacle can be ``tau`` seconds from now
    (``obstacle_s_bounds`` of the last estimate), for an array of ``tau``. Flying on at ``rate``, the vehicle is at
    ``p_i(gamma + rate tau)``; if that comes within ``clearance_m`` of any place the obstacle can
    be at the same ``tau`` (over ``look_ahead_s``), it holds, provided where it stands is clear of
    every place the obstacle can be over that time; already in the crossing, it goes on through
    (stopping there is worse). Returns ``(hold, standing_m, why)``, ``standing_m`` the closest
    the obstacle can come to the vehicle standing where it is. ``standing_clearance_m`` (default
    ``clearance_m``) is the test of where it stands: a caller with hysteresis widens the flying-on
    test and narrows this one while holding, so that both make staying put easier, not leaving."""
    d_on, d_here = flying_on_and_standing_m(path, gamma_s, rate, obstacle_path, reach, look_ahead_s=look_ahead_s,
                                            step_s=step_s, samples=samples)
    standing = clearance_m if standing_clearance_m is None else standing_clearance_m
    if d_on >= clearance_m:
        return False, d_here, f"flying on keeps {d_on:.2f} m from wherever the obstacle can be"
    if d_here < standing:
        return False, d_here, f"already {d_here:.2f} m from where the obstacle can be: going on through"
    return True, d_here, f"flying on could come {d_on:.2f} m from the obstacle: holding {d_here:.2f} m clear"


UNCERTAIN_LOOK_AHEAD_S = 20.0  # virtual seconds of its own path a protected vehicle checks against the reach


def hold_for_uncertain_obstacle(mission, vid: str, gamma_s: float, gamma_dot: float, last, t_s: float, *,
                                holding: bool, look_ahead_s: float = UNCERTAIN_LOOK_AHEAD_S) -> tuple[bool, float, str]:
    """The one rule for a protected vehicle when the obstacle is not known now: the ground
    station lost (the agent's rule) or its sensor suspect (the station's). ``last`` is the last
    trusted ``(t_s, s_s, pace_o)`` of the obstacle, or None: then it is where its declaration
    lets it be since ``s = 0`` at mission time 0, its pace anywhere in eq. 15's band. The
    obstacle's reach grows with the age of ``last`` (``obstacle_s_bounds``); the vehicle is
    judged on the motion it would fly on with (at least eq. 5's floor: a held vehicle as it
    would resume), with ``hold_clearances_m``'s hysteresis. Returns
    ``hold_without_ground_station``'s ``(hold, standing_m, why)``."""
    ob, bounds = mission.obstacle, mission.bounds
    pace_max = 1.0 + ob.pace_dev_max
    if last is None:
        def reach(tau):
            return (obstacle_s_bounds(0.0, 1.0 - ob.pace_dev_max, t_s + tau, ob.pace_ddot_max, pace_max)[0],
                    obstacle_s_bounds(0.0, pace_max, t_s + tau, ob.pace_ddot_max, pace_max)[1])
    else:
        t_last, s_last, pace_last = last
        age = t_s - t_last

        def reach(tau):
            return obstacle_s_bounds(s_last, pace_last, age + tau, ob.pace_ddot_max, pace_max)

    flying, standing = hold_clearances_m(mission.d_safe_m, mission.safety.margin_m, holding=holding)
    return hold_without_ground_station(mission.vehicle(vid).trajectory, gamma_s, max(gamma_dot, bounds.gamma_dot_low),
                                       ob.trajectory, reach, clearance_m=flying, look_ahead_s=look_ahead_s,
                                       standing_clearance_m=standing)


def flying_on_and_standing_m(path, gamma_s: float, rate: float, obstacle_path, reach, *, look_ahead_s: float,
                             step_s: float = 0.1, samples: int = 40) -> tuple[float, float]:
    """Closest the obstacle can come over ``look_ahead_s``: to the vehicle flying on at ``rate``,
    and to the vehicle standing where it is."""
    tau = np.arange(0.0, look_ahead_s + 0.5 * step_s, step_s)
    lows, highs = (np.broadcast_to(np.asarray(x, dtype=float), tau.shape) for x in reach(tau))  # reach takes arrays
    frac = np.linspace(0.0, 1.0, samples)
    s = lows[:, None] + (highs - lows)[:, None] * frac[None, :]  # (tau, samples)
    ob = obstacle_path.position_enu_m(s.ravel()).reshape(tau.size, samples, 3)
    mine = path.position_enu_m(gamma_s + rate * tau)  # (tau, 3)
    here = path.position_enu_m(gamma_s)[0]
    return _closest_m(ob, mine[:, None, :]), _closest_m(ob, here[None, None, :])


def _closest_m(places: np.ndarray, to: np.ndarray) -> float:
    """``np.linalg.norm(places - to, axis=-1).min()`` to the bit, at a third of its cost: the
    same squares summed in norm's order, a component at a time (numpy is slow on a short last
    axis), and one square root, of the smallest (sqrt is monotonic and correctly rounded, so it
    commutes with min). ``to`` broadcasts against ``places``; both end in a 3-vector."""
    acc = None
    for k in range(3):
        d = places[..., k] - to[..., k]
        d *= d
        acc = d if acc is None else np.add(acc, d, out=acc)
    return float(np.sqrt(acc.min()))


GS_LOSS_EVERY = 5  # ticks between two looks at the obstacle without the ground station


@dataclass
class GroundStationLoss:
    """One vehicle's safe state as its agent keeps it, with or without its ground station
    (docs/law.md, ground-station loss): pure, the agent's shell feeds it what its links hold.

    While the station's safe-state message is fresh (``stale_s``: the pace's staleness), its word
    is the vehicle's. Once it is stale its last word stands, and a protected vehicle
    (``protected``: it has a conflict) with a conflict still ahead holds clear of the obstacle's
    path until the last estimate, its uncertainty growing with its age, says the obstacle is past
    (``hold_for_uncertain_obstacle``, looked at every GS_LOSS_EVERY ticks). Nobody watches the
    separations then: the plan keeps vehicles apart only while their gammas agree, so a vehicle
    whose neighbour holds (``gamma_dot`` exactly 0) holds with it, if where it stands is clear of
    the obstacle."""

    mission: object  # the Mission
    vid: str
    protected: bool
    stale_s: float
    holding_for_obstacle: bool = False
    standing_clear: bool = True  # where it stands is clear of where the obstacle can be (last look)

    def must_hold(self, k: int, t_s: float, safe, estimate, gamma_s: float, gamma_dot: float,
                  neighbours_rates) -> tuple[bool, str | None]:
        """Whether the vehicle holds at tick ``k``, and what changed to say (None: nothing).
        ``safe``: the station's newest safe-state message (``t_s``, ``hold``), None: none yet;
        ``estimate()``: its newest obstacle estimate (``t_s``, ``s_s``, ``pace_o``) or None, and
        ``neighbours_rates()``: the fresh neighbours' ``gamma_dot``, each asked for only when the
        rule needs it (a read of the shell's links counts what it delivers and what is stale)."""
        if safe is None:
            return False, None
        said = self.vid in safe.hold
        if self.mission.safety.policy == "none" or t_s - safe.t_s <= self.stale_s:
            self.holding_for_obstacle, self.standing_clear = False, True
            return said, None
        why = None
        if self.protected and k % GS_LOSS_EVERY == 0 and (est := estimate()) is not None:
            m = self.mission
            verdict, d_here, reason = hold_for_uncertain_obstacle(
                m, self.vid, gamma_s, gamma_dot, (est.t_s, est.s_s, est.pace_o), t_s,
                holding=self.holding_for_obstacle)
            self.standing_clear = d_here >= m.d_safe_m + m.safety.margin_m
            if verdict != self.holding_for_obstacle:
                why = reason
            self.holding_for_obstacle = verdict
        if self.holding_for_obstacle:
            return True, why
        return said or (self.standing_clear and any(rate == 0.0 for rate in neighbours_rates())), why

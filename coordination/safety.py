"""The last resort when the pace cannot help (docs/law.md, "Safe state"): from the vehicles'
measured positions and velocities, which vehicles must hold so that no predicted separation
falls below ``d_safe``.

The pace law moves every virtual target together and never below ``1 - gamma_dot_max``: it
cannot stop a vehicle behind one that is parked on their shared path (its agent dead, frozen or
restarting). Prediction here is constant velocity over a short horizon, on the truth (the
vehicles' own telemetry), not on the plans or on what the agents say.
"""

from __future__ import annotations

import numpy as np


def closest_approach_m(dp: np.ndarray, dv: np.ndarray, horizon_s: float) -> np.ndarray:
    """Min over ``tau`` in ``[0, horizon]`` of ``|dp + dv tau|``, for rows of relative position
    and velocity (closed form: the unconstrained minimiser clipped to the horizon)."""
    vv = np.einsum("ij,ij->i", dv, dv)
    tau = np.where(vv > 1e-12, -np.einsum("ij,ij->i", dp, dv) / np.where(vv > 1e-12, vv, 1.0), 0.0)
    tau = np.clip(tau, 0.0, horizon_s)
    return np.linalg.norm(dp + dv * tau[:, None], axis=1)


def vehicles_to_hold(ids: list[str], pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, *, horizon_s: float,
                     threshold_m: float) -> dict[str, str]:
    """Vehicle id -> why it holds: every vehicle of a pair whose predicted closest approach
    within ``horizon_s`` is below ``threshold_m`` and whose own velocity closes the gap. A
    vehicle that is moving away, or standing still, does not hold (holding it would not help,
    and a parked vehicle is the very thing the others hold for).

    ``vel_enu_mps`` of a vehicle that is holding is the velocity it would have if it resumed
    (its path's velocity at its gamma), so a hold is only released when resuming is safe.
    Rows with a non-finite position (no telemetry) are left out.
    """
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_mps, dtype=float)
    ok = np.flatnonzero(np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1))
    if ok.size < 2:
        return {}
    iu, ju = np.triu_indices(ok.size, 1)
    a, b = ok[iu], ok[ju]
    dp = pos[b] - pos[a]
    dv = vel[b] - vel[a]
    d = closest_approach_m(dp, dv, horizon_s)
    out: dict[str, str] = {}
    for k in np.flatnonzero(d < threshold_m):
        i, j = int(a[k]), int(b[k])
        gap = pos[j] - pos[i]
        for me, other, towards in ((i, j, gap), (j, i, -gap)):
            if float(np.dot(vel[me], towards)) > 1e-9:  # my own motion closes the gap
                out.setdefault(ids[me], f"{ids[other]} predicted {d[k]:.2f} m away within {horizon_s:g} s")
    return out


def vehicles_to_hold_for_obstacle(ids: list[str], pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, obstacle_pos_enu_m,
                                  obstacle_vel_enu_mps, *, horizon_s: float, threshold_m) -> dict[str, str]:
    """The same rule against the non-cooperative obstacle, which never holds: a vehicle holds if
    its predicted closest approach to the obstacle is below ``threshold_m`` (one for all, or one
    per vehicle) and its own motion closes the gap (an obstacle coming at a vehicle that stands
    still is not helped by holding)."""
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_mps, dtype=float)
    ob_p = np.asarray(obstacle_pos_enu_m, dtype=float)
    ob_v = np.asarray(obstacle_vel_enu_mps, dtype=float)
    ok = np.flatnonzero(np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1))
    if ok.size == 0 or not (np.all(np.isfinite(ob_p)) and np.all(np.isfinite(ob_v))):
        return {}
    d = closest_approach_m(ob_p[None, :] - pos[ok], ob_v[None, :] - vel[ok], horizon_s)
    threshold = np.broadcast_to(np.asarray(threshold_m, dtype=float), (len(ids),))[ok]
    out = {}
    for k in np.flatnonzero(d < threshold):
        i = int(ok[k])
        if float(np.dot(vel[i], ob_p - pos[i])) > 1e-9:
            out[ids[i]] = f"the obstacle predicted {d[k]:.2f} m away within {horizon_s:g} s"
    return out


def obstacle_s_bounds(s_est: float, pace_o: float, age_s, pace_ddot_max: float,
                      pace_max: float):
    """Where the obstacle can be ``age_s`` after an estimate ``(s, pace_o)``, if its pace changes by
    at most ``pace_ddot_max`` per second (eq. 15's bound) and stays in ``[0, pace_max]``: the
    uncertainty the last estimate carries grows quadratically with its age. ``age_s`` may be an
    array (one bound per age, in one pass: the ground station asks for 200 of them a tick)."""
    a = max(pace_ddot_max, 1e-9)
    tau = np.maximum(np.asarray(age_s, dtype=float), 0.0)
    p0 = min(max(pace_o, 0.0), pace_max)
    t_stop = p0 / a  # slowing as hard as it may, it stops then
    low = s_est + np.where(tau < t_stop, p0 * tau - 0.5 * a * tau * tau, p0 * p0 / (2 * a))
    t_top = (pace_max - p0) / a
    high = s_est + np.where(tau < t_top, p0 * tau + 0.5 * a * tau * tau,
                            p0 * t_top + 0.5 * a * t_top * t_top + pace_max * (tau - t_top))
    if low.ndim == 0:
        return float(low), float(high)
    return low, high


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
    return (float(np.linalg.norm(ob - mine[:, None, :], axis=2).min()),
            float(np.linalg.norm(ob - here[None, None, :], axis=2).min()))

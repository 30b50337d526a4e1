"""Fast deterministic single-process simulator of a whole mission, vectorised over vehicles.

Simulated time only; the clock is the tick counter. Each tick (length ``dt = 1 / rate_hz``):

1. every vehicle publishes its state; the seeded fault model decides, per directed link,
   whether the message is lost and how long it travels (``coordination.faults``);
2. messages that have arrived replace the receiver's copy of that neighbour if newer; a copy
   older than ``freshness_s`` leaves the law's sum (optionally extrapolated by its age with
   the neighbour's gamma_dot: delay compensation);
3. the ground station (virtual leader) estimates the obstacle's virtual time and pace from its
   measured position and speed (eq. 13-14) and runs the avoidance law; the mission pace is
   limited by eq. 19-20;
4. ``coordination.law.step`` advances every gamma (eq. 18, bounds eq. 5-6; zero-order hold on
   gamma_ddot, exact double integration over the tick: see the law's docstring);
5. vehicle models track ``p_i(gamma_i)`` with feed-forward ``p_i'(gamma_i) gamma_dot_i``
   (ideal, or first/second-order trackers with speed/acceleration limits, explicit Euler).

Per-receiver neighbour sums use a CSR matrix over the directed links (sparse for large N).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp

from coordination import law
from coordination.avoidance import PaceState, limit_pace
from coordination.mission_pace import decide_pace
from coordination.faults import LinkFaultModel
from coordination.conflicts import conflicts_for
from coordination.graph import PE_BIN_S, PE_MAX_N, LinkSchedule
from coordination.mission import Mission
from coordination.obstacle import Conflict, ObstacleEstimate, estimate_obstacle
from coordination.trajectories import TrajectoryBank

from coordination.tracking import UnicycleGroup, track

# Above this many vehicles pairwise separation is not computed every tick (O(N^2)).
SEPARATION_MAX_N = 300
@dataclass
class Options:
    avoidance: bool | None = None  # None: as the mission says
    progress: Callable[[float], None] | None = None  # called with the fraction done
    record: bool = True
    baseline: bool = True  # also run without avoidance, for the paper's light-blue line


@dataclass
class Record:
    """Recorded time series: arrays of shape (steps,) or (steps, n)."""

    t_s: np.ndarray
    gamma: np.ndarray
    gamma_dot: np.ndarray
    gamma_ddot: np.ndarray
    chi_i: np.ndarray
    pace: np.ndarray
    pos_enu_m: np.ndarray  # (steps, n, 3)
    target_enu_m: np.ndarray  # (steps, n, 3)
    obstacle_distance_m: np.ndarray
    gamma_delta_s: np.ndarray  # per protected vehicle with a conflict, NaN otherwise
    obstacle_enu_m: np.ndarray  # (steps, 3)
    pace_o: np.ndarray


@dataclass
class SimResult:
    mission: Mission
    ids: list[str]
    roles: list[str]
    virtual: np.ndarray
    record: Record | None
    summary: dict
    conflicts: dict[str, Conflict] = field(default_factory=dict)
    baseline: "SimResult | None" = None


class _Links:
    """Directed links sorted by (receiver, sender) so CSR data order is link order."""

    def __init__(self, mission: Mission, index: dict[str, int]):
        pairs = [(index[a], index[b]) for a, b in mission.network.edges]
        directed = [(i, j) for i, j in pairs] + [(j, i) for i, j in pairs]
        directed.sort(key=lambda e: (e[1], e[0]))
        n = len(index)
        self.src = np.array([e[0] for e in directed], dtype=np.int64)
        self.dst = np.array([e[1] for e in directed], dtype=np.int64)
        self.n_links = len(directed)
        self.matrix = sp.csr_matrix(
            (np.ones(self.n_links), (self.dst, self.src)), shape=(n, n)
        )
        self.matrix.sort_indices()
        self.unit = np.ones(self.n_links)
        self.counts = np.bincount(self.dst, minlength=n)
        self.degree = self.counts.astype(float)


def simulate(mission: Mission, options: Options | None = None) -> SimResult:
    """Run ``mission`` to ``duration_s``; deterministic for a given mission (and seed)."""
    options = options or Options()
    result = _simulate(mission, options, avoidance_on=mission.avoidance.enabled if options.avoidance is None else options.avoidance)
    if options.baseline and result.conflicts and mission.avoidance.enabled and options.avoidance is not False:
        result.baseline = _simulate(mission, Options(progress=None, record=options.record, baseline=False), avoidance_on=False)
        result.summary["without_avoidance"] = {
            "min_obstacle_distance_m": result.baseline.summary["min_obstacle_distance_m"],
            "collision_free": result.baseline.summary["collision_free"],
        }
    return result


def _simulate(mission: Mission, options: Options, avoidance_on: bool) -> SimResult:
    ids = mission.ids
    n = len(ids)
    index = {vid: i for i, vid in enumerate(ids)}
    dt = mission.dt_s
    steps = int(round(mission.duration_s / dt))
    rec_every = max(1, int(round(mission.rate_hz / mission.record_hz)))
    gains, bounds = mission.gains, mission.bounds
    vehicles = mission.vehicles
    is_leader = np.array([v.role == "leader" for v in vehicles])
    virtual = np.array([v.virtual for v in vehicles])
    real = ~virtual
    state = law.CoordState(
        gamma=np.array([v.gamma0_s for v in vehicles], dtype=float),
        gamma_dot=np.array([v.gamma_dot0 for v in vehicles], dtype=float),
        chi_i=np.array([v.chi_i0 for v in vehicles], dtype=float),
        is_leader=is_leader,
    )
    leader_idx = int(np.flatnonzero(is_leader)[0])

    # --- links and faults -------------------------------------------------------------------
    links = _Links(mission, index)
    rng = np.random.default_rng(mission.seed)
    faults = LinkFaultModel([ids[i] for i in links.src], [ids[i] for i in links.dst], mission.network.faults, rng)
    ideal_net = not mission.network.faults.any
    fresh_ticks = mission.network.freshness_s / dt
    compensate = mission.network.delay_compensation
    delay_ticks_max = int(np.ceil(faults.max_delay_s / dt - 1e-9)) if faults.has_delay else 0
    hist_len = delay_ticks_max + 2
    hist_gamma = np.zeros((hist_len, n))
    hist_gdot = np.zeros((hist_len, n))
    pending = np.full((delay_ticks_max + 1, links.n_links), -1, dtype=np.int64)
    last_stamp = np.full(links.n_links, -(10**9), dtype=np.int64)
    last_gamma = np.zeros(links.n_links)
    last_gdot = np.zeros(links.n_links)
    counters = {"sent": 0, "delivered": 0, "dropped": 0, "stale_ticks": 0}
    ones = np.ones(n)
    track_links = links.n_links <= 400  # per-link counters in the summary for small fleets
    link_delivered = np.zeros(links.n_links, dtype=np.int64)
    link_dropped = np.zeros(links.n_links, dtype=np.int64)
    schedule = LinkSchedule(n, links.src, links.dst, dt, PE_BIN_S) if 1 < n <= PE_MAX_N else None
    all_up = np.ones(links.n_links, dtype=bool)

    # --- paths, vehicles, obstacle -----------------------------------------------------------
    bank = TrajectoryBank([v.trajectory for v in vehicles])
    target = np.zeros((n, 3))
    dpdg = np.zeros((n, 3))
    bank.evaluate(state.gamma, target, dpdg)
    pos = target.copy()
    vel = dpdg * state.gamma_dot[:, None]
    model_type = np.array([v.model.type for v in vehicles])
    vmax = np.array([v.model.max_speed_mps for v in vehicles])
    amax = np.array([v.model.max_accel_mps2 for v in vehicles])
    kp = np.array([v.model.kp for v in vehicles])
    kd = np.array([v.model.kd for v in vehicles])
    m_ideal = model_type == "ideal"
    all_ideal = bool(np.all(m_ideal))
    model_groups = [(kind, np.flatnonzero(model_type == kind)) for kind in ("ideal", "first_order", "second_order")
                    if np.any(model_type == kind)]
    uni_idx = np.flatnonzero(model_type == "unicycle")
    unicycles = None
    if uni_idx.size:
        wmax = np.array([v.model.max_yaw_rate_radps for v in vehicles])
        unicycles = UnicycleGroup(pos[uni_idx], dpdg[uni_idx] * state.gamma_dot[uni_idx, None], vmax[uni_idx],
                                  amax[uni_idx], wmax[uni_idx])

    ob = mission.obstacle
    conflicts = conflicts_for(mission) if (ob is not None and mission.avoidance.protect) else {}
    conflict_ids = [vid for vid in ids if vid in conflicts]
    conflict_idx = np.array([index[v] for v in conflict_ids], dtype=int)
    ob_s, ob_pace = 0.0, (ob.pace.target(0.0) if ob else 1.0)
    est = ObstacleEstimate(0.0, 1.0)
    ob_pos = ob.trajectory.position_enu_m(0.0)[0] if ob else np.full(3, np.nan)
    ob_vel = np.zeros(3)

    pace = PaceState(mission.pace.target(0.0), 0.0)
    switch_off = mission.avoidance.switch_off_s

    # --- recording and metrics ----------------------------------------------------------------
    n_rec = steps // rec_every + 1
    rec = None
    if options.record:
        rec = Record(
            t_s=np.zeros(n_rec), gamma=np.zeros((n_rec, n)), gamma_dot=np.zeros((n_rec, n)),
            gamma_ddot=np.zeros((n_rec, n)), chi_i=np.zeros((n_rec, n)), pace=np.zeros(n_rec),
            pos_enu_m=np.zeros((n_rec, n, 3)), target_enu_m=np.zeros((n_rec, n, 3)),
            obstacle_distance_m=np.full((n_rec, n), np.nan), gamma_delta_s=np.full((n_rec, n), np.nan),
            obstacle_enu_m=np.full((n_rec, 3), np.nan), pace_o=np.full(n_rec, np.nan),
        )
    max_coord_err = 0.0
    min_ob_dist = np.full(n, np.inf)
    track_err_max, track_err_sum, track_err_ticks = np.zeros(n), np.zeros(n), 0  # |p_i(gamma_i) - p_i|
    min_sep = np.inf
    min_sep_pair = None
    bound_violations = 0
    saturated_ticks = 0
    pace_err_last10 = 0.0
    gd_active = {vid: [] for vid in conflicts}  # gamma_delta while the law acts (its worst goes in the summary)
    gdd = np.zeros(n)
    gamma_delta = np.full(n, np.nan)
    real_idx = np.flatnonzero(real)
    sep_pairs = None
    if 1 < real_idx.size <= SEPARATION_MAX_N:
        iu, ju = np.triu_indices(real_idx.size, 1)
        sep_pairs = (real_idx[iu], real_idx[ju])
    positions_each_tick = (not all_ideal) or ob is not None or sep_pairs is not None
    tol = 1e-9
    progress_every = max(1, steps // 50)
    track_lag = mission.tracking.on and positions_each_tick and not all_ideal  # Remark 4's term

    for k in range(steps + 1):
        t = k * dt
        # 1-2. exchange of states over the faulty network
        if ideal_net:
            links.matrix.data = links.unit
            disagreement = links.degree * state.gamma - links.matrix @ state.gamma
            counters["sent"] += links.n_links
            counters["delivered"] += links.n_links
            up = None
        else:
            delivered, delay_s = faults.sample(t)
            counters["sent"] += links.n_links
            n_del = int(np.count_nonzero(delivered))
            counters["delivered"] += n_del
            counters["dropped"] += links.n_links - n_del
            if track_links:
                link_delivered += delivered
                link_dropped += ~delivered
            if faults.has_delay:
                slot = k % hist_len
                hist_gamma[slot] = state.gamma
                hist_gdot[slot] = state.gamma_dot
                d_ticks = np.ceil(delay_s / dt - 1e-9).astype(np.int64)
                arrive_now = delivered & (d_ticks == 0)
                later = np.flatnonzero(delivered & (d_ticks > 0))
                if later.size:
                    slots = (k + d_ticks[later]) % pending.shape[0]
                    pending[slots, later] = np.maximum(pending[slots, later], k)
                row = pending[k % pending.shape[0]]
                # messages sent on earlier ticks that arrive at this one, if newer than what is held
                upd = (row >= 0) & (row > last_stamp)
                if np.any(upd):
                    stamps = row[upd]
                    g_sent = hist_gamma[stamps % hist_len, links.src[upd]]
                    gd_sent = hist_gdot[stamps % hist_len, links.src[upd]]
                    last_gamma[upd] = g_sent - gd_sent * (stamps * dt) if compensate else g_sent
                    last_gdot[upd] = gd_sent
                    last_stamp[upd] = stamps
                row[:] = -1
            else:
                arrive_now = delivered
            # Held copy per link as a line in time, gamma_j(t) ~ intercept + gamma_dot_j t, so delay
            # compensation (extrapolating the copy by its age) costs one multiply-add per link.
            sent = state.gamma[links.src]
            if compensate:
                sent_rate = state.gamma_dot[links.src]
                np.copyto(last_gdot, sent_rate, where=arrive_now)
                sent -= sent_rate * t
            np.copyto(last_gamma, sent, where=arrive_now)
            np.copyto(last_stamp, k, where=arrive_now)
            up = last_stamp >= k - fresh_ticks
            counters["stale_ticks"] += links.n_links - int(np.count_nonzero(up))
            value = last_gamma + last_gdot * t if compensate else last_gamma
            # sum over fresh links of (gamma_i - gamma_j), links grouped by receiver (CSR order)
            contrib = np.repeat(state.gamma, links.counts) - value
            contrib *= up
            links.matrix.data = contrib
            disagreement = links.matrix @ ones  # segment sum per receiver
        if schedule is not None:
            schedule.add(all_up if up is None else up)

        # 3. obstacle and mission pace (the ground station)
        if ob is not None:
            ob_pos = ob.trajectory.position_enu_m(ob_s)[0]
            ob_vel = ob.trajectory.velocity_enu_mps(ob_s)[0] * ob_pace
            if k == 0:
                est = ObstacleEstimate(ob_s, ob_pace)
            est = estimate_obstacle(ob.trajectory, ob_pos, ob_vel, est)
        lag = (law.along_path_lag_m(dpdg[real_idx], target[real_idx] - pos[real_idx], mission.tracking.delta_mps)
               if track_lag else None)
        decision = decide_pace(mission, conflicts, t, float(state.gamma[leader_idx]),
                               est if ob is not None else None, avoidance_on, lag_m=lag)
        for vid, value in decision.gamma_delta_s.items():
            gamma_delta[index[vid]] = value
        raw_pace = decision.raw_pace
        pace = limit_pace(pace, raw_pace, bounds, dt) if k > 0 else pace

        # metrics on the state at time t
        if k * dt >= 1.0 - tol:
            err = float(state.gamma.max() - state.gamma.min()) if n > 1 else 0.0
            max_coord_err = max(max_coord_err, err)
        if t >= mission.duration_s - 10.0 - tol:
            pace_err_last10 = max(pace_err_last10, float(np.max(np.abs(state.gamma_dot - pace.pace))))
        if positions_each_tick:
            te = np.linalg.norm(pos - target, axis=1)
            np.fmax(track_err_max, te, out=track_err_max)
            track_err_sum += te
            track_err_ticks += 1
        if ob is not None:
            ob_dist = np.linalg.norm(pos - ob_pos, axis=1)
            ob_dist[virtual] = np.nan
            np.fmin(min_ob_dist, ob_dist, out=min_ob_dist)
        else:
            ob_dist = None
        if sep_pairs is not None:
            d = np.linalg.norm(pos[sep_pairs[0]] - pos[sep_pairs[1]], axis=1)
            j = int(np.argmin(d))
            if d[j] < min_sep:
                min_sep, min_sep_pair = float(d[j]), (ids[sep_pairs[0][j]], ids[sep_pairs[1][j]])
        if conflict_ids and avoidance_on and (switch_off is None or t < switch_off):
            for vid, i in zip(conflict_ids, conflict_idx):
                gd_active[vid].append(float(gamma_delta[i]))

        if rec is not None and k % rec_every == 0:
            r = k // rec_every
            rec.t_s[r] = t
            rec.gamma[r] = state.gamma
            rec.gamma_dot[r] = state.gamma_dot
            rec.gamma_ddot[r] = gdd
            rec.chi_i[r] = np.where(is_leader, np.nan, state.chi_i)
            rec.pace[r] = pace.pace
            rec.pos_enu_m[r] = pos
            rec.target_enu_m[r] = target
            if ob_dist is not None:
                rec.obstacle_distance_m[r] = ob_dist
                rec.obstacle_enu_m[r] = ob_pos
                rec.pace_o[r] = est.pace_o
            rec.gamma_delta_s[r] = gamma_delta
        if options.progress is not None and k % progress_every == 0:
            options.progress(k / steps)
        if k == steps:
            break

        # 4. coordination law
        res = law.step(state, disagreement, pace.pace, gains, bounds, dt, mission.anti_windup)
        gdd = res.gamma_ddot
        gd_new = res.state.gamma_dot
        if (gd_new.max() > bounds.gamma_dot_high + tol or gd_new.min() < bounds.gamma_dot_low - tol
                or max(gdd.max(), -gdd.min()) > bounds.gamma_ddot_max + tol):
            bound_violations += int(np.count_nonzero(
                (np.abs(gd_new - 1.0) > bounds.gamma_dot_max + tol) | (np.abs(gdd) > bounds.gamma_ddot_max + tol)))
        saturated_ticks += int(np.count_nonzero(res.saturated))
        state = res.state

        # obstacle moves at its actual (unknown to the fleet) pace
        if ob is not None:
            ob_target = ob.pace.target(t)
            step_max = ob.pace_ddot_max * dt
            ob_s += ob_pace * dt
            ob_pace += float(np.clip(ob_target - ob_pace, -step_max, step_max))

        # 5. vehicles track their virtual targets (an ideal fleet with nothing to measure each
        # tick is only placed on its paths when it is recorded)
        if not positions_each_tick and (k + 1) % rec_every != 0 and k + 1 != steps:
            continue
        bank.evaluate(state.gamma, target, dpdg)
        ff = dpdg * state.gamma_dot[:, None]
        if all_ideal:
            pos[:] = target
            vel[:] = ff
        else:
            for kind, idx in model_groups:
                pos[idx], vel[idx] = track(kind, pos[idx], vel[idx], target[idx], ff[idx],
                                           kp[idx], kd[idx], vmax[idx], amax[idx], dt)
            if unicycles is not None:
                pos[uni_idx], vel[uni_idx] = unicycles.step(target[uni_idx], ff[uni_idx], dt)

    if options.progress is not None:
        options.progress(1.0)

    pe = schedule.mu(1.0) if schedule is not None and steps * dt >= 2.0 else None
    final_err = float(state.gamma.max() - state.gamma.min()) if n > 1 else 0.0
    real_ids = [ids[i] for i in real_idx]
    summary = {
        "mission": mission.name,
        "runner": "sim",
        "seed": mission.seed,
        "avoidance": bool(avoidance_on),
        "duration_s": mission.duration_s,
        "rate_hz": mission.rate_hz,
        "vehicles": n,
        "max_coordination_error_s": max_coord_err,
        "final_coordination_error_s": final_err,
        "pace_tracking_error": pace_err_last10,
        "final_pace": pace.pace,
        "d_safe_m": mission.d_safe_m,
        "min_obstacle_distance_m": (
            {vid: float(min_ob_dist[index[vid]]) for vid in real_ids} if ob is not None else {}
        ),
        "min_separation_m": float(min_sep) if np.isfinite(min_sep) else None,
        "min_separation_pair": list(min_sep_pair) if min_sep_pair else None,
        "tracking_error_m": {vid: {"max": float(track_err_max[index[vid]]),
                                   "mean": float(track_err_sum[index[vid]] / max(track_err_ticks, 1))}
                             for vid in real_ids},
        # the simulator's vehicle models are the truth, and it records them on every tick
        "record": {"complete": True, "truth": {vid: "model" for vid in real_ids}, "missing_ticks": {}},
        "bound_violations": bound_violations,
        "saturated_steps": saturated_ticks,
        "conflicts": {vid: c.summary(c.worst(gd_active[vid])) for vid, c in conflicts.items()},
        "pe_mu_measured": pe,
        "messages": {**counters, "links": links.n_links},
    }
    ob_ok = all(summary["min_obstacle_distance_m"][v] >= mission.d_safe_m for v in real_ids) if ob is not None else True
    sep_ok = summary["min_separation_m"] is None or summary["min_separation_m"] >= mission.d_safe_m
    summary["collision_free"] = bool(ob_ok and sep_ok)
    summary["link_counters"] = {
        f"{ids[s]}->{ids[d]}": {"sent": int(steps + 1), "delivered": int(link_delivered[e]) if not ideal_net else int(steps + 1),
                                "dropped": int(link_dropped[e])}
        for e, (s, d) in enumerate(zip(links.src, links.dst))
    } if track_links else None
    return SimResult(mission, ids, [v.role for v in vehicles], virtual, rec, summary, conflicts)

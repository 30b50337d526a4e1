"""Derived quantities of a mission, for ``pacekeeper check``: what the planner and the theorems say."""

from __future__ import annotations

import numpy as np

from .conflicts import conflicts_for
from .faults import LinkFaultModel
from .graph import PE_MAX_N, LinkSchedule, laplacian, theorem1_check, theorem2_check
from .mission import Mission
from .trajectories import min_pairwise_distance_m

PE_DT_S = 0.1


def link_schedule_mu(mission: Mission, window_s: float) -> float | None:
    """Eq. 10 on the links the seeded fault model leaves up (fresh) over the mission, or None if N is large."""
    ids = mission.ids
    n = len(ids)
    if n < 2 or n > PE_MAX_N:
        return None
    index = {v: i for i, v in enumerate(ids)}
    pairs = [(index[a], index[b]) for a, b in mission.network.edges]
    src = np.array([i for i, j in pairs] + [j for i, j in pairs])
    dst = np.array([j for i, j in pairs] + [i for i, j in pairs])
    model = LinkFaultModel([ids[i] for i in src], [ids[i] for i in dst], mission.network.faults,
                           np.random.default_rng(mission.seed))
    dt = mission.dt_s
    fresh = mission.network.freshness_s
    last = np.full(src.size, -np.inf)  # send time of the newest copy that has arrived, per link
    schedule = LinkSchedule(n, src, dst, dt, PE_DT_S)
    in_flight: dict[int, list] = {}  # arrival tick -> [(links, send time)]
    for k in range(int(round(mission.duration_s / dt))):
        t = k * dt
        delivered, delay = model.sample(t)
        # a message counts from the first tick at or after its arrival, and from then on by the
        # age of what it carries: delayed past the next tick it is late, not lost
        arrive = k + np.ceil(np.broadcast_to(delay, src.shape) / dt - 1e-9).astype(int)
        for ka in np.unique(arrive[delivered]):
            in_flight.setdefault(int(ka), []).append((delivered & (arrive == ka), t))
        for links, sent in in_flight.pop(k, ()):
            last = np.where(links, np.maximum(last, sent), last)
        schedule.add((t - last) <= fresh)
    return schedule.mu(window_s)


def analyse(mission: Mission, window_s: float = 1.0) -> dict:
    ids = mission.ids
    n = len(ids)
    real = [v for v in mission.vehicles if not v.virtual]
    d_min, pair, t_at = min_pairwise_distance_m([v.trajectory for v in real], mission.duration_s * 1.2)
    index = {v: i for i, v in enumerate(ids)}
    L = laplacian(n, [(index[a], index[b]) for a, b in mission.network.edges])
    eig = np.linalg.eigvalsh(L)
    lambda2 = float(eig[1]) if n > 1 else 0.0
    mu_nominal = lambda2 * window_s  # fixed graph: integral of Q L Q^T over T
    mu_faults = link_schedule_mu(mission, window_s) if mission.network.faults.any else mu_nominal
    mu = mu_faults if mu_faults is not None else mu_nominal
    b = mission.bounds
    g = mission.gains
    th1 = theorem1_check(g.a, g.b, g.k, n, mission.n_leaders, max(mu, 1e-12), window_s,
                         b.gamma_dot_max, b.gamma_ddot_max, b.pace_dot_max, b.pace_ddot_max) if n > 1 else None
    conflicts = conflicts_for(mission)
    th2 = {}
    if mission.obstacle is not None:
        for vid, c in conflicts.items():
            th2[vid] = theorem2_check(c.case, c.gamma_safe_s, mission.avoidance.epsilon_s, mission.avoidance.eta,
                                      mission.obstacle.pace_dev_max, b.gamma_dot_max, b.gamma_ddot_max,
                                      b.pace_ddot_max).__dict__
    return {
        "mission": mission.name,
        "vehicles": n,
        "leaders": mission.n_leaders,
        "edges": len(mission.network.edges),
        "deconfliction": {
            "min_planned_separation_m": d_min if np.isfinite(d_min) else None,
            "pair": [real[pair[0]].id, real[pair[1]].id] if pair else None,
            "at_gamma_s": t_at,
            "margin_m": (d_min - mission.d_safe_m) if np.isfinite(d_min) else None,
            "eq1_holds": bool(not np.isfinite(d_min) or d_min >= mission.d_safe_m),
        },
        "graph": {"lambda2": lambda2, "connected": lambda2 > 1e-9 or n == 1},
        "pe": {"window_s": window_s, "mu_nominal": mu_nominal, "mu_with_faults": mu_faults},
        "theorem1": th1.__dict__ if th1 else None,
        "conflicts": {vid: {**c.__dict__, "gamma_o0_s": c.gamma_o0_s, "nominal_gamma_delta_s": c.nominal_gamma_delta_s}
                      for vid, c in conflicts.items()},
        "theorem2": th2,
    }


def format_analysis(a: dict) -> str:
    lines = [f"mission {a['mission']}: {a['vehicles']} vehicles, {a['leaders']} leader(s), {a['edges']} edges"]
    d = a["deconfliction"]
    if d["min_planned_separation_m"] is not None:
        lines.append(f"  eq. 1 deconfliction: min planned separation {d['min_planned_separation_m']:.3f} m "
                     f"({'-'.join(d['pair'])} at gamma {d['at_gamma_s']:.2f} s), margin {d['margin_m']:+.3f} m "
                     f"-> {'holds' if d['eq1_holds'] else 'VIOLATED'}")
    lines.append(f"  graph: lambda_2(L) = {a['graph']['lambda2']:.4f} ({'connected' if a['graph']['connected'] else 'NOT connected'})")
    pe = a["pe"]
    mf = pe["mu_with_faults"]
    lines.append(f"  eq. 10 PE-like condition, T = {pe['window_s']:g} s: mu = {pe['mu_nominal']:.4f} nominal"
                 + (f", {mf:.4f} with the mission's faults" if mf is not None else ", faults not measured (N too large)"))
    th1 = a["theorem1"]
    if th1:
        lines.append(f"  Theorem 1: lambda_TC < {th1['rate_bound']:.3e} 1/s; eq. 24 (pace_dot_max < gamma_dot_max) "
                     f"{'holds' if th1['pace_bound_ok'] else 'FAILS'}; gains as in appendix A (a = b/N, k <= gamma_lambda/4): "
                     f"{'yes' if th1['gains_as_in_proof'] else 'no'}; kappa1 = {th1['kappa1']:.3g}, kappa2 = {th1['kappa2']:.3g}; "
                     f"eq. 25 {'holds' if th1['eq25_ok'] else 'does not hold (the guarantee does not apply; the law may still work)'}")
    for vid, c in a["conflicts"].items():
        lines.append(f"  conflict {vid}: gamma_* = {c['gamma_star_s']:.2f} s, t_* = {c['t_star_s']:.2f} s, "
                     f"closest {c['min_distance_m']:.3f} m, case {c['case']}, gamma_safe = {c['gamma_safe_s']:+.2f} s, "
                     f"nominal gamma_delta = {c['nominal_gamma_delta_s']:+.2f} s")
        t2 = a["theorem2"].get(vid)
        if t2:
            lines.append(f"    Theorem 2 (case {t2['case']}): obstacle pace deviation allowed <= {t2['pace_o_max_allowed']:.3f}; "
                         f"epsilon <= |gamma_safe| gamma_dot_max {'holds' if t2['epsilon_ok'] else 'FAILS'}; "
                         f"eq. 27 {'holds' if t2['eq27_ok'] else 'FAILS'} (eta_bar = {t2['eta_bar']:.3f})")
    if not a["conflicts"]:
        lines.append("  no conflict with the obstacle's nominal path" if a.get("theorem2") is not None else "")
    return "\n".join(line for line in lines if line)

"""Derived quantities of a mission, for ``pacekeeper check``: what the planner and the theorems say."""

from __future__ import annotations

import numpy as np

from .conflicts import conflicts_for
from .faults import LinkFaultModel
from .graph import PE_MAX_N, LinkSchedule, laplacian, q_matrix, theorem1_check, theorem2_check
from .mission import Mission
from .trajectories import min_pairwise_distance_m
from .tuning import PACE_LAG_MAX_S, TuningError, analyse_loop, tune

# How many of the slowest coordination modes ``check`` prints.
MODES_SHOWN = 4

PE_DT_S = 0.1
PACE_LAG_SHOWN_MAX_S = PACE_LAG_MAX_S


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
    # eq. 10 from the first tick a copy can have arrived on: the first max-delay of the mission
    # is the link filling, not a link down (with a pure delay under the freshness, mu is the
    # lossless mu)
    first = int(np.ceil(model.max_delay_s / dt - 1e-9))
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
        if k >= first:
            schedule.add((t - last) <= fresh)
    return schedule.mu(window_s)


def initial_error_norm(mission: Mission) -> float:
    """``||x_TC(0)||`` of Theorem 1: ``xi(0) = Q gamma(0)`` (eq. 11), ``z(0) = gamma_dot(0) - pace(0)``
    and the followers' ``chi_I(0) - pace(0)``, from the mission's initial conditions."""
    vs = mission.vehicles
    pace0 = mission.pace.target(0.0)
    gamma0 = np.array([v.gamma0_s for v in vs])
    xi = q_matrix(len(vs)) @ gamma0
    z = np.array([v.gamma_dot0 for v in vs]) - pace0
    chi = np.array([v.chi_i0 for v in vs if v.role != "leader"]) - pace0
    return float(np.linalg.norm(np.concatenate([xi, z, chi])))


def reachable_lead_s(t_s: float, pace_dot_max: float, pace_ddot_max: float) -> float:
    """The largest ``|int_0^t (pace - 1)|`` eq. 19-20 allow: ramp at ``pace_ddot_max`` to
    ``pace_dot_max``, then hold (the obstacle on its nominal pace)."""
    t_ramp = pace_dot_max / pace_ddot_max
    if t_s <= t_ramp:
        return 0.5 * pace_ddot_max * t_s**2
    return pace_dot_max * (t_s - 0.5 * t_ramp)


def feasibility(mission: Mission, conflicts: dict) -> dict:
    """What the avoidance must hold at once, and whether it can (docs/law.md, feasibility).

    The fleet is coordinated, so every ``gamma_delta`` moves with one quantity: the fleet's lead
    on the obstacle ``D = gamma - s_o`` (0 when both are nominal), ``gamma_delta_c = D +
    nominal_c``. Case 2 asks ``gamma_delta_c <= gamma_safe_c``: ``D <= gamma_safe_c - nominal_c``;
    case 1 asks ``D >= gamma_safe_c - nominal_c``. The law holds every guarded conflict at every
    instant, so the mission is feasible only if the intervals meet, and if the pace can take
    ``D`` there (eq. 19-20) by each conflict's time."""
    b = mission.bounds
    per = {}
    lo, hi = -np.inf, np.inf
    lo_by, hi_by = None, None
    problems = []
    for vid, c in conflicts.items():
        edge = c.gamma_safe_s - c.nominal_gamma_delta_s
        reach = reachable_lead_s(c.t_star_s, b.pace_dot_max, b.pace_ddot_max)
        if c.case == 2:
            need = (-np.inf, edge)
            if edge < hi:
                hi, hi_by = edge, vid
            if edge < -reach:
                problems.append(f"{vid} needs the fleet {-edge:.2f} s behind the obstacle by t = {c.t_star_s:.1f} s; "
                                f"the pace bounds allow {reach:.2f} s")
        else:
            need = (edge, np.inf)
            if edge > lo:
                lo, lo_by = edge, vid
            if edge > reach:
                problems.append(f"{vid} needs the fleet {edge:.2f} s ahead of the obstacle by t = {c.t_star_s:.1f} s; "
                                f"the pace bounds allow {reach:.2f} s")
        per[vid] = {"case": c.case, "gamma_delta_needed_s": [c.gamma_safe_s, None] if c.case == 1 else [None, c.gamma_safe_s],
                    "lead_needed_s": [None if not np.isfinite(x) else float(x) for x in need],
                    "reachable_lead_s": float(reach)}
    if lo > hi:
        problems.insert(0, f"{hi_by} (case 2) needs the fleet's lead D <= {hi:+.2f} s and {lo_by} (case 1) needs "
                           f"D >= {lo:+.2f} s: no pace keeps both")
    return {"lead_interval_s": [None if not np.isfinite(lo) else float(lo), None if not np.isfinite(hi) else float(hi)],
            "binding": [lo_by, hi_by], "conflicts": per, "feasible": not problems, "problems": problems}


def loop_report(mission: Mission, propose: bool | None = True) -> dict | None:
    """The closed loop of eq. 21 on the nominal graph for the mission's gains, and the gains
    ``coordination.tuning`` proposes for it (``propose=None``: only if the mission's own gains
    leave the loop unstable or the leaders without authority; the search is most of
    ``check``'s time)."""
    n = len(mission.ids)
    if n < 2:
        return None
    index = {v: i for i, v in enumerate(mission.ids)}
    edges = [(index[a], index[b]) for a, b in mission.network.edges]
    leaders = [index[v.id] for v in mission.vehicles if v.role == "leader"]
    here = analyse_loop(n, edges, leaders, mission.gains, mission.dt_s)
    distinct = np.unique(np.round(here.eigenvalues, 9))  # a symmetric graph repeats its modes
    slow = sorted(distinct, key=lambda e: (-e.real, -e.imag))[:MODES_SHOWN]
    out = {"gains": mission.gains.__dict__, "auto": bool(mission.resolved.get("gains", {}).get("auto")),
           "stable": here.stable, "decay_rate_per_s": here.decay_rate, "settle_s": here.settle_s,
           "damping": here.damping, "pace_lag_s": here.pace_lag_s, "stiffness": here.stiffness,
           "slowest_modes": [[float(e.real), float(e.imag)] for e in slow], "modes": int(here.eigenvalues.size),
           "proposed": None}
    if propose is None:  # only where the mission needs it: an unstable loop, leaders without authority
        propose = not here.stable or here.pace_lag_s > PACE_LAG_MAX_S
    if propose and not out["auto"]:
        try:
            t = tune(n, edges, leaders, mission.bounds, mission.dt_s, freshness_s=mission.network.freshness_s)
            out["proposed"] = {"gains": t.gains.__dict__, "decay_rate_per_s": t.nominal.decay_rate,
                               "settle_s": t.nominal.settle_s, "pace_lag_s": t.nominal.pace_lag_s,
                               "pace_lag_ok": t.pace_lag_ok, "damping": t.nominal.damping}
        except TuningError as exc:
            out["proposed"] = {"error": str(exc)}
    return out


def analyse(mission: Mission, window_s: float = 1.0, propose: bool | None = True) -> dict:
    ids = mission.ids
    n = len(ids)
    real = [v for v in mission.vehicles if not v.virtual]
    # eq. 1 over the plan, t in [0, t_f]: the mission's own times, nothing past its end
    d_min, pair, t_at = min_pairwise_distance_m([v.trajectory for v in real], mission.duration_s)
    starts = [v.trajectory.position_enu_m(v.gamma0_s)[0] for v in real]
    overlapping = [(real[i].id, real[j].id, float(np.linalg.norm(starts[i] - starts[j])))
                   for i in range(len(real)) for j in range(i + 1, len(real))
                   if np.linalg.norm(starts[i] - starts[j]) < mission.d_safe_m]
    index = {v: i for i, v in enumerate(ids)}
    L = laplacian(n, [(index[a], index[b]) for a, b in mission.network.edges])
    eig = np.linalg.eigvalsh(L)
    lambda2 = float(eig[1]) if n > 1 else 0.0
    mu_nominal = lambda2 * window_s  # fixed graph: integral of Q L Q^T over T
    mu_faults = link_schedule_mu(mission, window_s) if mission.network.faults.any else mu_nominal
    mu = mu_faults if mu_faults is not None else mu_nominal
    b = mission.bounds
    g = mission.gains
    # Assumption 1 takes mu in (0, 1]: a better-connected graph does not buy a faster bound
    mu_theorem = min(max(mu, 1e-12), 1.0)
    x_tc0 = initial_error_norm(mission) if n > 1 else 0.0
    th1 = theorem1_check(g.a, g.b, g.k, n, mission.n_leaders, mu_theorem, window_s,
                         b.gamma_dot_max, b.gamma_ddot_max, b.pace_dot_max, b.pace_ddot_max,
                         x_tc0_norm=x_tc0) if n > 1 else None
    conflicts = conflicts_for(mission)
    feasible = feasibility(mission, conflicts) if mission.obstacle is not None and mission.avoidance.enabled else None
    th2 = {}
    if mission.obstacle is not None:
        for vid, c in conflicts.items():
            t2 = theorem2_check(c.case, c.gamma_safe_s, mission.avoidance.epsilon_s, mission.avoidance.eta,
                                mission.obstacle.pace_dev_max, b.gamma_dot_max, b.gamma_ddot_max, b.pace_ddot_max)
            th2[vid] = {**t2.__dict__, "pace_o_dev_declared": mission.obstacle.pace_dev_max,
                        "deviation_ok": bool(mission.obstacle.pace_dev_max <= t2.pace_o_max_allowed)}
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
            "d_safe_m": mission.d_safe_m,
            "overlapping_starts": overlapping,
        },
        "graph": {"lambda2": lambda2, "connected": lambda2 > 1e-9 or n == 1},
        "pe": {"window_s": window_s, "mu_nominal": mu_nominal, "mu_with_faults": mu_faults, "mu_theorem": mu_theorem},
        "theorem1": th1.__dict__ if th1 else None,
        "conflicts": {vid: {**c.__dict__, "gamma_o0_s": c.gamma_o0_s, "nominal_gamma_delta_s": c.nominal_gamma_delta_s}
                      for vid, c in conflicts.items()},
        "theorem2": th2,
        "feasibility": feasible,
        "obstacle": mission.obstacle is not None,
        "loop": loop_report(mission, propose),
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
                 + (f", {mf:.4f} with the mission's faults" if mf is not None else ", faults not measured (N too large)")
                 + (f"; Theorem 1 takes mu = {pe['mu_theorem']:.4g} (Assumption 1: mu in (0, 1])"
                    if pe.get("mu_theorem") is not None else ""))
    th1 = a["theorem1"]
    if th1:
        lines.append(f"  Theorem 1: lambda_TC < {th1['rate_bound']:.3e} 1/s; eq. 24 (pace_dot_max < gamma_dot_max) "
                     f"{'holds' if th1['pace_bound_ok'] else 'FAILS'}; gains as in appendix A (a = b/N, k <= gamma_lambda/4): "
                     f"{'yes' if th1['gains_as_in_proof'] else 'no'}; kappa1 = {th1['kappa1']:.3g}, kappa2 = {th1['kappa2']:.3g}; "
                     f"eq. 25 with ||x_TC(0)|| = {th1['x_tc0_norm']:.3g} "
                     f"{'holds' if th1['eq25_ok'] else 'does not hold (the guarantee does not apply; the law may still work)'}")
    loop = a.get("loop")
    if loop:
        g = loop["gains"]
        modes = ", ".join(f"{re:.3g}{im:+.3g}j" for re, im in loop["slowest_modes"])
        lines.append(f"  eq. 21 closed loop, gains a = {g['a']:.4g}, b = {g['b']:.4g}, k = {g['k']:.4g}"
                     f"{' (auto)' if loop['auto'] else ''}: "
                     + (f"stable, slowest distinct modes {modes} (of {loop['modes']}), errors fall 100x in {loop['settle_s']:.0f} s, "
                        f"damping {loop['damping']:.2f}" if loop["stable"] else
                        f"UNSTABLE, modes {modes}: a symmetric fault-free run can hide it, any loss shows it "
                        "(on a complete graph the follower modes need a > k)"))
        lines.append(f"    pace lag {loop['pace_lag_s']:.2f} s per unit pace step (the leaders' authority; "
                     f"<= {PACE_LAG_SHOWN_MAX_S:g} s keeps it)")
        p = loop.get("proposed")
        if p and "error" in p:
            lines.append(f"    gains: auto cannot tune this graph: {p['error']}")
        elif p:
            pg = p["gains"]
            lines.append(f"    proposed (gains: auto): a = {pg['a']:.4g}, b = {pg['b']:.4g}, k = {pg['k']:.4g}: errors fall "
                         f"100x in {p['settle_s']:.0f} s, pace lag {p['pace_lag_s']:.2f} s"
                         + ("" if p["pace_lag_ok"] else " (NO gains keep the leaders' authority on this graph: add leaders or links)"))
    for vid, c in a["conflicts"].items():
        lines.append(f"  conflict {vid}: gamma_* = {c['gamma_star_s']:.2f} s, t_* = {c['t_star_s']:.2f} s, "
                     f"closest {c['min_distance_m']:.3f} m, case {c['case']}, gamma_safe = {c['gamma_safe_s']:+.2f} s, "
                     f"nominal gamma_delta = {c['nominal_gamma_delta_s']:+.2f} s")
        t2 = a["theorem2"].get(vid)
        if t2:
            dev = ("" if t2.get("deviation_ok", True) else
                   f" (the mission declares {t2['pace_o_dev_declared']:.3f}: BEYOND it, the guarantee does not apply)")
            lines.append(f"    Theorem 2 (case {t2['case']}): obstacle pace deviation allowed <= {t2['pace_o_max_allowed']:.3f}{dev}; "
                         f"epsilon <= |gamma_safe| gamma_dot_max {'holds' if t2['epsilon_ok'] else 'FAILS'}; "
                         f"eq. 27 {'holds' if t2['eq27_ok'] else 'FAILS'} (eta_bar = {t2['eta_bar']:.3f})")
    f = a.get("feasibility")
    if f:
        lo, hi = f["lead_interval_s"]
        lines.append(f"  feasibility: the guarded conflicts need the fleet's lead on the obstacle in "
                     f"[{'-inf' if lo is None else f'{lo:+.2f}'}, {'+inf' if hi is None else f'{hi:+.2f}'}] s"
                     + (" -> feasible" if f["feasible"] else " -> INFEASIBLE"))
        for problem in f["problems"]:
            lines.append(f"    {problem}")
    if not a["conflicts"]:
        lines.append("  no conflict with the obstacle's nominal path" if a.get("feasibility") is not None
                     or a.get("obstacle") else "")
    return "\n".join(line for line in lines if line)


def findings(a: dict) -> tuple[list[str], list[str]]:
    """``(errors, warnings)`` of ``analyse``'s report, in plain words. An error is a mission that
    cannot fly as planned: vehicles that collide by plan (eq. 1), overlapping starts, a graph
    that cannot coordinate, a loop that diverges, conflicts the avoidance cannot all keep. A
    warning is a guarantee of the paper that does not apply: the law may still work, and the
    simulator (``pacekeeper sim``) shows whether it does."""
    errors, warnings = [], []
    d = a["deconfliction"]
    for i, j, dist in d.get("overlapping_starts", []):
        errors.append(f"{i} and {j} start {dist:.3f} m apart, inside d_safe {d['d_safe_m']:g} m")
    if not d["eq1_holds"] and not (d["at_gamma_s"] == 0.0 and d.get("overlapping_starts")):
        i, j = d["pair"]
        errors.append(f"{i} and {j} collide by plan: {d['min_planned_separation_m']:.3f} m apart at gamma "
                      f"{d['at_gamma_s']:.2f} s, inside d_safe {d['d_safe_m']:g} m (eq. 1): separate their paths "
                      "or their start times")
    if not a["graph"]["connected"]:
        errors.append("the communication graph is not connected: some vehicles never hear the others and "
                      "cannot coordinate (network.edges or network.topology)")
    loop = a.get("loop")
    if loop and not loop["stable"]:
        g = loop["gains"]
        errors.append(f"the coordination loop is unstable with a = {g['a']:g}, b = {g['b']:g}, k = {g['k']:g}: "
                      "the virtual times diverge under any loss (try gains: auto)")
    f = a.get("feasibility")
    if f and not f["feasible"]:
        errors.append("the avoidance cannot keep every conflict: " + "; ".join(f["problems"]))
    th1 = a.get("theorem1")
    if th1 and not th1["pace_bound_ok"]:
        warnings.append("Theorem 1's convergence guarantee does not apply: eq. 24 asks pace_dot_max below "
                        "gamma_dot_max (bounds); the fleet may still converge, the simulator shows it")
    if th1 and not th1["eq25_ok"]:
        warnings.append(f"Theorem 1 does not cover this start (eq. 25, initial error {th1['x_tc0_norm']:.3g} with "
                        f"its constants): no guaranteed rate; the fleet may still converge")
    if loop and loop["stable"] and loop["pace_lag_s"] > PACE_LAG_SHOWN_MAX_S:
        warnings.append(f"the leaders need {loop['pace_lag_s']:.1f} s of virtual time to move the fleet to a new pace "
                        f"(more than {PACE_LAG_SHOWN_MAX_S:g} s): the avoidance may come late (try gains: auto)")
    for vid, t2 in a.get("theorem2", {}).items():
        if not t2.get("deviation_ok", True):
            warnings.append(f"{vid}: the obstacle may stray {t2['pace_o_dev_declared']:.3f} from its nominal pace; "
                            f"Theorem 2 keeps d_safe only up to {t2['pace_o_max_allowed']:.3f}: beyond it the "
                            "avoidance is not guaranteed (the safe state still watches)")
        if not (t2["epsilon_ok"] and t2["eq27_ok"]):
            warnings.append(f"{vid}: Theorem 2's conditions on epsilon and eta (eq. 27) do not hold: its avoidance "
                            "is not guaranteed")
    return errors, warnings


def verdict_line(name: str, errors: list, warnings: list) -> str:
    """``check``'s last line: ``OK``, ``OK with N warnings`` or ``N errors``."""
    if errors:
        return f"{name}: {len(errors)} error{'s' if len(errors) != 1 else ''}" + (
            f" and {len(warnings)} warning{'s' if len(warnings) != 1 else ''}" if warnings else "")
    if warnings:
        return f"{name}: OK with {len(warnings)} warning{'s' if len(warnings) != 1 else ''}"
    return f"{name}: OK"



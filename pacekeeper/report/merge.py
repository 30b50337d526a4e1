"""Merge the per-process records of a networked run into the common run layout.

Every process ticks on the same mission-time grid ``t = k dt``, so records line up by ``k``.
The summary is computed from every tick (not only the recorded ones) with the simulator's
definitions; ``messages.json`` gathers the per-link counters of every receiver.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
import warnings
from pathlib import Path

import numpy as np

from coordination.mission import Mission
from coordination.obstacle import Conflict

from records.run_dir import Parts, agent_incarnations, station_records

from .output import start_event, write_summary, write_timeseries

log = logging.getLogger("pacekeeper.merge")


def _read_csv(path: Path) -> list[dict]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _f(x: str) -> float:
    return float(x) if x not in ("", None) else math.nan


# Between two of a vehicle's truth samples its position is interpolated, and it can be off the
# interpolation by at most its top speed times the time to the nearer sample: distances are
# judged on that lower bound, so a stalled vehicle process (a few hundred ms on a loaded
# machine, 0.6 s seen while docker killed a container) makes a verdict more cautious, never
# less. Beyond this many mission seconds between samples, the ticks between count as missing.
TRUTH_MAX_GAP_S = 5.0
DEFAULT_MAX_SPEED_MPS = 2.0  # for a vehicle model without a speed limit (the MAVLink vehicle's default)


def read_epoch_note(parts: Path) -> dict | None:
    try:
        return json.loads((Path(parts) / "epoch.json").read_text())
    except (OSError, ValueError):
        return None


def truth_file(parts: Path, vid: str) -> tuple[Path, str] | None:
    """Where a vehicle's truth is and whose it is: the simulated vehicle's own record
    (``vehicle``), else an external autopilot's telemetry as the ground station heard it on its
    own link (``autopilot``); None: only the agent's copy."""
    for name, source in ((f"vehicle-{vid}.csv", "vehicle"), (f"autopilot-{vid}.csv", "autopilot")):
        path = Parts(Path(parts)).find(name)
        if path is not None:
            return path, source
    return None


def read_truth(parts: Path, vid: str, epoch: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """A vehicle's truth record (``truth_file``, monotonic stamps) as ``(t, pos)`` in mission
    time, sorted; None if nobody kept one (a run without MAVLink vehicles: the agent's model is
    the vehicle)."""
    found = truth_file(parts, vid)
    path = found[0] if found else Path(parts) / f"vehicle-{vid}.csv"
    if not path.exists():
        return None
    rows = _read_csv(path)
    t = (np.array([float(r["mono_s"]) for r in rows]) - epoch["epoch_monotonic_s"]) * epoch["speedup"]
    xyz = np.array([[_f(r["x_m"]), _f(r["y_m"]), _f(r["z_m"])] for r in rows]).reshape(-1, 3)
    order = np.argsort(t, kind="stable")
    return t[order], xyz[order]


def truth_on_grid(truth: tuple[np.ndarray, np.ndarray], t_grid_s: np.ndarray,
                  max_speed_mps: float = DEFAULT_MAX_SPEED_MPS) -> tuple[np.ndarray, np.ndarray]:
    """A truth record (``read_truth``) on the mission's tick grid: ``(pos, uncertainty_m)``,
    linearly interpolated, with how far the vehicle can be from the interpolation (its top speed
    times the time to the nearer sample); NaN rows where it does not cover a tick (before its
    first sample, after its last, or inside a gap longer than ``TRUTH_MAX_GAP_S``)."""
    t, xyz = truth
    out = np.full((t_grid_s.size, 3), np.nan)
    unc = np.full(t_grid_s.size, np.nan)
    if t.size < 2:
        return out, unc
    lo = np.clip(np.searchsorted(t, t_grid_s, side="right") - 1, 0, t.size - 2)
    hi = lo + 1
    gap = t[hi] - t[lo]
    ok = (t_grid_s >= t[0]) & (t_grid_s <= t[-1]) & (gap <= TRUTH_MAX_GAP_S)
    w = np.clip((t_grid_s - t[lo]) / np.where(gap > 0, gap, 1.0), 0.0, 1.0)
    interp = xyz[lo] + w[:, None] * (xyz[hi] - xyz[lo])
    out[ok] = interp[ok]
    unc[ok] = (max_speed_mps * np.minimum(t_grid_s - t[lo], t[hi] - t_grid_s).clip(min=0.0))[ok]
    return out, unc


def agent_truth_on_grid(t_grid_s: np.ndarray, rows_enu_m: np.ndarray,
                        max_speed_mps: float = DEFAULT_MAX_SPEED_MPS) -> tuple[np.ndarray, np.ndarray]:
    """The agents' copy of a vehicle's position (a row a tick, NaN where the autopilot's position
    was stale) judged as a vehicle's own record is: ``truth_on_grid`` of the rows it has, so a
    host starved for a few seconds is an uncertainty and only a silence longer than
    ``TRUTH_MAX_GAP_S`` (a dead autopilot) a hole."""
    have = np.all(np.isfinite(rows_enu_m), axis=1)
    return truth_on_grid((t_grid_s[have], rows_enu_m[have]), t_grid_s, max_speed_mps)


def worst_truth_gap_s(t: np.ndarray, end_s: float) -> float:
    """The longest stretch of mission time [0, end] between two of a vehicle's (sorted) truth samples."""
    inside = t[(t >= 0.0) & (t <= end_s)]
    if inside.size == 0:
        return end_s
    edges = np.concatenate([[max(0.0, t[t < 0.0].max()) if np.any(t < 0.0) else 0.0], inside,
                            [t[t > end_s].min() if np.any(t > end_s) else end_s]])
    return float(np.diff(edges).max())


def merge_run(run_dir: str | Path, mission: Mission, *, runner: str = "network", plots: bool = True,
              extra: dict | None = None, baseline=None, until_s: float | None = None) -> dict:
    """``baseline``: a simulator result of the same mission without avoidance, for the paper's
    light-blue line (the networked fleet itself is only flown once). ``until_s``: an
    interrupted run's mission time reached: the record, the summary and the figures stop there."""
    from sim.simulator import Record, SimResult

    out = Path(run_dir)
    parts = out / "parts"
    ids = mission.ids
    index = {v: i for i, v in enumerate(ids)}
    n = len(ids)
    dt = mission.dt_s
    end_s = mission.duration_s if until_s is None else min(mission.duration_s, until_s)  # what was flown
    K = int(round(end_s / dt)) + 1
    shape = (K, n)
    gamma, gdot, gddot, chi = (np.full(shape, np.nan) for _ in range(4))
    pos, target = np.full((K, n, 3), np.nan), np.full((K, n, 3), np.nan)
    agent_pace = np.full(shape, np.nan)
    safe = np.zeros(shape, dtype=bool)  # ticks in the safe state or its ramp: outside eq. 5-6 by design
    ticks_by_vehicle = {v: 0 for v in ids}
    refused: dict[str, int] = {}  # record -> rows for a vehicle its writer does not host
    for path in Parts(parts).glob("agent-*.csv"):
        # a record is read only as what its writer may write: the vehicle its name says
        # (agent-<id>-<incarnation>.csv, the folder it is in already its writer's), and no other
        own, _, inc = path.stem[len("agent-"):].rpartition("-")
        for row in _read_csv(path):
            k, vid = int(row["k"]), row["vehicle"]
            if vid != own or not inc.isdigit():
                name = str(path.relative_to(parts))
                if name not in refused:
                    log.warning("%s: a row for %r in %s's record: refused", name, vid, own)
                refused[name] = refused.get(name, 0) + 1
                continue
            if not 0 <= k < K or vid not in index:
                continue
            i = index[vid]
            ticks_by_vehicle[vid] += 1
            gamma[k, i], gdot[k, i], gddot[k, i] = _f(row["gamma"]), _f(row["gamma_dot"]), _f(row["gamma_ddot"])
            chi[k, i], agent_pace[k, i] = _f(row["chi_i"]), _f(row["pace"])
            safe[k, i] = row.get("safe_state") not in (None, "", "0")
            pos[k, i] = (_f(row["x_m"]), _f(row["y_m"]), _f(row["z_m"]))
            target[k, i] = (_f(row["target_x_m"]), _f(row["target_y_m"]), _f(row["target_z_m"]))

    pace = np.full(K, np.nan)
    pace_o = np.full(K, np.nan)
    active = np.zeros(K, dtype=bool)
    gamma_delta = np.full(shape, np.nan)
    gs_counters = station_counters(parts)
    conflicts = {v: Conflict(**c) for v, c in (gs_counters.get("conflicts") or {}).items()}
    for gs_csv in station_records(parts):  # each incarnation's ticks (a restart's come after its gap)
        for row in _read_csv(gs_csv):
            k = int(row["k"])
            if not 0 <= k < K:
                continue
            pace[k], pace_o[k] = _f(row["pace"]), _f(row["pace_o"])
            active[k] = row["avoidance_active"] == "1"
            for col, value in row.items():
                if col.startswith("gamma_delta_") and col[len("gamma_delta_"):] in index:
                    gamma_delta[k, index[col[len("gamma_delta_"):]]] = _f(value)
    ob_pos = np.full((K, 3), np.nan)
    ob_csv = Parts(parts).find("obstacle.csv")
    if ob_csv is not None:
        for row in _read_csv(ob_csv):
            k = int(row["k"])
            if 0 <= k < K:
                ob_pos[k] = (_f(row["x_m"]), _f(row["y_m"]), _f(row["z_m"]))

    virtual = np.array([v.virtual for v in mission.vehicles])
    real = np.flatnonzero(~virtual)
    t_grid = np.arange(K) * dt
    # The truth is the vehicles' real state, whatever their agents do or say: every vehicle that
    # kept its own record is judged on it; the agents' rows are only what they believed.
    truth_source, truth_gap = {}, {}
    uncertainty = np.zeros(shape)  # how far each vehicle can be from its recorded position [m]
    epoch = read_epoch_note(parts)
    for i in real:
        vid = ids[i]
        vmax = mission.vehicle(vid).model.max_speed_mps
        truth = read_truth(parts, vid, epoch) if epoch is not None else None
        if truth is not None:
            pos[:, i], uncertainty[:, i] = truth_on_grid(truth, t_grid,
                                                         vmax if math.isfinite(vmax) else DEFAULT_MAX_SPEED_MPS)
            truth_source[vid] = truth_file(parts, vid)[1]
        else:
            # the agent's copy, a row a tick, missing where the autopilot's position was stale:
            # judged by the same gap rule as a vehicle's own record (a host starved for a few
            # seconds is an uncertainty, a silent autopilot a hole), not by the agent's 1 s
            truth_source[vid] = "agent"
            truth = (t_grid[np.all(np.isfinite(pos[:, i]), axis=1)],)  # its samples' times, for the gap
            pos[:, i], uncertainty[:, i] = agent_truth_on_grid(t_grid, pos[:, i],
                                                               vmax if math.isfinite(vmax) else DEFAULT_MAX_SPEED_MPS)
        truth_gap[vid] = worst_truth_gap_s(truth[0], end_s)
    # A ground vehicle is judged in its plane: an autopilot's EKF height wanders (ArduRover SITL
    # reports itself 0.2 m below the ground), which would add to every distance it is judged by
    # (0.447 m for 0.4 m) and to its tracking error.
    for i in real:
        if mission.mavlink(ids[i]).get("model") == "ground":
            traj = mission.vehicle(ids[i]).trajectory
            pos[:, i, 2] = np.where(np.isfinite(pos[:, i, 2]),
                                    float(traj.position_enu_m(mission.vehicle(ids[i]).gamma0_s)[0][2]), np.nan)
    missing_ticks = {ids[i]: int(np.count_nonzero(~np.all(np.isfinite(pos[:, i]), axis=1))) for i in real}
    if mission.obstacle is not None:
        missing_ticks["obstacle"] = int(np.count_nonzero(~np.all(np.isfinite(ob_pos), axis=1)))
    missing_ticks = {who: c for who, c in missing_ticks.items() if c}
    # when a vehicle that had a truth went quiet for good (a dead autopilot): its last known tick
    silent_from = {}
    for i in real:
        have = np.all(np.isfinite(pos[:, i]), axis=1)
        if have.any() and not have[-1]:
            silent_from[ids[i]] = float(t_grid[np.flatnonzero(have)[-1]])
    tracking = _tracking_error(mission, gamma, pos, target, real)
    ob_dist = np.linalg.norm(pos - ob_pos[:, None, :], axis=2) - uncertainty  # the closest it can have been
    ob_dist[:, virtual] = np.nan
    t = np.arange(K) * dt
    b = mission.bounds
    tol = 1e-9
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        # ticks before a late process's first one are all-NaN rows: they simply carry no data
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanmax(gamma, axis=1) - np.nanmin(gamma, axis=1) if n > 1 else np.zeros(K)
        after1 = t >= 1.0 - tol
        last10 = t >= end_s - 10.0 - tol
        pace_err = np.abs(gdot - pace[:, None])[last10]
        outside = (np.abs(gdot - 1.0) > b.gamma_dot_max + tol) | (np.abs(gddot) > b.gamma_ddot_max + tol)
        violations = int(np.nansum(outside & ~safe))
    min_ob = {ids[i]: float(np.nanmin(ob_dist[:, i])) if np.any(np.isfinite(ob_dist[:, i])) else None for i in real} \
        if mission.obstacle is not None else {}
    min_sep, pair = math.inf, None
    for a in range(len(real)):
        for c in range(a + 1, len(real)):
            d = (np.linalg.norm(pos[:, real[a]] - pos[:, real[c]], axis=1)
                 - uncertainty[:, real[a]] - uncertainty[:, real[c]])
            if np.any(np.isfinite(d)) and np.nanmin(d) < min_sep:
                min_sep, pair = float(np.nanmin(d)), [ids[real[a]], ids[real[c]]]
    final_row = np.flatnonzero(np.isfinite(spread))
    conflicts_out = {vid: c.summary(c.worst(gamma_delta[active, index[vid]])) for vid, c in conflicts.items()}
    summary = {
        "mission": mission.name, "runner": runner, "seed": mission.seed,
        "avoidance": bool(mission.avoidance.enabled), "duration_s": mission.duration_s, "rate_hz": mission.rate_hz,
        "vehicles": n,
        "max_coordination_error_s": float(np.nanmax(spread[after1])) if np.any(np.isfinite(spread[after1])) else None,
        "final_coordination_error_s": float(spread[final_row[-1]]) if final_row.size else None,
        "pace_tracking_error": float(np.nanmax(pace_err)) if np.any(np.isfinite(pace_err)) else None,
        "final_pace": float(pace[np.flatnonzero(np.isfinite(pace))[-1]]) if np.any(np.isfinite(pace)) else None,
        "d_safe_m": mission.d_safe_m,
        "min_obstacle_distance_m": min_ob,
        "min_separation_m": min_sep if math.isfinite(min_sep) else None,
        "min_separation_pair": pair,
        "tracking_error_m": tracking,
        "record": {"complete": not missing_ticks, "truth": truth_source, "missing_ticks": missing_ticks,
                   "worst_truth_gap_s": truth_gap, "max_truth_gap_s": TRUTH_MAX_GAP_S, "silent_from_s": silent_from,
                   "refused_rows": refused},
        "bound_violations": violations,
        "conflicts": conflicts_out,
        "ticks_recorded": ticks_by_vehicle,
        # in the order of mission time; those of one instant (the fleet joining before the start,
        # whose real-time order means nothing) by what and who
        "fleet_events": sorted(gs_counters.get("events", []), key=lambda e: (
            -math.inf if e.get("t_s") is None else e["t_s"], e.get("event", ""), e.get("who", ""))),
        "safe_state": {**(gs_counters.get("safe_state") or {"policy": mission.safety.policy, "engagements": 0}),
                       "ticks_outside_law": {ids[i]: int(np.count_nonzero(safe[:, i])) for i in real}},
        "proxied_ticks": gs_counters.get("proxied_ticks") or {},
        "disputes": gs_counters.get("disputes") or {},
        "ground_station": {"incarnations": gs_counters.get("incarnations", [])},
    }
    ob_ok = all(d is None or d >= mission.d_safe_m for d in min_ob.values())
    # an incomplete record can never be collision-free: what was not seen was not safe
    summary["collision_free"] = bool(not missing_ticks and ob_ok
                                     and (summary["min_separation_m"] is None or min_sep >= mission.d_safe_m))
    summary.update(extra or {})
    if baseline is not None:
        summary["without_avoidance"] = {
            "source": "single-process simulator, same mission, avoidance off and the safe state off",
            # what reproduces it: pacekeeper sim MISSION --no-avoidance --set safety.policy=none
            "options": {"avoidance": False, "safe_state": False},
            "min_obstacle_distance_m": baseline.summary["min_obstacle_distance_m"],
            "collision_free": baseline.summary["collision_free"],
        }

    messages = _messages(parts, ids, ticks_by_vehicle)
    (out / "messages.json").write_text(json.dumps(messages, indent=2) + "\n")
    summary["messages"] = messages["totals"]
    summary["scheduling"] = {**scheduling(messages["processes"]), "gamma_dot_max": mission.bounds.gamma_dot_max}
    summary["clocks"] = clocks(messages["processes"])

    rec_every = max(1, int(round(mission.rate_hz / mission.record_hz)))
    sel = np.arange(0, K, rec_every)
    record = Record(
        t_s=t[sel], gamma=gamma[sel], gamma_dot=gdot[sel], gamma_ddot=gddot[sel], chi_i=chi[sel], pace=pace[sel],
        pos_enu_m=pos[sel], target_enu_m=target[sel], obstacle_distance_m=ob_dist[sel], gamma_delta_s=gamma_delta[sel],
        obstacle_enu_m=ob_pos[sel], pace_o=pace_o[sel],
    )
    roles = [v.role for v in mission.vehicles]
    write_timeseries(out / "timeseries.csv", ids, roles, record)
    write_summary(out / "summary.json", summary)
    from .foxglove_view import write_mcap

    write_mcap(out / "run.mcap", mission, ids, record, [start_event(mission), *summary.get("fleet_events", [])],
               start_unix_s=epoch.get("epoch_unix_s") if epoch else None)
    if plots:
        from .plots import plot_run

        plot_run(out, SimResult(mission, ids, roles, virtual, record, summary, conflicts, baseline))
    return summary


def _tracking_error(mission: Mission, gamma: np.ndarray, pos: np.ndarray, target: np.ndarray, real) -> dict:
    """Max and mean distance of each vehicle's true position from its planned ``p_i(gamma_i)``.
    While a vehicle's agent is down there is no ``gamma_i``: the plan is then where the fleet
    is, ``p_i`` at the median gamma of the others on that tick."""
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # ticks where nobody recorded a gamma
        for i in real:
            vid = mission.ids[i]
            plan = target[:, i].copy()
            no_plan = ~np.all(np.isfinite(plan), axis=1)
            if np.any(no_plan):
                others = np.delete(gamma, i, axis=1)[no_plan]
                g_fleet = np.nanmedian(others, axis=1) if others.shape[1] else np.full(others.shape[0], np.nan)
                fill = np.full((g_fleet.size, 3), np.nan)
                ok = np.isfinite(g_fleet)
                if np.any(ok):
                    fill[ok] = mission.vehicle(vid).trajectory.position_enu_m(g_fleet[ok])
                plan[no_plan] = fill
            err = np.linalg.norm(pos[:, i] - plan, axis=1)
            err = err[np.isfinite(err)]
            out[vid] = {"max": float(err.max()), "mean": float(err.mean())} if err.size else None
    return out


def station_counters(parts: Path) -> dict:
    """The ground station's counters over its incarnations (a restart's in
    ``counters-ground_station-<n>.json``; a killed one's as it last wrote them): events one after
    the other, counts summed, and what each incarnation did."""
    found = []
    for path in Parts(parts).glob("counters-ground_station*.json"):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if data.get("process") == "ground_station":
            found.append(data)
    found.sort(key=lambda d: d.get("incarnation") or 0)
    if not found:
        return {}
    out = dict(found[0])
    out["events"] = [e for d in found for e in d.get("events") or []]
    safe = dict(found[0].get("safe_state") or {})
    for key in ("engagements", "pace_limited_by_vehicles_ticks"):
        if key in safe:
            safe[key] = sum(int((d.get("safe_state") or {}).get(key) or 0) for d in found)
    held: dict = {}
    proxied: dict = {}
    for d in found:
        for vid, n in ((d.get("safe_state") or {}).get("held_ticks") or {}).items():
            held[vid] = held.get(vid, 0) + int(n)
        for vid, n in (d.get("proxied_ticks") or {}).items():
            proxied[vid] = proxied.get(vid, 0) + int(n)
    if "held_ticks" in safe:
        safe["held_ticks"] = held
    out["safe_state"], out["proxied_ticks"] = safe, proxied
    disputes: dict = {}
    for d in found:
        for vid, spans in (d.get("disputes") or {}).items():
            disputes.setdefault(vid, []).extend(spans)
    out["disputes"] = disputes
    out["incarnations"] = [{"incarnation": d.get("incarnation") or 0, "ticks": (d.get("ticks") or {}).get("ticks"),
                            "first_tick": d.get("first_tick"), "last_tick": d.get("last_tick"),
                            "engagements": (d.get("safe_state") or {}).get("engagements")} for d in found]
    return out


def _messages(parts: Path, ids: list[str], ticks: dict) -> dict:
    links: dict[str, dict] = {}
    processes = []
    for path in Parts(parts).glob("counters-*.json"):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:  # a process killed mid-write leaves no counters, not a crash
            log.warning("%s: unreadable counters (%s): left out of messages.json", path.name, exc)
            continue
        processes.append({k: data.get(k) for k in ("process", "ids", "incarnation", "ticks", "rejoined_at_s", "clock")})
        for name, c in (data.get("links") or {}).items():
            acc = links.setdefault(name, {"sent": 0, "received": 0, "delivered": 0, "dropped": 0, "rejected": 0,
                                          "rejected_by_reason": {}, "stale": 0})
            acc["received"] += c["received"]
            acc["delivered"] += c["delivered"]
            acc["dropped"] += c["dropped"]
            acc["rejected"] += c["rejected_total"]
            acc["stale"] += c["stale"]
            for reason, count in c["rejected"].items():
                acc["rejected_by_reason"][reason] = acc["rejected_by_reason"].get(reason, 0) + count
    for name, acc in links.items():
        src = name.split("->")[0]
        acc["sent"] = ticks.get(src, 0) if src in ticks else acc["received"]
    totals = {key: sum(acc[key] for acc in links.values()) for key in ("sent", "received", "delivered", "dropped",
                                                                        "rejected", "stale")}
    return {"links": links, "totals": totals, "processes": processes}


def _process_label(p: dict) -> str:
    inc = p.get("incarnation") or 0
    if p.get("process") == "agent":
        return "agent " + ",".join(p.get("ids") or []) + (f" (incarnation {inc})" if inc else "")
    return str(p.get("process")) + (f" (incarnation {inc})" if inc else "")


def scheduling(processes: list[dict]) -> dict:
    """How well the OS kept each process on time: its latest tick start (real seconds) and the
    freezes it could not make up. A real-time run's coordination error after a freeze is the
    scheduler's doing; the record says so instead of leaving it to be blamed on the law."""
    worst, freezes, lag, lagging, skipped, behind = {}, [], {}, [], {}, {}
    for p in processes:
        ticks = p.get("ticks") or {}
        label = _process_label(p)
        if ticks.get("skipped_ticks"):
            skipped[label] = int(ticks["skipped_ticks"])
        if ticks.get("behind_ticks"):
            behind[label] = int(ticks["behind_ticks"])
        if ticks.get("worst_late_s") is not None:
            worst[label] = round(float(ticks["worst_late_s"]), 4)
        if ticks.get("worst_lag_s") is not None:
            lag[label] = round(float(ticks["worst_lag_s"]), 4)
        freezes += [{"who": label, **f} for f in ticks.get("freezes") or []]
        lagging += [{"who": label, **e} for e in ticks.get("lag_events") or []]
    return {"worst_late_s": worst, "freezes": sorted(freezes, key=lambda f: f["t_s"]),
            # mission seconds behind the mission clock, and each episode beyond safety.max_lag_s
            "worst_lag_s": lag, "lag_events": sorted(lagging, key=lambda e: e["t_s"]),
            # ticks a process jumped over to keep up (a starved ground station decides less often)
            "skipped_ticks": skipped,
            # ticks an agent ran more than 2 ticks behind its schedule, falling further behind
            "behind_ticks": behind}


def clocks(processes: list[dict]) -> dict:
    """Each agent process's offset to the ground station's clock as it estimated it at the end,
    its uncertainty (and the worst over the mission), the ticks it held for an uncertain clock
    and, where a clock fault was injected, the offset that fault really made (fleetlink/clock.py)."""
    out = {}
    for p in processes:
        c = p.get("clock")
        if p.get("process") != "agent" or not c:
            continue
        keep = ("offset_s", "uncertainty_s", "worst_uncertainty_s", "drift_ppm", "samples", "stale_ticks", "fault",
                "injected_offset_s")
        out[_process_label(p)] = {k: c[k] for k in keep if k in c}
    return out


def records_complete(parts: Path, mission: Mission) -> list[str]:
    """What a merge would still miss: agents whose newest incarnation has not written its
    counters (it writes them as it exits), and an obstacle record that has not reached the end."""
    newest = {vid: max(incs) for vid, incs in agent_incarnations(parts).items()}
    finished = set()
    for path in Parts(parts).glob("counters-agent-*.json"):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # being written
        finished.update((vid, data.get("incarnation")) for vid in data.get("ids") or [])
    missing = [f"agent {vid}" for vid in mission.ids if not mission.vehicle(vid).virtual
               and vid in newest and (vid, newest[vid]) not in finished]
    missing += [f"agent {vid} (no record at all)" for vid in mission.ids
                if not mission.vehicle(vid).virtual and vid not in newest]
    if mission.obstacle is not None:
        k_end = int(round(mission.duration_s / mission.dt_s))
        ob = Parts(parts).find("obstacle.csv")
        rows = _read_csv(ob) if ob is not None else []
        if not rows or int(rows[-1]["k"]) < k_end:
            missing.append("obstacle")
    return missing


def wants_baseline(mission: Mission, avoidance: bool | None) -> bool:
    """Whether a run has the comparison without avoidance: when the run itself avoids."""
    return mission.obstacle is not None and mission.avoidance.enabled and avoidance is not False


def baseline_for(mission: Mission, avoidance: bool | None):
    """The same mission in the simulator without avoidance (the paper's comparison line), when
    the run itself avoids; else None. Nobody holds in it either: it shows the conflict the
    avoidance law resolves, as the simulator's own comparison run does."""
    if not wants_baseline(mission, avoidance):
        return None
    from sim.simulator import Options, simulate

    return simulate(mission, Options(avoidance=False, baseline=False, safe_state=False))


def finish_run(run_dir: Path, mission: Mission, *, avoidance: bool | None, wait_s: float = 20.0,
               extra: dict | None = None) -> dict:
    """Wait (at most ``wait_s`` real seconds) for every agent's and the obstacle's records to be
    complete, then merge them into the run layout; what never came is named in the summary."""
    parts = Path(run_dir) / "parts"
    deadline = time.monotonic() + wait_s
    missing = records_complete(parts, mission)
    while missing and time.monotonic() < deadline:
        time.sleep(0.2)
        missing = records_complete(parts, mission)
    if missing:
        log.warning("merging without complete records from: %s", ", ".join(missing))
    clock = {}
    if mission.clock.lockstep:  # the clock's own record (the router's), as the launcher gives it
        try:
            note = json.loads((Parts(parts).find("lockstep.json") or parts / "lockstep.json").read_text())
            clock = {"lockstep": {k: note.get(k) for k in ("done", "ticks", "misses", "wall_s")}}
        except (OSError, ValueError):
            clock = {"lockstep": {"done": False}}
    return merge_run(run_dir, mission, runner="network", baseline=baseline_for(mission, avoidance),
                     extra={"avoidance": mission.avoidance.enabled if avoidance is None else bool(avoidance),
                            **clock, **(extra or {}), "incomplete_records": missing})

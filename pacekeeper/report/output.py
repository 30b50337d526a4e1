"""The run directory every runner writes: mission.yaml, timeseries.csv, summary.json, plots."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from coordination.mission import Mission
from records.run_dir import clear_run_dir

from pacekeeper.missionfile import dump_mission
from pacekeeper.report.verify import disputed_reasons

TIMESERIES_COLUMNS = (
    "t_s", "vehicle", "role", "gamma", "gamma_dot", "gamma_ddot", "chi_i", "pace",
    "x_m", "y_m", "z_m", "target_x_m", "target_y_m", "target_z_m", "obstacle_distance_m", "gamma_delta_s",
)


def _fmt(x: float) -> str:
    return "" if not math.isfinite(x) else f"{x:.9g}"


def write_timeseries(path: Path, ids, roles, record) -> None:
    """Long format: one row per vehicle per recorded step (frame ENU, metres)."""
    steps, n = record.gamma.shape
    with path.open("w", encoding="utf-8", newline="\n") as fh:
        fh.write(",".join(TIMESERIES_COLUMNS) + "\n")
        for r in range(steps):
            t = _fmt(record.t_s[r])
            pace = _fmt(record.pace[r])
            for i in range(n):
                p, q = record.pos_enu_m[r, i], record.target_enu_m[r, i]
                fh.write(",".join((
                    t, ids[i], roles[i], _fmt(record.gamma[r, i]), _fmt(record.gamma_dot[r, i]),
                    _fmt(record.gamma_ddot[r, i]), _fmt(record.chi_i[r, i]), pace,
                    _fmt(p[0]), _fmt(p[1]), _fmt(p[2]), _fmt(q[0]), _fmt(q[1]), _fmt(q[2]),
                    _fmt(record.obstacle_distance_m[r, i]), _fmt(record.gamma_delta_s[r, i]),
                )) + "\n")


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_summary(path: Path, summary: dict) -> None:
    path.write_text(json.dumps(_jsonable(summary), indent=2, sort_keys=False) + "\n", encoding="utf-8")


def start_event(mission: Mission) -> dict:
    """Every run's first event: the mission starts (so a run's event log is never empty)."""
    return {"t_s": 0.0, "event": "start", "who": mission.name}


def write_run(out_dir: str | Path, mission: Mission, result, *, plots: bool = True) -> Path:
    """Write a simulator result in the common run layout; returns the directory."""
    out = Path(out_dir)
    clear_run_dir(out, dump_mission(mission))  # an earlier run's files go: never a mix of two runs
    if result.record is not None:
        write_timeseries(out / "timeseries.csv", result.ids, result.roles, result.record)
    write_summary(out / "summary.json", result.summary)
    if result.record is not None:
        from .foxglove_view import write_mcap

        write_mcap(out / "run.mcap", mission, result.ids, result.record, [start_event(mission)])
    if plots and result.record is not None:
        from .plots import plot_run

        plot_run(out, result)
    return out


def _num(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def format_summary(summary: dict) -> str:
    """A few lines a person reads after a run."""
    if summary.get("max_coordination_error_s") is None or summary.get("final_pace") is None:
        failed = ", ".join(summary.get("failed_processes") or []) or "none"
        return (f"mission {summary['mission']} ({summary['runner']}): no usable record "
                f"(failed processes: {failed}; see logs/)")
    real = len(summary.get("tracking_error_m") or {}) or summary["vehicles"]
    virtual = summary["vehicles"] - real  # the virtual leaders: the ground station's, not vehicles
    fleet = f"{real} vehicle{'s' * (real != 1)}" + (
        "" if virtual <= 0 else f" and {'a virtual leader' if virtual == 1 else f'{virtual} virtual leaders'}")
    lines = [
        f"mission {summary['mission']} ({summary['runner']}, {fleet}, "
        f"{summary['duration_s']:g} s, avoidance {'on' if summary['avoidance'] else 'off'})",
        *(["  INSECURE (--insecure): no TLS, no access control, unsigned MAVLink: any process on the network "
           "could have spoken for any other"] if summary.get("insecure") else []),
        *([f"  INTERRUPTED at t = {summary.get('t_reached_s', 0.0):.1f} s: what follows is for what was flown"]
          if summary.get("interrupted") else []),
        f"  coordination error: max {summary['max_coordination_error_s']:.4f} s after 1 s, "
        f"final {summary['final_coordination_error_s']:.2e} s",
        f"  pace tracking error (last 10 s): {_num(summary['pace_tracking_error'], '.2e')}; "
        f"final pace {summary['final_pace']:.3f}",
    ]
    ob = summary.get("min_obstacle_distance_m") or {}
    if ob:
        worst = min(ob, key=ob.get)
        lines.append(f"  closest to the obstacle: {worst} at {ob[worst]:.3f} m (d_safe {summary['d_safe_m']:g} m)")
    wo = summary.get("without_avoidance")
    if wo:
        wo_min = min(wo["min_obstacle_distance_m"].values())
        lines.append(f"  without avoidance (nor the safe state) it would have been {wo_min:.3f} m")
    if summary.get("min_separation_m") is not None:
        lines.append(f"  min separation between vehicles: {summary['min_separation_m']:.3f} m")
    te = {v: x for v, x in (summary.get("tracking_error_m") or {}).items() if x is not None}
    if te:
        worst = max(te, key=lambda v: te[v]["max"])
        lines.append(f"  tracking error (true position vs plan): worst {worst}, max {te[worst]['max']:.3f} m, "
                     f"mean {te[worst]['mean']:.3f} m")
    record = summary.get("record") or {}
    if record:
        missing = record.get("missing_ticks") or {}
        lines.append("  record: complete (every vehicle's true state, every tick)" if record.get("complete") else
                     "  record: INCOMPLETE, missing " + ", ".join(f"{n} ticks of {w}" for w, n in missing.items()))
    ss = summary.get("safe_state") or {}
    if ss.get("engagements"):
        held = {v: n for v, n in (ss.get("held_ticks") or {}).items() if n}
        lines.append(f"  safe state: engaged {ss['engagements']} times (held ticks: "
                     + ", ".join(f"{v} {n}" for v, n in held.items()) + ")")
    disputed = disputed_reasons(summary)
    if disputed:
        lines.append("  DISPUTED (its word not where its vehicle was; the fleet flew on the measured gamma): "
                     + "; ".join(disputed))
    runs = (summary.get("ground_station") or {}).get("incarnations") or []
    if len(runs) > 1:  # a ground station killed and restarted: when it was down
        gaps = [f"its record stops at tick {a['last_tick']} and resumes at {b['first_tick']}" for a, b in zip(runs, runs[1:])
                if a.get("last_tick") is not None and b.get("first_tick") is not None]
        lines.append(f"  ground station: {len(runs)} incarnations" + (f" ({'; '.join(gaps)})" if gaps else ""))
    sched = summary.get("scheduling") or {}
    ls = summary.get("lockstep")
    if summary.get("clock") == "lockstep" and ls:
        misses = ls.get("misses") or {}
        wall = f" in {ls['wall_s']:.1f} s of wall time" if ls.get("wall_s") else ""
        lines.append(f"  clock: lockstep, {ls.get('ticks') or 0:,} ticks{wall}, "
                     + ("no tick missed" if not misses else "MISSED: " + ", ".join(f"{w} {n}" for w, n in misses.items()))
                     + ("" if ls.get("done") else "; the clock did not finish"))
    elif sched.get("worst_late_s"):
        who = max(sched["worst_late_s"], key=sched["worst_late_s"].get)
        line = f"  scheduling: latest tick {1e3 * sched['worst_late_s'][who]:.0f} ms late ({who})"
        freezes = sched.get("freezes") or []
        if freezes:
            line += "; FROZEN: " + ", ".join(f"{f['who']} lost {f['behind_s']:.1f} s at {f['t_s']:.1f} s"
                                             for f in freezes[:3]) + (" ..." if len(freezes) > 3 else "")
        skipped = sched.get("skipped_ticks") or {}
        if skipped:  # a process short of CPU kept up by deciding less often
            line += "; skipped ticks to keep up: " + ", ".join(f"{w} {n}" for w, n in skipped.items())
        behind = {w: n for w, n in (sched.get("behind_ticks") or {}).items() if n}
        if behind:  # an agent too slow for its ticks
            line += "; BEHIND its schedule: " + ", ".join(f"{w} {n} ticks" for w, n in behind.items())
        lagging = sched.get("lag_events") or []
        if lagging:
            line += f"; LAGGING {len(lagging)} times: " + ", ".join(
                f"{e['who']} {e['lag_s']:.1f} s behind at {e['t_s']:.1f} s" for e in lagging[:3]) + (
                " ..." if len(lagging) > 3 else "")
        lines.append(line)
    clock_lines = []
    for who, c in (summary.get("clocks") or {}).items():
        if c.get("offset_s") is None:
            continue
        text = f"{who} {c['offset_s']:+.4f} s (+-{1e3 * c['uncertainty_s']:.1f} ms)"
        if "injected_offset_s" in c:
            text += f", injected {c['fault']}: error {1e3 * (c['offset_s'] - c['injected_offset_s']):+.1f} ms"
        if c.get("stale_ticks"):
            text += f", STALE {c['stale_ticks']} ticks"
        clock_lines.append(text)
    if clock_lines:
        lines.append("  clock offsets to the ground station: " + "; ".join(clock_lines[:4])
                     + (" ..." if len(clock_lines) > 4 else ""))
    lines.append(f"  bound violations: {summary['bound_violations']}; "
                 f"collision free{' up to then' if summary.get('interrupted') else ''}: "
                 f"{'yes' if summary['collision_free'] else 'NO'}")
    return "\n".join(lines)

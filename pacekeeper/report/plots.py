"""Figures of a run in the manner of the paper's figures 2-4 and 6-9 (PNG, Agg backend), and one
page that puts them beside the summary (``report.html``).

``figures(result)`` builds them (tests read what they contain: limits, labels, series);
``plot_run`` writes them. Lines that lie on top of each other (followers that keep together)
differ in style as well as colour; an agent's outage is a shaded span, not a gap."""

from __future__ import annotations

import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

MAX_LINES = 12  # beyond this many vehicles, plot a sample and the envelope
# the paper's Figure 6: the leader cyan, the robots blue, green and yellow, the obstacle red
FIG6 = ["#00bcd4", "#1f4fd8", "#2ca02c", "#e6b800", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f",
        "#17becf", "#bcbd22", "#d62728"]
DASHES = ["-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (3, 1, 1, 1, 1, 1))]
MARKERS = ["o", "s", "^", "v", "D", "x", "+", "*"]
OBSTACLE = "#d62728"
ZOOM_D_SAFE = 5.0  # the obstacle-distance figure spans 0 to this many d_safe (or twice the closest approach)

CAPTIONS = {
    "obstacle_distance.png": "Distance of each vehicle to the obstacle (true states), zoomed to where d_safe matters, "
                             "with the same mission flown without avoidance (paper Fig. 7, left).",
    "snapshots.png": "The mission at three instants: flown paths, true positions, nominal positions (lighter), the "
                     "obstacle and its d_safe disc (paper Fig. 6).",
    "separation.png": "Distances between the vehicles, against d_safe (paper Fig. 7, right).",
    "gamma_delta.png": "gamma_delta against each conflict's gamma_safe (paper Fig. 8).",
    "pace.png": "Mission pace and each vehicle's virtual-time rate (paper Figs. 2 and 9).",
    "virtual_times.png": "Virtual times (paper Figs. 3 and 9).",
    "coordination_error.png": "Coordination errors against the leader, and the fleet's spread (paper Figs. 2 and 3).",
    "paths.png": "Planned and flown paths (paper Figs. 4 and 6).",
}


def _sample(n: int) -> list[int]:
    return list(range(n)) if n <= MAX_LINES else list(np.linspace(0, n - 1, MAX_LINES).astype(int))


def style(i: int) -> dict:
    """Vehicle i's line: Figure 6's colour, and a dash pattern and marker of its own, so that lines
    lying on top of each other stay distinguishable."""
    return {"color": FIG6[i % len(FIG6)], "ls": DASHES[i % len(DASHES)], "marker": MARKERS[i % len(MARKERS)]}


def _line(ax, t, y, i, label, lw=1.2):
    st = style(i)
    return ax.plot(t, y, color=st["color"], ls=st["ls"], marker=st["marker"], markevery=max(1, len(t) // 12),
                   markersize=4, lw=lw, label=label)[0]


def outages(t: np.ndarray, gamma: np.ndarray) -> list[tuple[float, float]]:
    """Spans of the run in which a vehicle has no gamma (its agent down, frozen or not yet back)."""
    missing = ~np.isfinite(gamma)
    spans, start = [], None
    for k, gone in enumerate(missing):
        if gone and start is None:
            start = k
        elif not gone and start is not None:
            spans.append((float(t[start]), float(t[k])))
            start = None
    if start is not None:
        spans.append((float(t[start]), float(t[-1])))
    return spans


def _shade_outages(ax, t, rec, ids, real) -> None:
    for i in real:
        for a, (t0, t1) in enumerate(outages(t, rec.gamma[:, i])):
            ax.axvspan(t0, t1, color=style(i)["color"], alpha=0.15, lw=0, label=f"{ids[i]}: agent down" if a == 0 else None)


def _say_empty(ax, why: str) -> None:
    """A figure with nothing to draw says why on itself (gid ``empty``, for the tests)."""
    ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center", fontsize=9, color="dimgray",
            wrap=True, gid="empty")


def _frame(ax, pts: np.ndarray, pad: float) -> None:
    """Axes limits around ``pts`` (n, 2), equal scale: what lies outside (a long obstacle path) is clipped."""
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.size == 0:
        return
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")


def _finish(ax, title, xlabel="t [s]", ylabel="[s]"):
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, loc="best", ncol=2 if len(ax.get_legend_handles_labels()[0]) > 7 else 1)


def snapshot_times(result) -> list[float]:
    """Three instants worth a look: ten seconds before the closest approach to the obstacle, the
    approach itself, and the end (thirds of the mission without an obstacle)."""
    rec, t = result.record, result.record.t_s
    d = rec.obstacle_distance_m
    if np.any(np.isfinite(d)):
        k = int(np.nanargmin(np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1)))
        t_close = float(t[k])
        return [max(float(t[0]), t_close - 10.0), t_close, float(t[-1])]
    return [float(t[len(t) // 3]), float(t[2 * len(t) // 3]), float(t[-1])]


def figures(result) -> dict:
    """Every figure of the run, by file name."""
    rec, ids, roles = result.record, result.ids, result.roles
    mission = result.mission
    t = rec.t_s
    n = len(ids)
    real = [i for i in range(n) if not result.virtual[i]]
    out = {}

    # Figures 2 / 9 (top): mission pace and each vehicle's rate.
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    for i in _sample(n):
        _line(ax, t, rec.gamma_dot[:, i], i, f"gamma_dot {ids[i]} ({roles[i]})")
    ax.plot(t, rec.pace, "k--", lw=1.5, label="mission pace gamma_dot_d")
    if np.any(np.isfinite(rec.pace_o)):
        ax.plot(t, rec.pace_o, color=OBSTACLE, lw=1, alpha=0.6, label="obstacle pace (estimated)")
    _shade_outages(ax, t, rec, ids, real)
    _finish(ax, "Mission pace and virtual-time rates", ylabel="pace [s/s]")
    out["pace.png"] = fig

    # Figures 3 / 9 (bottom): virtual times.
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    for i in _sample(n):
        _line(ax, t, rec.gamma[:, i], i, ids[i])
    ax.plot(t, t, color="gray", lw=0.8, ls=":", label="clock time")
    _shade_outages(ax, t, rec, ids, real)
    _finish(ax, "Virtual times", ylabel="gamma [s]")
    out["virtual_times.png"] = fig

    # Figures 2 / 3 (right): coordination errors against the first leader; the spread over the
    # vehicles that have a gamma on each tick, so an outage is a shaded span, not a gap.
    lead = roles.index("leader")
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    # the leader's gamma across the gaps of its record (a sparse leader record left no curve)
    g_lead = rec.gamma[:, lead]
    known = np.isfinite(g_lead)
    if 2 <= known.sum() < known.size:
        g_lead = np.where(known, g_lead, np.interp(t, t[known], g_lead[known], left=np.nan, right=np.nan))
    drawn = 0
    for i in _sample(n):
        if i != lead:
            diff = rec.gamma[:, i] - g_lead
            _line(ax, t, diff, i, f"gamma_{ids[i]} - gamma_{ids[lead]}", lw=1)
            drawn += int(np.any(np.isfinite(diff)))
    if not drawn and n > 1:
        _say_empty(ax, f"no follower's error against {ids[lead]}: the leader's gamma was never recorded beside another")
    have = np.isfinite(rec.gamma)
    with np.errstate(invalid="ignore"):
        spread = np.where(have.sum(axis=1) >= 2, np.nanmax(np.where(have, rec.gamma, -np.inf), axis=1)
                          - np.nanmin(np.where(have, rec.gamma, np.inf), axis=1), np.nan)
    ax.plot(t, spread, "k", lw=1.2, label="max_ij |gamma_i - gamma_j| (vehicles with a gamma)")
    _shade_outages(ax, t, rec, ids, real)
    _finish(ax, "Coordination errors")
    out["coordination_error.png"] = fig

    # Figure 7 (left): distance to the obstacle, zoomed to where d_safe matters.
    if np.any(np.isfinite(rec.obstacle_distance_m)):
        out["obstacle_distance.png"] = _obstacle_distance(result, real)

    # Figure 7 (right): inter-vehicle distances.
    if 1 < len(real) <= MAX_LINES:
        fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
        pair = 0
        for a in range(len(real)):
            for b in range(a + 1, len(real)):
                i, j = real[a], real[b]
                _line(ax, t, np.linalg.norm(rec.pos_enu_m[:, i] - rec.pos_enu_m[:, j], axis=1), pair, f"{ids[i]}-{ids[j]}")
                pair += 1
        ax.axhline(mission.d_safe_m, color="red", ls="--", lw=1.2, label="d_safe")
        ax.set_ylim(bottom=0)
        _finish(ax, "Inter-vehicle distances", ylabel="distance [m]")
        out["separation.png"] = fig

    # Figure 8: gamma_delta against gamma_safe.
    if result.conflicts:
        fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
        missing = []
        for vid, c in result.conflicts.items():
            i = ids.index(vid)
            if not np.any(np.isfinite(rec.gamma_delta_s[:, i])):
                missing.append(vid)  # no curve, and no legend entry for one
                continue
            line = _line(ax, t, rec.gamma_delta_s[:, i], i, f"gamma_delta ({vid}, case {c.case})")
            ax.axhline(c.gamma_safe_s, color=line.get_color(), ls="--", lw=1,
                       label=f"gamma_safe ({vid}) {c.gamma_safe_s:+.2f} s")
        if len(missing) == len(result.conflicts):
            _say_empty(ax, "no gamma_delta recorded: the obstacle was never estimated"
                       + (" (avoidance off)" if not (getattr(result, "summary", None) or {}).get("avoidance", True) else ""))
        elif missing:
            ax.text(0.01, 0.02, "not recorded: " + ", ".join(missing), transform=ax.transAxes, fontsize=7)
        if mission.avoidance.switch_off_s is not None:
            ax.axvline(mission.avoidance.switch_off_s, color="gray", ls=":", lw=1, label="avoidance off")
        _finish(ax, "gamma_delta = gamma_leader - gamma_o")
        out["gamma_delta.png"] = fig

    out["snapshots.png"] = _snapshots(result, real)

    # Figures 4 / 6: the paths, planned and flown, and the obstacle, labelled where they start and end.
    fig, ax = plt.subplots(figsize=(6, 6), layout="constrained")
    g = np.linspace(0.0, float(t[-1]), 400)
    for i in real[:MAX_LINES]:
        st = style(i)
        ax.plot(*mission.vehicles[i].trajectory.position_enu_m(g)[:, :2].T, color=st["color"], lw=3, alpha=0.25)
        ax.plot(rec.pos_enu_m[:, i, 0], rec.pos_enu_m[:, i, 1], color=st["color"], ls=st["ls"], lw=1.2,
                label=f"{ids[i]} (flown; planned lighter)")
        ok = np.flatnonzero(np.all(np.isfinite(rec.pos_enu_m[:, i]), axis=1))
        if ok.size:
            for k, mark in ((ok[0], "s"), (ok[-1], "o")):
                ax.plot(*rec.pos_enu_m[k, i, :2], mark, color=st["color"])
            ax.annotate(ids[i], rec.pos_enu_m[ok[-1], i, :2], textcoords="offset points", xytext=(4, 4), fontsize=7,
                        color=st["color"])
    if np.any(np.isfinite(rec.obstacle_enu_m)):
        ax.plot(rec.obstacle_enu_m[:, 0], rec.obstacle_enu_m[:, 1], color=OBSTACLE, lw=1.2,
                label="obstacle (clipped to the fleet)")
    # framed on the vehicles: 7.2's obstacle line is 34 m, its robots' circle 3 m across
    fleet = [rec.pos_enu_m[:, i, :2] for i in real[:MAX_LINES]]
    fleet += [mission.vehicles[i].trajectory.position_enu_m(g)[:, :2] for i in real[:MAX_LINES]]
    if fleet:
        _frame(ax, np.concatenate(fleet), max(0.5, 2.0 * mission.d_safe_m))
    else:
        ax.set_aspect("equal", adjustable="datalim")
    _finish(ax, "Paths (ENU; square: start, dot: end)", xlabel="x east [m]", ylabel="y north [m]")
    out["paths.png"] = fig
    return out


def _obstacle_distance(result, real):
    """Each vehicle's closest approach is a point on its curve, and its number, in the legend (so
    labels never overlap), is the summary's: the truth record at the physics rate, of which the
    curve is the per-tick sample."""
    rec, ids, mission = result.record, result.ids, result.mission
    t, d_safe = rec.t_s, mission.d_safe_m
    said = (getattr(result, "summary", None) or {}).get("min_obstacle_distance_m") or {}
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    ax.axhspan(0.0, d_safe, color="red", alpha=0.08, lw=0, label="inside d_safe")
    closest = []
    for i in real[:MAX_LINES]:
        d = rec.obstacle_distance_m[:, i]
        if not np.any(np.isfinite(d)):
            _line(ax, t, d, i, f"{ids[i]} (no distance recorded)")
            continue
        k = int(np.nanargmin(d))
        value = float(said.get(ids[i], d[k]))
        closest.append(value)
        _line(ax, t, d, i, f"{ids[i]}: closest {value:.3f} m at {t[k]:.1f} s")
        ax.plot([t[k]], [d[k]], "o", color=style(i)["color"], ms=5, gid=f"closest:{ids[i]}")
    base = result.baseline
    if base is not None and base.record is not None:
        # The paper shows the threatened vehicle only: those that break d_safe without the law.
        base_min = base.summary["min_obstacle_distance_m"]
        shown = [v for v in result.conflicts if base_min.get(v, np.inf) < d_safe]
        for vid in shown or list(result.conflicts)[:1]:
            i = ids.index(vid)
            bd = base.record.obstacle_distance_m[:, i]
            if np.any(np.isfinite(bd)):
                k = int(np.nanargmin(bd))
                value = float(base_min.get(vid, bd[k]))
                ax.plot(base.record.t_s, bd, color="lightskyblue", lw=2,
                        label=f"{vid} without avoidance: closest {value:.3f} m")
                ax.plot([base.record.t_s[k]], [bd[k]], "o", color="steelblue", ms=5, gid=f"closest:{vid}:without")
    ax.axhline(d_safe, color="red", ls="--", lw=1.2, label=f"d_safe = {d_safe:g} m")
    top = max(ZOOM_D_SAFE * d_safe, 2.0 * min(closest, default=0.0))  # the closest vehicle decides
    ax.set_ylim(0.0, top)
    if not closest:
        _say_empty(ax, "no vehicle's distance to the obstacle was recorded")
    _finish(ax, f"Distance to the obstacle (0 to {top:.2g} m; dots: closest approaches)", ylabel="distance [m]")
    return fig


def _snapshots(result, real):
    rec, ids, mission = result.record, result.ids, result.mission
    t = rec.t_s
    times = snapshot_times(result)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), layout="constrained")
    has_ob = np.any(np.isfinite(rec.obstacle_enu_m))
    # zoomed on the fleet (the obstacle's path may span far more), with room for the d_safe disc
    allp = np.concatenate([rec.pos_enu_m[:, i, :2] for i in real])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    pad = max(0.5, 3.0 * mission.d_safe_m)
    lo, hi = allp.min(axis=0) - pad, allp.max(axis=0) + pad
    for ax, ts in zip(axes, times):
        k = int(np.argmin(abs(t - ts)))
        for i in real[:MAX_LINES]:
            st = style(i)
            traj = mission.vehicles[i].trajectory
            ax.plot(rec.pos_enu_m[: k + 1, i, 0], rec.pos_enu_m[: k + 1, i, 1], color=st["color"], lw=1.2)
            nominal = traj.position_enu_m(float(t[k]))[0]
            ax.plot(nominal[0], nominal[1], "o", color=st["color"], alpha=0.35, ms=9)
            p = rec.pos_enu_m[k, i]
            if np.all(np.isfinite(p)):
                ax.plot(p[0], p[1], "o", color=st["color"], ms=6, label=ids[i])
                ax.annotate(ids[i], p[:2], textcoords="offset points", xytext=(5, 5), fontsize=7, color=st["color"])
        lead = [i for i in range(len(ids)) if result.virtual[i]]
        for i in lead[:1]:  # the virtual leader's path, as the paper draws it
            g = rec.gamma[: k + 1, i]
            g = g[np.isfinite(g)]
            if g.size:
                path = mission.vehicles[i].trajectory.position_enu_m(g)
                ax.plot(path[:, 0], path[:, 1], color=FIG6[0], lw=1, ls=":", label=f"{ids[i]} (virtual)")
        if has_ob:
            ob = rec.obstacle_enu_m
            ax.plot(ob[: k + 1, 0], ob[: k + 1, 1], color=OBSTACLE, lw=1.2)
            if np.all(np.isfinite(ob[k])):
                ax.plot(ob[k, 0], ob[k, 1], "o", color=OBSTACLE, ms=6, label="obstacle")
                ax.add_patch(Circle((ob[k, 0], ob[k, 1]), mission.d_safe_m, color=OBSTACLE, alpha=0.25,
                                    label=f"d_safe = {mission.d_safe_m:g} m"))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set(title=f"t = {t[k]:.1f} s", xlabel="x east [m]", ylabel="y north [m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=6, loc="best")
    fig.suptitle("The mission at three instants (dots: true positions; lighter: nominal positions)", fontsize=9)
    return fig


def plot_run(out_dir: Path, result, summary_text: str | None = None) -> list[Path]:
    """Write every figure as PNG and ``report.html``, one page with the summary and the figures."""
    written = []
    for name, fig in figures(result).items():
        path = Path(out_dir) / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    written.append(write_report(out_dir, result, [p.name for p in written], summary_text))
    return written


def write_report(out_dir: Path, result, images: list[str], summary_text: str | None) -> Path:
    if summary_text is None:
        from .output import format_summary

        summary_text = format_summary(result.summary)
    order = [n for n in CAPTIONS if n in images] + [n for n in images if n not in CAPTIONS]
    body = "\n".join(f'<figure><img src="{html.escape(n)}" alt="{html.escape(n)}"><figcaption>'
                     f"{html.escape(CAPTIONS.get(n, n))}</figcaption></figure>" for n in order)
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(result.mission.name)}: pacekeeper run</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}pre{{background:#f4f4f4;padding:1em}}
figure{{margin:1.5em 0}}img{{max-width:100%}}figcaption{{color:#444;font-size:0.9em}}</style></head>
<body><h1>{html.escape(result.mission.name)}</h1>
<pre>{html.escape(summary_text)}</pre>
<p>Files beside this page: summary.json, timeseries.csv, messages.json (networked runs), run.mcap (open it in
Foxglove), mission.yaml.</p>
{body}
</body></html>
"""
    path = Path(out_dir) / "report.html"
    path.write_text(page, encoding="utf-8")
    return path

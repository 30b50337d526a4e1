"""Plots of a run in the manner of the paper's figures 2-4 and 6-9 (PNG, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

MAX_LINES = 12  # beyond this many vehicles, plot a sample and the envelope


def _sample(n: int) -> list[int]:
    return list(range(n)) if n <= MAX_LINES else list(np.linspace(0, n - 1, MAX_LINES).astype(int))


def plot_run(out_dir: Path, result) -> list[Path]:
    rec, ids, roles = result.record, result.ids, result.roles
    mission = result.mission
    t = rec.t_s
    n = len(ids)
    real = [i for i in range(n) if not result.virtual[i]]
    written = []

    def save(fig, name):
        path = Path(out_dir) / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    # Figures 2 / 9 (top): mission pace and each vehicle's rate.
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    for i in _sample(n):
        ax.plot(t, rec.gamma_dot[:, i], lw=1, label=f"gamma_dot {ids[i]} ({roles[i]})")
    ax.plot(t, rec.pace, "k--", lw=1.5, label="mission pace gamma_dot_d")
    if np.any(np.isfinite(rec.pace_o)):
        ax.plot(t, rec.pace_o, color="red", lw=1, alpha=0.6, label="obstacle pace (estimated)")
    ax.set(xlabel="t [s]", ylabel="pace [s/s]", title="Mission pace and virtual-time rates")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, loc="best", ncol=2 if len(ax.get_lines()) > 7 else 1)
    save(fig, "pace.png")

    # Figures 3 / 9 (bottom): virtual times.
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    for i in _sample(n):
        ax.plot(t, rec.gamma[:, i], lw=1, label=ids[i])
    ax.plot(t, t, color="gray", lw=0.8, ls=":", label="clock time")
    ax.set(xlabel="t [s]", ylabel="gamma [s]", title="Virtual times")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, ncol=2 if len(ax.get_lines()) > 7 else 1)
    save(fig, "virtual_times.png")

    # Figures 2 / 3 (right): coordination errors against the first leader.
    lead = roles.index("leader")
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    for i in _sample(n):
        if i != lead:
            ax.plot(t, rec.gamma[:, i] - rec.gamma[:, lead], lw=1, label=f"gamma_{ids[i]} - gamma_{ids[lead]}")
    ax.plot(t, rec.gamma.max(axis=1) - rec.gamma.min(axis=1), "k", lw=1.2, label="max_ij |gamma_i - gamma_j|")
    ax.set(xlabel="t [s]", ylabel="[s]", title="Coordination errors")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, ncol=2 if len(ax.get_lines()) > 7 else 1)
    save(fig, "coordination_error.png")

    # Figure 7 (left): distance to the obstacle, with d_safe and the run without avoidance.
    if np.any(np.isfinite(rec.obstacle_distance_m)):
        fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
        for i in real[:MAX_LINES]:
            ax.plot(t, rec.obstacle_distance_m[:, i], lw=1.2, label=ids[i])
        base = result.baseline
        if base is not None and base.record is not None:
            # The paper shows the threatened vehicle only: those that break d_safe without the law.
            base_min = base.summary["min_obstacle_distance_m"]
            shown = [v for v in result.conflicts if base_min.get(v, np.inf) < mission.d_safe_m]
            for vid in shown or list(result.conflicts)[:1]:
                i = ids.index(vid)
                ax.plot(base.record.t_s, base.record.obstacle_distance_m[:, i], color="lightskyblue", lw=1.5,
                        label=f"{vid} without avoidance")
        ax.axhline(mission.d_safe_m, color="red", ls="--", lw=1.2, label="d_safe")
        ax.set(xlabel="t [s]", ylabel="distance [m]", title="Distance to the obstacle")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=2 if len(ax.get_lines()) > 7 else 1)
        save(fig, "obstacle_distance.png")

    # Figure 7 (right): inter-vehicle distances.
    if 1 < len(real) <= MAX_LINES:
        fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
        for a in range(len(real)):
            for b in range(a + 1, len(real)):
                i, j = real[a], real[b]
                ax.plot(t, np.linalg.norm(rec.pos_enu_m[:, i] - rec.pos_enu_m[:, j], axis=1), lw=1,
                        label=f"{ids[i]}-{ids[j]}")
        ax.axhline(mission.d_safe_m, color="red", ls="--", lw=1.2, label="d_safe")
        ax.set(xlabel="t [s]", ylabel="distance [m]", title="Inter-vehicle distances")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=2 if len(ax.get_lines()) > 7 else 1)
        save(fig, "separation.png")

    # Figure 8: gamma_delta against gamma_safe.
    if result.conflicts:
        fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
        for vid, c in result.conflicts.items():
            i = ids.index(vid)
            line, = ax.plot(t, rec.gamma_delta_s[:, i], lw=1.2, label=f"gamma_delta ({vid}, case {c.case})")
            ax.axhline(c.gamma_safe_s, color=line.get_color(), ls="--", lw=1, label=f"gamma_safe {c.gamma_safe_s:+.2f} s")
        if mission.avoidance.switch_off_s is not None:
            ax.axvline(mission.avoidance.switch_off_s, color="gray", ls=":", lw=1, label="avoidance off")
        ax.set(xlabel="t [s]", ylabel="[s]", title="gamma_delta = gamma_leader - gamma_o")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=2 if len(ax.get_lines()) > 7 else 1)
        save(fig, "gamma_delta.png")

    # Figures 4 / 6: the paths, nominal and flown, and the obstacle.
    fig, ax = plt.subplots(figsize=(6, 6), layout="constrained")
    for i in real[:MAX_LINES]:
        line, = ax.plot(rec.pos_enu_m[:, i, 0], rec.pos_enu_m[:, i, 1], lw=1.2, label=ids[i])
        ax.plot(rec.pos_enu_m[-1, i, 0], rec.pos_enu_m[-1, i, 1], "o", color=line.get_color())
    if np.any(np.isfinite(rec.obstacle_enu_m)):
        ax.plot(rec.obstacle_enu_m[:, 0], rec.obstacle_enu_m[:, 1], color="red", lw=1.2, label="obstacle")
    ax.set(xlabel="x east [m]", ylabel="y north [m]", title="Paths (ENU)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, ncol=2 if len(ax.get_lines()) > 7 else 1)
    save(fig, "paths.png")
    return written

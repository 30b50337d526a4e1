"""Obstacle virtual time and pace (eq. 13-14), and conflict detection (eq. 12).

The obstacle moves on a known nominal path ``p_hat_o(t)`` at an unknown pace. For a conflict
``(gamma_*, t_*)`` with vehicle i the obstacle's virtual time is
``gamma_o = s + gamma_* - t_*`` where ``s`` is the nominal time at which the nominal path is at
the obstacle's measured position, and its pace is ``|v_measured| / |d p_hat_o / d s|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .trajectories import Trajectory
from .vec import clip, finite, norm, row_norms


class ConflictError(ValueError):
    """The geometry does not allow a conflict to be characterised."""


@dataclass(frozen=True)
class Conflict:
    """Where vehicle i and the obstacle's nominal path come within ``d_safe`` (eq. 12)."""

    vehicle: str
    gamma_star_s: float  # vehicle virtual time at the closest point of the conflict region
    t_star_s: float  # obstacle nominal time at that point
    min_distance_m: float
    gap_min_s: float  # range of (gamma - t) over the conflict region
    gap_max_s: float
    case: int  # 1: stay ahead (gamma_delta >= gamma_safe > 0), 2: stay behind (<= gamma_safe < 0)
    gamma_safe_s: float  # derived boundary of the region, with the grid step as margin

    @property
    def gamma_o0_s(self) -> float:
        """``gamma_o(0) = gamma_* - t_*`` (eq. 14)."""
        return self.gamma_star_s - self.t_star_s

    def worst(self, gamma_deltas) -> float | None:
        """The value that matters of a gamma_delta series: its largest (case 2) or smallest (case 1)."""
        finite = [float(g) for g in gamma_deltas if g == g]
        if not finite:
            return None
        return max(finite) if self.case == 2 else min(finite)

    def summary(self, worst: float | None) -> dict:
        """The conflict as a run summary reports it, with the worst gamma_delta while the law acted."""
        kept = None if worst is None else bool(worst <= self.gamma_safe_s if self.case == 2 else worst >= self.gamma_safe_s)
        return {"gamma_star_s": self.gamma_star_s, "t_star_s": self.t_star_s, "case": self.case,
                "gamma_safe_s": self.gamma_safe_s, "min_distance_m": self.min_distance_m,
                "gamma_delta_worst_while_active_s": worst, "gamma_safe_kept": kept}

    @property
    def nominal_gamma_delta_s(self) -> float:
        """``gamma_delta`` if both move nominally: ``t - (t + gamma_* - t_*)``."""
        return self.t_star_s - self.gamma_star_s


def grid_distance_m(a_enu_m: np.ndarray, b_enu_m: np.ndarray) -> np.ndarray:
    """``||a[i] - b[j]||`` for every pair, bit for bit ``np.linalg.norm(a[:, None] - b[None], axis=2)``
    (the same sums in the same order) without its (n, m, 3) temporaries: 9x faster on the
    3-million-cell grids of the paper missions, which every process computes at its start."""
    d2 = np.zeros((a_enu_m.shape[0], b_enu_m.shape[0]))
    for axis in range(a_enu_m.shape[1]):
        diff = np.subtract.outer(a_enu_m[:, axis], b_enu_m[:, axis])
        np.multiply(diff, diff, out=diff)
        d2 += diff
    return np.sqrt(d2, out=d2)


def find_conflicts(
    vehicle: str,
    path: Trajectory,
    obstacle_path: Trajectory,
    d_safe_m: float,
    gamma_end_s: float,
    t_end_s: float,
    step_s: float = 0.05,
    max_cells: int = 6_000_000,
) -> list[Conflict]:
    """All connected regions of ``{(gamma, t): ||p_i(gamma) - p_hat_o(t)|| <= d_safe}`` on a grid.

    Each region is reduced to its closest point ``(gamma_*, t_*)`` and the span of the time gap
    ``gamma - t``. A region entirely above zero gap is reached only if the vehicle runs ahead of
    the obstacle's schedule (obstacle slows): case 2, keep ``gamma_delta <= gamma_safe < 0``.
    A region below zero is case 1. ``gamma_safe`` is the region's boundary in gamma_delta, pushed
    out by one grid step so the grid can only make it more conservative.
    """
    from scipy import ndimage  # here: a process that never builds the table starts without scipy

    n_g = int(np.ceil(gamma_end_s / step_s)) + 1
    n_t = int(np.ceil(t_end_s / step_s)) + 1
    while n_g * n_t > max_cells:
        step_s *= 1.5
        n_g = int(np.ceil(gamma_end_s / step_s)) + 1
        n_t = int(np.ceil(t_end_s / step_s)) + 1
    gammas = np.linspace(0.0, gamma_end_s, n_g)
    times = np.linspace(0.0, t_end_s, n_t)
    dist = grid_distance_m(path.position_enu_m(gammas), obstacle_path.position_enu_m(times))
    unsafe = dist <= d_safe_m
    labels, count = ndimage.label(unsafe)
    conflicts = []
    # each region within its bounding box only (the same cells in the same order as on the whole grid)
    for lab, (sg, st) in enumerate(ndimage.find_objects(labels), start=1):
        mask = labels[sg, st] == lab
        d_masked = np.where(mask, dist[sg, st], np.inf)
        jg, jt = np.unravel_index(np.argmin(d_masked), mask.shape)
        ig, it = sg.start + jg, st.start + jt
        g_star, t_star = float(gammas[ig]), float(times[it])
        gaps = (gammas[sg, None] - times[None, st])[mask]
        gmin, gmax = float(gaps.min()), float(gaps.max())
        centre = g_star - t_star
        if gmin > 0:
            case, gamma_safe = 2, (gmin - centre) - step_s
        elif gmax < 0:
            case, gamma_safe = 1, (gmax - centre) + step_s
        else:
            # The nominal schedules already collide here: say so, stay behind by default.
            case, gamma_safe = 2, (gmin - centre) - step_s
        conflicts.append(
            Conflict(vehicle, g_star, t_star, float(dist[ig, it]), gmin, gmax, case, gamma_safe)
        )
    return conflicts


def select_conflict(conflicts: list[Conflict]) -> Conflict | None:
    """The region nearest the nominal schedule (smallest |gap| to cross), the one that threatens first."""
    if not conflicts:
        return None

    def distance_to_nominal(c: Conflict) -> float:
        return 0.0 if c.gap_min_s <= 0 <= c.gap_max_s else min(abs(c.gap_min_s), abs(c.gap_max_s))

    return min(conflicts, key=lambda c: (distance_to_nominal(c), c.t_star_s))


def obstacle_pace(speed_mps: float, nominal_speed_mps: float) -> float:
    """Eq. 14: ratio of the measured to the nominal speed at the current nominal time."""
    if not nominal_speed_mps > 0:
        raise ConflictError("the obstacle's nominal path must have a non-zero speed (paper section 4)")
    return float(speed_mps / nominal_speed_mps)


COARSE_STEPS = 10  # grid steps between two samples of project_on_path's first, coarse look


def project_on_path(
    obstacle_path: Trajectory, pos_enu_m, s_guess_s: float, window_s: float = 5.0, step_s: float = 0.01
) -> float:
    """Nominal time ``s`` near ``s_guess`` at which ``p_hat_o(s)`` is closest to ``pos_enu_m``.

    A local search keeps the estimate on the right branch of a path that crosses itself. The
    nearest grid point is found exactly as a look at every point would find it, looking at
    about a fifth of them (``_grid_distances_m``).
    """
    pos = np.asarray(pos_enu_m, dtype=float)
    lo = max(0.0, s_guess_s - window_s)
    s = np.arange(lo, s_guess_s + window_s + step_s, step_s)
    near = _window_distances_m(obstacle_path, s, pos, step_s)
    first, d = near if near is not None else (0, _grid_distances_m(obstacle_path, s, pos, step_s))
    j = int(np.argmin(d))
    i = first + j
    # Refine between the grid neighbours with a parabola through three samples.
    if 0 < i < s.size - 1:
        d0, d1, d2 = d[j - 1], d[j], d[j + 1]
        denom = d0 - 2 * d1 + d2
        if denom > 0:
            return float(s[i] + 0.5 * step_s * (d0 - d2) / denom)
    return float(s[i])


def _grid_distances_m(path: Trajectory, s: np.ndarray, pos: np.ndarray, step_s: float) -> np.ndarray:
    """``|p(s) - pos|`` on the grid ``s``, inf where the nearest point cannot be.

    Every COARSE_STEPS-th point first (and the last): each grid point is within half that many
    steps of one of them, and the distance changes by at most the path's speed bound times the
    change in ``s``, so the nearest point lies near a coarse one within that much of the coarse
    minimum. Those neighbourhoods are then looked at point by point, with the same arithmetic, so
    the argmin and its two neighbours are the full grid's to the bit (tests/test_obstacle.py)."""
    n = s.size
    bound = path.speed_bound_mps()
    if bound is None or n <= 4 * COARSE_STEPS:
        return row_norms(path.position_enu_m(s) - pos)
    coarse = np.minimum(np.arange(0, n - 1 + COARSE_STEPS, COARSE_STEPS), n - 1)  # the last point too
    dc = row_norms(path.position_enu_m(s[coarse]) - pos)
    nearest_m = float(dc.min())
    if not math.isfinite(nearest_m):
        return row_norms(path.position_enu_m(s) - pos)
    # the slack covers the grid's own round-off in its spacing and in the distances
    reach_m = bound * 0.5 * COARSE_STEPS * step_s * (1 + 1e-6) + 1e-9
    near = coarse[dc <= nearest_m + reach_m]
    # each candidate's whole neighbourhood: the nearest point is within half a coarse step of
    # one, and its two neighbours (the parabola's) within a coarse step (overlaps are looked at
    # twice, with the same result)
    idx = clip(near[:, None] + np.arange(-COARSE_STEPS, COARSE_STEPS + 1), 0, n - 1).ravel()
    d = np.full(n, np.inf)
    d[idx] = row_norms(path.position_enu_m(s[idx]) - pos)
    return d


LINE_WINDOW = 3  # grid points each side of a line's nearest point that _window_distances_m looks at


def _window_distances_m(path: Trajectory, s: np.ndarray, pos: np.ndarray, step_s: float):
    """``_grid_distances_m`` on a path whose distance to ``pos`` falls and then rises along it (a
    line, stopping or not): ``(first, distances)`` of a few grid points around where it is least
    (``nearest_gamma_s``), or None where they cannot be shown to hold the full grid's answer.

    The proof: if both ends of the window exceed its least distance, no point beyond either end
    comes as close (a value beyond an end at most the least would put the end above both, which
    a function that falls and then rises cannot do). Every computed distance is within ``err``
    of the exact distance at its grid point, so the ends must exceed it by ``2 err``: then the
    argmin, its two neighbours and their bits are the full grid's (tests/test_obstacle.py)."""
    near_s = path.nearest_gamma_s(pos)
    if near_s is None or not math.isfinite(near_s):
        return None
    n = s.size
    i = min(max(int(round((near_s - float(s[0])) / step_s)), 0), n - 1)
    lo, hi = max(i - LINE_WINDOW, 0), min(i + LINE_WINDOW + 1, n)
    g = np.empty(hi - lo + 1)
    g[0], g[1:] = 0.0, s[lo:hi]  # the path's start too: its size bounds the round-off
    rows = path.position_enu_m(g)
    d = row_norms(rows[1:] - pos)
    least = float(d.min())
    # each distance: a product, two sums, three squares, their sum and a root, from numbers no
    # larger than the start, the points, the point measured and the distance (a line's product
    # is at most a point and its start): 64 units of round-off of their sum bound it with room
    size = float(np.add.reduce(np.abs(rows), axis=None) + np.add.reduce(np.abs(pos))) + least
    err = 64 * _EPS * size
    if not ((lo == 0 or d[0] > least + 2 * err) and (hi == n or d[-1] > least + 2 * err)):
        return None
    return lo, d


_EPS = float(np.finfo(float).eps)


@dataclass(frozen=True)
class ObstacleEstimate:
    s_s: float  # nominal time matched to the measured position
    pace_o: float  # eq. 14


def estimate_obstacle(
    obstacle_path: Trajectory, pos_enu_m, vel_enu_mps, prev: ObstacleEstimate
) -> ObstacleEstimate:
    """One estimator update from a measured position and velocity (eq. 13-14)."""
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_mps, dtype=float)
    if not (finite(pos) and finite(vel)):
        return prev  # a bad measurement changes nothing
    s = project_on_path(obstacle_path, pos, prev.s_s)
    nominal_speed = norm(obstacle_path.velocity_enu_mps(s)[0])
    if nominal_speed <= 0:
        return ObstacleEstimate(s, prev.pace_o)
    return ObstacleEstimate(s, obstacle_pace(norm(vel), nominal_speed))


def gamma_delta_s(gamma_s: float, s_obstacle_s: float, conflict: Conflict) -> float:
    """``gamma_delta = gamma - gamma_o`` with ``gamma_o = s + gamma_* - t_*`` (eq. 13)."""
    return gamma_deltas_s(gamma_s, s_obstacle_s, conflict.gamma_o0_s)


def gamma_deltas_s(gamma_s, s_obstacle_s, gamma_o0_s):
    """``gamma_delta_s`` on numbers: floats, or arrays of conflicts (``gamma_o0_s``: ``gamma_* - t_*``)."""
    return gamma_s - (s_obstacle_s + gamma_o0_s)

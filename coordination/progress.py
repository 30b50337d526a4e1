"""Where a vehicle really is along its path: the virtual time ``gamma_hat`` whose planned point
``p_i(gamma_hat)`` is nearest its measured position (the tracking error of eq. 4 made smallest).

Used where the truth must replace what an agent says about itself: a restarted agent takes its
gamma up from its own vehicle (not from a chord through the fleet), and the ground station
publishes a proxy state for a vehicle whose agent is down, from that vehicle's own telemetry.
"""

from __future__ import annotations

import numpy as np

from .trajectories import Trajectory
from .vec import clip, norm, row_norms


def gamma_from_position(trajectory: Trajectory, pos_enu_m, gamma_guess_s: float, *, window_s: float = 10.0,
                        ahead_s: float | None = None, step_s: float = 0.02, gamma_min_s: float = 0.0,
                        tie_m: float = 0.05) -> tuple[float, float]:
    """``(gamma_hat, distance_m)``: the gamma in ``[guess - window, guess + ahead]`` (``ahead``
    defaults to ``window``; never below ``gamma_min_s``) whose ``p_i(gamma)`` is nearest
    ``pos_enu_m``, on a grid of ``step_s`` refined by a parabola through the best three points.

    A path that comes back near itself (a circle) has a near point on every lap. Of the places
    within ``tie_m`` of the nearest (a vehicle off its path by a few cm is as near one lap as
    another), the one nearest the guess wins, and the answer is that lap's own local minimum.
    """
    pos = np.asarray(pos_enu_m, dtype=float)
    lo = max(gamma_min_s, gamma_guess_s - window_s)
    hi = max(lo, gamma_guess_s + (window_s if ahead_s is None else ahead_s))
    grid = np.arange(lo, hi + 0.5 * step_s, step_s)
    d = row_norms(trajectory.position_enu_m(grid) - pos[None, :])
    near = np.flatnonzero(d <= float(d.min()) + tie_m)
    j = int(near[np.argmin(np.abs(grid[near] - gamma_guess_s))])
    while j > 0 and d[j - 1] < d[j]:  # down to this lap's own minimum
        j -= 1
    while j < grid.size - 1 and d[j + 1] < d[j]:
        j += 1
    g, best = float(grid[j]), float(d[j])
    if 0 < j < grid.size - 1:  # refine: vertex of the parabola through the three squared distances
        y0, y1, y2 = d[j - 1] ** 2, d[j] ** 2, d[j + 1] ** 2
        den = y0 - 2 * y1 + y2
        if den > 0:
            g = float(clip(g + 0.5 * step_s * (y0 - y2) / den, grid[j - 1], grid[j + 1]))
    dist = norm(trajectory.position_enu_m(g)[0] - pos)
    if dist > best:  # the refinement never makes it worse
        g, dist = float(grid[j]), best
    return g, dist


def progress_rate(trajectory: Trajectory, gamma_s: float, vel_enu_mps, rate_max: float) -> float:
    """How fast a vehicle at ``p(gamma_s)`` moving at ``vel_enu_mps`` progresses along its path, in
    virtual seconds per second: its velocity on the path's tangent over the tangent's length,
    clipped to ``[0, rate_max]`` (a vehicle standing on a stationary stretch progresses at 0)."""
    tangent = trajectory.velocity_enu_mps(gamma_s)[0]
    speed2 = float(np.dot(tangent, tangent))
    rate = float(np.dot(np.asarray(vel_enu_mps, dtype=float), tangent) / speed2) if speed2 > 1e-9 else 0.0
    return float(clip(rate, 0.0, rate_max))

"""Obstacle virtual time and pace (eq. 13-14), conflict regions and gamma_safe from geometry (eq. 12)."""

from __future__ import annotations

import numpy as np
import pytest

from coordination import obstacle as ob
from coordination.trajectories import Bezier, Circle, Hover, Line, Polyline


def crossing(vr=0.3, vo=0.5, gamma_cross=10.0, t_cross=6.0):
    """Perpendicular straight crossing at the origin: vehicle along x, obstacle along y."""
    vehicle = Line([-vr * gamma_cross, 0, 0], [vr, 0, 0])
    obstacle = Line([0, -vo * t_cross, 0], [0, vo, 0])
    return vehicle, obstacle


def test_conflict_region_of_a_perpendicular_crossing_matches_the_ellipse():
    vr, vo, d, step = 0.3, 0.5, 0.4, 0.02
    vehicle, obstacle = crossing(vr, vo, 10.0, 6.0)
    found = ob.find_conflicts("v", vehicle, obstacle, d, gamma_end_s=20.0, t_end_s=20.0, step_s=step)
    assert len(found) == 1
    c = found[0]
    # The unsafe set is the ellipse vr^2 (g-10)^2 + vo^2 (s-6)^2 <= d^2: its gap range is
    # centre +- d sqrt(1/vr^2 + 1/vo^2).
    half = d * np.sqrt(1 / vr**2 + 1 / vo**2)
    assert c.gamma_star_s == pytest.approx(10.0, abs=step)
    assert c.t_star_s == pytest.approx(6.0, abs=step)
    assert c.gap_min_s == pytest.approx(4.0 - half, abs=2 * step)
    assert c.gap_max_s == pytest.approx(4.0 + half, abs=2 * step)
    assert c.case == 2  # the vehicle is nominally 4 s behind: keep it behind
    assert c.nominal_gamma_delta_s == pytest.approx(-4.0, abs=step)
    # gamma_safe is the region's edge, pushed outward by one grid step (never less safe)
    assert -half - 3 * step <= c.gamma_safe_s <= -half + step


def test_case_one_when_the_vehicle_is_nominally_ahead():
    vehicle, obstacle = crossing(0.3, 0.5, 6.0, 10.0)
    c = ob.select_conflict(ob.find_conflicts("v", vehicle, obstacle, 0.4, 20.0, 20.0, step_s=0.02))
    assert c.case == 1 and c.gamma_safe_s > 0
    assert c.nominal_gamma_delta_s == pytest.approx(4.0, abs=0.02)


def test_no_conflict_when_paths_stay_apart():
    v = Circle([0, 0, 0], 1.5, 0.15)
    o = Line([-10, 5, 0], [0.5, 0, 0])
    assert ob.find_conflicts("v", v, o, 0.4, 60.0, 60.0) == []
    assert ob.select_conflict([]) is None


@pytest.mark.parametrize("pace", [0.6, 1.0, 1.3])
def test_estimator_recovers_position_and_pace(pace):
    path = Line([0, 0, 0], [0.4, 0.3, 0])  # 0.5 m/s nominal
    est = ob.ObstacleEstimate(0.0, 1.0)
    s_true = 0.0
    for _ in range(200):
        s_true += pace * 0.05
        pos = path.position_enu_m(s_true)[0]
        vel = path.velocity_enu_mps(s_true)[0] * pace
        est = ob.estimate_obstacle(path, pos, vel, est)
    assert est.s_s == pytest.approx(s_true, abs=1e-3)
    assert est.pace_o == pytest.approx(pace, rel=1e-9)


def _projection_on_every_point(path, pos, s_guess_s, window_s=5.0, step_s=0.01):
    """project_on_path as it was written first: the distance at every point of the grid."""
    s = np.arange(max(0.0, s_guess_s - window_s), s_guess_s + window_s + step_s, step_s)
    d = np.linalg.norm(path.position_enu_m(s) - np.asarray(pos, dtype=float), axis=1)
    i = int(np.argmin(d))
    if 0 < i < s.size - 1 and (den := d[i - 1] - 2 * d[i] + d[i + 1]) > 0:
        return float(s[i] + 0.5 * step_s * (d[i - 1] - d[i + 1]) / den)
    return float(s[i])


PATHS = {
    "line that stops": Line.between([-3, 1, 0], [9, -4, 0], 0.5),
    "line": Line([0, 0, 1], [0.4, -0.3, 0]),
    # its windows span more than a lap: two branches near the point, as on a path that crosses itself
    "circle": Circle([1, 2, 0], 1.5, 0.9, 0.3),
    "polyline": Polyline([[0, 0], [4, 0], [4, 3], [0.5, 0.2]], 0.7),
    "hover": Hover([1, 1, 0]),
    "bezier": Bezier([[0, 0], [5, 4], [9, -2], [12, 1]], 30.0),  # no speed bound: every point
}


@pytest.mark.parametrize("kind", sorted(PATHS))
def test_the_projection_is_the_every_point_searchs_to_the_bit(kind):
    """The coarse first look must never change the answer: on the path, near it, far from it,
    with guesses near and far and windows of every size, it finds what a look at every point
    of the grid finds, to the bit."""
    path, rng = PATHS[kind], np.random.default_rng(7)
    for _ in range(300):
        s_true = rng.uniform(-2.0, 40.0)
        pos = path.position_enu_m(s_true)[0] + rng.normal(0.0, rng.choice([0.0, 0.05, 0.5, 3.0]), 3)
        guess, window = abs(s_true + rng.normal(0.0, 3.0)), rng.choice([0.3, 5.0, 12.0, 40.0])
        step = rng.choice([0.01, 0.013])
        assert ob.project_on_path(path, pos, guess, window, step) == _projection_on_every_point(path, pos, guess,
                                                                                                window, step)


@pytest.mark.parametrize("kind", ["line", "line that stops"])
def test_a_lines_projection_looks_at_a_few_points_where_it_can_prove_them_enough(kind):
    """On a line the distance falls and then rises: seven grid points around its nearest point,
    once their ends are shown to exceed their least (and the answer is then the every-point
    search's, above). Where that cannot be shown (the point measured so far that the
    distances are flat to round-off), the coarse look answers instead."""
    path, rng = PATHS[kind], np.random.default_rng(8)
    s = np.arange(0.0, 30.0, 0.01)
    used = 0
    for _ in range(200):
        pos = path.position_enu_m(rng.uniform(0.0, 25.0))[0] + rng.normal(0.0, rng.choice([0.0, 0.05, 3.0]), 3)
        near = ob._window_distances_m(path, s, pos, 0.01)
        if near is not None:
            used += 1
            first, d = near
            assert d.size <= 2 * ob.LINE_WINDOW + 1
            assert first + int(np.argmin(d)) == int(np.argmin(np.linalg.norm(path.position_enu_m(s) - pos, axis=1)))
    assert used >= 190
    far = path.position_enu_m(10.0)[0] + 1e13 * np.array([0.3, 0.4, 0.0]) / 0.5  # across the line, very far
    assert ob._window_distances_m(path, s, far, 0.01) is None


def test_estimator_ignores_nan_measurements():
    path = Line([0, 0, 0], [0.5, 0, 0])
    prev = ob.ObstacleEstimate(3.0, 0.8)
    assert ob.estimate_obstacle(path, [np.nan, 0, 0], [0.5, 0, 0], prev) == prev


def test_gamma_delta_is_zero_at_the_conflict_point():
    vehicle, obstacle = crossing()
    c = ob.select_conflict(ob.find_conflicts("v", vehicle, obstacle, 0.4, 20.0, 20.0, step_s=0.02))
    # vehicle at gamma_*, obstacle at nominal time t_*: both at the crossing
    assert ob.gamma_delta_s(c.gamma_star_s, c.t_star_s, c) == pytest.approx(0.0)
    assert ob.obstacle_pace(0.25, 0.5) == pytest.approx(0.5)
    with pytest.raises(ob.ConflictError):
        ob.obstacle_pace(0.25, 0.0)

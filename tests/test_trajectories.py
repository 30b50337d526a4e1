"""Paths: positions against closed forms, derivatives against finite differences, eq. 1 check."""

from __future__ import annotations

import numpy as np
import pytest

from coordination import trajectories as tr

PATHS = {
    "circle": tr.Circle([0, 0, 1], 1.5, 0.15, np.pi),
    "hover": tr.Hover([1, 2, 3]),
    "line": tr.Line([0, 0, 0], [0.3, -0.1, 0.0]),
    "line_between": tr.Line.between([0, 0, 0], [3, 4, 0], 0.5),
    "polyline": tr.Polyline([[0, 0], [2, 0], [2, 2], [0, 2]], 0.4),
    "bezier": tr.Bezier([[0, 0, 0], [1, 2, 0], [3, 2, 1], [4, 0, 1]], 20.0),
}


def test_circle_is_eq29():
    g = np.linspace(0, 60, 7)
    p = PATHS["circle"].position_enu_m(g)
    np.testing.assert_allclose(p[:, 0], 1.5 * np.cos(0.15 * g + np.pi), atol=1e-12)
    np.testing.assert_allclose(p[:, 1], 1.5 * np.sin(0.15 * g + np.pi), atol=1e-12)
    np.testing.assert_allclose(p[:, 2], 1.0)


@pytest.mark.parametrize("name", sorted(PATHS))
def test_velocity_is_the_derivative(name):
    path = PATHS[name]
    h = 1e-5
    end = path.nominal_end_s() or 30.0
    # sample away from polyline corners and path ends, where the derivative jumps
    g = np.linspace(0.37, end - 0.41, 23)
    fd = (path.position_enu_m(g + h) - path.position_enu_m(g - h)) / (2 * h)
    np.testing.assert_allclose(path.velocity_enu_mps(g), fd, atol=1e-6)


def test_paths_hold_at_their_end():
    line = PATHS["line_between"]
    np.testing.assert_allclose(line.position_enu_m(100.0)[0], [3, 4, 0])
    np.testing.assert_allclose(line.velocity_enu_mps(100.0)[0], 0.0)
    poly = PATHS["polyline"]
    assert poly.nominal_end_s() == pytest.approx(6.0 / 0.4)
    np.testing.assert_allclose(poly.position_enu_m(1e3)[0], [0, 2, 0])


def test_polyline_speed_is_constant():
    poly = PATHS["polyline"]
    g = np.linspace(0.1, 14.9, 50)
    np.testing.assert_allclose(np.linalg.norm(poly.velocity_enu_mps(g), axis=1), 0.4, atol=1e-12)


def test_bank_matches_individual_paths_to_the_bit():
    """The bank (the simulator's, the ground station's tracking lag) gives each path's own
    one-gamma evaluation (an agent's), to the bit, before, on and past each path's ends."""
    paths = list(PATHS.values()) * 3
    bank = tr.TrajectoryBank(paths)
    rng = np.random.default_rng(9)
    pos, vel = np.zeros((len(paths), 3)), np.zeros((len(paths), 3))
    for _ in range(200):
        gamma = rng.uniform(-2.0, 40.0, len(paths))
        bank.evaluate(gamma, pos, vel)
        for i, p in enumerate(paths):
            g = float(gamma[i])
            assert np.array_equal(pos[i], p.position_enu_m(g)[0]) and np.array_equal(vel[i], p.velocity_enu_mps(g)[0])


def test_eq1_min_pairwise_distance():
    a = tr.Circle([0, 0, 0], 1.5, 0.15, 0.0)
    b = tr.Circle([0, 0, 0], 1.5, 0.15, np.pi)
    d, pair, _ = tr.min_pairwise_distance_m([a, b], 60.0)
    assert d == pytest.approx(3.0)
    assert pair == (0, 1)
    c = tr.Line.between([-3, 0.2, 0], [3, 0.2, 0], 0.2)
    d2, _, _ = tr.min_pairwise_distance_m([tr.Hover([0, 0, 0]), c], 30.0)
    assert d2 == pytest.approx(0.2, abs=1e-9)


def test_bad_paths_raise():
    with pytest.raises(tr.TrajectoryError):
        tr.Circle([0, 0], -1.0, 0.1)
    with pytest.raises(tr.TrajectoryError):
        tr.Polyline([[0, 0]], 1.0)
    with pytest.raises(tr.TrajectoryError):
        tr.Line([0, 0, 0], [0, 0, 0])


@pytest.mark.parametrize("name", sorted(PATHS))
def test_one_gamma_is_the_array_path_to_the_bit(name):
    """A single gamma takes a short path (a tick's many single evaluations): the same numbers,
    signs of zero included, as the array path, before, along and after the path."""
    path = PATHS[name]
    end = path.nominal_end_s() or 30.0
    gammas = [-3.0, -0.0, 0.0, 1e-300, end, end + 2.5, *np.random.default_rng(7).uniform(-5.0, end + 5.0, 400)]
    for g in gammas:
        for f in (path.position_enu_m, path.velocity_enu_mps):
            one, arr = f(float(g)), f(np.array([g]))
            assert one.shape == (1, 3)
            np.testing.assert_array_equal(one, arr)
            assert (np.signbit(one) == np.signbit(arr)).all(), (name, f.__name__, g)
        assert path.position_enu_m(int(round(g))).tolist() == path.position_enu_m(np.array([round(g)], dtype=float)).tolist()


@pytest.mark.parametrize("path", [tr.Line([-14.982, -0.695, 0.0], [0.4499, 0.0076, 0.0]),  # paper 7.2's obstacle
                                  tr.Line.between([1.3, -2.7, 0.4], [-3.0, 4.0, 1.0], 0.5)])
@pytest.mark.parametrize("n", [63, 64, 65, 8040])
def test_a_long_array_of_gammas_is_each_gamma_alone_to_the_bit(path, n):
    """A line evaluates many gammas a column at a time (the uncertain-obstacle hold asks for
    8,040 a look), few by broadcasting: both give each gamma's own numbers, signs of zero too."""
    end = path.nominal_end_s() or 30.0
    g = np.random.default_rng(n).uniform(-5.0, end + 5.0, n)
    g[:3] = (-0.0, 0.0, end)
    arr = path.position_enu_m(g)
    one = np.vstack([path.position_enu_m(float(x)) for x in g])
    np.testing.assert_array_equal(arr, one)
    assert (np.signbit(arr) == np.signbit(one)).all()


def test_small_vector_helpers_are_numpys_to_the_bit():
    from coordination import vec

    rng = np.random.default_rng(11)
    rows = rng.normal(size=(4000, 3)) * 10.0 ** rng.uniform(-8, 8, size=(4000, 1))
    np.testing.assert_array_equal(vec.row_norms(rows), np.linalg.norm(rows, axis=1))
    assert all(vec.norm(r) == float(np.linalg.norm(r)) for r in rows)
    x = np.array([np.nan, -2.0, 0.5, 3.0, -np.inf])
    np.testing.assert_array_equal(vec.clip(x, -1.0, 1.0), np.clip(x, -1.0, 1.0))
    out = x.copy()
    vec.clip(out, -1.0, 1.0, out=out)
    np.testing.assert_array_equal(out, np.clip(x, -1.0, 1.0))
    assert vec.finite(rows) and not vec.finite(x)

"""Graph tools: Q of eq. 9, Laplacians, the PE-like condition eq. 10, Theorem 1's bound."""

from __future__ import annotations

import numpy as np
import pytest

from coordination import graph


@pytest.mark.parametrize("n", [2, 3, 5, 10, 31])
def test_q_matrix_properties_eq9(n):
    Q = graph.q_matrix(n)
    np.testing.assert_allclose(Q @ np.ones(n), 0.0, atol=1e-12)
    np.testing.assert_allclose(Q @ Q.T, np.eye(n - 1), atol=1e-12)
    np.testing.assert_allclose(Q.T @ Q, np.eye(n) - np.ones((n, n)) / n, atol=1e-12)


@pytest.mark.parametrize("name", ["all_to_all", "ring", "line", "star", "random"])
def test_lbar_has_the_laplacians_nonzero_eigenvalues(name):
    ids = [str(i) for i in range(8)]
    L = graph.laplacian(8, graph.topology_edges(name, ids, p=0.3, seed=1))
    Q = graph.q_matrix(8)
    lbar = Q @ L @ Q.T
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(lbar)), np.sort(np.linalg.eigvalsh(L))[1:], atol=1e-9)


def test_named_topologies():
    ids = ["a", "b", "c", "d"]
    assert graph.topology_edges("ring", ids) == [(0, 1), (1, 2), (2, 3), (0, 3)]
    assert graph.topology_edges("line", ids) == [(0, 1), (1, 2), (2, 3)]
    assert len(graph.topology_edges("all_to_all", ids)) == 6
    assert graph.topology_edges("star", ids, hub="c") == [(0, 2), (1, 2), (2, 3)]
    with pytest.raises(graph.GraphError):
        graph.topology_edges("mesh", ids)


def test_random_topology_is_connected_and_seeded():
    ids = [str(i) for i in range(50)]
    e1 = graph.topology_edges("random", ids, p=0.05, seed=7)
    assert e1 == graph.topology_edges("random", ids, p=0.05, seed=7)
    L = graph.laplacian(50, e1)
    assert np.linalg.eigvalsh(L)[1] > 1e-9


def test_pe_mu_fixed_graph_is_lambda2_times_window():
    n = 5
    L = graph.laplacian(n, graph.topology_edges("ring", [str(i) for i in range(n)]))
    sched = np.repeat(L[None], 200, axis=0)
    lam2 = np.linalg.eigvalsh(L)[1]
    assert graph.pe_mu(sched, 0.05, 2.0) == pytest.approx(lam2 * 2.0, rel=1e-9)


def test_pe_mu_switching_topology_connected_only_in_the_integral_sense():
    """Two halves each disconnected at every instant, connected over a period (eq. 10's point)."""
    n = 4
    La = graph.laplacian(n, [(0, 1), (2, 3)])
    Lb = graph.laplacian(n, [(1, 2)])
    dt = 0.1
    sched = np.array([La if (k // 5) % 2 == 0 else Lb for k in range(200)])  # switches every 0.5 s
    assert np.linalg.eigvalsh(Q_L(La))[0] == pytest.approx(0.0, abs=1e-12)  # pointwise disconnected
    assert graph.pe_mu(sched, dt, 0.4) == pytest.approx(0.0, abs=1e-9)  # a window inside one phase
    mu = graph.pe_mu(sched, dt, 1.0)  # one full period: half La, half Lb
    assert mu == pytest.approx(np.linalg.eigvalsh(Q_L(0.5 * La + 0.5 * Lb))[0], rel=1e-6)
    assert mu > 0


def Q_L(L):
    Q = graph.q_matrix(L.shape[0])
    return Q @ L @ Q.T


def test_directed_laplacian_halves_one_way_links():
    src, dst = np.array([0, 1]), np.array([1, 0])
    both = graph.directed_laplacian(2, src, dst, np.array([1.0, 1.0]))
    one = graph.directed_laplacian(2, src, dst, np.array([1.0, 0.0]))
    np.testing.assert_allclose(both, graph.laplacian(2, [(0, 1)]))
    np.testing.assert_allclose(one, 0.5 * graph.laplacian(2, [(0, 1)]))


def test_theorem1_rate_bound_formula():
    a, b, n, nl, mu, T = 1.0, 2.0, 4, 1, 0.5, 1.5
    expected = (nl / n) * (1 / (4 * b)) * mu / (T * (1 + (a / b) * n * T) ** 2)
    assert graph.theorem1_rate_bound(a, b, n, nl, mu, T) == pytest.approx(expected)
    # Remark 5: a worse network (smaller mu, longer T) or fewer leaders slow the bound.
    assert graph.theorem1_rate_bound(a, b, n, nl, mu / 2, T) < expected
    assert graph.theorem1_rate_bound(a, b, n, nl, mu, 2 * T) < expected
    assert graph.theorem1_rate_bound(a, b, n, 2, mu, T) > expected


def test_theorem_checks_report_conditions():
    c = graph.theorem1_check(1.0, 1.5, 0.5, 4, 1, 4.0, 1.0, 0.2, 0.1, 0.2, 0.1)
    assert not c.pace_bound_ok  # eq. 24 needs pace_dot_max < gamma_dot_max strictly
    assert c.kappa1 > 0 and c.kappa2 > 0
    t2 = graph.theorem2_check(2, -2.0, 0.3, 0.1, 0.05, 0.2, 0.1, 0.1)
    assert t2.pace_o_max_allowed == pytest.approx(1 - 0.8 * 2.3 / 2.0)
    assert t2.epsilon_ok and t2.eq27_ok


def test_link_schedule_accumulates_the_links_that_were_up():
    n = 4
    edges = graph.topology_edges("ring", [str(i) for i in range(n)])
    src = np.array([i for i, j in edges] + [j for i, j in edges])
    dst = np.array([j for i, j in edges] + [i for i, j in edges])
    sched = graph.LinkSchedule(n, src, dst, dt_s=0.02, bin_s=0.1)
    for _ in range(100):  # 2 s, every link up
        sched.add(np.ones(src.size, dtype=bool))
    lam2 = np.linalg.eigvalsh(graph.laplacian(n, edges))[1]
    assert sched.mu(1.0) == pytest.approx(lam2 * 1.0, rel=1e-9)
    assert sched.mu(5.0) is None  # longer than the schedule
    half = graph.LinkSchedule(n, src, dst, dt_s=0.02, bin_s=0.1)
    for _ in range(100):  # one direction of every link lost: half a link each (eq. 10 is bidirectional)
        half.add(np.arange(src.size) < len(edges))
    assert half.mu(1.0) == pytest.approx(lam2 * 0.5, rel=1e-9)

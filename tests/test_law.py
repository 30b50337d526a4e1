"""Coordination law eq. 18/21 against closed-form solutions, and the bounds eq. 5-6 as properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from coordination import law
from coordination.graph import laplacian, topology_edges

WIDE = law.Bounds(gamma_dot_max=0.99, gamma_ddot_max=1e6, pace_dot_max=0.5, pace_ddot_max=1e6)


def run_law(L, is_leader, gains, pace, x0, t_end, dt, bounds=WIDE):
    """Integrate the law with the core step for a fixed Laplacian."""
    gamma, gdot, chi = x0
    state = law.CoordState(np.array(gamma, float), np.array(gdot, float), np.array(chi, float), np.array(is_leader))
    for _ in range(int(round(t_end / dt))):
        state = law.step(state, L @ state.gamma, pace, gains, bounds, dt).state
    return state


def closed_form(L, is_leader, gains, pace, x0, t_end):
    """Exact solution of eq. 21 (linear, constant pace) by the matrix exponential of the augmented system."""
    n = L.shape[0]
    lead = np.asarray(is_leader)
    fol = np.flatnonzero(~lead)
    nf = fol.size
    C = np.zeros((n, nf))
    C[fol, np.arange(nf)] = 1.0
    a, b, k = gains.a, gains.b, gains.k
    # state [gamma, gamma_dot, chi_I, 1]
    A = np.zeros((2 * n + nf + 1, 2 * n + nf + 1))
    A[:n, n:2 * n] = np.eye(n)
    A[n:2 * n, :n] = -a * L
    A[n:2 * n, n:2 * n] = -b * np.eye(n)
    A[n:2 * n, 2 * n:2 * n + nf] = b * C
    A[n:2 * n, -1] = b * pace * lead.astype(float)
    A[2 * n:2 * n + nf, :n] = -k * C.T @ L
    gamma, gdot, chi = x0
    x = np.concatenate([gamma, gdot, np.asarray(chi)[fol], [1.0]])
    xt = expm(A * t_end) @ x
    return xt[:n], xt[n:2 * n], xt[2 * n:2 * n + nf]


@pytest.mark.parametrize("dt", [1e-3])
def test_two_vehicles_match_matrix_exponential(dt):
    gains = law.Gains(a=1.0, b=1.5, k=0.5)
    L = laplacian(2, [(0, 1)])
    lead = [True, False]
    x0 = ([0.0, -0.3], [1.0, 1.05], [1.0, 1.0])
    for t_end in (2.0, 10.0):
        num = run_law(L, lead, gains, 0.9, x0, t_end, dt)
        g, gd, chi = closed_form(L, lead, gains, 0.9, x0, t_end)
        # Zero-order hold on gamma_ddot: first-order in dt, so 1e-3 s steps agree to ~1e-3.
        np.testing.assert_allclose(num.gamma, g, atol=2e-3)
        np.testing.assert_allclose(num.gamma_dot, gd, atol=2e-3)
        np.testing.assert_allclose(num.chi_i[1:], chi, atol=2e-3)


def test_ring_with_two_leaders_matches_matrix_exponential():
    n = 6
    L = laplacian(n, topology_edges("ring", [str(i) for i in range(n)]))
    lead = [True, False, False, True, False, False]
    gains = law.Gains(a=0.8, b=2.0, k=0.4)
    rng = np.random.default_rng(3)
    x0 = (rng.normal(0, 0.2, n), 1 + rng.normal(0, 0.02, n), np.ones(n))
    num = run_law(L, lead, gains, 1.1, x0, 8.0, 1e-3)
    g, gd, _ = closed_form(L, lead, gains, 1.1, x0, 8.0)
    np.testing.assert_allclose(num.gamma, g, atol=3e-3)
    np.testing.assert_allclose(num.gamma_dot, gd, atol=3e-3)


def test_followers_integral_converges_to_the_leaders_pace():
    n = 4
    L = laplacian(n, topology_edges("line", [str(i) for i in range(n)]))
    lead = [True, False, False, False]
    gains = law.Gains(a=1.0, b=1.5, k=0.5)
    bounds = law.Bounds(0.25, 0.1, 0.2, 0.1)
    s = run_law(L, lead, gains, 0.85, (np.zeros(n), np.ones(n), np.ones(n)), 120.0, 0.02, bounds)
    np.testing.assert_allclose(s.chi_i[1:], 0.85, atol=1e-4)
    np.testing.assert_allclose(s.gamma_dot, 0.85, atol=1e-4)
    assert np.ptp(s.gamma) < 1e-4


def test_consensus_under_symmetric_graph_preserves_the_mean_dynamics():
    """All leaders, symmetric L: 1^T L = 0, so the mean obeys mean_ddot = -b (mean_dot - pace) exactly."""
    n = 7
    L = laplacian(n, topology_edges("random", [str(i) for i in range(n)], p=0.4, seed=5))
    gains = law.Gains(a=0.7, b=1.2, k=0.1)
    rng = np.random.default_rng(0)
    g0 = rng.normal(0, 0.1, n)
    gd0 = 1 + rng.normal(0, 0.02, n)
    t_end, pace, b, dt = 20.0, 1.0, gains.b, 1e-3
    s = run_law(L, [True] * n, gains, pace, (g0, gd0, np.ones(n)), t_end, dt)
    # The mean obeys a scalar recurrence (the same hold-and-integrate step), independent of L.
    m, md = g0.mean(), gd0.mean()
    for _ in range(int(round(t_end / dt))):
        u = -b * (md - pace)
        m, md = m + md * dt + 0.5 * u * dt * dt, md + u * dt
    assert s.gamma.mean() == pytest.approx(m, abs=1e-9)
    # ... and its continuous limit within O(dt).
    continuous = g0.mean() + pace * t_end + (gd0.mean() - pace) * (1 - np.exp(-b * t_end)) / b
    assert s.gamma.mean() == pytest.approx(continuous, abs=1e-4)
    assert np.ptp(s.gamma) < 1e-3 * np.ptp(g0)


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(
    gdmax=st.floats(0.01, 0.99), gddmax=st.floats(1e-3, 10.0),
    frac=st.floats(-1.0, 1.0), chi_frac=st.floats(-1.0, 1.0),
    dis=st.floats(-1e6, 1e6), pace=st.floats(0.0, 3.0), dt=st.floats(1e-4, 0.5),
    leader=st.booleans(), a=st.floats(1e-3, 100), b=st.floats(1e-3, 100), k=st.floats(1e-3, 100),
)
def test_bounds_eq5_eq6_hold_for_any_state_and_input(gdmax, gddmax, frac, chi_frac, dis, pace, dt, leader, a, b, k):
    bounds = law.Bounds(gdmax, gddmax, 0.5, 0.5)
    state = law.CoordState(np.array([3.0]), np.array([1 + frac * gdmax]), np.array([1 + chi_frac * gdmax]),
                           np.array([leader]))
    res = law.step(state, np.array([dis]), pace, law.Gains(a, b, k), bounds, dt)
    gd = res.state.gamma_dot[0]
    tol = 1e-9
    assert 1 - gdmax - tol <= gd <= 1 + gdmax + tol
    assert abs(res.gamma_ddot[0]) <= gddmax * (1 + 1e-9) + tol
    assert 1 - gdmax - tol <= res.state.chi_i[0] <= 1 + gdmax + tol or leader
    assert np.isfinite(res.state.gamma[0])


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.one_of(st.floats(-50, 50), st.just(0.0)),
                          st.floats(0.0, 2.5), st.booleans()), min_size=1, max_size=6),
       st.floats(0.05, 0.9), st.floats(0.01, 5.0), st.sampled_from([0.002, 0.02, 0.1]), st.booleans())
def test_one_vehicles_floats_give_its_entry_of_the_vectorised_step(rows, gdmax, gddmax, dt, anti_windup):
    """``step_one`` (an agent's tick, on floats) is its vehicle's entry of ``step`` (the batch's
    and the packed agents'), to the bit, in and out of the bounds, leaders and followers."""
    bounds, gains = law.Bounds(gdmax, gddmax, 0.5, 0.5), law.Gains(1.0, 1.5, 0.5)
    gd = np.array([1 + r[0] * gdmax for r in rows])
    chi = np.array([1 + r[1] * gdmax for r in rows])
    dis, pace = np.array([r[2] for r in rows]), np.array([r[3] for r in rows])
    lead = np.array([r[4] for r in rows])
    gamma = np.linspace(3.0, 7.0, len(rows))
    res = law.step(law.CoordState(gamma, gd, chi, lead), dis, pace, gains, bounds, dt, anti_windup)
    for i in range(len(rows)):
        one = law.step_one(float(gamma[i]), float(gd[i]), float(chi[i]), bool(lead[i]), float(dis[i]), float(pace[i]),
                           gains, bounds, dt, anti_windup)
        assert all(type(x) is float for x in one)
        assert one == (res.state.gamma[i], res.state.gamma_dot[i], res.state.chi_i[i], res.gamma_ddot[i]), i


def test_integrator_does_not_wind_up_while_saturated():
    """A follower held at the upper rate bound for a long time must not store more than it can fly."""
    bounds = law.Bounds(0.2, 0.1, 0.2, 0.1)
    gains = law.Gains(1.0, 1.5, 0.5)
    state = law.CoordState(np.array([0.0]), np.array([1.0]), np.array([1.0]), np.array([False]))
    # A neighbour far ahead: disagreement strongly negative for 60 s.
    for _ in range(3000):
        state = law.step(state, np.array([-5.0]), 1.0, gains, bounds, 0.02).state
    assert state.gamma_dot[0] == pytest.approx(1.2)
    assert state.chi_i[0] <= 1.2 + 1e-12
    # When the neighbour is reached the reference comes back at once: no stored excess to unwind.
    state = law.step(state, np.array([0.0]), 1.0, gains, bounds, 0.02).state
    assert state.chi_i[0] <= 1.2 + 1e-12


def test_step_rejects_bad_dt_and_gains():
    with pytest.raises(law.CoordinationError):
        law.Gains(-1, 1, 1)
    with pytest.raises(law.CoordinationError):
        law.Bounds(1.2, 0.1, 0.2, 0.1)
    s = law.CoordState.initial(np.array([True]))
    with pytest.raises(law.CoordinationError):
        law.step(s, np.zeros(1), 1.0, law.Gains(1, 1, 1), WIDE, 0.0)


def test_disagreement_helper():
    assert law.disagreement(1.0, [0.5, 2.0]) == pytest.approx(2 * 1.0 - 2.5)
    assert law.disagreement(1.0, []) == 0.0


def test_anti_windup_off_is_eq18_as_written():
    """law.anti_windup: false never freezes nor clamps the integrator; on, it never leaves the
    feasible interval. Held at the rate bound with the disagreement pushing further in, the
    paper's integrator winds on."""
    bounds = law.Bounds(0.2, 0.1, 0.2, 0.1)
    gains = law.Gains(1.0, 1.5, 0.5)
    st = law.CoordState.initial(np.array([False]), gamma_dot0=1.2, chi_i0=1.2)
    for aw, expect in ((True, 1.2), (False, 1.2 + 0.5 * 2.0 * 0.02 * 10)):
        s = st.copy()
        for _ in range(10):
            s = law.step(s, np.array([-2.0]), 1.0, gains, bounds, 0.02, anti_windup=aw).state
        assert s.chi_i[0] == pytest.approx(expect)


def test_anti_windup_off_shows_on_the_paper_mission(mission_72_data):
    """docs/law.md's table: robot 1 starting 4 s ahead settles with the anti-wind-up and does not
    without it."""
    import copy

    from coordination.mission import mission_from_dict
    from sim.simulator import Options, simulate

    out = {}
    for aw in (True, False):
        d = copy.deepcopy(mission_72_data)
        d["vehicles"][1]["initial"] = {"gamma_s": 4.0}
        d["law"] = {"anti_windup": aw}
        r = simulate(mission_from_dict(d), Options(baseline=False))
        late = r.record.t_s > 30.0
        out[aw] = (float((r.record.gamma.max(1) - r.record.gamma.min(1))[late].max()),
                   float(np.nanmin(r.record.chi_i[:, 1])), float(np.nanmax(r.record.chi_i[:, 1])))
    assert out[True][0] < 0.1 and 0.8 - 1e-9 <= out[True][1] and out[True][2] <= 1.2 + 1e-9
    assert out[False][0] > 1.0 and out[False][1] < 0.0 and out[False][2] > 1.2

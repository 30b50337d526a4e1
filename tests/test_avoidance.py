"""Avoidance law: rho's end conditions and C1 property, continuity of the pace, eq. 19-20 limiter."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordination import avoidance as av
from coordination.law import Bounds
from coordination.vec import FLOATS


@pytest.mark.parametrize("eta", [0.05, 0.1, 0.5])
def test_rho_end_conditions(eta):
    # Case 1 on [1-eta, 1]: rho(1-eta)=0, rho'(1-eta)=0, rho(1)=1, rho'(1)=0 (paper's typo fixed).
    assert av.rho(1 - eta, eta, 1) == pytest.approx(0.0, abs=1e-12)
    assert av.rho(1.0, eta, 1) == pytest.approx(1.0)
    assert av.rho_derivative(1 - eta, eta, 1) == pytest.approx(0.0, abs=1e-12)
    assert av.rho_derivative(1.0, eta, 1) == pytest.approx(0.0, abs=1e-12)
    # Case 2 on [1, 1+eta].
    assert av.rho(1.0, eta, 2) == pytest.approx(1.0)
    assert av.rho(1 + eta, eta, 2) == pytest.approx(0.0, abs=1e-12)
    assert av.rho_derivative(1.0, eta, 2) == pytest.approx(0.0, abs=1e-12)
    assert av.rho_derivative(1 + eta, eta, 2) == pytest.approx(0.0, abs=1e-12)


def test_rho_matches_the_papers_example_polynomial():
    eta = 0.2
    w = np.linspace(1 - eta, 1, 11)
    x = (w - 1) / eta
    np.testing.assert_allclose(av.rho(w, eta, 1), 1 - 3 * x**2 - 2 * x**3, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(eta=st.floats(0.01, 0.9), case=st.sampled_from([1, 2]), u=st.floats(0.0, 1.0))
def test_rho_is_c1_and_in_unit_interval(eta, case, u):
    w = (1 - eta + u * eta) if case == 1 else (1 + u * eta)
    r = av.rho(w, eta, case)
    assert 0.0 <= r <= 1.0
    h = 1e-6 * eta
    fd = (av.rho(w + h, eta, case) - av.rho(w - h, eta, case)) / (2 * h)
    inside = 1e-4 < u < 1 - 1e-4
    if inside:
        assert fd == pytest.approx(float(av.rho_derivative(w, eta, case)), abs=1e-4 / eta)
    # the derivative itself is continuous: small steps change it little (|rho''| <= 6 / eta^2)
    d1, d2 = av.rho_derivative(w, eta, case), av.rho_derivative(w + h, eta, case)
    assert abs(d2 - d1) <= 6.0 / eta**2 * h * 1.01 + 1e-9


@settings(max_examples=300, deadline=None)
@given(
    case=st.sampled_from([1, 2]), gs=st.floats(0.5, 5.0), eps=st.floats(0.05, 1.0), eta=st.floats(0.02, 0.5),
    pace_o=st.floats(0.5, 1.5), gd=st.floats(-10.0, 10.0),
)
def test_avoidance_pace_is_continuous_in_gamma_delta(case, gs, eps, eta, pace_o, gd):
    gamma_safe = gs if case == 1 else -gs
    if case == 1 and gd < 0.05:
        gd = 0.05 + abs(gd)  # case 1 lives on gamma_delta > 0
    h = 1e-7
    p1 = float(av.avoidance_pace(gd, pace_o, gamma_safe, eps, eta, case))
    p2 = float(av.avoidance_pace(gd + h, pace_o, gamma_safe, eps, eta, case))
    # Lipschitz bound from |d pace / d omega| <= 1 + max|(w-1) rho'| <= 2.5 and |d omega / d gamma_delta|.
    domega = pace_o * (gs + eps) / gd**2 if case == 1 else pace_o / (gs + eps)
    assert abs(p2 - p1) <= 2.5 * domega * h + 1e-12


def test_case2_pace_shape():
    # far behind the obstacle: no action; at the margin: pace equals the obstacle's pace
    gs, eps, eta = -2.0, 0.3, 0.1
    assert av.avoidance_pace(-10.0, 0.9, gs, eps, eta, 2) == pytest.approx(1.0)
    assert av.avoidance_pace(gs - eps, 0.9, gs, eps, eta, 2) == pytest.approx(0.9)
    # closer than the margin: slower than the obstacle, so gamma_delta decreases again
    assert av.avoidance_pace(-1.5, 0.9, gs, eps, eta, 2) < 0.9


def test_case1_pace_shape():
    gs, eps, eta = 2.0, 0.3, 0.1
    assert av.avoidance_pace(10.0, 1.0, gs, eps, eta, 1) == pytest.approx(1.0)
    assert av.avoidance_pace(gs + eps, 1.1, gs, eps, eta, 1) == pytest.approx(1.1)
    assert av.avoidance_pace(1.5, 1.0, gs, eps, eta, 1) > 1.0
    # gamma_delta <= 0 as the paper writes it: omega <= 0, the nominal pace (never NaN)
    assert av.avoidance_pace(-1.0, 1.0, gs, eps, eta, 1) == 1.0
    assert av.avoidance_pace(0.0, 1.0, gs, eps, eta, 1) == 1.0
    assert av.avoidance_pace(1e-6, 1.0, gs, eps, eta, 1) > 1.1  # just above 0 it presses hard


def test_parameters_are_checked():
    with pytest.raises(av.AvoidanceError):
        av.avoidance_pace(1.0, 1.0, -2.0, 0.3, 0.1, 1)
    with pytest.raises(av.AvoidanceError):
        av.avoidance_pace(1.0, 1.0, 2.0, 0.3, 0.1, 2)
    with pytest.raises(av.AvoidanceError):
        av.avoidance_pace(1.0, 1.0, 2.0, 0.3, 1.5, 1)


@settings(max_examples=200, deadline=None)
@given(raw=st.floats(-10, 10) | st.just(float("nan")), prev=st.floats(0.8, 1.2), dt=st.floats(1e-3, 0.5))
def test_pace_limiter_respects_eq19_eq20(raw, prev, dt):
    b = Bounds(0.25, 0.1, 0.2, 0.1)
    out = av.limit_pace(av.PaceState(prev, 0.0), raw, b, dt)
    assert 0.8 - 1e-12 <= out.pace <= 1.2 + 1e-12
    assert abs(out.pace - prev) <= 0.1 * dt + 1e-12
    assert abs(out.pace_dot) <= 0.1 + 1e-9


def test_pace_step_becomes_a_ramp():
    b = Bounds(0.25, 0.1, 0.2, 0.1)
    p = av.PaceState(1.0, 0.0)
    for _ in range(50):  # 1 s at 50 Hz
        p = av.limit_pace(p, 0.9, b, 0.02)
    assert p.pace == pytest.approx(0.9, abs=1e-9)


def test_combine_paces_is_cautious():
    assert av.combine_paces([0.9, 0.95, 1.0], [2, 2, 1]) == 0.9
    assert av.combine_paces([1.1, 1.05], [1, 1]) == 1.1
    assert av.combine_paces([1.0, 1.0], [1, 2]) == 1.0
    assert av.combine_paces([1.1, 0.9], [1, 2]) == 0.9


def test_one_conflict_alone_gives_the_papers_pace_band_included():
    """Issue: what the user sees. A case-2 pace in its blending band (omega = 1.04, eta = 0.1) is
    above 1; another vehicle's conflict that asks for nothing must not cut it to 1."""
    gs, eps, eta = -2.0, 0.3, 0.1
    band = float(av.avoidance_pace(1.04 * (gs - eps) / 1.0, 1.0, gs, eps, eta, 2))
    assert 1.0 < band < 1.04
    assert av.combine_paces([band, 1.0, 1.0], [2, 1, 1]) == band
    assert av.combine_paces([band, 0.95], [2, 2]) == 0.95  # one kind: the most cautious
    assert av.combine_paces([band, 1.2], [2, 1]) == 1.2  # both kinds, none slowing: the speed-up
    # smooth through omega = 1: the combined pace moves continuously with gamma_delta
    w = np.linspace(0.95, 1.15, 401)
    p = [av.combine_paces([float(av.avoidance_pace(x * (gs - eps), 1.0, gs, eps, eta, 2)), 1.0], [2, 1]) for x in w]
    assert np.max(np.abs(np.diff(p))) < 2e-3


def test_a_subnormal_gamma_delta_warns_nothing_in_either_case():
    """Found by hypothesis: both cases' omega are evaluated and one kept, so the case-1 division
    by a subnormal gamma_delta overflowed (a RuntimeWarning) for a case-2 conflict."""
    tiny = 1.1125369292536007e-308
    assert float(av.avoidance_pace(tiny, 1.0, -3.0, 1.0, 0.5, 2)) == pytest.approx(0.0, abs=1e-300)
    assert float(av.avoidance_pace(-tiny, 1.0, 3.0, 1.0, 0.5, 1)) == 1.0  # behind the point: nominal


_EDGES = [0.0, -0.0, 1.1125369292536007e-308, -1.1125369292536007e-308, 5e-324, 1e300, -1e300]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1, 2]), st.one_of(st.floats(-40, 40), st.sampled_from(_EDGES)),
                          st.floats(0.0, 3.0), st.floats(0.05, 6.0), st.floats(0.01, 2.0), st.floats(0.01, 0.99)),
                min_size=1, max_size=8))
def test_one_conflicts_floats_give_its_array_entrys_bits(entries):
    """The networked tick runs the law on floats (``vec.FLOATS``), the simulator on arrays: the
    same formula, so each float is its array entry to the bit, at the band's edges, at
    gamma_delta = 0 and for subnormal and huge gamma_delta (an epsilon equal to gamma_safe too:
    case 2's denominator for a case-1 conflict, which is never divided by)."""
    case = np.array([e[0] for e in entries])
    gs = np.array([e[3] if c == 1 else -e[3] for c, e in zip(case, entries)])
    gd, po, eta = (np.array([e[i] for e in entries]) for i in (1, 2, 5))
    eps = np.where(np.arange(len(entries)) % 3 == 0, np.abs(gs), [e[4] for e in entries])
    arrays = av.avoidance_paces(gd, po, gs, eps, eta, case)
    for j in range(len(entries)):
        one = av.avoidance_paces(float(gd[j]), float(po[j]), float(gs[j]), float(eps[j]), float(eta[j]), int(case[j]),
                                 FLOATS)
        assert type(one) is float
        assert one == arrays[j] or (one != one and arrays[j] != arrays[j]), j
        assert np.signbit(one) == np.signbit(arrays[j])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([0.8, 0.95, 1.0, 1.0, 1.03, 1.2, float("nan")]) | st.floats(0.5, 1.5),
                          st.sampled_from([1, 2])), max_size=7))
def test_combining_floats_is_combining_one_runs_arrays(entries):
    """``combine_paces`` (one run, floats) is ``combine_paces_by_run`` on one run: its groups
    and its rule, NaN included."""
    paces, cases = [p for p, _ in entries], [c for _, c in entries]
    want = av.combine_paces_by_run(np.array(paces, dtype=float), np.array(cases, dtype=np.int64),
                                   np.zeros(len(paces), dtype=np.int64), 1)[0] if paces else 1.0
    got = av.combine_paces(paces, cases)
    assert got == want or (got != got and want != want)


def test_floats_take_the_minimum_and_maximum_as_numpy_does():
    nan = float("nan")
    for a, b in [(1.0, 2.0), (2.0, 1.0), (nan, 1.0), (1.0, nan), (-0.0, 0.0), (0.0, -0.0), (-np.inf, 3.0)]:
        for mine, theirs in ((FLOATS.minimum, np.minimum), (FLOATS.maximum, np.maximum)):
            got, want = mine(a, b), float(theirs(a, b))
            wide = theirs(np.full(37, a), np.full(37, b))  # numpy's vectorised loop too
            assert np.array_equal(np.signbit(wide), np.full(37, np.signbit(want)))
            assert np.array_equal(wide, np.full(37, want), equal_nan=True)
            assert (got == want and np.signbit(got) == np.signbit(want)) or (got != got and want != want), (a, b)

"""Issue: Monte Carlo at scale, item 3: the compiled kernels (sim/kernels.py) against the numpy
reference, bit for bit: every kernel path (the specialised Bernoulli exchange, the direct one,
the one with delays, the fault-free one) and the law step through saturation and NaN."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from coordination import law
from coordination.mission import mission_from_dict

from sim.simulator import BatchError, Options, _Batch, _Network, kernels_available, simulate, simulate_batch

from .conftest import minimal_mission
from .test_batch import _paper72, _same, _variants

pytestmark = pytest.mark.skipif(not kernels_available(), reason="numba is not installed (the fast extra)")


def _both(missions, avoidance=None):
    a = simulate_batch(missions, avoidance=avoidance, record=True, kernel="numpy")
    b = simulate_batch(missions, avoidance=avoidance, record=True, kernel="numba")
    for x, y in zip(a, b):
        assert _same(x, y) == [], x.mission.name
    return a


def _ring(n: int, **network) -> dict:
    vehicles = [{"id": f"v{i}", "role": "leader" if i == 0 else "follower",
                 "trajectory": {"type": "circle", "center_m": [3.0 * i, 0, 0], "radius_m": 1.0, "omega_radps": 0.2,
                                "phase_rad": 0.01 * i}} for i in range(n)]
    d = minimal_mission(duration_s=6, vehicles=vehicles, network={"topology": "ring", **network})
    d["vehicles"][3]["initial"] = {"gamma_s": 0.8}  # an error to remove, and the bounds to meet
    return d


@pytest.mark.timeout(300)
def test_every_kernel_path_is_the_numpy_path_to_the_bit():
    # with delays (fates, then the exchange with messages in flight): the batch of every difference
    _both([m for m, _ in _variants()], [on for _, on in _variants()])
    # without delays, small fleets (the direct kernel: per-link counts, fresh flags, Gilbert-Elliott,
    # a down window, a fault-free run beside faulty ones)
    direct = [mission_from_dict(_paper72(seed=s, network={
        "topology": "all_to_all", "freshness_s": 0.5,
        "faults": [{"default": {"loss": {"model": "bernoulli", "p": 0.3}}},
                   {"default": {"loss": {"model": "gilbert_elliott", "p_good_to_bad": 0.05, "p_bad_to_good": 0.2}},
                    "down": [{"start_s": 5, "end_s": 9, "from": "robot1"}]},
                   {}][s % 3]}), f"d{s}") for s in range(6)]
    runs = _both(direct)
    assert runs[2].summary["messages"]["dropped"] == 0 < runs[0].summary["messages"]["dropped"]
    # a large ring (the specialised Bernoulli kernel: totals per run only) with delay compensation on
    big = _ring(250, faults={"default": {"loss": {"model": "bernoulli", "p": 0.2}},
                             "down": [{"start_s": 1, "end_s": 2, "from": "v7"}]}, delay_compensation=True)
    batch = _Batch([mission_from_dict(big, "big")], [True], True)
    assert _Network(batch).bernoulli
    big_runs = _both([mission_from_dict(big, "big"), mission_from_dict({**copy.deepcopy(big), "seed": 9}, "big9")])
    assert big_runs[0].summary["messages"]["dropped"] != big_runs[1].summary["messages"]["dropped"]
    assert big_runs[0].summary["saturated_steps"] > 0  # the bounds acted
    # no faults anywhere (the fault-free exchange)
    _both([mission_from_dict(_ring(60), "ideal")])


def test_the_compiled_law_step_is_law_step_to_the_bit():
    from sim import kernels

    rng = np.random.default_rng(11)
    n = 4000
    for anti_windup in (True, False):
        state = law.CoordState(rng.normal(10, 2, n), rng.uniform(0.7, 1.3, n), rng.uniform(0.7, 1.3, n),
                               rng.random(n) < 0.1)
        dis = rng.normal(0, 0.3, n)  # large enough that eq. 5-6 often bind
        dis[:5] = [np.nan, 0.0, -0.0, np.inf, -np.inf]
        pace = rng.uniform(0.8, 1.2, n)
        gains = law.Gains(1.0, 1.5, 0.5)
        bounds = law.Bounds(0.2, 0.1, 0.2, 0.1)
        with np.errstate(invalid="ignore"):
            want = law.step(state, dis, pace, gains, bounds, 0.02, anti_windup)
        got = [np.empty(n) for _ in range(4)]
        sat, bad = np.empty(n, dtype=bool), np.empty(n, dtype=bool)
        full = lambda x: np.full(n, x)  # noqa: E731
        kernels.law_step(state.gamma, state.gamma_dot, state.chi_i, state.is_leader, dis, pace, full(1.0), full(1.5),
                         full(0.5), full(0.2), full(0.1), 0.02, anti_windup, 1e-9, *got, sat, bad)
        for mine, ref in zip(got, (want.state.gamma, want.state.gamma_dot, want.state.chi_i, want.gamma_ddot)):
            assert np.array_equal(mine, ref, equal_nan=True)
        assert np.array_equal(sat, want.saturated)
        assert 0.05 * n < np.count_nonzero(sat) < n  # saturated and free vehicles both met


def test_a_kernel_is_asked_for_by_name_and_a_bad_name_is_refused():
    m = mission_from_dict(minimal_mission(duration_s=2), "m")
    with pytest.raises(BatchError, match="kernel must be one of"):
        simulate(m, Options(kernel="cuda"))
    assert simulate(m, Options(kernel="numba")).summary == simulate(m, Options(kernel="numpy")).summary

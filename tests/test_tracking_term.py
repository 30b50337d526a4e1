"""Remark 4's tracking-error term: zero (the law to the bit) while vehicles track their targets,
slowing a vehicle that lags, and through the consensus its fleet, within eq. 5-6."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from coordination import law
from coordination.mission import mission_from_dict
from sim.simulator import Options, simulate

from .conftest import minimal_mission


def test_the_term_is_the_dead_zoned_worst_along_path_lag():
    tangent = np.array([[0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.3, 0.0]])
    x_tt = np.array([[0.2, 0.0, 0.0], [1.25, 0.0, 0.0], [-0.45, 0.0, 0.0], [0.9, 0.0, 0.0]])
    lag = law.along_path_lag_m(tangent, x_tt, 0.0)
    np.testing.assert_allclose(lag, [0.2, 1.25, -0.45, 0.0], atol=1e-12)  # behind, far behind, ahead, across
    term = law.TrackingTerm(gain_per_m=0.5, deadband_m=0.25)
    assert law.pace_reduction(lag, term) == 0.5 * (1.25 - 0.25)  # the worst lag beyond the dead zone
    assert law.pace_reduction(lag[[0, 2, 3]], term) == 0.0  # in the dead zone, or ahead: the paper's pace
    assert law.pace_reduction(lag, law.TrackingTerm(gain_per_m=0.0)) == 0.0


def test_perfect_tracking_leaves_the_law_unchanged_to_the_bit(mission_72_data):
    on = copy.deepcopy(mission_72_data)
    off = copy.deepcopy(mission_72_data)
    off["law"] = {"tracking": {"gain_per_m": 0.0}}
    for d in (on, off):
        for v in d["vehicles"]:
            v["model"] = {"type": "ideal"}
    a = simulate(mission_from_dict(on), Options(baseline=False))
    b = simulate(mission_from_dict(off), Options(baseline=False))
    np.testing.assert_array_equal(a.record.gamma, b.record.gamma)
    np.testing.assert_array_equal(a.record.pos_enu_m, b.record.pos_enu_m)


def slow_vehicle_mission(gain: float) -> dict:
    # two parallel lines at 0.25 m/s; b can only do 0.21 m/s: it cannot keep up unless its
    # virtual time slows (0.21 / 0.25 = 0.84, inside eq. 5's 0.8)
    d = minimal_mission(duration_s=60)
    for i, v in enumerate(d["vehicles"]):
        v["trajectory"] = {"type": "line", "start_m": [0.0, 2.0 * i, 0.0], "velocity_mps": [0.25, 0.0, 0.0]}
        v["model"] = {"type": "first_order", "kp": 1.0, "max_speed_mps": 0.21 if v["id"] == "b" else 1.0}
    d["law"] = {"tracking": {"gain_per_m": gain, "deadband_m": 0.25}}
    return d


def test_a_vehicle_that_cannot_keep_up_slows_its_fleet_instead_of_falling_behind():
    with_term = simulate(mission_from_dict(slow_vehicle_mission(0.5)), Options(baseline=False))
    without = simulate(mission_from_dict(slow_vehicle_mission(0.0)), Options(baseline=False))
    lag_with = with_term.summary["tracking_error_m"]["b"]["max"]
    lag_without = without.summary["tracking_error_m"]["b"]["max"]
    assert lag_without == pytest.approx(60 * (0.25 - 0.21), abs=0.05)  # 0.04 m/s for a minute
    # with it the pace settles where b keeps up (0.84) and b's lag where that pace is asked for:
    # dead zone + (1 - 0.84) / gain = 0.25 + 0.32 m
    assert with_term.summary["final_pace"] == pytest.approx(0.84, abs=0.005)
    assert with_term.summary["tracking_error_m"]["b"]["mean"] < 0.6 and lag_with < 0.7
    assert with_term.summary["bound_violations"] == 0
    assert with_term.record.gamma[-1, 0] < 54.0 and with_term.summary["final_coordination_error_s"] < 1e-3


def test_one_runs_reduction_on_floats_is_the_batchs_to_the_bit():
    """``pace_reduction`` (the station's, floats) against ``pace_reductions`` (the batch's) on
    the worst finite lag: non-finite lags are no lag, and none known takes nothing off."""
    rng = np.random.default_rng(11)
    term = law.TrackingTerm(gain_per_m=0.7, deadband_m=0.25)
    for _ in range(500):
        lags = rng.normal(0.3, 0.4, rng.integers(0, 5))
        lags[rng.random(lags.size) < 0.2] = np.nan
        finite_lags = lags[np.isfinite(lags)]
        worst = finite_lags.max() if finite_lags.size else -np.inf
        want = law.pace_reductions(np.array([worst]), np.array([True]), term.gain_per_m, term.deadband_m)[0]
        got = law.pace_reduction(lags, term)
        assert type(got) is float and got == want

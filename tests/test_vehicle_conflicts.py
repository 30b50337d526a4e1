"""Vehicles off their schedule as obstacles to the others (coordination.vehicle_conflicts),
against the closed form of the paper's case-2 law (docs/law.md, several obstacles)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from coordination.mission import mission_from_dict
from coordination.mission_pace import decide_pace
from coordination.vehicle_conflicts import (PREDICT_STEP_S, OffSchedule, fade, local_conflict, pair_terms,
                                            predicted_closest_m)

from .conftest import minimal_mission

H = 20.0


def crossing_mission():
    """Two vehicles on crossing lines at 1 m/s: ``a`` is at the crossing at gamma = 10, ``b`` at
    s = 5. On schedule they miss each other by 5 m; ``b`` 5 s behind would meet ``a`` there."""
    data = minimal_mission(duration_s=20)
    data["vehicles"] = [
        {"id": "a", "role": "leader", "trajectory": {"type": "line", "start_m": [-10, 0, 0], "velocity_mps": [1, 0, 0]}},
        {"id": "b", "role": "follower", "trajectory": {"type": "line", "start_m": [0, -5, 0], "velocity_mps": [0, 1, 0]}},
    ]
    return mission_from_dict(data)


@pytest.fixture(scope="module")
def m():
    return crossing_mission()


def test_the_local_region_is_where_the_lagging_vehicle_meets_the_other(m):
    a, b = m.vehicle("a").trajectory, m.vehicle("b").trajectory
    case, gamma_o0, gamma_safe, entry = local_conflict(a, 4.0, b, OffSchedule("b", 1.0, 1.0), m.d_safe_m, H,
                                                       m.bounds.gamma_dot_high)
    # closest at gamma 10, s 5: gamma_* - t_* = 5; the region spans gaps 5 -+ 0.4 sqrt(2), its
    # edge pushed out by the grid step in s (20 s of b's motion over 60 samples)
    assert case == 2 and gamma_o0 == pytest.approx(5.0, abs=0.2)
    assert gamma_safe == pytest.approx(-(0.4 * 2**0.5) - 20.0 / 60, abs=0.1) and gamma_safe < 0
    assert entry == pytest.approx(10.0 - 4.0 - 0.4, abs=0.2)


def test_a_lagging_vehicle_slows_the_fleet_as_the_papers_case_2_law_says(m):
    av = m.avoidance
    # a at the schedule's pace 1 and b at 1 keep their gap of 4.2 s: their closest, 0.566 m, is
    # outside d_safe + margin (0.5 m), so b is no obstacle to a ...
    assert pair_terms(m, [OffSchedule("b", 1.0, 1.0)], {"a": 5.2, "b": 1.0}, H) == []
    # ... until a is measured gaining on b (1.25: 0.012 m at 3.9 s) ...
    near = pair_terms(m, [OffSchedule("b", 1.0, 1.0)], {"a": 5.2, "b": 1.0}, H, {"a": 1.25})
    (t,) = near
    omega = t.gamma_delta_s / (t.gamma_safe_s - av.epsilon_s) * 1.0
    assert omega < 1.0 and fade(t.entry_s, H) == 1.0  # near: the law itself, unfaded
    assert (t.vehicle, t.other, t.case) == ("a", "b", 2)
    assert t.pace == pytest.approx(omega, rel=1e-12)  # below 1 the case-2 pace is omega (section 5.2.2)
    d = decide_pace(m, {}, 3.0, 5.2, None, False, pair_terms=near)  # the most restrictive wins
    assert d.raw_pace == pytest.approx(omega) and d.avoidance_active
    # ... and a gap of 3 s stays clear even then (0.513 m at best)
    assert pair_terms(m, [OffSchedule("b", 1.0, 1.0)], {"a": 4.0, "b": 1.0}, H, {"a": 1.25}) == []


def test_the_predicted_approach_is_the_closed_form_closest_of_two_straight_lines(m):
    a, b = m.vehicle("a").trajectory, m.vehicle("b").trajectory
    # a from (-4.8, 0) at 1.25 m/s along x, b from (0, -4) at 1 m/s along y: |d|^2 = (1.25 t - 4.8)^2
    # + (t - 4)^2, least at t = 20 / 5.125; the bound is that less half a step at 2.25 m/s
    t = 20.0 / 5.125
    exact = ((1.25 * t - 4.8) ** 2 + (t - 4.0) ** 2) ** 0.5
    got = predicted_closest_m(a, 5.2, (1.25,), b, 1.0, 1.0, H)
    assert exact - 0.5 * PREDICT_STEP_S * 2.25 - 1e-12 <= got <= exact
    # the smaller of the rates' approaches; a rate beyond the look-ahead's reach changes nothing
    assert predicted_closest_m(a, 5.2, (1.0, 1.25), b, 1.0, 1.0, H) == got
    assert predicted_closest_m(a, 5.2, (1.25,), b, 1.0, 1.0, 2.0) > 2.0


def test_a_parked_vehicle_threatens_only_where_it_stands(m):
    on_the_crossing = pair_terms(m, [OffSchedule("b", 5.0, 0.0)], {"a": 6.0}, H)
    assert [t.pace for t in on_the_crossing] == [pytest.approx(0.0)]  # eq. 22 with pace_o = 0
    assert pair_terms(m, [OffSchedule("b", 1.0, 0.0)], {"a": 6.0}, H) == []  # 4 m short of the crossing
    assert pair_terms(m, [OffSchedule("b", 5.0, 0.0)], {"a": 12.0}, H) == []  # a already past it


def test_the_slow_down_fades_in_smoothly_over_the_far_half_of_the_window(m):
    assert fade(0.0, H) == 1.0 and fade(H / 2, H) == 1.0 and fade(H, H) == 0.0 and fade(2 * H, H) == 0.0
    eps = 1e-6  # C1 at both ends of the ramp
    assert (fade(H / 2 + eps, H) - fade(H / 2, H)) / eps == pytest.approx(0.0, abs=1e-4)
    assert (fade(H, H) - fade(H - eps, H)) / eps == pytest.approx(0.0, abs=1e-4)
    paces = [pair_terms(m, [OffSchedule("b", 5.0, 0.0)], {"a": g}, H)[0].pace for g in (-10.0, -8.0, -4.0, 0.0)]
    assert paces == sorted(paces, reverse=True) and paces[0] > 0.9 and paces[-1] == pytest.approx(0.0)


def test_nobody_off_schedule_changes_nothing(m):
    for t in (0.0, 3.0, 7.5):
        assert decide_pace(m, {}, t, t, None, False) == decide_pace(m, {}, t, t, None, False, pair_terms=[])
    assert pair_terms(m, [], {"a": 3.0, "b": 3.0}, H) == []


# --- the fleet: where nobody comes near anybody the pace is the paper's, to the bit ------------

def _ring(n: int, radius_m: float, omega_radps: float, offsets_s, topology: str, duration_s: float = 25.0,
          gamma_dot_max: float = 0.25):
    """``n`` vehicles equally spaced on one circle (the first the leader), each started
    ``offsets_s[i]`` off the schedule, second-order trackers so their truth is not their plan."""
    data = minimal_mission(duration_s=duration_s, d_safe_m=0.3)
    data["bounds"] = {"gamma_dot_max": gamma_dot_max, "gamma_ddot_max": 0.1, "pace_dot_max": 0.2, "pace_ddot_max": 0.1}
    data["vehicles"] = [
        {"id": f"v{i}", "role": "leader" if i == 0 else "follower",
         "model": {"type": "second_order", "max_speed_mps": 2.0, "max_accel_mps2": 2.0},
         "initial": {"gamma_s": float(offsets_s[i])},
         "trajectory": {"type": "circle", "radius_m": radius_m, "omega_radps": omega_radps,
                        "phase_rad": 2 * np.pi * i / n}}
        for i in range(n)]
    data["network"] = {"topology": topology, "freshness_s": 0.5}
    return data


def _with_and_without_the_rule(data):
    from sim.simulator import Options, simulate

    on = simulate(mission_from_dict(data), Options(baseline=False))
    off = dict(data, safety={"vehicle_conflicts": False})
    return on, simulate(mission_from_dict(off), Options(baseline=False))


def _identical(a, b) -> None:
    assert np.array_equal(a.record.pace, b.record.pace)
    assert np.array_equal(a.record.gamma, b.record.gamma)
    assert np.array_equal(a.record.gamma_dot, b.record.gamma_dot)


def test_paper_71_from_an_offset_keeps_the_pace_on_its_schedule():
    """Section 7.1 with drone2 1.5 s behind: the consensus brings it back (Figs. 2-4) and the two
    drones stay 2.98 m apart, so the pace is the schedule's throughout, bit for bit the run
    without the rule and the run without the offset (before the gate it fell to 0.80 at 3 s)."""
    from pacekeeper.missionfile import load_mission
    from sim.simulator import Options, simulate

    path = "configs/paper-7.1-time-coordination.yaml"
    late = simulate(load_mission(path, overrides=["vehicles.1.initial={gamma_s: -1.5}"]), Options(baseline=False))
    plain = simulate(load_mission(path), Options(baseline=False))
    assert late.summary["min_separation_m"] > 2.9
    assert np.array_equal(late.record.pace, plain.record.pace)
    assert late.record.pace[late.record.t_s < 23.0].min() == 1.0  # the schedule lowers it at 23 s
    assert late.summary["final_coordination_error_s"] < 1e-3
    off = simulate(load_mission(path, overrides=["vehicles.1.initial={gamma_s: -1.5}",
                                                 "safety.vehicle_conflicts=false"]), Options(baseline=False))
    _identical(late, off)


def test_a_ring_started_apart_keeps_the_papers_pace():
    """Six vehicles on one circle, started up to 4 s apart: they never come within 1.3 m (d_safe
    0.3 m), and the pace and every gamma are the run's without the rule (before the gate, the
    pace moved by 0.2)."""
    offsets = [0.0, -1.5, 1.0, -0.5, 2.0, -2.0]
    on, off = _with_and_without_the_rule(_ring(6, 3.0, 0.15, offsets, "ring"))
    assert on.summary["min_separation_m"] > 1.3
    _identical(on, off)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(n=st.integers(2, 6), radius=st.floats(2.0, 6.0), omega=st.floats(0.03, 0.15),
       gamma_dot_max=st.floats(0.05, 0.25), offsets=st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6),
       topology=st.sampled_from(["all_to_all", "ring", "line", "star"]))
def test_where_no_predicted_approach_comes_near_the_rule_changes_no_bit(n, radius, omega, gamma_dot_max, offsets,
                                                                         topology):
    """Random rings, offsets, bounds and graphs whose every predicted approach stays outside d_safe
    + margin: over the look-ahead (20 s) two vehicles' rates differ by at most 2 gamma_dot_max
    (eq. 5), so their angle on the circle moves by at most 40 gamma_dot_max omega plus their
    offsets' omega; what is left of the spacing 2 pi / n (less 0.05 rad for tracking) keeps a chord
    above d_safe + margin + 0.2 m. The pace and every gamma equal the run without the rule, to
    the bit."""
    offsets = [0.0] + offsets[1:n]
    spread = 2 * np.pi / n - omega * (40.0 * gamma_dot_max + max(offsets) - min(offsets)) - 0.05
    assume(spread > 0 and 2 * radius * np.sin(spread / 2) > 0.3 + 0.1 + 0.2)
    on, off = _with_and_without_the_rule(_ring(n, radius, omega, offsets, topology, duration_s=20.0,
                                               gamma_dot_max=gamma_dot_max))
    _identical(on, off)

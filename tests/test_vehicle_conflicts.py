"""Vehicles off their schedule as obstacles to the others (coordination.vehicle_conflicts),
against the closed form of the paper's case-2 law (docs/law.md, several obstacles)."""

from __future__ import annotations

import pytest

from coordination.mission import mission_from_dict
from coordination.mission_pace import decide_pace
from coordination.vehicle_conflicts import OffSchedule, fade, local_conflict, pair_terms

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
    far = pair_terms(m, [OffSchedule("b", 1.0, 1.0)], {"a": 4.0, "b": 1.0}, H)
    assert [t.pace for t in far] == [pytest.approx(1.0)]  # gap 3 s, the region's edge ~1.4 s further: not yet
    near = pair_terms(m, [OffSchedule("b", 1.0, 1.0)], {"a": 5.2, "b": 1.0}, H)
    (t,) = near
    omega = t.gamma_delta_s / (t.gamma_safe_s - av.epsilon_s) * 1.0
    assert omega < 1.0 and fade(t.entry_s, H) == 1.0  # near: the law itself, unfaded
    assert (t.vehicle, t.other, t.case) == ("a", "b", 2)
    assert t.pace == pytest.approx(omega, rel=1e-12)  # below 1 the case-2 pace is omega (section 5.2.2)
    d = decide_pace(m, {}, 3.0, 5.2, None, False, pair_terms=near)  # the most restrictive wins
    assert d.raw_pace == pytest.approx(omega) and d.avoidance_active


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
    paces = [pair_terms(m, [OffSchedule("b", 5.0, 0.0)], {"a": g}, H)[0].pace for g in (-12.0, -8.0, -4.0, 0.0)]
    assert paces == sorted(paces, reverse=True) and paces[0] > 0.9 and paces[-1] == pytest.approx(0.0)


def test_nobody_off_schedule_changes_nothing(m):
    for t in (0.0, 3.0, 7.5):
        assert decide_pace(m, {}, t, t, None, False) == decide_pace(m, {}, t, t, None, False, pair_terms=[])
    assert pair_terms(m, [], {"a": 3.0, "b": 3.0}, H) == []

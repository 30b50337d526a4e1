"""Vehicles off their schedule as obstacles to the others (coordination.vehicle_conflicts),
against the closed form of the paper's case-2 law (docs/law.md, several obstacles)."""

from __future__ import annotations

import pytest

from coordination.mission import mission_from_dict
from coordination.mission_pace import decide_pace
from coordination.vehicle_conflicts import OffSchedule, pair_regions, pair_terms

from .conftest import minimal_mission


def crossing_mission():
    """Two vehicles on crossing lines, 1 m/s: ``a`` is at the crossing at gamma = 10, ``b`` at
    s = 5. On schedule they miss each other by 5 m; ``b`` lagging 5 s behind meets ``a`` there."""
    data = minimal_mission(duration_s=20)
    data["vehicles"] = [
        {"id": "a", "role": "leader", "trajectory": {"type": "line", "start_m": [-10, 0, 0], "velocity_mps": [1, 0, 0]}},
        {"id": "b", "role": "follower", "trajectory": {"type": "line", "start_m": [0, -5, 0], "velocity_mps": [0, 1, 0]}},
    ]
    return mission_from_dict(data)


@pytest.fixture(scope="module")
def geometry():
    m = crossing_mission()
    return m, {"b": pair_regions(m, "b")}


def test_the_pair_region_is_where_the_lagging_vehicle_meets_the_other(geometry):
    m, regions = geometry
    (r,) = regions["b"]["a"]
    c = r.conflict
    assert c.case == 2  # reached only if b falls behind: a must stay behind it
    assert c.gamma_star_s == pytest.approx(10.0, abs=0.1) and c.t_star_s == pytest.approx(5.0, abs=0.1)
    assert r.t_range_s[0] == pytest.approx(5.0 - 0.4, abs=0.15) and r.t_range_s[1] == pytest.approx(5.0 + 0.4, abs=0.15)
    assert c.gap_min_s > 0


def test_a_lagging_vehicle_slows_the_fleet_as_the_papers_case_2_law_says(geometry):
    m, regions = geometry
    av = m.avoidance
    (r,) = regions["b"]["a"]
    c = r.conflict
    far = pair_terms(m, regions, [OffSchedule("b", 1.0, 1.0)], {"a": 4.0}, look_ahead_s=20.0)
    assert len(far) == 1 and far[0].pace == pytest.approx(1.0)  # gap 3 s, the region 4.6 s away: no slow-down yet
    near = pair_terms(m, regions, [OffSchedule("b", 1.0, 1.0)], {"a": 5.2}, look_ahead_s=20.0)
    (t,) = near
    gd = 5.2 - (1.0 + c.gamma_star_s - c.t_star_s)
    omega = gd / (c.gamma_safe_s - av.epsilon_s) * 1.0
    assert omega < 1.0  # below 1 the case-2 pace is omega itself (section 5.2.2)
    assert (t.vehicle, t.other, t.case) == ("a", "b", 2)
    assert t.gamma_delta_s == pytest.approx(gd) and t.pace == pytest.approx(omega, rel=1e-12)
    # through decide_pace, the most restrictive wins over the schedule
    d = decide_pace(m, {}, 3.0, 5.2, None, False, pair_terms=near)
    assert d.raw_pace == pytest.approx(omega) and d.avoidance_active


def test_a_parked_vehicle_threatens_only_where_it_stands(geometry):
    m, regions = geometry
    on_the_crossing = pair_terms(m, regions, [OffSchedule("b", 5.0, 0.0)], {"a": 6.0}, look_ahead_s=20.0)
    assert [t.pace for t in on_the_crossing] == [0.0]  # eq. 22 with pace_o = 0: as slow as the pace may go
    elsewhere = pair_terms(m, regions, [OffSchedule("b", 1.0, 0.0)], {"a": 6.0}, look_ahead_s=20.0)
    assert elsewhere == []  # parked 4 m short of the crossing, it never gets there
    passed = pair_terms(m, regions, [OffSchedule("b", 5.0, 0.0)], {"a": 12.0}, look_ahead_s=20.0)
    assert passed == []  # a is already past the crossing


def test_nobody_off_schedule_changes_nothing(geometry):
    m, _ = geometry
    for t in (0.0, 3.0, 7.5):
        assert decide_pace(m, {}, t, t, None, False) == decide_pace(m, {}, t, t, None, False, pair_terms=[])

"""The last resort's pure parts: closest approach, who holds, and where a rejoining vehicle is
along its path. Closed-form answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordination.progress import gamma_from_position
from coordination.safety import closest_approach_m, vehicles_to_hold
from coordination.trajectories import Trajectory  # noqa: F401  (the type the missions build)
from coordination.mission import mission_from_dict

from .conftest import minimal_mission


def test_closest_approach_is_the_clipped_minimiser():
    dp = np.array([[2.0, 1.0, 0.0], [2.0, 1.0, 0.0], [2.0, 1.0, 0.0]])
    dv = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    d = closest_approach_m(dp, dv, 3.0)
    # head-on at 1 m/s: passes at 1 m (tau = 2); moving apart: now (2.236); at 0.5 m/s the
    # horizon ends first: at tau = 3 the gap is (0.5, 1)
    np.testing.assert_allclose(d, [1.0, math.hypot(2, 1), math.hypot(0.5, 1.0)], rtol=1e-12)


def test_the_vehicle_closing_in_on_a_parked_one_holds_and_nobody_else():
    ids = ["r1", "r2", "r3"]
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    vel = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])  # r2 parked, r1 behind it, r3 ahead
    hold = vehicles_to_hold(ids, pos, vel, horizon_s=2.0, threshold_m=0.5)
    assert list(hold) == ["r1"] and "r2" in hold["r1"]
    # far enough for this horizon: 1 m - 0.6 m = 0.4 m predicted, threshold 0.3 m
    assert vehicles_to_hold(ids, pos, vel, horizon_s=2.0, threshold_m=0.3) == {}
    pos_nan = pos.copy()
    pos_nan[1] = np.nan  # no telemetry from r2: nothing to predict with
    assert vehicles_to_hold(ids, pos_nan, vel, horizon_s=2.0, threshold_m=0.5) == {}


def test_two_vehicles_closing_head_on_both_hold():
    hold = vehicles_to_hold(["a", "b"], np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.array([[0.2, 0, 0], [-0.2, 0, 0]]),
                            horizon_s=2.0, threshold_m=0.4)
    assert set(hold) == {"a", "b"}


def test_gamma_from_position_finds_where_the_vehicle_is_on_its_circle():
    m = mission_from_dict(minimal_mission())  # circles of 1.5 m at 0.15 rad/s
    tr = m.vehicle("b").trajectory
    for g_true in (3.0, 17.25, 40.0):
        p = tr.position_enu_m(g_true)[0] + np.array([0.0, 0.0, 0.05])  # 5 cm off the path
        g, dist = gamma_from_position(tr, p, g_true + 4.0, window_s=10.0)
        assert g == pytest.approx(g_true, abs=1e-3) and dist == pytest.approx(0.05, abs=1e-6)
    # a circle comes back every 2 pi / 0.15 = 41.9 s: the window around the guess picks the lap
    g, _ = gamma_from_position(tr, tr.position_enu_m(5.0)[0], 5.0 + 41.888, window_s=10.0)
    assert g == pytest.approx(5.0 + 2 * math.pi / 0.15, abs=1e-3)
    g, _ = gamma_from_position(tr, tr.position_enu_m(0.5)[0], 1.0, window_s=10.0, gamma_min_s=0.0)
    assert g == pytest.approx(0.5, abs=1e-3)


def test_a_vehicle_a_few_cm_off_its_circle_is_placed_on_the_lap_nearest_the_guess():
    m = mission_from_dict(minimal_mission())
    tr = m.vehicle("b").trajectory
    period = 2 * math.pi / 0.15
    for off in (0.0, 0.013, 0.031):  # off the path: the laps differ in distance only by the grid's rounding
        p = tr.position_enu_m(20.0)[0] + np.array([off, 0.0, 0.0])
        g, _ = gamma_from_position(tr, p, 32.0, window_s=60.0, ahead_s=60.0)
        assert g == pytest.approx(20.0, abs=0.2), (off, g)
        g, _ = gamma_from_position(tr, p, 32.0 + period - 5.0, window_s=60.0, ahead_s=60.0)
        assert g == pytest.approx(20.0 + period, abs=0.2), (off, g)


def test_without_the_ground_station_a_vehicle_holds_only_if_flying_on_could_meet_the_obstacle():
    from coordination.safety import hold_without_ground_station, obstacle_s_bounds
    from coordination.trajectories import Line

    # the vehicle flies +x along y = 0 at 1 m/s; the obstacle flies +y along x = 5 at 1 m/s
    mine = Line([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    ob = Line([5.0, -5.0, 0.0], [0.0, 1.0, 0.0])

    def reach_from(s0, p0):
        return lambda tau: obstacle_s_bounds(s0, p0, tau, 0.05, 1.2)

    # both arrive at (5, 0) at t = 5: flying on meets it, standing at x = 0 is clear: hold
    hold, _, why = hold_without_ground_station(mine, 0.0, 1.0, ob, reach_from(0.0, 1.0), clearance_m=0.5, look_ahead_s=10.0)
    assert hold and "holding" in why
    # the obstacle is already past the crossing (s = 8, moving away): fly on
    hold, _, _ = hold_without_ground_station(mine, 0.0, 1.0, ob, reach_from(8.0, 1.0), clearance_m=0.5, look_ahead_s=10.0)
    assert not hold
    # the vehicle is in the crossing itself: stopping there is worse, go on through
    hold, standing, why = hold_without_ground_station(mine, 5.0, 1.0, ob, reach_from(4.8, 1.0), clearance_m=0.5, look_ahead_s=10.0)
    assert not hold and "going on through" in why and standing < 0.5
    # the obstacle's reach grows as a t^2 / 2 and stays within [0, pace_max]
    low, high = obstacle_s_bounds(0.0, 1.0, 4.0, 0.05, 1.2)
    assert low == pytest.approx(4.0 - 0.5 * 0.05 * 16) and high == pytest.approx(4.0 + 0.5 * 0.05 * 16)
    assert obstacle_s_bounds(0.0, 1.0, 100.0, 0.05, 1.2)[0] == pytest.approx(1.0 / (2 * 0.05))  # it may have stopped


def test_the_ground_station_loss_hold_does_not_chatter_at_the_edge():
    """Standing 0.55 m from where the obstacle can be, with d_safe 0.4 m and a 0.1 m margin: it
    holds, and holding it stays held. One widened threshold for both tests (0.6 m while held)
    let it go, then took it again, every look (seen at 0.52 m, every 0.1 s for seconds)."""
    from coordination.safety import hold_clearances_m, hold_without_ground_station, obstacle_s_bounds
    from coordination.trajectories import Line

    mine = Line([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    ob = Line([5.0, -5.0, 0.0], [0.0, 1.0, 0.0])

    def reach(tau):  # the obstacle 0.55 m short of the crossing, as the vehicle is: they would meet
        return obstacle_s_bounds(4.45, 1.0, tau, 0.05, 1.2)

    def look(held: bool, hysteresis: bool) -> bool:
        flying, standing = hold_clearances_m(0.4, 0.1, holding=held)  # d_safe 0.4 m, margin 0.1 m
        return hold_without_ground_station(mine, 4.45, 1.0, ob, reach, clearance_m=flying, look_ahead_s=10.0,
                                           standing_clearance_m=standing if hysteresis else None)[0]

    assert look(held=False, hysteresis=True) and look(held=True, hysteresis=True)  # takes it, keeps it
    assert look(held=False, hysteresis=False) and not look(held=True, hysteresis=False)  # the old chatter


def test_the_obstacle_rule_takes_one_threshold_per_vehicle():
    """Two vehicles flying at the obstacle, both predicted 0.45 m from it: with d_safe 0.4 m the
    one on the fleet's schedule flies on (the pace law keeps d_safe), the one off it is held
    with the 0.1 m margin (the pace does not govern it)."""
    from coordination.safety import vehicles_to_hold_for_obstacle

    pos = np.array([[0.0, 0.45, 0.0], [0.0, -10.45, 0.0]])
    vel = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # the obstacle comes along the x axis at 1 m/s from x = 2, both vehicles 0.45 m from its line
    out = vehicles_to_hold_for_obstacle(["on", "off"], pos, vel, (2.0, 0.0, 0.0), (-1.0, 0.0, 0.0),
                                        horizon_s=2.0, threshold_m=0.4)
    assert out == {}
    out = vehicles_to_hold_for_obstacle(["on", "off"], pos, vel, (2.0, 0.0, 0.0), (-1.0, 0.0, 0.0),
                                        horizon_s=2.0, threshold_m=[0.4, 0.5])
    assert out == {}  # "off" is 10 m away: only its threshold, not its neighbour's, is wider
    pos[1] = [0.0, 0.45, 0.0]
    out = vehicles_to_hold_for_obstacle(["on", "off"], pos, vel, (2.0, 0.0, 0.0), (-1.0, 0.0, 0.0),
                                        horizon_s=2.0, threshold_m=[0.4, 0.5])
    assert list(out) == ["off"]


def _reference_needs(pos, vel, resume, holding, horizon_s, threshold_m, ob_p, ob_v, ob_threshold_m):
    """The safe state's rule written out pair by pair, vehicle by vehicle (the ground station's
    loops before the rule was one batched function): row -> (other row or -1, distance)."""

    def approach(dp, dv):
        vv = float(dv @ dv)
        tau = min(max(-float(dp @ dv) / vv if vv > 1e-12 else 0.0, 0.0), horizon_s)
        return float(np.linalg.norm(dp + dv * tau))

    n = len(pos)
    ok = [i for i in range(n) if np.all(np.isfinite(pos[i])) and np.all(np.isfinite(vel[i]))]

    def pairs_rule(v):
        out = {}
        for x in range(len(ok)):
            for y in range(x + 1, len(ok)):
                i, j = ok[x], ok[y]
                d = approach(pos[j] - pos[i], v[j] - v[i])
                if d < threshold_m:
                    for me, other, towards in ((i, j, pos[j] - pos[i]), (j, i, pos[i] - pos[j])):
                        if float(v[me] @ towards) > 1e-9:
                            out.setdefault(me, (other, d))
        return out

    need = pairs_rule(vel)
    for i in range(n):
        if holding[i] and i not in need and np.all(np.isfinite(resume[i])):
            v = vel.copy()
            v[i] = resume[i]
            if i in (again := pairs_rule(v)):
                need[i] = again[i]
    obstacle = {}
    for i in ok:
        d = approach(ob_p - pos[i], ob_v - vel[i])
        if d < ob_threshold_m[i] and float(vel[i] @ (ob_p - pos[i])) > 1e-9:
            obstacle[i] = d
    return need, obstacle


def test_hold_needs_is_the_rule_pair_by_pair():
    """The batched rule (the station's and the simulator's) against the rule written out in loops,
    on random fleets: the same vehicles hold, for the same vehicle, at the same distance."""
    from coordination.safety import hold_needs, pairs_of

    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(400):
        n = int(rng.integers(2, 7))
        pos = rng.uniform(-1.5, 1.5, (n, 3)) * [1, 1, 0.1]
        vel = rng.normal(0, 0.3, (n, 3)) * [1, 1, 0]
        vel[rng.random(n) < 0.2] = 0.0  # some stand still
        pos[rng.random(n) < 0.1] = np.nan  # some have no telemetry
        holding = rng.random(n) < 0.4
        resume = np.where(holding[:, None], rng.normal(0, 0.3, (n, 3)), vel)
        ob_p, ob_v = rng.uniform(-1.5, 1.5, 3), rng.normal(0, 0.3, 3)
        limits = rng.uniform(0.2, 0.6, n)
        h = hold_needs(pos, vel, pairs_of(n), horizon_s=2.0, threshold_m=0.5, resume_enu_mps=resume, holding=holding,
                       obstacle_enu_m=np.broadcast_to(ob_p, (n, 3)), obstacle_vel_enu_mps=np.broadcast_to(ob_v, (n, 3)),
                       obstacle_threshold_m=limits, obstacle_horizon_s=2.0)
        need, obstacle = _reference_needs(pos, vel, resume, holding, 2.0, 0.5, ob_p, ob_v, limits)
        assert {i: int(h.pair_other[i]) for i in np.flatnonzero(h.pair_other >= 0)} == {i: o for i, (o, _) in need.items()}
        for i, (_, d) in need.items():
            assert h.pair_m[i] == pytest.approx(d, abs=1e-12)
        # reported in the loops' order: every pair's own reason first, then the resumes by row
        assert sorted(need, key=lambda i: h.pair_rank[i]) == list(need)
        assert set(np.flatnonzero(np.isfinite(h.obstacle_m))) == set(obstacle)
        for i, d in obstacle.items():
            assert h.obstacle_m[i] == pytest.approx(d, abs=1e-12)
        checked += len(need) + len(obstacle)
    assert checked > 200  # the draws do make vehicles hold


def test_update_holds_keeps_a_hold_its_release_time():
    from coordination.safety import update_holds

    last = np.array([np.nan, 1.0, 1.0, np.nan])
    need = np.array([True, False, True, False])
    last2, began, released = update_holds(last, need, 1.3, 0.5)
    assert began.tolist() == [True, False, False, False] and not released.any()
    assert last2[0] == 1.3 and last2[1] == 1.0 and last2[2] == 1.3 and np.isnan(last2[3])
    last3, began, released = update_holds(last2, np.zeros(4, dtype=bool), 1.5, 0.5)
    assert released.tolist() == [False, True, False, False] and not began.any()
    assert np.isnan(last3[1]) and last3[0] == 1.3


def test_an_agent_without_its_ground_station_keeps_the_safe_state_by_one_pure_rule(mission_72_data):
    """``GroundStationLoss`` on plain messages, no sockets: the station's word while it is fresh;
    stale, a protected vehicle on its way to meet the obstacle (robot1, its crossing at gamma
    40 s and the obstacle's at 36.5 s) holds by the last estimate, looked at every
    GS_LOSS_EVERY ticks, and a vehicle whose neighbour holds holds with it; fresh again, the
    station's word. The links are read only when the rule needs them."""
    from types import SimpleNamespace as Msg

    from coordination.safety import GS_LOSS_EVERY, GroundStationLoss

    m = mission_from_dict(mission_72_data)
    reads = {"estimate": 0, "neighbours": 0}

    def estimate(at):
        def read():
            reads["estimate"] += 1
            return at
        return read

    def rates(values):
        def read():
            reads["neighbours"] += 1
            return values
        return read

    r1 = GroundStationLoss(m, "robot1", True, stale_s=2.0)
    k, t = 1500, 30.0
    safe = Msg(t_s=t, hold=("robot3",))
    ob = Msg(t_s=t, s_s=36.5 - 10.0, pace_o=1.0)  # 10 s from the crossing, as robot1 is
    assert r1.must_hold(k, t, safe, estimate(ob), 30.0, 1.0, rates([0.0])) == (False, None)
    assert r1.must_hold(k, t, Msg(t_s=t, hold=("robot1",)), estimate(ob), 30.0, 1.0, rates([])) == (True, None)
    assert reads == {"estimate": 0, "neighbours": 0}  # fresh: nothing else is read
    assert r1.must_hold(k, t, None, estimate(ob), 30.0, 1.0, rates([])) == (False, None)  # no word yet

    # the station silent for 3 s (stale after 2 s): at the next look robot1 holds, and says so once
    t2 = t + 3.0
    k2 = k + 150 + (-(k + 150)) % GS_LOSS_EVERY
    hold, why = r1.must_hold(k2, t2, safe, estimate(ob), 30.0, 1.0, rates([1.0]))
    assert hold and "holding" in why and reads["estimate"] == 1
    assert r1.must_hold(k2 + 1, t2 + 0.02, safe, estimate(ob), 30.0, 0.0, rates([1.0])) == (True, None)
    assert reads["estimate"] == 1  # between two looks, the last verdict stands

    # an unprotected vehicle: its neighbour holding (gamma_dot exactly 0) holds it, moving does not
    r2 = GroundStationLoss(m, "robot2", False, stale_s=2.0)
    assert r2.must_hold(k2, t2, safe, estimate(ob), 30.0, 1.0, rates([1.0, 0.0])) == (True, None)
    assert r2.must_hold(k2, t2, safe, estimate(ob), 30.0, 1.0, rates([1.0, 1.0])) == (False, None)
    assert r2.must_hold(k2, t2, Msg(t_s=t, hold=("robot2",)), estimate(ob), 30.0, 1.0, rates([])) == (True, None)

    # the obstacle past the crossing by the last estimate: robot1 flies on at its next look
    past = Msg(t_s=t, s_s=36.5 + 5.0, pace_o=1.0)
    hold, why = r1.must_hold(k2 + GS_LOSS_EVERY, t2 + 0.1, safe, estimate(past), 30.0, 0.0, rates([1.0]))
    assert not hold and "keeps" in why
    # the station back: its word again, the loss forgotten
    r1.holding_for_obstacle = True
    assert r1.must_hold(k2 + 7, t2 + 0.2, Msg(t_s=t2 + 0.2, hold=()), estimate(ob), 30.0, 0.0, rates([0.0])) == (False, None)
    assert not r1.holding_for_obstacle and r1.standing_clear


def test_one_age_gives_the_bits_of_an_array_of_ages():
    """``obstacle_s_bounds`` takes one age on floats (a sensor check's) and many on arrays (the
    reach of a look ahead), by one formula: each float result is its array entry to the bit,
    before, inside and after both turning points (stopped, at the top pace), and for a negative age."""
    from coordination.safety import obstacle_s_bounds

    rng = np.random.default_rng(7)
    for _ in range(200):
        s0, p0 = rng.uniform(0, 60), rng.uniform(-0.2, 1.4)
        ddot, top = rng.uniform(0.01, 0.2), rng.uniform(1.0, 1.5)
        ages = np.concatenate([rng.uniform(-1.0, 40.0, 8), [0.0, 0, p0 / ddot if p0 > 0 else 1.0]])
        lows, highs = obstacle_s_bounds(s0, p0, ages, ddot, top)
        for age, low, high in zip(ages, lows, highs):
            one = obstacle_s_bounds(s0, p0, float(age), ddot, top)
            assert one == (low, high) and all(type(x) is float for x in one)
        assert obstacle_s_bounds(s0, p0, 3, ddot, top) == obstacle_s_bounds(s0, p0, 3.0, ddot, top)  # an int age


_coord = st.floats(-3.0, 3.0, allow_nan=False)
_speed = st.floats(-1.5, 1.5, allow_nan=False)
_row = st.tuples(_coord, _coord, st.floats(-0.3, 0.3))
_vel = st.tuples(_speed, _speed, st.floats(-0.2, 0.2))


@settings(max_examples=400, deadline=None)
@given(st.integers(2, 6).flatmap(lambda n: st.tuples(
    st.lists(_row, min_size=n, max_size=n), st.lists(_vel, min_size=n, max_size=n),
    st.lists(st.floats(0.2, 0.8), min_size=n, max_size=n),
    st.lists(st.one_of(st.none(), _vel), min_size=n, max_size=n))),
    st.one_of(st.none(), st.tuples(_row, _vel)), st.floats(0.2, 0.8), st.booleans())
def test_a_surely_clear_fleet_is_one_the_exact_rule_holds_nobody_in(fleet, obstacle, threshold_m, a_nan):
    """The broad phase's promise, on random fleets (some rows non-finite, some vehicles holding
    with the motion they would resume with, per-vehicle obstacle thresholds): whenever
    ``surely_clear`` says clear, ``hold_needs`` finds no pair and no obstacle hold."""
    from coordination.safety import hold_needs, pairs_of, surely_clear

    pos, vel, limits = (list(map(list, fleet[0])), list(map(list, fleet[1])), fleet[2])
    resume = [None if r is None else list(r) for r in fleet[3]]
    if a_nan:
        pos[0][1] = math.nan
    ob_p, ob_v = (None, None) if obstacle is None else (list(obstacle[0]), list(obstacle[1]))
    clear = surely_clear(pos, vel, horizon_s=2.0, threshold_m=threshold_m, resume_enu_mps=resume,
                         obstacle_enu_m=ob_p, obstacle_vel_enu_mps=ob_v, obstacle_threshold_m=limits)
    if a_nan:
        assert not clear  # a row without telemetry is the exact rule's to judge
    if clear:
        n = len(pos)
        h = hold_needs(np.array(pos), np.array(vel), pairs_of(n), horizon_s=2.0, threshold_m=threshold_m,
                       holding=np.array([r is not None for r in resume]),
                       resume_enu_mps=np.array([v if r is None else r for r, v in zip(resume, vel)]),
                       obstacle_enu_m=None if ob_p is None else np.array(ob_p),
                       obstacle_vel_enu_mps=None if ob_v is None else np.array(ob_v),
                       obstacle_threshold_m=np.array(limits), obstacle_horizon_s=2.0)
        assert not h.need.any()


def test_surely_clear_clears_a_spread_fleet_and_not_one_pair_inside_its_bound():
    """Three vehicles 5 m apart at 0.5 m/s (reach 2 m in 2 s each way): clear; bring two within
    threshold + reach of each other: not clear, however they move (the bound, not the exact rule)."""
    from coordination.safety import surely_clear

    pos = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]]
    vel = [[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]
    assert surely_clear(pos, vel, horizon_s=2.0, threshold_m=0.5)
    assert surely_clear(pos, vel, horizon_s=2.0, threshold_m=0.5, obstacle_enu_m=[10.0, 10.0, 0.0],
                        obstacle_vel_enu_mps=[0.0, 0.0, 0.0], obstacle_threshold_m=[0.4, 0.4, 0.5])
    pos[1] = [2.4, 0.0, 0.0]  # |dv| 1 m/s, 2 s: the bound 2.4 - 2.0 = 0.4 < 0.5
    assert not surely_clear(pos, vel, horizon_s=2.0, threshold_m=0.5)
    vel[1] = [0.5, 0.0, 0.0]  # flying together: the exact rule clears it, the bound does not need to
    assert surely_clear(pos, vel, horizon_s=2.0, threshold_m=0.5)
    assert not surely_clear(pos, vel, horizon_s=2.0, threshold_m=0.5, obstacle_enu_m=[0.0, 1.0, 0.0],
                            obstacle_vel_enu_mps=[0.0, 0.0, 0.0], obstacle_threshold_m=[0.4, 0.4, 0.4])


_part = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 12), st.integers(1, 9), st.lists(_part, min_size=3, max_size=3), st.floats(-1e6, 1e6))
def test_the_closest_distance_is_norms_to_the_bit(rows, cols, odd, scale):
    """``_closest_m`` (the uncertain-obstacle hold's inner loop) returns what
    ``np.linalg.norm(places - to, axis=-1).min()`` does, bit for bit, with one odd entry (NaN,
    infinite, subnormal, huge) among them: the hold's verdicts do not move with the speed-up."""
    from coordination.safety import _closest_m

    rng = np.random.default_rng(rows * 10 + cols)
    places, mine = rng.normal(size=(rows, cols, 3)) * scale, rng.normal(size=(rows, 1, 3))
    places[rows // 2, cols // 2] = odd
    with np.errstate(all="ignore"):  # a huge entry overflows both alike
        for to in (mine, mine[0, 0][None, None, :]):  # each tau's place flying on; where it stands
            want, got = float(np.linalg.norm(places - to, axis=-1).min()), _closest_m(places, to)
            assert got == want or (math.isnan(got) and math.isnan(want)), (got, want)

"""The ground station's decision on its own (coordination.station_core.StationCore): hand-made
snapshots of the paper 7.2 fleet, no sockets, no clock. Flown end to end in the networked tests
(test_network.py, test_fault_safety.py, test_lockstep.py: a lockstep run equals the simulator
to the bit)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from coordination.conflicts import conflicts_for
from coordination.mission import mission_from_dict
from coordination.station_core import OBSTACLE_EVERY, StationCore, StationSnapshot
from fleetlink.wire import StateMsg

pytestmark = pytest.mark.timeout(60)


@dataclass(frozen=True)
class Seen:
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray


@pytest.fixture()
def mission(mission_72_data):
    return mission_from_dict(mission_72_data)


def core_for(mission, watching=True):
    remote = [v.id for v in mission.vehicles if not v.virtual]
    return StationCore(mission, conflicts_for(mission), remote, watching=watching), remote


def on_plan(mission, remote, t_s, gamma=None):
    """Every agent on its plan at ``gamma`` (default: mission time), its vehicle where the plan says."""
    g = t_s if gamma is None else gamma
    states = {v: StateMsg(v, 0, t_s, g, 1.0, mission.vehicle(v).role) for v in remote}
    truth = {v: Seen(mission.vehicle(v).trajectory.position_enu_m(g)[0], mission.vehicle(v).trajectory.velocity_enu_mps(g)[0])
             for v in remote}
    return states, truth


def test_a_coordinated_fleet_flies_the_schedule_and_nobody_holds(mission):
    core, remote = core_for(mission)
    for k in range(0, 50):
        t = k * mission.dt_s
        states, truth = on_plan(mission, remote, t)
        d = core.step(StationSnapshot(k, t, t, states, truth))
        assert d.hold == () and d.proxies == () and d.events == ()
        assert d.pace.pace == pytest.approx(mission.pace.target(t))
        assert d.publish_obstacle is False  # no report yet, no estimate
    assert core.off_schedule == set()


def test_a_vehicle_whose_agent_is_down_gets_a_proxy_from_its_own_telemetry(mission):
    """robot2's agent is down: its state comes from where its vehicle is on its path (gamma 9.0
    while the fleet is at 10), once a tick; back up, the proxy stops."""
    core, remote = core_for(mission)
    t = 10.0
    states, truth = on_plan(mission, remote, t)
    spec = mission.vehicle("robot2")
    truth["robot2"] = Seen(spec.trajectory.position_enu_m(9.0)[0], np.zeros(3))
    d = core.step(StationSnapshot(500, t, t, states, truth, down=frozenset({"robot2"})))
    (vid, g, rate), = d.proxies
    assert vid == "robot2" and g == pytest.approx(9.0, abs=1e-3) and rate == pytest.approx(0.0, abs=1e-9)
    assert core.proxied_ticks["robot2"] == 1
    d = core.step(StationSnapshot(501, t + mission.dt_s, t, states, truth))
    assert d.proxies == () and "robot2" not in core.proxy_gamma


def test_a_vehicle_closing_on_a_parked_one_holds_and_is_released_once_clear(mission):
    """robot1 stands in robot2's way (robot2 driving straight at it, 0.6 m off, within the 2 s
    horizon): robot2 holds, with an event, and is told nothing more once the way is clear and
    SAFE_RELEASE_S has passed."""
    core, remote = core_for(mission)
    t = 10.0
    states, truth = on_plan(mission, remote, t)
    p1 = truth["robot1"].pos_enu_m
    truth["robot2"] = Seen(p1 + np.array([0.6, 0.0, 0.0]), np.array([-0.5, 0.0, 0.0]))
    truth["robot1"] = Seen(p1, np.zeros(3))
    d = core.step(StationSnapshot(500, t, t, states, truth))
    assert "robot2" in d.hold and d.new_holds == ("robot2",)
    assert [(kind, who) for kind, who, _ in d.events] == [("hold", "robot2")]
    states, truth = on_plan(mission, remote, t)  # the way clear again
    for j in range(1, 40):
        d = core.step(StationSnapshot(500 + j, t + j * mission.dt_s, t, states, truth))
        if "robot2" not in d.hold:
            break
    assert ("release", "robot2", None) in d.events
    assert j * mission.dt_s >= 0.5 - 1e-9  # SAFE_RELEASE_S
    assert core.safe_engagements == 1


def test_a_real_autopilot_whose_agent_is_gone_is_held_through_the_stations_link(mission):
    """robot2 is a real autopilot on the station's own link (``held_when_gone``): while its agent
    is gone the decision holds it, every tick, with one event; robot3, simulated, whose agent is
    gone too, is left to its own failsafe; the safe state is not engaged by it (nobody is in the
    way). Once robot2's agent is back, nothing more is commanded (the shell hands it back)."""
    remote = [v.id for v in mission.vehicles if not v.virtual]
    core = StationCore(mission, conflicts_for(mission), remote, watching=True, held_when_gone=frozenset({"robot2"}))
    t = 10.0
    states, truth = on_plan(mission, remote, t)
    gone = frozenset({"robot2", "robot3"})
    said = []
    for j in range(3):
        d = core.step(StationSnapshot(500 + j, t + j * mission.dt_s, t, states, truth, down=gone, gone=gone))
        assert d.command_hold == ("robot2",) and d.hold == () and d.new_holds == ()
        said += [(kind, who) for kind, who, _ in d.events]
    assert said == [("held", "robot2")]
    d = core.step(StationSnapshot(503, t + 3 * mission.dt_s, t, states, truth))
    assert d.command_hold == () and d.events == ()
    assert core.safe_engagements == 0
    # without the vehicles' own telemetry the station has no link to hold it with
    blind = StationCore(mission, conflicts_for(mission), remote, watching=False, held_when_gone=frozenset({"robot2"}))
    assert blind.step(StationSnapshot(500, t, t, states, None, down=gone, gone=gone)).command_hold == ()


def test_without_the_vehicles_own_telemetry_there_are_no_proxies_and_no_holds(mission):
    core, remote = core_for(mission, watching=False)
    states, _ = on_plan(mission, remote, 10.0)
    d = core.step(StationSnapshot(500, 10.0, 10.0, states, None, down=frozenset({"robot2"})))
    assert d.proxies == () and d.hold == ()


def test_the_obstacle_estimate_follows_trusted_reports_and_is_published_every_fifth_tick(mission):
    @dataclass(frozen=True)
    class Meas:
        t_s: float
        pos_enu_m: tuple
        vel_enu_mps: tuple

    core, remote = core_for(mission)
    path = mission.obstacle.trajectory
    published = []
    for k in range(1, 60):
        t = k * mission.dt_s
        states, truth = on_plan(mission, remote, t)
        rep = Meas(t, tuple(path.position_enu_m(t)[0]), tuple(path.velocity_enu_mps(t)[0]))
        d = core.step(StationSnapshot(k, t, t, states, truth, reports=((rep, t),)))
        published.append(d.publish_obstacle)
    assert d.estimate.s_s == pytest.approx(t, abs=0.05) and d.estimate.pace_o == pytest.approx(1.0, abs=0.02)
    assert [k for k, p in zip(range(1, 60), published) if p] == list(range(OBSTACLE_EVERY, 60, OBSTACLE_EVERY))


@dataclass(frozen=True)
class SeenAt:
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    t_s: float


def test_a_lost_vehicle_is_an_obstacle_to_the_others_where_it_may_be(mission):
    """robot1's autopilot and agent both silent from t = 10 s (a dead autopilot: its agent stops
    speaking for it): lost, with an event; robot2 driving at where robot1 was last seen holds,
    at a distance that grows with robot1's last speed for LOST_STOP_S; robot1 heard again:
    found, and nobody holds for it."""
    from coordination.station_core import LOST_STOP_S

    core, remote = core_for(mission)
    t = 10.0
    states, truth = on_plan(mission, remote, t)
    last = SeenAt(truth["robot1"].pos_enu_m, np.array([0.3, 0.0, 0.0]), t)
    del truth["robot1"]
    # robot2 1.6 m from where robot1 was, closing at 0.5 m/s: 0.6 m within the 2 s horizon, clear
    # of d_safe + margin (0.5 m) at first, inside it once robot1 may have gone 0.9 m
    truth["robot2"] = Seen(last.pos_enu_m + np.array([1.6, 0.0, 0.0]), np.array([-0.5, 0.0, 0.0]))
    snap = StationSnapshot(500, t, t, states, truth, down=frozenset({"robot1"}), last_seen={"robot1": last})
    d = core.step(snap)
    assert [(kind, who) for kind, who, _ in d.events][:1] == [("lost", "robot1")]
    assert "robot2" not in d.hold  # lost just now: robot1 cannot have gone far
    later = t + LOST_STOP_S
    d = core.step(StationSnapshot(500 + 150, later, later, states, truth, down=frozenset({"robot1"}),
                                  last_seen={"robot1": last}))
    assert core._lost_radius_m("robot1", later) == pytest.approx(0.3 * LOST_STOP_S)
    assert "robot2" in d.hold and "robot1 is lost" in dict((w, y) for k, w, y in d.events if k == "hold")["robot2"]
    assert core._lost_radius_m("robot1", later + 100.0) == pytest.approx(0.3 * LOST_STOP_S)  # stopped by then
    states, truth = on_plan(mission, remote, later)
    d = core.step(StationSnapshot(651, later + mission.dt_s, later, states, truth))
    assert ("found", "robot1", "its telemetry is back") in d.events and core.lost == {}


def test_a_restarted_station_holds_the_protected_until_it_hears_the_obstacle(mission):
    """A station restarted at 27 s (killed at 25 s, inside the avoidance) knows the obstacle only
    from its record: s = 23.6 s at pace 0.85 at t = 25 s. Until its sensor gives it a trusted
    report, the obstacle is wherever that lets it be by now (the lost-ground-station rule), so
    robot1, whose crossing is ahead, holds; the first trusted report ends it, and the hold is
    released SAFE_RELEASE_S later. A station that never went away does not hold on the same
    snapshot, and the pace starts where the record left it."""
    from coordination.avoidance import PaceState
    from coordination.station_core import SAFE_RELEASE_S

    @dataclass(frozen=True)
    class Meas:
        t_s: float
        pos_enu_m: tuple
        vel_enu_mps: tuple

    remote = [v.id for v in mission.vehicles if not v.virtual]
    last = (25.0, 23.6, 0.85)
    core = StationCore(mission, conflicts_for(mission), remote, watching=True, resumed=True,
                       last_known_obstacle=last, pace=PaceState(0.86, -0.01))
    fresh, _ = core_for(mission)
    assert core.pace == PaceState(0.86, -0.01)
    dt, k0 = mission.dt_s, 1350
    t = k0 * dt
    states, truth = on_plan(mission, remote, t, gamma=26.9)
    d = core.step(StationSnapshot(k0, t, 26.9, states, truth))
    assert "robot1" in d.hold and core.unsure_since_restart
    why = next(w for kind, who, w in d.events if (kind, who) == ("hold", "robot1"))
    assert why.startswith("restarted, the obstacle not heard yet")
    assert fresh.step(StationSnapshot(k0, t, 26.9, states, truth)).hold == ()
    path = mission.obstacle.trajectory
    s_now = 23.6 + 0.85 * (t - 25.0)
    rep = Meas(t, tuple(path.position_enu_m(s_now)[0]), tuple(0.85 * path.velocity_enu_mps(s_now)[0]))
    d = core.step(StationSnapshot(k0 + 1, t + dt, 26.9, states, truth, reports=((rep, t),)))
    assert not core.unsure_since_restart and d.estimate is not None
    assert d.estimate.s_s == pytest.approx(s_now, abs=0.05)
    ks = range(k0 + 2, k0 + 2 + int(round(SAFE_RELEASE_S / dt)) + 2)
    released = [k for k in ks if "robot1" not in core.step(StationSnapshot(k, k * dt, 26.9, states, truth)).hold]
    # last needed at k0, the tick before the report: released SAFE_RELEASE_S after it, to the tick
    assert released and released[0] == k0 + int(round(SAFE_RELEASE_S / dt))


def test_the_fleet_watch_says_who_left_during_the_mission_not_at_its_end(mission):
    """The shell's view of liveliness: a process that goes in the mission is a fleet event; one
    that goes from the last tick but one (it did the last tick, and the station's clock may not
    have that tick's grant yet) is the mission's end, so a lockstep run's events are the same on
    any machine (the obstacle "left" at 80.0 s in one run and 79.98 s in another, before)."""
    from fleetlink.transport import MemoryBus, MemoryTransport
    from fleetlink.wire import Keys
    from ground_station.fleet import FleetEvents, FleetWatch

    keys, now = Keys("pk", "t"), [-np.inf]  # before the epoch
    with MemoryTransport(MemoryBus()) as link:
        events = FleetEvents(lambda: now[0])
        watch = FleetWatch(mission, link, keys, ["robot1", "robot2", "robot3"], lambda: now[0], events)
        tokens = {who: link.declare_token(keys.alive(who)) for who in ("robot1", "robot2", "robot3")}
        now[0] = 12.0
        tokens["robot2"].undeclare()
        now[0] = mission.duration_s - mission.dt_s
        tokens["robot1"].undeclare()
        now[0] = mission.duration_s
        tokens["robot3"].undeclare()
        watch.close()
    said = [(e["event"], e["who"], e["t_s"]) for e in events]
    assert said == [("joined", v, None) for v in ("robot1", "robot2", "robot3")] + [("left", "robot2", 12.0)]
    assert watch.gone("robot1") and watch.gone("robot3")  # gone all the same, for what is decided on it


@pytest.mark.parametrize("spoofed", [False, True])
def test_the_safe_states_broad_phase_changes_no_decision(mission, monkeypatch, spoofed):
    """The paper-7.2 fleet through 40 s of its mission with the obstacle reported every tick, and
    now and then a vehicle pushed into a neighbour's or the obstacle's way: the same decisions,
    tick by tick, with the broad phase (``surely_clear``) and without it (the exact rule only).
    ``spoofed``: a report 5 m off now and then makes the sensor suspect (its cautious holds too)."""
    import coordination.station_core as sc

    @dataclass(frozen=True)
    class Meas:
        t_s: float
        pos_enu_m: tuple
        vel_enu_mps: tuple

    def run(broad_up_to):
        monkeypatch.setattr(sc, "BROAD_UP_TO", broad_up_to)
        core, remote = core_for(mission)
        rng = np.random.default_rng(3)
        path, out = mission.obstacle.trajectory, []
        for k in range(1, 2000):
            t = k * mission.dt_s
            states, truth = on_plan(mission, remote, t)
            if k % 97 < 20:  # a vehicle driven at another, or at the obstacle, for 20 ticks
                me, target = remote[(k // 97) % 3], (path.position_enu_m(t)[0] if k // 97 % 2 else
                                                   truth[remote[(k // 97 + 1) % 3]].pos_enu_m)
                towards = target - truth[me].pos_enu_m
                truth[me] = Seen(target - towards / np.linalg.norm(towards) * rng.uniform(0.3, 1.5),
                                 towards / np.linalg.norm(towards) * 0.5)
            rep = Meas(t, tuple(path.position_enu_m(t)[0]), tuple(path.velocity_enu_mps(t)[0]))
            if spoofed and k % 700 == 300:
                rep = Meas(t, tuple(path.position_enu_m(t)[0] + [5.0, 0.0, 0.0]), rep.vel_enu_mps)
            d = core.step(StationSnapshot(k, t, t, states, truth, reports=((rep, t),)))
            out.append((d.hold, d.new_holds, d.events, d.command_hold, d.pace))
        assert spoofed == any(kind == "sensor_suspect" for _, _, events, _, _ in out for kind, _, _ in events)
        return out, core.safe_engagements

    broad, exact = run(8), run(0)
    assert broad[1] > 10  # the pushes do make vehicles hold
    assert broad == exact


# --- an agent's word against its vehicle's truth (docs/law.md, disputed states) -------------------

def _lying_fleet(mission, remote, t_s, lie_s, liar="robot2"):
    """The fleet on its plan at mission time, ``liar``'s agent saying it is ``lie_s`` further along."""
    states, truth = on_plan(mission, remote, t_s)
    m = states[liar]
    states[liar] = StateMsg(liar, m.seq, m.t_s, m.gamma + lie_s, m.gamma_dot, m.role)
    return states, truth


def _fly(core, mission, remote, ticks, lie_s, down=lambda k: frozenset()) -> list:
    """The core stepped over ``ticks`` with robot2 lying ``lie_s(k)`` (a number: always that),
    robot2 down where ``down(k)`` says: its events as ``(kind, who, t_s)``."""
    events = []
    for k in ticks:
        t = k * mission.dt_s
        states, truth = _lying_fleet(mission, remote, t, lie_s(k) if callable(lie_s) else lie_s)
        events += [(e[0], e[1], round(t, 2)) for e in core.step(StationSnapshot(k, t, t, states, truth,
                                                                                down=down(k))).events]
    return events


@pytest.mark.parametrize("lie_s", [1.0, -1.0])
def test_an_agent_whose_word_is_not_where_its_vehicle_is_is_disputed_after_dispute_after_s(mission, lie_s):
    core, remote = core_for(mission)
    dt, sf = mission.dt_s, mission.safety
    events, first = [], None
    for k in range(500, 700):
        t = k * dt
        states, truth = _lying_fleet(mission, remote, t, lie_s)
        d = core.step(StationSnapshot(k, t, t, states, truth))
        events += [(e[0], e[1]) for e in d.events]
        if d.overrides and first is None:
            first = t
            (vid, g, rate), = d.proxies  # the fleet is told its measured gamma, over its agent's word
            assert (vid, d.overrides) == ("robot2", ("robot2",))
            assert g == pytest.approx(t, abs=2e-3) and rate == pytest.approx(1.0, abs=1e-3)
    # first out of tolerance at the first look (tick 500), disputed dispute_after_s later
    assert first == pytest.approx(500 * dt + sf.dispute_after_s, abs=1e-9)
    assert events == [("state_disputed", "robot2")]
    (span,) = core.dispute_summary()["robot2"]
    assert span["gap_s"] == pytest.approx(lie_s, abs=2e-3) and span["until_s"] is None


def test_a_disputed_agents_conflicts_are_decided_on_its_measured_gamma(mission):
    """robot2 says it is 3 s ahead of the fleet: on its word it is off the fleet's schedule;
    disputed, its own vehicle puts it on the schedule, and nothing is decided on its word."""
    core, remote = core_for(mission)
    _fly(core, mission, remote, range(500, 620), 3.0)
    assert core.disputed and core.off_schedule == set()


def test_the_dispute_ends_when_the_word_agrees_again_for_as_long(mission):
    core, remote = core_for(mission)
    events = _fly(core, mission, remote, range(500, 900), lambda k: 1.0 if k < 700 else 0.0)
    # off from 10 s, disputed at 12 s (dispute_after_s 2 s); agrees from 14 s, for 2 s
    assert events == [("state_disputed", "robot2", 12.0), ("state_agreed", "robot2", 16.0)]
    (span,) = core.dispute_summary()["robot2"]
    assert (span["from_s"], span["until_s"]) == (12.0, 16.0)


def test_tracking_and_ages_within_the_tolerance_are_no_dispute(mission):
    """A vehicle 0.4 s of its path behind its agent's word (0.09 m: twice the simulated robots'
    worst tracking error), its telemetry 0.3 s old and its agent's state 0.4 s old: no dispute."""
    core, remote = core_for(mission)
    dt = mission.dt_s
    for k in range(500, 800):
        t = k * dt
        states, _ = on_plan(mission, remote, t - 0.4)  # carried on to now at rate 1
        _, truth = on_plan(mission, remote, t - 0.3 - 0.4)  # 0.4 s behind, seen 0.3 s ago
        truth = {v: SeenAt(s.pos_enu_m, s.vel_enu_mps, t - 0.3) for v, s in truth.items()}
        d = core.step(StationSnapshot(k, t, t, states, truth))
        assert d.overrides == () and not [e for e in d.events if e[0] == "state_disputed"]


def test_an_agent_down_or_silent_is_not_disputed_and_a_dispute_ends_with_it(mission):
    core, remote = core_for(mission)
    _fly(core, mission, remote, range(500, 650), 1.0)
    assert "robot2" in core.disputed
    events = _fly(core, mission, remote, [650], 1.0, down=lambda k: frozenset({"robot2"}))
    assert "robot2" not in core.disputed and ("state_agreed", "robot2", 13.0) in events


def test_a_vehicle_back_from_a_long_outage_settles_before_its_word_is_weighed(mission):
    """robot2's agent down for 16 s (a pause), back with its word 0.6 s off its vehicle (a rejoin's
    transient): no dispute while it settles (docs/law.md, disputed states), a dispute after."""
    core, remote = core_for(mission)
    events = _fly(core, mission, remote, range(500, 2000), 0.6,
                  down=lambda k: frozenset({"robot2"}) if 650 <= k < 1300 else frozenset())
    disputed = [e for e in events if e[0] == "state_disputed"]
    # weighed from 10 s (and disputed at 12 s), down from 13 s to 26 s: settled 10.5 s after its
    # last down tick (36.48 s), first out of tolerance at the look at 36.6 s, disputed 2 s later
    assert disputed == [("state_disputed", "robot2", 12.0), ("state_disputed", "robot2", 38.6)], events
    assert ("state_agreed", "robot2", 13.0) in events

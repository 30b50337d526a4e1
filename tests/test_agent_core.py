"""The agent core's batched law step against one law step per agent."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from coordination.agent_core import AgentCore, step_agents
from coordination import law
from coordination.mission import mission_from_dict

from .conftest import minimal_mission

pytestmark = pytest.mark.timeout(60)


def test_one_vectorised_step_for_a_process_equals_one_step_per_agent():
    data = minimal_mission()
    data["vehicles"].append({"id": "c", "role": "follower",
                             "trajectory": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.15, "phase_rad": 1.0}})
    data["bounds"]["gamma_ddot_max"] = 0.05  # so that the bounds and the anti-wind-up act
    mission = mission_from_dict(data)
    rng = np.random.default_rng(7)
    batched = [AgentCore(mission, v) for v in mission.ids]
    single = copy.deepcopy(batched)
    saturated = 0
    for k in range(200):
        t = k * mission.dt_s
        gammas = {c.id: float(c.state.gamma[0]) for c in single}
        dis = [sum(gammas[c.id] - gammas[j] for j in c.neighbours) + rng.normal(0, 0.3) for c in single]
        pace = 0.85 if t > 1.0 else None if t > 0.5 else 1.0  # a step, and a stale spell before it
        recs = [c.begin(k, t, {}, pace)[0] for c in batched]
        step_agents(batched, dis)
        for c, d in zip(single, dis):
            rec, _ = c.begin(k, t, {}, pace)
            res = law.step(c.state, np.array([d]), c.pace.pace, mission.gains, mission.bounds, mission.dt_s)
            c.finish(res.state, float(res.gamma_ddot[0]))
        for a, b in zip(batched, single):
            assert a.state.gamma[0] == b.state.gamma[0] and a.state.chi_i[0] == b.state.chi_i[0]  # bit for bit
            assert a.gdd == b.gdd and np.array_equal(a.pos, b.pos)
        assert len(recs) == 3
        saturated += sum(abs(c.gdd) == pytest.approx(0.05) for c in batched)
    assert saturated > 0  # the comparison covered the clipped (and anti-wind-up) branch too


def test_agents_of_one_process_hand_their_states_over_with_the_same_checks_and_faults():
    from agent.process import AgentHost
    from fleetlink import wire
    from fleetlink.transport import MemoryBus, MemoryTransport
    from fleetlink.runtime import MissionClock

    data = minimal_mission()
    data["vehicles"].append({"id": "c", "role": "follower",
                             "trajectory": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.15, "phase_rad": 1.0}})
    data["network"] = {"topology": "all_to_all", "faults": {"default": {"loss": {"model": "bernoulli", "p": 0.3}}}}
    mission = mission_from_dict(data)
    now = {"t": 0.0}
    clock = MissionClock(0.0, 1.0, monotonic=lambda: now["t"], sleep=lambda s: None)
    keys = wire.Keys("pk", mission.name)
    bus = MemoryBus()
    with MemoryTransport(bus) as tr:
        packed = AgentHost(mission, ["a", "b"], tr, keys, clock, None)  # one process, two agents
        alone = AgentHost(mission, ["c"], tr, keys, clock, None)  # another process
        # a and b do not subscribe to each other through the link; c subscribes to both
        subscribers = {key: len(entries) for key, entries in bus.exact.items()}
        assert subscribers[keys.state("a")] == 1 and subscribers[keys.state("b")] == 1
        for k in range(400):
            now["t"] = k * mission.dt_s
            tr.publish(keys.pace, wire.encode_pace(wire.PaceMsg(k, now["t"], 1.0, 0.0)))
            packed.step(k, now["t"])
            alone.step(k, now["t"])
        # a malformed hand-over is refused like a malformed sample, and moves nothing
        before = float(packed.cores["b"].state.gamma[0])
        packed.inboxes["b"].deliver("a", keys.state("a"), b"\x00garbage")
        assert float(packed.cores["b"].state.gamma[0]) == before
        counters = {**packed.inboxes["b"].counters(), **alone.inboxes["c"].counters()}
        packed.close()
        alone.close()
    for link in ("a->b", "a->c"):  # direct or through the link: same counting, same fault model
        c = counters[link]
        assert c["received"] >= 400 and 0.2 < c["dropped"] / c["received"] < 0.4, (link, c)
    assert counters["a->b"]["rejected_total"] == 1


def test_a_frozen_process_skips_ahead_instead_of_replaying_ticks():
    """A paused container hosting a whole neighbourhood wakes behind schedule: it jumps to the
    current tick, publishes nothing for the ticks it slept through, finds no fresh neighbour
    (they were all frozen with it) and after freshness_s resumes where its vehicles are: here
    its own models, which froze with it, so gamma goes on from where it stopped, not from where
    its rate would have carried it (a target that far ahead is a chord through the fleet)."""
    from agent.process import AgentHost, frozen_s
    from fleetlink import wire
    from fleetlink.transport import MemoryBus, MemoryTransport
    from fleetlink.runtime import MissionClock

    mission = mission_from_dict(minimal_mission(duration_s=6))
    dt = mission.dt_s
    now = {"t": 0.0, "frozen": False}

    def sleep(s):  # the freeze: once, 3 s of mission time pass during one sleep
        now["t"] += s
        if now["t"] >= 2.0 and not now["frozen"]:
            now["frozen"] = True
            now["t"] += 3.0

    clock = MissionClock(0.0, 1.0, monotonic=lambda: now["t"], sleep=sleep)
    keys = wire.Keys("pk", mission.name)
    published = []
    with MemoryTransport(MemoryBus()) as tr:
        tr.subscribe(keys.state("a"), lambda key, payload: published.append(wire.decode_state(payload).seq))
        host = AgentHost(mission, ["a", "b"], tr, keys, clock, None)
        host.run(int(round(mission.duration_s / dt)))
        host.close()
    assert 3.0 > frozen_s(mission)
    assert host.stats.skipped == pytest.approx(3.0 / dt, abs=1)
    gaps = np.diff(published)
    silent = (3.0 + mission.network.freshness_s) / dt  # asleep, then waiting for a neighbour
    assert gaps.max() == pytest.approx(silent, abs=2) and np.count_nonzero(gaps > 1) == 1  # one jump, no burst
    # pace 1 all along: gamma is mission time less the freeze and the wait for a neighbour, for
    # both agents alike (they still agree)
    for core in host.cores.values():
        assert core.state.gamma[0] == pytest.approx(mission.duration_s + dt - silent * dt + dt, abs=0.05)
    a, b = host.cores["a"], host.cores["b"]
    assert a.state.gamma[0] == pytest.approx(b.state.gamma[0], abs=1e-9)


def test_a_frozen_agent_takes_gamma_up_from_a_neighbour_that_kept_going():
    from agent.process import AgentHost
    from fleetlink import wire
    from fleetlink.transport import MemoryBus, MemoryTransport
    from fleetlink.runtime import MissionClock

    data = minimal_mission(duration_s=10)
    data["pace"] = {"schedule": [{"t_s": 0, "pace": 1.0}, {"t_s": 2.5, "pace": 0.85}]}
    mission = mission_from_dict(data)
    dt = mission.dt_s
    now = {"t": 0.0}
    clock = MissionClock(0.0, 1.0, monotonic=lambda: now["t"], sleep=lambda s: None)
    keys = wire.Keys("pk", mission.name)
    bus = MemoryBus()
    with MemoryTransport(bus) as tr_a, MemoryTransport(bus) as tr_b, MemoryTransport(bus) as tr_gs:
        leader, follower = AgentHost(mission, ["a"], tr_a, keys, clock, None), AgentHost(mission, ["b"], tr_b, keys, clock, None)

        def tick(k, hosts):
            now["t"] = k * dt
            tr_gs.publish(keys.pace, wire.encode_pace(wire.PaceMsg(k, k * dt, mission.pace.target(k * dt), 0.0)))
            for h in hosts:
                h.step(k, k * dt)

        for k in range(100):
            tick(k, [leader, follower])
        for k in range(100, 300):  # b frozen for 4 s while the pace drops from 1 to 0.85
            tick(k, [leader])
        now["t"] = 300 * dt
        assert follower.skip_ahead(100, now["t"] - 100 * dt) == 300
        tick(300, [leader, follower])
        a, b = leader.cores["a"], follower.cores["b"]
        assert b.joined and b.rejoined_at_s == pytest.approx(300 * dt)
        # it lands where its neighbour is, not where its own rate would have carried it
        assert abs(b.state.gamma[0] - a.state.gamma[0]) < 0.02
        assert abs((2.0 + 4.0 * 1.0) - b.state.gamma[0]) > 0.3
        leader.close()
        follower.close()


def test_without_mavlink_a_restarted_agent_finds_its_vehicle_where_it_was_left(tmp_path):
    """--no-mavlink: the agent simulates its own vehicle; restarted, it takes its vehicle up where
    the dead incarnation last recorded it (parked, lagging), not at the start of its path or at
    the fleet's place."""
    from agent.process import AgentHost
    from fleetlink import wire
    from fleetlink.runtime import MissionClock
    from records.run_dir import AGENT_COLUMNS, last_recorded_position
    from fleetlink.transport import MemoryBus, MemoryTransport

    mission = mission_from_dict(minimal_mission(duration_s=20))
    parts = tmp_path / "parts"
    parts.mkdir()
    spec = mission.vehicle("b")
    left = spec.trajectory.position_enu_m(4.0)[0]  # b's vehicle stopped at gamma = 4 s
    row = {c: "0" for c in AGENT_COLUMNS} | {"vehicle": "b", "role": "follower", "x_m": str(left[0]),
                                            "y_m": str(left[1]), "z_m": str(left[2])}
    (parts / "agent-b-0.csv").write_text(",".join(AGENT_COLUMNS) + "\n" + ",".join(row[c] for c in AGENT_COLUMNS)
                                         + "\n12,0.24,b,foll\n")  # and half a row, as a kill leaves it
    assert last_recorded_position(parts, "b", 1) == pytest.approx(tuple(left))
    assert last_recorded_position(parts, "b", 0) is None
    keys = wire.Keys("pk", mission.name)
    clock = MissionClock(0.0, 1.0, monotonic=lambda: 10.0)
    with MemoryTransport(MemoryBus()) as tr:
        host = AgentHost(mission, ["b"], tr, keys, clock, tmp_path, rejoin=True, incarnation=1)
        core = host.cores["b"]
        fleet = {"a": wire.StateMsg("a", 500, 10.0, 10.0, 1.0, "leader")}  # the fleet at gamma 10 s
        where = host._left_at.get("b")
        assert core.take_up(10.0, fleet, where)
        host.close()
    assert core.state.gamma[0] == pytest.approx(4.0, abs=0.05) and core.rejoin_lag_s == pytest.approx(6.0, abs=0.05)
    np.testing.assert_allclose(core.pos[0], left, atol=1e-9)


def test_the_safe_state_stops_the_vehicle_where_it_is_not_at_its_target(mission_72_data):
    """A vehicle 0.9 m behind its target (just after a rejoin) told to hold stops where it is,
    plus its braking distance, still: driving on to the frozen target took it 0.6 m closer to
    the vehicle it held for (0.32 m of separation seen, d_safe 0.4 m)."""
    from coordination.agent_core import AgentCore
    from coordination.mission import mission_from_dict

    core = AgentCore(mission_from_dict(mission_72_data), "robot1")
    target, _ = core.setpoint()
    pos = target - np.array([0.9, 0.0, 0.0])
    vel = np.array([0.2, 0.0, 0.0])
    core.set_hold(True, pos, vel)
    where, still = core.setpoint()
    braking = 0.2 / (2 * 0.5)  # its speed over twice its max_accel_mps2, along its velocity
    np.testing.assert_allclose(where, pos + vel * braking, atol=1e-12)
    np.testing.assert_allclose(still, 0.0)
    core.set_hold(True, pos + 1.0, vel)  # already holding: the stop point does not move
    np.testing.assert_allclose(core.setpoint()[0], pos + vel * braking, atol=1e-12)
    core.set_hold(False)
    np.testing.assert_allclose(core.setpoint()[0], target, atol=1e-9)  # out of it: the plan again


def _run_on_a_slow_clock(extra_s, work_s=lambda t: 0.0):
    """A realtime two-agent host whose sleeps take ``extra_s(t)`` longer than asked and whose every
    look at the clock costs ``work_s(t)`` (its work); the published (seq, gamma_dot) of agent a
    and the host."""
    from agent.process import AgentHost
    from fleetlink import wire
    from fleetlink.runtime import MissionClock
    from fleetlink.transport import MemoryBus, MemoryTransport

    mission = mission_from_dict(minimal_mission(duration_s=4))
    now = {"t": 0.0}

    def sleep(s):
        now["t"] += s + extra_s(now["t"])

    def monotonic():
        now["t"] += work_s(now["t"])
        return now["t"]

    clock = MissionClock(0.0, 1.0, monotonic=monotonic, sleep=sleep)
    keys = wire.Keys("pk", mission.name)
    gdots = []
    with MemoryTransport(MemoryBus()) as tr:
        tr.subscribe(keys.state("a"), lambda key, payload: gdots.append(
            (wire.decode_state(payload).seq, wire.decode_state(payload).gamma_dot)))
        host = AgentHost(mission, ["a", "b"], tr, keys, clock, None)
        host.run(int(round(mission.duration_s / mission.dt_s)))
        host.close()
    return mission, gdots, host


def test_a_realtime_agent_catching_up_after_a_hiccup_has_not_fallen_behind():
    """One sleep 5 ticks long at t = 2 s: the late ticks run back to back and the agent catches
    up; not counted as falling behind, nobody held, nothing skipped."""
    from fleetlink.runtime import frozen_s

    state = {"done": False}

    def extra(t):
        if t >= 2.0 and not state["done"]:
            state["done"] = True
            return 0.1
        return 0.0

    mission, gdots, host = _run_on_a_slow_clock(extra)
    assert 0.1 < frozen_s(mission)
    assert host.stats.behind == 0 and host.stats.skipped == 0
    assert all(gd > 0 for _, gd in gdots)


def test_a_realtime_agent_falling_further_behind_is_counted_and_flies_on():
    """From t = 2 s to 2.3 s every look at the clock costs 12 ms (a process too slow for its
    20 ms ticks): once more than 2 ticks behind and still falling behind, its ticks are counted,
    in one episode, and its vehicles are not held (a hold costs the ramp out of it: at speed-up 4
    on this machine the holds took robot1 0.32 m from the obstacle, d_safe 0.4 m)."""
    from agent.process import BEHIND_TICKS

    mission, gdots, host = _run_on_a_slow_clock(lambda t: 0.0, lambda t: 0.012 if 2.0 <= t < 2.3 else 0.0)
    assert host.stats.behind > 0 and len(host.stats.behind_episodes) == 1
    assert 2.0 <= host.stats.behind_episodes[0]["t_s"] <= 2.3
    assert all(gd > 0 for _, gd in gdots)  # nobody held
    assert BEHIND_TICKS == 2 and host.stats.worst_lag_s > BEHIND_TICKS * mission.dt_s


def test_a_rover_flown_by_velocity_rolls_into_its_start_in_realtime_only():
    """Issue 22, the rover on ArduRover: waiting still at its start it circled (0.33 m off) and
    began by a U-turn. With ``rover_targets: velocity`` in realtime it waits where its path
    carried ROVER_LEAD_IN_S backwards begins, and from t = -ROVER_LEAD_IN_S its target moves
    along that stretch at its starting rate: at t = 0 on its start, at the plan's velocity. The
    other vehicle, and every vehicle in lockstep (no mission time before t = 0), wait still."""
    from agent.process import hold_vehicles
    from coordination.mission import ROVER_LEAD_IN_S

    class Client:
        def __init__(self):
            self.sent = []

        def poll(self):
            pass

        def send_setpoint(self, pos, vel):
            self.sent.append((np.asarray(pos, dtype=float), np.asarray(vel, dtype=float)))

    data = minimal_mission(clock={"mode": "realtime"})
    data["vehicles"][1]["mavlink"] = {"model": "ground", "rover_targets": "velocity"}
    m = mission_from_dict(data)
    path = m.vehicle("b").trajectory
    assert m.lead_in_s("b") == ROVER_LEAD_IN_S and m.lead_in_s("a") == 0.0
    for t, g, moving in [(-float("inf"), -ROVER_LEAD_IN_S, False), (-20.0, -ROVER_LEAD_IN_S, False),
                         (-6.0, -6.0, True), (-0.02, -0.02, True)]:
        a, b = Client(), Client()
        hold_vehicles(m, {"a": a, "b": b}, t)
        (pos, vel), = b.sent
        assert pos == pytest.approx(path.position_enu_m(g)[0], abs=1e-12)
        assert vel == pytest.approx(path.velocity_enu_mps(g)[0] if moving else np.zeros(3), abs=1e-12)
        assert a.sent[0][0] == pytest.approx(m.vehicle("a").trajectory.position_enu_m(0.0)[0])
        assert not a.sent[0][1].any()
    data["clock"] = {"mode": "lockstep"}
    assert mission_from_dict(data).lead_in_s("b") == 0.0

"""The agent core's batched law step against one law step per agent."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from agent.core import AgentCore, step_agents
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
    from pacekeeper import wire
    from pacekeeper.link import MemoryBus, MemoryTransport
    from pacekeeper.runtime import MissionClock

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

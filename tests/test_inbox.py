"""Receivers drop, count and never act on invalid traffic; faults are applied per directed link."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from coordination.agent_core import AgentCore
from coordination.faults import FaultSpec, LinkFault, LossSpec
from coordination.mission import mission_from_dict
from fleetlink import wire
from fleetlink.inbox import Inbox
from fleetlink.transport import MemoryBus, MemoryTransport, ZenohOptions, ZenohTransport, _intersects
from fleetlink.runtime import wait_for

from .conftest import minimal_mission

KEYS = wire.Keys("pk", "t")


def three_vehicle_mission():
    data = minimal_mission()
    data["vehicles"].append({"id": "c", "role": "follower", "trajectory": {"type": "hover", "position_m": [9, 9, 0]}})
    data["network"] = {"edges": [["a", "b"], ["b", "c"]]}
    return mission_from_dict(data)


def bad_traffic():
    """(key, payload, expected reason) put by an attacker or a broken node toward b's inbox from a."""
    good = lambda **o: wire.encode_state(wire.StateMsg(**{"id": "a", "seq": 10, "t_s": 0.0, "gamma": 5.0,
                                                           "gamma_dot": 1.0, "role": "leader", **o}))
    nan = msgpack.packb({"v": wire.SCHEMA, "type": "state", "id": "a", "seq": 11, "t": 0.0, "gamma": math.nan,
                         "gamma_dot": 1.0, "role": "leader"})
    return [
        (KEYS.state("a"), b"\x00\x01garbage\xff", "malformed"),
        (KEYS.state("a"), msgpack.packb({"v": 99, "type": "state"}), "schema"),
        (KEYS.state("a"), nan, "non_finite"),
        (KEYS.state("a"), good(id="zz", seq=12), "unknown_sender"),
        (KEYS.state("a"), good(id="c", seq=13), "not_neighbour"),
        (KEYS.state("a"), good(seq=1, gamma=-7.0), "old_seq"),  # after seq 10 was accepted
        ("pk/t/agent/*/state", good(seq=14, gamma=99.0), "wrong_key"),
    ]


def _exercise(publisher_transport, inbox, core, flush):
    """Accept one good message, then throw every kind of bad one; the law must not move."""
    pub = publisher_transport
    pub.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 10, 0.0, 0.5, 1.0, "leader")))
    flush(lambda: inbox.latest(0.0).get("a"))
    for key, payload, _ in bad_traffic():
        (pub.put if hasattr(pub, "put") and "*" in key else pub.publish)(key, payload)
    expected = {}
    for _, _, reason in bad_traffic():
        expected[reason] = expected.get(reason, 0) + 1
    flush(lambda: inbox.counters()["a->b"]["rejected_total"] >= len(bad_traffic()))
    counters = inbox.counters()["a->b"]
    assert counters["rejected"] == expected
    held = inbox.neighbours(0.0, 1.0)["a"]
    assert held.gamma == 0.5 and held.seq == 10
    before = core.state.gamma.copy()
    rec = core.tick(0, 0.0, inbox.neighbours(0.0, 1.0), None)
    assert rec.gamma == before[0]
    assert np.all(np.isfinite(core.state.gamma))


def test_memory_inbox_rejects_bad_traffic():
    mission = three_vehicle_mission()
    bus = MemoryBus()
    with MemoryTransport(bus) as tb, MemoryTransport(bus) as ta:
        inbox = Inbox(tb, KEYS, "b", ["a"], mission.ids, FaultSpec(), 0, lambda: 1e4)
        core = AgentCore(mission, "b")
        _exercise(ta, inbox, core, lambda pred: pred())
        inbox.close()


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_zenoh_inbox_rejects_bad_traffic(zenoh_endpoint):
    mission = three_vehicle_mission()
    opts = ZenohOptions(connect=(zenoh_endpoint,), insecure=True)
    with ZenohTransport(opts) as tb, ZenohTransport(opts) as ta:
        inbox = Inbox(tb, KEYS, "b", ["a"], mission.ids, FaultSpec(), 0, lambda: 1e4)
        core = AgentCore(mission, "b")
        import time

        time.sleep(0.5)  # let the subscription reach the router before the first put
        _exercise(ta, inbox, core, lambda pred: wait_for(pred, 10.0, "delivery"))
        inbox.close()


def test_fault_injection_on_receive_is_seeded_per_link():
    mission = three_vehicle_mission()
    spec = FaultSpec(LinkFault(LossSpec("bernoulli", 0.5)))
    results = []
    for _ in range(2):
        bus = MemoryBus()
        with MemoryTransport(bus) as tb:
            inbox = Inbox(tb, KEYS, "b", ["a", "c"], mission.ids, spec, 7, lambda: 1e4)
            for seq in range(400):
                for src in ("a", "c"):
                    tb.publish(KEYS.state(src), wire.encode_state(wire.StateMsg(src, seq, seq * 0.02, 0.0, 1.0, "follower")))
            c = inbox.counters()
            results.append((c["a->b"]["dropped"], c["c->b"]["dropped"]))
            inbox.close()
    assert results[0] == results[1]
    assert 150 < results[0][0] < 250 and 150 < results[0][1] < 250
    # each directed link has its own stream, fixed by the seed and the two names
    from fleetlink.inbox import link_rng

    assert not np.array_equal(link_rng(7, "a", "b").random(50), link_rng(7, "c", "b").random(50))
    assert not np.array_equal(link_rng(7, "a", "b").random(50), link_rng(7, "b", "a").random(50))


def test_delay_holds_messages_back():
    mission = three_vehicle_mission()
    from coordination.faults import DelaySpec

    spec = FaultSpec(LinkFault(delay=DelaySpec(0.1, 0.0)))
    bus = MemoryBus()
    with MemoryTransport(bus) as tb:
        inbox = Inbox(tb, KEYS, "b", ["a"], mission.ids, spec, 0, lambda: 1e4)
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 1, 1.0, 3.0, 1.0, "leader")))
        assert inbox.neighbours(1.05, 1.0) == {}
        assert inbox.neighbours(1.1, 1.0)["a"].gamma == 3.0
        inbox.close()


def test_what_is_sent_in_the_receivers_last_tick_is_not_the_missions():
    """What is sent in the receiver's last tick is read by no step, and comes before the receiver
    closes or not as the scheduler has it: neither kept nor counted, so a lockstep run's counters
    are the same on any machine (62,407 against 62,405 received beside CPU hogs, before)."""
    mission = three_vehicle_mission()
    bus = MemoryBus()
    with MemoryTransport(bus) as tb:
        inbox = Inbox(tb, KEYS, "b", ["a"], mission.ids, FaultSpec(), 0, lambda: 10.0, dt_s=0.02)
        inbox.last_tick = 500  # at 10 s
        # stamped, as states are, with the tick they are for: 499's is read at the last tick, 500's never
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 499, 10.0, 3.0, 1.0, "leader")))
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 500, 10.02, 3.02, 1.0, "leader")))
        assert inbox.neighbours(10.0, 0.5)["a"].seq == 499
        c = inbox.counters()["a->b"]
        assert (c["received"], c["delivered"], c["rejected_total"]) == (1, 1, 0)
        assert inbox.arrived(KEYS.state("a")) == 2  # what lockstep settles on still counts every arrival
        # a forged seq far beyond the last tick is refused and counted, as at any time
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 10**6, 10.0, 9.0, 1.0, "leader")))
        assert inbox.counters()["a->b"]["rejected"] == {"seq_ahead": 1}
        inbox.close()


def test_key_expression_intersection():
    assert _intersects("pk/m/agent/*/state", "pk/m/agent/a/state")
    assert _intersects("pk/m/agent/a/state", "pk/m/agent/*/state")
    assert _intersects("pk/m/**", "pk/m/agent/a/state")
    assert not _intersects("pk/m/agent/b/state", "pk/m/agent/a/state")


def test_stale_neighbours_leave_the_sum():
    mission = three_vehicle_mission()
    bus = MemoryBus()
    with MemoryTransport(bus) as tb:
        inbox = Inbox(tb, KEYS, "b", ["a", "c"], mission.ids, FaultSpec(), 0, lambda: 1e4)
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 1, 1.0, 1.0, 1.0, "leader")))
        tb.publish(KEYS.state("c"), wire.encode_state(wire.StateMsg("c", 1, 1.4, 1.4, 1.0, "follower")))
        assert set(inbox.neighbours(1.5, 0.5)) == {"a", "c"}
        assert set(inbox.neighbours(1.6, 0.5)) == {"c"}  # a's copy is 0.6 s old
        assert inbox.counters()["a->b"]["stale"] == 1
        assert set(inbox.latest(5.0)) == {"a", "c"}  # still there for rejoining
        inbox.close()


def test_a_proxy_stands_in_for_a_stale_neighbour_and_over_a_fresh_one_only_when_it_overrides():
    """The ground station's proxy of a: used while a's own word is stale; over a's fresh word only
    when it says so (a is disputed: its word is not where its vehicle is, docs/law.md)."""
    mission = three_vehicle_mission()
    bus = MemoryBus()
    with MemoryTransport(bus) as tb:
        inbox = Inbox(tb, KEYS, "b", ["a", "c"], mission.ids, FaultSpec(), 0, lambda: 1e4)
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 1, 1.0, 5.0, 1.0, "leader")))
        tb.publish(KEYS.proxy("a"), wire.encode_state(wire.StateMsg("a", 1, 1.0, 4.0, 1.0, "leader")))
        assert inbox.neighbours(1.1, 0.5)["a"].gamma == 5.0  # its own fresh word
        assert inbox.neighbours(1.6, 0.5) == {}  # both 0.6 s old
        tb.publish(KEYS.proxy("a"), wire.encode_state(wire.StateMsg("a", 2, 1.6, 4.6, 1.0, "leader")))
        assert inbox.neighbours(1.7, 0.5)["a"].gamma == 4.6 and inbox.proxied_ticks == 1  # stale: the proxy
        tb.publish(KEYS.state("a"), wire.encode_state(wire.StateMsg("a", 3, 1.8, 5.8, 1.0, "leader")))
        assert inbox.neighbours(1.8, 0.5)["a"].gamma == 5.8  # fresh again: its own word
        tb.publish(KEYS.proxy("a"), wire.encode_state(wire.StateMsg("a", 3, 1.8, 4.8, 1.0, "leader", True)))
        got = inbox.neighbours(1.8, 0.5)["a"]
        assert (got.gamma, got.overrides, inbox.overridden_ticks) == (4.8, True, 1)  # disputed: over its word
        inbox.close()


def test_memory_liveliness():
    bus = MemoryBus()
    events = []
    with MemoryTransport(bus) as ta, MemoryTransport(bus) as tb:
        tb.watch_alive("pk/t/alive/*", lambda key, alive: events.append((key, alive)))
        tok = ta.declare_token("pk/t/alive/a")
        tok.undeclare()
    assert events == [("pk/t/alive/a", True), ("pk/t/alive/a", False)]


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_zenoh_config_file_is_honoured(tmp_path, zenoh_endpoint):
    """--zenoh-config: a user's own JSON5 file (here: client mode, the router's endpoint)."""
    conf = tmp_path / "zenoh.json5"
    conf.write_text('{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                    % zenoh_endpoint)
    got = []
    with ZenohTransport(ZenohOptions(config_file=str(conf), insecure=True)) as a, \
            ZenohTransport(ZenohOptions(config_file=str(conf), insecure=True)) as b:
        b.subscribe("pk/t/x", lambda key, data: got.append(data))
        alive = []
        b.watch_alive("pk/t/alive/*", lambda key, ok: alive.append(ok))
        import time

        time.sleep(0.5)
        tok = a.declare_token("pk/t/alive/a")
        a.publish("pk/t/x", b"hello")
        wait_for(lambda: got and alive, 10.0, "delivery through the configured router")
        tok.undeclare()
        wait_for(lambda: False in alive, 10.0, "the token to go")
    assert got == [b"hello"]


def test_bad_zenoh_config_file_is_a_clear_error(tmp_path):
    from fleetlink.transport import LinkError

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(LinkError, match="cannot read zenoh config"):
        ZenohOptions(config_file=str(bad)).to_config()


def test_latest_value_until_a_time_is_the_one_owed_not_a_faster_senders_next():
    """Lockstep: the obstacle's report for tick k+1 may arrive before the ground station steps
    tick k; ``get(t)`` is the newest stamped no later than t, ``get()`` the newest of all."""
    from fleetlink.inbox import LatestValue

    bus = MemoryBus()
    with MemoryTransport(bus) as tb:
        sensor = LatestValue(tb, KEYS.sensor("o"), wire.decode_sensor, "sensor")
        for seq, t in ((1, 0.02), (2, 0.04)):
            tb.publish(KEYS.sensor("o"), wire.encode_sensor(wire.SensorMsg(seq, t, (t, 0.0, 0.0), (1.0, 0.0, 0.0))))
        assert sensor.get().seq == 2
        assert sensor.get(0.02).seq == 1 and sensor.get(0.04).seq == 2
        assert sensor.get(0.0) is None
        sensor.close()

"""Secure by default (docs/security.md): who may join the fleet link and what each may put.

Real Zenoh sessions over real TLS on loopback: a router with the fleet's access control, clients
with certificates from the fleet CA, and outsiders trying to get in or to write keys that are
not theirs, by exact key and by wildcard.
"""

from __future__ import annotations

import json
import time

import pytest

from fleetlink import wire
from fleetlink.security import (FleetPki, SecurityError, client_config, fleet_grants, insecurity, router_acl,
                                router_config, write_config)
from fleetlink.transport import LinkError, ZenohOptions, ZenohTransport
from pacekeeper.deploy.launcher import free_port

KEYS = wire.Keys("pk", "m")
NAMES = ["router", "ground_station", "obstacle", "agent-robot1", "agent-robot2"]


def _grants():
    return fleet_grants(KEYS, agents={"agent-robot1": ["robot1"], "agent-robot2": ["robot2"]},
                        virtual=["leader"], real=["robot1", "robot2"], obstacle="intruder")


@pytest.fixture
def fleet(tmp_path):
    """A router enforcing the fleet ACL on tls/127.0.0.1:<free port>, and a way to open clients."""
    pki = FleetPki(tmp_path / "pki")
    ids = pki.ensure(NAMES)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = write_config(tmp_path / "router.json5", router_config(ids["router"], [endpoint], router_acl(KEYS, _grants())))
    router = ZenohTransport(ZenohOptions(config_file=str(conf)))
    opened = []

    def client(name: str, config: dict | None = None) -> ZenohTransport:
        path = write_config(tmp_path / f"{name}-{len(opened)}.json5", config or client_config(ids[name], [endpoint]))
        t = ZenohTransport(ZenohOptions(config_file=str(path)))
        opened.append(t)
        return t

    client.endpoint, client.ids, client.tmp = endpoint, ids, tmp_path
    yield client
    for t in reversed(opened):
        t.close()
    router.close()


def _collect(t: ZenohTransport, keys: list[str]) -> list:
    got = []
    for k in keys:
        t.subscribe(k, lambda key, data: got.append((key, data)))
    return got


def _settle(pred=lambda: False, timeout_s: float = 1.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred():
        time.sleep(0.02)


# --- the refusal of open configs ---------------------------------------------------------------


def _conf(d: dict):
    import zenoh

    c = zenoh.Config()
    for k, v in d.items():
        c.insert_json5(k, json.dumps(v))
    return c


def test_configs_that_would_let_outsiders_in_are_refused(tmp_path):
    ids = FleetPki(tmp_path / "pki").ensure(["router", "agent-robot1"])
    assert any("plain TCP" in w or "without TLS" in w for w in insecurity(_conf({"mode": "peer"})))
    assert "listens without TLS on tcp/127.0.0.1:7447" in insecurity(
        _conf({"mode": "router", "listen/endpoints": ["tcp/127.0.0.1:7447"]}))
    server_only = {"mode": "router", "listen/endpoints": ["tls/127.0.0.1:7447"],
                   "transport/link/tls/root_ca_certificate": str(ids["router"].ca),
                   "transport/link/tls/listen_certificate": str(ids["router"].cert),
                   "transport/link/tls/listen_private_key": str(ids["router"].key),
                   "access_control": router_acl(KEYS, _grants())}
    assert any("server-only TLS" in w for w in insecurity(_conf(server_only)))
    assert any("without access control" in w for w in insecurity(
        _conf({**server_only, "transport/link/tls/enable_mtls": True, "access_control": {"enabled": False}})))
    assert any("scouting" in w for w in insecurity(_conf({"mode": "client", "scouting/multicast/enabled": True})))
    # ours are accepted
    assert insecurity(_conf(router_config(ids["router"], ["tls/127.0.0.1:7447"], router_acl(KEYS, _grants())))) == []
    assert insecurity(_conf(client_config(ids["agent-robot1"], ["tls/127.0.0.1:7447"]))) == []
    # and the transport refuses before opening anything, naming the file and the reason
    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    with pytest.raises(LinkError, match=r"refusing zenoh config .*plain.json5: listens without TLS"):
        ZenohOptions(config_file=str(plain)).to_config()
    ZenohOptions(config_file=str(plain), insecure=True).to_config()  # the user's explicit choice


def test_key_material_is_private_and_the_ca_key_is_never_written(tmp_path):
    pki = FleetPki(tmp_path / "pki")
    pki.ensure(["router", "agent-robot1"])
    files = {p.name: p.stat().st_mode & 0o777 for p in (tmp_path / "pki").iterdir()}
    assert (tmp_path / "pki").stat().st_mode & 0o777 == 0o700
    assert files["router.key"] == 0o600 and files["agent-robot1.key"] == 0o600
    assert not [n for n in files if n.startswith("ca") and n.endswith(".key")]
    # a later process cannot be issued a certificate without the CA's key: a clear error
    with pytest.raises(SecurityError, match="no certificate for agent-robot9"):
        FleetPki(tmp_path / "pki").ensure(["agent-robot9"])


# --- outsiders ------------------------------------------------------------------------------------


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_outsiders_are_refused(fleet, tmp_path):
    ca_only = client_config(fleet.ids["agent-robot1"], [fleet.endpoint])
    del ca_only["transport"]["link"]["tls"]["connect_certificate"]
    del ca_only["transport"]["link"]["tls"]["connect_private_key"]
    other = FleetPki(tmp_path / "other").ensure(["agent-robot1"])["agent-robot1"]  # another CA, same name
    foreign = client_config(other, [fleet.endpoint])
    trusting = client_config(fleet.ids["agent-robot1"], [fleet.endpoint])
    trusting["transport"]["link"]["tls"]["connect_certificate"] = str(other.cert)  # trusts ours, presents theirs
    trusting["transport"]["link"]["tls"]["connect_private_key"] = str(other.key)
    for name, conf in (("no client certificate", ca_only), ("another CA", foreign), ("a foreign certificate", trusting)):
        with pytest.raises(LinkError, match="cannot open a zenoh session"):
            fleet("agent-robot1", conf)
    # plain TCP to the TLS port: refused as well (the handshake never completes)
    plain = {"mode": "client", "connect": {"endpoints": [fleet.endpoint.replace("tls/", "tcp/")]},
             "scouting": {"multicast": {"enabled": False}}}
    path = write_config(tmp_path / "plain.json5", plain)
    with pytest.raises(LinkError, match="cannot open a zenoh session"):
        ZenohTransport(ZenohOptions(config_file=str(path), insecure=True)).close()


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_a_process_puts_only_its_own_keys_by_exact_key_or_wildcard(fleet):
    gs = fleet("ground_station")
    got = _collect(gs, [KEYS.state("robot1"), KEYS.state("robot2"), KEYS.pace, KEYS.obstacle("intruder"),
                        KEYS.proxy("robot1"), KEYS.safe, KEYS.epoch])
    alive = []
    gs.watch_alive(KEYS.alive_all, lambda key, ok: alive.append((key, ok)))
    robot2 = fleet("agent-robot2")
    _settle(timeout_s=0.5)
    for key in (KEYS.state("robot1"), KEYS.pace, KEYS.obstacle("intruder"), KEYS.proxy("robot1"), KEYS.safe,
                KEYS.epoch, f"{KEYS.root}/agent/*/state", f"{KEYS.root}/**", "pk/*/pace", "**"):
        robot2.put(key, b"forged")
    robot2.declare_token(KEYS.alive("robot1"))  # pretending robot1 is up
    robot2.put(KEYS.state("robot2"), b"own")  # its own key: delivered, and after the forgeries
    robot2.declare_token(KEYS.alive("robot2"))
    _settle(lambda: got and alive, 5.0)
    _settle(timeout_s=0.5)
    assert got == [(KEYS.state("robot2"), b"own")]
    assert alive == [(KEYS.alive("robot2"), True)]


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_the_ground_station_and_obstacle_put_theirs(fleet):
    robot1 = fleet("agent-robot1")
    got = _collect(robot1, [KEYS.pace, KEYS.obstacle("intruder"), KEYS.state("leader"), KEYS.sensor("intruder")])
    gs, obstacle = fleet("ground_station"), fleet("obstacle")
    _settle(timeout_s=0.5)
    gs.publish(KEYS.pace, b"p")
    gs.publish(KEYS.obstacle("intruder"), b"o")
    gs.publish(KEYS.state("leader"), b"l")
    obstacle.publish(KEYS.sensor("intruder"), b"s")
    obstacle.put(KEYS.pace, b"forged")
    _settle(lambda: len(got) >= 4, 5.0)
    _settle(timeout_s=0.3)
    assert sorted(d for _, d in got) == [b"l", b"o", b"p", b"s"]


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_user_and_password_instead_of_client_certificates(tmp_path):
    """The documented alternative: server-side TLS plus a password per process; subjects by user name."""
    ids = FleetPki(tmp_path / "pki").ensure(["router", "agent-robot2"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    dictionary = write_config(tmp_path / "users.txt", {})  # owner-only file, then its real content
    dictionary.write_text("agent-robot2:s3cret-robot2\nground_station:s3cret-gs\n")
    conf = router_config(ids["router"], [endpoint], router_acl(KEYS, _grants(), by="usernames"))
    conf["transport"]["link"]["tls"]["enable_mtls"] = False
    conf["transport"]["auth"] = {"usrpwd": {"dictionary_file": str(dictionary)}}
    router = ZenohTransport(ZenohOptions(config_file=str(write_config(tmp_path / "router.json5", conf))))
    opened = []
    try:
        def client(user: str, password: str) -> ZenohTransport:
            c = {"mode": "client", "connect": {"endpoints": [endpoint]},
                 "scouting": {"multicast": {"enabled": False}},
                 "transport": {"link": {"tls": {"root_ca_certificate": str(ids["router"].ca)}},
                               "auth": {"usrpwd": {"user": user, "password": password}}}}
            t = ZenohTransport(ZenohOptions(config_file=str(write_config(tmp_path / f"{user}{len(opened)}.json5", c))))
            opened.append(t)
            return t

        with pytest.raises(LinkError, match="cannot open a zenoh session"):
            client("agent-robot2", "guess")
        gs = client("ground_station", "s3cret-gs")
        got = _collect(gs, [KEYS.state("robot1"), KEYS.state("robot2")])
        robot2 = client("agent-robot2", "s3cret-robot2")
        _settle(timeout_s=0.5)
        robot2.put(KEYS.state("robot1"), b"forged")
        robot2.put(KEYS.state("robot2"), b"own")
        _settle(lambda: got, 5.0)
        _settle(timeout_s=0.3)
        assert got == [(KEYS.state("robot2"), b"own")]
    finally:
        for t in reversed(opened):
            t.close()
        router.close()


# --- a whole fleet under attack ---------------------------------------------------------------------


def _attack(run_dir, stop, report):
    """From the moment the mission starts: an outsider tries to join; then an insider holding
    robot2's stolen certificate forges others' keys, sends robot2's state with a far-future seq,
    10 MB payloads and a flood of garbage on its own key."""
    import msgpack

    epoch = run_dir / "parts" / "epoch.json"
    while not epoch.exists() and not stop.is_set():
        time.sleep(0.05)
    time.sleep(2.0)  # mission time ~8 s: the fleet is moving, the avoidance is ahead
    stolen = run_dir / "secrets" / "zenoh-agent-robot2.json5"
    conf = json.loads(stolen.read_text())
    outsider = json.loads(stolen.read_text())
    tls = outsider["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    try:
        ZenohTransport(ZenohOptions(config_file=str(write_config(run_dir / "outsider.json5", outsider)))).close()
        report["outsider"] = "joined"
    except LinkError:
        report["outsider"] = "refused"
    t = ZenohTransport(ZenohOptions(config_file=str(write_config(run_dir / "insider.json5", conf))))
    keys = report["keys"]
    try:
        forged = wire.encode_state(wire.StateMsg("robot1", 2**62, 1e6 - 1, 1e5, 2.0, "follower"))
        for _ in range(20):
            t.put(keys.state("robot1"), forged)
            t.put(f"{keys.root}/agent/*/state", forged)
            t.put(keys.pace, wire.encode_pace(wire.PaceMsg(2**62, 1e6 - 1, 0.0, 0.0)))
            t.put(keys.state("robot2"), wire.encode_state(wire.StateMsg("robot2", 2**62, 50.0, 60.0, 2.0, "follower")))
            time.sleep(0.05)
        for _ in range(14):  # 1-10 MB on its own key, within 7 s
            t.put(keys.state("robot2"), b"\xc4" + b"x" * (10 * 1024 * 1024))
            time.sleep(0.5)
        deadline = time.monotonic() + 0.5
        n = 0
        junk = msgpack.packb({"v": 1, "type": "state", "junk": "y" * 200})
        while time.monotonic() < deadline:
            t.put(keys.state("robot2"), junk)
            n += 1
        report["flood"] = n
    finally:
        t.close()


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_fleet_under_attack_keeps_its_course(tmp_path, mission_72_data):
    """The paper-7.2 mission over mutual TLS with its ACL, attacked from outside and from a
    stolen robot2 certificate: nobody gets in, no forgery moves gamma beyond the stated tolerance of
    the simulator's answer, and the run stays collision free."""
    import threading

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch
    from sim.simulator import Options, simulate

    mission = mission_from_dict(mission_72_data)
    out = tmp_path / "run"
    report = {"keys": wire.Keys("pk", mission.name)}
    stop = threading.Event()
    attacker = threading.Thread(target=_attack, args=(out, stop, report), daemon=True)
    attacker.start()
    try:
        net = Launch(mission, out, speedup=4.0, mavlink=False).run()
    finally:
        stop.set()
        attacker.join(timeout=30)
    sim = simulate(mission, Options(baseline=False)).summary
    assert report.get("outsider") == "refused"
    assert report.get("flood", 0) > 1000
    assert net["failed_processes"] == []
    assert net["collision_free"] and net["record"]["complete"]
    # the forged far-future seq locked nobody out: robot1 kept taking robot2's real states
    links = json.loads((out / "messages.json").read_text())["links"]
    r21 = links["robot2->robot1"]
    assert r21["delivered"] > 0.8 * r21["sent"]
    assert r21["rejected_by_reason"].get("future", 0) + r21["rejected_by_reason"].get("seq_ahead", 0) >= 20
    assert r21["rejected_by_reason"].get("oversized", 0) >= 10  # dropped undecoded
    assert r21["rejected_by_reason"].get("rate", 0) > 0  # the flood, accounted before decoding
    assert abs(net["max_coordination_error_s"] - sim["max_coordination_error_s"]) < 0.1
    for vid, d in sim["min_obstacle_distance_m"].items():
        assert net["min_obstacle_distance_m"][vid] == pytest.approx(d, abs=0.05)
    assert net["min_obstacle_distance_m"] and min(net["min_obstacle_distance_m"].values()) > mission.d_safe_m


def test_no_single_message_locks_a_sender_out_or_stalls_the_receiver():
    """A far-future seq or time, a 10 MB payload and a flood, on the sender's own key."""
    from coordination.faults import FaultSpec
    from fleetlink.inbox import RATE_BURST, Inbox
    from fleetlink.transport import MemoryBus, MemoryTransport

    bus = MemoryBus()
    tx, rx = MemoryTransport(bus), MemoryTransport(bus)
    now = [10.0]
    inbox = Inbox(rx, KEYS, "b", ["a"], ["a", "b"], FaultSpec(), 0, lambda: now[0], dt_s=0.02)
    state = lambda seq, t, g=1.0: wire.encode_state(wire.StateMsg("a", seq, t, g, 1.0, "follower"))  # noqa: E731
    tx.publish(KEYS.state("a"), state(2**62, 10.0, 99.0))  # far-future seq
    tx.publish(KEYS.state("a"), state(501, 1e6, 99.0))  # far-future time: would look fresh for ever
    start = time.perf_counter()
    tx.publish(KEYS.state("a"), b"\xc4" + b"x" * (10 * 1024 * 1024))
    assert time.perf_counter() - start < 0.05  # not decoded
    tx.publish(KEYS.state("a"), state(500, 10.0))  # the real sender, at the receiver's tick
    assert inbox.neighbours(10.0, 0.5)["a"].gamma == 1.0
    c = inbox.counters()["a->b"]["rejected"]
    assert c == {"seq_ahead": 1, "future": 1, "oversized": 1}
    for i in range(10_000):  # a flood at one instant: the burst is decoded, the rest counted only
        tx.publish(KEYS.state("a"), state(1000 + i, 10.0, 7.0))
    c = inbox.counters()["a->b"]
    assert c["rejected"]["rate"] >= 10_000 - RATE_BURST
    now[0] = 11.0  # a second later the real sender gets through again
    tx.publish(KEYS.state("a"), state(550, 11.0, 2.0))
    held = inbox.neighbours(11.0, 0.5)["a"]
    assert (held.seq, held.gamma) == (550, 2.0)

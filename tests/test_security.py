"""Secure by default (docs/security.md): who may join the fleet link and what each may put.

Real Zenoh sessions over real TLS on loopback: a router with the fleet's access control, clients
with certificates from the fleet CA, and outsiders trying to get in or to write keys that are
not theirs, by exact key and by wildcard.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path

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
    # what looks secure and is not: an ACL that allows by default, gossip (zenoh's default),
    # a client that would take any certificate of the CA as the router
    open_acl = router_config(ids["router"], ["tls/127.0.0.1:7447"], {"enabled": True, "default_permission": "allow"})
    assert any("allows by default" in w for w in insecurity(_conf(open_acl)))
    gossip = client_config(ids["agent-robot1"], ["tls/127.0.0.1:7447"])
    del gossip["scouting"]["gossip"]
    assert any("gossip" in w for w in insecurity(_conf(gossip)))
    any_name = client_config(ids["agent-robot1"], ["tls/127.0.0.1:7447"])
    any_name["transport"]["link"]["tls"]["verify_name_on_connect"] = False
    assert any("verify_name_on_connect" in w for w in insecurity(_conf(any_name)))
    # ours are accepted
    assert insecurity(_conf(router_config(ids["router"], ["tls/127.0.0.1:7447"], router_acl(KEYS, _grants())))) == []
    assert insecurity(_conf(client_config(ids["agent-robot1"], ["tls/127.0.0.1:7447"]))) == []
    # and the transport refuses before opening anything, naming the file and the reason
    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    with pytest.raises(LinkError, match=r"refusing zenoh config .*plain.json5: listens without TLS"):
        ZenohOptions(config_file=str(plain)).to_config()
    ZenohOptions(config_file=str(plain), insecure=True).to_config()  # the user's explicit choice


def test_a_router_given_unsafe_or_missing_config_is_a_bad_option(tmp_path, capsys):
    """A bad option is exit 2 (not 7, "did not start"), in the user's words, not zenoh's Rust
    source path."""
    from pacekeeper.cli import main

    assert main(["router", "--listen", "tcp/127.0.0.1:17447"]) == 2
    assert "refusing the zenoh options: listens without TLS" in capsys.readouterr().err
    assert main(["router", "--zenoh-config", str(tmp_path / "nope.json5")]) == 2
    err = capsys.readouterr().err
    assert "cannot read zenoh config" in err and "nope.json5" in err and ".rs:" not in err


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


def test_only_the_routers_certificate_can_serve(tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    ids = FleetPki(tmp_path / "pki", hosts=("router", "localhost")).ensure(["router", "agent-robot1"])

    def cert(name):
        return x509.load_pem_x509_certificate(ids[name].cert.read_bytes())

    def names(c):
        try:
            return c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        except x509.ExtensionNotFound:
            return []

    router, leaf = cert("router"), cert("agent-robot1")
    assert list(router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
        ExtendedKeyUsageOID.SERVER_AUTH]
    assert {str(n.value) for n in names(router)} == {"router", "localhost", "127.0.0.1"}
    assert list(leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [
        ExtendedKeyUsageOID.CLIENT_AUTH]
    assert list(names(leaf)) == []  # no name a client would verify a server by


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_a_rogue_router_with_a_stolen_process_key_gets_no_client(tmp_path):
    """An insider's key (robot3's agent) serving as the router with no ACL: the fleet's own
    client configs refuse the handshake, so no forged pace can reach them."""
    ids = FleetPki(tmp_path / "pki").ensure(NAMES + ["agent-robot3"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    rogue = router_config(ids["agent-robot3"], [endpoint], {"enabled": False})
    rogue_router = ZenohTransport(ZenohOptions(config_file=str(write_config(tmp_path / "rogue.json5", rogue)),
                                               insecure=True))  # the attacker's own choice: no gate
    try:
        for name in ("ground_station", "agent-robot1", "obstacle"):
            conf = write_config(tmp_path / f"{name}.json5", client_config(ids[name], [endpoint]))
            with pytest.raises(LinkError, match="cannot open a zenoh session"):
                ZenohTransport(ZenohOptions(config_file=str(conf))).close()
    finally:
        rogue_router.close()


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
                 "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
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


def _wait_for_the_mission(run_dir, stop) -> None:
    """Until the ground station has written the epoch (or the test stops the attacker)."""
    epoch = run_dir / "parts" / "epoch.json"
    while not epoch.exists() and not stop.is_set():
        time.sleep(0.05)


class _MissionTicks:
    """The mission's tick as the lockstep clock grants it, heard with the stolen certificate (an
    agent's may read the grants). The attacker acts in mission time: in lockstep the fleet runs
    as fast as the host allows, so an attack timed in real seconds lands at a mission time that
    depends on the machine, or after the mission is over."""

    def __init__(self, transport, keys, stop):
        self.tick, self._stop, self._cv = -10, stop, threading.Condition()
        self._sub = transport.subscribe(keys.clock_grant, self._on_grant)

    def _on_grant(self, key, payload):
        try:
            seq = wire.decode_grant(payload).seq
        except wire.WireError:
            return
        with self._cv:
            self.tick = max(self.tick, seq)
            self._cv.notify_all()

    def wait_for(self, tick: int, timeout_s: float = 60.0) -> None:
        """Until the clock has granted ``tick``; a clock that went quiet, or the test's stop, ends
        the wait (the test then finds the attack's mission times short of what it requires)."""
        with self._cv:
            self._cv.wait_for(lambda: self.tick >= tick or self._stop.is_set(), timeout_s)

    def close(self):
        self._sub.undeclare()


def _attack(run_dir, stop, report):
    """From mission time 8 s: an outsider tries to join; then an insider holding robot2's stolen
    certificate forges others' keys, sends robot2's state with a far-future seq, 10 MB payloads
    and a flood of garbage on its own key, each step a few ticks of mission time after the last,
    and reads the fleet's memory while the mission still has most of its time to go."""
    import msgpack

    _wait_for_the_mission(run_dir, stop)
    stolen = run_dir / "secrets" / "zenoh-agent-robot2.json5"
    conf = json.loads(stolen.read_text())
    outsider = json.loads(stolen.read_text())
    tls = outsider["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    t = ZenohTransport(ZenohOptions(config_file=str(write_config(run_dir / "insider.json5", conf))))
    keys, per_s = report["keys"], round(1.0 / report["dt_s"])
    ticks = _MissionTicks(t, keys, stop)
    try:
        ticks.wait_for(8 * per_s)  # the fleet is moving, the avoidance is ahead
        report["attack_from_s"] = ticks.tick / per_s
        try:
            ZenohTransport(ZenohOptions(config_file=str(write_config(run_dir / "outsider.json5", outsider)))).close()
            report["outsider"] = "joined"
        except LinkError:
            report["outsider"] = "refused"
        before = _fleet_rss_mb(run_dir)
        forged = wire.encode_state(wire.StateMsg("robot1", 2**62, 1e6 - 1, 1e5, 2.0, "follower"))
        for _ in range(20):
            t.put(keys.state("robot1"), forged)
            t.put(f"{keys.root}/agent/*/state", forged)
            t.put(keys.pace, wire.encode_pace(wire.PaceMsg(2**62, 1e6 - 1, 0.0, 0.0)))
            t.put(keys.state("robot2"), wire.encode_state(wire.StateMsg("robot2", 2**62, 50.0, 60.0, 2.0, "follower")))
            ticks.wait_for(ticks.tick + 1)
        for _ in range(14):  # 10 MB each on its own key, one per few ticks
            t.put(keys.state("robot2"), b"\xc4" + b"x" * (10 * 1024 * 1024))
            ticks.wait_for(ticks.tick + 3)
        deadline = time.monotonic() + 0.5
        n = 0
        junk = msgpack.packb({"v": wire.SCHEMA, "type": "state", "junk": "y" * 200})
        while time.monotonic() < deadline:
            t.put(keys.state("robot2"), junk)
            n += 1
        report["flood"] = n
        ticks.wait_for(ticks.tick + per_s // 2)  # every process has read what it was sent
        after = _fleet_rss_mb(run_dir)
        report["rss_growth_mb"] = {pid: after[pid] - mb for pid, mb in before.items() if pid in after}
        report["attack_over_s"] = ticks.tick / per_s
    finally:
        ticks.close()
        t.close()


def _fleet_rss_mb(run_dir) -> dict[int, float]:
    """Resident memory of the run's processes (those started with ``run_dir`` on their command line)."""
    out = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if str(run_dir).encode() not in (proc / "cmdline").read_bytes():
                continue
            for line in (proc / "status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    out[int(proc.name)] = int(line.split()[1]) / 1024.0
        except OSError:
            continue  # gone meanwhile
    return out


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_fleet_under_attack_keeps_its_course(tmp_path, mission_72_data):
    """The paper-7.2 mission over mutual TLS with its ACL, attacked from outside and from a
    stolen robot2 certificate: nobody gets in, no forgery moves gamma beyond the stated tolerance of
    the simulator's answer, and the run stays collision free."""

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch
    from sim.simulator import Options, simulate

    mission = mission_from_dict(mission_72_data)
    out = tmp_path / "run"
    report = {"keys": wire.Keys("pk", mission.name), "dt_s": mission.dt_s}
    stop = threading.Event()
    attacker = threading.Thread(target=_attack, args=(out, stop, report), daemon=True)
    attacker.start()
    try:
        net = Launch(mission, out, speedup=4.0, mavlink=False, report=False).run()
    finally:
        stop.set()
        attacker.join(timeout=30)
    sim = simulate(mission, Options(baseline=False)).summary
    assert report.get("outsider") == "refused"
    assert report.get("flood", 0) > 1000
    # bounded memory: fourteen 10 MB payloads and the flood leave every process within 96 MB of
    # where it was (the ground station grew by 228 MB before the size cap)
    growth = report["rss_growth_mb"]
    # in mission time: from 8 s (the grants were heard), and over while the fleet was alive to be measured
    assert 8.0 <= report["attack_from_s"] <= report["attack_over_s"] < mission.duration_s - 10.0, report
    # (a bound that tells the cap from none, with room for the allocator: 64 MB once measured 64.2)
    assert len(growth) >= 5 and max(growth.values()) < 96.0, growth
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
    assert secrets_readable_by_others(out) == []


def _lie(run_dir, stop, report, lie_s: float):
    """An insider with robot2's stolen certificate (its only privilege: robot2's keys) that lies
    within the plausible band: it re-sends each of robot2's states at once, one seq on and
    ``lie_s`` of virtual time ahead, at robot2's own rate, so the receivers keep the lie and
    drop the genuine state as old."""
    _wait_for_the_mission(run_dir, stop)
    conf = json.loads((run_dir / "secrets" / "zenoh-agent-robot2.json5").read_text())
    t = ZenohTransport(ZenohOptions(config_file=str(write_config(run_dir / "liar.json5", conf))))
    keys, told = report["keys"], {}  # seq -> the gamma it said

    def relay(key, payload):
        try:
            m = wire.decode_state(payload)
        except wire.WireError:
            return
        if told.get(m.seq) == m.gamma:
            return  # its own lie, heard back by its own subscription
        lie = m.gamma + lie_s
        told[m.seq + 1] = lie
        t.put(keys.state("robot2"), wire.encode_state(wire.StateMsg("robot2", m.seq + 1, m.t_s, lie, m.gamma_dot,
                                                                      m.role)))

    sub = t.subscribe(keys.state("robot2"), relay)
    try:
        while not stop.is_set():
            time.sleep(0.1)
    finally:
        report["lies"] = len(told)
        sub.undeclare()
        t.close()


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.disputed  # the attack itself: its dispute is checked below
def test_lockstep_an_insider_lying_with_a_stolen_key_is_disputed_and_the_fleet_keeps_d_safe(
        tmp_path, mission_72_data):
    """Item 9 of the round-two attacks: robot2's stolen key, used to say robot2 is 1 s further on
    its path than it is (its own key, in range, on time: nothing in the message tells it from
    the truth). Before the dispute rule this was accepted and not defended: robot1 and robot3
    ran ahead to meet a robot2 that was not there, and robot3 came 0.325 m from the obstacle at
    d_safe 0.4 m (UNSAFE, coordination error 6.7 s). Now the ground station checks robot2's word
    against robot2's own telemetry, disputes it about a second into the lie, and the fleet flies
    on where robot2 really is (docs/law.md, disputed states): safe, with robot2 named."""

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch
    from pacekeeper.report.verify import EXIT_OK, verdict

    mission = mission_from_dict(mission_72_data)
    out = tmp_path / "run"
    report = {"keys": wire.Keys("pk", mission.name)}
    stop = threading.Event()
    liar = threading.Thread(target=_lie, args=(out, stop, report, 1.0), daemon=True)
    liar.start()
    try:
        net = Launch(mission, out, speedup=4.0, report=False).run()
    finally:
        stop.set()
        liar.join(timeout=30)
    links = json.loads((out / "messages.json").read_text())["links"]
    code, why = verdict(net)
    print(f"lies sent {report.get('lies')}; robot2->robot1 {links['robot2->robot1']}; coordination error max "
          f"{net['max_coordination_error_s']:.3f} s final {net['final_coordination_error_s']:.3f} s; closest "
          f"{net['min_obstacle_distance_m']}, separation {net['min_separation_m']:.3f} m; disputes "
          f"{net['disputes']}; verdict {code}: {why}")
    assert report["lies"] > 1000
    # the lie still gets in (nothing in the message tells it from the truth) ...
    assert links["robot2->robot1"]["rejected_by_reason"].get("old_seq", 0) > 1000
    assert net["failed_processes"] == [] and net["record"]["complete"]
    assert net["bound_violations"] == 0  # the law's bounds hold whatever it is told
    # ... but robot2 is disputed within a second or two of the mission's start, for the rest of it
    (span,) = net["disputes"]["robot2"]
    assert span["from_s"] <= 3.0 and span["until_s"] is None and span["worst_gap_s"] == pytest.approx(1.0, abs=0.2)
    assert list(net["disputes"]) == ["robot2"]
    assert net["collision_free"] and min(net["min_obstacle_distance_m"].values()) > mission.d_safe_m + 0.1
    assert code == EXIT_OK and "DISPUTED: robot2's agent" in why, why


def test_no_single_message_locks_a_sender_out_or_stalls_the_receiver():
    """A far-future seq or time, a 10 MB payload and a flood, on the sender's own key."""
    from coordination.faults import FaultSpec
    from fleetlink.inbox import Inbox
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
    assert c["rejected"]["rate"] >= 10_000 - inbox.rate_burst
    now[0] = 11.0  # a second later the real sender gets through again
    tx.publish(KEYS.state("a"), state(550, 11.0, 2.0))
    held = inbox.neighbours(11.0, 0.5)["a"]
    assert (held.seq, held.gamma) == (550, 2.0)


# --- MAVLink 2 signing ------------------------------------------------------------------------------


SYSID = 7


def _vehicle(key, port=0, gcs_port=0, state=None):
    from world.vehicle import Autopilot, Limits, VehicleServer

    ap = Autopilot(SYSID, "multirotor", Limits(2.0, 2.0, 2.84), 47.397742, 8.545594, 488.0)
    return VehicleServer(ap, port, gcs_port, signing_key=key, signing_state_path=state).start()


def _answers(peer, timeout_s: float = 0.5) -> int:
    """How many PARAM_VALUE answers ``peer`` got since last asked: each accepted request earns one."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        peer.poll(0.05)
    n = sum(1 for m in peer.inbox if m.get_type() == "PARAM_VALUE")
    peer.inbox = [m for m in peer.inbox if m.get_type() != "PARAM_VALUE"]
    return n


def _read_request(peer) -> bytes:
    """A signed PARAM_REQUEST_READ as it goes on the wire (what an eavesdropper captures)."""
    from mavlinkio.signing import stamp

    stamp(peer.mav)
    return peer.mav.param_request_read_encode(SYSID, 1, b"", 0).pack(peer.mav)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("gcs", [False, True], ids=["companion-port", "gcs-port"])
def test_only_genuinely_signed_mavlink_moves_a_vehicle(tmp_path, gcs):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from mavlinkio.peer import MavPeer

    key = bytes(range(32))
    v = _vehicle(key, state=tmp_path / "signing.state")
    port = v.gcs_port if gcs else v.port
    try:
        with MavPeer("127.0.0.1", port) as unsigned, MavPeer("127.0.0.1", port, signing_key=b"\x01" * 32) as wrong, \
                MavPeer("127.0.0.1", port, signing_key=key) as good, MavPeer("127.0.0.1", port) as eve:
            arm = (SYSID, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert unsigned.command(*arm, timeout_s=0.7) is None
            assert wrong.command(*arm, timeout_s=0.7) is None
            assert not v.ap.armed
            # a forged packet with a far-future timestamp moves no stream's timestamp
            wrong.mav.signing.timestamp = 2**47
            wrong.mav.signing.link_id = good.mav.signing.link_id
            wrong.mav.srcSystem, wrong.mav.srcComponent = good.mav.srcSystem, good.mav.srcComponent
            wrong.send(wrong.mav.command_long_encode(SYSID, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            captured = _read_request(good)
            good.send_raw(captured)
            assert _answers(good) == 1
            eve.send_raw(captured)  # replayed from elsewhere
            good.send_raw(captured)  # or from the same address
            assert _answers(good) == 0
            # a stray datagram does not take the telemetry: good still hears the vehicle, eve never
            for junk in (b"\x00", b"\xfd", bytes(300)):
                eve.send_raw(junk)
            eve.poll(0.3, full=True)
            good.inbox.clear()
            assert good.wait_for("HEARTBEAT", 2.0) is not None
            assert not [m for m in eve.inbox if m.get_type() == "HEARTBEAT"]
            ack = good.command(*arm)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED and v.ap.armed
            assert v.ap.counters.bad_signature >= 5
    finally:
        v.stop()
        v.close()


@pytest.mark.timeout(60)
def test_a_packet_replayed_into_the_vehicles_other_port_is_refused(tmp_path):
    """Captured on the companion port, replayed into the GCS port (and the other way): one replay
    table per key, so it is refused there too, and the replayer gets no telemetry."""
    from mavlinkio.peer import MavPeer

    key = bytes(range(32))
    v = _vehicle(key, state=tmp_path / "signing.state")
    try:
        with MavPeer("127.0.0.1", v.port, signing_key=key) as agent, \
                MavPeer("127.0.0.1", v.gcs_port, signing_key=key) as gcs, MavPeer("127.0.0.1", v.gcs_port) as eve, \
                MavPeer("127.0.0.1", v.port) as eve2:
            on_companion = _read_request(agent)
            agent.send_raw(on_companion)
            assert _answers(agent) == 1
            eve.send_raw(on_companion)  # into the GCS port
            assert _answers(eve) == 0
            eve.poll(0.3, full=True)
            assert not [m for m in eve.inbox if m.get_type() == "HEARTBEAT"]  # telemetry not taken
            on_gcs = _read_request(gcs)
            gcs.send_raw(on_gcs)
            assert _answers(gcs) == 1
            eve2.send_raw(on_gcs)  # and the other way
            assert _answers(eve2) == 0
            agent.send_raw(_read_request(agent))  # the genuine senders go on
            assert _answers(agent) == 1
            assert v.ap.counters.bad_signature >= 2
    finally:
        v.stop()
        v.close()


def test_codecs_of_one_key_share_one_replay_floor():
    """The agent's own codec: a packet it has taken on one link is a replay on another link of the
    same key (signed_codec(share=...)), and a copy of an older packet is refused on either."""
    from mavlinkio.signing import SigningError, signed_codec, stamp

    key = bytes(range(32))
    vehicle = signed_codec(SYSID, 1, key)
    first = signed_codec(255, 190, key)
    second = signed_codec(255, 190, key, share=first)
    packets = []
    for _ in range(2):
        stamp(vehicle)
        vehicle.signing.timestamp += 1
        packets.append(bytes(vehicle.heartbeat_encode(2, 3, 0, 0, 4).pack(vehicle)))

    def took(codec, pkt) -> bool:
        return [m for m in codec.parse_buffer(pkt) or [] if m.get_type() == "HEARTBEAT"] != []

    assert took(first, packets[1])
    assert not took(second, packets[1])  # the same packet on the other link
    assert not took(second, packets[0])  # older than what the stream already sent
    assert not took(first, packets[0])
    alone = signed_codec(255, 190, key)  # without sharing, the other link would have taken it
    assert took(alone, packets[1])
    with pytest.raises(SigningError):
        signed_codec(255, 190, b"\x02" * 32, share=first)


@pytest.mark.timeout(60)
def test_a_replay_after_the_vehicle_restarts_is_refused(tmp_path):
    from mavlinkio.peer import MavPeer

    key = bytes(range(32))
    state = tmp_path / "signing.state"
    v = _vehicle(key, state=state)
    port, gcs_port = v.port, v.gcs_port
    with MavPeer("127.0.0.1", port, signing_key=key) as good:
        captured = [_read_request(good) for _ in range(3)]
        good.send_raw(captured[0])  # the vehicle sees one; two stay unseen
        assert _answers(good) == 1
        v.stop()
        v.close()
        assert state.stat().st_mode & 0o777 == 0o600
        time.sleep(0.6)  # a restart takes a moment
        v = _vehicle(key, port, gcs_port, state=state)
        try:
            for pkt in captured:  # all captured before the restart: the seen one and the unseen ones
                good.send_raw(pkt)
            assert _answers(good) == 0
            good.send_raw(_read_request(good))  # the genuine sender, stamped now, gets through
            assert _answers(good) == 1
        finally:
            v.stop()
            v.close()


@pytest.mark.timeout(60)
def test_the_agents_client_ignores_forged_vehicle_packets():
    """The companion side has the vehicle's protection: a forged far-future packet claiming to be
    the vehicle does not cut the agent off from the real one."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from agent.vehicle_client import VehicleClient
    from mavlinkio.signing import signed_codec, stamp

    key = bytes(range(32))
    v = _vehicle(key)
    client = VehicleClient("127.0.0.1", v.port, signing_key=key)
    try:
        client.connect()
        local = client.peer.local_address
        forger = signed_codec(SYSID, mavlink.MAV_COMP_ID_AUTOPILOT1, b"\x02" * 32)
        forger.signing.timestamp = 2**47
        stamp(forger)
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(forger.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             0, 0, 0).pack(forger), local)
            unsigned = signed_codec(SYSID, mavlink.MAV_COMP_ID_AUTOPILOT1, None)
            s.sendto(unsigned.local_position_ned_encode(0, 99.0, 99.0, -99.0, 0, 0, 0).pack(unsigned), local)
        # every message the client's logic takes is looked at, not only the last position (the
        # real vehicle's next one would hide a forgery taken before it)
        taken, take = [], client._take
        client._take = lambda m: (taken.append(m), take(m))[1]
        bad_before = client.peer.bad_data
        real = lambda: [m for m in taken if m.get_type() == "LOCAL_POSITION_NED" and abs(m.x) <= 50]  # noqa: E731
        deadline = time.monotonic() + 10.0  # a bound, not a wait: it ends once both came
        while time.monotonic() < deadline and (client.peer.bad_data < bad_before + 2 or len(real()) < 3):
            client.poll()
            time.sleep(0.01)
        assert client.peer.wait_for("HEARTBEAT", 2.0) is not None  # the real vehicle, still heard
        forged = [m for m in taken if m.get_type() == "LOCAL_POSITION_NED" and abs(m.x) > 50]
        assert forged == []  # the unsigned position never reached the client's logic
        assert [m for m in taken if m.get_type() == "LOCAL_POSITION_NED"]  # the real ones did
        assert client.peer.bad_data >= bad_before + 2  # both refused as bad data, and counted
    finally:
        client.close()
        v.stop()
        v.close()


def test_the_saved_signing_floor_survives_a_clock_set_back(tmp_path, monkeypatch):
    """ArduPilot keeps its signing timestamp in storage; so does our vehicle: a wall clock set
    back after a restart (no RTC, say) does not reopen the replay window."""
    from mavlinkio import signing

    key = bytes(range(32))
    mav = signing.signed_codec(1, 1, key)
    seen = signing.wall_ticks() + 10**6
    mav.signing.stream_timestamps[(0, 250, 191)] = seen
    signing.SigningState(tmp_path / "s.state").save([mav], force=True)
    assert (tmp_path / "s.state").stat().st_mode & 0o777 == 0o600
    monkeypatch.setattr(signing, "wall_ticks", lambda now=None: seen - 10**9)
    floor = signing.SigningState(tmp_path / "s.state").floor_ticks()
    assert floor >= seen
    rx = signing.signed_codec(1, 1, key, floor_ticks=floor)
    tx = signing.signed_codec(250, 191, key)
    tx.signing.timestamp = seen  # a packet captured at the last saved timestamp
    msgs = rx.parse_buffer(tx.heartbeat_encode(6, 8, 0, 0, 0).pack(tx)) or []
    assert [m.get_type() for m in msgs] == ["BAD_DATA"]
    tx.signing.timestamp = seen + 10
    msgs = rx.parse_buffer(tx.heartbeat_encode(6, 8, 0, 0, 0).pack(tx)) or []
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]


def secrets_readable_by_others(run_dir) -> list[str]:
    """Files under ``run_dir`` another user could read that hold a private key or a signing secret
    (readable by others, and every directory down to them searchable by others)."""
    keys = [p.read_text().strip().encode() for p in (run_dir / "secrets").glob("mavlink-*.key")]
    bad = []
    for p in run_dir.rglob("*"):
        if not p.is_file() or not p.stat().st_mode & 0o004:
            continue
        dirs = [run_dir, *[run_dir / q for q in reversed(p.relative_to(run_dir).parents) if str(q) != "."]]
        if not all(d.stat().st_mode & 0o001 for d in dirs):
            continue
        text = p.read_bytes()
        if b"PRIVATE KEY" in text or any(k in text for k in keys):
            bad.append(str(p))
    return bad


def test_the_secret_finder_finds_a_readable_secret(tmp_path):
    """The check the launched runs use, shown to fail when it should."""
    (tmp_path / "secrets").mkdir(mode=0o700)
    (tmp_path / "secrets" / "mavlink-a.key").write_text("ab" * 32 + "\n")
    os.chmod(tmp_path / "secrets" / "mavlink-a.key", 0o600)
    os.chmod(tmp_path, 0o755)
    (tmp_path / "mission.yaml").write_text("signing_key_hex: " + "ab" * 32)
    os.chmod(tmp_path / "mission.yaml", 0o644)
    (tmp_path / "logs").mkdir(mode=0o755)
    (tmp_path / "logs" / "x.pem").write_text("-----BEGIN PRIVATE KEY-----")
    os.chmod(tmp_path / "logs" / "x.pem", 0o644)
    assert sorted(secrets_readable_by_others(tmp_path)) == [str(tmp_path / "logs" / "x.pem"),
                                                          str(tmp_path / "mission.yaml")]
    os.chmod(tmp_path / "logs", 0o700)
    assert secrets_readable_by_others(tmp_path) == [str(tmp_path / "mission.yaml")]


# --- obstacle sensing ---------------------------------------------------------------------------------


def _obstacle_reports(mission):
    """The genuine obstacle's measurements, tick by tick, as the obstacle simulator makes them."""
    from world.obstacle import ObstacleSim

    sim = ObstacleSim(mission)
    dt = mission.dt_s
    for k in range(int(round(mission.duration_s / dt)) + 1):
        pos, vel = sim.measure()
        yield k * dt, sim.s, pos, vel
        sim.advance(k * dt)


def test_the_genuine_obstacle_is_always_plausible_and_spoofs_are_not(mission_72_data):
    import numpy as np

    from coordination.mission import mission_from_dict
    from coordination.sensing import check_report

    mission = mission_from_dict(mission_72_data)
    ob = mission.obstacle
    last, worst = None, 0.0
    for t, s_true, pos, vel in _obstacle_reports(mission):
        rep, why = check_report(ob, t, pos, vel, last, tolerance_m=ob.sensor_tolerance_m)
        assert why is None, (t, why)
        worst = max(worst, abs(rep.s_s - s_true))
        last = rep
    assert worst < 0.02  # the estimate it feeds is where the obstacle is
    # spoofs, each against a genuine report at t = 30 s
    reports = {round(t, 6): (s, p, v) for t, s, p, v in _obstacle_reports(mission)}
    s30, p30, v30 = reports[30.0]
    here, _ = check_report(ob, 30.0, p30, v30, None, tolerance_m=ob.sensor_tolerance_m)
    assert here is not None
    t = 30.1
    path = ob.trajectory
    tangent = path.velocity_enu_mps(here.s_s + 0.1)[0]
    normal = np.array([-tangent[1], tangent[0], 0.0]) / np.linalg.norm(tangent[:2])
    spoofs = {
        "off_path": (path.position_enu_m(here.s_s + 0.1)[0] + 0.6 * normal, v30),
        "unreachable": (path.position_enu_m(here.s_s + 3.0)[0], path.velocity_enu_mps(here.s_s + 3.0)[0]),
        "too_fast": (path.position_enu_m(here.s_s + 0.1)[0], 3.0 * tangent),
        "off_tangent": (path.position_enu_m(here.s_s + 0.1)[0], np.linalg.norm(v30) * normal),
        "pace_jump": (path.position_enu_m(here.s_s + 0.1)[0], 1.4 * here.pace_o * tangent),
        "non_finite": ((float("nan"), 0.0, 0.0), v30),
    }
    for reason, (pos, vel) in spoofs.items():
        rep, why = check_report(ob, t, pos, vel, here, tolerance_m=ob.sensor_tolerance_m)
        assert (rep, why) == (None, reason), reason


@pytest.mark.timeout(30)
def test_only_the_missions_transponder_is_read(mission_72_data):
    from coordination.geo import DEFAULT_HOME
    from coordination.mission import mission_from_dict
    from ground_station.traffic import TrafficReceiver
    from world.traffic import TrafficSender

    mission_72_data["obstacle"]["icao_address"] = "A1B2C3"
    ob = mission_from_dict(mission_72_data).obstacle
    assert ob.icao_address == 0xA1B2C3
    port = free_port()
    rx = TrafficReceiver(port, DEFAULT_HOME, lambda: 1.0, icao_address=ob.icao_address)
    other, genuine = TrafficSender("127.0.0.1", port, DEFAULT_HOME), \
        TrafficSender("127.0.0.1", port, DEFAULT_HOME, icao_address=ob.icao_address)
    try:
        other.send((5.0, 5.0, 0.0), (0.0, 0.0, 0.0))
        _settle(lambda: rx.get() is not None or rx.rejected, 1.0)
        assert rx.get() is None and rx.rejected == {"unknown_or_incomplete": 1}
        genuine.send((1.0, 2.0, 0.0), (0.1, 0.0, 0.0))
        _settle(lambda: rx.get() is not None, 2.0)
        assert rx.get().pos_enu_m == pytest.approx((1.0, 2.0, 0.0), abs=0.02)
    finally:
        other.close()
        genuine.close()
        rx.close()


def _spoof_adsb(launch, run_dir, stop, report, mission, speedup):
    """From mission time 8 s to 40 s: ADS-B reports with the obstacle's own ICAO address on the
    ground station's traffic port, putting it 4 s further along its path, or 1 m off it. Mission
    time is the lockstep clock's tick (its note in the run directory), else the epoch's."""
    import numpy as np

    from coordination.geo import DEFAULT_HOME
    from world.traffic import TrafficSender

    note, ticks = run_dir / "parts" / "epoch.json", run_dir / "parts" / "lockstep.json"
    while not (note.exists() and "traffic" in launch.endpoints) and not stop.is_set():
        time.sleep(0.05)
    if stop.is_set():
        return
    epoch = json.loads(note.read_text())["epoch_monotonic_s"]

    def mission_time_s():
        if launch.mission.clock.lockstep:
            try:
                return int(json.loads(ticks.read_text())["k"]) * mission.dt_s
            except (OSError, ValueError, KeyError):
                return -1.0
        return (time.monotonic() - epoch) * speedup

    while mission_time_s() < 8.0 and not stop.is_set():
        time.sleep(0.02)
    host, port = launch.endpoints["traffic"]
    path = mission.obstacle.trajectory
    tx = TrafficSender(host, port, DEFAULT_HOME, icao_address=mission.obstacle.icao_address)
    n = 0
    try:
        while (t := mission_time_s()) < 40.0 and not stop.is_set():
            s = t + 4.0
            pos, vel = path.position_enu_m(s)[0], path.velocity_enu_mps(s)[0]
            if n % 2:
                pos = pos + np.array([1.0, 0.0, 0.0])
            tx.send(pos, vel)
            n += 1
            time.sleep(0.02)
    finally:
        tx.close()
        report["spoofed"] = n


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_spoofed_adsb_does_not_move_the_obstacle_estimate(tmp_path, mission_72_data):
    import csv

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch

    mission = mission_from_dict(mission_72_data)
    out = tmp_path / "run"
    launch = Launch(mission, out, speedup=4.0, report=False)  # MAVLink vehicles and ADS-B sensing, the default
    report, stop = {}, threading.Event()
    spoofer = threading.Thread(target=_spoof_adsb, args=(launch, out, stop, report, mission, 4.0), daemon=True)
    spoofer.start()
    try:
        net = launch.run()
    finally:
        stop.set()
        spoofer.join(timeout=30)
    assert report.get("spoofed", 0) > 100
    assert net["failed_processes"] == [] and net["record"]["complete"]
    assert net["collision_free"] and min(net["min_obstacle_distance_m"].values()) > mission.d_safe_m
    # the estimate followed the real obstacle throughout
    with (out / "parts" / "obstacle.csv").open() as fh:
        truth = {int(r["k"]): float(r["s_s"]) for r in csv.DictReader(fh)}
    with (out / "parts" / "ground_station.csv").open() as fh:
        est = {int(r["k"]): float(r["s_obstacle_s"]) for r in csv.DictReader(fh) if r["s_obstacle_s"]}
    common = sorted(set(truth) & set(est))
    # every tick is in the station's record but those a starved station skipped (counted) and
    # the few before its first report; and enough of them to judge the estimate by
    skipped = (net["scheduling"].get("skipped_ticks") or {}).get("ground_station", 0)
    assert len(truth) - len(common) <= skipped + 10 and len(common) > 0.5 * len(truth)
    # never moved towards the spoofs (2 s and more ahead of the obstacle): held back while in
    # doubt, it may lag, never lead; trusted again after the attack, it is where the obstacle is
    assert max(est[k] - truth[k] for k in common) < 0.3
    late = [k for k in common if k * mission.dt_s > 65.0]
    assert late and max(abs(est[k] - truth[k]) for k in late) < 0.3
    gs = json.loads((out / "parts" / "counters-ground_station.json").read_text())
    assert sum(gs["sensor"]["implausible"].values()) > 50
    events = [e["event"] for e in net["fleet_events"]]
    assert "sensor_suspect" in events and "sensor_trusted" in events


def test_a_backlog_read_at_once_after_a_stall_is_still_plausible(mission_72_data):
    """Reports read from the socket are stamped with the read's time; after a 1.5 s stall, 75 of
    them arrive at once, each known only to lie between the two reads. None is a jump."""
    from coordination.mission import mission_from_dict
    from coordination.sensing import check_report

    mission = mission_from_dict(mission_72_data)
    ob = mission.obstacle
    last, prev_read, backlog = None, float("-inf"), []
    for t, _, pos, vel in _obstacle_reports(mission):
        backlog.append((pos, vel))
        if 30.0 < t < 31.5:
            continue  # the ground station is stalled: nothing read
        for p, v in backlog:
            rep, why = check_report(ob, t, p, v, last, tolerance_m=ob.sensor_tolerance_m, t_earliest_s=prev_read)
            assert why is None, (t, why)
            last = rep
        backlog, prev_read = [], t


@pytest.mark.timeout(60)
def test_a_sensor_suspect_before_any_trusted_report_still_holds_the_protected(tmp_path, mission_72_data):
    """A spoofer from the first report on: nothing was ever trusted, so there is no last estimate
    to extrapolate. The obstacle is then where its declaration lets it be (s = 0 at t = 0, a
    pace in eq. 15's band): robot1 at gamma 30 s, where flying on could meet it (its conflict's
    gamma* is 40 s) and standing is clear, holds; at the start it does not."""
    from coordination.mission import mission_from_dict
    from fleetlink.runtime import MissionClock
    from fleetlink.transport import MemoryBus, MemoryTransport
    from fleetlink.wire import Keys, StateMsg
    from ground_station.station import GroundStation

    mission = mission_from_dict(mission_72_data)
    gs = GroundStation(mission, MemoryTransport(MemoryBus()), Keys("pk", mission.name),
                       MissionClock(float("inf"), 1.0), tmp_path)
    try:
        gs.trust._suspect_until_s = math.inf
        assert gs.trust.trusted_report is None

        def holds(t_s, gamma):
            return gs.core._cautious_holds(t_s, {"robot1": StateMsg("robot1", 1, t_s, gamma, 1.0, "follower")})

        assert "robot1" in holds(30.0, 30.0)
        assert "robot1" not in holds(2.0, 2.0)
    finally:
        gs.close()

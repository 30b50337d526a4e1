"""The networked fleet as real processes over Zenoh on loopback, against the simulator."""

from __future__ import annotations

import json
import os
import time
import warnings

import numpy as np
import pytest

from agent.process import AgentHost
from coordination.mission import mission_from_dict
from fleetlink import wire
from fleetlink.transport import MemoryBus, MemoryTransport, ZenohOptions, ZenohTransport
from fleetlink.runtime import MissionClock, wait_for
from pacekeeper.deploy.launcher import Launch, ProcessFault
from sim.simulator import Options, simulate

from .conftest import MachineDisturbance, minimal_mission

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

SPEEDUP = 4.0
# Stated tolerances between the networked run and the single-process simulator.
COORD_TOL_S = 0.02
DIST_TOL_M = 0.05
PACE_TOL = 0.01


def disturbed(summary: dict) -> bool:
    """A realtime run only (lockstep runs are judged as they are: the machine cannot disturb
    them). The machine stalled a process past what it can make up (a recorded freeze, or a lag
    beyond safety.max_lag_s), or starved one so that it skipped more than 5 % of its ticks: the
    safety and the record are still judged, but agreement with the simulator is not, since the
    run has lived through something the simulator has not (a ground station 2 s behind makes the
    protected vehicles hold, as designed; seen on a loaded 2-core machine)."""
    sched = summary.get("scheduling") or {}
    ticks = summary["duration_s"] * summary.get("rate_hz", 50.0)
    starved = {w: n for w, n in (sched.get("skipped_ticks") or {}).items() if n > 0.05 * ticks}
    hit = bool(sched.get("freezes") or sched.get("lag_events") or starved)
    if hit:  # said in the test report, so that a machine that stalls often is seen
        warnings.warn(MachineDisturbance(f"run disturbed by the machine: freezes {sched.get('freezes')}, "
                                         f"lag {sched.get('lag_events')}, skipped ticks {starved}"), stacklevel=2)
    return hit


def timeseries(run_dir):
    import csv

    with (run_dir / "timeseries.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    ids = sorted({r["vehicle"] for r in rows})
    t = np.array(sorted({float(r["t_s"]) for r in rows}))
    g = {v: np.full(t.size, np.nan) for v in ids}
    where = {x: i for i, x in enumerate(t)}
    for r in rows:
        if r["gamma"]:
            g[r["vehicle"]][where[float(r["t_s"])]] = float(r["gamma"])
    return t, g


@pytest.mark.timeout(600)
def test_lossy_delayed_partitioned_fleet_recovers(tmp_path, mission_72_data):
    data = mission_72_data
    data["network"]["faults"] = {
        "default": {"loss": {"model": "bernoulli", "p": 0.3}, "delay": {"mean_s": 0.1, "jitter_s": 0.02}},
        "partitions": [{"start_s": 20, "end_s": 25, "groups": [["robot2"]]}],
    }
    # Link faults alone, and how the law recovers from them: the partitioned robot2 may hold as a
    # protected vehicle cut off from the ground station (tests/test_fault_safety.py covers that;
    # its ramp out takes 8 s), which would be measured here instead of the law's recovery.
    data["safety"] = {"policy": "none"}
    mission = mission_from_dict(data)
    net = Launch(mission, tmp_path / "net", speedup=SPEEDUP, report=False).run()
    # signed MAVLink and mutual TLS by default, and nothing secret readable by other users
    from .test_security import secrets_readable_by_others

    assert sorted(p.name for p in (tmp_path / "net" / "secrets").glob("mavlink-*.key")) == [
        "mavlink-robot1.key", "mavlink-robot2.key", "mavlink-robot3.key"]
    assert "signing_key_hex" not in (tmp_path / "net" / "mission.yaml").read_text()
    assert secrets_readable_by_others(tmp_path / "net") == []
    assert net["failed_processes"] == []
    for vid, d in net["min_obstacle_distance_m"].items():
        assert d >= mission.d_safe_m, vid
    assert net["messages"]["dropped"] > 0.25 * net["messages"]["sent"]
    t, g = timeseries(tmp_path / "net")
    spread = np.nanmax(np.array(list(g.values())), axis=0) - np.nanmin(np.array(list(g.values())), axis=0)
    assert spread[(t >= 20) & (t < 25)].max() > 0.05  # the partition is felt
    # recovery: within 10 s of the partition healing, the coordination error is below 0.02 s
    assert spread[(t >= 35) & (t < 45)].max() < 0.02
    assert net["final_coordination_error_s"] < 0.02


@pytest.mark.timeout(600)
def test_killed_agent_rejoins_and_the_others_carry_on(tmp_path, mission_72_data):
    mission = mission_from_dict(mission_72_data)
    fault = ProcessFault.parse("kill:robot3@20:restart@30", mission)
    launch = Launch(mission, tmp_path / "net", speedup=SPEEDUP, faults=[fault], report=False)
    net = launch.run()
    assert len(launch.pids) == 10  # router, ground station, obstacle, 3 vehicles, 3 agents, 1 restart
    for pid in launch.pids:  # no orphan: every child was waited for
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    # the fault scenario kill-robot3, judged on the vehicles' true states as the others are
    from .test_fault_safety import judged_on_the_truth

    judged_on_the_truth(net)
    t, g = timeseries(tmp_path / "net")
    down = (t > 21) & (t < 29)
    assert np.all(np.isnan(g["robot3"][down]))  # its agent really gone (its rover is in the record)
    assert net["proxied_ticks"]["robot3"] > 0  # ... and in the fleet, through its proxy state
    others = np.array([g[v] for v in ("leader", "robot1", "robot2")])
    assert np.all(np.isfinite(others[1:, down]))  # the others carry on, slowed toward where robot3
    # (the virtual leader's rows are the ground station's: none on the ticks a starved station skipped)
    skipped = (net["scheduling"].get("skipped_ticks") or {}).get("ground_station", 0)
    assert np.count_nonzero(np.isnan(others[0, down])) <= skipped
    # really is, but within eq. 5: at most gamma_dot_max per second apart
    b = mission.bounds
    assert np.nanmax(others[:, down].max(axis=0) - others[:, down].min(axis=0)) < b.gamma_dot_max * 10 + 0.1
    back_at = rejoined_at(tmp_path)
    # robot3's gamma when it was killed: the fleet's then (its own last rows may be lost with it,
    # unflushed, by SIGKILL: a loaded machine lost 0.7 s of them once)
    at_kill = float(np.nanmean(others[:, np.argmin(abs(t - 20.0))]))
    first_after = g["robot3"][np.flatnonzero(np.isfinite(g["robot3"]) & (t >= back_at))][0]
    fleet_then = float(np.nanmean(others[:, np.argmin(abs(t - back_at))]))
    # taken up from where its rover stopped, not from where the fleet is, 8 s on. It stopped near
    # where the fleet was at the kill: a little on if it flew its last target until GUIDED's
    # velocity lapsed (1 s), a little behind if the ground station's hold stopped it first, at
    # its tracking lag (-0.85 s of path measured once)
    assert -1.5 < first_after - at_kill < 2.0
    assert fleet_then - first_after > 4.0
    everyone = np.array(list(g.values()))
    back = (t >= back_at + 1.0) & (t < 80)
    assert np.all(np.isfinite(g["robot3"][back]))  # rejoined
    spread = np.nanmax(everyone[:, back], axis=0) - np.nanmin(everyone[:, back], axis=0)
    assert spread[-1] < spread[0]  # the lag closes (at most gamma_dot_max per second)
    procs = json.loads((tmp_path / "net" / "messages.json").read_text())["processes"]
    rejoined = [p for p in procs if p.get("incarnation") == 1]
    # restart at 30 s; a new Python process needs a real second or two to import, connect, take
    # its vehicle back, compute its conflicts (1.2 s measured) and check its clock (x4 in mission
    # time)
    assert rejoined and 30.0 <= rejoined[0]["rejoined_at_s"]["robot3"] <= 47.0
    # started with the same command as the first (no --rejoin, as compose restarts a container),
    # it found the fleet flying by itself, at its first tick: not from tick 0, 30 s "frozen"
    assert rejoined[0]["ticks"]["freezes"] == []
    events = [(e["event"], e["who"]) for e in net["fleet_events"]]
    assert ("left", "robot3") in events and events.count(("joined", "robot3")) == 2


def rejoined_at(tmp_path) -> float:
    procs = json.loads((tmp_path / "net" / "messages.json").read_text())["processes"]
    return next(p["rejoined_at_s"]["robot3"] for p in procs if p.get("incarnation") == 1)


def _lockstep(transport_factory, steps=250):
    """Three agents, one host each (so that their states cross the link: agents of one host hand
    theirs over directly), stepped tick by tick, each tick's messages delivered before the next."""
    data = minimal_mission(duration_s=steps * 0.02)
    data["vehicles"].append({"id": "c", "role": "follower",
                             "trajectory": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.15, "phase_rad": 1.0}})
    data["network"] = {"topology": "line",
                       "faults": {"default": {"loss": {"model": "bernoulli", "p": 0.3}}}}
    data["pace"] = {"schedule": [{"t_s": 0, "pace": 1.0}, {"t_s": 1.0, "pace": 0.85}]}
    mission = mission_from_dict(data)
    keys = wire.Keys("pk", mission.name)
    now = {"t": 0.0}
    clock = MissionClock(0.0, 1.0, monotonic=lambda: now["t"], sleep=lambda s: None)
    with transport_factory() as tr:
        hosts = [AgentHost(mission, [vid], tr, keys, clock, None) for vid in mission.ids]
        time.sleep(0.3 if isinstance(tr, ZenohTransport) else 0)
        gammas = []
        expected = {vid: 0 for vid in mission.ids}
        for k in range(steps):
            t = k * mission.dt_s
            now["t"] = t
            tr.publish(keys.pace, wire.encode_pace(wire.PaceMsg(k, t, mission.pace.target(t), 0.0)))
            expected = {vid: expected[vid] + 1 for vid in expected}

            def all_in():
                for vid, inbox in ((v, i) for h in hosts for v, i in h.inboxes.items()):
                    for name, c in inbox.counters().items():
                        src = name.split("->")[0]
                        if ":" in src or "@" in src:  # the safe state and proxies: no ground station here
                            continue
                        want = k + 1 if src == "ground_station" else k
                        if c["received"] < want:
                            return False
                return True

            wait_for(all_in, 10.0, "lockstep delivery")
            for h in hosts:
                h.step(k, t)
            gammas.append([float(h.cores[v].state.gamma[0]) for h, v in zip(hosts, mission.ids)])
        for h in hosts:
            h.close()
    return np.array(gammas)


@pytest.mark.timeout(120)
def test_memory_and_zenoh_links_give_the_same_result(zenoh_endpoint):
    bus = MemoryBus()
    mem = _lockstep(lambda: MemoryTransport(bus))
    zen = _lockstep(lambda: ZenohTransport(ZenohOptions(connect=(zenoh_endpoint,), insecure=True)))
    assert np.array_equal(mem, zen)
    # not a trivial run: the leader slowed with the pace and the followers are catching up through chi_I
    assert mem[-1, 0] < 0.98 * 250 * 0.02 and np.ptp(mem[-1]) > 1e-3


@pytest.mark.timeout(600)
def test_followers_keep_coordinating_when_the_ground_station_stops(tmp_path, mission_72_data):
    mission_72_data["process_faults"] = [{"action": "stop", "target": "ground_station", "at_s": 50}]
    mission = mission_from_dict(mission_72_data)
    faults = [ProcessFault(**f) for f in mission.resolved["process_faults"]]
    net = Launch(mission, tmp_path / "net", speedup=SPEEDUP, faults=faults, report=False).run()
    assert net["failed_processes"] == []
    t, g = timeseries(tmp_path / "net")
    assert np.all(np.isnan(g["leader"][t > 51]))  # the virtual leader went with its station
    robots = np.array([g[v] for v in ("robot1", "robot2", "robot3")])
    after = t > 51
    assert np.all(np.isfinite(robots[:, after]))  # the robots fly on to the end ...
    assert (robots[:, after].max(axis=0) - robots[:, after].min(axis=0)).max() < 0.05  # ... coordinated
    assert ("stopped", "ground_station") in [(e["event"], e["who"]) for e in net["fleet_events"]]


def _watch_live(port: int, stop, got: dict) -> None:
    """A Foxglove WebSocket client (the protocol Foxglove speaks: foxglove.sdk.v1, formerly
    foxglove.websocket.v1): connect once the server is up, subscribe to every advertised channel,
    keep the messages by topic."""
    import struct

    from websockets.exceptions import ConnectionClosed, InvalidHandshake
    from websockets.sync.client import connect

    while not stop.is_set():
        try:
            with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                         open_timeout=1.0) as ws:
                topics = {}
                while not stop.is_set():
                    try:
                        msg = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    if isinstance(msg, str):
                        op = json.loads(msg)
                        if op.get("op") == "advertise":
                            subs = []
                            for ch in op["channels"]:
                                sub_id = len(topics) + 1
                                topics[sub_id] = ch["topic"]
                                subs.append({"id": sub_id, "channelId": ch["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    elif msg[0] == 1:  # message data: opcode, subscription id, log time, payload
                        sub_id, _ = struct.unpack_from("<IQ", msg, 1)
                        got.setdefault(topics.get(sub_id, "?"), []).append(msg[13:])
            return
        except (OSError, InvalidHandshake, TimeoutError):
            time.sleep(0.1)  # not up yet
        except ConnectionClosed:
            return  # the run ended


@pytest.mark.mavlink
@pytest.mark.timeout(600)
def test_the_demo_flies_as_the_simulator_and_shows_it_live(tmp_path, mission_72_data):
    """``pacekeeper demo`` as a user starts it (its own process): the paper-7.2 mission, agents
    commanding simulated rovers over MAVLink 2, distances from the vehicles' own reports, against
    the simulator (the robots are unicycles in both: coordination.tracking.Dynamics). While it
    runs, a Foxglove WebSocket client receives the scene and the gammas; after it, run.mcap reads
    back with every channel and one message per channel per tick of timeseries.csv.
    The run with the agents moving their own vehicle models (no MAVLink: the link and the law
    alone) is the clock test's below, held to the simulator as well."""
    import subprocess
    import sys
    import threading

    from mcap.reader import make_reader

    from pacekeeper.deploy.launcher import free_port
    from pacekeeper.report.foxglove_view import TOPICS

    mission = mission_from_dict(mission_72_data)
    out, port = tmp_path / "demo", free_port()
    got, stop = {}, threading.Event()
    watcher = threading.Thread(target=_watch_live, args=(port, stop, got), daemon=True)
    watcher.start()
    proc = subprocess.Popen([sys.executable, "-m", "pacekeeper.cli", "demo", "--out", str(out), "--live", str(port),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        text, _ = proc.communicate(timeout=550)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stop.set()
        watcher.join(timeout=10)
    assert proc.returncode == 0, text[-2000:]
    assert f"live view: ws://127.0.0.1:{port}" in (out / "logs" / "ground_station.log").read_text()
    net = json.loads((out / "summary.json").read_text())
    sim = simulate(mission, Options(baseline=False)).summary
    assert net["failed_processes"] == []
    assert net["collision_free"] and net["record"]["complete"]
    # lockstep: however busy the machine, no process missed a tick, and the run is judged as it is
    assert net["clock"] == "lockstep" and net["lockstep"]["misses"] == {}, net["lockstep"]
    for vid, d in sim["min_obstacle_distance_m"].items():
        assert net["min_obstacle_distance_m"][vid] == pytest.approx(d, abs=DIST_TOL_M)
    assert abs(net["max_coordination_error_s"] - sim["max_coordination_error_s"]) < COORD_TOL_S
    assert net["final_coordination_error_s"] < sim["final_coordination_error_s"] + COORD_TOL_S
    assert net["final_pace"] == pytest.approx(sim["final_pace"], abs=PACE_TOL)
    assert net["pace_tracking_error"] < sim["pace_tracking_error"] + PACE_TOL
    for name in ("mission.yaml", "timeseries.csv", "summary.json", "messages.json", "pace.png", "obstacle_distance.png",
                 "snapshots.png", "report.html", "run.mcap"):
        assert (out / name).exists(), name
    messages = json.loads((out / "messages.json").read_text())
    assert messages["links"]["robot1->robot2"]["delivered"] > 0.95 * messages["links"]["robot1->robot2"]["sent"]
    assert messages["totals"]["rejected"] == 0
    log = (out / "logs" / "agent-robot1.log").read_text()
    assert "vehicle sysid 2 (type 10, autopilot 3) ready" in log  # a ground rover, ArduPilot conventions
    # live: the scene (every robot, the obstacle) and the gammas, for a good part of the run
    # (a frame every 0.1 mission seconds: 800 in the whole run)
    assert len(got.get("/scene", [])) > 100 and len(got.get("/gamma", [])) > 100, {k: len(v) for k, v in got.items()}
    last = json.loads(got["/gamma"][-1])
    assert {"leader", "robot1", "robot2", "robot3"} <= set(last)
    # run.mcap: every channel, one message per tick of timeseries.csv on each per-tick channel
    t, _ = timeseries(out)
    with (out / "run.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    assert set(counts) == set(TOPICS)
    assert all(counts[topic] == t.size for topic in ("/scene", "/gamma", "/pace", "/distances")), (counts, t.size)
    assert counts["/events"] == 1 + len(net["fleet_events"])  # the start, and every fleet event


@pytest.mark.mavlink
@pytest.mark.timeout(600)
def test_networked_71_with_mavlink_multirotors(tmp_path, mission_71_data):
    """Section 7.1 as processes: two simulated quadrotors (take-off, GUIDED), pace known to drone1 only."""
    mission = mission_from_dict(mission_71_data)
    net = Launch(mission, tmp_path / "net", speedup=SPEEDUP, report=False).run()
    sim = simulate(mission, Options(baseline=False)).summary
    assert net["failed_processes"] == []
    assert net["final_coordination_error_s"] < 1e-3
    assert abs(net["max_coordination_error_s"] - sim["max_coordination_error_s"]) < COORD_TOL_S
    assert net["final_pace"] == pytest.approx(0.8, abs=PACE_TOL)
    assert net["min_separation_m"] > 2.5  # phase shift pi on a 1.5 m circle, flown by real tracking
    log = (tmp_path / "net" / "logs" / "agent-drone2.log").read_text()
    assert "(type 2, autopilot 3) ready" in log  # a quadrotor, ArduPilot conventions


@pytest.mark.timeout(600)
def test_twelve_robots_on_a_lossy_ring_converge_with_auto_gains(tmp_path):
    """Issue: fleets beyond three, networked. Twelve robots on a ring with 5 % loss, gains: auto,
    the agents packed six per process: the coordination error decays below 1e-2 s, no step is
    saturated over the last 10 s, and robot 1 keeps d_safe from the obstacle (the paper's 7.2
    gains leave it at 0.23 m in the simulator)."""
    from pacekeeper.fleets import paper_fleet

    mission = mission_from_dict(paper_fleet(12, topology="ring", loss=0.05), source="fleet-12")
    summary = Launch(mission, tmp_path / "net", speedup=SPEEDUP, mavlink=False, agents_per_process=6,
                     report=False).run()
    assert summary["failed_processes"] == []
    assert summary["collision_free"] and summary["record"]["complete"]
    assert summary["clock"] == "lockstep" and summary["lockstep"]["misses"] == {}, summary["lockstep"]
    assert summary["final_coordination_error_s"] < 1e-2
    import csv

    with (tmp_path / "net" / "timeseries.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["gamma_ddot"]]
    t_end = max(float(r["t_s"]) for r in rows)
    late = [abs(float(r["gamma_ddot"])) for r in rows if float(r["t_s"]) > t_end - 10.0]
    assert late and sum(abs(x - mission.bounds.gamma_ddot_max) < 1e-6 for x in late) == 0


@pytest.mark.timeout(300)
def test_agents_on_wrong_clocks_find_the_ground_stations_and_fly_as_if_on_one(tmp_path, mission_72_data):
    """Issue: agents on separate computers. robot1's clock 0.5 s ahead, robot2's 0.3 s behind,
    robot3's running 200 ppm fast, injected through the clock each agent process reads: every
    offset is estimated within 5 ms of the one injected, the run is collision-free, and its
    coordination error is within 10 % of the simulator's run of the same mission (no clock at
    all to be wrong), or 5 ms, whichever is larger."""
    from fleetlink.clock import ClockFault

    # realtime, as every test of the hosts' clocks is, and at speed-up 1 over the first 40 s (the
    # approach and the avoidance): a fleet at speed-up 4 starves a busy 2-core machine, and it is
    # the clocks that are measured here, not the scheduler
    mission = mission_from_dict({**mission_72_data, "duration_s": 40.0})
    faults = [ClockFault.parse(s) for s in ("clock:robot1+0.5s", "clock:robot2-0.3s", "clock:robot3@200ppm")]
    net = Launch(mission, tmp_path / "net", speedup=1.0, mavlink=False, clock_faults=faults, report=False).run()
    sim = simulate(mission, Options(baseline=False)).summary
    assert net["failed_processes"] == [] and net["collision_free"] and net["record"]["complete"]
    clocks = net["clocks"]
    assert len(clocks) == 3
    held = {}
    for who, c in clocks.items():
        assert c["fault"] in {f.spec() for f in faults}
        assert abs(c["offset_s"] - c["injected_offset_s"]) < 5e-3, (who, c)
        if c["stale_ticks"]:
            # an agent holds only for a clock it could not trust: every round trip of the exchange's
            # window slow (beside six CPU hogs one agent held 1 tick), which is the host's doing
            assert c["worst_uncertainty_s"] > mission.network.clock_uncertainty_max_s, (who, c)
            held[who] = c["stale_ticks"]
    if held:
        warnings.warn(MachineDisturbance(f"slow clock exchange on this machine: ticks held {held}"))
    drifting = next(c for c in clocks.values() if "ppm" in c["fault"])
    # the ground station runs slow to it; the rate is fitted over some 20 real seconds, where one
    # millisecond of path-delay asymmetry on a loaded machine is 50 ppm (its offset is held to 5 ms above)
    assert drifting["drift_ppm"] == pytest.approx(-200.0, abs=150.0)
    tol = max(0.1 * sim["max_coordination_error_s"], 5e-3)
    if not (disturbed(net) or held):  # a stall of the machine is the scheduler's, not the clock's
        assert abs(net["max_coordination_error_s"] - sim["max_coordination_error_s"]) <= tol
        for vid, d in sim["min_obstacle_distance_m"].items():
            assert net["min_obstacle_distance_m"][vid] == pytest.approx(d, abs=DIST_TOL_M)


@pytest.mark.timeout(120)
def test_an_agent_that_cannot_reach_the_ground_station_does_not_start(tmp_path, zenoh_endpoint):
    """No ground station to estimate the offset to: the agent process exits 2 with a message
    naming the clock and the ground station, instead of flying on a clock nobody checked."""
    import subprocess
    import sys

    from pacekeeper.missionfile import dump_mission

    from .conftest import minimal_mission

    mission = mission_from_dict(minimal_mission())
    path = tmp_path / "m.yaml"
    path.write_text(dump_mission(mission))
    proc = subprocess.run([sys.executable, "-m", "pacekeeper.cli", "agent", "--mission", str(path), "--id", "b",
                           "--connect", zenoh_endpoint, "--insecure", "--clock-timeout", "3"],
                          capture_output=True, text=True, timeout=90)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "ground station" in proc.stderr and "clock" in proc.stderr


@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_the_summary_says_whether_avoidance_was_on_in_the_run(tmp_path, mission_72_data):
    """``run --no-avoidance`` wrote ``"avoidance": true`` (the mission file's) into summary.json."""
    mission_72_data["duration_s"] = 6
    mission = mission_from_dict(mission_72_data)
    assert mission.avoidance.enabled
    summary = Launch(mission, tmp_path / "net", mavlink=False, avoidance=False, report=False).run()
    assert summary["record"]["complete"] and summary["avoidance"] is False
    assert json.loads((tmp_path / "net" / "summary.json").read_text())["avoidance"] is False


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_ctrl_c_leaves_a_partial_verdict(tmp_path, mission_72_data):
    """Issue 23: Ctrl-C left no summary and no figures for what was flown. SIGINT to ``run``'s
    process group, as a terminal's Ctrl-C sends it (every child gets it too), once the mission
    is under way: exit 130, a summary saying ``interrupted`` and the mission time it stopped at
    (before: the clock ran on to the end as its members left, and the run said 80 s of 80), the
    record, the figures and the report up to then, and ``verify`` refusing it as partial."""
    import signal
    import subprocess
    import sys

    import yaml

    from pacekeeper.cli import main

    mission_72_data["duration_s"] = 60
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(mission_72_data))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "pacekeeper.cli", "run", str(path), "--out", str(out),
                             "--no-mavlink", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # a group of its own: the Ctrl-C below reaches it alone
    try:
        note = out / "parts" / "lockstep.json"
        deadline = time.monotonic() + 200
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if json.loads(note.read_text()).get("k", -1) * 0.02 >= 8.0:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        at_k = json.loads(note.read_text())["k"]
        os.killpg(proc.pid, signal.SIGINT)  # our own child's group, by its PID
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, (stdout, stderr[-2000:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and 7.9 <= summary["t_reached_s"] < 60.0
    # where it stopped: within a few ticks of the clock's tick when the signal went
    t_stop = summary["t_reached_s"]
    assert (at_k - 1) * 0.02 - 1e-9 <= t_stop <= at_k * 0.02 + 2.0, (at_k, t_stop)
    assert summary["interrupted_at_s"] == t_stop and summary["lockstep"]["ticks"] == round(t_stop / 0.02) + 1
    assert summary["record"]["complete"] and summary["collision_free"], (t_stop, summary["record"])  # all recorded
    assert f"INTERRUPTED at t = {t_stop:.1f} s" in stdout and "pacekeeper: INTERRUPTED" in stderr
    assert "collision free up to then: yes" in stdout and "nobody came inside d_safe" in stderr
    assert (out / "report.html").exists() and (out / "obstacle_distance.png").exists()
    assert main(["verify", str(out)]) != 0

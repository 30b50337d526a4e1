"""The mission starts when every process is ready, not after a fixed window; a process that does
not come up fails the launch loudly, with its name and its log's last line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from coordination.mission import mission_from_dict
from fleetlink.transport import MemoryBus, MemoryTransport
from fleetlink.runtime import MissionClock
from fleetlink.wire import Keys
from ground_station.station import FleetNotReady, GroundStation
from pacekeeper.deploy.launcher import Child, Launch, LaunchError

from .conftest import minimal_mission


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def monotonic(self):
        return self.t

    def sleep(self, s):
        self.t += s


def station(mission, bus, tmp_path):
    clock = MissionClock(float("inf"), 1.0)
    return GroundStation(mission, MemoryTransport(bus), Keys("pk", mission.name), clock, tmp_path), clock


def test_the_ground_station_starts_the_mission_when_every_agent_is_ready(tmp_path):
    mission = mission_from_dict(minimal_mission())  # agents a and b, no obstacle
    bus = MemoryBus()
    gs, clock = station(mission, bus, tmp_path)
    fake = FakeClock()
    agents = MemoryTransport(bus)
    agents.declare_token(Keys("pk", mission.name).alive("a"))
    late = []

    def sleep(s):  # agent b says it is ready 7 s after the ground station started waiting
        fake.sleep(s)
        if fake.t >= 107.0 and not late:
            late.append(agents.declare_token(Keys("pk", mission.name).alive("b")))

    gs.wait_for_fleet(60.0, 1.0, monotonic=fake.monotonic, sleep=sleep)
    assert clock.epoch_s == pytest.approx(108.0, abs=0.05)  # ready at 107, lead 1 s
    assert json.loads((tmp_path / "parts" / "ready.json").read_text())["ready"] is True
    gs.close()


def test_the_ground_station_names_who_never_came(tmp_path):
    mission = mission_from_dict(minimal_mission())
    bus = MemoryBus()
    gs, _ = station(mission, bus, tmp_path)
    MemoryTransport(bus).declare_token(Keys("pk", mission.name).alive("b"))
    fake = FakeClock()
    with pytest.raises(FleetNotReady, match="not ready after 30 s: a"):
        gs.wait_for_fleet(30.0, 1.0, monotonic=fake.monotonic, sleep=fake.sleep)
    assert json.loads((tmp_path / "parts" / "ready.json").read_text())["missing"] == ["a"]
    gs.close()


class Dead:
    returncode = 3

    def poll(self):
        return 3


def dead_child(tmp_path, name, last_line):
    log = tmp_path / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_text(f"starting\n{last_line}\n")
    c = Child(name, [], log)
    c.proc = Dead()
    return c


def test_the_launch_fails_with_the_name_and_last_log_line_of_who_was_not_ready(tmp_path):
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "ready.json").write_text(json.dumps({"ready": False, "missing": ["robot2"]}))
    gs = dead_child(tmp_path, "ground_station", "the mission did not start")
    agent = dead_child(tmp_path, "agent-robot2", "robot2: vehicle does not answer on 127.0.0.1:5")
    launch = Launch(mission_from_dict(minimal_mission()), tmp_path)
    with pytest.raises(LaunchError) as err:
        launch._wait_for_start(tmp_path, [gs], gs, {"robot2": agent})
    assert "robot2 (last log line: robot2: vehicle does not answer on 127.0.0.1:5)" in str(err.value)


def test_a_process_that_dies_during_start_up_fails_the_launch(tmp_path):
    gs = Child("ground_station", [], tmp_path / "gs.log")
    gs.proc = type("Alive", (), {"poll": lambda self: None})()
    agent = dead_child(tmp_path, "agent-robot1", "pacekeeper: error: robot1: arming refused")
    with pytest.raises(LaunchError, match="agent-robot1 exited during start-up with code 3: pacekeeper: error: robot1: arming refused"):
        Launch(mission_from_dict(minimal_mission()), tmp_path)._wait_for_start(tmp_path, [gs, agent], gs, {})


@pytest.mark.zenoh
@pytest.mark.timeout(90)
def test_a_ground_station_alone_exits_non_zero_naming_the_missing_processes(tmp_path, zenoh_endpoint):
    """A real ground station process on a real router, with nobody else: no silent start."""
    from pacekeeper.missionfile import dump_mission

    mission = mission_from_dict(minimal_mission())
    path = tmp_path / "m.yaml"
    path.write_text(dump_mission(mission))
    res = subprocess.run([sys.executable, "-m", "pacekeeper.cli", "ground-station", "--mission", str(path),
                          "--connect", zenoh_endpoint, "--insecure", "--ready-timeout", "2", "--run-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 7  # did not start: not UNSAFE's 3
    assert "the mission did not start: not ready after 2 s: a, b" in res.stderr
    assert not (tmp_path / "parts" / "epoch.json").exists()


def test_liveliness_tokens_of_unknown_ids_are_ignored(tmp_path):
    """A token nobody in the mission declares is counted, never an event, never a ready process,
    and never grows the ground station's state (a flood of made-up names costs a counter)."""
    mission = mission_from_dict(minimal_mission())
    bus = MemoryBus()
    gs, _ = station(mission, bus, tmp_path)
    outsider = MemoryTransport(bus)
    keys = Keys("pk", mission.name)
    for i in range(1000):
        outsider.declare_token(keys.alive(f"intruder{i}"))
    outsider.declare_token(keys.alive("a"))  # a known id: an event
    assert gs.unknown_alive == 1000
    assert set(gs.fleet.alive) <= {"a", "b", "ground_station"}
    assert [e["who"] for e in gs.events if e["event"] == "joined"] == ["ground_station", "a"]
    gs.close()


def test_a_ground_station_that_falls_behind_says_so_and_catches_up(tmp_path):
    """Issue: fleets beyond three. A ground station whose every tick takes 1.5 periods (an
    injected clock: no real load) falls behind by 10 ms a tick; more than five ticks behind, it
    skips to the current tick instead of deciding the pace on an old leader state for the rest
    of the mission. One stall of 3 s (beyond the mission's safety.max_lag_s, and beyond a
    freeze) is a lag event, counted in its record and the summary, and a freeze."""
    from ground_station.station import GS_BEHIND_MAX_TICKS
    from pacekeeper.report.merge import scheduling

    data = minimal_mission(duration_s=10)
    data["safety"] = {"max_lag_s": 0.5}
    mission = mission_from_dict(data)
    fake = FakeClock()
    clock = MissionClock(fake.t, 1.0, monotonic=fake.monotonic, sleep=fake.sleep)
    gs = GroundStation(mission, MemoryTransport(MemoryBus()), Keys("pk", mission.name), clock, tmp_path)
    step = gs.step

    def slow_step(k, t_s):
        step(k, t_s)
        fake.t += 1.5 * mission.dt_s + (3.0 if k == 200 else 0.0)

    gs.step = slow_step
    gs.run(int(round(mission.duration_s / mission.dt_s)))
    ticks = gs.stats.as_dict()
    gs.close()
    assert ticks["skipped_ticks"] > 100  # it kept up by skipping, a few ticks at a time
    assert [e["t_s"] for e in ticks["lag_events"]] == [pytest.approx(4.0 + 3 * mission.dt_s, abs=0.2)]
    assert ticks["lag_events"][0]["lag_s"] > 3.0 and len(ticks["freezes"]) == 1
    assert [e["event"] for e in gs.events].count("lagging") == 1
    assert ticks["worst_lag_s"] < 3.2  # never more behind than the one stall
    sched = scheduling([{"process": "ground_station", "ticks": ticks}])
    assert sched["lag_events"][0]["who"] == "ground_station" and sched["worst_lag_s"]["ground_station"] > 3.0
    counters = json.loads((tmp_path / "parts" / "counters-ground_station.json").read_text())
    assert counters["ticks"]["lag_events"] == ticks["lag_events"]
    assert GS_BEHIND_MAX_TICKS * mission.dt_s < 0.5


def test_the_pace_goes_stale_at_the_lag_threshold():
    from agent.process import pace_stale_s

    data = minimal_mission()
    assert pace_stale_s(mission_from_dict(data)) == pytest.approx(2.0)  # max(4 freshness, 10 dt), as before
    data["safety"] = {"max_lag_s": 0.8}
    assert pace_stale_s(mission_from_dict(data)) == 0.8


def test_a_killed_ground_station_leaves_its_counters_and_a_restart_takes_its_pace_up(tmp_path):
    """Issue 21, a ground station that comes back. The first incarnation, killed after tick 120
    (never closed), has left its counters as of tick 100 and its record; the second takes up the
    pace and its rate where that record ends (eq. 19-20's state, which the leaders flew on), and
    records beside it; the merge sums both incarnations' counters and keeps both's events."""
    from coordination.avoidance import PaceState
    from pacekeeper.report.merge import station_counters
    from records.run_dir import station_records, station_resume

    mission = mission_from_dict(minimal_mission(duration_s=10))
    fake = FakeClock()
    clock = MissionClock(fake.t, 1.0, monotonic=fake.monotonic, sleep=fake.sleep)
    first = GroundStation(mission, MemoryTransport(MemoryBus()), Keys("pk", mission.name), clock, tmp_path)
    first.core.pace = PaceState(0.9, -0.05)  # as if the pace were coming down
    for k in range(121):
        fake.t += mission.dt_s
        first.step(k, k * mission.dt_s)
    first.events.add("hold", "a", "a test's")  # after the last write: lost with the process
    parts = tmp_path / "parts"
    left = json.loads((parts / "counters-ground_station.json").read_text())
    assert left["incarnation"] == 0 and left["last_tick"] == 100
    resume = station_resume(parts, mission.dt_s)
    assert resume is not None and 100 <= resume.k <= 120  # what the last flush kept
    second = GroundStation(mission, MemoryTransport(MemoryBus()), Keys("pk", mission.name), clock, tmp_path,
                           incarnation=1)
    assert second.core.resumed and second.core.pace.pace == pytest.approx(resume.pace)
    assert second.core.pace.pace_dot == pytest.approx(resume.pace_dot)
    second._take_up(150)
    for k in range(150, 160):
        second.step(k, k * mission.dt_s)
    second.close()
    assert [p.name for p in station_records(parts)] == ["ground_station.csv", "ground_station-1.csv"]
    merged = station_counters(parts)
    assert [(r["incarnation"], r["first_tick"], r["last_tick"]) for r in merged["incarnations"]] == [
        (0, 0, 100), (1, 150, 159)]
    # the first saw itself join; the second, quiet about the fleet it found, took up; the first's hold was never written
    assert [(e["event"], e["who"]) for e in merged["events"]] == [("joined", "ground_station"),
                                                                   ("resumed", "ground_station")]
    assert merged["events"][-1]["why"].startswith("incarnation 1 took the mission up at tick 150")
    first.close()  # only now: its sessions and files (a killed one's are the kernel's to close)


def test_mission_time_0_is_put_further_out_for_a_vehicle_that_rolls_into_its_start(tmp_path):
    """A rover flown by velocity rolls along its path for ROVER_LEAD_IN_S before t = 0: the
    station puts mission time 0 that much (in real seconds, at the speed-up) beyond its lead."""
    from coordination.mission import ROVER_LEAD_IN_S

    data = minimal_mission(clock={"mode": "realtime"})
    data["vehicles"][1]["mavlink"] = {"model": "ground", "rover_targets": "velocity"}
    mission = mission_from_dict(data)
    bus = MemoryBus()
    agents = MemoryTransport(bus)
    for vid in ("a", "b"):
        agents.declare_token(Keys("pk", mission.name).alive(vid))
    fake = FakeClock()
    clock = MissionClock(float("inf"), 2.0)
    gs = GroundStation(mission, MemoryTransport(bus), Keys("pk", mission.name), clock, tmp_path)
    gs.wait_for_fleet(60.0, 1.0, monotonic=fake.monotonic, sleep=fake.sleep)
    assert clock.epoch_s == pytest.approx(fake.t + 1.0 + ROVER_LEAD_IN_S / 2.0)
    gs.close()


@pytest.mark.zenoh
@pytest.mark.mavlink
@pytest.mark.timeout(120)
def test_a_sigkilled_launcher_leaves_no_process_behind(tmp_path, mission_72_data):
    """The launcher SIGKILLed (no chance to stop its children) once the mission runs: every
    process it started (router, ground station, obstacle, vehicles, agents) stops by itself
    within a few seconds. A killed profiler's launcher had left its router and vehicles running,
    5 % of a core each, through a whole test suite."""
    import os
    import signal
    import time

    data = {**mission_72_data, "duration_s": 600.0}
    (tmp_path / "m.json").write_text(json.dumps(data))
    code = ("import json, sys; from coordination.mission import mission_from_dict; "
            "from pacekeeper.deploy.launcher import Launch; "
            f"Launch(mission_from_dict(json.load(open({str(tmp_path / 'm.json')!r}))), "
            f"{str(tmp_path / 'run')!r}, report=False).run()")
    launcher = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 90.0
        while not (tmp_path / "run" / "parts" / "epoch.json").exists():
            assert launcher.poll() is None and time.monotonic() < deadline, "the mission never started"
            time.sleep(0.2)
        for task in os.listdir(f"/proc/{launcher.pid}/task"):
            with open(f"/proc/{launcher.pid}/task/{task}/children") as fh:
                children |= {int(p) for p in fh.read().split()}
        assert len(children) >= 8, children  # router, station, obstacle, 3 vehicles, 3 agents
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(timeout=10)

        def alive(pid: int) -> bool:
            try:
                with open(f"/proc/{pid}/stat") as fh:
                    return fh.read().split(") ")[-1][0] != "Z"  # a zombie has exited
            except FileNotFoundError:
                return False

        until = time.monotonic() + 15.0
        while any(alive(p) for p in children) and time.monotonic() < until:
            time.sleep(0.2)
        assert not [p for p in children if alive(p)]
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        for pid in children:  # by PID, whatever the outcome
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

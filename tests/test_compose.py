"""The compose deployment's pure parts: generated file, environment faults, fault specs and the
fault schedule (on a fake engine and an injected clock), run-directory bookkeeping, verify.
The real containers run in CI's docker stage (docker/ci-stage.sh)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import pytest
import yaml

from agent.process import next_incarnation
from coordination.mission import MissionError, mission_from_dict
from pacekeeper.report.verify import Tolerances, check_run, compare, freeze_note
from pacekeeper.deploy.compose import compose_spec, default_clock, relative_mission_path, render
from pacekeeper.deploy.containers import (ComposeRun, ContainerError, ContainerFault, container_incarnation,
                                          deployment_clock, lockstep_holds)
from pacekeeper.report.merge import records_complete
from pacekeeper.missionfile import env_fault_overrides, load_mission

from .conftest import CONFIGS, ROOT, minimal_mission

DEFAULT = CONFIGS / "paper-7.2-collision-avoidance.yaml"

pytestmark = pytest.mark.timeout(60)


def test_the_committed_compose_file_is_what_the_generator_writes():
    compose_file = ROOT / "docker-compose.yml"
    expected = render(load_mission(DEFAULT), relative_mission_path(DEFAULT, compose_file))
    assert compose_file.read_text(encoding="utf-8") == expected, \
        "regenerate: pacekeeper compose configs/paper-7.2-collision-avoidance.yaml -o docker-compose.yml --force"


def test_one_container_per_process_wired_by_service_name():
    mission = load_mission(DEFAULT)
    spec = compose_spec(mission, "./m.yaml")
    services = spec["services"]
    real = [v.id for v in mission.vehicles if not v.virtual]
    assert set(services) == {"router", "ground-station", "obstacle", *(f"vehicle-{v}" for v in real),
                             *(f"agent-{v}" for v in real)}
    assert "leader" not in " ".join(services)  # the virtual leader lives in the ground station
    gs = services["ground-station"]["command"]
    assert "--merge" in gs and gs[gs.index("--traffic-port") + 1] == "14550"
    assert services["obstacle"]["command"][-2:] == ["--traffic", "ground-station:14550"]
    for vid in real:
        agent, vehicle = services[f"agent-{vid}"], services[f"vehicle-{vid}"]
        cmd = agent["command"]
        assert cmd[cmd.index("--vehicle") + 1] == f"{vid}=vehicle-{vid}:14560"
        assert cmd[cmd.index("--zenoh-config") + 1] == "/secrets/zenoh.json5"  # mutual TLS by default
        assert cmd[cmd.index("--signing-key") + 1] == f"{vid}=/secrets/mavlink.key"
        assert f"./secrets/agent-{vid}:/secrets:ro" in agent["volumes"]  # its own secrets, nobody else's
        assert f"./secrets/vehicle-{vid}:/secrets:ro" in vehicle["volumes"]
        assert "--signing-state" in vehicle["command"]
        assert set(agent["networks"]) == {"fleet", "vehicles"}  # radio and autopilot wire
        # a simulated autopilot is on the radio for the lockstep clock alone (the ACL grants it that only)
        assert vehicle["networks"] == ["fleet", "vehicles"]
        assert vehicle["command"][vehicle["command"].index("--zenoh-config") + 1] == "/secrets/zenoh.json5"
        assert vehicle["ports"][0].startswith("127.0.0.1:")  # the GCS endpoint only on the host's loopback
    for s in services.values():
        assert s["environment"]["PACEKEEPER_LOSS"] == "${LOSS:-}"
        assert s["environment"]["PACEKEEPER_CLOCK"] == "${CLOCK:-lockstep}"  # every vehicle simulated
        assert "./m.yaml:/mission/mission.yaml:ro" in s["volumes"]
    router = services["router"]["command"]
    assert router[router.index("--lockstep") + 1].split(",") == [
        "ground_station", "obstacle", *(f"agent-{v}" for v in real), *(f"vehicle-{v}" for v in real)]
    assert router[router.index("--hold-at") + 1] == "${HOLD_AT:-}"  # compose-run's fault ticks


def test_no_container_but_the_ground_station_mounts_more_than_its_own_records():
    """Each container writes its records into its own folder, which it alone mounts (as its
    parts/); the ground station, the judge, mounts the run directory and reads each folder."""
    mission = load_mission(DEFAULT)
    services = compose_spec(mission, "./m.yaml", "./runs/x")["services"]
    for name, svc in services.items():
        run = [str(v) for v in svc["volumes"] if str(v).startswith("./runs/x")]
        if name == "ground-station":
            assert run == ["./runs/x:/data/run"]
        else:
            assert run == [f"./runs/x/parts/{name}:/data/run/parts"], (name, run)


def test_a_record_is_read_only_from_the_folder_of_the_container_that_writes_it(tmp_path):
    """robot1's agent puts a vehicle truth, another agent's record and the clock's note in its
    own folder: the merge reads none of them, and the genuine ones from their own folders."""
    from pacekeeper.report.merge import truth_file
    from records.run_dir import Parts, agent_incarnations, clear_run_dir

    parts = tmp_path / "parts"
    for folder, name in [("vehicle-robot1", "vehicle-robot1.csv"), ("agent-robot1", "agent-robot1-0.csv"),
                         ("agent-robot1", "counters-agent-robot1-0.json"), ("router", "lockstep.json"),
                         ("obstacle", "obstacle.csv"),
                         # forgeries, each in robot1's agent's folder:
                         ("agent-robot1", "vehicle-robot2.csv"), ("agent-robot1", "agent-robot2-0.csv"),
                         ("agent-robot1", "lockstep.json"), ("agent-robot1", "obstacle.csv"),
                         ("agent-robot1", "autopilot-robot3.csv"), ("agent-robot1", "agent-robot1-2-0.csv")]:
        (parts / folder).mkdir(parents=True, exist_ok=True)
        (parts / folder / name).write_text("x\n")
    (parts / "ground_station.csv").write_text("x\n")  # the ground station's own, in parts/ itself
    view = Parts(parts)
    assert truth_file(parts, "robot1") == (parts / "vehicle-robot1" / "vehicle-robot1.csv", "vehicle")
    assert truth_file(parts, "robot2") is None and truth_file(parts, "robot3") is None
    assert view.find("lockstep.json") == parts / "router" / "lockstep.json"
    assert view.find("obstacle.csv") == parts / "obstacle" / "obstacle.csv"
    assert [p.relative_to(parts).as_posix() for p in view.glob("agent-*.csv")] == ["agent-robot1/agent-robot1-0.csv"]
    assert agent_incarnations(parts) == {"robot1": [0]}
    assert [p.name for p in view.glob("counters-*.json")] == ["counters-agent-robot1-0.json"]
    # a new run: the folders (mounted in their containers) stay, emptied but for the vehicles' truth
    clear_run_dir(tmp_path, "name: m\n", keep=("vehicle-*.csv",), keep_folders=True)
    assert sorted(p.relative_to(parts).as_posix() for p in parts.rglob("*")) == [
        "agent-robot1", "agent-robot1/vehicle-robot2.csv", "obstacle", "router", "vehicle-robot1",
        "vehicle-robot1/vehicle-robot1.csv"]


def test_each_vehicles_signing_state_is_in_a_volume_only_it_mounts():
    """A vehicle's replay floor (its signing timestamps, trusted across restarts) lives in a
    named volume of its own, not in its folder of records, which the ground station clears."""
    mission = load_mission(DEFAULT)
    spec = compose_spec(mission, "./m.yaml")
    services = spec["services"]
    for vid in [v.id for v in mission.vehicles if not v.virtual]:
        cmd = services[f"vehicle-{vid}"]["command"]
        state = cmd[cmd.index("--signing-state") + 1]
        mounts = {str(v).split(":")[1]: str(v).split(":")[0] for v in services[f"vehicle-{vid}"]["volumes"]}
        where = next(inside for inside in mounts if state.startswith(inside + "/"))
        volume = mounts[where]
        assert where != "/data/run" and volume in spec["volumes"]  # a named volume, not the shared run directory
        others = [name for name, svc in services.items() if name != f"vehicle-{vid}"
                  and any(str(v).split(":")[0] == volume for v in svc["volumes"])]
        assert others == []
    assert "volumes" not in compose_spec(mission, "./m.yaml", insecure=True)  # unsigned: no state to keep


def test_the_deployments_clock_is_lockstep_unless_a_clock_is_real_or_faulted(tmp_path):
    """As with the local launcher: lockstep by default, realtime with an external autopilot or a
    clock fault; the user's CLOCK wins, and compose-run reads what the containers will run on."""
    assert default_clock(load_mission(DEFAULT)) == "lockstep"
    assert default_clock(load_mission(DEFAULT, ["vehicles.1.mavlink.connection=tcp:host.docker.internal:5760"])) \
        == "realtime"
    assert default_clock(load_mission(DEFAULT, ["process_faults=[{action: clock, target: robot1, offset_s: 0.5}]"])) \
        == "realtime"
    assert default_clock(load_mission(DEFAULT, ["clock.mode=realtime"])) == "realtime"
    compose_file = tmp_path / "docker-compose.yml"
    mission = tmp_path / "m.yaml"
    mission.write_text(DEFAULT.read_text())
    compose_file.write_text(render(load_mission(mission), "./m.yaml"))
    assert deployment_clock(compose_file, {}) == ("lockstep", 0.02)
    assert deployment_clock(compose_file, {"CLOCK": "realtime"}) == ("realtime", 0.02)
    assert deployment_clock(compose_file, {"CLOCK": ""}) == ("lockstep", 0.02)  # an empty variable: the default


def test_an_external_autopilot_gets_no_vehicle_container():
    """A vehicle whose mission entry names its autopilot: its agent connects there (the host is
    host.docker.internal), nothing simulates it, the ground station has no GCS link to it."""
    mission = load_mission(DEFAULT, ["vehicles.1.mavlink.connection=tcp:host.docker.internal:5760"])
    services = compose_spec(mission, "./m.yaml")["services"]
    vid = mission.vehicles[1].id
    assert f"vehicle-{vid}" not in services and f"agent-{vid}" in services
    cmd = services[f"agent-{vid}"]["command"]
    assert cmd[cmd.index("--vehicle") + 1] == f"{vid}=tcp:host.docker.internal:5760"
    assert services[f"agent-{vid}"]["extra_hosts"] == ["host.docker.internal:host-gateway"]
    assert f"{vid}=" not in " ".join(services["ground-station"]["command"])
    with pytest.raises(MissionError, match="connection"):
        load_mission(DEFAULT, ["vehicles.1.mavlink.connection=tcp:nowhere"])


def test_a_vehicle_id_that_cannot_name_a_container_is_refused():
    data = minimal_mission()
    data["vehicles"][1]["id"] = "B"
    with pytest.raises(MissionError, match="lower-case"):
        compose_spec(mission_from_dict(data), "./m.yaml")


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed")
def test_docker_compose_accepts_the_file():
    res = subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
                         capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin:/usr/local/bin"})
    assert res.returncode == 0, res.stderr


def test_link_faults_from_the_environment():
    env = {"PACEKEEPER_LOSS": "0.3", "PACEKEEPER_DELAY_MS": "100", "PACEKEEPER_JITTER_MS": "20", "PATH": "x"}
    mission = load_mission(DEFAULT, environ=env)
    raw = mission.resolved["network"]["faults"]["default"]
    assert raw["loss"] == {"model": "bernoulli", "p": 0.3}
    assert raw["delay"]["mean_s"] == pytest.approx(0.1) and raw["delay"]["jitter_s"] == pytest.approx(0.02)
    # empty or absent variables leave the mission alone; --set wins over the environment
    assert env_fault_overrides({"PACEKEEPER_LOSS": ""}) == []
    assert load_mission(DEFAULT, environ={}).resolved == load_mission(DEFAULT).resolved
    m = load_mission(DEFAULT, ["network.faults.default.loss.p=0.1"], environ=env)
    assert m.resolved["network"]["faults"]["default"]["loss"]["p"] == 0.1


@pytest.mark.parametrize("name,value,reason", [
    ("PACEKEEPER_LOSS", "lots", "not a number"),
    ("PACEKEEPER_LOSS", "1.0", "out of range"),
    ("PACEKEEPER_LOSS", "nan", "out of range"),
    ("PACEKEEPER_DELAY_MS", "-5", "out of range"),
    ("PACEKEEPER_JITTER_MS", "inf", "out of range"),
])
def test_bad_fault_variables_name_the_variable(name, value, reason):
    with pytest.raises(MissionError) as err:
        load_mission(DEFAULT, environ={name: value})
    assert name in str(err.value) and reason in str(err.value) and "environment" in str(err.value)


SERVICES = ["router", "ground-station", "agent-robot1", "agent-robot2", "vehicle-robot1"]


def test_fault_specs():
    f = ContainerFault.parse("kill:robot2@20:restart@30", SERVICES)
    assert f == ContainerFault("kill", "agent-robot2", 20.0, 30.0)
    assert f.steps() == [(20.0, "kill"), (30.0, "restart")]
    assert ContainerFault.parse("kill:robot1@5", SERVICES).until_s is None  # killed for good
    assert ContainerFault.parse("pause:vehicle-robot1@1:resume@2.5", SERVICES).target == "vehicle-robot1"
    assert ContainerFault.parse("disconnect:robot1@40:reconnect@50", SERVICES).steps()[1] == (50.0, "reconnect")
    # the launcher's name for the ground station names its service too
    assert ContainerFault.parse("kill:ground_station@25:restart@28", SERVICES) == \
        ContainerFault("kill", "ground-station", 25.0, 28.0)


@pytest.mark.parametrize("spec,match", [
    ("stop:robot1@3", "unknown action"),
    ("kill:robot9@3", "no service"),
    ("pause:robot1@3", "needs its end"),
    ("pause:robot1@3:reconnect@5", "expected"),
    ("kill:@3", "expected"),
    ("kill:robot1@30:restart@20", "must come after"),
    ("kill:robot1", "expected"),
    ("kill:robot1@soon", "expected"),
])
def test_bad_fault_specs(spec, match):
    with pytest.raises(ContainerError, match=match):
        ContainerFault.parse(spec, SERVICES)


class FakeProject:
    """The engine as ComposeRun sees it: up writes the ground station's epoch note; the ground
    station 'exits' once the fake wall clock passes the mission's end."""

    def __init__(self, run_dir, clock, *, epoch_unix_s=1000.0, speedup=4.0, duration_s=80.0, exit_code=0):
        self.run_dir, self.clock, self.calls = run_dir, clock, []
        self.epoch = {"epoch_unix_s": epoch_unix_s, "speedup": speedup, "duration_s": duration_s}
        self.exit = exit_code

    def up(self):
        self.calls.append(("up", None, self.clock["t"]))
        (self.run_dir / "parts").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "parts" / "epoch.json").write_text(json.dumps(self.epoch))
        (self.run_dir / "summary.json").write_text(json.dumps({"collision_free": True}))

    def exit_code(self, service):
        t_s = (self.clock["t"] - self.epoch["epoch_unix_s"]) * self.epoch["speedup"]
        return self.exit if t_s > self.epoch["duration_s"] else None

    def apply(self, verb, service):
        t_s = (self.clock["t"] - self.epoch["epoch_unix_s"]) * self.epoch["speedup"]
        self.calls.append((verb, service, t_s))

    def services(self):
        return ["ground-station", "agent-robot2"]

    def logs(self, service):
        return f"log of {service}\n"

    def down(self):
        self.calls.append(("down", None, self.clock["t"]))


def _fake_run(tmp_path, faults, **kw):
    clock = {"t": 990.0}
    project = FakeProject(tmp_path, clock, **kw)

    def sleep(s):
        clock["t"] += s

    run = ComposeRun(project, tmp_path, faults, timeout_s=200.0, wall=lambda: clock["t"], sleep=sleep)
    return project, run


def test_faults_land_at_their_mission_times_and_everything_is_torn_down(tmp_path):
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "epoch.json").write_text(json.dumps({"epoch_unix_s": 0.0, "speedup": 1.0, "duration_s": 1}))
    faults = [ContainerFault("kill", "agent-robot2", 20.0, 30.0), ContainerFault("pause", "agent-robot2", 40.0, 45.0)]
    project, run = _fake_run(tmp_path, faults)
    summary = run.run()
    assert summary == {"collision_free": True, "container_faults": summary["container_faults"]}
    verbs = [(v, s) for v, s, _ in project.calls]
    assert verbs == [("up", None), ("kill", "agent-robot2"), ("restart", "agent-robot2"), ("pause", "agent-robot2"),
                     ("resume", "agent-robot2"), ("down", None)]
    times = [t for v, _, t in project.calls if v not in ("up", "down")]
    # applied at the first poll (every 0.2 s real = 0.8 s mission here) at or after the planned time
    for (planned, _), t in zip(sorted(s for f in faults for s in f.steps()), times):
        assert planned <= t < planned + 0.8 + 1e-9
    applied = json.loads((tmp_path / "container_faults.json").read_text())["applied"]
    assert [a["action"] for a in applied] == ["kill", "restart", "pause", "resume"]
    assert (tmp_path / "logs" / "agent-robot2.log").read_text() == "log of agent-robot2\n"


class FakeLockstepDeployment(FakeProject):
    """A deployment on the lockstep clock: each poll the fake authority goes on 37 ticks, stopping
    before every tick of ``holds`` until compose-run's release file appears, as the router does."""

    def __init__(self, run_dir, clock, holds, dt_s=0.02, duration_s=80.0):
        super().__init__(run_dir, clock, duration_s=duration_s)
        self.epoch = {"clock": "lockstep", "epoch_unix_s": 0.0, "speedup": 1.0, "duration_s": duration_s}
        self.holds, self.k_end, self.k, self.releases = sorted(holds), round(duration_s / dt_s), -1, {}

    def services(self):
        return ["router", "ground-station", "agent-robot1", "agent-robot2"]

    def _note(self, **extra):  # in the router's own folder of records, as the router's container writes it
        (self.run_dir / "parts" / "router" / "lockstep.json").write_text(json.dumps({"k": self.k, **extra}))

    def exit_code(self, service):
        return self.advance()

    def advance(self):
        parts = self.run_dir / "parts" / "router"
        if self.holds and self.k == self.holds[0] - 1:
            go = parts / f"lockstep-go-{self.holds[0]}"
            if not go.exists():
                self._note(held_at=self.holds[0])
                return None
            self.releases[self.holds.pop(0)] = go.read_text()
        nxt = min([self.k + 37, self.k_end] + [h - 1 for h in self.holds if h - 1 > self.k])
        self.k = nxt
        self._note(**({"done": True} if self.k >= self.k_end else {}))
        return 0 if self.k >= self.k_end else None

    def apply(self, verb, service):
        self.calls.append((verb, service, self.k))


def test_on_the_lockstep_clock_faults_land_at_their_exact_ticks(tmp_path):
    """Kill, pause and resume at held ticks (the release says whom to wait for), a restart
    once the clock has reached its tick; the summary keeps the faults applied."""
    (tmp_path / "parts" / "router").mkdir(parents=True)
    (tmp_path / "parts" / "router" / "lockstep.json").write_text(json.dumps({"k": 3999, "done": True}))  # an earlier run's
    faults = [ContainerFault("kill", "agent-robot2", 20.0, 30.0), ContainerFault("pause", "agent-robot1", 40.0, 45.01)]
    holds = lockstep_holds(faults, 0.02)
    assert holds == [1000, 2000, 2250]  # the restart is not held: it joins when it is up
    clock = {"t": 0.0}
    project = FakeLockstepDeployment(tmp_path, clock, holds)
    run = ComposeRun(project, tmp_path, faults, timeout_s=200.0, wall=lambda: clock["t"],
                     sleep=lambda s: clock.__setitem__("t", clock["t"] + s), dt_s=0.02)
    summary = run.run()
    # a held tick's fault is applied while the clock stands at the tick before it
    assert [(v, s, k) for v, s, k in project.calls if v not in ("up", "down", "restart")] == [
        ("kill", "agent-robot2", 999), ("pause", "agent-robot1", 1999), ("resume", "agent-robot1", 2249)]
    restart = [k for v, _, k in project.calls if v == "restart"]
    assert len(restart) == 1 and restart[0] + 1 >= 1500 and restart[0] < 1500 + 37
    assert project.releases == {1000: "gone:agent-robot2", 2000: "", 2250: "back:agent-robot1"}
    assert [a["action"] for a in summary["container_faults"]] == ["kill", "restart", "pause", "resume"]
    assert json.loads((tmp_path / "summary.json").read_text())["container_faults"] == summary["container_faults"]


class FakeStationRestart(FakeLockstepDeployment):
    """The ground station killed: its container's exit code is 137 until it is started again,
    while the router's clock goes on (here: on each of compose-run's sleeps)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.killed = False

    def exit_code(self, service):
        return 137 if self.killed else self.advance()

    def apply(self, verb, service):
        super().apply(verb, service)
        if service == "ground-station":
            self.killed = verb == "kill"


def _station_restart_run(tmp_path, specs):
    """A ComposeRun on FakeStationRestart: the clock goes on during compose-run's sleeps while
    the station's container is down, as the router's does."""
    (tmp_path / "parts" / "router").mkdir(parents=True)
    faults = [ContainerFault.parse(f, SERVICES) for f in specs]
    clock = {"t": 0.0}
    project = FakeStationRestart(tmp_path, clock, lockstep_holds(faults, 0.02))

    def sleep(s):
        clock["t"] += s
        if project.killed:
            project.advance()

    return project, ComposeRun(project, tmp_path, faults, timeout_s=200.0, wall=lambda: clock["t"], sleep=sleep,
                               dt_s=0.02)


def test_a_ground_station_killed_and_restarted_is_held_for_and_waited_for(tmp_path):
    """kill:ground_station@25:restart@28: the clock holds at both ticks (the fleet flies without
    its station for exactly 3 s of mission time); the restart's tick is released once the new
    incarnation is back; the killed container's exit code is not taken for the mission's end."""
    assert lockstep_holds([ContainerFault.parse("kill:ground_station@25:restart@28", SERVICES)], 0.02) == [1250, 1400]
    project, run = _station_restart_run(tmp_path, ["kill:ground_station@25:restart@28"])
    summary = run.run()
    assert [(v, s, k) for v, s, k in project.calls if v not in ("up", "down")] == [
        ("kill", "ground-station", 1249), ("restart", "ground-station", 1399)]
    assert project.releases == {1250: "gone:ground_station", 1400: "back:ground_station"}
    assert [a["action"] for a in summary["container_faults"]] == ["kill", "restart"]


def test_a_ground_station_killed_for_good_ends_the_run_as_an_error(tmp_path):
    """Killed and restarted once, then killed for good: the second kill's exit code ends the run
    (it is not taken for a restart to wait for)."""
    project, run = _station_restart_run(tmp_path, ["kill:ground_station@10:restart@15", "kill:ground_station@40"])
    with pytest.raises(ContainerError, match="exited with 137"):
        run.run()
    assert [v for v, _, _ in project.calls] == ["up", "kill", "restart", "kill", "down"]


def test_a_restarted_ground_station_container_takes_the_next_incarnation(tmp_path):
    """0 the first time a container runs the command (its note is new); after a restart the
    next free one; an earlier deployment's records in the run directory do not count as a start."""
    parts = tmp_path / "run" / "parts"
    parts.mkdir(parents=True)
    (parts / "ground_station.csv").write_text("k\n")  # an earlier deployment's
    note = tmp_path / "container" / "var" / "started"
    assert container_incarnation(tmp_path / "run", note) == 0 and note.exists()
    assert container_incarnation(tmp_path / "run", note) == 1
    (parts / "ground_station-1.csv").write_text("k\n")
    assert container_incarnation(tmp_path / "run", note) == 2


def test_a_failed_ground_station_is_an_error_and_still_torn_down(tmp_path):
    project, run = _fake_run(tmp_path, [], exit_code=3)
    with pytest.raises(ContainerError, match="exited with 3"):
        run.run()
    assert project.calls[-1][0] == "down"


def test_a_mission_that_never_ends_times_out_and_is_torn_down(tmp_path):
    project, run = _fake_run(tmp_path, [], duration_s=math.inf)
    with pytest.raises(ContainerError, match="did not finish"):
        run.run()
    assert project.calls[-1][0] == "down"


def test_no_epoch_note_is_an_error_on_the_injected_clock_and_still_torn_down(tmp_path):
    project, run = _fake_run(tmp_path, [])
    project.up = lambda: project.calls.append(("up", None, 0.0))  # the ground station never gets going
    project.exit_code = lambda service: None
    with pytest.raises(ContainerError, match="did not write"):
        run.run()  # 120 s of the fake clock, no real waiting
    assert project.calls[-1][0] == "down"


def test_a_restarted_agent_records_under_the_next_incarnation(tmp_path):
    parts = tmp_path / "parts"
    parts.mkdir()
    assert next_incarnation(tmp_path, ["robot1"]) == 0
    (parts / "agent-robot1-0.csv").write_text("k\n")
    (parts / "agent-robot10-4.csv").write_text("k\n")  # another vehicle whose id starts alike
    (parts / "agent-robot1-x-9.csv").write_text("k\n")
    assert next_incarnation(tmp_path, ["robot1"]) == 1
    (parts / "agent-robot1-1.csv").write_text("k\n")
    assert next_incarnation(tmp_path, ["robot1"]) == 2
    assert next_incarnation(None, ["robot1"]) == 0


def test_records_complete_waits_for_the_newest_incarnation_and_the_obstacle(tmp_path):
    data = minimal_mission()
    data["obstacle"] = {"id": "o", "trajectory": {"type": "hover", "position_m": [5, 5, 0]}}
    mission = mission_from_dict(data)
    parts = tmp_path / "parts"
    parts.mkdir()
    assert set(records_complete(parts, mission)) == {"agent a (no record at all)", "agent b (no record at all)", "obstacle"}
    for vid in ("a", "b"):
        (parts / f"agent-{vid}-0.csv").write_text("k\n")
        (parts / f"counters-agent-{vid}-0.json").write_text(json.dumps({"ids": [vid], "incarnation": 0}))
    (parts / "agent-b-1.csv").write_text("k\n")  # b restarted and has not finished yet
    k_end = round(mission.duration_s / mission.dt_s)
    (parts / "obstacle.csv").write_text(f"k,t_s\n0,0\n{k_end - 1},9.98\n")
    assert records_complete(parts, mission) == ["agent b", "obstacle"]
    (parts / "counters-agent-b-1.json").write_text(json.dumps({"ids": ["b"], "incarnation": 1}))
    (parts / "obstacle.csv").write_text(f"k,t_s\n0,0\n{k_end},10\n")
    assert records_complete(parts, mission) == []


GOOD = {"mission": "m", "seed": 1, "avoidance": True, "collision_free": True, "max_coordination_error_s": 0.06,
        "final_coordination_error_s": 2e-4, "final_pace": 1.0, "bound_violations": 0,
        "min_obstacle_distance_m": {"robot1": 0.52, "robot2": 1.8}, "ticks_recorded": {"robot2": 3000},
        "record": {"complete": True, "missing_ticks": {}},
        "tracking_error_m": {"robot1": {"max": 0.06, "mean": 0.01}, "robot2": {"max": 0.05, "mean": 0.01}}}


def test_verify_accepts_a_good_run_and_names_what_is_wrong():
    assert check_run(GOOD, max_coordination_error_s=0.1) == []
    bad = {**GOOD, "collision_free": False, "max_coordination_error_s": 0.3, "incomplete_records": ["obstacle"]}
    problems = check_run(bad, max_coordination_error_s=0.1)
    assert len(problems) == 3 and "collision-free" in problems[0] and "0.3" in problems[1]
    rejoined = {**GOOD, "processes": [{"ids": ["robot2"], "rejoined_at_s": {"robot2": 33.8}}]}
    assert check_run(rejoined, max_coordination_error_s=0.1, rejoined=("robot2",)) == []
    assert "did not rejoin" in check_run(GOOD, max_coordination_error_s=0.1, rejoined=("robot2",))[0]


def test_a_recorded_freeze_explains_a_large_coordination_error_but_nothing_else():
    # one scheduler stall must not fail a real-time run that stayed safe, complete and converged,
    # and only a freeze the record shows waives the bound: an unexplained lag still fails
    lagging = {**GOOD, "max_coordination_error_s": 7.35}
    assert "7.35" in check_run(lagging, max_coordination_error_s=0.1)[0]
    assert freeze_note(lagging, 0.1) is None
    frozen = {**lagging, "scheduling": {"worst_late_s": {"agent robot2": 1.9},
                                        "freezes": [{"who": "agent robot2", "t_s": 23.0, "behind_s": 7.4}]}}
    assert check_run(frozen, max_coordination_error_s=0.1) == []
    assert "agent robot2 lost 7.40 s at 23.0 s" in freeze_note(frozen, 0.1)
    assert compare(frozen, GOOD) == []
    unsafe = {**frozen, "collision_free": False, "final_coordination_error_s": 0.5}
    assert len(check_run(unsafe, max_coordination_error_s=0.1)) == 2
    # a freeze late in the run: the lag it left closes at most gamma_dot_max per second, so what
    # is left at the end is allowed, and no more (measured: 2 s lost at 74 s of 80, 0.33 s left)
    late = {**GOOD, "duration_s": 80.0, "max_coordination_error_s": 1.48, "final_coordination_error_s": 0.33,
            "final_pace": 0.802, "scheduling": {"gamma_dot_max": 0.2, "freezes": [
                {"who": "agent robot2", "t_s": 74.0, "behind_s": 2.03}]}}
    assert check_run(late, max_coordination_error_s=0.1) == []
    assert "above 0.83" in check_run({**late, "final_coordination_error_s": 0.9}, max_coordination_error_s=0.1)[0]
    assert compare(late, GOOD) == []  # the distances agree; the recovery is not an agreement question


def test_verify_checks_that_the_link_faults_took_effect():
    lossy = {**GOOD, "messages": {"received": 1000, "dropped": 300}}
    assert check_run(lossy, max_coordination_error_s=0.1, dropped=(0.25, 0.35)) == []
    assert "outside" in check_run(GOOD, max_coordination_error_s=0.1, dropped=(0.25, 0.35))[0]  # no counters
    clean = {**GOOD, "messages": {"received": 1000, "dropped": 0}}
    assert "0.0 outside" in check_run(clean, max_coordination_error_s=0.1, dropped=(0.25, 0.35))[0]


def test_two_runs_agree_within_the_tolerances():
    assert compare(GOOD, {**GOOD, "min_obstacle_distance_m": {"robot1": 0.53, "robot2": 1.79}}) == []
    far = {**GOOD, "min_obstacle_distance_m": {"robot1": 0.40, "robot2": 1.8}, "seed": 2}
    problems = compare(GOOD, far, Tolerances())
    assert any("seed" in p for p in problems) and any("robot1" in p for p in problems)
    assert compare(GOOD, {**GOOD, "final_pace": 0.95}) != []


def test_compose_file_yaml_is_plain(tmp_path):
    """A user's compose tool, whatever its version, reads the file: plain YAML, no Python tags."""
    text = (ROOT / "docker-compose.yml").read_text()
    assert "!!python" not in text
    assert yaml.safe_load(text)["version"] == "2.4"


def test_insecure_compose_says_so_and_mounts_no_secrets():
    spec = compose_spec(load_mission(DEFAULT), "./m.yaml", insecure=True)
    for name, svc in spec["services"].items():
        cmd = svc["command"]
        assert not any(":/secrets" in v for v in svc["volumes"]), name
        if name.startswith("vehicle-"):
            assert "--signing-key" not in cmd
        else:
            assert "--insecure" in cmd, name
    assert spec["services"]["agent-robot1"]["command"][spec["services"]["agent-robot1"]["command"].index("--connect") + 1] \
        == "tcp/router:7447"


def test_the_deployments_secrets_one_directory_per_service(tmp_path):
    """What `pacekeeper compose -o FILE` and `compose-run` make: each service's own, owner-only;
    the router's config carries the fleet ACL; the CA's key is nowhere."""
    import json

    from pacekeeper.deploy.compose import write_secrets
    from pacekeeper.deploy.containers import ensure_secrets

    mission = load_mission(DEFAULT)
    compose_file = tmp_path / "docker-compose.yml"
    compose_file.write_text(render(mission, relative_mission_path(DEFAULT, compose_file)), encoding="utf-8")
    made = ensure_secrets(compose_file)
    assert made == tmp_path / "secrets"
    assert ensure_secrets(compose_file) is None  # there now: kept
    dirs = {p.name: p for p in made.iterdir()}
    real = [v.id for v in mission.vehicles if not v.virtual]
    assert set(dirs) == {"router", "ground-station", "obstacle", *(f"agent-{v}" for v in real),
                         *(f"vehicle-{v}" for v in real)}
    for d in dirs.values():
        assert d.stat().st_mode & 0o777 == 0o700
        for f in d.iterdir():
            if f.suffix in (".key", ".json5") or f.name == "key.pem":
                assert f.stat().st_mode & 0o777 == 0o600, f
    assert not list(made.rglob("ca.key")) and not list(made.rglob(".pki"))
    router = json.loads((dirs["router"] / "zenoh.json5").read_text())
    assert router["access_control"]["default_permission"] == "deny"
    assert router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    agent = json.loads((dirs["agent-robot1"] / "zenoh.json5").read_text())
    assert agent["connect"]["endpoints"] == ["tls/router:7447"] and agent["mode"] == "client"
    key = (dirs["agent-robot1"] / "mavlink.key").read_text()
    assert key == (dirs["vehicle-robot1"] / "mavlink.key").read_text() == \
        (dirs["ground-station"] / "mavlink-robot1.key").read_text()
    assert key != (dirs["agent-robot2"] / "mavlink.key").read_text()
    assert not (dirs["agent-robot1"] / "mavlink-robot2.key").exists()
    # the certificate names are the ACL's subjects
    from cryptography import x509

    cn = x509.load_pem_x509_certificate((dirs["ground-station"] / "cert.pem").read_bytes()).subject.rfc4514_string()
    assert cn == "CN=ground_station"
    assert write_secrets(mission, tmp_path / "again") == tmp_path / "again"


def test_host_ports_come_from_the_environment_and_a_clash_is_one_line_before_anything_starts(tmp_path):
    """Issue: what the user sees. The compose file's host ports are variables with free defaults;
    a port in use fails compose-run before `up`, in one whole line naming the variable."""
    import socket

    from pacekeeper.deploy.containers import ContainerError, ComposeProject, check_host_ports, tail_lines
    from pacekeeper.deploy.launcher import free_port

    spec = compose_spec(load_mission(DEFAULT), "./m.yaml")
    assert spec["services"]["ground-station"]["ports"] == ["127.0.0.1:${PACEKEEPER_LIVE_PORT:-8765}:8765"]
    assert spec["services"]["vehicle-robot2"]["ports"] == ["127.0.0.1:${PACEKEEPER_GCS_PORT_ROBOT2:-14581}:14561/udp"]
    compose_file = tmp_path / "docker-compose.yml"
    compose_file.write_text(yaml.safe_dump(spec))
    free_live, free_gcs = free_port(), free_port()
    env = {"PACEKEEPER_LIVE_PORT": str(free_live), "PACEKEEPER_GCS_PORT_ROBOT1": str(free_port()),
           "PACEKEEPER_GCS_PORT_ROBOT2": str(free_gcs), "PACEKEEPER_GCS_PORT_ROBOT3": str(free_port())}
    check_host_ports(compose_file, env)  # all free: nothing said
    calls = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", free_gcs))
        with pytest.raises(ContainerError) as err:
            ComposeProject(compose_file, "t", env=env, run=lambda *a, **k: calls.append(a)).up()
    msg = str(err.value)
    assert msg == (f"host port {free_gcs}/udp of service vehicle-robot2 is in use: set PACEKEEPER_GCS_PORT_ROBOT2 "
                   "to a free port, then run again")
    assert calls == []  # nothing started
    # an engine's long error is cut at a line, never mid-word
    text = "\n".join(f"line {i} " + " ".join(["word"] * 20) for i in range(100))
    tail = tail_lines(text, 800)
    assert len(tail) <= 800 and tail.splitlines()[-1] == text.splitlines()[-1]
    assert all(line in text.splitlines() for line in tail.splitlines())


def test_compose_sets_its_modes_whatever_the_umask(tmp_path):
    """Under umask 000 (issue 24: the file came out 0666 and secrets/ 0777): the compose file
    0644, every secrets directory 0700 and every file in it 0600."""
    import os

    from pacekeeper.cli import main

    old = os.umask(0)
    try:
        assert main(["compose", str(DEFAULT), "-o", str(tmp_path / "docker-compose.yml")]) == 0
        assert main(["compose", str(DEFAULT), "-o", str(tmp_path / "new" / "deeper" / "docker-compose.yml")]) == 0
    finally:
        os.umask(old)
    assert (tmp_path / "docker-compose.yml").stat().st_mode & 0o777 == 0o644
    for d in (tmp_path / "new", tmp_path / "new" / "deeper"):  # the folders it made (0777 before)
        assert d.stat().st_mode & 0o777 == 0o755, d
    secrets = tmp_path / "secrets"
    assert secrets.stat().st_mode & 0o777 == 0o700
    paths = list(secrets.rglob("*"))
    assert paths and all(p.stat().st_mode & 0o777 == (0o700 if p.is_dir() else 0o600) for p in paths)


def test_compose_never_replaces_a_deployment_unasked(tmp_path, monkeypatch, capsys):
    """By default it writes under deploy/<mission>/ (folders made); an existing compose file or
    secrets/ there is replaced only with --force; -o into missing folders makes them."""
    from pacekeeper.cli import main

    monkeypatch.chdir(tmp_path)
    mission = load_mission(DEFAULT)
    assert main(["compose", str(DEFAULT)]) == 0
    made = tmp_path / "deploy" / mission.name / "docker-compose.yml"
    assert made.exists() and (made.parent / "secrets").is_dir()
    made.write_text("# mine\n")
    assert main(["compose", str(DEFAULT)]) == 2
    assert "already exist" in capsys.readouterr().err and made.read_text() == "# mine\n"
    assert main(["compose", str(DEFAULT), "--force"]) == 0 and made.read_text() != "# mine\n"
    deep = tmp_path / "a" / "b" / "fleet.yml"
    assert main(["compose", str(DEFAULT), "-o", str(deep)]) == 0 and deep.exists()

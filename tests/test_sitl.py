"""Real ArduPilot SITL (marker ``sitl``): the agent flies ArduCopter unchanged, judged on the
autopilot's own telemetry, read by the test on a second serial port of each SITL, never on what
the agent says. The binaries come from ``PACEKEEPER_SITL_DIR`` (``arducopter``, ``ardurover``
and their default parameter files); without it these tests skip, saying so."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from coordination.geo import DEFAULT_HOME
from coordination.mission import mission_from_dict

from .conftest import load_yaml

SITL_DIR = Path(os.environ["PACEKEEPER_SITL_DIR"]) if os.environ.get("PACEKEEPER_SITL_DIR") else None

pytestmark = [
    pytest.mark.sitl, pytest.mark.slow, pytest.mark.mavlink, pytest.mark.zenoh,
    pytest.mark.skipif(SITL_DIR is None or not (SITL_DIR / "arducopter").exists(),
                       reason="PACEKEEPER_SITL_DIR is unset or holds no arducopter: these fly real ArduPilot SITL "
                              "(docs/autopilots.md says how to build it)"),
]


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_instances(n: int, taken: set | None = None) -> list[int]:
    """SITL instances (``-I``) whose TCP ports (5760, 5762, 5763 + 10 I) are free on loopback."""
    out, taken = [], set(taken or ())
    for i in range(20, 200):
        if i not in taken and all(_tcp_free(5760 + 10 * i + d) for d in (0, 2, 3)):
            out.append(i)
            if len(out) == n:
                return out
    raise RuntimeError("no free SITL instance ports on loopback")


BOOT_SPEEDUP = 10  # SIM_SPEEDUP until the pre-arm checks pass (ArduPilot's autotest boots faster still)


class Sitl:
    """One ArduPilot SITL process, started in its own folder, stopped by its PID."""

    def __init__(self, binary: str, model: str, defaults: str, instance: int, workdir: Path,
                 home=DEFAULT_HOME, heading_deg: float = 0.0):
        self.instance, self.workdir = instance, workdir
        workdir.mkdir(parents=True, exist_ok=True)
        lat, lon, alt = home
        self.argv = [str(SITL_DIR / binary), "-w", "--model", model, "--speedup", "1", "--slave", "0",
                     "--defaults", str(SITL_DIR / defaults), "--sim-address=127.0.0.1", f"-I{instance}",
                     "--home", ",".join(f"{x:.6f}".rstrip("0").rstrip(".") for x in (lat, lon, alt, heading_deg))]
        self.proc = None

    @property
    def serial0(self) -> str:
        return f"tcp:127.0.0.1:{5760 + 10 * self.instance}"

    @property
    def serial1(self) -> str:
        return f"tcp:127.0.0.1:{5762 + 10 * self.instance}"

    @property
    def serial2(self) -> str:
        return f"tcp:127.0.0.1:{5763 + 10 * self.instance}"

    def start(self) -> "Sitl":
        log = open(self.workdir / "sitl.log", "wb")
        self.proc = subprocess.Popen(self.argv, cwd=self.workdir, stdout=log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        log.close()
        deadline = time.monotonic() + 30.0
        while _tcp_free(5760 + 10 * self.instance):  # serial 0 listens once it is up
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"SITL -I{self.instance} did not start: {(self.workdir / 'sitl.log').read_text()[-500:]}")
            time.sleep(0.1)
        self._boot_fast()
        return self

    def _boot_fast(self, timeout_s: float = 60.0) -> None:
        """Until its pre-arm checks pass (the EKF has an absolute position after about 40 s of
        vehicle time) the SITL runs at ``SIM_SPEEDUP`` BOOT_SPEEDUP, as MAVProxy's
        sitl_autospeedup module does; then at 1 again, read back, before any test flies: every
        flight here is real time, as the argv (``--speedup 1``) the docs give says."""
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(self.serial0, source_system=245, source_component=190)
        try:
            if conn.wait_heartbeat(timeout=30) is None:
                raise RuntimeError(f"SITL -I{self.instance}: no heartbeat on serial 0")
            self._speedup(conn, BOOT_SPEEDUP)
            deadline, asked = time.monotonic() + timeout_s, 0.0
            while True:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"SITL -I{self.instance}: pre-arm checks still failing after {timeout_s:g} s")
                if time.monotonic() - asked > 0.5:
                    asked = time.monotonic()
                    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                               mavutil.mavlink.MAVLINK_MSG_ID_SYS_STATUS, 0, 0, 0, 0, 0, 0)
                m = conn.recv_match(type="SYS_STATUS", blocking=True, timeout=0.5)
                if m is not None and m.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK:
                    break
            self._speedup(conn, 1)
        finally:
            conn.close()

    def _speedup(self, conn, factor: int) -> None:
        for _ in range(10):
            conn.param_set_send("SIM_SPEEDUP", factor)
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            while m is not None and m.param_id != "SIM_SPEEDUP":
                m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if m is not None and m.param_value == factor:
                return
        raise RuntimeError(f"SITL -I{self.instance}: SIM_SPEEDUP did not become {factor}")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Observer(threading.Thread):
    """The autopilot's own position (LOCAL_POSITION_NED, as ENU) on its second serial port,
    stamped with this machine's monotonic clock, as a ground-control station would see it."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.samples, self.stop_event = url, [], threading.Event()

    def run(self) -> None:
        from pymavlink import mavutil

        conn = None
        while conn is None and not self.stop_event.is_set():
            try:
                conn = mavutil.mavlink_connection(self.url, source_system=246, source_component=190,
                                                  autoreconnect=True)
            except OSError:
                time.sleep(0.5)
        asked = 0.0
        while not self.stop_event.is_set():
            if time.monotonic() - asked > 5.0:  # the stream, asked for (again: a reboot forgets it)
                asked = time.monotonic()
                conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000, 0, 0, 0, 0, 0)
            m = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.5)
            if m is not None:
                self.samples.append((time.monotonic(), m.y, m.x, -m.z))
        conn.close()

    def finish(self) -> np.ndarray:
        self.stop_event.set()
        self.join(timeout=5)
        return np.array(self.samples).reshape(-1, 4)


@pytest.fixture
def copters(tmp_path):
    sitls = [Sitl("arducopter", "+", "copter.parm", i, tmp_path / f"sitl-{i}") for i in _free_instances(2)]
    try:
        yield [s.start() for s in sitls]
    finally:
        for s in sitls:
            s.stop()


def _tracking_on_own_telemetry(run_dir: Path, mission, vid: str, seen: np.ndarray, t_from_s: float = 5.0):
    """Distances [m] between where the autopilot said it was and the plan at the agent's gamma,
    from ``t_from_s`` (after the climb) to the end."""
    import csv

    epoch = json.loads((run_dir / "parts" / "epoch.json").read_text())
    t_obs = (seen[:, 0] - epoch["epoch_monotonic_s"]) * epoch["speedup"]
    with (run_dir / "timeseries.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["vehicle"] == vid and r["gamma"]]
    t = np.array([float(r["t_s"]) for r in rows])
    g = np.array([float(r["gamma"]) for r in rows])
    keep = (t_obs >= t_from_s) & (t_obs <= t[-1])
    gamma = np.interp(t_obs[keep], t, g)
    plan = mission.vehicle(vid).trajectory.position_enu_m(gamma)
    return np.linalg.norm(seen[keep, 1:4] - plan, axis=1)


def _signed(sitl: Sitl, path: Path) -> str:
    """A fresh key, set on the autopilot over its serial 0 (``pacekeeper keys``), as a file."""
    from pacekeeper.cli import main

    assert main(["keys", "new", str(path)]) == 0
    assert main(["keys", "setup", "--vehicle", sitl.serial0, "--key", str(path)]) == 0
    return str(path)


DOCS = Path(__file__).resolve().parents[1] / "docs" / "autopilots.md"


def doc_example(name: str) -> list[str]:
    """The commands of a worked example in docs/autopilots.md (the bash block after its marker),
    continuation lines joined."""
    text = DOCS.read_text(encoding="utf-8")
    block = text[text.index(f"<!-- worked example {name}:"):]
    block = block[block.index("```bash\n") + len("```bash\n"):]
    block = block[:block.index("```")]
    return [line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]


def as_written(commands: list[str], sitls: list, cwd: Path) -> list[list[str]]:
    """A worked example run as written: its SITL lines must be exactly what ``sitls`` run (only
    ``$SITL`` and ``-I`` differ: the test picks free instances), its ``mkdir`` is done, and its
    ``pacekeeper`` commands come back as argv lists, their ports moved to those instances."""
    import re
    import shlex

    ports = {str(5760 + 10 * i + d): str(5760 + 10 * s.instance + d) for i, s in enumerate(sitls) for d in (0, 2, 3)}
    started = [c for c in commands if c.startswith("(cd ")]
    assert len(started) == len(sitls), started
    for line, sitl in zip(started, sitls):
        m = re.fullmatch(r"\(cd (\S+) && (.+) &\)", line)
        assert m, line
        argv = shlex.split(m.group(2).replace("$SITL", str(SITL_DIR)))
        assert [f"-I{sitl.instance}" if re.fullmatch(r"-I\d+", a) else a for a in argv] == sitl.argv
    out = []
    for line in commands:
        if line.startswith("mkdir "):
            for d in shlex.split(line)[2:]:
                (cwd / d).mkdir(parents=True, exist_ok=True)
        elif line.startswith("pacekeeper "):
            for part in line.split(" && "):
                out.append([re.sub(r"127\.0\.0\.1:(\d+)", lambda m: "127.0.0.1:" + ports.get(m.group(1), m.group(1)), a)
                            for a in shlex.split(part)])
        else:
            assert line.startswith("(cd "), f"a line the test cannot run as written: {line}"
    return out


def pacekeeper_cli(argv: list[str], cwd: Path, timeout_s: float) -> int:
    """One ``pacekeeper`` command line, run as a user runs it (the installed script) in ``cwd``;
    on a timeout it is interrupted (it stops its own children) and waited for, by its PID."""
    import shutil
    import sys

    exe = shutil.which("pacekeeper")
    cmd = [exe, *argv[1:]] if exe else [sys.executable, "-c", "import sys; from pacekeeper.cli import main; "
                                                            "sys.exit(main(sys.argv[1:]))", *argv[1:]]
    proc = subprocess.Popen(cmd, cwd=cwd)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise


def user_folder(tmp_path: Path) -> Path:
    """Where the worked examples run: a folder with the project's configs/, as a clone is."""
    from .conftest import CONFIGS

    home = tmp_path / "user"
    home.mkdir()
    (home / "configs").symlink_to(CONFIGS)
    return home


def the_run(home: Path) -> Path:
    runs = sorted((home / "runs").glob("*-run-*"))
    assert len(runs) == 1, runs
    return runs[0]


@pytest.mark.timeout(120)
def test_a_signed_autopilot_refuses_unsigned_links_and_answers_signed_ones(tmp_path, copters):
    """ArduCopter SITL given a key with ``pacekeeper keys setup``: on serial 1, a command
    without the key gets no answer, the same command signed with it is accepted."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from mavlinkio.connection import MavConnection
    from mavlinkio.signing import read_key

    key = read_key(_signed(copters[0], tmp_path / "drone.key"))

    def asks(signing_key):
        with MavConnection(copters[0].serial1, sysid=251, signing_key=signing_key) as link:
            for _ in range(3):
                ack = link.command(1, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                   timeout_s=2.0)
                if ack is not None:
                    return ack.result
        return None

    assert asks(None) is None
    assert asks(key) == mavlink.MAV_RESULT_ACCEPTED


@pytest.mark.timeout(420)
def test_paper_71_on_two_arducopter_sitls(tmp_path, copters):
    """Both drones of 7.1 on ArduCopter SITL, each given its signing key: the agents on serial
    1 and the ground station's own link (the record's truth) on serial 2, both signed, this
    test's observer on serial 0 (which ArduPilot takes unsigned, as a USB link): each arms, takes
    off and flies its circle; on the autopilots' own telemetry each is within 0.3 m of its plan
    on average (measured 2026-12-20: 0.032-0.033 m, max 0.057 m), and the coordination is the
    simulated run's. Each goes to the start of its path before it says it is ready: both SITLs
    start at one home, and had met at 0.07 m at mission time 0."""
    from sim.simulator import Options, simulate

    mission = mission_from_dict(load_yaml("paper-7.1-time-coordination.yaml"))
    ids = ("drone1", "drone2")
    home = user_folder(tmp_path)
    commands = as_written(doc_example("7.1"), copters, home)  # docs/autopilots.md's, as written
    *keys, run = commands
    assert [c[:2] for c in keys] == [["pacekeeper", "keys"]] * 4 and run[:2] == ["pacekeeper", "run"]
    for argv in keys:
        assert pacekeeper_cli(argv, home, 60) == 0
    observers = {vid: Observer(s.serial0) for vid, s in zip(ids, copters)}  # channel 0 takes unsigned
    for o in observers.values():
        o.start()
    try:
        code = pacekeeper_cli(run, home, 330)
    finally:
        seen = {vid: o.finish() for vid, o in observers.items()}
    run_dir = the_run(home)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert code == 0, summary.get("verdict")
    assert summary["failed_processes"] == [] and summary["record"]["complete"], summary["record"]
    assert summary["record"]["truth"] == {"drone1": "autopilot", "drone2": "autopilot"}
    assert all(summary["tracking_error_m"][vid]["mean"] < 0.3 for vid in ids), summary["tracking_error_m"]
    assert summary["collision_free"]
    sim = simulate(mission, Options(baseline=False)).summary
    assert summary["final_coordination_error_s"] < max(0.01, 10 * sim["final_coordination_error_s"])
    assert summary["max_coordination_error_s"] < sim["max_coordination_error_s"] + 0.05
    for vid, samples in seen.items():
        assert len(samples) > 500, (vid, len(samples))  # 20 Hz over a minute, from the autopilot itself
        d = _tracking_on_own_telemetry(run_dir, mission, vid, samples)
        print(f"{vid} on its own telemetry: mean {d.mean():.3f} m, max {d.max():.3f} m over {d.size} samples; "
              f"the summary's (the ground station's link): {summary['tracking_error_m'][vid]}")
        assert d.size > 500 and float(d.mean()) < 0.3, (vid, float(d.mean()), float(d.max()))


@pytest.mark.timeout(420)
def test_a_dead_autopilot_makes_the_run_incomplete_naming_it(tmp_path, copters):
    """drone2's SITL killed (SIGKILL, by its PID) 20 s into 7.1: the run is INCOMPLETE (exit 4),
    naming drone2 and when it went quiet; never complete and collision-free on its last word."""
    from pacekeeper.deploy.launcher import Launch
    from pacekeeper.report.verify import EXIT_INCOMPLETE, verdict

    data = load_yaml("paper-7.1-time-coordination.yaml")
    data["duration_s"] = 35
    mission = mission_from_dict(data)
    out = tmp_path / "run"
    launch = Launch(mission, out, speedup=1.0, clock="realtime", report=False,
                    external_vehicles={vid: s.serial0 for vid, s in zip(("drone1", "drone2"), copters)})

    def kill_at_20s():
        note = out / "parts" / "epoch.json"
        while True:
            try:
                epoch = json.loads(note.read_text())["epoch_monotonic_s"]
                break
            except (OSError, ValueError, KeyError):
                time.sleep(0.1)
        time.sleep(max(0.0, epoch + 20.0 - time.monotonic()))
        copters[1].proc.kill()

    killer = threading.Thread(target=kill_at_20s, daemon=True)
    killer.start()
    summary = launch.run()
    killer.join(timeout=5)
    code, reason = verdict(summary)
    assert code == EXIT_INCOMPLETE, reason
    assert "drone2" in reason and "nothing from it after t = " in reason, reason
    quiet = summary["record"]["silent_from_s"]["drone2"]
    assert 19.0 <= quiet <= 21.5, quiet
    assert "drone1" not in summary["record"]["missing_ticks"]


@pytest.fixture
def rover(tmp_path):
    if not (SITL_DIR / "ardurover").exists():
        pytest.skip("PACEKEEPER_SITL_DIR holds no ardurover")
    sitl = Sitl("ardurover", "rover", "rover.parm", _free_instances(1)[0], tmp_path / "sitl-rover")
    try:
        yield sitl.start()
    finally:
        sitl.stop()


@pytest.mark.timeout(480)
def test_paper_72_with_robot1_on_ardurover_sitl(tmp_path, rover):
    """7.2 with robot1, the protected robot, on ArduRover SITL (the rest simulated), judged on
    the autopilot's own telemetry through the ground station's link: collision-free, and within
    0.2 m of its plan on average over the whole run and from 20 s. ArduRover drops a target's
    velocity when it carries a position, so the mission asks the agent to send it velocities
    (``rover_targets: velocity``), which also gives the rover a rolling start: it rolls along
    its path carried backwards for 12 s before t = 0 (``Mission.lead_in_s``), where it had
    waited at its start circling (0.33 m off), faced the wrong way and U-turned for 10 s.
    Measured 2026-12-22: 0.072 m mean over the run (0.076 m in the first 20 s), against 0.30 m
    without the rolling start and 1.72 m before the velocity targets."""
    import csv

    home = user_folder(tmp_path)
    commands = as_written(doc_example("7.2"), [rover], home)  # docs/autopilots.md's, as written
    *keys, run = commands
    for argv in keys:
        assert pacekeeper_cli(argv, home, 60) == 0
    assert "rover_targets=velocity" in run[-1]  # what check --sitl advises for ArduRover
    code = pacekeeper_cli(run, home, 330)
    run_dir = the_run(home)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert code == 0, summary.get("verdict")
    assert summary["failed_processes"] == [] and summary["record"]["complete"], summary["record"]
    assert summary["record"]["truth"]["robot1"] == "autopilot"
    assert summary["collision_free"], (summary["min_obstacle_distance_m"], summary["min_separation_m"])
    with (run_dir / "timeseries.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["vehicle"] == "robot1" and r["x_m"] and r["target_x_m"]
                and float(r["t_s"]) >= 20.0]
    err = [math.dist((float(r["x_m"]), float(r["y_m"])), (float(r["target_x_m"]), float(r["target_y_m"]))) for r in rows]
    print(f"robot1 on ArduRover from 20 s: mean {sum(err) / len(err):.3f} m, max {max(err):.3f} m; "
          f"whole run: {summary['tracking_error_m']['robot1']}")
    assert len(err) > 500 and sum(err) / len(err) < 0.2  # the record at 10 Hz
    assert summary["tracking_error_m"]["robot1"]["mean"] < 0.2, summary["tracking_error_m"]  # the whole run


@pytest.mark.timeout(420)
def test_an_agent_restarted_mid_flight_joins_its_flying_copter(tmp_path, copters):
    """7.1 on two ArduCopter SITLs, drone2's agent SIGKILLed at 25 s and started again at 35 s.
    While it is down the ground station, on its own link to the autopilot, publishes drone2's
    state from its telemetry (a proxy) and holds the copter (BRAKE); the new agent joins the
    copter as it is, armed and flying, without arming or taking off again, takes its mode back
    and gamma up from where it is, and the station hands it back. Judged on
    the autopilots' own telemetry: complete, collision-free, the fleet together again by the
    end (measured 2026-12-20: 557 proxied ticks, rejoined at 36.1 s 6.2 s behind the fleet,
    final coordination error 0.018 s, drone2 0.14 m mean from its plan)."""
    from pacekeeper.deploy.launcher import Launch, ProcessFault

    data = load_yaml("paper-7.1-time-coordination.yaml")
    data["duration_s"] = 60
    mission = mission_from_dict(data)
    ids = ("drone1", "drone2")
    out = tmp_path / "run"
    # on serial 0, which SITL waits for before it starts: the test's own view of each autopilot
    observers = [Observer(s.serial0) for s in copters]
    for o in observers:
        o.start()
    try:
        summary = Launch(mission, out, speedup=1.0, clock="realtime", report=False,
                         faults=[ProcessFault.parse("kill:drone2@25:restart@35", mission)],
                         external_vehicles={vid: s.serial1 for vid, s in zip(ids, copters)},
                         external_gcs={vid: s.serial2 for vid, s in zip(ids, copters)}).run()
    finally:
        seen = [o.finish() for o in observers][1]
    assert summary["record"]["complete"] and summary["collision_free"], (summary["record"], summary["min_separation_m"])
    events = [(e["event"], e["who"]) for e in summary["fleet_events"]]
    assert ("left", "drone2") in events and events.count(("joined", "drone2")) >= 2, events
    # held through the station's own link while the agent was gone, and handed back once it was back
    assert events.index(("left", "drone2")) < events.index(("held", "drone2")) < events.index(("handed back", "drone2"))
    gs = json.loads((out / "parts" / "counters-ground_station.json").read_text())
    assert gs["proxied_ticks"]["drone2"] > 200  # 10 s down, less the staleness horizon, at 50 Hz
    log = (out / "logs" / "agent-drone2.log").read_text()
    reborn = log[log.rindex("vehicle sysid"):] if log.count("vehicle sysid") > 1 else log
    assert "already armed and flying: joining it as it is" in log
    assert "rejoined at t=" in log
    assert "taking off" not in reborn.lower() and "arming" not in reborn.split("joining it as it is")[-1].lower()
    # the copter stood while nobody drove it: from 5 s after the kill to the restart, on its own telemetry
    epoch = json.loads((out / "parts" / "epoch.json").read_text())
    t = (seen[:, 0] - epoch["epoch_monotonic_s"]) * epoch["speedup"]
    idle = seen[(t >= 30.0) & (t <= 35.0), 1:4]
    assert len(idle) > 50 and float(np.ptp(idle[:, :2], axis=0).max()) < 0.3, np.ptp(idle, axis=0)
    assert summary["final_coordination_error_s"] < 0.5, summary["final_coordination_error_s"]


@pytest.mark.timeout(420)
@pytest.mark.disputed  # while the pilot has it, the agent's gamma runs on where the copter does not
def test_a_pilot_on_a_second_mavproxy_link_takes_the_copter_and_gives_it_back(tmp_path, copters):
    """7.1 on two ArduCopter SITLs. At mission time 20 s a pilot on MAVProxy (drone1's serial 0,
    a link of its own) switches drone1 to LOITER, and at 30 s back to GUIDED: the agent yields
    (stops sending targets, says so), LOITER holds the copter where the pilot took it, and the
    agent takes it back and rejoins from where it is; the run ends collision free and
    coordinated, judged on the autopilots' own telemetry (the ground station's links)."""
    import csv

    from pacekeeper.deploy.launcher import Launch

    from .test_clients import MavProxy

    mission = mission_from_dict(load_yaml("paper-7.1-time-coordination.yaml"))
    ids = ("drone1", "drone2")
    out = tmp_path / "run"
    modes, errors = [], []
    # on serial 0, which SITL waits for before it starts: the pilot's MAVProxy on drone1, an
    # observer on drone2
    (tmp_path / "pilot").mkdir()
    mp = MavProxy(5760 + 10 * copters[0].instance, tmp_path / "pilot", modules="mode,rc")
    observer = Observer(copters[1].serial0)
    observer.start()

    def pilot():
        try:
            epoch = out / "parts" / "epoch.json"
            deadline = time.monotonic() + 240
            while not epoch.exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            ep = json.loads(epoch.read_text())
            at = lambda t_s: ep["epoch_monotonic_s"] + t_s / ep["speedup"]  # noqa: E731
            for t_s, mode in ((20.0, "LOITER"), (30.0, "GUIDED")):
                time.sleep(max(0.0, at(t_s) - time.monotonic()))
                if mode == "LOITER":
                    # sticks centred, as a pilot holds them: SITL's RC throttle is otherwise at
                    # its floor, which LOITER reads as "descend" (it landed and disarmed, seen)
                    mp.say("rc 3 1500")
                    time.sleep(0.3)
                mp.say(f"mode {mode}")
                modes.append((round((time.monotonic() - ep["epoch_monotonic_s"]) * ep["speedup"], 2), mode))
        except Exception as exc:  # said by the test, not lost in a thread
            errors.append(exc)

    th = threading.Thread(target=pilot, daemon=True)
    th.start()
    try:
        summary = Launch(mission, out, speedup=1.0, clock="realtime", report=False,
                         external_vehicles={vid: s.serial1 for vid, s in zip(ids, copters)},
                         external_gcs={vid: s.serial2 for vid, s in zip(ids, copters)}).run()
    finally:
        th.join(timeout=30)
        mp.close()
        observer.finish()
    assert not errors, errors
    assert [m for _, m in modes] == ["LOITER", "GUIDED"], modes
    counters = json.loads((out / "parts" / "counters-agent-drone1-0.json").read_text())
    flight = counters["flight"]["drone1"]
    print(f"pilot at {modes}; drone1's flight {flight}; rejoined {counters['rejoined_at_s']}; coordination max "
          f"{summary['max_coordination_error_s']:.3f} s, final {summary['final_coordination_error_s']:.4f} s; "
          f"tracking {summary['tracking_error_m']}")
    assert flight["yields"] == 1 and flight["regained"] == 1, flight
    # the pilot had it: LOITER held it where it was, in the air (the ground station's own link)
    epoch = json.loads((out / "parts" / "epoch.json").read_text())
    with (out / "parts" / "autopilot-drone1.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh)]
    t = (np.array([float(r["mono_s"]) for r in rows]) - epoch["epoch_monotonic_s"]) * epoch["speedup"]
    xyz = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in rows])
    held = xyz[(t >= 22.0) & (t <= 29.5)]
    print(f"drone1 under the pilot (22-29.5 s): moved {np.ptp(held[:, :2], axis=0)} m, up {held[:, 2].min():.2f} m")
    assert len(held) > 30 and float(np.ptp(held[:, :2], axis=0).max()) < 0.5 and held[:, 2].min() > 0.5
    back = counters["rejoined_at_s"]["drone1"]
    assert back is not None and 30.0 <= back <= 40.0  # took the copter back and rejoined from where it was
    assert summary["failed_processes"] == [] and summary["record"]["complete"], summary["record"]
    assert summary["record"]["truth"] == {"drone1": "autopilot", "drone2": "autopilot"}
    assert summary["collision_free"]
    assert summary["final_coordination_error_s"] < 0.1  # caught up again within the bounds of eq. 5
    # while the pilot had it the agent's gamma ran on and the copter stood: the ground station
    # disputed the agent's word a second or two after the pilot took it, until it was back (seen:
    # 22.4-31.1 s), and the fleet flew on where drone1 really was (docs/law.md, disputed states)
    (span,) = summary["disputes"]["drone1"]
    assert 21.0 <= span["from_s"] <= 24.0 and 30.0 <= span["until_s"] <= 34.0, span
    assert list(summary["disputes"]) == ["drone1"]

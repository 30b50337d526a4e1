"""``pacekeeper run``: a whole mission as separate OS processes on loopback.

Starts an embedded Zenoh router (a zenoh-python session in router mode), the ground station,
the obstacle and the agents, each its own process connected to the router on a free loopback
port with multicast scouting off. Shows progress, injects process faults (kill and restart an
agent, stop the ground station) at mission times, stops every child by its PID at the end or
on Ctrl-C (SIGINT first, SIGKILL only if it does not exit), and merges the records.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from agent.process import process_name
from coordination.mission import Mission, MissionError
from pacekeeper.report.merge import baseline_for, merge_run, wants_baseline
from fleetlink.clock import ClockError, ClockFault
from pacekeeper.missionfile import dump_mission, with_clock
from fleetlink.lockstep import release_held_tick
from fleetlink.runtime import PARENT_ENV
from records.run_dir import Parts, clear_run_dir, last_rows
from fleetlink.security import (FleetPki, client_config, fleet_grants, router_acl, router_config, write_config,
                                write_secret)
from mavlinkio.signing import mission_signing_keys, new_key
from fleetlink.wire import DEFAULT_PREFIX, Keys

GROUND_STATION = "ground_station"


class LaunchError(RuntimeError):
    """The mission could not be run as processes."""


@dataclass(frozen=True)
class ProcessFault:
    action: str  # kill | stop | pause
    target: str  # agent id or ground_station
    at_s: float
    restart_s: float | None = None  # kill: start it again then; pause: resume it then (SIGCONT)

    @classmethod
    def parse(cls, text: str, mission: Mission) -> "ProcessFault":
        """``kill:ID@T[:restart@T2]``, ``pause:ID@T:resume@T2`` (SIGSTOP, SIGCONT: a frozen
        process) or ``stop:ground_station@T`` (mission seconds)."""
        try:
            head, *rest = text.replace(":resume@", ":restart@").split(":restart@")
            action, target_at = head.split(":", 1)
            target, at = target_at.split("@", 1)
            fault = cls(action, target, float(at), float(rest[0]) if rest else None)
        except ValueError:
            raise MissionError("--fault", text, "expected kill:ID@T[:restart@T2], pause:ID@T:resume@T2, "
                                                "stop:ground_station@T, clock:ID+0.5s or lie:ID+1.0@T") from None
        fault.check(mission, "--fault", text)
        return fault

    def check(self, mission: Mission, source: str, field_name: str) -> None:
        if self.action not in ("kill", "stop", "pause"):
            raise MissionError(source, field_name, f"unknown action {self.action!r} (kill, pause, stop, clock or lie)")
        if self.action == "pause" and self.target == GROUND_STATION:
            raise MissionError(source, field_name, "the ground station can be killed (and restarted) or stopped")
        if self.action in ("kill", "pause") and self.target not in mission.ids and self.target != GROUND_STATION:
            raise MissionError(source, field_name, f"unknown agent {self.target!r}")
        if self.action in ("kill", "pause") and self.target in mission.ids and mission.vehicle(self.target).virtual:
            raise MissionError(source, field_name, f"{self.target!r} is virtual (hosted by the ground station): stop the ground station instead")
        if self.action == "stop" and self.target != GROUND_STATION:
            raise MissionError(source, field_name, "only the ground station can be stopped")
        if self.action == "pause" and self.restart_s is None:
            raise MissionError(source, field_name, "a pause needs its resume: pause:ID@T:resume@T2")
        if self.restart_s is not None and self.restart_s <= self.at_s:
            raise MissionError(source, field_name, "restart must come after the kill")
        for t in (self.at_s, self.restart_s):
            if t is not None and not 0 <= t <= mission.duration_s:
                raise MissionError(source, field_name, f"{t:g} s is outside the mission (0 to {mission.duration_s:g} s)")


def clock_faults_of(mission: Mission, specs: list[str]) -> list[ClockFault]:
    """The clock faults of ``--fault clock:...`` and of the mission's process_faults (action
    clock), each on a real vehicle, one per vehicle."""
    out = []
    for spec in specs:
        try:
            out.append(ClockFault.parse(spec))
        except ClockError as exc:
            raise MissionError("--fault", spec, str(exc)) from None
    for f in mission.resolved.get("process_faults") or []:
        if f.get("action") == "clock":
            out.append(ClockFault(f["target"], float(f.get("offset_s") or 0.0), float(f.get("drift_ppm") or 0.0)))
    seen = set()
    for f in out:
        if f.target not in mission.ids or mission.vehicle(f.target).virtual:
            raise MissionError("--fault", f.spec(), f"unknown or virtual agent {f.target!r} "
                                                     "(the ground station's clock is the reference)")
        if f.target in seen:
            raise MissionError("--fault", f.spec(), f"a second clock fault for {f.target!r}")
        seen.add(f.target)
    return out


def lies_of(mission: Mission, specs: list[str]) -> list:
    """The insiders' lies of ``--fault lie:...`` (agent.lie.StateLie), each on a real vehicle,
    one per vehicle."""
    from agent.lie import LieError, StateLie

    out, seen = [], set()
    for spec in specs:
        try:
            lie = StateLie.parse(spec)
        except LieError as exc:
            raise MissionError("--fault", spec, str(exc)) from None
        if lie.target not in mission.ids or mission.vehicle(lie.target).virtual:
            raise MissionError("--fault", spec, f"unknown or virtual agent {lie.target!r}")
        if lie.target in seen:
            raise MissionError("--fault", spec, f"a second lie for {lie.target!r}")
        if lie.from_s > mission.duration_s:
            raise MissionError("--fault", spec, f"{lie.from_s:g} s is outside the mission (0 to {mission.duration_s:g} s)")
        seen.add(lie.target)
        out.append(lie)
    return out


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no log)"
    return lines[-1].strip() if lines else "(empty log)"


def _ready_missing(out: Path) -> list[str]:
    try:
        return list(json.loads((out / "parts" / "ready.json").read_text()).get("missing") or [])
    except (OSError, ValueError):
        return []


_PORTS_GIVEN: set[int] = set()


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port() -> int:
    """A loopback port free for both TCP and UDP, below the kernel's ephemeral range.

    A port the kernel hands out as ephemeral (bind to 0) can be taken again, between our probe and
    the child's bind, by any socket that connects or sends from an unbound address (our own agents
    and ground station do that); below the range only an explicit bind can take it."""
    low, high = 10000, _ephemeral_low() - 1
    rng = random.SystemRandom()
    for _ in range(1000):
        port = rng.randrange(low, high)
        if port in _PORTS_GIVEN:
            continue
        try:
            for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
                with socket.socket(socket.AF_INET, kind) as s:
                    s.bind(("127.0.0.1", port))
        except OSError:
            continue
        _PORTS_GIVEN.add(port)
        return port
    raise LaunchError("no free loopback port below the ephemeral range")


def port_is_free(port: int, host: str = "127.0.0.1", kind: int = socket.SOCK_STREAM) -> bool:
    """Whether a port (TCP, or UDP with ``kind=SOCK_DGRAM``) can be bound here now: a server the
    user asked for, checked before anything starts."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class Child:
    name: str
    argv: list
    log_path: Path
    proc: subprocess.Popen | None = None
    incarnation: int = 0
    expected_exit: bool = True
    pids: list = field(default_factory=list)  # every process started for this child, restarts included

    def start(self, extra: list | None = None) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("ab")
        # PARENT_ENV: the child stops if this launcher dies without stopping it (fleetlink.runtime)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())}
        self.proc = subprocess.Popen(self.argv + (extra or []), stdout=log, stderr=subprocess.STDOUT, env=env,
                                     stdin=subprocess.DEVNULL)
        self.pids.append(self.proc.pid)
        log.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGINT, then SIGKILL if it has not exited: always by PID."""
        if not self.alive():
            return
        self.proc.send_signal(signal.SIGCONT)  # a paused child cannot handle SIGINT
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5.0)


@dataclass
class Launch:
    mission: Mission
    out_dir: Path
    speedup: float = 4.0
    faults: list = field(default_factory=list)
    clock_faults: list = field(default_factory=list)  # ClockFault: an agent process on a wrong clock
    lies: list = field(default_factory=list)  # agent.lie.StateLie: an insider's agent lying about its gamma
    agents_per_process: int = 1
    avoidance: bool | None = None
    progress: Callable[[float], None] | None = None
    ready_timeout_s: float = 120.0  # real seconds for every process to come up before the launch fails
    mavlink: bool = True  # simulated MAVLink vehicles, commanded by the agents over MAVLink 2
    insecure: bool = False  # plain TCP, no certificates, no access control (said on every start)
    pki_dir: Path | None = None  # the user's fleet CA and certificates; default: a fresh CA per run
    external_vehicles: dict = field(default_factory=dict)  # vid -> MAVLink URL of an autopilot not spawned here
    external_gcs: dict = field(default_factory=dict)  # vid -> the ground station's own MAVLink URL to that autopilot
    # vid -> the signing key file of an external autopilot (set on it with ``pacekeeper keys setup``):
    # every process that talks to it signs with it
    external_keys: dict = field(default_factory=dict)
    # False: the summary and the truth record only, no plots and no simulated run without
    # avoidance beside it (for callers that judge the truth alone: 2-3 s less a run)
    report: bool = True
    live_port: int | None = None  # the ground station serves the fleet live on a Foxglove WebSocket here
    clock: str | None = None  # lockstep | realtime; None: the mission's clock.mode (auto: lockstep if all simulated)
    # where each process listens, once ``run`` has chosen: "router", "traffic" (the ground station's
    # ADS-B port), "vehicle-ID" and "gcs-ID" -> (host, port); for tools and tests that look in
    endpoints: dict = field(default_factory=dict, init=False, repr=False)

    def clock_mode(self) -> str:
        """lockstep or realtime: a mission's ``auto`` is lockstep when every vehicle is simulated."""
        mode = self.clock or self.mission.clock.mode
        if mode == "auto":  # a clock fault is a test of the hosts' clocks: realtime is what it tests
            mode = "realtime" if self.external_vehicles or self.clock_faults else "lockstep"
        if mode == "lockstep" and self.external_vehicles:
            raise LaunchError("lockstep needs every vehicle simulated: a real autopilot keeps its own time "
                              "(--clock realtime)")
        if mode == "lockstep" and self.clock_faults:
            raise LaunchError("a clock fault tests the hosts' clocks, which lockstep does not read (--clock realtime)")
        return mode

    def _members(self, groups: list[list[str]]) -> list[str]:
        """The lockstep clock's participants, by certificate name."""
        m = self.mission
        vehicles = [f"vehicle-{v}" for g in groups for v in g] if self.mavlink else []
        return ([GROUND_STATION] + (["obstacle"] if m.obstacle is not None else [])
                + ["agent-" + process_name(g) for g in groups] + vehicles)

    def _zenoh_args(self, out: Path, port: int, groups: list[list[str]]) -> dict[str, list[str]]:
        """Each process's Zenoh arguments by certificate name: mutual TLS to the router, which
        lets each put only its own keys (fleetlink.security); or plain TCP with ``--insecure``."""
        mission = self.mission
        agents = {"agent-" + process_name(g): g for g in groups}
        lockstep = mission.clock.lockstep
        vehicles = [f"vehicle-{v}" for g in groups for v in g] if lockstep and self.mavlink else []
        names = (["router", GROUND_STATION] + (["obstacle"] if mission.obstacle is not None else []) + list(agents)
                 + vehicles)
        if self.insecure:
            endpoint = f"tcp/127.0.0.1:{port}"
            return {n: (["--listen", endpoint] if n == "router" else ["--connect", endpoint]) + ["--insecure"]
                    for n in names}
        secrets = out / "secrets"
        ids = FleetPki(Path(self.pki_dir or secrets)).ensure(names)  # made there (a fresh CA) if empty
        keys = Keys(DEFAULT_PREFIX, mission.name)
        grants = fleet_grants(keys, agents=agents, virtual=[v.id for v in mission.vehicles if v.virtual],
                              real=[v.id for v in mission.vehicles if not v.virtual],
                              obstacle=mission.obstacle.id if mission.obstacle else None,
                              lockstep=self._members(groups) if lockstep else ())
        endpoint = f"tls/127.0.0.1:{port}"
        configs = {"router": router_config(ids["router"], [endpoint], router_acl(keys, grants))}
        configs.update({n: client_config(ids[n], [endpoint]) for n in names if n != "router"})
        return {n: ["--zenoh-config", str(write_config(secrets / f"zenoh-{n}.json5", c))] for n, c in configs.items()}

    def _signing_key_files(self, secrets: Path, ids: list[str]) -> dict[str, Path]:
        """One MAVLink 2 signing secret per vehicle, each in its own owner-only file: the
        mission's own key where it names one, else (unless insecure) a fresh random one."""
        keys = mission_signing_keys(self.mission)
        if not self.insecure:
            keys = {vid: keys.get(vid) or new_key() for vid in ids}
        return {vid: write_secret(secrets / f"mavlink-{vid}.key", (key.hex() + "\n").encode())
                for vid, key in keys.items() if vid in ids}

    def run(self) -> dict:
        mode = self.clock_mode()
        if mode != self.mission.clock.mode:  # every process reads the mode from the run's mission file
            self.mission = with_clock(self.mission, mode)
        mission, out = self.mission, Path(self.out_dir)
        mission_path = clear_run_dir(out, dump_mission(mission, redact=True))  # no secret in the record
        # fresh secrets per run (a new CA, new signing keys); the user's own PKI is elsewhere
        shutil.rmtree(out / "secrets", ignore_errors=True)
        port = free_port()
        py = [sys.executable, "-m", "pacekeeper.cli"]
        agents_ids = [v.id for v in mission.vehicles if not v.virtual]
        groups = [agents_ids[i:i + self.agents_per_process] for i in range(0, len(agents_ids), self.agents_per_process)]
        zargs = self._zenoh_args(out, port, groups)
        self.endpoints["router"] = ("127.0.0.1", port)
        key_files = (self._signing_key_files(out / "secrets", [v for v in agents_ids if v not in self.external_vehicles])
                     if self.mavlink else {})
        common = ["--mission", str(mission_path), "--run-dir", str(out)]
        logs = out / "logs"
        router = Child("router", py + ["router"] + zargs["router"], logs / "router.log")
        vehicles, vehicle_args, gcs_args = [], {}, []
        if self.mavlink:
            for vid, url in self.external_vehicles.items():
                # an autopilot of the user's: the agent flies it; its truth is what it reports
                key_arg = ["--signing-key", f"{vid}={self.external_keys[vid]}"] if vid in self.external_keys else []
                vehicle_args[vid] = ["--vehicle", f"{vid}={url}"] + key_arg
                self.endpoints[f"vehicle-{vid}"] = url
                if vid in self.external_gcs:  # the ground station watches it on its own link, and records its truth
                    gcs_args += ["--vehicle-gcs", f"{vid}={self.external_gcs[vid]}"] + key_arg
                    self.endpoints[f"gcs-{vid}"] = self.external_gcs[vid]
            watched = [vid for vid in self.external_vehicles if vid in self.external_gcs]
            if watched:
                gcs_args += ["--record-truth", ",".join(watched)]
            for vid in [v for v in agents_ids if v not in self.external_vehicles]:
                v_port, gcs = free_port(), free_port()
                signing = (["--signing-key", str(key_files[vid]),
                            "--signing-state", str(out / "secrets" / f"mavlink-{vid}.state")] if vid in key_files else [])
                vehicles.append(Child(f"vehicle-{vid}", py + ["vehicle", "--mission", str(mission_path), "--id", vid,
                                                              "--port", str(v_port), "--gcs-port", str(gcs),
                                                              "--speedup", repr(self.speedup), "--run-dir", str(out)]
                                      + signing + zargs.get(f"vehicle-{vid}", []), logs / f"vehicle-{vid}.log"))
                key_arg = ["--signing-key", f"{vid}={key_files[vid]}"] if vid in key_files else []
                vehicle_args[vid] = ["--vehicle", f"{vid}=127.0.0.1:{v_port}"] + key_arg
                self.endpoints[f"vehicle-{vid}"], self.endpoints[f"gcs-{vid}"] = ("127.0.0.1", v_port), ("127.0.0.1", gcs)
                gcs_args += ["--vehicle-gcs", f"{vid}=127.0.0.1:{gcs}"] + key_arg
        clocks = {f.target: f for f in self.clock_faults}
        for g in groups:
            if sum(vid in clocks for vid in g) > 1:
                raise LaunchError(f"agents {', '.join(g)} share a process and so a clock: one clock fault among them")
        agents = [Child("agent-" + process_name(g), py + ["agent", "--id", ",".join(g)] + common
                        + zargs["agent-" + process_name(g)]
                        + [a for vid in g for a in vehicle_args.get(vid, [])]
                        + [a for vid in g if vid in clocks for a in ("--clock-fault", clocks[vid].spec())]
                        + [a for lie in self.lies if lie.target in g for a in ("--lie", lie.spec())],
                        logs / f"agent-{process_name(g)}.log") for g in groups]
        holds = []
        if mission.clock.lockstep:
            router.argv += ["--lockstep", ",".join(self._members(groups)), "--mission", str(mission_path),
                            "--run-dir", str(out)]
            # the clock holds for a kill, a pause and a resume (each at its exact tick); a restart
            # is started at its tick and joins when it is up, as a real one does, the fleet flying on
            holds = sorted({self._tick(f.at_s) for f in self.faults if f.action in ("kill", "pause")}
                           | {self._tick(f.restart_s) for f in self.faults if f.action == "pause"}
                           | {self._tick(f.restart_s) for f in self.faults if self._held_restart(f)})
            if holds:
                router.argv += ["--hold-at", ",".join(str(k) for k in holds)]
        children = [router]
        epoch = interrupted_at = reached_k = None
        n_procs = 2 + (mission.obstacle is not None) + len(vehicles) + len(groups)
        self._note(f"starting {n_procs} processes: router, ground station, "
                   + ("obstacle, " if mission.obstacle is not None else "")
                   + (f"{len(vehicles)} MAVLink vehicles, " if vehicles else "") + f"{len(groups)} agent processes")
        try:
            router.start()
            deadline = time.monotonic() + 20.0
            while not _port_open(port):
                if not router.alive() or time.monotonic() > deadline:
                    raise LaunchError(f"the zenoh router did not start (see {router.log_path})")
                time.sleep(0.05)
            # the ground station starts the mission when every agent and the obstacle are ready
            gs_argv = py + ["ground-station", "--speedup", repr(self.speedup),
                            "--ready-timeout", repr(self.ready_timeout_s)] + common + zargs[GROUND_STATION] + gcs_args
            traffic_port = free_port() if (self.mavlink and mission.obstacle is not None) else None
            if traffic_port is not None:
                gs_argv += ["--traffic-port", str(traffic_port)]
                self.endpoints["traffic"] = ("127.0.0.1", traffic_port)
            if self.avoidance is False:
                gs_argv.append("--no-avoidance")
            if self.live_port is not None:
                gs_argv += ["--live", f"127.0.0.1:{self.live_port}"]
                self.endpoints["live"] = ("127.0.0.1", self.live_port)
            stop_gs = [f for f in self.faults if f.action == "stop"]
            if stop_gs:
                gs_argv += ["--stop-at", repr(stop_gs[0].at_s)]
            gs = Child(GROUND_STATION, gs_argv, logs / "ground_station.log")
            gs.start()
            children.append(gs)
            if mission.obstacle is not None:
                obstacle = Child("obstacle", py + ["obstacle"] + common + zargs["obstacle"]
                                 + (["--traffic", f"127.0.0.1:{traffic_port}"] if traffic_port else []),
                                 logs / "obstacle.log")
                obstacle.start()
                children.append(obstacle)
            for v in vehicles:
                v.start()
                children.append(v)
            for a in agents:
                a.start()
                children.append(a)
            by_id = {vid: a for a in agents for vid in a.argv[a.argv.index("--id") + 1].split(",")}  # the agents
            faulted = {**by_id, GROUND_STATION: gs}  # who a process fault may target
            self._note("waiting until every process is ready (vehicles armed and holding, agents on the link)")
            epoch = self._wait_for_start(out, children, gs,
                                         {**by_id, **({mission.obstacle.id: obstacle} if mission.obstacle else {})})
            if mission.clock.lockstep:
                self._supervise_lockstep(children, faulted, out / "parts")
            else:
                self._supervise(children, faulted, epoch)
        except KeyboardInterrupt:
            # Ctrl-C: what was flown is still judged, and said to be partial; the lockstep clock's
            # tick read now, before its members stop (the barrier emptied as they left, and the
            # clock ran on to the end: a run stopped at 27 s said 80 s)
            interrupted_at = time.monotonic()
            reached_k = self._lockstep_tick(out)
            for c in children:
                c.signal(signal.SIGINT)
        finally:
            for c in reversed(children):
                c.stop()
        failed = [c.name for c in children if c is not router and c.expected_exit and c.proc.returncode not in (0, None)]
        self.pids = [pid for c in children for pid in c.pids]
        lockstep_stats = None
        if mission.clock.lockstep:
            try:
                lockstep_stats = json.loads((out / "parts" / "lockstep.json").read_text())
            except (OSError, ValueError):
                lockstep_stats = {"done": False}
        partial = {}
        if interrupted_at is not None:
            t_reached = self._t_reached_s(out, epoch, interrupted_at, reached_k)
            partial = {"interrupted": True, "t_reached_s": t_reached, "interrupted_at_s": t_reached}
            if lockstep_stats is not None:  # the ticks it flew, not those its clock ran on
                lockstep_stats = {**lockstep_stats, "ticks": int(round(t_reached / mission.dt_s)) + 1, "done": False}
            self._note(f"interrupted at t = {t_reached:.1f} s: judging what was flown")
        else:
            self._note("the same mission without avoidance, in the simulator (the figures' comparison)"
                       if self.report and wants_baseline(mission, self.avoidance) else "")
        baseline = baseline_for(mission, self.avoidance) if self.report and not partial else None
        self._note("merging the records" + (", drawing the figures and the report" if self.report else ""))
        summary = merge_run(out, mission, runner="network", plots=self.report,
                            until_s=partial.get("t_reached_s"), baseline=baseline, extra={**partial,
            "clock": mission.clock.mode,
            # what the run did, not what the mission file says (run --no-avoidance)
            "avoidance": mission.avoidance.enabled if self.avoidance is None else bool(self.avoidance),
            **({"lockstep": {k: lockstep_stats.get(k) for k in ("done", "ticks", "misses", "wall_s")}}
               if lockstep_stats is not None else {}),
            "speedup": None if mission.clock.lockstep else self.speedup,
            "process_faults": [f.__dict__ for f in self.faults],
            "lies": [lie.spec() for lie in self.lies],
            "insecure": bool(self.insecure),
            "failed_processes": failed,
        })
        return summary

    def _note(self, text: str) -> None:
        """A named step of the run for the user (start-up, merge, figures), if anyone listens."""
        note = getattr(self.progress, "note", None)
        if text and note is not None:
            note(text)

    def _last_recorded_tick(self, out: Path) -> int | None:
        """The last tick every real vehicle's agent recorded (its newest incarnation's record)."""
        last: dict[str, int] = {}
        for path in Parts(out / "parts").glob("agent-*-*.csv"):
            vid = path.stem[len("agent-"):].rpartition("-")[0]
            rows = last_rows(path, ("k",))
            if rows and vid in self.mission.ids and not self.mission.vehicle(vid).virtual:
                last[vid] = max(last.get(vid, -1), int(rows[-1][0]))
        return min(last.values()) if last else None

    def _lockstep_tick(self, out: Path) -> int | None:
        """The lockstep clock's last granted tick as its note says now (None: no note, or realtime)."""
        if not self.mission.clock.lockstep:
            return None
        try:
            return int(json.loads((out / "parts" / "lockstep.json").read_text())["k"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _t_reached_s(self, out: Path, epoch: float | None, at_monotonic_s: float, reached_k: int | None = None) -> float:
        """Mission time reached when the run was interrupted: in lockstep the tick before the one
        the clock had granted when it was (``reached_k``, read then): that grant says every
        participant did that tick, and recorded it; in realtime the real clock's time since the
        epoch (0 before the mission started)."""
        if epoch is None:
            return 0.0
        if self.mission.clock.lockstep:
            k = reached_k if reached_k is not None else self._lockstep_tick(out)
            if k is None:
                return 0.0
            # a Ctrl-C reaches every process at once: one that left is no longer waited for, and
            # the clock may grant a few ticks more than it recorded; the run stopped at the last
            # tick every agent recorded
            recorded = self._last_recorded_tick(out)
            k = min(k - 1, recorded) if recorded is not None else k - 1
            return min(self.mission.duration_s, max(0.0, k * self.mission.dt_s))
        return max(0.0, min(self.mission.duration_s, (at_monotonic_s - epoch) * self.speedup))

    def _wait_for_start(self, out: Path, children: list, gs: "Child", by_id: dict) -> float:
        """Mission time 0 (monotonic), from the ground station's epoch note, once every process
        is ready; a process that dies first, or does not come up in time, fails the launch with
        its name and the last line of its log."""
        note = out / "parts" / "epoch.json"
        deadline = time.monotonic() + self.ready_timeout_s + 30.0
        while True:
            try:
                return float(json.loads(note.read_text())["epoch_monotonic_s"])
            except (OSError, ValueError, KeyError):
                pass
            dead = [c for c in children if not c.alive()]
            if dead and dead[0] is gs:
                missing = _ready_missing(out)
                if missing:
                    raise LaunchError("the mission did not start: not ready in time: " + "; ".join(
                        f"{m} (last log line: {_last_line(by_id[m].log_path) if m in by_id else 'no process'})"
                        for m in missing))
            if dead:
                c = dead[0]
                raise LaunchError(f"{c.name} exited during start-up with code {c.proc.returncode}: "
                                  f"{_last_line(c.log_path)}")
            if time.monotonic() > deadline:
                raise LaunchError(f"the ground station did not start the mission in {self.ready_timeout_s:g} s: "
                                  f"{_last_line(gs.log_path)}")
            time.sleep(0.05)

    def _tick(self, t_s: float) -> int:
        return int(round(t_s / self.mission.dt_s))

    @staticmethod
    def _held_restart(f: ProcessFault) -> bool:
        """A ground station's restart holds the lockstep clock until it is back: the fleet flies
        without its station for exactly the fault's mission time, not for however long this host
        takes to start a process (10 s of mission time on this machine, measured); an agent's
        restart joins when it is up, as a real one does."""
        return f.action == "kill" and f.restart_s is not None and f.target == GROUND_STATION

    def _supervise_lockstep(self, children: list, by_vehicle: dict, parts: Path) -> None:
        """Faults at exact ticks: the clock holds before a kill's, a pause's and a resume's tick
        (``--hold-at``), the fault is applied, and the clock goes on (once a resumed process has
        reported). A restart is started at its tick; it joins at the tick it finds."""
        mission = self.mission
        k_end = self._tick(mission.duration_s)
        actions: dict[int, list] = {}
        restarts = []
        for f in self.faults:
            if f.action in ("kill", "pause"):
                actions.setdefault(self._tick(f.at_s), []).append((f, "start"))
            if f.action == "pause":
                actions.setdefault(self._tick(f.restart_s), []).append((f, "end"))
            elif self._held_restart(f):
                actions.setdefault(self._tick(f.restart_s), []).append((f, "restart"))
            elif f.action == "kill" and f.restart_s is not None:
                restarts.append(f)
        note = parts / "lockstep.json"
        deadline = time.monotonic() + self.ready_timeout_s + 30.0  # no tick for this long: stuck
        last_k = -1
        while True:
            try:
                state = json.loads(note.read_text())
            except (OSError, ValueError):
                state = {}
            k = int(state.get("k", -1))
            if k != last_k:
                last_k, deadline = k, time.monotonic() + self.ready_timeout_s + 30.0
            if self.progress is not None:
                self.progress(min(1.0, max(0.0, (k + 1) / (k_end + 1))))
            for f in [f for f in restarts if k + 1 >= self._tick(f.restart_s)]:
                restarts.remove(f)
                child = by_vehicle[f.target]
                child.incarnation += 1
                child.expected_exit = True
                # the same command as compose's restart: it finds the fleet flying by itself
                child.start(["--incarnation", str(child.incarnation)])
            held = state.get("held_at")
            if held is not None and held in actions:
                waits = []
                for f, what in actions.pop(held):
                    child = by_vehicle[f.target]
                    if what == "restart":  # the clock goes on once it has joined
                        child.incarnation += 1
                        child.expected_exit = True
                        child.start(["--incarnation", str(child.incarnation)])
                        waits.append(("back", child.name))
                    elif f.action == "pause":
                        child.signal(signal.SIGSTOP if what == "start" else signal.SIGCONT)
                        if what == "end":
                            waits.append(("back", child.name))
                    elif child.alive():
                        child.expected_exit = False
                        child.proc.kill()  # a crash: no chance to say goodbye
                        child.proc.wait(timeout=5.0)
                        waits.append(("gone", child.name))  # not waited for at the tick it is gone in
                release_held_tick(parts, held, waits)
            running = [c for c in children if c.name != "router" and not c.name.startswith("vehicle-") and c.alive()]
            if not running and not actions and not restarts and state.get("done"):
                break
            if not running and not actions and not restarts and k >= 0 and not any(
                    c.alive() for c in children if c.name == GROUND_STATION):
                break
            if time.monotonic() > deadline:
                raise LaunchError("the mission made no progress for "
                                  f"{self.ready_timeout_s + 30.0:g} s at tick {k}: " + ", ".join(c.name for c in running))
            time.sleep(0.02)

    def _supervise(self, children: list, by_vehicle: dict, epoch: float) -> None:
        mission = self.mission
        pending = sorted((f for f in self.faults if f.action in ("kill", "pause")), key=lambda f: f.at_s)
        restarts: list = []
        end_real = epoch + mission.duration_s / self.speedup
        deadline = end_real + 30.0 + 0.5 * len(children)
        while True:
            now = time.monotonic()
            t_s = (now - epoch) * self.speedup
            if self.progress is not None:
                self.progress(min(1.0, max(0.0, t_s / mission.duration_s)))
            for f in list(pending):
                if t_s >= f.at_s:
                    pending.remove(f)
                    child = by_vehicle[f.target]
                    if f.action == "pause":
                        child.signal(signal.SIGSTOP)  # frozen: a suspended machine, a stuck process
                        restarts.append((f.restart_s, child, "resume"))
                        continue
                    if child.alive():
                        child.expected_exit = False
                        child.proc.kill()  # a crash: no chance to say goodbye
                        child.proc.wait(timeout=5.0)
                    if f.restart_s is not None:
                        restarts.append((f.restart_s, child, "restart"))
            for item in list(restarts):
                when, child, what = item
                if t_s >= when:
                    restarts.remove(item)
                    if what == "resume":
                        child.signal(signal.SIGCONT)
                        continue
                    child.incarnation += 1
                    child.expected_exit = True  # (no --rejoin: as above)
                    child.start(["--incarnation", str(child.incarnation)])
            running = [c for c in children if c.name != "router" and not c.name.startswith("vehicle-") and c.alive()]
            if not running and not pending and not restarts and t_s > 0:
                break
            if now > deadline:
                raise LaunchError("the mission did not finish in time: " + ", ".join(c.name for c in running))
            time.sleep(0.05)

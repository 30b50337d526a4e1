"""A compose deployment driven from the host: bring it up, inject container-level faults at
mission times, wait for the mission to end, collect logs and tear everything down.

Faults act on containers by their compose service (never on processes by name):
``kill:ID@T:restart@T2`` (SIGKILL the agent's container, start it again: the same command,
which rejoins from its neighbours), ``pause:ID@T:resume@T2`` (freeze it, sockets open),
``disconnect:ID@T:reconnect@T2`` (cut it off the compose network: a partition). ``ID`` is a
vehicle id (its agent) or a service name; times are mission seconds.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import yaml

from coordination.mission import Mission
from records.run_dir import clear_run_dir, station_record_path
from pacekeeper.missionfile import dump_mission, load_mission
from pacekeeper.report.output import write_summary

from .compose import GROUND_STATION_SERVICE, agent_service, own_parts
from .launcher import port_is_free

ACTIONS = {"kill": "restart", "pause": "resume", "disconnect": "reconnect"}


class ContainerError(RuntimeError):
    """The container engine refused, or the deployment did not finish."""


@dataclass(frozen=True)
class ContainerFault:
    action: str  # kill | pause | disconnect
    target: str  # compose service
    at_s: float
    until_s: float | None = None  # restart / resume / reconnect time

    @classmethod
    def parse(cls, text: str, services: list[str] | None = None) -> "ContainerFault":
        usage = "expected kill:ID@T[:restart@T2], pause:ID@T:resume@T2 or disconnect:ID@T:reconnect@T2"
        try:
            action, rest = text.split(":", 1)
            if action not in ACTIONS:
                raise ContainerError(f"--fault {text!r}: unknown action {action!r} ({', '.join(ACTIONS)})")
            head, sep, tail = rest.partition(f":{ACTIONS[action]}@")
            target, at = head.split("@")  # exactly one '@': ID@T
            if ":" in head or not target:
                raise ValueError(head)
            fault = cls(action, target, float(at), float(tail) if sep else None)
        except ValueError:
            raise ContainerError(f"--fault {text!r}: {usage}") from None
        if services is not None and fault.target not in services:
            # the launcher's names: the ground station's, or an agent's by its vehicle
            service = GROUND_STATION_SERVICE if fault.target == "ground_station" else agent_service(fault.target)
            if service not in services:
                raise ContainerError(f"--fault {text!r}: no service {fault.target!r} or {service!r} in the compose file")
            fault = cls(fault.action, service, fault.at_s, fault.until_s)
        if fault.action != "kill" and fault.until_s is None:
            raise ContainerError(f"--fault {text!r}: a {action} needs its end (:{ACTIONS[action]}@T2)")
        if fault.until_s is not None and fault.until_s <= fault.at_s:
            raise ContainerError(f"--fault {text!r}: the {ACTIONS[action]} must come after the {action}")
        return fault

    def steps(self) -> list[tuple[float, str]]:
        """(mission time, verb) pairs in order."""
        out = [(self.at_s, self.action)]
        if self.until_s is not None:
            out.append((self.until_s, ACTIONS[self.action]))
        return out


def compose_command() -> list[str]:
    """``docker compose`` (the plugin) where it exists, else ``docker-compose`` (v1)."""
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise ContainerError("neither `docker compose` nor `docker-compose` is installed")


Runner = Callable[..., subprocess.CompletedProcess]


def tail_lines(text: str, max_chars: int = 800) -> str:
    """The last whole lines of a command's output within ``max_chars`` (never cut mid-word)."""
    lines, size = [], 0
    for line in reversed(text.strip().splitlines()):
        if lines and size + len(line) + 1 > max_chars:
            break
        lines.append(line)
        size += len(line) + 1
    return "\n".join(reversed(lines))


HOST_PORT = re.compile(r"^(?:(?P<host>[0-9.]+):)?(?:\$\{(?P<var>[A-Z0-9_]+):-(?P<default>\d+)\}|(?P<port>\d+))"
                       r":\d+(?:/(?P<proto>tcp|udp))?$")


def check_host_ports(compose_file: str | Path, environ) -> None:
    """Every host port the compose file publishes is free, checked before anything starts: a
    clash is one whole line naming the port, its service and the variable that moves it (the
    engine's own error comes after half the deployment is up)."""
    try:
        doc = yaml.safe_load(Path(compose_file).read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError):
        return  # the engine says what is wrong with the file itself
    for service, spec in (doc.get("services") or {}).items():
        for entry in spec.get("ports") or []:
            m = HOST_PORT.match(str(entry))
            if m is None:
                continue
            port = int(environ.get(m["var"]) or m["default"]) if m["var"] else int(m["port"])
            kind = socket.SOCK_DGRAM if m["proto"] == "udp" else socket.SOCK_STREAM
            if not port_is_free(port, m["host"] or "0.0.0.0", kind):
                move = f"set {m['var']} to a free port" if m["var"] else "free it"
                raise ContainerError(f"host port {port}/{m['proto'] or 'tcp'} of service {service} is in use: "
                                     f"{move}, then run again")


class ComposeProject:
    """One compose project (file + project name) and the engine commands on its containers."""

    def __init__(self, file: str | Path, project: str, *, env: dict | None = None, run: Runner = subprocess.run,
                 compose: list[str] | None = None):
        self.file, self.project, self.env, self._run = str(file), project, env, run
        self.compose = compose or compose_command()
        self._ids: dict[str, str] = {}

    def _call(self, argv: list[str], *, timeout_s: float = 120.0, check: bool = True) -> str:
        try:
            res = self._run(argv, capture_output=True, text=True, timeout=timeout_s, env=self.env)
        except subprocess.TimeoutExpired:
            raise ContainerError(f"`{' '.join(argv)}` did not finish within {timeout_s:g} s") from None
        if check and res.returncode != 0:
            raise ContainerError(f"`{' '.join(argv)}` failed ({res.returncode}): {tail_lines(res.stderr or res.stdout)}")
        return res.stdout

    def cc(self, *args: str, **kw) -> str:
        return self._call([*self.compose, "-f", self.file, "-p", self.project, *args], **kw)

    def services(self) -> list[str]:
        return self.cc("config", "--services").split()

    def container(self, service: str) -> str:
        if service not in self._ids:  # a container keeps its id through kill/start and pause
            cid = self.cc("ps", "-a", "-q", service).strip().splitlines()
            if not cid:
                raise ContainerError(f"service {service!r} has no container")
            self._ids[service] = cid[0]
        return self._ids[service]

    def network(self) -> str:
        return f"{self.project}_fleet"

    def up(self) -> None:
        check_host_ports(self.file, self.env if self.env is not None else os.environ)
        self.cc("up", "-d", "--no-build", timeout_s=300.0)

    def down(self) -> None:
        self._ids.clear()
        self.cc("down", "-v", "--remove-orphans", "-t", "10", timeout_s=180.0, check=False)

    def logs(self, service: str) -> str:
        return self.cc("logs", "--no-color", service, check=False)

    def exit_code(self, service: str) -> int | None:
        """None while it runs."""
        state = json.loads(self._call(["docker", "inspect", "-f", "{{json .State}}", self.container(service)]))
        return None if state.get("Running") or state.get("Paused") else int(state.get("ExitCode", -1))

    def apply(self, verb: str, service: str) -> None:
        cid = self.container(service)
        if verb == "kill":
            self._call(["docker", "kill", cid])  # SIGKILL: a crash, no goodbye
        elif verb == "restart":
            self._call(["docker", "start", cid])  # the same command again: it finds the fleet flying and rejoins
        elif verb in ("pause", "resume"):
            self._call(["docker", "pause" if verb == "pause" else "unpause", cid])
        elif verb == "disconnect":
            self._call(["docker", "network", "disconnect", self.network(), cid])
        elif verb == "reconnect":
            self._call(["docker", "network", "connect", "--alias", service, self.network(), cid])
        else:
            raise ContainerError(f"unknown verb {verb!r}")


def host_run_dir(compose_file: str | Path) -> Path:
    """Where the ground station's run directory is on the host, from its bind mount."""

    from .compose import RUN_DIR_IN_CONTAINER

    path = Path(compose_file)
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8"))
        volumes = spec["services"]["ground-station"]["volumes"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise ContainerError(f"{path}: no ground-station service with volumes ({exc})") from None
    for v in volumes:
        host, _, inside = str(v).partition(":")
        if inside.split(":")[0] == RUN_DIR_IN_CONTAINER:
            return (path.resolve().parent / host).resolve()
    raise ContainerError(f"{path}: the ground station mounts no {RUN_DIR_IN_CONTAINER}")


def ensure_secrets(compose_file: str | Path) -> Path | None:
    """Make the deployment's secrets (``compose.write_secrets``) if a service mounts its
    ``secrets/<service>`` directory and one is missing; returns the directory made, if any."""

    from .compose import MISSION_IN_CONTAINER, SECRETS_IN_CONTAINER, write_secrets

    path = Path(compose_file)
    try:
        spec = yaml.safe_load(path.read_text(encoding="utf-8"))
        services = spec["services"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise ContainerError(f"{path}: not a compose file with services ({exc})") from None
    base = path.resolve().parent
    mounts, mission_file = [], None
    for svc in services.values():
        for v in svc.get("volumes") or []:
            host, _, inside = str(v).partition(":")
            target = inside.split(":")[0]
            if target == SECRETS_IN_CONTAINER:
                mounts.append((base / host).resolve())
            elif target == MISSION_IN_CONTAINER:
                mission_file = (base / host).resolve()
    if not mounts or all(m.is_dir() for m in mounts):
        return None
    if mission_file is None:
        raise ContainerError(f"{path}: services mount secrets but no mission file to make them from")
    parents = {m.parent for m in mounts}
    if len(parents) != 1:
        raise ContainerError(f"{path}: the services' secrets are not in one directory: {sorted(map(str, parents))}")
    return write_secrets(load_mission(str(mission_file)), parents.pop())


def deployment_clock(compose_file: str | Path, environ) -> tuple[str, float]:
    """The clock a deployment's processes run on when brought up with ``environ`` (the user's
    CLOCK over the file's default) and the mission's tick in seconds."""
    from pacekeeper.missionfile import CLOCK_ENV

    from .compose import MISSION_IN_CONTAINER

    path = Path(compose_file)
    try:
        gs = yaml.safe_load(path.read_text(encoding="utf-8"))["services"]["ground-station"]
        declared = str((gs.get("environment") or {}).get(CLOCK_ENV, ""))
        mission_file = next((path.resolve().parent / str(v).partition(":")[0]).resolve()
                            for v in gs.get("volumes") or [] if str(v).partition(":")[2].split(":")[0] == MISSION_IN_CONTAINER)
    except (OSError, yaml.YAMLError, KeyError, TypeError, StopIteration) as exc:
        raise ContainerError(f"{path}: no ground-station service with its mission mounted ({exc!r})") from None
    m = re.fullmatch(r"\$\{(\w+):-([^}]*)\}", declared)
    mode = ((environ.get(m.group(1)) or m.group(2)) if m else declared) or "realtime"
    mission = load_mission(str(mission_file), environ={CLOCK_ENV: mode})
    return ("lockstep" if mission.clock.lockstep else "realtime"), mission.dt_s


def lockstep_holds(faults: list, dt_s: float) -> list[int]:
    """The ticks the deployment's clock holds at, for compose-run to apply a fault exactly there:
    every step but an agent's restart, which is started at its tick and joins when it is up (as
    the local launcher does). A ground station's restart is held until it is back: the fleet
    flies without it for the fault's mission time, not for however long a container takes to
    start."""
    return sorted({tick_of(t, dt_s) for f in faults for t, verb in f.steps() if not _joins_when_up(verb, f.target)})


def _joins_when_up(verb: str, service: str) -> bool:
    return verb == "restart" and service != GROUND_STATION_SERVICE


def tick_of(t_s: float, dt_s: float) -> int:
    return int(round(t_s / dt_s))


def epoch_path(run_dir: Path) -> Path:
    return Path(run_dir) / "parts" / "epoch.json"


def clock_notes(run_dir: Path) -> Path:
    """Where the router's lockstep clock writes its progress and reads its releases: its own
    folder of records (compose.own_parts)."""
    return Path(own_parts(run_dir, "router"))


def clear_epoch(run_dir: Path) -> None:
    """An earlier run's notes (its epoch, its lockstep clock's progress and releases) must not be
    taken for this one's."""
    notes = clock_notes(run_dir)
    for old in [epoch_path(run_dir), notes / "lockstep.json", *notes.glob("lockstep-go-*")]:
        try:
            old.unlink(missing_ok=True)
        except OSError as exc:  # written by a container as another user, say
            raise ContainerError(f"cannot remove the earlier run's {old}: {exc.strerror}") from None


def read_epoch(run_dir: Path, timeout_s: float, alive: Callable[[], bool], *,
               wall: Callable[[], float] = time.time, sleep: Callable[[float], None] = time.sleep) -> dict:
    """The ground station's epoch note (mission time 0 on the wall clock)."""
    path = epoch_path(run_dir)
    deadline = wall() + timeout_s
    while wall() < deadline:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            if not alive():
                break
            sleep(0.2)
    raise ContainerError(f"the ground station did not write {path} (see its log)")


@dataclass
class ComposeRun:
    """``dt_s``: the mission's tick, for a deployment on the lockstep clock (the ground station's
    epoch note says which), whose faults land at exact ticks: the clock holds at each one
    (``lockstep_holds``, given to the router as HOLD_AT), compose-run applies it and releases."""

    project: ComposeProject
    run_dir: Path
    faults: list
    timeout_s: float = 600.0
    progress: Callable[[float], None] | None = None
    wall: Callable[[], float] = time.time
    sleep: Callable[[float], None] = time.sleep
    dt_s: float | None = None

    def run(self) -> dict:
        """Up, faults, wait for the ground station to finish, logs, down. Returns the summary."""
        p, out = self.project, Path(self.run_dir)
        applied = []
        self._station_down = False  # killed, its restart to come: its exit code is the fault's, not the end
        clear_epoch(out)
        for service in p.services():  # each container's own folder, before docker makes it
            if service != GROUND_STATION_SERVICE:
                Path(own_parts(out, service)).mkdir(parents=True, exist_ok=True)
        try:
            p.up()
            gs_alive = lambda: p.exit_code("ground-station") is None  # noqa: E731
            ep = read_epoch(out, 120.0, gs_alive, wall=self.wall, sleep=self.sleep)
            if ep.get("clock") == "lockstep":
                code = self._lockstep(clock_notes(out), ep, applied)
            else:
                code = self._realtime(ep, applied)
            if code != 0:
                raise ContainerError(f"the ground station exited with {code}: {tail_lines(p.logs('ground-station'), 1500)}")
        finally:
            logs = out / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            try:
                for service in p.services():
                    (logs / f"{service}.log").write_text(p.logs(service), encoding="utf-8")
            except ContainerError:
                pass
            (out / "container_faults.json").write_text(json.dumps({"planned": [asdict(f) for f in self.faults],
                                                                   "applied": applied}, indent=1))
            p.down()
        summary_path = out / "summary.json"
        if not summary_path.exists():
            raise ContainerError(f"no {summary_path}: the ground station did not merge the run")
        summary = json.loads(summary_path.read_text())
        # the faults the fleet was given, in its summary: a tick a paused container missed is the
        # fault's, not the machine's (verify reads this file too)
        summary["container_faults"] = applied
        write_summary(summary_path, summary)
        return summary


    def _realtime(self, ep: dict, applied: list) -> int:
        """Faults at mission times on the wall clock, from the epoch; the ground station's exit code."""
        schedule = sorted((t, verb, f.target) for f in self.faults for t, verb in f.steps())
        deadline = self.wall() + self.timeout_s
        end_s = ep["duration_s"]
        while True:
            t_s = (self.wall() - ep["epoch_unix_s"]) * ep["speedup"]
            while schedule and t_s >= schedule[0][0]:
                when, verb, service = schedule.pop(0)
                self._apply(verb, service, schedule)
                applied.append({"t_s": round(t_s, 3), "planned_s": when, "action": verb, "service": service})
            code = self._poll(t_s / end_s, deadline, "")
            if code is not None:
                return code
            self.sleep(0.2)

    def _lockstep(self, parts: Path, ep: dict, applied: list) -> int:
        """Faults at exact ticks of the lockstep clock (its ``lockstep.json`` in the run directory):
        at a held tick the fault is applied and the tick released, the clock first waiting for a
        killed container's member to have left and for a resumed or reconnected one to be back; a
        restart is started once the clock reaches its tick, and joins when it is up."""
        from fleetlink.lockstep import release_held_tick

        from .compose import cert_name

        if self.dt_s is None:
            raise ContainerError("a deployment on the lockstep clock needs the mission's tick (dt_s)")
        dt = self.dt_s
        k_end = tick_of(ep["duration_s"], dt)
        schedule = sorted((tick_of(t, dt), t, verb, f.target) for f in self.faults for t, verb in f.steps())
        deadline = self.wall() + self.timeout_s
        while True:
            try:
                state = json.loads((parts / "lockstep.json").read_text())
            except (OSError, ValueError):
                state = {}
            k = int(state.get("k", -1))
            for step in [s for s in schedule if _joins_when_up(s[2], s[3]) and k + 1 >= s[0]]:
                schedule.remove(step)
                self._apply("restart", step[3], schedule)
                applied.append({"t_s": round((k + 1) * dt, 3), "planned_s": step[1], "action": "restart",
                                "service": step[3]})
            held = state.get("held_at")
            due = [s for s in schedule if s[0] == held and not _joins_when_up(s[2], s[3])]
            if due:
                waits = []
                for step in due:
                    schedule.remove(step)
                    _, when, verb, service = step
                    self._apply(verb, service, schedule)
                    applied.append({"t_s": round(held * dt, 3), "planned_s": when, "action": verb, "service": service})
                    if verb == "kill":
                        waits.append(("gone", cert_name(service)))
                    elif verb in ("resume", "reconnect", "restart"):  # a restart here: the ground station's
                        waits.append(("back", cert_name(service)))
                release_held_tick(parts, held, waits)
            code = self._poll((k + 1) / (k_end + 1), deadline, f" (lockstep tick {k})")
            if code is not None:
                return code
            self.sleep(0.1)

    def _apply(self, verb: str, service: str, schedule: list) -> None:
        """One step; ``schedule``: the steps still to come (each ending ``verb, service``)."""
        self.project.apply(verb, service)
        if service == GROUND_STATION_SERVICE and verb in ("kill", "restart"):
            # down until its restart; killed for good, its exit code ends the run
            self._station_down = verb == "kill" and any(s[-2:] == ("restart", service) for s in schedule)

    def _poll(self, fraction: float, deadline: float, where: str) -> int | None:
        """Progress shown, the ground station's exit code once it has ended (None while it runs,
        or while it is down with its restart to come); past ``deadline`` the mission did not
        finish."""
        if self.progress is not None:
            self.progress(min(1.0, max(0.0, fraction)))
        code = None if self._station_down else self.project.exit_code("ground-station")
        if code is None and self.wall() > deadline:
            raise ContainerError(f"the mission did not finish within {self.timeout_s:g} s{where}")
        return code


def container_incarnation(run_dir: Path, started_note: Path) -> int:
    """Which incarnation a ground station started by its container's command is: 0 the first
    time that container runs it, and after a restart (``docker start``: the same command, the
    same file system) the next free one in the run directory. ``started_note`` lies in the
    container's own file system, which a restart keeps and a new container (a new deployment,
    ``compose up`` after ``down``) does not have, so an earlier run's records are never taken
    for this one's."""
    note = Path(started_note)
    if not note.exists():
        note.parent.mkdir(parents=True, exist_ok=True)
        note.write_text("started\n", encoding="utf-8")
        return 0
    parts = Path(run_dir) / "parts"
    return next(n for n in range(1, 10_000) if not station_record_path(parts, n).exists())


def open_run_dir(run_dir: Path, mission: Mission) -> None:
    """The ground station owns a run directory it will merge (a compose deployment): clear an
    earlier run's records, but not the vehicles' truth records, which each vehicle starts afresh
    itself (containers start in any order: a vehicle may already be recording this run); it
    writes its epoch note there when the mission starts, for tools outside the fleet (container
    fault injection) that schedule by mission time."""
    clear_run_dir(run_dir, dump_mission(mission, redact=True), keep=("vehicle-*.csv",), keep_folders=True)

"""``pacekeeper`` command line: one entry point, one subcommand per job."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

DEFAULT_MISSION = Path(__file__).resolve().parent.parent / "configs" / "paper-7.2-collision-avoidance.yaml"
DEFAULT_LIVE_PORT = 8765  # Foxglove's own default for a WebSocket connection
# a container's own file system, kept by a restart (docker start), new in a new container
STARTED_NOTE = "/var/tmp/pacekeeper-ground-station.started"


def live_args(p, default: int | None) -> None:
    said = f" (default {default}; --no-live to turn it off)" if default else ""
    p.add_argument("--live", type=int, default=default, metavar="PORT",
                   help="serve the fleet live on a Foxglove WebSocket at ws://127.0.0.1:PORT while the run goes" + said)
    p.add_argument("--no-live", dest="live", action="store_const", const=None, help="no live view")


def _live_address(text: str) -> tuple[str, int]:
    from coordination.mission import MissionError
    host, _, port = text.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise MissionError("--live", text, "expected [HOST:]PORT") from None


class Progress:
    """A one-line progress bar on stderr, redrawn at most every 0.2 s. With ``duration_s`` (a
    networked run's mission length) it says how fast mission time moves and about how long is
    left, so a slow host is told from a hung run."""

    def __init__(self, label: str, stream=None, *, duration_s: float | None = None, monotonic=time.monotonic):
        self.label, self.stream = label, stream or sys.stderr
        self.duration_s, self.monotonic = duration_s, monotonic
        self._last = 0.0
        self._start = monotonic()
        self._first: tuple[float, float] | None = None  # (wall time, fraction) of the first progress

    def speed(self, fraction: float, now: float) -> str:
        """`` x2.6 mission s/s, ~25 s left`` once mission time has moved, else ``""``."""
        if self.duration_s is None:
            return ""
        if self._first is None:
            if fraction > 0.0:
                self._first = (now, fraction)
            return ""
        t0, f0 = self._first
        if now - t0 < 0.5 or fraction <= f0 or fraction >= 1.0:
            return ""
        rate = (fraction - f0) * self.duration_s / (now - t0)
        left = (1.0 - fraction) * self.duration_s / rate
        return f", x{rate:.2g} mission s/s, ~{left:.0f} s left"

    def __call__(self, fraction: float) -> None:
        now = self.monotonic()
        speed = self.speed(fraction, now)
        if not self.stream.isatty():  # a log file gets a line every 10 %, not a redraw
            step = int(fraction * 10)
            if step > getattr(self, "_step", -1):
                self._step = step
                self.stream.write(f"{self.label}: {100 * fraction:3.0f}% ({now - self._start:.1f} s{speed})\n")
                self.stream.flush()
            return
        if fraction < 1.0 and now - self._last < 0.2 and fraction > 0.0:
            return
        self._last = now
        width = 30
        filled = int(round(width * fraction))
        end = "\n" if fraction >= 1.0 else ""
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f}% "
                          f"{now - self._start:5.1f} s{speed}\033[K{end}")
        self._drawn = fraction < 1.0
        self.stream.flush()


    def note(self, text: str) -> None:
        """A named step (start-up, merge, figures) on its own line, with the time so far."""
        now = self.monotonic()
        lead = "\n" if self.stream.isatty() and getattr(self, "_drawn", False) else ""
        self.stream.write(f"{lead}{self.label}: {text} ({now - self._start:.1f} s)\n")
        self.stream.flush()
        self._drawn = False


def _default_out(mission_name: str, runner: str) -> Path:
    return Path("runs") / f"{mission_name}-{runner}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_sim(args) -> int:
    from pacekeeper.missionfile import load_mission
    from pacekeeper.report.output import format_summary, write_run
    from sim.simulator import Options, simulate

    mission = load_mission(args.mission, args.set, seed=args.seed)
    progress = None if args.quiet else Progress(f"sim {mission.name}")
    result = simulate(mission, Options(avoidance=False if args.no_avoidance else None, progress=progress,
                                       kernel=args.kernel))
    out = write_run(args.out or _default_out(mission.name, "sim"), mission, result, plots=not args.no_plots)
    print(format_summary(result.summary))
    shown = "report.html: open it; " if not args.no_plots else ""
    print(f"run directory: {out}  ({shown}summary.json, timeseries.csv, run.mcap, mission.yaml"
          + (", *.png)" if not args.no_plots else ")"))
    return _exit_with_verdict(result.summary)  # an unsafe simulated run exits non-zero too


def cmd_check(args) -> int:
    """Errors (a mission that cannot fly as planned) exit 1; warnings (a guarantee of the paper
    that does not apply) are said in plain words; the last line is the verdict."""
    from pacekeeper.missionfile import load_mission
    from coordination.analysis import analyse, findings, format_analysis, verdict_line

    mission = load_mission(args.mission, args.set)
    report = analyse(mission, window_s=args.window, propose=True if args.detail else None)
    errors, warnings = findings(report)
    report["verdict"] = {"ok": not errors, "errors": errors, "warnings": warnings}
    if args.json:
        print(json.dumps(report, indent=2, default=str), flush=True)
        return 1 if errors else 0
    lines = [format_analysis(report), ""]
    lines += [f"error: {e}" for e in errors] + [f"warning: {w}" for w in warnings]
    if not args.detail and report.get("loop") and report["loop"].get("proposed") is None and not report["loop"]["auto"]:
        lines.append("(the gains gains: auto would choose: pacekeeper check --detail)")
    if args.sitl:
        from pacekeeper.deploy.sitl import format_sitl_plan

        lines += ["", format_sitl_plan(mission, args.mission), ""]
    lines.append(verdict_line(f"{args.mission}", errors, warnings))
    print("\n".join(lines), flush=True)
    return 1 if errors else 0


def cmd_sweep(args) -> int:
    """A grid over mission fields times seeds, in the simulator (pacekeeper/sweep.py)."""
    from pacekeeper.sweep import (Axis, SweepProgress, format_table, grid_points, load_sweep_data, run_sweep,
                                  seedless_points, write_sweep)

    data = load_sweep_data(args.mission)
    axes = [Axis.parse(g) for g in args.grid]
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    same = seedless_points(data, axes) if len(seeds) > 1 else []
    if same:  # a seed draws only link faults and a random graph: identical rows otherwise
        print(f"note: at {len(same)} of {len(grid_points(axes))} grid points the mission has nothing random "
              "(no link faults, no random topology): their "
              f"{len(seeds)} seeds give the same run", file=sys.stderr)
    name = str(data.get("name", "mission"))
    out = Path(args.out or _default_out(name, "sweep"))
    progress = None if args.quiet else SweepProgress(sys.stderr)
    result = run_sweep(data, axes, seeds, scheduler=args.scheduler, progress=progress, chunk_runs=args.batch,
                       kernel=args.kernel)
    write_sweep(out, result, axes, name)
    print(format_table(result, axes))
    print(f"sweep directory: {out}  (runs.csv, points.csv, summary.json, violation_probability.png)")
    return 0


def cmd_demo(args) -> int:
    """The default mission (paper 7.2) as a networked fleet: router, ground station, obstacle and
    one agent process per robot on loopback, at a speed-up of 4."""
    args.mission = str(DEFAULT_MISSION)
    args.set, args.seed, args.no_avoidance, args.fault = [], None, False, []
    args.out = args.out or "runs/demo"
    args.agents_per_process = 1
    return cmd_run(args)


def _setup_logging(verbose: bool = False) -> None:
    import logging

    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _incarnation(text: str):
    """``--incarnation``: a number, or ``auto``."""
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or auto, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {n}")
    return n


def _keys(args, mission):
    from fleetlink.wire import Keys

    return Keys(args.prefix, mission.name)


def cmd_router(args) -> int:
    """An embedded Zenoh router: a zenoh-python session in router mode, until SIGINT/SIGTERM."""
    import threading

    from fleetlink.transport import ZenohOptions, ZenohTransport
    from fleetlink.runtime import install_stop_signals

    install_stop_signals()
    listen = args.listen or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    opts = ZenohOptions(args.zenoh_config, tuple(args.connect), tuple(listen), "router", insecure=args.insecure)
    with ZenohTransport(opts) as router:
        print(f"zenoh router listening on {', '.join(router.listening())}", flush=True)
        authority = None
        mission = None
        if args.lockstep:
            from pacekeeper.missionfile import load_mission

            mission = load_mission(args.mission, environ=os.environ)
            if not mission.clock.lockstep:  # a deployment started with CLOCK=realtime: no clock to host
                print(f"clock: {mission.clock.mode} (each process on its own clock): no lockstep clock here", flush=True)
                mission = None
        if mission is not None:  # the fleet's clock: the router outlives every process it waits for
            from fleetlink.lockstep import TickAuthority

            members = [m for m in args.lockstep.split(",") if m]
            holds = tuple(int(k) for k in (args.hold_at or "").split(",") if k)
            authority = TickAuthority(router, _keys(args, mission), mission.dt_s,
                                      int(round(mission.duration_s / mission.dt_s)), members,
                                      step_timeout_s=mission.clock.step_timeout_s, start_timeout_s=args.start_timeout,
                                      note_dir=Path(args.run_dir) / "parts" if args.run_dir else None, hold_at=holds)
            threading.Thread(target=_grant_ticks, args=(authority,), name="lockstep", daemon=True).start()
            print(f"lockstep clock: {len(members)} participants, tick {mission.dt_s:g} s", flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass
        finally:
            if authority is not None:
                authority.close()
    return 0


def _grant_ticks(authority) -> None:
    from fleetlink.lockstep import LockstepError

    try:
        stats = authority.run()
        print(f"lockstep clock: done: {stats}", flush=True)
    except LockstepError as exc:
        print(f"lockstep clock: {exc}", file=sys.stderr, flush=True)


def cmd_agent(args) -> int:
    from coordination.mission import MissionError
    from agent.process import run_agents
    from fleetlink.transport import ZenohTransport, zenoh_options_from_args
    from pacekeeper.missionfile import load_mission
    from fleetlink.runtime import install_stop_signals

    _setup_logging(args.verbose)
    install_stop_signals()
    mission = load_mission(args.mission, args.set, environ=os.environ)
    ids = [x for x in args.id.split(",") if x]
    for vid in ids:
        if vid not in mission.ids:
            raise MissionError(args.mission, "--id", f"unknown vehicle {vid!r}")
    from pacekeeper.missionfile import mission_connections

    endpoints = {**mission_connections(mission, ids), **_endpoints(args.vehicle, ids, "--vehicle")}
    from agent.lie import LieError, StateLie
    from fleetlink.clock import ClockError, ClockFault

    def one_of_ours(option: str, text: str | None, parse, error):
        """An injected fault for one of this process's vehicles (``--clock-fault``, ``--lie``)."""
        if not text:
            return None
        try:
            fault = parse(text)
        except error as exc:
            raise MissionError(option, text, str(exc)) from None
        if fault.target not in ids:
            raise MissionError(option, text, f"{fault.target!r} is not one of --id {args.id}")
        return fault

    fault = one_of_ours("--clock-fault", args.clock_fault, ClockFault.parse, ClockError)
    lie = one_of_ours("--lie", args.lie, StateLie.parse, LieError)
    with ZenohTransport(zenoh_options_from_args(args)) as transport:
        try:
            stats = run_agents(mission, ids, transport, _keys(args, mission), Path(args.run_dir) if args.run_dir else None,
                               rejoin=args.rejoin, incarnation=args.incarnation, vehicle_endpoints=endpoints,
                               signing_keys=_signing_keys(args, mission), clock_fault=fault, lie=lie,
                               **({"clock_timeout_s": args.clock_timeout} if args.clock_timeout else {}))
        except KeyboardInterrupt:
            return 130
        except ClockError as exc:
            print(f"agent {args.id}: {exc}", file=sys.stderr, flush=True)
            return 2
    print(f"agents {','.join(ids)} done: {stats}", flush=True)
    return 0


def _endpoints(specs: list[str], ids: list[str], option: str) -> dict:
    """``ID=URL`` options (any MAVLink connection string: ``tcp:H:P``, ``udpout:H:P``,
    ``udpin:H:P``, ``tcpin:H:P``, ``H:P``, a serial ``DEVICE[,BAUD]``) as ``{id: url}``."""
    from coordination.mission import MissionError
    from mavlinkio.connection import LinkUrlError, parse_link_url

    out = {}
    for spec in specs:
        vid, sep, url = spec.partition("=")
        if not sep or vid not in ids:
            raise MissionError(option, spec, f"expected ID=URL for one of {', '.join(ids)}")
        try:
            out[vid] = str(parse_link_url(url))
        except LinkUrlError as exc:
            raise MissionError(option, spec, str(exc)) from None
    return out


def cmd_ground_station(args) -> int:
    from coordination.mission import MissionError
    from ground_station.station import FleetNotReady, GroundStation
    from pacekeeper.deploy.containers import open_run_dir
    from pacekeeper.report.merge import finish_run
    from fleetlink.transport import ZenohTransport, zenoh_options_from_args
    from pacekeeper.missionfile import load_mission
    from fleetlink.runtime import MissionClock, install_stop_signals

    _setup_logging(args.verbose)
    install_stop_signals()
    mission = load_mission(args.mission, args.set, environ=os.environ)
    run_dir = Path(args.run_dir) if args.run_dir else None
    if args.incarnation and run_dir is None:
        raise MissionError("--incarnation", "--run-dir", "a restarted ground station takes the mission up from its record")
    if args.incarnation == "auto":  # a container's command, the same on a restart
        from pacekeeper.deploy.containers import container_incarnation

        args.incarnation = container_incarnation(run_dir, Path(args.started_note))
        if args.incarnation:
            print(f"pacekeeper ground-station: restarted (incarnation {args.incarnation}): taking the mission "
                  "up from the fleet and the record", file=sys.stderr, flush=True)
    when_ready = args.epoch_monotonic is None and args.start_in is None and not args.incarnation
    if args.incarnation and not mission.clock.lockstep:
        # mission time 0 as the first incarnation put it (the host's monotonic clock, which a
        # container shares with its host)
        from pacekeeper.report.merge import read_epoch_note

        note = read_epoch_note(run_dir / "parts")
        if note is None:
            raise MissionError("--incarnation", str(run_dir / "parts" / "epoch.json"), "no epoch: the mission never started")
        epoch = float(note["epoch_monotonic_s"])
    elif args.epoch_monotonic is not None:
        epoch = args.epoch_monotonic
    elif args.start_in is not None:
        epoch = time.monotonic() + args.start_in
    else:
        epoch = math.inf  # set once every process is ready
    clock = MissionClock(epoch, args.speedup)
    if args.merge and not args.incarnation:
        if run_dir is None:
            raise MissionError("--merge", "--run-dir", "merging needs a run directory")
        open_run_dir(run_dir, mission)
    avoidance = False if args.no_avoidance else None
    live = None
    if args.live:
        from pacekeeper.report.foxglove_view import LiveView

        host, port = _live_address(args.live)
        # the token from the environment, not the command line, which every local user can read
        live = LiveView(mission, host, port, origins=tuple(args.live_origin) or None,
                        token=os.environ.get("PACEKEEPER_LIVE_TOKEN") or None)
        print(f"live view: ws://{host}:{live.port} (Foxglove: Open connection, Foxglove WebSocket)", flush=True)
    with ZenohTransport(zenoh_options_from_args(args)) as transport:
        if mission.clock.lockstep:  # mission time granted tick by tick (the router hosts the authority)
            from fleetlink.lockstep import LockstepClock

            from fleetlink.lockstep import CountedTransport

            clock = LockstepClock(transport, _keys(args, mission), "ground_station", mission.dt_s,
                                  step_timeout_s=mission.clock.step_timeout_s)
        fleet = CountedTransport(transport, clock.sent) if mission.clock.lockstep else transport
        gs = GroundStation(mission, fleet, _keys(args, mission), clock, run_dir, avoidance=avoidance,
                           traffic_port=args.traffic_port, traffic_host=args.traffic_bind,
                           vehicle_gcs=_endpoints(args.vehicle_gcs, mission.ids, "--vehicle-gcs"),
                           signing_keys=_signing_keys(args, mission), observer=live,
                           record_truth=[v for v in args.record_truth.split(",") if v], incarnation=args.incarnation)
        try:
            if when_ready:
                gs.wait_for_fleet(args.ready_timeout, args.start_lead)
            gs.run(int(round(mission.duration_s / mission.dt_s)), stop_at_s=args.stop_at)
        except KeyboardInterrupt:
            return 130
        except FleetNotReady as exc:
            from pacekeeper.report.verify import EXIT_NOT_STARTED

            print(f"pacekeeper ground-station: the mission did not start: {exc}", file=sys.stderr, flush=True)
            return EXIT_NOT_STARTED
        finally:
            gs.close()
            if live is not None:
                live.close()
    if args.merge:
        from pacekeeper.report.output import format_summary

        summary = finish_run(run_dir, mission, avoidance=avoidance,
                             extra={"clock": "lockstep" if mission.clock.lockstep else "realtime",
                                    "speedup": None if mission.clock.lockstep else args.speedup})
        print(format_summary(summary), flush=True)
        shown = os.environ.get("PACEKEEPER_RUN_DIR_ON_HOST") or run_dir  # a container's mount, as its host sees it
        print(f"run directory: {shown}  (report.html, summary.json, messages.json, timeseries.csv, run.mcap, "
              "mission.yaml, *.png)", flush=True)
    return 0


def cmd_obstacle(args) -> int:
    from coordination.mission import MissionError
    from agent.process import READY_TIMEOUT_S, wait_for_epoch
    from fleetlink.transport import ZenohTransport, zenoh_options_from_args
    from pacekeeper.missionfile import load_mission
    from fleetlink.clock import utc_clock
    from fleetlink.runtime import MissionClock, install_stop_signals
    from world.obstacle import run_obstacle

    _setup_logging(args.verbose)
    install_stop_signals()
    mission = load_mission(args.mission, args.set, environ=os.environ)
    if mission.obstacle is None:
        raise MissionError(args.mission, "obstacle", "this mission has no obstacle")
    keys = _keys(args, mission)
    with ZenohTransport(zenoh_options_from_args(args)) as transport:
        ready = transport.declare_token(keys.alive(mission.obstacle.id))  # the mission waits for it
        ep = wait_for_epoch(transport, keys, READY_TIMEOUT_S)
        traffic = None
        if args.traffic:
            from world.traffic import TrafficSender
            from world.vehicle import DEFAULT_HOME

            host, _, port = args.traffic.rpartition(":")
            traffic = TrafficSender(host or "127.0.0.1", int(port), DEFAULT_HOME,
                                    icao_address=mission.obstacle.icao_address)
        if mission.clock.lockstep:
            from fleetlink.lockstep import LockstepClock

            from fleetlink.lockstep import CountedTransport

            clock = LockstepClock(transport, keys, "obstacle", mission.dt_s, step_timeout_s=mission.clock.step_timeout_s)
            fleet = CountedTransport(transport, clock.sent)
        else:
            clock = MissionClock(ep.epoch_utc_s, ep.speedup, monotonic=utc_clock())
            fleet = transport
        try:
            run_obstacle(mission, fleet, keys, clock, Path(args.run_dir) if args.run_dir else None, traffic)
        except KeyboardInterrupt:
            return 130
        finally:
            if traffic is not None:
                traffic.close()
            if mission.clock.lockstep:
                clock.close()
            ready.undeclare()
    return 0


def cmd_vehicle(args) -> int:
    from coordination.mission import MissionError
    from pacekeeper.missionfile import load_mission
    from fleetlink.runtime import install_stop_signals
    from world.vehicle import port_for, vehicle_from_mission

    install_stop_signals()
    mission = load_mission(args.mission, args.set, environ=os.environ)
    if args.id not in mission.ids:
        raise MissionError(args.mission, "--id", f"unknown vehicle {args.id!r}")
    index = mission.ids.index(args.id)
    from mavlinkio.signing import SigningError, read_key

    try:
        key = read_key(args.signing_key) if args.signing_key else None
    except SigningError as exc:
        raise MissionError(args.mission, "--signing-key", str(exc)) from None
    server = vehicle_from_mission(mission, args.id, args.port if args.port is not None else port_for(index),
                                  args.gcs_port if args.gcs_port is not None else port_for(index, gcs=True),
                                  speedup=args.speedup, host=args.host,
                                  run_dir=Path(args.run_dir) if args.run_dir else None, signing_key=key,
                                  signing_state_path=Path(args.signing_state) if args.signing_state else None,
                                  tcp_port=args.tcp_port, autopilot=args.autopilot)
    tcp = f", TCP {server.tcp_port}" if server.tcp_port is not None else ""
    print(f"vehicle {args.id}: sysid {server.ap.sysid}, {server.ap.model} ({server.ap.flavour}), UDP {server.port} "
          f"(companion), {server.gcs_port} (GCS){tcp}", flush=True)
    transport = clock = epoch = None
    try:
        if mission.clock.lockstep:  # a participant of the fleet's clock: its physics steps on granted ticks
            from fleetlink.inbox import LatestValue
            from fleetlink.lockstep import LockstepClock
            from fleetlink.transport import ZenohTransport, zenoh_options_from_args
            from fleetlink.wire import decode_epoch

            transport = ZenohTransport(zenoh_options_from_args(args))
            keys = _keys(args, mission)
            clock = LockstepClock(transport, keys, f"vehicle-{args.id}", mission.dt_s,
                                  step_timeout_s=mission.clock.step_timeout_s)
            epoch = LatestValue(transport, keys.epoch, decode_epoch, "epoch")
            server.use_lockstep(clock, lambda: epoch.get() is not None)
        server.serve()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        for part in (epoch, clock, transport):
            if part is not None:
                part.close()
    return 0


def _key_files(specs: list[str], ids, source: str) -> dict:
    """``--signing-key ID=FILE`` options as ``{id: FILE}``, each id one of ``ids``."""
    from coordination.mission import MissionError

    files = {}
    for spec in specs or []:
        vid, sep, path = spec.partition("=")
        if not sep or vid not in ids:
            raise MissionError(source, "--signing-key", f"{spec!r}: expected ID=FILE with one of {', '.join(ids)}")
        files[vid] = path
    return files


def _signing_keys(args, mission) -> dict:
    """--signing-key ID=FILE (repeatable) over the mission's own signing_key_hex."""
    from coordination.mission import MissionError
    from mavlinkio.signing import SigningError, mission_signing_keys

    try:
        return mission_signing_keys(mission, _key_files(args.signing_key, mission.ids, args.mission))
    except SigningError as exc:
        raise MissionError(args.mission, "--signing-key", str(exc)) from None


def cmd_run(args) -> int:
    from pacekeeper.missionfile import load_mission
    from pacekeeper.report.output import format_summary
    from pacekeeper.deploy.launcher import Launch, ProcessFault

    mission = load_mission(args.mission, args.set, seed=args.seed, environ=os.environ)
    from pacekeeper.deploy.launcher import clock_faults_of, lies_of

    clocks = clock_faults_of(mission, [f for f in args.fault if f.startswith("clock:")])
    lies = lies_of(mission, [f for f in args.fault if f.startswith("lie:")])
    faults = [ProcessFault.parse(f, mission) for f in args.fault if not f.startswith(("clock:", "lie:"))]
    faults += [ProcessFault(**f) for f in mission.resolved.get("process_faults") or [] if f.get("action") != "clock"]
    out = Path(args.out or _default_out(mission.name, "run"))
    live_port = _live_port(args)
    if args.insecure:  # every process's log says it too; the one reading this terminal must see it
        print("pacekeeper: INSECURE (--insecure): no TLS, no access control, unsigned MAVLink", file=sys.stderr,
              flush=True)
    if live_port is not None:
        print(f"live view: ws://127.0.0.1:{live_port} (in Foxglove: Open connection, Foxglove WebSocket)", flush=True)
    launch = Launch(mission, out, speedup=args.speedup, faults=faults, clock_faults=clocks, lies=lies,
                    agents_per_process=args.agents_per_process, avoidance=False if args.no_avoidance else None,
                    mavlink=not getattr(args, "no_mavlink", False), insecure=args.insecure,
                    pki_dir=Path(args.pki) if args.pki else None,
                    external_vehicles=(external := _external_vehicles(args, mission)),
                    external_gcs=_external_gcs(args, mission, external), live_port=live_port, clock=args.clock,
                    external_keys=_external_keys(args, mission, external))
    mode = launch.clock_mode()  # the launcher's own choice, so the label never says another
    if not args.quiet:
        launch.progress = Progress(f"run {mission.name} " + ("lockstep" if mode == "lockstep" else f"x{args.speedup:g}"),
                                   duration_s=mission.duration_s)
    summary = launch.run()
    print(format_summary(summary))
    print(f"run directory: {out}  (report.html: open it; summary.json, messages.json, timeseries.csv, run.mcap, "
          "mission.yaml, *.png, logs/)")
    return _exit_with_verdict(summary)  # an interrupted run's is EXIT_INTERRUPTED


def _live_port(args) -> int | None:
    """The live view's port: the demo's default is given up, with a line saying so, when
    something else holds it; a port the user asked for must be free (a clash fails the run)."""
    from pacekeeper.deploy.launcher import LaunchError, port_is_free

    port = getattr(args, "live", None)
    if port is None or port_is_free(port):
        return port
    if getattr(args, "func", None) is cmd_demo and port == DEFAULT_LIVE_PORT:
        print(f"live view off: 127.0.0.1:{port} is in use (--live PORT to choose another)", file=sys.stderr)
        return None
    raise LaunchError(f"live view: 127.0.0.1:{port} is in use; choose another with --live PORT, or --no-live")


def _external_vehicles(args, mission) -> dict:
    """``run --vehicle ID=URL`` over the mission's ``mavlink.connection``: autopilots the run uses
    instead of spawning its own simulated vehicle."""
    from coordination.mission import MissionError
    from pacekeeper.missionfile import mission_connections

    real = [v.id for v in mission.vehicles if not v.virtual]
    out = {**mission_connections(mission, real), **_endpoints(getattr(args, "vehicle", []) or [], real, "--vehicle")}
    if out and getattr(args, "no_mavlink", False):
        raise MissionError("--vehicle", ", ".join(out), "an external autopilot needs MAVLink: drop --no-mavlink")
    return out


def _external_keys(args, mission, external: dict) -> dict:
    """``run --signing-key ID=FILE`` for the vehicles given with ``--vehicle`` (the run makes its
    own keys for the simulated ones): read here, so a bad file fails the run before anything
    starts; the processes get the file, never the key."""
    from coordination.mission import MissionError
    from mavlinkio.signing import SigningError, mission_signing_keys

    files = _key_files(getattr(args, "signing_key", []), list(external), args.mission)
    try:
        mission_signing_keys(mission, files)
    except SigningError as exc:
        raise MissionError(args.mission, "--signing-key", str(exc)) from None
    return {vid: str(Path(path).resolve()) for vid, path in files.items()}


def _external_gcs(args, mission, external: dict) -> dict:
    """``run --vehicle-gcs ID=URL`` over the mission's ``mavlink.gcs_connection``: the ground
    station's own link to an external autopilot (SITL's second serial port, a telemetry router)."""
    from coordination.mission import MissionError
    from pacekeeper.missionfile import mission_connections

    real = [v.id for v in mission.vehicles if not v.virtual]
    out = {**mission_connections(mission, real, field="gcs_connection"),
           **_endpoints(getattr(args, "vehicle_gcs", []) or [], real, "--vehicle-gcs")}
    alone = [vid for vid in out if vid not in external]
    if alone:
        raise MissionError("--vehicle-gcs", ", ".join(alone), "is the ground station's link to an external autopilot: "
                           "give that vehicle's --vehicle too (a simulated one is watched already)")
    return out


def _exit_with_verdict(summary: dict) -> int:
    """Unsafe, incomplete or failed runs say why in one line (stderr) and exit non-zero."""
    from pacekeeper.report.verify import verdict

    code, reason = verdict(summary)
    if code:
        print(f"pacekeeper: {reason}", file=sys.stderr, flush=True)
    return code


def cmd_compose(args) -> int:
    from pacekeeper.deploy.compose import relative_mission_path, render
    from pacekeeper.missionfile import load_mission

    from pacekeeper.deploy.compose import SECRETS_DIR, write_secrets

    mission = load_mission(args.mission)
    # beside nothing committed by default: the repository's own docker-compose.yml (the default
    # mission's) and its secrets/ are replaced only when asked (-o docker-compose.yml --force)
    out = Path(args.output) if args.output else Path("deploy") / mission.name / "docker-compose.yml"
    text = render(mission, relative_mission_path(args.mission, out), args.run_dir, insecure=args.insecure)
    if args.output == "-":
        sys.stdout.write(text)
    else:
        there = [p for p in (out, out.parent / SECRETS_DIR) if p.exists()]
        if there and not args.force:
            print(f"error: {' and '.join(map(str, there))} already exist{'s' if len(there) == 1 else ''}: "
                  "--force replaces them (or choose another place with -o)", file=sys.stderr)
            return 2
        made = [d for d in [out.parent, *out.parent.parents] if not d.exists()]
        out.parent.mkdir(parents=True, exist_ok=True)
        for d in made:  # whatever the umask (000 made them 0777): written by their owner only
            os.chmod(d, 0o755)
        out.write_text(text, encoding="utf-8")
        os.chmod(out, 0o644)  # whatever the umask: readable, written by its owner only
        real = sum(not v.virtual for v in mission.vehicles)
        secrets = "" if args.insecure else \
            f"; secrets in {write_secrets(mission, out.resolve().parent / SECRETS_DIR)} (never commit them)"
        print(f"wrote {out}: {real} vehicles and agents, router, ground station{', obstacle' if mission.obstacle else ''}"
              f"{secrets}; build the image, then docker-compose -f {out} up", file=sys.stderr)
    return 0


def cmd_compose_run(args) -> int:
    from pacekeeper.deploy.containers import (ComposeProject, ComposeRun, ContainerFault, deployment_clock,
                                              host_run_dir, lockstep_holds)
    from pacekeeper.report.output import format_summary

    from pacekeeper.deploy.containers import ensure_secrets

    made = ensure_secrets(args.file)
    if made:
        print(f"compose-run: made the deployment's secrets in {made}", file=sys.stderr)
    env = {**os.environ, "SPEEDUP": repr(args.speedup)}
    if args.clock:
        env["CLOCK"] = args.clock
    project = ComposeProject(args.file, args.project_name, env=env)
    faults = [ContainerFault.parse(f, project.services()) for f in args.fault]
    mode, dt_s = deployment_clock(args.file, env)
    if mode == "lockstep":  # the clock holds at each fault's tick while compose-run applies it
        env["HOLD_AT"] = ",".join(str(k) for k in lockstep_holds(faults, dt_s))
    run_dir = host_run_dir(args.file)
    label = "lockstep" if mode == "lockstep" else f"x{args.speedup:g}"
    progress = None if args.quiet else Progress(f"compose {Path(args.file).name} {label}")
    summary = ComposeRun(project, run_dir, faults, timeout_s=args.timeout, progress=progress, dt_s=dt_s).run()
    print(format_summary(summary))
    print(f"run directory: {run_dir}  (report.html: open it; summary.json, messages.json, timeseries.csv, run.mcap, "
          "mission.yaml, *.png, logs/, container_faults.json)")
    return _exit_with_verdict(summary)


def cmd_keys(args) -> int:
    """``keys new FILE``: a fresh 32-byte signing key, owner-only. ``keys setup --vehicle URL
    --key FILE``: give it to an autopilot with SETUP_SIGNING, as MAVProxy's ``signing setup``
    does, over a link you trust (USB, SITL's serial 0): from then on the autopilot refuses
    unsigned packets (ArduPilot: on every port but a USB one)."""
    from fleetlink.security import write_secret
    from mavlinkio.connection import SetupError, setup_signing
    from mavlinkio.signing import SigningError, new_key, read_key

    if args.action == "new":
        if not args.file:
            print("error: keys new FILE: the file to write", file=sys.stderr)
            return 2
        path = Path(args.file)
        if path.exists() and not args.force:
            print(f"error: {path} exists: --force replaces it", file=sys.stderr)
            return 2
        write_secret(path, (new_key().hex() + "\n").encode())
        print(f"wrote {path} (mode 0600): give it to the autopilot with pacekeeper keys setup", file=sys.stderr)
        return 0
    if not (args.vehicle and args.key):
        print("error: keys setup --vehicle URL --key FILE", file=sys.stderr)
        return 2
    try:
        key = read_key(args.key)
    except SigningError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        sysid = setup_signing(args.vehicle, key, timeout_s=args.timeout)
    except SetupError as exc:
        from pacekeeper.report.verify import EXIT_NOT_STARTED

        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NOT_STARTED
    print(f"{args.vehicle}: signing key set on system {sysid}; sign every link to it with this key", file=sys.stderr)
    return 0


def cmd_verify(args) -> int:
    from coordination.mission import MissionError
    from pacekeeper.report.verify import STRICT, applied_checks, freeze_note, verdict, verify

    dropped = None
    if args.dropped:
        try:
            lo, hi = (float(x) for x in args.dropped.split(":"))
        except ValueError:
            raise MissionError("--dropped", args.dropped, "expected LO:HI, e.g. 0.25:0.35") from None
        dropped = (lo, hi)
    given = {"max_coordination_error_s": args.max_coordination_error,
             "final_coordination_error_s": args.max_final_coordination_error,
             "max_tracking_error_m": args.max_tracking_error}
    bounds = {k: v if v is not None else (STRICT[k] if args.strict else None) for k, v in given.items()}
    checks = applied_checks(**bounds, like=args.like, dropped=dropped, rejoined=tuple(args.rejoined),
                            max_clock_error_s=args.max_clock_error)
    summary, problems = verify(args.run_dir, like=args.like, rejoined=tuple(args.rejoined), dropped=dropped,
                               max_clock_error_s=args.max_clock_error, **bounds)
    # the run's own verdict first, the one run, demo and compose-run exit with: they never disagree
    code, why = verdict(summary)
    print(f"{args.run_dir}: the run's verdict: {why}")
    for p in problems:
        print(f"FAIL {args.run_dir}: {p}")
    if bounds["max_coordination_error_s"] is not None:
        note = freeze_note(summary, bounds["max_coordination_error_s"])
        if note:
            print(f"note {args.run_dir}: {note}")
    print(f"{args.run_dir}: checks beyond the verdict: " + ("; ".join(checks) if checks else
          "none asked (--strict: coordination error <= 0.1 s, final <= 0.01 s, each vehicle's max tracking "
          "error <= 1 m)") + ("" if not checks else (": failed" if problems else ": passed")))
    if code:
        return code
    return 1 if problems else 0


def build_parser() -> argparse.ArgumentParser:
    from pacekeeper import __version__

    parser = argparse.ArgumentParser(prog="pacekeeper", description=(
        "Time coordination and collision avoidance for fleets of robots and drones: one subcommand per job "
        "(pacekeeper COMMAND --help for each)."))
    parser.add_argument("--version", action="version", version=f"pacekeeper {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def mission_args(p):
        p.add_argument("mission", help="mission file (YAML)")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                       help="override a mission field, e.g. --set gains.a=2 --set vehicles.0.model.type=ideal")

    def kernel_arg(p):
        p.add_argument("--kernel", choices=("auto", "numba", "numpy"), default="auto",
                       help="the simulator's per-link loops: compiled (numba, the fast extra), numpy (the reference), "
                            "or auto: numba when installed; the results are the same to the bit")

    p = sub.add_parser("sim", help="run a mission in the fast single-process simulator")
    mission_args(p)
    p.add_argument("--out", help="run directory (default: runs/<mission>-sim-<time>)")
    p.add_argument("--no-avoidance", action="store_true", help="switch the collision-avoidance law off")
    p.add_argument("--seed", type=int, help="override the mission's seed")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    kernel_arg(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("check", help="validate a mission and print its derived quantities")
    mission_args(p)
    p.add_argument("--window", type=float, default=1.0, help="window T [s] of the PE-like condition eq. 10")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--sitl", action="store_true",
                   help="print the ArduPilot SITL command for each vehicle, the run arguments that fly them, and "
                        "the autopilot parameters the plan needs")
    p.add_argument("--detail", action="store_true",
                   help="also search the gains gains: auto would choose (seconds; done anyway when the mission's "
                        "own gains fail)")
    p.set_defaults(func=cmd_check)

    def security_args(p):
        p.add_argument("--pki", metavar="DIR",
                       help="your fleet CA (ca.pem) and one certificate and key per process (NAME.pem, NAME.key); "
                            "default: a fresh CA per run under RUN_DIR/secrets (docs/security.md)")
        p.add_argument("--insecure", action="store_true",
                       help="plain TCP, no certificates, no access control, unsigned MAVLink (says so on every start)")

    def process_args(p):
        from fleetlink.transport import add_zenoh_arguments

        p.add_argument("--mission", required=True, help="mission file (YAML)")
        p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                       help="override a mission field, e.g. --set gains.a=2 (dotted path, list indices, a YAML value)")
        p.add_argument("--run-dir", help="write records under RUN_DIR/parts")
        p.add_argument("--prefix", default="pk", help="key prefix (default pk)")
        p.add_argument("--verbose", action="store_true", help="log at DEBUG level")
        add_zenoh_arguments(p)

    p = sub.add_parser("agent", help="run one or more agents (one per vehicle) on the fleet link")
    process_args(p)
    p.add_argument("--id", required=True, help="vehicle id, or several separated by commas")
    p.add_argument("--rejoin", action="store_true", help="take up gamma from the neighbours (after a restart)")
    p.add_argument("--incarnation", type=int, help=argparse.SUPPRESS)  # default: the next free one in the run dir
    p.add_argument("--vehicle", action="append", default=[], metavar="ID=URL",
                   help="command this vehicle's autopilot over MAVLink 2: tcp:HOST:PORT (ArduPilot SITL's 5760), "
                        "udpin:HOST:PORT, udpout:HOST:PORT (or HOST:PORT), tcpin:HOST:PORT, or a serial "
                        "DEVICE[,BAUD] (default: the mission's vehicles[].mavlink.connection)")
    p.add_argument("--signing-key", action="append", default=[], metavar="ID=FILE",
                   help="vehicle ID's MAVLink 2 signing secret (64 hex digits in FILE, mode 0600)")
    p.add_argument("--clock-fault", metavar="SPEC",
                   help="run this process on a wrong clock, to test the offset estimate: clock:ID+0.5s, "
                        "clock:ID@200ppm or both (ID one of --id)")
    p.add_argument("--lie", metavar="SPEC",
                   help="an insider's lie, for tests of the ground station's dispute rule: lie:ID+1.0@20[:until@52] "
                        "publishes ID's gamma 1 s further along than it is from 20 s (ID one of --id)")
    p.add_argument("--clock-timeout", type=float, default=None, metavar="S",
                   help="real seconds to wait for the ground station's clock before giving up (default 60)")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("vehicle", help="a simulated MAVLink 2 vehicle (SITL-like) for one mission vehicle")
    p.add_argument("--mission", required=True, help="mission file (YAML)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a mission field, e.g. --set gains.a=2 (dotted path, list indices, a YAML value)")
    p.add_argument("--id", required=True, help="the mission vehicle this process simulates")
    p.add_argument("--port", type=int, help="companion endpoint (default 14560 + 10 * index)")
    p.add_argument("--gcs-port", type=int, help="GCS endpoint (default 14561 + 10 * index)")
    p.add_argument("--host", default="127.0.0.1", help="address both endpoints bind (0.0.0.0 in a container)")
    p.add_argument("--tcp-port", type=int, metavar="PORT",
                   help="also serve MAVLink on this TCP port, as ArduPilot SITL does on 5760 (tcp:HOST:PORT clients)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"),
                   help="the autopilot it behaves like (default: the mission's vehicles[].mavlink.autopilot, ardupilot)")
    p.add_argument("--speedup", type=float, default=1.0, help="vehicle seconds per real second")
    p.add_argument("--run-dir", help="record the vehicle's true state after every physics step in "
                                     "RUN_DIR/parts/vehicle-ID.csv (what the summary judges safety on)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="sign both ports with this MAVLink 2 secret (64 hex digits); nothing unsigned is accepted")
    p.add_argument("--signing-state", metavar="FILE",
                   help="keep the signing timestamps here across restarts, so a replay after one is refused")
    p.add_argument("--prefix", default="pk", help="key prefix of the fleet link (lockstep: the clock's keys)")
    from fleetlink.transport import add_zenoh_arguments as _zenoh_args

    _zenoh_args(p)
    p.set_defaults(func=cmd_vehicle)

    p = sub.add_parser("ground-station", help="the virtual leader: epoch, obstacle sensing, avoidance, pace")
    process_args(p)
    p.add_argument("--speedup", type=float, default=1.0, help="mission seconds per real second")
    p.add_argument("--start-in", type=float, metavar="S",
                   help="start mission time 0 this many real seconds after start-up, whoever is there "
                        "(default: when every agent and the obstacle have said they are ready)")
    p.add_argument("--ready-timeout", type=float, default=120.0, metavar="S",
                   help="real seconds to wait for every process to be ready before giving up (exit 3)")
    p.add_argument("--start-lead", type=float, default=1.0, metavar="S",
                   help="real seconds from 'everyone is ready' to mission time 0")
    p.add_argument("--epoch-monotonic", type=float, help=argparse.SUPPRESS)
    p.add_argument("--incarnation", type=_incarnation, default=0,
                   help="a restart's number (1, 2, ...): take the mission under way up from the run directory's "
                        "record and the fleet, instead of starting it; auto (a container's command): 0 the first "
                        "time, the next free one after a restart, as --started-note tells")
    p.add_argument("--started-note", metavar="FILE", default=STARTED_NOTE,
                   help="with --incarnation auto: the file that says this ground station has started before, "
                        "outside the run directory (a container's own file system; default %(default)s)")
    p.add_argument("--no-avoidance", action="store_true", help="fly the schedule without the collision-avoidance law")
    p.add_argument("--stop-at", type=float, help="stop at this mission time (fault injection)")
    p.add_argument("--traffic-port", type=int, help="sense the obstacle as MAVLink ADSB_VEHICLE traffic on this UDP port")
    p.add_argument("--traffic-bind", default="127.0.0.1", metavar="HOST",
                   help="address the traffic port binds (0.0.0.0 in a container)")
    p.add_argument("--vehicle-gcs", action="append", default=[], metavar="ID=URL",
                   help="a vehicle's GCS MAVLink endpoint: its own telemetry, for proxy states and the safe state")
    p.add_argument("--record-truth", default="", metavar="ID[,ID...]",
                   help="record these vehicles' truth from their GCS telemetry (external autopilots, which keep no "
                        "record for the run)")
    p.add_argument("--signing-key", action="append", default=[], metavar="ID=FILE",
                   help="vehicle ID's MAVLink 2 signing secret (64 hex digits in FILE, mode 0600)")
    p.add_argument("--merge", action="store_true",
                   help="own the run directory: clear it at the start, merge every process's records at the end "
                        "(a deployment without the launcher, such as docker-compose)")
    p.add_argument("--live", metavar="[HOST:]PORT",
                   help="serve the fleet live on a Foxglove WebSocket (ws://HOST:PORT; host 127.0.0.1 by default); "
                        "with PACEKEEPER_LIVE_TOKEN set, clients must give ?token=... too")
    p.add_argument("--live-origin", action="append", default=[], metavar="ORIGIN",
                   help="a browser origin the live view admits (repeatable; default the Foxglove app's and local "
                        "pages'; clients that send none, not browsers, are always admitted)")
    p.set_defaults(func=cmd_ground_station)

    p = sub.add_parser("obstacle", help="the simulated non-cooperative obstacle")
    process_args(p)
    p.add_argument("--traffic", metavar="HOST:PORT", help="report as MAVLink ADSB_VEHICLE traffic to this UDP endpoint")
    p.set_defaults(func=cmd_obstacle)

    p = sub.add_parser("router", help="an embedded zenoh router (router-mode session)")
    from fleetlink.transport import add_zenoh_arguments

    add_zenoh_arguments(p)
    p.add_argument("--lockstep", metavar="NAMES", help="host the fleet's lockstep clock for these participants (comma-separated)")
    p.add_argument("--mission", help="the mission (lockstep: its tick, length and clock settings)")
    p.add_argument("--prefix", default="pk", help="key prefix (default pk)")
    p.add_argument("--run-dir", help="lockstep: write the clock's progress and statistics to RUN_DIR/parts/lockstep.json")
    p.add_argument("--hold-at", help=argparse.SUPPRESS)  # ticks before which the launcher applies a fault
    p.add_argument("--start-timeout", type=float, default=300.0, metavar="S",
                   help="lockstep: real seconds to wait for every participant before giving up")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("run", help="run a mission as separate processes over zenoh on loopback")
    mission_args(p)
    p.add_argument("--out", help="run directory (default: runs/<mission>-run-<time>)")
    p.add_argument("--speedup", type=float, default=4.0,
                   help="realtime: mission seconds per real second (default 4); lockstep runs as fast as it can")
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="lockstep: every process does each tick before the next (default with simulated "
                        "vehicles: a busy machine slows the run, never changes it); realtime: on the hosts' "
                        "clocks at --speedup (real autopilots; docs/network.md, time)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="process fault: kill:ID@T[:restart@T2] (ID an agent or ground_station), "
                        "pause:ID@T:resume@T2 (SIGSTOP/SIGCONT), "
                        "stop:ground_station@T (mission seconds), or a clock fault for the whole mission: "
                        "clock:ID+0.5s, clock:ID-300ms, clock:ID@200ppm (docs/network.md, time), or an "
                        "insider's lie: lie:ID+1.0@20[:until@52] (ID's agent says it is 1 s further along; "
                        "docs/law.md, disputed states)")
    p.add_argument("--agents-per-process", type=int, default=1, metavar="N",
                   help="host N agents in each agent process (default 1; packing many saves CPU on large fleets)")
    p.add_argument("--vehicle", action="append", default=[], metavar="ID=URL",
                   help="fly this external autopilot for vehicle ID instead of a simulated one, e.g. "
                        "drone1=tcp:127.0.0.1:5760 (ArduPilot SITL); any MAVLink connection string (docs/autopilots.md)")
    p.add_argument("--vehicle-gcs", action="append", default=[], metavar="ID=URL",
                   help="the ground station's own link to that external autopilot, e.g. drone1=tcp:127.0.0.1:5762 "
                        "(SITL's second serial port): its truth, proxy states and holds from the autopilot itself")
    p.add_argument("--signing-key", action="append", default=[], metavar="ID=FILE",
                   help="that external autopilot's MAVLink 2 signing key (64 hex digits, mode 0600; set on it with "
                        "pacekeeper keys setup): the agent and the ground station sign with it")
    p.add_argument("--no-mavlink", action="store_true",
                   help="no simulated MAVLink vehicles: the agents move their vehicle models themselves "
                        "(by default each vehicle is a MAVLink 2 SITL-like process the agent commands)")
    p.add_argument("--no-avoidance", action="store_true", help="fly the schedule without the collision-avoidance law")
    p.add_argument("--seed", type=int, help="override the mission's seed (faults, random topologies)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    live_args(p, default=None)
    security_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("compose", help="write the docker-compose deployment of a mission")
    p.add_argument("mission", help="mission file (YAML)")
    p.add_argument("-o", "--output", help="compose file to write, its folders made if missing (default "
                                          "deploy/MISSION_NAME/docker-compose.yml; - for stdout)")
    p.add_argument("--force", action="store_true", help="replace an existing compose file and its secrets/")
    p.add_argument("--run-dir", default="./runs/compose", help="host run directory, relative to the compose file")
    p.add_argument("--insecure", action="store_true",
                   help="plain TCP, no certificates, no access control, unsigned MAVLink (says so on every start)")
    p.set_defaults(func=cmd_compose)

    p = sub.add_parser("compose-run", help="run a compose deployment to its end, with container-level faults")
    p.add_argument("--file", "-f", default="docker-compose.yml", help="compose file (default docker-compose.yml)")
    p.add_argument("--project-name", "-p", default="pacekeeper", help="compose project name (default pacekeeper)")
    p.add_argument("--speedup", type=float, default=4.0,
                   help="realtime: mission seconds per real second (default 4); lockstep runs as fast as it can")
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="lockstep: every container does each tick before the next (the compose file's default when "
                        "every vehicle is simulated); realtime: each on its own clock (sets CLOCK)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="kill:ID@T[:restart@T2] | pause:ID@T:resume@T2 | disconnect:ID@T:reconnect@T2 "
                        "(ID: a vehicle id or a service; T: mission seconds)")
    p.add_argument("--timeout", type=float, default=600.0, help="real seconds before giving up (default 600)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compose_run)

    p = sub.add_parser("keys", help="MAVLink 2 signing keys: make one, or set one on an autopilot")
    p.add_argument("action", choices=("new", "setup"), help="new FILE: make a key; setup: give it to an autopilot")
    p.add_argument("file", nargs="?", help="new: the key file to write (64 hex digits, mode 0600)")
    p.add_argument("--vehicle", metavar="URL", help="setup: the autopilot, over a link you trust (tcp:127.0.0.1:5760)")
    p.add_argument("--key", metavar="FILE", help="setup: the key file")
    p.add_argument("--timeout", type=float, default=30.0, help="setup: real seconds to wait for the autopilot")
    p.add_argument("--force", action="store_true", help="new: replace an existing file")
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("verify", help="re-judge a run directory: the run's own verdict, and the stricter checks asked for")
    p.add_argument("run_dir", help="a run directory (with summary.json)")
    p.add_argument("--like", metavar="RUN_DIR", help="another run of the same mission and seed to agree with")
    p.add_argument("--strict", action="store_true",
                   help="the bounds a fault-free paper mission keeps: coordination error 0.1 s (max after 1 s), final "
                        "0.01 s, each vehicle's max tracking error 1 m (each option below overrides its own)")
    p.add_argument("--max-coordination-error", type=float, default=None, metavar="S",
                   help="bound on the max coordination error after the first second (not checked by default)")
    p.add_argument("--rejoined", action="append", default=[], metavar="ID", help="this agent must have rejoined")
    p.add_argument("--max-clock-error", type=float, metavar="S",
                   help="every injected clock fault was estimated within S seconds, and no agent held for an uncertain clock")
    p.add_argument("--dropped", metavar="LO:HI", help="the fraction of messages dropped by the link faults lies in [LO, HI]")
    p.add_argument("--max-final-coordination-error", type=float, default=None, metavar="S",
                   help="bound on the coordination error at the end (not checked by default)")
    p.add_argument("--max-tracking-error", type=float, default=None, metavar="M",
                   help="bound on each vehicle's largest distance from its planned p_i(gamma_i), on its true state (not "
                        "checked by default; the verdict itself is OFF PLAN above a mean of 1 m)")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("sweep", help="Monte Carlo: a grid over mission fields times seeds, in the simulator")
    p.add_argument("mission", help="mission file (YAML)")
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help="one axis of the grid, e.g. network.faults.default.loss.p=0,0.1,0.3 (repeat for more)")
    p.add_argument("--seeds", type=int, default=10, metavar="N", help="seeds per grid point (default 10)")
    p.add_argument("--seed-base", type=int, default=1, metavar="S", help="the first seed (default 1): S, S+1, ...")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on a Dask distributed cluster at ADDRESS (tcp://host:8786), or 'local' for a "
                        "two-worker LocalCluster here (docs/sweep.md)")
    p.add_argument("--batch", type=int, metavar="N",
                   help="runs advanced together in one vectorised step (default 1000 here; on a cluster four "
                        "batches per worker, at most 1000 runs each); every run's result is the same at any N")
    p.add_argument("--out", help="sweep directory (default: runs/<mission>-sweep-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    kernel_arg(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("demo", help="run the default mission (paper section 7.2) as a networked fleet, write plots")
    p.add_argument("--out", help="run directory (default: runs/demo)")
    p.add_argument("--speedup", type=float, default=4.0,
                   help="with --clock realtime: mission seconds per real second (default 4)")
    p.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="lockstep (default): every process does each tick before the next, as fast as the "
                        "machine allows; realtime: on the hosts' clocks at --speedup")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    live_args(p, default=DEFAULT_LIVE_PORT)
    security_args(p)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # imported once the command is known: --help and --version stay fast (numpy, scipy, zenoh
    # and matplotlib are seconds of import on a small machine)
    from agent.vehicle_client import VehicleError
    from coordination.mission import MissionError
    from fleetlink.runtime import RuntimeFault
    from fleetlink.transport import LinkConfigError, LinkError
    from pacekeeper.deploy.containers import ContainerError
    from pacekeeper.deploy.launcher import LaunchError
    from pacekeeper.report.verify import EXIT_BAD_INPUT, EXIT_NOT_STARTED, VerifyError
    from pacekeeper.sweep import SweepError
    from records.run_dir import RunDirError
    from sim.errors import BatchError
    try:
        return args.func(args)
    except (MissionError, SweepError, BatchError, VerifyError, RunDirError, LinkConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (LinkError, RuntimeFault, LaunchError, VehicleError, ContainerError) as exc:
        # the run could not start or go on: its own code, never UNSAFE's 3
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_NOT_STARTED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

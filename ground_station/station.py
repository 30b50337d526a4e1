"""``pacekeeper ground-station``: the virtual leader. Announces the epoch, senses the obstacle,
estimates its virtual time and pace (eq. 13-14), runs the avoidance law and publishes the
bounded, rate-limited pace to the leaders every tick; hosts the mission's virtual leaders and
watches the fleet's liveliness."""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Callable


from coordination.agent_core import AgentCore
from coordination.conflicts import conflicts_for
from coordination.faults import FaultSpec
from coordination.geo import DEFAULT_HOME
from coordination.mission import Mission
from coordination.station_core import StationCore, StationDecision, StationSnapshot
from fleetlink.clock import ClockServer
from fleetlink.inbox import GROUND_STATION, Inbox, LatestValue
from mavlinkio.signing import mission_signing_keys
from fleetlink.transport import Transport
from fleetlink.runtime import MissionClock, TickStats, first_tick, frozen_s
from coordination.avoidance import PaceState
from records.run_dir import (AGENT_COLUMNS, STATION_COLUMNS_HEAD, CsvRecorder, agent_record_path, fmt, record_row,
                             station_counters_path, station_record_path, station_resume)
from fleetlink.wire import (EpochMsg, Keys, ObstacleMsg, PaceMsg, SafeMsg, StateMsg, decode_sensor, encode_epoch,
                            encode_obstacle, encode_pace, encode_safe, encode_state)

from fleetlink.lockstep import LockstepClock, Owed, SentSince, arrivals, on_key, to_port, to_vehicle

from .traffic import TrafficReceiver
from .vehicles import VehicleWatch
from .view import VIEW_EVERY, FleetFrame

log = logging.getLogger("pacekeeper.ground_station")

EPOCH_PERIOD_S = 0.2  # real seconds between epoch announcements (late joiners learn it quickly)
VEHICLES_KNOWN_S = 5.0  # real seconds for every vehicle's GCS link to answer before the start
GS_BEHIND_MAX_TICKS = 5  # further behind the mission clock than this, the ground station skips to now
TRUTH_TAIL_S = 0.5  # real seconds the station keeps recording external autopilots' truth after the last tick
COUNTERS_EVERY = 50  # ticks between two writes of the counters and flushes of the record (a killed station's stay)
EPOCH_SEQ_STEP = 1_000_000  # each incarnation's epoch announcements count on from here: never taken for replays


READY_LOG_EVERY_S = 5.0  # real seconds between "waiting for ..." lines while the fleet starts


class FleetNotReady(RuntimeError):
    """Some processes never said they were ready: the mission does not start without them."""

    def __init__(self, missing: list[str], timeout_s: float):
        super().__init__(f"not ready after {timeout_s:g} s: {', '.join(missing)}")
        self.missing = missing


def epoch_note_path(run_dir: Path) -> Path:
    return Path(run_dir) / "parts" / "epoch.json"


class TrafficOwed(Owed):
    """The obstacle's ADS-B reports owed to the ground station: counted from the port they come
    from (named in the grant), so a spoofer's are read and judged, never taken for them."""

    def __init__(self, receiver: TrafficReceiver):
        self.receiver = receiver
        self.port = receiver.sock.getsockname()[1]
        super().__init__(to_port("adsb", self.port), receiver.take)

    def settle(self, counts: dict, deadline_s: float, k: int | None = None) -> None:
        for channel in counts:
            src, sep, dst = channel.partition(">")
            if sep and src.startswith("adsb") and src[4:].isdigit() and dst == str(self.port):
                self.channel, self.receiver.counted_source = channel, int(src[4:])
        super().settle(counts, deadline_s, k)


class GroundStation:
    def __init__(self, mission: Mission, transport: Transport, keys: Keys, clock: MissionClock,
                 run_dir: Path | None, *, avoidance: bool | None = None, traffic_port: int | None = None,
                 traffic_host: str = "127.0.0.1", vehicle_gcs: dict | None = None,
                 signing_keys: dict | None = None, observer: Callable[[FleetFrame], None] | None = None,
                 record_truth: list[str] = (), incarnation: int = 0):
        self.mission, self.transport, self.keys, self.clock = mission, transport, keys, clock
        # a restart (incarnation > 0) takes the mission up from its record so far and the fleet
        self.incarnation = incarnation
        resume = station_resume(Path(run_dir) / "parts", mission.dt_s) if incarnation and run_dir else None
        self._quiet = incarnation > 0  # the fleet it finds at a restart joined long ago: no "joined" events
        self._resume = resume
        self._first_k: int | None = None  # this incarnation's first and last tick
        self._last_k: int | None = None
        self._lockstep = isinstance(clock, LockstepClock)
        # a live view (the command line's Foxglove server): a frame every VIEW_EVERY ticks
        self.observer = observer
        self._events_shown = 0
        signing_keys = mission_signing_keys(mission) if signing_keys is None else signing_keys
        self.run_dir = Path(run_dir) if run_dir else None
        self.avoidance_on = mission.avoidance.enabled if avoidance is None else avoidance
        self.conflicts = conflicts_for(mission) if mission.obstacle is not None else {}
        self.conflict_ids = list(self.conflicts)
        self.virtual = [v.id for v in mission.vehicles if v.virtual]
        # a restarted station's virtual leaders take up the fleet's gamma, as a restarted agent does
        self.cores = {vid: AgentCore(mission, vid, rejoin=incarnation > 0) for vid in self.virtual}
        self.inboxes = {vid: Inbox(transport, keys, vid, mission.neighbours(vid), mission.ids, mission.network.faults,
                                   mission.seed, clock.now_s, dt_s=mission.dt_s) for vid in self.virtual}
        remote = [v for v in mission.ids if v not in self.cores]
        self.leader = next(v.id for v in mission.vehicles if v.role == "leader")
        # The leader's state, if it is a remote agent (no fault injection: the ground station is
        # an observer here, not a link of the law) ...
        self.remote = remote
        # Every remote agent's state (no fault injection: the ground station is an observer here,
        # not a link of the law): the leader's gamma, and where a proxied vehicle was.
        self.watch = Inbox(transport, keys, GROUND_STATION, remote, mission.ids, FaultSpec(), mission.seed,
                           clock.now_s, dt_s=mission.dt_s)
        # The vehicles' own telemetry over MAVLink (their GCS endpoints): the truth for proxies
        # and for the safe state.
        truth_paths = ({vid: Path(run_dir) / "parts" / f"autopilot-{vid}.csv" for vid in record_truth}
                       if run_dir and vehicle_gcs else {})
        self.vehicles = (VehicleWatch(vehicle_gcs, clock.now_s, signing_keys=signing_keys, truth_paths=truth_paths)
                         if vehicle_gcs else None)
        self._held_by_mavlink: set[str] = set()  # vehicles this station put in their hold mode itself
        # ... and every remote agent's telemetry (5x rarer than states), for staleness reports.
        self._last_heard: dict[str, float] = {}
        self._telemetry_subs = [transport.subscribe(keys.telemetry(v), self._telemetry_handler(v)) for v in remote]
        if mission.obstacle is None:
            self.sensor = None
        elif traffic_port is not None:  # the obstacle as MAVLink traffic (ADSB_VEHICLE over UDP)
            self.sensor = TrafficReceiver(traffic_port, DEFAULT_HOME, clock.now_s, traffic_host,
                                          mission.obstacle.icao_address)
        else:
            self.sensor = LatestValue(transport, keys.sensor(mission.obstacle.id), decode_sensor, "sensor")
        self._gated_seq = None
        # the decision, pure (coordination/station_core.py): this shell reads and acts
        self.core = StationCore(mission, self.conflicts, remote, avoidance_on=self.avoidance_on,
                                watching=self.vehicles is not None,
                                held_when_gone=frozenset(record_truth) if vehicle_gcs else frozenset(),
                                resumed=incarnation > 0, last_known_obstacle=resume.obstacle if resume else None,
                                pace=PaceState(resume.pace, resume.pace_dot) if resume else None)
        self.trust = self.core.trust
        self.stats = TickStats(lag_threshold_s=mission.safety.max_lag_s)
        self.events: list[dict] = []
        self._events_lock = threading.Lock()
        self._alive_state: dict[str, bool] = {}
        self._stale: set[str] = set()
        self.tokens = [transport.declare_token(keys.alive(GROUND_STATION))]
        self.tokens += [transport.declare_token(keys.alive(v)) for v in self.virtual]
        self._known_alive = set(mission.ids) | {GROUND_STATION} | ({mission.obstacle.id} if mission.obstacle else set())
        self.unknown_alive = 0
        self._alive_sub = transport.watch_alive(keys.alive_all, self._on_alive)
        self._epoch_seq = incarnation * EPOCH_SEQ_STEP
        # The mission's reference clock (fleetlink/clock.py): this process's clock mapped to UTC
        # once, so the epoch crosses machines; the others estimate their offset to it.
        self._utc_base_s = time.time() - time.monotonic()
        self.clock_server = ClockServer(transport, keys, self.reference_clock)
        self._last_epoch_real = -math.inf
        self.recorders = {}
        self.gs_rec = None
        if self.run_dir is not None:
            parts = self.run_dir / "parts"
            self.gs_rec = CsvRecorder(station_record_path(parts, incarnation),
                                      (*STATION_COLUMNS_HEAD, *[f"gamma_delta_{v}" for v in self.conflict_ids]))
            for vid in self.virtual:
                self.recorders[vid] = CsvRecorder(agent_record_path(parts, vid, incarnation), AGENT_COLUMNS)

    def _event(self, kind: str, who: str, why: str | None = None) -> None:
        with self._events_lock:
            t_s = self.clock.now_s()  # -inf before the mission has an epoch (the fleet starting up)
            ev = {"t_s": round(t_s, 3) if math.isfinite(t_s) else None, "event": kind, "who": who}
            if why:
                ev["why"] = why
            self.events.append(ev)
        log.info("fleet: %s %s%s", who, kind, f" ({why})" if why else "")

    def _telemetry_handler(self, vid: str):
        expected = self.keys.telemetry(vid)

        def handler(key: str, payload: bytes) -> None:
            if key == expected:  # content is not trusted for anything but "it is alive"
                self._last_heard[vid] = self.clock.now_s()

        return handler

    def _on_alive(self, key: str, alive: bool) -> None:
        who = key.rsplit("/", 1)[-1]
        if who not in self._known_alive or key != self.keys.alive(who):
            # a token nobody in the mission declares: counted, never an event or a ready process
            self.unknown_alive += 1
            if self.unknown_alive <= 5:
                log.warning("ignored a liveliness token of an unknown process: %s", key)
            return
        if self._alive_state.get(who) != alive:
            self._alive_state[who] = alive
            if not (self._quiet and alive):
                self._event("joined" if alive else "left", who)

    def expected_ready(self) -> list[str]:
        """Who must be up before mission time 0: every agent (its liveliness token says it holds
        its vehicle, armed and ready) and the obstacle simulator, if the mission has one."""
        out = [v.id for v in self.mission.vehicles if not v.virtual]
        return out + ([self.mission.obstacle.id] if self.mission.obstacle is not None else [])

    def wait_for_fleet(self, timeout_s: float, lead_s: float, *, monotonic=time.monotonic, sleep=time.sleep) -> None:
        """Start when everyone is there, not after a fixed window: wait (at most ``timeout_s``
        real seconds) for every expected liveliness token, then put mission time 0 ``lead_s``
        real seconds ahead, long enough for the epoch announcement to reach every process."""
        expected = self.expected_ready()
        start = monotonic()
        said = start
        while True:
            missing = [w for w in expected if not self._alive_state.get(w)]
            if not missing:
                break
            now = monotonic()
            if now - start > timeout_s:
                self._write_note("ready.json", {"ready": False, "missing": missing, "timeout_s": timeout_s})
                raise FleetNotReady(missing, timeout_s)
            if now - said >= READY_LOG_EVERY_S:
                log.info("waiting for: %s", ", ".join(missing))
                said = now
            if self.vehicles is not None:
                self.vehicles.poll()  # its own link to every vehicle, before the start (lockstep counts on it)
            sleep(0.02)
        self._know_vehicles(monotonic, sleep)  # and its own link to every vehicle up before the start
        self.clock.epoch_s = monotonic() + lead_s
        log.info("every process is ready after %.1f s: mission time 0 in %.1f s", monotonic() - start, lead_s)
        self._write_note("ready.json", {"ready": True, "after_s": monotonic() - start})

    def _know_vehicles(self, monotonic=time.monotonic, sleep=time.sleep) -> None:
        """Its own link to every vehicle answering (their sysids known: lockstep reads by them), or
        VEHICLES_KNOWN_S real seconds."""
        until = monotonic() + VEHICLES_KNOWN_S
        while (self.vehicles is not None and monotonic() < until
               and not all(v in self.vehicles.sysid for v in self.vehicles.peers)):
            self.vehicles.poll()
            sleep(0.02)

    def reference_clock(self) -> float:
        """The ground station's clock on the UTC scale: what the epoch and the clock replies are on."""
        return self.clock.monotonic() + self._utc_base_s

    def write_epoch_note(self) -> None:
        """Mission time 0 on the host's monotonic clock and on the wall clock, for what is not on
        the fleet link: the launcher and container tooling schedule faults by it, and the merge
        maps the vehicles' own (monotonic) truth records to mission time with it."""
        c = self.clock
        if isinstance(c, LockstepClock):  # mission time is granted: the vehicles stamp their truth with it
            self._write_note("epoch.json", {"clock": "lockstep", "epoch_monotonic_s": 0.0, "epoch_unix_s": time.time(),
                                            "epoch_utc_s": 0.0, "speedup": 1.0, "duration_s": self.mission.duration_s})
            return
        self._write_note("epoch.json", {
            "epoch_monotonic_s": c.epoch_s, "epoch_unix_s": time.time() + (c.epoch_s - time.monotonic()),
            "epoch_utc_s": c.epoch_s + self._utc_base_s,
            "speedup": c.speedup, "duration_s": self.mission.duration_s})

    def _write_note(self, name: str, data: dict) -> None:
        if self.run_dir is not None:
            path = self.run_dir / "parts" / name
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(data))
            tmp.replace(path)  # readers never see half a note

    def announce_epoch(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_epoch_real >= EPOCH_PERIOD_S:
            self._epoch_seq += 1
            epoch_utc_s = self.clock.epoch_s + self._utc_base_s
            self.transport.publish(self.keys.epoch, encode_epoch(EpochMsg(self._epoch_seq, epoch_utc_s, self.clock.speedup)))
            self._last_epoch_real = now

    def step(self, k: int, t_s: float) -> None:
        """One tick: read (the snapshot), decide (``StationCore.step``), act (publish, command, record)."""
        mission = self.mission
        self._first_k = k if self._first_k is None else self._first_k
        self._last_k = k
        self.announce_epoch()
        for vid, core in self.cores.items():  # a restart's virtual leaders, once they hear the fleet
            if not core.joined and core.take_up(t_s, self.inboxes[vid].neighbours(t_s, mission.network.freshness_s)):
                self._event("rejoined", vid, f"took up the fleet's gamma, {float(core.state.gamma[0]):.2f} s")
        snap = self._snapshot(k, t_s)
        d = self.core.step(snap)
        for kind, who, why in d.events:
            self._event(kind, who, why)
        # stamped, as the agents' states are, with the tick it is for (the next): a receiver on the
        # same tick never reads it early, however fast this station is (lockstep)
        self.transport.publish(self.keys.pace, encode_pace(PaceMsg(k, t_s + mission.dt_s, d.pace.pace, d.pace.pace_dot)))
        if d.publish_obstacle:
            # each vehicle's gamma_delta stays in the record: a map sized by the fleet would make
            # every receiver's decode as costly as the fleet is large (fleetlink.wire.LIMITS)
            self.transport.publish(self.keys.obstacle(mission.obstacle.id), encode_obstacle(
                ObstacleMsg(k, t_s, d.estimate.s_s, d.estimate.pace_o)))
        for vid, g, rate in d.proxies:
            self.transport.publish(self.keys.proxy(vid), encode_state(StateMsg(vid, k, t_s + mission.dt_s, g, rate,
                                                                               mission.vehicle(vid).role)))
        if self.vehicles is not None:
            self._command_holds(d, snap.down)
        # every tick, also with nobody to hold: its silence is how the agents learn the ground station is gone
        self.transport.publish(self.keys.safe, encode_safe(SafeMsg(k, t_s + mission.dt_s, d.hold)))
        for vid, core in [(v, c) for v, c in self.cores.items() if c.joined]:
            nbs = self.inboxes[vid].neighbours(t_s, mission.network.freshness_s)
            rec = core.tick(k, t_s, nbs, d.pace.pace)
            self.transport.publish(self.keys.state(vid), encode_state(StateMsg(vid, k, *core.published(t_s), core.spec.role)))
            if vid in self.recorders:
                self.recorders[vid].add(record_row(rec, vid, core.spec.role))
        if self.observer is not None and k % VIEW_EVERY == 0:
            self._show(snap, d)
        if self.gs_rec is not None:
            est = d.estimate
            self.gs_rec.add((k, fmt(t_s), fmt(d.pace.pace), fmt(d.decision.raw_pace),
                             fmt(est.pace_o if est else math.nan), fmt(est.s_s if est else math.nan),
                             fmt(snap.gamma_leader_s), int(d.decision.avoidance_active),
                             *[fmt(d.decision.gamma_delta_s.get(v, math.nan)) for v in self.conflict_ids]))
        if k % COUNTERS_EVERY == 0:  # what this incarnation did, up to now, for when it is killed
            self._write_counters()

    def _snapshot(self, k: int, t_s: float) -> StationSnapshot:
        """What this tick decides on, each source read once: the agents' latest states, each
        vehicle's own telemetry, the new obstacle reports, who is down (liveliness, staleness)."""
        mission = self.mission
        states = self.watch.latest(t_s)
        horizon = mission.network.freshness_s + 5 * mission.dt_s  # telemetry comes every 5 ticks
        for vid, heard in list(self._last_heard.items()):  # staleness reports
            stale = t_s - heard > horizon
            if stale and vid not in self._stale:
                self._stale.add(vid)
                self._event("stale", vid)
            elif not stale and vid in self._stale:
                self._stale.discard(vid)
                self._event("fresh", vid)
        if self.leader in self.cores:
            core = self.cores[self.leader]
            gamma_leader = float(core.state.gamma[0]) if core.joined else math.nan
        else:
            m = states.get(self.leader)
            gamma_leader = m.gamma_at(t_s) if m is not None else math.nan
        truth = None
        if self.vehicles is not None:
            self.vehicles.poll()
            age = self.core.truth_age_s
            truth = {vid: seen for vid in self.remote if (seen := self.vehicles.truth(vid, t_s, age)) is not None}
        down = frozenset(v for v in self.remote if self._agent_down(v))
        gone = frozenset(v for v in self.remote if self._alive_state.get(v) is False)
        last_seen = ({v: self.vehicles.seen[v] for v in self.remote if v not in truth and v in self.vehicles.seen}
                     if truth is not None else {})
        return StationSnapshot(k, t_s, gamma_leader, states, truth, tuple(self._sensor_reports(t_s)), down, last_seen,
                               gone)

    def _command_holds(self, d: StationDecision, down: frozenset) -> None:
        """The decision's holds over MAVLink (vehicles without their agent), and the hand-backs."""
        for vid in d.command_hold:
            if vid not in self._held_by_mavlink and self.vehicles.hold(vid):
                self._held_by_mavlink.add(vid)
        for vid in [v for v in self._held_by_mavlink if v not in down]:
            # its agent is back: hand the vehicle back (a hold sent just before the agent's return
            # made the agent yield, as it yields to any GCS; the hand-back is its cue to rejoin)
            if self.vehicles.give_back(vid):
                self._held_by_mavlink.discard(vid)
                self._event("handed back", vid, "its agent is back")

    def _show(self, snap: StationSnapshot, d: StationDecision) -> None:
        """One frame for the live view: the vehicles where their own telemetry puts them (their
        plans at their gammas without it), the gammas, the pace, the obstacle, the new events."""
        mission, t_s = self.mission, snap.t_s
        gammas = {vid: float(core.state.gamma[0]) for vid, core in self.cores.items()}
        for vid, m in snap.states.items():
            gammas[vid] = m.gamma_at(t_s)
        gammas.update(self.core.proxy_gamma)
        pos = {}
        for vid in self.remote:
            seen = snap.truth.get(vid) if snap.truth is not None else None
            if seen is not None:
                pos[vid] = tuple(float(x) for x in seen.pos_enu_m)
            elif snap.truth is None and vid in gammas:
                pos[vid] = tuple(float(x) for x in mission.vehicle(vid).trajectory.position_enu_m(gammas[vid])[0])
        meas = self.trust.trusted if self.sensor is not None else None
        with self._events_lock:
            new, self._events_shown = self.events[self._events_shown:], len(self.events)
        frame = FleetFrame(t_s, pos, gammas, d.pace.pace, d.estimate.pace_o if d.estimate else None,
                           tuple(float(x) for x in meas.pos_enu_m) if meas is not None else None, list(new),
                           truth=self.vehicles is not None)
        try:
            self.observer(frame)
        except Exception:  # a viewer's failure is never the mission's
            log.exception("live view: a frame was not shown")
            self.observer = None

    def _agent_down(self, vid: str) -> bool:
        return vid in self._stale or self._alive_state.get(vid) is False

    def _sensor_reports(self, t_s: float) -> list:
        """What the obstacle sensor read since the last tick, ``[(measurement, t_earliest_s)]``
        (``coordination.sensing.SensorTrust`` judges them)."""
        if self.sensor is None:
            return []
        if isinstance(self.sensor, TrafficReceiver):
            reports = self.sensor.new_reports()
        else:  # the obstacle simulator's own key, which only it may put: its newest value, time-stamped
            meas = self.sensor.get(t_s if self._lockstep else None)
            reports = [(meas, meas.t_s)] if meas is not None and meas.seq != self._gated_seq else []
        if reports:
            self._gated_seq = reports[-1][0].seq
        return reports

    def _lockstep_links(self) -> list:
        """Lockstep, at the first tick: the vehicles' GCS links and the ADS-B port read by count only."""
        links = []
        if self.vehicles is not None:
            for vid, peer in self.vehicles.peers.items():
                addr, sysid = peer.local_address, self.vehicles.sysid.get(vid)
                if addr is not None and sysid is not None:
                    links.append(Owed(to_port(f"mav{sysid}", addr[1]), lambda n, vid=vid: self.vehicles.take(vid, n)))
            self.vehicles.gate(self.clock.now_s)
        if isinstance(self.sensor, TrafficReceiver):
            self.sensor.gated = True
            links.append(TrafficOwed(self.sensor))
        elif self.sensor is not None:
            links.append(arrivals(on_key(self.sensor.key), self.sensor.arrived))
        for inbox in [*self.inboxes.values(), self.watch]:  # what the fleet published on the keys it hears
            links += [arrivals(on_key(key), lambda key=key, ib=inbox: ib.arrived(key)) for key in inbox.subscribed_keys()]
        return links

    def _count_sent(self) -> None:
        if self.vehicles is not None:
            for vid, peer in self.vehicles.peers.items():
                sysid, addr = self.vehicles.sysid.get(vid), peer.local_address
                known = sysid is not None and addr is not None
                self._sent_since.add(self.clock.sent, to_vehicle(sysid, "gcs", addr[1]) if known else None,
                                     vid, peer.sent)

    def run(self, k_end: int, stop_at_s: float | None = None) -> None:
        dt = self.mission.dt_s
        lockstep = self._lockstep
        links = None
        if lockstep:
            def idle():  # while waiting: a (re)starting agent waits for the epoch
                self.announce_epoch()
                if self.vehicles is not None and links is None:  # before the start: its own vehicle links
                    self.vehicles.poll()

            self.clock.idle = idle
            self._sent_since = SentSince()
            if self.vehicles is not None:  # what was sent before the mission is not counted
                for vid, peer in self.vehicles.peers.items():
                    self._sent_since.add(self.clock.sent, None, vid, peer.sent)

            def drain():
                nonlocal links
                links = self._lockstep_links()
                for link in links:
                    link.drain()
                if self.vehicles is not None:  # counting starts now
                    for vid, peer in self.vehicles.peers.items():
                        self._sent_since.add(self.clock.sent, None, vid, peer.sent)

            self.clock.on_drain = drain
            self.clock.before_report = self._count_sent
        if self.incarnation == 0:
            self.write_epoch_note()
        self.announce_epoch(force=True)
        # announce until mission time 0 so every process starts on the same tick
        while self.clock.now_s() < -dt:
            self.announce_epoch()
            time.sleep(min(0.05, -self.clock.now_s() / self.clock.speedup))
        if self.incarnation:
            self._know_vehicles()
        if lockstep:  # a restart learns the tick under way here
            self.clock.start_up()
        k = first_tick(self.clock.now_s(), dt)
        if self.incarnation:
            self._take_up(k)
        while k <= k_end:
            if stop_at_s is not None and k * dt >= stop_at_s:
                self._event("stopped", GROUND_STATION)
                break
            late = self.clock.sleep_until(k * dt)
            behind_s = self.clock.now_s() - k * dt
            if self.stats.note(late, behind_s, k * dt):
                self._event("lagging", GROUND_STATION, f"{behind_s:.2f} s behind the mission clock: its pace is stale")
            if behind_s > GS_BEHIND_MAX_TICKS * self.mission.dt_s:
                k = self._catch_up(k, behind_s)
            if lockstep:
                self.clock.settle(links or [], k)
            self.step(k, k * dt)
            k += 1
        if lockstep:
            self.clock.finish(min(k - 1, k_end))
        elif self.vehicles is not None and self.vehicles.truth_records:
            # an autopilot's truth recorded here must cover the last tick, which its next
            # position report (10 Hz on this link) comes after
            until = time.monotonic() + TRUTH_TAIL_S
            while time.monotonic() < until:
                self.vehicles.poll()
                time.sleep(0.01)

    def _take_up(self, k: int) -> None:
        """A restart's first tick: the mission under way, taken up from the record (the pace, the
        last estimate: ``StationCore.resumed``), the fleet (the virtual leaders' gamma) and the
        sensor; every remote agent counted as heard now, so one that stays silent goes stale."""
        self._quiet = False
        t_s = k * self.mission.dt_s
        for vid in self.remote:
            self._last_heard.setdefault(vid, t_s)
        last = self._resume.k if self._resume is not None else None
        self._event("resumed", GROUND_STATION, f"incarnation {self.incarnation} took the mission up at tick {k}"
                    + (f", {(k - last) * self.mission.dt_s:.2f} s after the last tick on record" if last is not None
                       else ", with no record of the last one"))
        self._write_counters()

    def _catch_up(self, k: int, behind_s: float) -> int:
        """More than a few ticks behind (a starved CPU, a stopped container): replaying the
        missed ticks would decide the pace on a leader's gamma older than the obstacle it is
        compared with (a ground station that ran 2 s behind let robot 1 come 0.17 m from the
        obstacle), so jump to the current tick, carrying the virtual leaders on at their own
        rate. Counted as skipped ticks; behind by more than a freeze, recorded as a freeze too."""
        dt = self.mission.dt_s
        k_now = math.ceil(self.clock.now_s() / dt - 1e-9)
        for core in self.cores.values():
            core.carry_forward((k_now - k) * dt)
        if behind_s > frozen_s(self.mission):
            self.stats.note_freeze(k_now * dt, behind_s, k_now - k)
            log.warning("ground station: %.2f s behind the mission clock: skipping %d ticks", behind_s, k_now - k)
        else:
            self.stats.skipped += k_now - k
        return k_now

    def close(self) -> None:
        self.clock_server.close()
        self._alive_sub.undeclare()
        for sub in self._telemetry_subs:
            sub.undeclare()
        for inbox in [*self.inboxes.values(), self.watch]:
            inbox.close()
        if self.sensor is not None:
            self.sensor.close()
        if self.vehicles is not None:
            self.vehicles.close()
        for tok in self.tokens:
            tok.undeclare()
        for r in [*self.recorders.values(), self.gs_rec]:
            if r is not None:
                r.close()
        self._write_counters()

    def _write_counters(self) -> None:
        """This incarnation's counters (``counters-ground_station[-<n>].json``), written whole
        every COUNTERS_EVERY ticks and at the end; its records flushed with them."""
        if self.run_dir is not None:
            for r in [*self.recorders.values(), self.gs_rec]:
                if r is not None:
                    r.flush()
            counters = {}
            for inbox in self.inboxes.values():
                counters.update(inbox.counters())
            observer = self.watch.counters()
            with self._events_lock:
                events = list(self.events)
            out = {"process": "ground_station", "incarnation": self.incarnation, "ticks": self.stats.as_dict(),
                   "first_tick": self._first_k, "last_tick": self._last_k,
                   "links": counters,
                   "clock": {"reference": True, "served": dict(self.clock_server.served),
                             "rejected": self.clock_server.rejected},
                   "observer": observer, "events": events,
                   "safe_state": {"policy": self.mission.safety.policy, "engagements": self.core.safe_engagements,
                                  "held_ticks": self.core.held_ticks,
                                  # ticks on which a vehicle off its schedule slowed the pace for another
                                  "pace_limited_by_vehicles_ticks": self.core.pair_limited_ticks},
                   "proxied_ticks": self.core.proxied_ticks,
                   "vehicle_telemetry": ({v: {"received": n, "last_seen_s": (self.vehicles.seen[v].t_s
                                                                              if v in self.vehicles.seen else None)}
                                          for v, n in self.vehicles.received.items()}
                                         if self.vehicles is not None else None),
                   "sensor": {"received": self.sensor.received, "rejected": dict(self.sensor.rejected),
                              "implausible": dict(self.trust.implausible) if self.trust else {}}
                   if self.sensor is not None else None,
                   "conflicts": {v: c.__dict__ for v, c in self.conflicts.items()}}
            path = station_counters_path(self.run_dir / "parts", self.incarnation)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(out, indent=1, default=float))
            tmp.replace(path)  # a station killed while writing leaves the last whole one

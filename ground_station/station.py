"""``pacekeeper ground-station``: the virtual leader, the thin shell around the pure
``coordination.station_core.StationCore``. Each tick it reads (one ``StationSnapshot``: the
agents' states, each vehicle's telemetry read once, the new obstacle reports, who is down), the
core decides, and it acts: publishes the pace, the estimate, the proxies and the safe state,
sends the MAVLink holds and hand-backs, records, feeds the live view. It keeps the epoch
(``epoch.py``), the fleet's liveliness (``fleet.py``) and the virtual leaders' ticks."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Callable

from coordination.agent_core import AgentCore
from coordination.avoidance import PaceState
from coordination.conflicts import conflicts_for
from coordination.faults import FaultSpec
from coordination.geo import DEFAULT_HOME
from coordination.mission import Mission
from coordination.station_core import StationCore, StationDecision, StationSnapshot
from fleetlink.inbox import GROUND_STATION, Inbox, LatestValue
from fleetlink.lockstep import LockstepClock
from fleetlink.runtime import MissionClock, TickStats, first_tick, frozen_s
from fleetlink.transport import Transport
from fleetlink.wire import (Keys, ObstacleMsg, PaceMsg, SafeMsg, StateMsg, decode_sensor, encode_obstacle, encode_pace,
                            encode_safe, encode_state)
from mavlinkio.signing import mission_signing_keys
from records.run_dir import station_resume

from .epoch import Epoch, FleetNotReady, write_note
from .fleet import FleetEvents, FleetWatch
from .lockstep_io import StationLockstep
from .record import COUNTERS_EVERY, StationRecord, incarnation_counters
from .traffic import TrafficReceiver
from .vehicles import VehicleWatch
from .view import VIEW_EVERY, FleetFrame, fleet_frame

__all__ = ["FleetNotReady", "GroundStation", "GS_BEHIND_MAX_TICKS"]

log = logging.getLogger("pacekeeper.ground_station")

VEHICLES_KNOWN_S = 5.0  # real seconds for every vehicle's GCS link to answer before the start
GS_BEHIND_MAX_TICKS = 5  # further behind the mission clock than this, the ground station skips to now
TRUTH_TAIL_S = 0.5  # real seconds the station keeps recording external autopilots' truth after the last tick
READY_LOG_EVERY_S = 5.0  # real seconds between "waiting for ..." lines while the fleet starts


class GroundStation:
    def __init__(self, mission: Mission, transport: Transport, keys: Keys, clock: MissionClock,
                 run_dir: Path | None, *, avoidance: bool | None = None, traffic_port: int | None = None,
                 traffic_host: str = "127.0.0.1", vehicle_gcs: dict | None = None,
                 signing_keys: dict | None = None, observer: Callable[[FleetFrame], None] | None = None,
                 record_truth: list[str] = (), incarnation: int = 0):
        self.mission, self.transport, self.keys, self.clock = mission, transport, keys, clock
        self.run_dir = Path(run_dir) if run_dir else None
        # a restart (incarnation > 0) takes the mission up from its record so far and the fleet
        self.incarnation = incarnation
        self._resume = station_resume(self.run_dir / "parts", mission.dt_s) if incarnation and run_dir else None
        self.first_k: int | None = None  # this incarnation's first and last tick
        self.last_k: int | None = None
        self._lockstep = isinstance(clock, LockstepClock)
        self.observer = observer  # a live view (the command line's Foxglove server): a frame every VIEW_EVERY ticks
        signing_keys = mission_signing_keys(mission) if signing_keys is None else signing_keys
        self.conflicts = conflicts_for(mission) if mission.obstacle is not None else {}
        self.virtual = [v.id for v in mission.vehicles if v.virtual]
        # a restarted station's virtual leaders take up the fleet's gamma, as a restarted agent does
        self.cores = {vid: AgentCore(mission, vid, rejoin=incarnation > 0) for vid in self.virtual}
        self.inboxes = {vid: Inbox(transport, keys, vid, mission.neighbours(vid), mission.ids, mission.network.faults,
                                   mission.seed, clock.now_s, dt_s=mission.dt_s) for vid in self.virtual}
        self.remote = [v for v in mission.ids if v not in self.cores]
        self.leader = next(v.id for v in mission.vehicles if v.role == "leader")
        # Every remote agent's state (no fault injection: the ground station is an observer here,
        # not a link of the law): the leader's gamma, and where a proxied vehicle was.
        self.watch = Inbox(transport, keys, GROUND_STATION, self.remote, mission.ids, FaultSpec(), mission.seed,
                           clock.now_s, dt_s=mission.dt_s)
        # The vehicles' own telemetry over MAVLink (their GCS endpoints): the truth for proxies
        # and for the safe state, and an external autopilot's truth record.
        truth_paths = ({vid: self.run_dir / "parts" / f"autopilot-{vid}.csv" for vid in record_truth}
                       if run_dir and vehicle_gcs else {})
        self.vehicles = (VehicleWatch(vehicle_gcs, clock.now_s, signing_keys=signing_keys, truth_paths=truth_paths)
                         if vehicle_gcs else None)
        self._held_by_mavlink: set[str] = set()  # vehicles this station put in their hold mode itself
        if mission.obstacle is None:
            self.sensor = None
        elif traffic_port is not None:  # the obstacle as MAVLink traffic (ADSB_VEHICLE over UDP)
            self.sensor = TrafficReceiver(traffic_port, DEFAULT_HOME, clock.now_s, traffic_host,
                                          mission.obstacle.icao_address)
        else:
            self.sensor = LatestValue(transport, keys.sensor(mission.obstacle.id), decode_sensor, "sensor")
        self._gated_seq = None
        # the decision, pure (coordination/station_core.py): this shell reads and acts
        r = self._resume
        self.core = StationCore(mission, self.conflicts, self.remote,
                                avoidance_on=mission.avoidance.enabled if avoidance is None else avoidance,
                                watching=self.vehicles is not None,
                                held_when_gone=frozenset(record_truth) if vehicle_gcs else frozenset(),
                                resumed=incarnation > 0, last_known_obstacle=r.obstacle if r else None,
                                pace=PaceState(r.pace, r.pace_dot) if r else None)
        self.trust = self.core.trust
        self.stats = TickStats(lag_threshold_s=mission.safety.max_lag_s)
        self.events = FleetEvents(clock.now_s)
        self.tokens = [transport.declare_token(keys.alive(v)) for v in [GROUND_STATION, *self.virtual]]
        # the fleet it finds at a restart joined long ago: no "joined" events for it
        self.fleet = FleetWatch(mission, transport, keys, self.remote, clock.now_s, self.events, quiet=incarnation > 0)
        self.epoch = Epoch(transport, keys, clock, incarnation)
        self.record = StationRecord(self.run_dir, incarnation, list(self.conflicts), self.virtual)

    @property
    def unknown_alive(self) -> int:
        return self.fleet.unknown_alive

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
        start = said = monotonic()
        while missing := self.fleet.missing(expected):
            now = monotonic()
            if now - start > timeout_s:
                write_note(self.run_dir, "ready.json", {"ready": False, "missing": missing, "timeout_s": timeout_s})
                raise FleetNotReady(missing, timeout_s)
            if now - said >= READY_LOG_EVERY_S:
                log.info("waiting for: %s", ", ".join(missing))
                said = now
            if self.vehicles is not None:
                self.vehicles.poll()  # its own link to every vehicle, before the start (lockstep counts on it)
            sleep(0.02)
        self._know_vehicles(monotonic, sleep)  # and its own link to every vehicle up before the start
        # a vehicle that rolls into its start does so in the time before mission time 0
        lead_s += max([self.mission.lead_in_s(v) for v in self.remote] + [0.0]) / self.clock.speedup
        self.clock.epoch_s = monotonic() + lead_s
        log.info("every process is ready after %.1f s: mission time 0 in %.1f s", monotonic() - start, lead_s)
        write_note(self.run_dir, "ready.json", {"ready": True, "after_s": monotonic() - start})

    def _know_vehicles(self, monotonic=time.monotonic, sleep=time.sleep) -> None:
        """Its own link to every vehicle answering, or VEHICLES_KNOWN_S real seconds: their sysids
        known (lockstep reads by them) and their position streams acknowledged. In lockstep a
        stream asked for after the vehicles froze for the start began on whichever tick the
        request came, so a held run's records differed beside CPU hogs (one tick later, 0.337 m
        against 0.340 m); asked for before, every stream starts at mission time 0."""
        until = monotonic() + VEHICLES_KNOWN_S
        while self.vehicles is not None and monotonic() < until and not self.vehicles.answering:
            self.vehicles.poll()
            sleep(0.02)
        if self.vehicles is not None and not self.vehicles.answering:
            log.warning("vehicles whose link to this station does not answer yet: %s",
                        ", ".join(v for v in self.vehicles.peers if v not in self.vehicles.stream_result))

    def step(self, k: int, t_s: float) -> None:
        """One tick: read (the snapshot), decide (``StationCore.step``), act (publish, command, record)."""
        mission, keys, publish = self.mission, self.keys, self.transport.publish
        self.first_k = k if self.first_k is None else self.first_k
        self.last_k = k
        self.epoch.announce()
        for vid, core in self.cores.items():  # a restart's virtual leaders, once they hear the fleet
            if not core.joined and core.take_up(t_s, self.inboxes[vid].neighbours(t_s, mission.network.freshness_s)):
                self.events.add("rejoined", vid, f"took up the fleet's gamma, {float(core.state.gamma[0]):.2f} s")
        snap = self._snapshot(k, t_s)
        d = self.core.step(snap)
        for kind, who, why in d.events:
            self.events.add(kind, who, why)
        # stamped, as the agents' states are, with the tick it is for (the next): a receiver on the
        # same tick never reads it early, however fast this station is (lockstep)
        t_next = t_s + mission.dt_s
        publish(keys.pace, encode_pace(PaceMsg(k, t_next, d.pace.pace, d.pace.pace_dot)))
        if d.publish_obstacle:
            # each vehicle's gamma_delta stays in the record: a map sized by the fleet would make
            # every receiver's decode as costly as the fleet is large (fleetlink.wire.LIMITS)
            publish(keys.obstacle(mission.obstacle.id), encode_obstacle(ObstacleMsg(k, t_s, d.estimate.s_s,
                                                                                    d.estimate.pace_o)))
        for vid, g, rate in d.proxies:
            publish(keys.proxy(vid), encode_state(StateMsg(vid, k, t_next, g, rate, mission.vehicle(vid).role,
                                                           vid in d.overrides)))
        if self.vehicles is not None:
            self._command_holds(d, snap.down)
        # every tick, also with nobody to hold: its silence is how the agents learn the ground station is gone
        publish(keys.safe, encode_safe(SafeMsg(k, t_next, d.hold)))
        for vid, core in [(v, c) for v, c in self.cores.items() if c.joined]:
            rec = core.tick(k, t_s, self.inboxes[vid].neighbours(t_s, mission.network.freshness_s), d.pace.pace)
            publish(keys.state(vid), encode_state(StateMsg(vid, k, *core.published(t_s), core.spec.role)))
            self.record.agent(vid, rec, core.spec.role)
        if self.observer is not None and k % VIEW_EVERY == 0:
            self._show(snap, d)
        self.record.tick(k, t_s, d, snap.gamma_leader_s)
        if k % COUNTERS_EVERY == 0:  # what this incarnation did, up to now, for when it is killed
            self.record.write_counters(incarnation_counters(self))

    def _snapshot(self, k: int, t_s: float) -> StationSnapshot:
        """What this tick decides on, each source read once: the agents' latest states, each
        vehicle's own telemetry, the new obstacle reports, who is down (liveliness, staleness)."""
        states = self.watch.latest(t_s)
        self.fleet.check_staleness(t_s)
        if self.leader in self.cores:
            core = self.cores[self.leader]
            gamma_leader = float(core.state.gamma[0]) if core.joined else math.nan
        else:
            m = states.get(self.leader)
            gamma_leader = m.gamma_at(t_s) if m is not None else math.nan
        truth, last_seen = None, {}
        if self.vehicles is not None:
            self.vehicles.poll()
            age = self.core.truth_age_s
            truth = {vid: seen for vid in self.remote if (seen := self.vehicles.truth(vid, t_s, age)) is not None}
            last_seen = {v: self.vehicles.seen[v] for v in self.remote if v not in truth and v in self.vehicles.seen}
        down = frozenset(v for v in self.remote if self.fleet.down(v))
        gone = frozenset(v for v in self.remote if self.fleet.gone(v))
        return StationSnapshot(k, t_s, gamma_leader, states, truth, tuple(self._sensor_reports(t_s)), down, last_seen,
                               gone)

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
                self.events.add("handed back", vid, "its agent is back")

    def _show(self, snap: StationSnapshot, d: StationDecision) -> None:
        """One frame for the live view; a viewer that fails is dropped, never the mission."""
        gammas = {vid: float(core.state.gamma[0]) for vid, core in self.cores.items()}
        gammas.update({vid: m.gamma_at(snap.t_s) for vid, m in snap.states.items()})
        gammas.update(self.core.proxy_gamma)
        meas = self.trust.trusted if self.sensor is not None else None
        try:
            self.observer(fleet_frame(self.mission, self.remote, snap, d, gammas, meas, self.events.unshown()))
        except Exception:  # a viewer's failure is never the mission's
            log.exception("live view: a frame was not shown")
            self.observer = None

    def run(self, k_end: int, stop_at_s: float | None = None) -> None:
        dt = self.mission.dt_s
        # the last tick this incarnation steps: the mission's, or the one before a stop
        last = k_end if stop_at_s is None else min(k_end, math.ceil(stop_at_s / dt - 1e-9) - 1)
        for inbox in [*self.inboxes.values(), self.watch]:
            inbox.last_tick = last
        ls = (StationLockstep(self.clock, self.vehicles, self.sensor, [*self.inboxes.values(), self.watch],
                              self.epoch.announce) if self._lockstep else None)
        if self.incarnation == 0:
            write_note(self.run_dir, "epoch.json", self.epoch.note(self.mission.duration_s))
        self.epoch.announce(force=True)
        # announce until mission time 0 so every process starts on the same tick; its own links
        # read meanwhile (an autopilot's truth recorded here must not have a hole at t = 0)
        while (now := self.clock.now_s()) < -dt:
            self.epoch.announce()
            if self.vehicles is not None:
                self.vehicles.poll()
            # the clock read once: read again, mission time may have passed 0 meanwhile (a sleep
            # of a negative length crashed the station at the start on a busy host)
            time.sleep(max(0.0, min(0.02, -now / self.clock.speedup)))
        if self.incarnation:
            self._know_vehicles()
        if ls is not None:  # a restart learns the tick under way here
            self.clock.start_up()
        k = first_tick(self.clock.now_s(), dt)
        if self.incarnation:
            self._take_up(k)
        while k <= k_end:
            if k > last:
                self.events.add("stopped", GROUND_STATION)
                break
            late = self.clock.sleep_until(k * dt)
            behind_s = self.clock.now_s() - k * dt
            if self.stats.note(late, behind_s, k * dt):
                self.events.add("lagging", GROUND_STATION, f"{behind_s:.2f} s behind the mission clock: its pace is stale")
            if behind_s > GS_BEHIND_MAX_TICKS * dt:
                k = self._catch_up(k, behind_s)
            if ls is not None:
                ls.settle(k)
            self.step(k, k * dt)
            k += 1
        if ls is not None:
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
        self.fleet.take_up(k * self.mission.dt_s)
        last = self._resume.k if self._resume is not None else None
        self.events.add("resumed", GROUND_STATION, f"incarnation {self.incarnation} took the mission up at tick {k}"
                        + (f", {(k - last) * self.mission.dt_s:.2f} s after the last tick on record" if last is not None
                           else ", with no record of the last one"))
        self.record.write_counters(incarnation_counters(self))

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
        self.epoch.close()
        self.fleet.close()
        for inbox in [*self.inboxes.values(), self.watch]:
            inbox.close()
        for part in (self.sensor, self.vehicles):
            if part is not None:
                part.close()
        for tok in self.tokens:
            tok.undeclare()
        self.record.close()
        self.record.write_counters(incarnation_counters(self))

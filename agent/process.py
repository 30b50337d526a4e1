"""``pacekeeper agent``: one OS process hosting one or more agents on the fleet link."""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from coordination.mission import Mission
from mavlinkio.signing import mission_signing_keys
from fleetlink.inbox import Inbox, LatestValue
from fleetlink.transport import Transport
from coordination.agent_core import AgentCore, step_agents
from coordination.conflicts import conflicts_for
from coordination.safety import GroundStationLoss
from fleetlink.runtime import MissionClock, TickStats, first_tick, frozen_s, wait_for
from records.run_dir import (AGENT_COLUMNS, CsvRecorder, agent_incarnations, agent_record_path,
                             last_recorded_position, record_row)
from fleetlink.clock import SYNC_TIMEOUT_S, ClockFault, ClockSync, utc_clock
from fleetlink.lockstep import (CountedTransport, LockstepClock, Owed, SentSince, arrivals, on_key, to_port,
                                to_vehicle)
from fleetlink.wire import Keys, StateMsg, decode_epoch, decode_obstacle, decode_safe, encode_map, encode_state
from .flight import POSITION_FRESH_S

log = logging.getLogger("pacekeeper.agent")

EPOCH_TIMEOUT_S = 30.0
READY_TIMEOUT_S = 300.0  # real seconds a ready agent waits for the mission to start (the whole fleet coming up)
TELEMETRY_EVERY = 5
LATE_START_S = 0.5  # mission seconds: an agent that starts later than this rejoins
# A realtime agent more than this many ticks behind its schedule and falling further behind (too
# slow for its ticks) has lost real time: counted and said, which makes the run DEGRADED beyond
# 1 % of its ticks. It does not hold its vehicles for it: holding costs the ramp out of the hold
# (8 s), and at speed-up 4 on a 2-core machine the holds took robot1 0.32 m from the obstacle
# (d_safe 0.4 m) where the same run without them kept 0.51 m (docs/law.md, safe state)
BEHIND_TICKS = 2
CONNECT_TIMEOUT_S = 60.0  # real seconds for a vehicle's first heartbeat (an autopilot still booting)
PREPARE_TIMEOUT_S = 180.0  # real seconds for position, mode, arming and take-off (a slow EKF, a GPS fix)


def pace_stale_s(mission: Mission) -> float:
    """The pace counts as stale after this much mission time without a fresh message: the
    mission's ``safety.max_lag_s``, so a ground station lagging beyond it is stale by construction."""
    return mission.safety.max_lag_s


class AgentHost:
    """Agents of one process: their cores, inboxes, tokens and records over one transport."""

    def __init__(self, mission: Mission, ids: list[str], transport: Transport, keys: Keys, clock: MissionClock,
                 run_dir: Path | None, *, rejoin: bool = False, incarnation: int = 0, vehicles: dict | None = None,
                 tokens: list | None = None, clock_sync=None, clock_fault=None, conflicts: dict | None = None,
                 lie=None):
        self.mission, self.transport, self.keys, self.clock = mission, transport, keys, clock
        # the offset to the ground station's clock (fleetlink/clock.py); None: this process reads
        # the reference clock itself (tests, one host without the exchange)
        self.clock_sync, self.clock_fault = clock_sync, clock_fault
        self.lie = lie  # agent.lie.StateLie: an insider's lie injected for a test, or None
        self.clock_stale_ticks = 0
        self._clock_stale = False
        self._worst_uncertainty_s = 0.0
        self.vehicles = vehicles or {}  # vid -> VehicleClient: command real vehicles over MAVLink
        self.cores = {vid: AgentCore(mission, vid, rejoin=rejoin) for vid in ids}
        hosted = frozenset(ids)
        # Ground-station loss: the protected vehicles' conflicts and the last obstacle estimate
        ob = mission.obstacle
        if conflicts is None:
            conflicts = dict(conflicts_for(mission, only=set(ids))) if ob is not None else {}
        self.conflicts = conflicts
        extra = {"safe": (keys.safe, decode_safe)}
        self.inboxes = {
            vid: Inbox(transport, keys, vid, mission.neighbours(vid), mission.ids, mission.network.faults,
                       mission.seed, clock.now_s, pace=self.cores[vid].is_leader, local_senders=hosted,
                       from_ground_station={**extra, **({"obstacle": (keys.obstacle(ob.id), decode_obstacle)}
                                                        if vid in self.conflicts else {})},
                       dt_s=mission.dt_s)
            for vid in ids
        }
        self._gs_loss = {vid: GroundStationLoss(mission, vid, vid in self.conflicts, pace_stale_s(mission))
                         for vid in ids}
        self._regained: dict[str, int] = {}
        # vehicles whose autopilot went quiet: lost, no gamma published for them until it speaks again
        self._silent: set[str] = set()
        # sender -> the hosted agents that have it as a neighbour (handed its state directly)
        self._local_receivers = {vid: [r for r in ids if vid in mission.neighbours(r)] for vid in ids}
        # liveliness: "ready, holding its vehicle"; run_agents declares it before the epoch exists
        self.tokens = tokens if tokens is not None else [transport.declare_token(keys.alive(vid)) for vid in ids]
        self.stats = TickStats(lag_threshold_s=mission.safety.max_lag_s)
        self._behind = False  # running behind its schedule and falling further behind (realtime)
        self._behind_s: float | None = None  # how far behind the tick before was
        self.run_dir = run_dir
        self.incarnation = incarnation
        self._own_state_at_s: dict[str, float] = {}  # after a freeze: what to fall back on
        self._fallback_after_s = math.inf
        self.recorders = {}
        self._left_at = {}
        if run_dir is not None and incarnation > 0 and not self.vehicles:
            for vid in ids:
                pos = last_recorded_position(Path(run_dir) / "parts", vid, incarnation)
                if pos is not None:
                    self._left_at[vid] = np.array(pos)
        if run_dir is not None:
            for vid in ids:
                self.recorders[vid] = CsvRecorder(agent_record_path(Path(run_dir) / "parts", vid, incarnation),
                                                  AGENT_COLUMNS)

    def clock_stale(self, t_s: float) -> bool:
        """Whether this process's mission time is too uncertain to fly on (network.clock_uncertainty_max_s):
        it then holds its vehicles and publishes nothing, so the others see it stale."""
        if self.clock_sync is None:
            return False
        u = self.clock_sync.uncertainty_s()
        self._worst_uncertainty_s = max(self._worst_uncertainty_s, u if math.isfinite(u) else 1e9)
        stale = not u <= self.mission.network.clock_uncertainty_max_s
        if stale != self._clock_stale:
            self._clock_stale = stale
            log.warning("%s: clock offset uncertainty %.4f s at t=%.2f s: %s", ",".join(self.cores), u, t_s,
                        "holding and reporting stale" if stale else "flying again")
        self.clock_stale_ticks += stale
        return stale

    def clock_report(self) -> dict | None:
        if self.clock_sync is None:
            return None
        out = {**self.clock_sync.report(), "stale_ticks": self.clock_stale_ticks,
               "worst_uncertainty_s": self._worst_uncertainty_s}
        if self.clock_fault is not None:
            out["fault"] = self.clock_fault.fault.spec()
            out["injected_offset_s"] = self.clock_fault.true_offset_s()
        return out

    def step(self, k: int, t_s: float) -> None:
        mission = self.mission
        ticking, dis, records = [], [], []
        clock_stale = self.clock_stale(t_s)
        for vid, core in self.cores.items():
            inbox = self.inboxes[vid]
            vc = self.vehicles.get(vid)
            if vc is not None and vc.flight.regained != self._regained.get(vid, 0):
                # a pilot gave the vehicle back: take gamma up from where it is, as after a restart
                self._regained[vid] = vc.flight.regained
                core.joined = False
            if not core.joined:
                vc = self.vehicles.get(vid)
                if vc is not None:
                    vc.poll()
                # the truth, when there is a vehicle; without one, where the agent's own model of it
                # was left by an earlier incarnation (the vehicle did not move while nobody drove it)
                where = vc.pos_enu_m if vc is not None else self._left_at.get(vid)
                if core.take_up(t_s, inbox.neighbours(t_s, mission.network.freshness_s), where):
                    self._own_state_at_s.pop(vid, None)
                    log.info("%s rejoined at t=%.2f s with gamma=%.3f (its vehicle %.2f s behind the fleet)",
                             vid, t_s, core.state.gamma[0], core.rejoin_lag_s)
                elif not self._resume_own(vid, t_s):
                    continue
            pace_target = None
            if core.is_leader:
                msg = inbox.pace(t_s)
                if msg is not None and t_s - msg.t_s <= pace_stale_s(mission):
                    pace_target = msg.pace
            was = core.holding
            vc = self.vehicles.get(vid)
            measured = vc is not None and vc.pos_enu_m is not None
            core.set_hold(self.must_hold(vid, k, t_s) or clock_stale, vc.pos_enu_m if measured else None,
                          vc.vel_enu_mps if measured else None)
            if core.holding != was:
                log.warning("%s: %s the safe state at t=%.2f s", vid, "enters" if core.holding else "leaves", t_s)
            rec, d = core.begin(k, t_s, inbox.neighbours(t_s, mission.network.freshness_s), pace_target)
            ticking.append(core)
            dis.append(d)
            records.append(rec)
        step_agents(ticking, dis)  # the law for all of this process's agents in one call
        for core, rec in zip(ticking, records):
            vid = core.id
            vc = self.vehicles.get(vid)
            if vc is not None:
                vc.poll()
                if vc.position_fresh():  # the record is what the vehicle reports, not the plan
                    rec.pos_enu_m = vc.pos_enu_m[None, :].copy()
                    rec.vel_enu_mps = vc.vel_enu_mps[None, :].copy()
                    if vid in self._silent:  # it speaks again: take gamma up from where it is
                        self._silent.discard(vid)
                        core.joined = False
                        log.warning("%s: its autopilot is heard again at t=%.2f s: rejoining", vid, t_s)
                elif vc.pos_enu_m is not None:
                    # silent (dead, unplugged): its last word is not where it is; the record
                    # says it does not know, and the run is not called complete. It is lost:
                    # no gamma is published for a vehicle that may no longer exist (the ground
                    # station then takes its last position as an obstacle to the others)
                    rec.pos_enu_m = np.full((1, 3), np.nan)
                    rec.vel_enu_mps = np.full((1, 3), np.nan)
                    if vid not in self._silent:
                        self._silent.add(vid)
                        log.warning("%s: lost: no position from its autopilot for %.1f s at t=%.2f s: its truth "
                                    "is missing, and no gamma is published for it", vid, POSITION_FRESH_S, t_s)
                vc.send_setpoint(*core.setpoint())
            if vid in self._silent:
                if vid in self.recorders:
                    self.recorders[vid].add(record_row(rec, vid, core.spec.role))
                continue
            t_said, gamma, rate = core.published(t_s)
            if self.lie is not None and self.lie.target == vid:
                gamma = self.lie.gamma_said_s(gamma, t_s)
            key, payload = self.keys.state(vid), encode_state(StateMsg(vid, k, t_said, gamma, rate, core.spec.role))
            if not clock_stale:  # a state stamped on a clock nobody can vouch for is not sent
                self.transport.publish(key, payload)  # for the other processes and the ground station
                for r in self._local_receivers[vid]:
                    self.inboxes[r].deliver(vid, key, payload)
            if k % TELEMETRY_EVERY == 0:
                self.transport.publish(self.keys.telemetry(vid), encode_map("telemetry", {
                    "id": vid, "seq": k, "t": t_s, "pos_enu_m": [float(x) for x in rec.pos_enu_m[0]],
                    "vel_enu_mps": [float(x) for x in rec.vel_enu_mps[0]],
                    "tracking_error_m": float(math.dist(rec.pos_enu_m[0], rec.target_enu_m[0])),
                }))
            if vid in self.recorders:
                self.recorders[vid].add(record_row(rec, vid, core.spec.role))

    def must_hold(self, vid: str, k: int, t_s: float) -> bool:
        """Whether this vehicle holds: the ground station's word, or without it
        ``coordination.safety.GroundStationLoss``'s rule on what this vehicle's links hold."""
        inbox, core = self.inboxes[vid], self.cores[vid]
        hold, why = self._gs_loss[vid].must_hold(
            k, t_s, inbox.from_ground_station("safe", t_s),
            lambda: inbox.from_ground_station("obstacle", t_s),
            float(core.state.gamma[0]), float(core.state.gamma_dot[0]),
            lambda: [nb.gamma_dot for nb in inbox.neighbours(t_s, self.mission.network.freshness_s).values()])
        if why is not None:
            log.warning("%s: ground station lost at t=%.2f s: %s", vid, t_s, why)
        return hold

    def hold_until_start(self) -> None:
        """Before mission time 0, keep the vehicles' setpoint streams alive (their failsafe would
        otherwise brake them) at the start of their paths, or rolling into it (``lead_in_s``)."""
        while self.vehicles and self.clock.now_s() < -self.mission.dt_s:
            hold_vehicles(self.mission, self.vehicles, self.clock.now_s())
            # never past tick 0: an agent's rows are the record of a vehicle that keeps none itself
            time.sleep(max(0.0, min(0.05, (-self.mission.dt_s - self.clock.now_s()) / self.clock.speedup)))

    def _lockstep_links(self) -> list:
        """Lockstep, at the first tick: each vehicle link read by count only, timed on mission time."""
        links = []
        for vc in self.vehicles.values():
            addr, sysid = vc.peer.local_address, vc.state.sysid
            vc.use_clock(self.clock.now_s, gated=True)
            if addr is not None and sysid is not None:
                links.append(Owed(to_port(f"mav{sysid}", addr[1]), vc.take))
        for inbox in self.inboxes.values():  # and what the fleet published on the keys it hears
            links += [arrivals(on_key(key), lambda key=key, ib=inbox: ib.arrived(key)) for key in inbox.subscribed_keys()]
        return links

    def _count_sent(self) -> None:
        for vid, vc in self.vehicles.items():
            sysid, addr = vc.state.sysid, vc.peer.local_address
            # a restarted agent's setpoints are taken by its vehicle as they come (not counted)
            known = sysid is not None and addr is not None and self.clock.counted
            self._sent_since.add(self.clock.sent, to_vehicle(sysid, "companion", addr[1]) if known else None,
                                 vid, vc.peer.sent)

    def run(self, k_end: int) -> None:
        lockstep = isinstance(self.clock, LockstepClock)
        links = None
        if lockstep:  # the vehicles froze at the epoch: no setpoint stream to keep alive
            self._sent_since = SentSince()
            for vid, vc in self.vehicles.items():  # what was sent before the mission is not counted
                self._sent_since.add(self.clock.sent, None, vid, vc.peer.sent)

            def drain():
                nonlocal links
                links = self._lockstep_links()
                for link in links:
                    link.drain()
                for vid, vc in self.vehicles.items():  # counting starts now
                    self._sent_since.add(self.clock.sent, None, vid, vc.peer.sent)

            self.clock.on_drain = drain
            self.clock.before_report = self._count_sent
        self.hold_until_start()
        if lockstep:
            # A lockstep clock knows the mission's tick only once a grant has come: a process
            # restarted under way learns it here (what it read before may have been none, and a
            # restart taken for an on-time start carried gamma(0) 36 s on at its own rate, 3 m
            # off its vehicle, in CI's compose kill scenario)
            self.clock.start_up()
        dt = self.mission.dt_s
        k = first_tick(self.clock.now_s(), dt)
        for inbox in self.inboxes.values():
            inbox.last_tick = k_end
        for core in [c for c in self.cores.values() if k > 0 and c.joined and c.rejoined_at_s is None]:
            if k * dt > LATE_START_S:  # the fleet is already flying: gamma(0) would drag it back
                core.joined = False
            else:  # a few ticks late: start where tick 0's state would have carried it
                core.carry_forward(k * dt)
        try:
            while k <= k_end:
                late = self.clock.sleep_until(k * dt)
                behind_s = self.clock.now_s() - k * dt
                if self.stats.note(late, behind_s, k * dt):
                    log.warning("%s: lagging %.2f s behind the mission clock at t=%.2f s", ",".join(self.cores),
                                behind_s, k * dt)
                if behind_s > frozen_s(self.mission):
                    k = self.skip_ahead(k, behind_s)
                elif not lockstep:
                    self._watchdog(behind_s, k * dt)
                if lockstep:
                    self.clock.settle(links or [], k)
                self.step(k, k * dt)
                k += 1
            if lockstep:
                self.clock.finish(k_end)
        finally:
            if lockstep:  # however the loop ended: the end's own waits (landing, say) are in real time
                for vc in self.vehicles.values():
                    vc.use_clock(time.monotonic, gated=False)

    def _watchdog(self, behind_s: float, t_s: float) -> None:
        """Real time lost: more than ``BEHIND_TICKS`` behind the schedule and falling no less behind
        than the tick before (too slow for its ticks, not running its late ticks back to back after
        a hiccup); counted, and said."""
        before, self._behind_s = self._behind_s, behind_s
        limit = BEHIND_TICKS * self.mission.dt_s + 1e-9
        behind = behind_s > limit and before is not None and before > limit and behind_s >= before - 1e-9
        if behind != self._behind:
            log.warning("%s: %s at t=%.2f s (%.3f s behind its schedule)", ",".join(self.cores),
                        "falling behind its schedule" if behind else "no longer falling behind", t_s, behind_s)
        if behind:
            self.stats.note_behind(t_s, starts=not self._behind)
        self._behind = behind

    def skip_ahead(self, k: int, behind_s: float) -> int:
        """Woken after a freeze (a paused container, a suspended laptop): replaying the missed
        ticks in a burst would run the law on copies that are all stale and flood the link, so
        jump to the current tick and take gamma up from the neighbours and its own vehicle's
        position, as a restart does. Without a fresh neighbour within ``freshness_s`` (a whole
        neighbourhood frozen together, or their backlog still arriving) it resumes where its
        vehicle is. Never its own state carried forward over the freeze: its vehicle stood still
        meanwhile, and a target 16 s ahead was a chord through the fleet (0.003 m seen)."""
        k_now = math.ceil(self.clock.now_s() / self.mission.dt_s - 1e-9)
        log.warning("%s: frozen for %.2f s of mission time: skipping %d ticks and rejoining",
                    ",".join(self.cores), behind_s, k_now - k)
        for vid, core in self.cores.items():
            if core.joined:
                core.joined = False
                self._own_state_at_s[vid] = k * self.mission.dt_s  # the time its state is for
        self._fallback_after_s = k_now * self.mission.dt_s + self.mission.network.freshness_s
        self.stats.note_freeze(k_now * self.mission.dt_s, behind_s, k_now - k)
        return k_now

    def _resume_own(self, vid: str, t_s: float) -> bool:
        """The frozen-neighbourhood fallback of ``skip_ahead``."""
        if vid not in self._own_state_at_s or t_s < self._fallback_after_s:
            return False
        core = self.cores[vid]
        self._own_state_at_s.pop(vid)
        vc = self.vehicles.get(vid)
        core.resume_at(vc.pos_enu_m if vc is not None else None)
        log.info("%s: no fresh neighbour after the freeze: resumed where its vehicle is, gamma=%.3f at t=%.2f s",
                 vid, core.state.gamma[0], t_s)
        return True

    def close(self) -> None:
        for inbox in self.inboxes.values():
            inbox.close()
        for r in self.recorders.values():
            r.close()
        for vid, vc in self.vehicles.items():
            vc.finish(vehicle_at_end(self.mission, vid))
            vc.close()
        try:
            self._write_counters()  # before the tokens go: "left" means "its records are complete"
        finally:
            for tok in self.tokens:
                tok.undeclare()

    def _write_counters(self) -> None:
        if self.run_dir is not None:
            counters = {}
            for inbox in self.inboxes.values():
                counters.update(inbox.counters())
            out = {"process": "agent", "ids": list(self.cores), "incarnation": self.incarnation,
                   "ticks": self.stats.as_dict(), "links": counters,
                   "proxied_ticks": {v: ib.proxied_ticks for v, ib in self.inboxes.items()},
                   "rejoined_at_s": {v: c.rejoined_at_s for v, c in self.cores.items()},
                   "flight": {v: {"joined_in_flight": vc.flight.joined_in_flight, "yields": vc.flight.yields,
                                  "regained": vc.flight.regained, "reguides": vc.flight.reguides,
                                  "refusals": vc.flight.refusals, "events": vc.flight.events}
                              for v, vc in self.vehicles.items()},
                   "clock": self.clock_report()}
            # written whole (a temporary file renamed): a merge never reads half of one, whenever
            # this process is stopped
            path = Path(self.run_dir) / "parts" / f"counters-agent-{process_name(list(self.cores))}-{self.incarnation}.json"
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(out, indent=1))
            tmp.replace(path)


def vehicle_at_end(mission: Mission, vid: str) -> str:
    """What the vehicle does when its agent is done: ``hold`` or ``land`` (its ``mavlink.at_end``)."""
    return str(mission.mavlink(vid).get("at_end") or "hold")


def hold_vehicles(mission: Mission, vehicles: dict, t_s: float = -math.inf) -> None:
    """One setpoint to each vehicle before mission time 0 (``t_s``, -inf before the epoch is
    known): still, at the start of its path; or, for a vehicle with a lead-in, still where the
    lead-in starts until ``-lead_in_s``, then moving along its path carried backwards, so that at
    t = 0 it is at its start at its starting rate (``Mission.lead_in_s``)."""
    for vid, vc in vehicles.items():
        vc.poll()
        spec = mission.vehicle(vid)
        lead = mission.lead_in_s(vid)
        if lead and t_s >= -lead:
            g = spec.gamma0_s + spec.gamma_dot0 * min(t_s, 0.0)
            vc.send_setpoint(spec.trajectory.position_enu_m(g)[0], spec.trajectory.velocity_enu_mps(g)[0] * spec.gamma_dot0)
        else:
            g = spec.gamma0_s - spec.gamma_dot0 * lead
            vc.send_setpoint(spec.trajectory.position_enu_m(g)[0], (0.0, 0.0, 0.0))


def process_name(ids: list[str]) -> str:
    """A short, file-safe name for the agents of one process."""
    return ids[0] if len(ids) == 1 else f"{ids[0]}-to-{ids[-1]}-x{len(ids)}"


def next_incarnation(run_dir: Path | None, ids: list[str]) -> int:
    """A restarted process (a container started again with the same command, say) records
    under the next free incarnation number instead of overwriting its earlier records."""
    if run_dir is None:
        return 0
    recorded = agent_incarnations(Path(run_dir) / "parts")
    used = [inc for vid in ids for inc in recorded.get(vid, ())]
    return max(used) + 1 if used else 0


def wait_for_epoch(transport: Transport, keys: Keys, timeout_s: float = EPOCH_TIMEOUT_S,
                   while_waiting=None):
    """The ground station's epoch announcement; ``while_waiting`` is called about every 50 ms
    meanwhile (to keep the vehicles' setpoint streams alive)."""
    epoch = LatestValue(transport, keys.epoch, decode_epoch, "epoch")
    try:
        if while_waiting is None:
            return wait_for(epoch.get, timeout_s, "the ground station's epoch announcement")

        def poll():
            while_waiting()
            return epoch.get()

        return wait_for(poll, timeout_s, "the ground station's epoch announcement", poll_s=0.05)
    finally:
        epoch.close()


def connect_vehicles(mission: Mission, endpoints: dict, signing_keys: dict | None = None) -> dict:
    """Connect to and prepare each vehicle (the flight state machine: position, mode, arming,
    take-off, or joining it in flight) before the mission starts. ``endpoints``: vid -> a MAVLink
    connection string (``tcp:H:P``, ``udpout:H:P``, a serial device...). ``signing_keys``: each
    vehicle's MAVLink 2 signing secret (none: unsigned)."""
    from .vehicle_client import VehicleClient

    clients = {}
    try:
        for vid, url in endpoints.items():
            vc = VehicleClient(url, signing_key=(signing_keys or {}).get(vid), name=vid,
                               rover_velocity=mission.mavlink(vid).get("rover_targets") == "velocity")
            clients[vid] = vc
            info = vc.connect(timeout_s=CONNECT_TIMEOUT_S)
            spec = mission.vehicle(vid)  # its start, or where its lead-in starts
            start = spec.trajectory.position_enu_m(spec.gamma0_s - spec.gamma_dot0 * mission.lead_in_s(vid))[0]
            vc.prepare(start, take_off_alt_m=float(start[2]), timeout_s=PREPARE_TIMEOUT_S)
            log.info("%s: vehicle sysid %d (type %d, autopilot %d) ready", vid, info.sysid, info.mav_type, info.autopilot)
    except BaseException:
        for vc in clients.values():
            vc.close()
        raise
    return clients


def run_agents(mission: Mission, ids: list[str], transport: Transport, keys: Keys, run_dir: Path | None,
               *, rejoin: bool = False, incarnation: int | None = None, vehicle_endpoints: dict | None = None,
               signing_keys: dict | None = None, clock_fault: ClockFault | None = None,
               clock_timeout_s: float = SYNC_TIMEOUT_S, lie=None) -> dict:
    # Ready first, then the epoch: the ground station starts the mission once every agent holds
    # its vehicle (armed, in the mode that takes setpoints) and has said so with its token.
    vehicles = connect_vehicles(mission, vehicle_endpoints or {},
                                mission_signing_keys(mission) if signing_keys is None else signing_keys)
    own_clock = utc_clock()  # this computer's clock on the UTC scale (fleetlink/clock.py)
    if clock_fault is not None:
        own_clock = clock_fault.apply(own_clock)
        log.warning("%s: clock fault injected: %s", ",".join(ids), clock_fault.spec())
    if lie is not None:
        log.warning("%s: an insider's lie injected: %s", ",".join(ids), lie.spec())
    # lockstep: mission time is granted, no clock of this host's is read for it, nothing to exchange
    sync = None if mission.clock.lockstep else ClockSync(transport, keys, ids[0], own_clock)
    # the heavy part of the host (its vehicles' conflicts, about a second for six) before it says
    # it is ready: after the epoch it made a packed process start nine ticks late
    conflicts = dict(conflicts_for(mission, only=set(ids))) if mission.obstacle is not None else {}
    tokens = [transport.declare_token(keys.alive(vid)) for vid in ids]
    try:
        # from arming on, a vehicle needs a setpoint stream, or its failsafe brakes it
        # the ground station answers the clock exchange from its start: an agent that gets no
        # answer does not start, rather than fly on a clock nobody has checked
        if sync is not None:
            sync.wait_ready(clock_timeout_s, while_waiting=lambda: hold_vehicles(mission, vehicles))
        ep = wait_for_epoch(transport, keys, READY_TIMEOUT_S, while_waiting=lambda: hold_vehicles(mission, vehicles))
    except BaseException:
        if sync is not None:
            sync.close()
        for tok in tokens:
            tok.undeclare()
        for vc in vehicles.values():
            vc.close()
        raise
    if sync is not None:
        report = sync.report()
        log.info("%s: offset to the ground station's clock %+.4f s (uncertainty %.4f s, %d samples)", ",".join(ids),
                 report["offset_s"], report["uncertainty_s"], report["samples"])
    if mission.clock.lockstep:
        clock = LockstepClock(transport, keys, "agent-" + process_name(ids), mission.dt_s,
                              step_timeout_s=mission.clock.step_timeout_s)
    else:
        clock = MissionClock(ep.epoch_utc_s, ep.speedup, monotonic=own_clock, offset=sync.offset_s)
    if incarnation is None:
        incarnation = next_incarnation(run_dir, ids)
    host = AgentHost(mission, ids, CountedTransport(transport, clock.sent) if isinstance(clock, LockstepClock)
                     else transport, keys, clock, run_dir, rejoin=rejoin, incarnation=incarnation,
                     vehicles=vehicles, tokens=tokens, clock_sync=sync,
                     clock_fault=own_clock if clock_fault is not None else None, conflicts=conflicts, lie=lie)
    try:
        host.run(int(round(mission.duration_s / mission.dt_s)))
    finally:
        try:
            host.close()
        finally:
            if sync is not None:
                sync.close()
            if isinstance(clock, LockstepClock):
                clock.close()
    return host.stats.as_dict()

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

from coordination.agent_core import AgentCore
from coordination.avoidance import PaceState
from coordination.conflicts import conflicts_for
from coordination.faults import FaultSpec
from coordination.geo import DEFAULT_HOME
from coordination.mission import Mission
from coordination.mission_pace import decide_pace, next_pace
from coordination.obstacle import ObstacleEstimate, estimate_obstacle
from fleetlink.inbox import GROUND_STATION, Inbox, LatestValue
from fleetlink.transport import Transport
from fleetlink.runtime import AGENT_COLUMNS, CsvRecorder, MissionClock, TickStats, agent_record_path, first_tick, fmt, record_row
from .traffic import TrafficReceiver
from fleetlink.wire import EpochMsg, Keys, PaceMsg, StateMsg, decode_sensor, encode_epoch, encode_map, encode_pace, encode_state

log = logging.getLogger("pacekeeper.ground_station")

EPOCH_PERIOD_S = 0.2  # real seconds between epoch announcements (late joiners learn it quickly)
SENSOR_STALE_S = 1.0  # mission seconds after which an obstacle measurement is not used


READY_LOG_EVERY_S = 5.0  # real seconds between "waiting for ..." lines while the fleet starts


class FleetNotReady(RuntimeError):
    """Some processes never said they were ready: the mission does not start without them."""

    def __init__(self, missing: list[str], timeout_s: float):
        super().__init__(f"not ready after {timeout_s:g} s: {', '.join(missing)}")
        self.missing = missing


def epoch_note_path(run_dir: Path) -> Path:
    return Path(run_dir) / "parts" / "epoch.json"


class GroundStation:
    def __init__(self, mission: Mission, transport: Transport, keys: Keys, clock: MissionClock,
                 run_dir: Path | None, *, avoidance: bool | None = None, traffic_port: int | None = None,
                 traffic_host: str = "127.0.0.1"):
        self.mission, self.transport, self.keys, self.clock = mission, transport, keys, clock
        self.run_dir = Path(run_dir) if run_dir else None
        self.avoidance_on = mission.avoidance.enabled if avoidance is None else avoidance
        self.conflicts = conflicts_for(mission) if mission.obstacle is not None else {}
        self.conflict_ids = list(self.conflicts)
        self.virtual = [v.id for v in mission.vehicles if v.virtual]
        self.cores = {vid: AgentCore(mission, vid) for vid in self.virtual}
        self.inboxes = {vid: Inbox(transport, keys, vid, mission.neighbours(vid), mission.ids, mission.network.faults,
                                   mission.seed, clock.now_s) for vid in self.virtual}
        remote = [v for v in mission.ids if v not in self.cores]
        self.leader = next(v.id for v in mission.vehicles if v.role == "leader")
        # The leader's state, if it is a remote agent (no fault injection: the ground station is
        # an observer here, not a link of the law) ...
        self.watch = Inbox(transport, keys, GROUND_STATION, [v for v in remote if v == self.leader], mission.ids,
                           FaultSpec(), mission.seed, clock.now_s)
        # ... and every remote agent's telemetry (5x rarer than states), for staleness reports.
        self._last_heard: dict[str, float] = {}
        self._telemetry_subs = [transport.subscribe(keys.telemetry(v), self._telemetry_handler(v)) for v in remote]
        if mission.obstacle is None:
            self.sensor = None
        elif traffic_port is not None:  # the obstacle as MAVLink traffic (ADSB_VEHICLE over UDP)
            self.sensor = TrafficReceiver(traffic_port, DEFAULT_HOME, clock.now_s, traffic_host)
        else:
            self.sensor = LatestValue(transport, keys.sensor(mission.obstacle.id), decode_sensor, "sensor")
        self.estimate: ObstacleEstimate | None = None
        self.pace = PaceState(mission.pace.target(0.0), 0.0)
        self.stats = TickStats()
        self.events: list[dict] = []
        self._events_lock = threading.Lock()
        self._alive_state: dict[str, bool] = {}
        self._stale: set[str] = set()
        self.tokens = [transport.declare_token(keys.alive(GROUND_STATION))]
        self.tokens += [transport.declare_token(keys.alive(v)) for v in self.virtual]
        self._alive_sub = transport.watch_alive(keys.alive_all, self._on_alive)
        self._epoch_seq = 0
        self._last_epoch_real = -math.inf
        self.recorders = {}
        self.gs_rec = None
        if self.run_dir is not None:
            parts = self.run_dir / "parts"
            self.gs_rec = CsvRecorder(parts / "ground_station.csv",
                                      ("k", "t_s", "pace", "pace_raw", "pace_o", "s_obstacle_s", "gamma_leader",
                                       "avoidance_active", *[f"gamma_delta_{v}" for v in self.conflict_ids]))
            for vid in self.virtual:
                self.recorders[vid] = CsvRecorder(agent_record_path(parts, vid, 0), AGENT_COLUMNS)

    def _event(self, kind: str, who: str) -> None:
        with self._events_lock:
            t_s = self.clock.now_s()  # -inf before the mission has an epoch (the fleet starting up)
            self.events.append({"t_s": round(t_s, 3) if math.isfinite(t_s) else None, "event": kind, "who": who})
        log.info("fleet: %s %s", who, kind)

    def _telemetry_handler(self, vid: str):
        expected = self.keys.telemetry(vid)

        def handler(key: str, payload: bytes) -> None:
            if key == expected:  # content is not trusted for anything but "it is alive"
                self._last_heard[vid] = self.clock.now_s()

        return handler

    def _on_alive(self, key: str, alive: bool) -> None:
        who = key.rsplit("/", 1)[-1]
        if self._alive_state.get(who) != alive:
            self._alive_state[who] = alive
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
            sleep(0.02)
        self.clock.epoch_monotonic_s = monotonic() + lead_s
        log.info("every process is ready after %.1f s: mission time 0 in %.1f s", monotonic() - start, lead_s)
        self._write_note("ready.json", {"ready": True, "after_s": monotonic() - start})

    def write_epoch_note(self) -> None:
        """Mission time 0 on the host's monotonic clock and on the wall clock, for what is not on
        the fleet link: the launcher and container tooling schedule faults by it, and the merge
        maps the vehicles' own (monotonic) truth records to mission time with it."""
        c = self.clock
        self._write_note("epoch.json", {
            "epoch_monotonic_s": c.epoch_monotonic_s, "epoch_unix_s": time.time() + (c.epoch_monotonic_s - time.monotonic()),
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
            self.transport.publish(self.keys.epoch, encode_epoch(EpochMsg(self._epoch_seq, self.clock.epoch_monotonic_s,
                                                                          self.clock.speedup)))
            self._last_epoch_real = now

    def step(self, k: int, t_s: float) -> None:
        mission = self.mission
        self.announce_epoch()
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
            gamma_leader = float(self.cores[self.leader].state.gamma[0])
        else:
            m = states.get(self.leader)
            gamma_leader = m.gamma + m.gamma_dot * (t_s - m.t_s) if m is not None else math.nan
        if self.sensor is not None:
            meas = self.sensor.get()
            if meas is not None and t_s - meas.t_s <= SENSOR_STALE_S:
                if self.estimate is None:
                    self.estimate = ObstacleEstimate(0.0, 1.0)
                # the measurement is meas.t_s old: project it to now with its own velocity
                age = t_s - meas.t_s
                pos = [p + v * age for p, v in zip(meas.pos_enu_m, meas.vel_enu_mps)]
                self.estimate = estimate_obstacle(mission.obstacle.trajectory, pos, meas.vel_enu_mps, self.estimate)
        decision = decide_pace(mission, self.conflicts, t_s, gamma_leader if math.isfinite(gamma_leader) else 0.0,
                               self.estimate if math.isfinite(gamma_leader) else None, self.avoidance_on)
        if k > 0:
            self.pace = next_pace(mission, self.pace, decision)
        self.transport.publish(self.keys.pace, encode_pace(PaceMsg(k, t_s, self.pace.pace, self.pace.pace_dot)))
        if self.estimate is not None and k % 5 == 0:
            self.transport.publish(self.keys.obstacle(mission.obstacle.id), encode_map("obstacle", {
                "seq": k, "t": t_s, "s": self.estimate.s_s, "pace_o": self.estimate.pace_o,
                "gamma_delta": {v: float(x) for v, x in decision.gamma_delta_s.items()}}))
        for vid, core in self.cores.items():
            nbs = self.inboxes[vid].neighbours(t_s, mission.network.freshness_s)
            rec = core.tick(k, t_s, nbs, self.pace.pace)
            self.transport.publish(self.keys.state(vid), encode_state(StateMsg(vid, k, *core.published(t_s), core.spec.role)))
            if vid in self.recorders:
                self.recorders[vid].add(record_row(rec, vid, core.spec.role))
        if self.gs_rec is not None:
            est = self.estimate
            self.gs_rec.add((k, fmt(t_s), fmt(self.pace.pace), fmt(decision.raw_pace),
                             fmt(est.pace_o if est else math.nan), fmt(est.s_s if est else math.nan),
                             fmt(gamma_leader), int(decision.avoidance_active),
                             *[fmt(decision.gamma_delta_s.get(v, math.nan)) for v in self.conflict_ids]))

    def run(self, k_end: int, stop_at_s: float | None = None) -> None:
        dt = self.mission.dt_s
        self.write_epoch_note()
        self.announce_epoch(force=True)
        # announce until mission time 0 so every process starts on the same tick
        while self.clock.now_s() < -dt:
            self.announce_epoch()
            time.sleep(min(0.05, -self.clock.now_s() / self.clock.speedup))
        k = first_tick(self.clock.now_s(), dt)
        while k <= k_end:
            if stop_at_s is not None and k * dt >= stop_at_s:
                self._event("stopped", GROUND_STATION)
                break
            self.stats.note(self.clock.sleep_until(k * dt))
            self.step(k, k * dt)
            k += 1

    def close(self) -> None:
        self._alive_sub.undeclare()
        for sub in self._telemetry_subs:
            sub.undeclare()
        for inbox in [*self.inboxes.values(), self.watch]:
            inbox.close()
        if self.sensor is not None:
            self.sensor.close()
        for tok in self.tokens:
            tok.undeclare()
        for r in [*self.recorders.values(), self.gs_rec]:
            if r is not None:
                r.close()
        if self.run_dir is not None:
            counters = {}
            for inbox in self.inboxes.values():
                counters.update(inbox.counters())
            observer = self.watch.counters()
            out = {"process": "ground_station", "ticks": self.stats.as_dict(), "links": counters,
                   "observer": observer, "events": self.events,
                   "sensor": {"received": self.sensor.received, "rejected": dict(self.sensor.rejected)}
                   if self.sensor is not None else None,
                   "conflicts": {v: c.__dict__ for v, c in self.conflicts.items()}}
            (self.run_dir / "parts" / "counters-ground_station.json").write_text(json.dumps(out, indent=1, default=float))

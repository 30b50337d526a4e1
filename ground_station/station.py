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
from collections import defaultdict
from pathlib import Path
from typing import Callable

import numpy as np

from coordination.agent_core import AgentCore
from coordination.avoidance import PaceState
from coordination.conflicts import conflicts_for
from coordination.faults import FaultSpec
from coordination.geo import DEFAULT_HOME
from coordination.law import along_path_lag_m
from coordination.mission import Mission
from coordination.mission_pace import decide_pace, next_pace
from coordination.obstacle import ObstacleEstimate, estimate_obstacle
from coordination.progress import gamma_from_position, progress_rate
from coordination.safety import (hold_clearances_m, hold_without_ground_station, obstacle_s_bounds, vehicles_to_hold,
                                 vehicles_to_hold_for_obstacle)
from coordination.sensing import check_report
from coordination.vehicle_conflicts import OffSchedule, pair_terms
from fleetlink.clock import ClockServer
from fleetlink.inbox import GROUND_STATION, Inbox, LatestValue
from mavlinkio.signing import mission_signing_keys
from fleetlink.transport import Transport
from fleetlink.runtime import (AGENT_COLUMNS, CsvRecorder, MissionClock, TickStats, agent_record_path, first_tick,
                               fmt, frozen_s, record_row)
from fleetlink.wire import (EpochMsg, Keys, PaceMsg, SafeMsg, StateMsg, decode_sensor, encode_epoch, encode_map,
                            encode_pace, encode_safe, encode_state)

from .traffic import TrafficReceiver
from .vehicles import VehicleWatch
from .view import VIEW_EVERY, FleetFrame

log = logging.getLogger("pacekeeper.ground_station")

EPOCH_PERIOD_S = 0.2  # real seconds between epoch announcements (late joiners learn it quickly)
SENSOR_STALE_S = 1.0  # mission seconds after which an obstacle measurement is not used
PAIR_EVERY = 10  # ticks between two looks at the vehicles off their schedule (0.2 s at 50 Hz)
SUSPECT_S = 10.0  # mission seconds of caution after an implausible obstacle report
SUSPECT_LOOK_AHEAD_S = 20.0  # virtual seconds of its path a protected vehicle checks then
SUSPECT_EVERY = 5  # ... every this many ticks (0.1 s at 50 Hz), the decision held between
GS_BEHIND_MAX_TICKS = 5  # further behind the mission clock than this, the ground station skips to now
OFF_SCHEDULE_S = 0.5  # virtual seconds off the leader's gamma before a vehicle's own gamma decides its conflict
SAFE_RELEASE_S = 0.5  # mission seconds a hold stays after it was last needed (no chatter at the edge)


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
                 traffic_host: str = "127.0.0.1", vehicle_gcs: dict | None = None,
                 signing_keys: dict | None = None, observer: Callable[[FleetFrame], None] | None = None):
        self.mission, self.transport, self.keys, self.clock = mission, transport, keys, clock
        # a live view (the command line's Foxglove server): a frame every VIEW_EVERY ticks
        self.observer = observer
        self._events_shown = 0
        signing_keys = mission_signing_keys(mission) if signing_keys is None else signing_keys
        self.run_dir = Path(run_dir) if run_dir else None
        self.avoidance_on = mission.avoidance.enabled if avoidance is None else avoidance
        self.conflicts = conflicts_for(mission) if mission.obstacle is not None else {}
        self.conflict_ids = list(self.conflicts)
        self.virtual = [v.id for v in mission.vehicles if v.virtual]
        self.cores = {vid: AgentCore(mission, vid) for vid in self.virtual}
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
        self.vehicles = VehicleWatch(vehicle_gcs, clock.now_s, signing_keys=signing_keys) if vehicle_gcs else None
        self.hold: dict[str, float] = {}  # vehicle -> mission time it last needed to hold
        self._held_by_mavlink: set[str] = set()  # vehicles this station put in their hold mode itself
        self.safe_engagements = 0
        self.held_ticks = {v: 0 for v in remote}
        self.proxied_ticks = {v: 0 for v in remote}
        self._proxy_gamma: dict[str, float] = {}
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
        self.estimate: ObstacleEstimate | None = None
        self._gated_seq = None
        # vehicles off their schedule as obstacles to the others (see _pairs_on)
        self._pair_limiting: set = set()
        self._pair_k, self._pair_last = 0, None
        self.pair_limited_ticks = 0
        self._plausible = None  # the newest plausible obstacle measurement
        self._plausible_report = None
        self._suspect_until_s = -math.inf
        self._last_report = None  # the newest report that passed (for the conflict check)
        self._candidate = None  # what trust resumes from
        self.implausible: dict = defaultdict(int)  # obstacle reports refused, by reason
        self.pace = PaceState(mission.pace.target(0.0), 0.0)
        self._last_k = 0  # the tick the pace was last decided on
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
        self._epoch_seq = 0
        self._suspect_holds: dict | None = None
        # The mission's reference clock (fleetlink/clock.py): this process's clock mapped to UTC
        # once, so the epoch crosses machines; the others estimate their offset to it.
        self._utc_base_s = time.time() - time.monotonic()
        self.clock_server = ClockServer(transport, keys, self.reference_clock)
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
        self.clock.epoch_s = monotonic() + lead_s
        log.info("every process is ready after %.1f s: mission time 0 in %.1f s", monotonic() - start, lead_s)
        self._write_note("ready.json", {"ready": True, "after_s": monotonic() - start})

    def reference_clock(self) -> float:
        """The ground station's clock on the UTC scale: what the epoch and the clock replies are on."""
        return self.clock.monotonic() + self._utc_base_s

    def write_epoch_note(self) -> None:
        """Mission time 0 on the host's monotonic clock and on the wall clock, for what is not on
        the fleet link: the launcher and container tooling schedule faults by it, and the merge
        maps the vehicles' own (monotonic) truth records to mission time with it."""
        c = self.clock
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
            gamma_leader = m.gamma_at(t_s) if m is not None else math.nan
        if self.sensor is not None:
            meas = self._plausible_measurement(t_s)
            if meas is not None and t_s - meas.t_s <= SENSOR_STALE_S:
                if self.estimate is None:
                    self.estimate = ObstacleEstimate(0.0, 1.0)
                # the measurement is meas.t_s old: project it to now with its own velocity
                age = t_s - meas.t_s
                pos = [p + v * age for p, v in zip(meas.pos_enu_m, meas.vel_enu_mps)]
                self.estimate = estimate_obstacle(mission.obstacle.trajectory, pos, meas.vel_enu_mps, self.estimate)
        decision = decide_pace(mission, self.conflicts, t_s, gamma_leader if math.isfinite(gamma_leader) else 0.0,
                               self.estimate if math.isfinite(gamma_leader) else None, self.avoidance_on,
                               self._gammas_off_schedule(t_s, states, gamma_leader), lag_m=self._lags(t_s, states),
                               pair_terms=self._pair_terms(t_s, states, gamma_leader))
        if k > 0:
            self.pace = next_pace(mission, self.pace, decision, max(1, k - self._last_k))
        self._last_k = k
        self.transport.publish(self.keys.pace, encode_pace(PaceMsg(k, t_s, self.pace.pace, self.pace.pace_dot)))
        if self.estimate is not None and k % 5 == 0:
            self.transport.publish(self.keys.obstacle(mission.obstacle.id), encode_map("obstacle", {
                "seq": k, "t": t_s, "s": self.estimate.s_s, "pace_o": self.estimate.pace_o,
                "gamma_delta": {v: float(x) for v, x in decision.gamma_delta_s.items()}}))
        if self.vehicles is not None:
            self.vehicles.poll()
            self._publish_proxies(k, t_s, states, gamma_leader)
            if mission.safety.policy == "hold":
                self._safe_state(k, t_s, states)
        # every tick, also with nobody to hold: its silence is how the agents learn the ground station is gone
        self.transport.publish(self.keys.safe, encode_safe(SafeMsg(k, t_s, tuple(sorted(self.hold)))))
        for vid, core in self.cores.items():
            nbs = self.inboxes[vid].neighbours(t_s, mission.network.freshness_s)
            rec = core.tick(k, t_s, nbs, self.pace.pace)
            self.transport.publish(self.keys.state(vid), encode_state(StateMsg(vid, k, *core.published(t_s), core.spec.role)))
            if vid in self.recorders:
                self.recorders[vid].add(record_row(rec, vid, core.spec.role))
        if self.observer is not None and k % VIEW_EVERY == 0:
            self._show(t_s, states)
        if self.gs_rec is not None:
            est = self.estimate
            self.gs_rec.add((k, fmt(t_s), fmt(self.pace.pace), fmt(decision.raw_pace),
                             fmt(est.pace_o if est else math.nan), fmt(est.s_s if est else math.nan),
                             fmt(gamma_leader), int(decision.avoidance_active),
                             *[fmt(decision.gamma_delta_s.get(v, math.nan)) for v in self.conflict_ids]))

    def _show(self, t_s: float, states: dict) -> None:
        """One frame for the live view: the vehicles where their own telemetry puts them (their
        plans at their gammas without it), the gammas, the pace, the obstacle, the new events."""
        mission = self.mission
        gammas = {vid: float(core.state.gamma[0]) for vid, core in self.cores.items()}
        for vid, m in states.items():
            gammas[vid] = m.gamma_at(t_s)
        gammas.update(self._proxy_gamma)
        pos = {}
        for vid in self.remote:
            seen = self.vehicles.truth(vid, t_s, self._truth_age_s()) if self.vehicles is not None else None
            if seen is not None:
                pos[vid] = tuple(float(x) for x in seen.pos_enu_m)
            elif self.vehicles is None and vid in gammas:
                pos[vid] = tuple(float(x) for x in mission.vehicle(vid).trajectory.position_enu_m(gammas[vid])[0])
        meas = self._plausible if self.sensor is not None else None
        with self._events_lock:
            new, self._events_shown = self.events[self._events_shown:], len(self.events)
        frame = FleetFrame(t_s, pos, gammas, self.pace.pace, self.estimate.pace_o if self.estimate else None,
                           tuple(float(x) for x in meas.pos_enu_m) if meas is not None else None, list(new),
                           truth=self.vehicles is not None)
        try:
            self.observer(frame)
        except Exception:  # a viewer's failure is never the mission's
            log.exception("live view: a frame was not shown")
            self.observer = None

    def _gammas_off_schedule(self, t_s: float, states: dict, gamma_leader: float) -> dict | None:
        """The virtual time of each protected vehicle that is off the fleet's (by more than
        ``OFF_SCHEDULE_S``): its proxy while its agent is down, else its own latest state. None
        while everyone is with the leader, so a coordinated fleet is judged as the paper does."""
        if self.vehicles is None or not math.isfinite(gamma_leader):
            return None
        out = {}
        for vid in self.conflicts:
            if vid in self._proxy_gamma:
                g = self._proxy_gamma[vid]
            elif vid in states:
                m = states[vid]
                g = m.gamma_at(t_s)
            else:
                continue
            if abs(g - gamma_leader) > OFF_SCHEDULE_S:
                out[vid] = g
        return out or None

    @property
    def _pairs_on(self) -> bool:
        """Vehicles off their schedule as obstacles to the others: only with their own telemetry
        and the safe state on."""
        return self.vehicles is not None and self.mission.safety.policy == "hold"

    def _pair_terms(self, t_s: float, states: dict, gamma_leader: float) -> list | None:
        """Every vehicle off the fleet's schedule (by more than ``safety.off_schedule_s``, from
        where its own telemetry puts it on its path) as an obstacle to the others, in the pace
        law (coordination.vehicle_conflicts; docs/law.md, several obstacles). None while the fleet
        keeps together, so a healthy fleet's pace is the paper's."""
        if not self._pairs_on or not math.isfinite(gamma_leader):
            return None
        if self._pair_k % PAIR_EVERY:  # ~2 ms a look: every tick at speed-up 4 the station fell behind
            self._pair_k += 1
            return self._pair_last
        self._pair_k += 1
        self._pair_last = self._pair_look(t_s, states, gamma_leader)
        return self._pair_last

    def _pair_look(self, t_s: float, states: dict, gamma_leader: float) -> list | None:
        mission, sf = self.mission, self.mission.safety
        where, off = {}, []
        for vid in self.remote:
            seen = self.vehicles.truth(vid, t_s, self._truth_age_s())
            if seen is None:
                continue
            spec = mission.vehicle(vid)
            m = states.get(vid)
            guess = self._proxy_gamma.get(vid, m.gamma_at(t_s) if m is not None else gamma_leader)
            g, _ = gamma_from_position(spec.trajectory, seen.pos_enu_m, guess, window_s=5.0, gamma_min_s=spec.gamma0_s)
            where[vid] = g
            if abs(g - gamma_leader) > sf.off_schedule_s:
                off.append(OffSchedule(vid, g, progress_rate(spec.trajectory, g, seen.vel_enu_mps,
                                                             mission.bounds.gamma_dot_high)))
        if not off:
            self._pair_limiting.clear()
            return None
        terms = pair_terms(mission, off, where, sf.look_ahead_s)
        limiting = {(t.vehicle, t.other) for t in terms if t.pace != 1.0}
        for i, j in sorted(limiting - self._pair_limiting):
            self._event("vehicle_conflict", i, f"{j} is off its schedule where {i} will pass: the pace adapts")
        self._pair_limiting = limiting
        if limiting:
            self.pair_limited_ticks += PAIR_EVERY
        return terms

    def _lags(self, t_s: float, states: dict) -> list[float] | None:
        """Each live agent's vehicle's lag behind its target along its path, from the vehicle's own
        telemetry and the agent's gamma: Remark 4's tracking-error term slows the pace with it."""
        if self.vehicles is None or not self.mission.tracking.on:
            return None
        out = []
        for vid in self.remote:
            m, seen = states.get(vid), self.vehicles.truth(vid, t_s, self._truth_age_s())
            if m is None or seen is None or self._agent_down(vid):
                continue
            traj = self.mission.vehicle(vid).trajectory
            g = m.gamma_at(t_s)
            out.append(float(along_path_lag_m(traj.velocity_enu_mps(g), traj.position_enu_m(g) - seen.pos_enu_m[None, :],
                                              self.mission.tracking.delta_mps)[0]))
        return out or None

    def _agent_down(self, vid: str) -> bool:
        return vid in self._stale or self._alive_state.get(vid) is False

    def _truth_age_s(self) -> float:
        return max(0.5, 10 * self.mission.dt_s)

    def _publish_proxies(self, k: int, t_s: float, states: dict, gamma_leader: float) -> None:
        """While an agent is down, frozen or stale, its vehicle is still in the fleet: publish a
        state for it from its own telemetry (``gamma_hat``: where it is on its path; its rate:
        its speed along the path), so its neighbours coordinate with where it really is."""
        mission, dt = self.mission, self.mission.dt_s
        for vid in self.remote:
            if not self._agent_down(vid):
                self._proxy_gamma.pop(vid, None)
                continue
            seen = self.vehicles.truth(vid, t_s, self._truth_age_s())
            if seen is None:
                continue
            spec = mission.vehicle(vid)
            last = states.get(vid)
            guess = self._proxy_gamma.get(vid)
            if guess is None:
                guess = last.gamma if last is not None else (gamma_leader if math.isfinite(gamma_leader) else t_s)
            g, _ = gamma_from_position(spec.trajectory, seen.pos_enu_m, guess, window_s=5.0 + 10 * dt,
                                       gamma_min_s=spec.gamma0_s)
            rate = progress_rate(spec.trajectory, g, seen.vel_enu_mps, mission.bounds.gamma_dot_high)
            self._proxy_gamma[vid] = g
            self.proxied_ticks[vid] += 1
            self.transport.publish(self.keys.proxy(vid), encode_state(StateMsg(vid, k, t_s + dt, g, rate, spec.role)))

    def _plausible_measurement(self, t_s: float):
        """The newest obstacle report the ground station trusts (coordination.sensing).

        Trusted, each report must be one the declared obstacle could produce after the last. The
        first that is not makes the sensor *suspect*: from then on the estimate is not moved, and
        the obstacle is taken to be anywhere the last trusted report lets it be by now (see
        ``_cautious_holds``). Trust returns only after SUSPECT_S without a report that is
        implausible from there or conflicts with the one before it (two streams, one spoofed, take
        turns), and then from the newest report."""
        if isinstance(self.sensor, TrafficReceiver):
            reports = self.sensor.new_reports()
        else:  # the obstacle simulator's own key, which only it may put: its newest value, time-stamped
            meas = self.sensor.get()
            reports = [(meas, meas.t_s)] if meas is not None and meas.seq != self._gated_seq else []
        ob = self.mission.obstacle
        if not self._suspect(t_s) and self._candidate is not None:
            self._plausible, self._plausible_report = self._candidate
            self._candidate = None
            self._event("sensor_trusted", ob.id, f"no implausible report for {SUSPECT_S:g} s")

        def check(meas, earliest_s, after):
            return check_report(ob, meas.t_s, meas.pos_enu_m, meas.vel_enu_mps, after,
                                tolerance_m=ob.sensor_tolerance_m, t_earliest_s=earliest_s)

        for meas, earliest_s in reports:
            self._gated_seq = meas.seq
            report, why = check(meas, earliest_s, self._plausible_report)
            if not self._suspect(t_s):
                if report is not None:
                    self._plausible, self._plausible_report = meas, report
                    self._last_report = report
                    continue
                self._doubt(t_s, why)
                self._last_report = self._plausible_report
                continue
            if report is None:
                self._doubt(t_s, why)
                continue
            _, conflict = check(meas, earliest_s, self._last_report)
            self._last_report = report
            if conflict is not None:
                self._doubt(t_s, "conflicting")
                continue
            self._candidate = (meas, report)
        return self._plausible

    def _doubt(self, t_s: float, why: str) -> None:
        self.implausible[why] += 1
        if not self._suspect(t_s):
            self._event("sensor_suspect", self.mission.obstacle.id,
                        f"an implausible obstacle report ({why}): the estimate stays, the obstacle is uncertain")
        self._suspect_until_s = t_s + SUSPECT_S
        self._candidate = None

    def _suspect(self, t_s: float) -> bool:
        return t_s < self._suspect_until_s

    def _cautious_holds(self, t_s: float, states: dict) -> dict:
        """While the sensor is suspect, the obstacle is where the last plausible report says it can
        be by now (its uncertainty growing with age), not where the newest report claims: a
        protected vehicle whose path could meet it there holds, as when the ground station is lost."""
        rep, ob, m = self._plausible_report, self.mission.obstacle, self.mission
        if rep is None:
            return {}
        age = t_s - rep.t_s
        pace_max = 1.0 + ob.pace_dev_max

        def reach(tau):
            return obstacle_s_bounds(rep.s_s, rep.pace_o, age + tau, ob.pace_ddot_max, pace_max)

        out = {}
        for vid in self.conflict_ids:
            msg = states.get(vid)
            if vid not in self.remote or msg is None:
                continue
            g = self._proxy_gamma.get(vid, msg.gamma_at(t_s))
            rate = max(msg.gamma_dot, m.bounds.gamma_dot_low)
            flying, standing = hold_clearances_m(m.d_safe_m, m.safety.margin_m, holding=vid in self.hold)
            hold, _, why = hold_without_ground_station(m.vehicle(vid).trajectory, g, rate, ob.trajectory, reach,
                                                       clearance_m=flying, look_ahead_s=SUSPECT_LOOK_AHEAD_S,
                                                       standing_clearance_m=standing)
            if hold:
                out[vid] = "obstacle sensor suspect: " + why
        return out

    def _safe_state(self, k: int, t_s: float, states: dict) -> None:
        """The last resort: vehicles whose measured motion closes on another within the horizon
        hold until resuming is predicted safe (coordination.safety; docs/law.md)."""
        mission = self.mission
        sf = mission.safety
        n = len(self.remote)
        pos, vel = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
        resume = np.full((n, 3), np.nan)
        for i, vid in enumerate(self.remote):
            seen = self.vehicles.truth(vid, t_s, self._truth_age_s())
            if seen is None:
                continue
            pos[i], vel[i] = seen.pos_enu_m, seen.vel_enu_mps
            resume[i] = vel[i]
            if vid in self.hold:  # whether it may go: judged on the motion it would resume with
                m = states.get(vid)
                g = self._proxy_gamma.get(vid, m.gamma if m is not None else None)
                if g is not None:
                    resume[i] = mission.vehicle(vid).trajectory.velocity_enu_mps(g)[0] * mission.bounds.gamma_dot_low
        threshold = mission.d_safe_m + sf.margin_m
        # whether the others must stop: on how the vehicles really move, a held one standing still
        # (judged on its resume motion, a held vehicle seemed to be leaving, and one closing on it
        # from behind held too late: 0.396 m at d_safe 0.4 m)
        need = vehicles_to_hold(self.remote, pos, vel, horizon_s=sf.horizon_s, threshold_m=threshold)
        for i, vid in enumerate(self.remote):
            # a held vehicle goes only if it can resume among the others as they move (a held
            # neighbour stands, and does not resume with it)
            if vid in self.hold and vid not in need and np.all(np.isfinite(resume[i])):
                v = vel.copy()
                v[i] = resume[i]
                why = vehicles_to_hold(self.remote, pos, v, horizon_s=sf.horizon_s, threshold_m=threshold).get(vid)
                if why is not None:
                    need[vid] = why
        meas = self._plausible if self.sensor is not None else None
        if self._suspect(t_s):
            # every SUSPECT_EVERY ticks: 20 s of look-ahead against the obstacle's whole reach
            # is a millisecond a vehicle, and a spoofer who makes the sensor suspect must not
            # be able to make the ground station fall behind (2 s behind every 3 s, seen)
            if k % SUSPECT_EVERY == 0 or self._suspect_holds is None:
                self._suspect_holds = self._cautious_holds(t_s, states)
            for vid, why in self._suspect_holds.items():
                need.setdefault(vid, why)
        else:
            self._suspect_holds = None
        if meas is not None and t_s - meas.t_s <= SENSOR_STALE_S:
            age = t_s - meas.t_s
            ob_pos = np.asarray(meas.pos_enu_m) + np.asarray(meas.vel_enu_mps) * age
            # the avoidance law keeps d_safe from the obstacle; this only catches what it cannot
            for vid, why in vehicles_to_hold_for_obstacle(self.remote, pos, vel, ob_pos, meas.vel_enu_mps,
                                                          horizon_s=sf.horizon_s, threshold_m=mission.d_safe_m).items():
                need.setdefault(vid, why)
        for vid, why in need.items():
            if vid not in self.hold:
                self.safe_engagements += 1
                self._event("hold", vid, why)
                if self._agent_down(vid) and self.vehicles.hold(vid):
                    self._held_by_mavlink.add(vid)
            self.hold[vid] = t_s
        for vid in [v for v in self._held_by_mavlink if not self._agent_down(v)]:
            # its agent is back: hand the vehicle back (a hold sent just before the agent's return
            # made the agent yield, as it yields to any GCS; the hand-back is its cue to rejoin)
            if self.vehicles.give_back(vid):
                self._held_by_mavlink.discard(vid)
                self._event("handed back", vid, "its agent is back")
        for vid in [v for v, last in self.hold.items() if v not in need and t_s - last >= SAFE_RELEASE_S]:
            del self.hold[vid]
            self._event("release", vid)
        for vid in self.hold:
            self.held_ticks[vid] += 1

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
            late = self.clock.sleep_until(k * dt)
            behind_s = self.clock.now_s() - k * dt
            if self.stats.note(late, behind_s, k * dt):
                self._event("lagging", GROUND_STATION, f"{behind_s:.2f} s behind the mission clock: its pace is stale")
            if behind_s > GS_BEHIND_MAX_TICKS * self.mission.dt_s:
                k = self._catch_up(k, behind_s)
            self.step(k, k * dt)
            k += 1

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
        if self.run_dir is not None:
            counters = {}
            for inbox in self.inboxes.values():
                counters.update(inbox.counters())
            observer = self.watch.counters()
            out = {"process": "ground_station", "ticks": self.stats.as_dict(), "links": counters,
                   "clock": {"reference": True, "served": dict(self.clock_server.served),
                             "rejected": self.clock_server.rejected},
                   "observer": observer, "events": self.events,
                   "safe_state": {"policy": self.mission.safety.policy, "engagements": self.safe_engagements,
                                  "held_ticks": self.held_ticks,
                                  # ticks on which a vehicle off its schedule slowed the pace for another
                                  "pace_limited_by_vehicles_ticks": self.pair_limited_ticks},
                   "proxied_ticks": self.proxied_ticks,
                   "sensor": {"received": self.sensor.received, "rejected": dict(self.sensor.rejected),
                              "implausible": dict(self.implausible)}
                   if self.sensor is not None else None,
                   "conflicts": {v: c.__dict__ for v, c in self.conflicts.items()}}
            (self.run_dir / "parts" / "counters-ground_station.json").write_text(json.dumps(out, indent=1, default=float))

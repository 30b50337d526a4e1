"""The ground station's decision, pure: one tick from a snapshot of what it read to plain data.

``StationCore`` is to the ground station what ``AgentCore`` is to an agent. No I/O, no clock, no
sockets: the shell (``ground_station/station.py``) reads a tick's ``StationSnapshot`` (the
agents' latest states, each vehicle's own telemetry read once, the new obstacle reports, who is
down, the time), calls ``step`` and acts on the ``StationDecision``: it publishes the pace, the
obstacle estimate, the proxies and the safe state, sends the MAVLink holds, records the row.

One tick decides, in this order (docs/law.md):

1. **sensing**: the new obstacle reports through ``SensorTrust``; the newest trusted one moves
   the estimate (eq. 13-14), projected to now with its own velocity;
2. **the pace**: the schedule, Remark 4's tracking-error term, the avoidance law (eq. 22) on each
   protected vehicle's own gamma where it is off the fleet's schedule, the vehicles off their
   schedule as obstacles to the others, eq. 19-20 (``mission_pace``);
3. **proxies**: a state for each vehicle whose agent is down, from its own telemetry;
4. **the safe state**: who holds, against each other, the obstacle and, while the sensor is
   suspect, wherever the obstacle may be (``coordination.safety``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .avoidance import PaceState
from .law import along_path_lag_m
from .mission import Mission
from .mission_pace import PaceDecision, conflict_table, decide_pace, next_pace
from .obstacle import ObstacleEstimate, estimate_obstacle
from .progress import gamma_from_position, progress_rate
from .safety import (SAFE_RELEASE_S, hold_for_uncertain_obstacle, hold_needs, pairs_of, surely_clear,
                     update_holds, vehicles_to_hold_for_obstacle)
from .sensing import SensorTrust
from .trajectories import TrajectoryBank
from .vec import norm
from .vehicle_conflicts import off_schedule_look, off_schedule_mask, pair_terms

SENSOR_STALE_S = 1.0  # mission seconds after which an obstacle measurement is not used
PAIR_EVERY = 10  # ticks between two looks at the vehicles off their schedule (0.2 s at 50 Hz)
SUSPECT_EVERY = 5  # ... every this many ticks (0.1 s at 50 Hz), the decision held between
OFF_SCHEDULE_S = 0.5  # virtual seconds off the leader's gamma before a vehicle's own gamma decides its conflict
OBSTACLE_EVERY = 5  # ticks between two publications of the obstacle estimate
# A lost vehicle (its agent silent and its own telemetry too: a dead autopilot) is taken to be
# anywhere within its last speed times its age, for at most this long: the time its failsafe
# takes to stop it once nobody drives it (ArduPilot's guided timeout, 3 s, and braking)
LOST_STOP_S = 3.0
_NAN3 = (math.nan,) * 3  # the row of a vehicle without fresh telemetry
BROAD_UP_TO = 8  # vehicles up to which a tick first tries the safe state's broad phase on floats
DISPUTE_EVERY = 10  # ticks between two checks of an undisputed agent's word against its vehicle
SPEED_MIN_MPS = 0.02  # below this path speed a position says nothing of progress: no check there


def _xyz(v) -> list:
    """A 3-vector as Python floats (a float's arithmetic is a tenth of a numpy scalar's cost)."""
    return v.tolist() if isinstance(v, np.ndarray) else [float(x) for x in v]


@dataclass(frozen=True)
class MeasuredState:
    """A vehicle's state as its own telemetry measures it (a disputed agent's stand-in)."""

    gamma: float
    gamma_dot: float
    t_s: float

    def gamma_at(self, t_s: float) -> float:
        return self.gamma + self.gamma_dot * (t_s - self.t_s)


@dataclass(frozen=True)
class Dispute:
    """An agent whose word is not where its vehicle is."""

    since_s: float  # mission time it was disputed
    gap_s: float  # its gamma less the measured one, when disputed
    worst_gap_s: float  # the largest |gap| while disputed (signed)


@dataclass(frozen=True)
class StationSnapshot:
    """What the station read for tick ``k``. ``states``: each remote agent's latest state
    (``gamma``, ``gamma_dot``, ``gamma_at(t)``); ``truth``: each vehicle's own telemetry fresh
    enough to act on (``pos_enu_m``, ``vel_enu_mps``), None without a MAVLink view of the
    vehicles; ``reports``: the obstacle reports since the last tick, ``[(measurement,
    t_earliest_s)]``; ``down``: the agents down (left, or their telemetry stale); ``gone``:
    those whose process is gone (their liveliness left)."""

    k: int
    t_s: float
    gamma_leader_s: float  # nan: the leader unknown
    states: dict
    truth: dict | None = None
    reports: tuple = ()
    down: frozenset = frozenset()
    # the newest telemetry of each vehicle that has none fresh (``pos_enu_m``, ``vel_enu_mps``,
    # ``t_s`` when it came): where a lost one was last seen
    last_seen: dict = field(default_factory=dict)
    gone: frozenset = frozenset()


@dataclass(frozen=True)
class StationDecision:
    pace: PaceState
    decision: PaceDecision
    estimate: ObstacleEstimate | None
    publish_obstacle: bool  # the estimate is due on the link this tick
    proxies: tuple  # ((vid, gamma, gamma_dot), ...) for vehicles whose agents are down
    hold: tuple  # the vehicles that hold, sorted
    new_holds: tuple  # those that began to hold this tick
    events: tuple  # ((kind, who, why), ...)
    # the vehicles the station holds through its own MAVLink link (their agents down): the safe
    # state's new holds, and a real autopilot whose agent is gone, for as long as it is gone
    command_hold: tuple = ()
    # the disputed agents' vehicles: their proxies (in ``proxies``) stand in for the agents' own
    # word at every neighbour, fresh or not
    overrides: tuple = ()


@dataclass
class StationCore:
    """The decision's state across ticks (the pace, the estimate, sensor trust, the holds, the
    proxies' gammas, the pair terms' cadence) and its counters."""

    mission: Mission
    conflicts: dict  # vid -> Conflict, the protected vehicles
    remote: list  # the vehicles with an agent of their own (not virtual)
    avoidance_on: bool = True
    watching: bool = False  # the vehicles' own telemetry is read (their GCS links)
    # real autopilots on the station's own link: held by it while their agents are gone (a
    # simulated vehicle's failsafe is the model's; a real one's is the autopilot's, whatever it is)
    held_when_gone: frozenset = frozenset()
    # a restarted station (docs/law.md, a ground station that comes back): until its sensor gives
    # it a trusted report, the obstacle is where its last estimate before the restart, (t_s, s_s,
    # pace_o) from the record, lets it be by now, as for a suspect sensor
    resumed: bool = False
    last_known_obstacle: tuple | None = None
    pace: PaceState = None
    estimate: ObstacleEstimate | None = None
    trust: SensorTrust | None = None
    hold: dict = field(default_factory=dict)  # vehicle -> mission time it last needed to hold
    proxy_gamma: dict = field(default_factory=dict)
    off_schedule: set = field(default_factory=set)  # protected vehicles off the fleet's schedule, this tick
    lost: dict = field(default_factory=dict)  # vehicle -> (last position, last velocity, mission time seen)
    safe_engagements: int = 0
    pair_limited_ticks: int = 0
    held_ticks: dict = field(default_factory=dict)
    proxied_ticks: dict = field(default_factory=dict)
    _last_k: int = 0  # the tick the pace was last decided on
    _pair_k: int = 0
    _pair_last: list | None = None
    _pair_limiting: set = field(default_factory=set)
    _suspect_holds: dict | None = None
    _gone_held: set = field(default_factory=set)
    disputed: dict = field(default_factory=dict)  # vehicle -> Dispute
    disputes: list = field(default_factory=list)  # every dispute that ended: (vid, Dispute, until_s)
    _measured: dict = field(default_factory=dict)  # vehicle -> MeasuredState, its last check
    _off_since: dict = field(default_factory=dict)  # vehicle -> when its word left the tolerance
    _back_since: dict = field(default_factory=dict)  # disputed vehicle -> when its word came back
    _settle_until: dict = field(default_factory=dict)  # vehicle -> no check before (after a hold, a rejoin)
    _weighed: set = field(default_factory=set)  # vehicles whose word was weighed at least once

    def __post_init__(self) -> None:
        m = self.mission
        if self.pace is None:
            self.pace = PaceState(m.pace.target(0.0), 0.0)
        if self.trust is None and m.obstacle is not None:
            self.trust = SensorTrust(m.obstacle)
        self.conflict_ids = list(self.conflicts)
        self._table = conflict_table(m, self.conflicts)  # the same conflicts every tick
        self.held_ticks = {v: 0 for v in self.remote}
        self.proxied_ticks = {v: 0 for v in self.remote}
        self._leader = next(v.id for v in m.vehicles if v.role == "leader")
        # how long a vehicle back from a hold or a rejoin takes to be on its plan again: the ramp
        # out of the safe state (0 to eq. 5's floor at eq. 6's rate), its release's wait, and the
        # coupling's catching up, the horizon of the safe state as its bound
        self._settle_s = (m.bounds.gamma_dot_low / m.bounds.gamma_ddot_max + SAFE_RELEASE_S
                          + m.safety.horizon_s)
        n = len(self.remote)  # the agents' vehicles' paths, evaluated together (the simulator's bank)
        self._bank = TrajectoryBank([m.vehicle(v).trajectory for v in self.remote])
        self._bank_gamma, self._bank_pos, self._bank_vel = np.zeros(n), np.empty((n, 3)), np.empty((n, 3))

    @property
    def truth_age_s(self) -> float:
        """How old a vehicle's own telemetry may be and still count (the shell reads by it)."""
        return max(0.5, 10 * self.mission.dt_s)

    @property
    def unsure_since_restart(self) -> bool:
        """A restarted station that has not yet trusted a report of the obstacle's."""
        return self.resumed and self.trust is not None and self.trust.trusted is None

    @property
    def pairs_on(self) -> bool:
        """Vehicles off their schedule as obstacles to the others: only with their own telemetry
        and the safe state on."""
        sf = self.mission.safety
        return self.watching and sf.policy == "hold" and sf.vehicle_conflicts

    def step(self, snap: StationSnapshot) -> StationDecision:
        mission, k, t_s = self.mission, snap.k, snap.t_s
        events: list = []
        snap = self._judge_states(snap, events)  # a disputed agent's word replaced by its vehicle's truth
        gamma_leader = snap.gamma_leader_s
        if self.trust is not None:
            meas, said = self.trust.update(t_s, list(snap.reports))
            events += [(kind, mission.obstacle.id, why) for kind, why in said]
            if meas is not None and t_s - meas.t_s <= SENSOR_STALE_S:
                if self.estimate is None:
                    # from where the obstacle starts; a restart's, from where its first trusted
                    # report put it (the estimator looks near its last value: from 0 it took a
                    # tick per 5 s of the obstacle's path to find it)
                    rep = self.trust.trusted_report if self.resumed else None
                    self.estimate = ObstacleEstimate(rep.s_s, rep.pace_o) if rep is not None else ObstacleEstimate(0.0, 1.0)
                # the measurement is meas.t_s old: project it to now with its own velocity
                age = t_s - meas.t_s
                pos = [p + v * age for p, v in zip(meas.pos_enu_m, meas.vel_enu_mps)]
                self.estimate = estimate_obstacle(mission.obstacle.trajectory, pos, meas.vel_enu_mps, self.estimate)
        off_schedule = self._gammas_off_schedule(t_s, snap.states, gamma_leader)
        self.off_schedule = set(off_schedule or ())
        known = math.isfinite(gamma_leader)
        decision = decide_pace(mission, self.conflicts, t_s, gamma_leader if known else 0.0,
                               self.estimate if known else None, self.avoidance_on, off_schedule,
                               lag_m=self._lags(snap), pair_terms=self._pair_terms(snap, events),
                               table=self._table)
        if k > 0:
            self.pace = next_pace(mission, self.pace, decision, max(1, k - self._last_k))
        self._last_k = k
        proxies: tuple = ()
        new_holds: tuple = ()
        if self.watching:
            self._find_lost(snap, events)
            proxies = self._proxies(snap)
            if mission.safety.policy == "hold":
                new_holds = self._safe_state(snap, events)
        gone = self.held_when_gone & snap.gone if self.watching else frozenset()
        for vid in sorted(gone - self._gone_held):
            events.append(("held", vid, "its agent is gone: the ground station holds it through its own link"))
        self._gone_held = set(gone)
        command_hold = tuple(sorted({v for v in new_holds if v in snap.down} | gone))
        overrides = tuple(sorted(self.disputed))
        if overrides:  # the fleet takes the measured gamma for them, as for a proxy
            proxies = proxies + tuple((vid, snap.states[vid].gamma, snap.states[vid].gamma_dot) for vid in overrides)
        return StationDecision(self.pace, decision, self.estimate,
                               self.estimate is not None and k % OBSTACLE_EVERY == 0, proxies,
                               tuple(sorted(self.hold)), new_holds, tuple(events), command_hold, overrides)

    # --- the agents' word against their vehicles' truth ---------------------------------------

    def _judge_states(self, snap: StationSnapshot, events: list) -> StationSnapshot:
        """Each live agent's gamma against where its vehicle's own telemetry puts it on its path
        (docs/law.md, disputed states): every DISPUTE_EVERY ticks, and every tick while disputed.
        An agent whose word stays off by more than the tolerance for ``safety.dispute_after_s``
        is disputed: its vehicle's measured state replaces its word in the whole decision, until
        its word agrees again for as long. Returns the snapshot to decide on (the same object while
        nobody is disputed)."""
        if not self.watching or snap.truth is None:
            return snap
        mission, sf, t_s = self.mission, self.mission.safety, snap.t_s
        fresh_s = mission.network.freshness_s
        for vid in self.remote:
            msg, seen = snap.states.get(vid), snap.truth.get(vid)
            down = msg is None or seen is None or vid in snap.down or t_s - msg.t_s > fresh_s
            if down or vid in self.hold:
                # no word to weigh (its agent down, a proxy standing in, or its word stale), or a
                # vehicle the safe state holds (stopped at its braking point while its gamma stands,
                # then ramping out at eq. 6's rate): its word and its vehicle part by design until
                # it has settled back on its plan (a vehicle never weighed yet, at the start or
                # after this station's restart, has nothing to settle from)
                if vid in self._weighed or vid in self.hold:
                    self._settle_until[vid] = t_s + self._settle_s
                self._off_since.pop(vid, None)
                self._back_since.pop(vid, None)
                self._measured.pop(vid, None)
                if vid in self.disputed:
                    self._end_dispute(vid, t_s, events, "its agent is down or silent" if down else
                                      "the safe state holds its vehicle")
                continue
            if t_s < self._settle_until.get(vid, -math.inf):
                continue
            if vid not in self.disputed and snap.k % DISPUTE_EVERY:
                continue
            age_state, age_seen = max(0.0, t_s - msg.t_s), max(0.0, t_s - getattr(seen, "t_s", t_s))
            measured = self._measure(vid, seen, age_seen, msg, t_s)
            if measured is None:
                continue
            self._measured[vid] = measured
            self._weighed.add(vid)
            claimed = msg.gamma_at(t_s)
            gap = claimed - measured.gamma
            spec = mission.vehicle(vid)
            speed = norm(spec.trajectory.velocity_enu_mps(measured.gamma)[0])
            # what the ages explain: the state carried on at a constant rate (eq. 6 bends it by at
            # most gamma_ddot_max), the position carried on at a constant velocity (the vehicle's
            # acceleration bends it), both over their ages
            tol = (sf.dispute_s + 0.5 * mission.bounds.gamma_ddot_max * age_state ** 2
                   + 0.5 * spec.model.max_accel_mps2 * age_seen ** 2 / max(speed, SPEED_MIN_MPS))
            if abs(gap) > tol:
                self._back_since.pop(vid, None)
                since = self._off_since.setdefault(vid, t_s)
                d = self.disputed.get(vid)
                if d is not None:
                    if abs(gap) > abs(d.worst_gap_s):
                        self.disputed[vid] = replace(d, worst_gap_s=gap)
                elif t_s - since >= sf.dispute_after_s - 1e-9:
                    self.disputed[vid] = Dispute(t_s, gap, gap)
                    events.append(("state_disputed", vid,
                                   f"its agent says gamma {claimed:.2f} s, its vehicle is at {measured.gamma:.2f} s "
                                   f"({gap:+.2f} s, over {tol:.2f} s since t = {since:.1f} s): the fleet flies on the "
                                   "measured gamma"))
            else:
                self._off_since.pop(vid, None)
                if vid in self.disputed:
                    back = self._back_since.setdefault(vid, t_s)
                    if t_s - back >= sf.dispute_after_s - 1e-9:
                        self._end_dispute(vid, t_s, events, f"its word agrees with its vehicle again ({gap:+.2f} s)")
        if not self.disputed:
            return snap
        states = dict(snap.states)
        for vid in self.disputed:
            states[vid] = self._measured[vid]
        gamma_leader = snap.gamma_leader_s
        if self._leader in self.disputed:
            gamma_leader = states[self._leader].gamma_at(t_s)
        return replace(snap, states=states, gamma_leader_s=gamma_leader)

    def _measure(self, vid: str, seen, age_s: float, msg, t_s: float) -> MeasuredState | None:
        """Where the vehicle's telemetry, carried on to now at its velocity (``age_s`` old), puts
        it on its path, looked for near the last measurement (carried on at its rate) or else near
        the agent's word; None where the path barely moves (no progress to measure)."""
        pos = [p + v * age_s for p, v in zip(_xyz(seen.pos_enu_m), _xyz(seen.vel_enu_mps))]
        last = self._measured.get(vid)
        g, rate = self._place(vid, pos, seen.vel_enu_mps, last.gamma_at(t_s) if last is not None else msg.gamma_at(t_s))
        if norm(self.mission.vehicle(vid).trajectory.velocity_enu_mps(g)[0]) < SPEED_MIN_MPS:
            return None
        return MeasuredState(g, rate, t_s)

    def _place(self, vid: str, pos_enu_m, vel_enu_mps, guess_s: float, window_s: float = 5.0) -> tuple[float, float]:
        """``(gamma_hat, rate)``: where a vehicle's own telemetry puts it on its path, looked for
        near ``guess_s``, and how fast it progresses along it (a proxy's state, a dispute's
        measurement)."""
        spec = self.mission.vehicle(vid)
        g, _ = gamma_from_position(spec.trajectory, pos_enu_m, guess_s, window_s=window_s, gamma_min_s=spec.gamma0_s)
        return g, progress_rate(spec.trajectory, g, vel_enu_mps, self.mission.bounds.gamma_dot_high)

    def _end_dispute(self, vid: str, t_s: float, events: list, why: str) -> None:
        self.disputes.append((vid, self.disputed.pop(vid), t_s))
        self._back_since.pop(vid, None)
        events.append(("state_agreed", vid, why))

    def dispute_summary(self) -> dict:
        """Every dispute, ended or not: vehicle -> [{from_s, until_s, gap_s, worst_gap_s}]."""
        out: dict = {}
        for vid, d, until in self.disputes + [(v, d, None) for v, d in self.disputed.items()]:
            out.setdefault(vid, []).append({"from_s": d.since_s, "until_s": until, "gap_s": d.gap_s,
                                            "worst_gap_s": d.worst_gap_s})
        return out

    # --- the pace's inputs --------------------------------------------------------------------

    def _gammas_off_schedule(self, t_s: float, states: dict, gamma_leader: float) -> dict | None:
        """The virtual time of each protected vehicle that is off the fleet's (by more than
        ``OFF_SCHEDULE_S``): its proxy while its agent is down, else its own latest state."""
        if not self.watching or not math.isfinite(gamma_leader):
            return None
        gammas = {vid: self.proxy_gamma[vid] if vid in self.proxy_gamma else states[vid].gamma_at(t_s)
                  for vid in self.conflicts if vid in self.proxy_gamma or vid in states}
        off = off_schedule_mask(list(gammas.values()), gamma_leader, OFF_SCHEDULE_S)
        return {vid: g for (vid, g), o in zip(gammas.items(), off) if o} or None

    def _lags(self, snap: StationSnapshot) -> np.ndarray | None:
        """Each live agent's vehicle's lag behind its target along its path, from the vehicle's own
        telemetry and the agent's gamma: Remark 4's tracking-error term slows the pace with it."""
        if snap.truth is None or not self.mission.tracking.on:
            return None
        rows, measured, gammas = [], [], self._bank_gamma
        for i, vid in enumerate(self.remote):
            m, seen = snap.states.get(vid), snap.truth.get(vid)
            if m is None or seen is None or vid in snap.down:
                continue
            rows.append(i)
            measured.append(seen.pos_enu_m)
            gammas[i] = m.gamma_at(snap.t_s)
        if not rows:
            return None
        # every path at once (each row's arithmetic is its own, as one path's alone), one row per vehicle
        pos, vel = self._bank_pos, self._bank_vel
        self._bank.evaluate(gammas, pos, vel)
        return along_path_lag_m(vel[rows], pos[rows] - np.array(measured, dtype=float), self.mission.tracking.delta_mps)

    def _pair_terms(self, snap: StationSnapshot, events: list) -> list | None:
        """Every vehicle off the fleet's schedule (by more than ``safety.off_schedule_s``, from
        where its own telemetry puts it on its path) as an obstacle to the others, in the pace
        law (coordination.vehicle_conflicts; docs/law.md, several obstacles). None while the fleet
        keeps together, so a healthy fleet's pace is the paper's. Looked at every PAIR_EVERY ticks
        (about 2 ms a look)."""
        if not self.pairs_on or snap.truth is None or not math.isfinite(snap.gamma_leader_s):
            return None
        if self._pair_k % PAIR_EVERY:
            self._pair_k += 1
            return self._pair_last
        self._pair_k += 1
        self._pair_last = self._pair_look(snap, events)
        return self._pair_last

    def _pair_look(self, snap: StationSnapshot, events: list) -> list | None:
        mission, t_s, gamma_leader = self.mission, snap.t_s, snap.gamma_leader_s
        seen = {vid: snap.truth[vid] for vid in self.remote if vid in snap.truth}
        truth = {vid: (s.pos_enu_m, s.vel_enu_mps) for vid, s in seen.items()}
        states = snap.states
        guesses = {vid: self.proxy_gamma.get(vid, states[vid].gamma_at(t_s) if vid in states else gamma_leader)
                   for vid in truth}
        where, off, rates = off_schedule_look(mission, truth, guesses, gamma_leader)
        if not off:
            self._pair_limiting.clear()
            return None
        terms = pair_terms(mission, off, where, mission.safety.look_ahead_s, rates, mission.pace.target(t_s))
        limiting = {(t.vehicle, t.other) for t in terms if t.pace != 1.0}
        for i, j in sorted(limiting - self._pair_limiting):
            events.append(("vehicle_conflict", i, f"{j} is off its schedule where {i} will pass: the pace adapts"))
        self._pair_limiting = limiting
        if limiting:
            self.pair_limited_ticks += PAIR_EVERY
        return terms

    # --- proxies and the safe state -----------------------------------------------------------

    def _find_lost(self, snap: StationSnapshot, events: list) -> None:
        """A vehicle is lost when its agent is down (silent: it stops speaking for a vehicle it
        cannot hear) and its own telemetry is not fresh either: nobody knows where it is now."""
        for vid in self.remote:
            seen = snap.last_seen.get(vid)
            lost = vid in snap.down and (snap.truth is None or vid not in snap.truth) and seen is not None
            if lost and vid not in self.lost:
                self.lost[vid] = (np.asarray(seen.pos_enu_m, dtype=float), np.asarray(seen.vel_enu_mps, dtype=float),
                                  float(seen.t_s))
                events.append(("lost", vid, f"nothing from it or its agent since t = {seen.t_s:.1f} s: where it was "
                                            "is an obstacle to the others"))
            elif not lost and vid in self.lost:
                del self.lost[vid]
                events.append(("found", vid, "its telemetry is back"))

    def _lost_radius_m(self, vid: str, t_s: float) -> float:
        """How far a lost vehicle may be from where it was last seen: its last speed for as long as
        it can have gone on before its failsafe stopped it."""
        _, vel, seen_s = self.lost[vid]
        return norm(vel) * min(max(0.0, t_s - seen_s), LOST_STOP_S)

    def _proxies(self, snap: StationSnapshot) -> tuple:
        """While an agent is down, frozen or stale, its vehicle is still in the fleet: a state for
        it from its own telemetry (``gamma_hat``: where it is on its path; its rate: its speed
        along the path), so its neighbours coordinate with where it really is."""
        dt, t_s = self.mission.dt_s, snap.t_s
        out = []
        for vid in self.remote:
            if vid not in snap.down:
                self.proxy_gamma.pop(vid, None)
                continue
            seen = snap.truth.get(vid)
            if seen is None:
                continue
            last = snap.states.get(vid)
            guess = self.proxy_gamma.get(vid)
            if guess is None:
                guess = last.gamma if last is not None else (snap.gamma_leader_s if math.isfinite(snap.gamma_leader_s)
                                                             else t_s)
            g, rate = self._place(vid, seen.pos_enu_m, seen.vel_enu_mps, guess, window_s=5.0 + 10 * dt)
            self.proxy_gamma[vid] = g
            self.proxied_ticks[vid] += 1
            out.append((vid, g, rate))
        return tuple(out)

    def _cautious_holds(self, t_s: float, states: dict) -> dict:
        """While the sensor is suspect, the obstacle is where the last trusted report says it can
        be by now (its uncertainty growing with age), not where the newest report claims: a
        protected vehicle whose path could meet it there holds, by the rule of a lost ground
        station (``coordination.safety.hold_for_uncertain_obstacle``)."""
        rep = self.trust.trusted_report
        last = self.last_known_obstacle if rep is None else (rep.t_s, rep.s_s, rep.pace_o)
        out = {}
        for vid in self.conflict_ids:
            msg = states.get(vid)
            if vid not in self.remote or msg is None:
                continue
            g = self.proxy_gamma.get(vid, msg.gamma_at(t_s))
            hold, _, why = hold_for_uncertain_obstacle(self.mission, vid, g, msg.gamma_dot, last, t_s,
                                                       holding=vid in self.hold)
            if hold:
                out[vid] = ("restarted, the obstacle not heard yet: " if self.unsure_since_restart
                            else "obstacle sensor suspect: ") + why
        return out

    def _safe_state(self, snap: StationSnapshot, events: list) -> tuple:
        """The last resort: vehicles whose measured motion closes on another within the horizon
        hold until resuming is predicted safe (coordination.safety; docs/law.md). Returns the
        vehicles that begin to hold."""
        mission, sf, k, t_s = self.mission, self.mission.safety, snap.k, snap.t_s
        n = len(self.remote)
        seen = [snap.truth.get(vid) for vid in self.remote]
        threshold = mission.d_safe_m + sf.margin_m
        meas = self.trust.trusted if self.trust is not None else None
        limits = ob_xyz = ob_vel_xyz = None
        if meas is not None and t_s - meas.t_s <= SENSOR_STALE_S:
            # the obstacle where its trusted measurement puts it now, as floats for both rules
            age = t_s - meas.t_s
            ob_vel_xyz = _xyz(meas.vel_enu_mps)
            ob_xyz = [p + v * age for p, v in zip(_xyz(meas.pos_enu_m), ob_vel_xyz)]
            # the avoidance law keeps d_safe from the obstacle; this only catches what it cannot. A
            # vehicle off the fleet's schedule flies at the coupling's rate, not the pace, so the
            # law cannot slow it: it is held with the margin its braking needs, as between
            # vehicles (at d_safe alone, one held by a spoofer and catching up came 0.4035 m
            # from the obstacle at d_safe 0.4 m; docs/law.md, safe state)
            limits = [mission.d_safe_m + (sf.margin_m if vid in self.off_schedule else 0.0) for vid in self.remote]
        # a held vehicle seen and with a gamma is judged on the motion it would resume with too
        resume = {vid: r for vid in self.hold
                  if snap.truth.get(vid) is not None and (r := self._resume_enu_mps(vid, snap.states)) is not None}
        if not self.lost and n <= BROAD_UP_TO and None not in seen and surely_clear(
                [_xyz(s.pos_enu_m) for s in seen], [_xyz(s.vel_enu_mps) for s in seen], horizon_s=sf.horizon_s,
                threshold_m=threshold, resume_enu_mps=[_xyz(resume[vid]) if vid in resume else None
                                                       for vid in self.remote],
                obstacle_enu_m=ob_xyz, obstacle_vel_enu_mps=ob_vel_xyz, obstacle_threshold_m=limits or ()):
            # most ticks: every gap clear by more than the horizon can close, which is what the
            # exact rule would find (safety.surely_clear)
            pos = vel = None
            need, obstacle_need = {}, {}
        else:
            pos, vel, need, obstacle_need = self._hold_needs(seen, resume, threshold, ob_xyz, ob_vel_xyz, limits)
        if self.trust is not None and (self.trust.suspect(t_s) or self.unsure_since_restart):
            # every SUSPECT_EVERY ticks: 20 s of look-ahead against the obstacle's whole reach
            # is a millisecond a vehicle, and a spoofer who makes the sensor suspect must not
            # be able to make the ground station fall behind (2 s behind every 3 s, seen)
            if k % SUSPECT_EVERY == 0 or self._suspect_holds is None:
                self._suspect_holds = self._cautious_holds(t_s, snap.states)
            for vid, why in self._suspect_holds.items():
                need.setdefault(vid, why)
        else:
            self._suspect_holds = None
        for vid, why in obstacle_need.items():
            need.setdefault(vid, why)
        for lost in self.lost:  # where a lost vehicle may be, for the others (pos, vel: the exact rule's)
            where, _, _ = self.lost[lost]
            limit = mission.d_safe_m + sf.margin_m + self._lost_radius_m(lost, t_s)
            for vid, why in vehicles_to_hold_for_obstacle(self.remote, pos, vel, where, np.zeros(3),
                                                          horizon_s=sf.horizon_s, threshold_m=limit).items():
                if vid != lost:
                    need.setdefault(vid, f"{lost} is lost near its path: " + why.replace("the obstacle", "where it may be"))
        if not (need or self.hold):
            return ()
        row = {vid: i for i, vid in enumerate(self.remote)}
        last, began, released = update_holds(np.array([self.hold.get(vid, np.nan) for vid in self.remote]),
                                             np.array([vid in need for vid in self.remote]), t_s, SAFE_RELEASE_S)
        for vid in [v for v in self.hold if released[row[v]]]:
            del self.hold[vid]
        for vid in need:
            self.hold[vid] = float(last[row[vid]])
        new = [vid for vid in need if began[row[vid]]]
        self.safe_engagements += len(new)
        events += [("hold", vid, need[vid]) for vid in new]
        events += [("release", vid, None) for vid in self.remote if released[row[vid]]]
        for vid in self.hold:
            self.held_ticks[vid] += 1
        return tuple(new)

    def _resume_enu_mps(self, vid: str, states: dict) -> np.ndarray | None:
        """The velocity a held vehicle would resume with: its plan's at its gamma (its agent's, or
        its proxy's), at the slowest rate the bounds allow; None with neither gamma."""
        m = states.get(vid)
        g = self.proxy_gamma.get(vid, m.gamma if m is not None else None)
        if g is None:
            return None
        return self.mission.vehicle(vid).trajectory.velocity_enu_mps(g)[0] * self.mission.bounds.gamma_dot_low

    def _hold_needs(self, seen: list, resume: dict, threshold_m: float, ob_xyz, ob_vel_xyz,
                    limits: list | None) -> tuple:
        """The exact rule (safety.hold_needs) on the vehicles' telemetry: (positions, velocities,
        vehicle -> why it holds for another, vehicle -> why it holds for the obstacle). ``ob_xyz``,
        ``ob_vel_xyz``: the obstacle now, as the broad phase had it (None: not known)."""
        sf, n = self.mission.safety, len(self.remote)
        pos = np.array([_NAN3 if s is None else s.pos_enu_m for s in seen], dtype=float).reshape(n, 3)
        vel = np.array([_NAN3 if s is None else s.vel_enu_mps for s in seen], dtype=float).reshape(n, 3)
        res = vel
        for i, vid in enumerate(self.remote):
            if vid in resume:
                res = vel.copy() if res is vel else res
                res[i] = resume[vid]
        holding = np.array([vid in self.hold for vid in self.remote])
        # whether the others must stop: on how the vehicles really move, a held one standing still
        # (judged on its resume motion, a held vehicle seemed to be leaving, and one closing on it
        # from behind held too late: 0.396 m at d_safe 0.4 m); a held one goes only if it can
        # resume among the others as they move (a held neighbour stands, and does not resume with it)
        h = hold_needs(pos, vel, pairs_of(n), horizon_s=sf.horizon_s, threshold_m=threshold_m, resume_enu_mps=res,
                       holding=holding, obstacle_enu_m=None if ob_xyz is None else np.array(ob_xyz),
                       obstacle_vel_enu_mps=None if ob_vel_xyz is None else np.array(ob_vel_xyz),
                       obstacle_threshold_m=None if limits is None else np.array(limits),
                       obstacle_horizon_s=sf.horizon_s)
        return pos, vel, h.pair_reasons(self.remote, sf.horizon_s), h.obstacle_reasons(self.remote, sf.horizon_s)

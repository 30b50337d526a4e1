"""One vehicle's coordination state and tick, independent of clock and transport (pure).

The agent process (and the ground station, for virtual leaders) calls ``tick`` once per control
period with the fresh neighbour states the inbox holds and, for a leader, the latest pace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import law
from .avoidance import PaceState, limit_pace
from .mission import Mission
from .progress import gamma_from_position
from .tracking import UnicycleGroup, track

# A leader holds the last pace it received while the pace is stale (see docs/network.md).
PACE_POLICY = "hold-last"
# A rejoining agent looks this many seconds of virtual time either side of the fleet's gamma for
# where its vehicle is on its path (an outage of up to this long, at the slowest pace).
REJOIN_WINDOW_S = 60.0
REJOIN_AHEAD_S = 2.0  # ... and this far ahead of it (a vehicle that was ahead when its agent died)


@dataclass
class TickRecord:
    k: int
    t_s: float
    gamma: float
    gamma_dot: float
    gamma_ddot: float
    chi_i: float
    pace: float
    pos_enu_m: np.ndarray
    target_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    neighbours_fresh: int
    pace_stale: bool
    safe_state: int = 0  # 0 the law, 1 holding (the safe state), 2 ramping back up out of it


class AgentCore:
    def __init__(self, mission: Mission, vid: str, *, rejoin: bool = False):
        self.mission = mission
        self.spec = mission.vehicle(vid)
        self.id = vid
        self.is_leader = self.spec.role == "leader"
        self.neighbours = mission.neighbours(vid)
        self.state = law.CoordState(
            np.array([self.spec.gamma0_s]), np.array([self.spec.gamma_dot0]), np.array([self.spec.chi_i0]),
            np.array([self.is_leader]),
        )
        self.pace = PaceState(mission.pace.target(0.0), 0.0)
        self.joined = not rejoin
        self.rejoined_at_s: float | None = None
        self.rejoin_lag_s = 0.0  # how far behind the fleet its vehicle was when it rejoined
        self.holding = False  # the safe state: gamma frozen, the vehicle stopped where it was
        self.hold_pos = None  # where the vehicle stops while holding [m, ENU], (1, 3)
        self.resuming = False  # out of it: gamma_dot back up to 1 - gamma_dot_max at gamma_ddot_max
        m = self.spec.model
        self._model = (m.type, np.array([m.kp]), np.array([m.kd]), np.array([m.max_speed_mps]), np.array([m.max_accel_mps2]))
        self.target = self.spec.trajectory.position_enu_m(self.spec.gamma0_s)
        self.pos = self.target.copy()
        self.vel = self.spec.trajectory.velocity_enu_mps(self.spec.gamma0_s) * self.spec.gamma_dot0
        self.gdd = 0.0
        self._unicycle = None
        if m.type == "unicycle":
            self._unicycle = UnicycleGroup(self.pos, self.vel, [m.max_speed_mps], [m.max_accel_mps2],
                                           [m.max_yaw_rate_radps])

    def take_up(self, t_s: float, latest: dict, vehicle_pos_enu_m=None) -> bool:
        """Rejoin rule: start from the neighbours' latest states, extrapolated to now, and from
        where the vehicle really is.

        The fleet's gamma is the mean of ``gamma_j + gamma_dot_j (t - t_j)``, its rate the mean
        ``gamma_dot_j``. Without a measured position the agent lands on the fleet's gamma. With
        one (``vehicle_pos_enu_m``: its own vehicle, braked or parked while the agent was away)
        it takes up ``gamma_hat``, the gamma whose ``p_i(gamma_hat)`` is nearest the vehicle near
        the fleet's gamma: the target starts where the vehicle is and moves along the planned
        path at the fleet's rate, and the consensus closes the remaining lag within the bounds of
        eq. 5-6, instead of the vehicle cutting a straight chord through the fleet to a target far
        ahead. ``gamma_dot = chi_I`` = the fleet's rate either way.
        """
        if not latest:
            return False
        g = [m.gamma + m.gamma_dot * (t_s - m.t_s) for m in latest.values()]
        gd = [m.gamma_dot for m in latest.values()]
        b = self.mission.bounds
        rate = float(np.clip(np.mean(gd), b.gamma_dot_low, b.gamma_dot_high))
        gamma = float(np.mean(g))
        self.rejoin_lag_s = 0.0
        if vehicle_pos_enu_m is not None:
            # a vehicle left without its agent stopped: it is behind the fleet, not a lap ahead
            found, _ = gamma_from_position(self.spec.trajectory, vehicle_pos_enu_m, gamma, window_s=REJOIN_WINDOW_S,
                                           ahead_s=REJOIN_AHEAD_S, gamma_min_s=self.spec.gamma0_s)
            self.rejoin_lag_s = gamma - found
            gamma = found
        self.state = law.CoordState(np.array([gamma]), np.array([rate]), np.array([rate]),
                                    np.array([self.is_leader]))
        self.pace = PaceState(rate, 0.0)
        self.target = self.spec.trajectory.position_enu_m(self.state.gamma[0])
        if vehicle_pos_enu_m is not None:
            self.pos = np.asarray(vehicle_pos_enu_m, dtype=float)[None, :].copy()
        else:
            self.pos = self.target.copy()
        self.vel = self.spec.trajectory.velocity_enu_mps(self.state.gamma[0]) * rate
        self.joined = True
        self.rejoined_at_s = t_s
        return True

    def set_hold(self, hold: bool, pos_enu_m=None, vel_enu_mps=None) -> None:
        """Enter or leave the safe state (docs/law.md): a declared stop outside eq. 5, taken only
        when the pace cannot keep ``d_safe``; leaving it ramps back within eq. 6.

        The vehicle stops where it is, not at its frozen target: one that lags its target (just
        after a rejoin) would otherwise drive on to it, into the vehicle it holds for (0.6 m
        after the hold seen, down to 0.32 m of separation). ``pos_enu_m`` and ``vel_enu_mps``: the
        vehicle as measured; without them the agent's model of it."""
        if hold and not self.holding:
            pos = np.asarray(self.pos if pos_enu_m is None else pos_enu_m, dtype=float).reshape(-1)[:3]
            vel = np.asarray(self.vel if vel_enu_mps is None else vel_enu_mps, dtype=float).reshape(-1)[:3]
            self.hold_pos = law.braking_points_enu_m(pos[None, :], vel[None, :], self.spec.model.max_accel_mps2)
        if hold:
            self.holding, self.resuming = True, False
        elif self.holding:
            self.holding, self.resuming = False, True
            self.hold_pos = None

    @property
    def outside_law(self) -> bool:
        return self.holding or self.resuming

    def hold_step(self) -> None:
        """A tick of the safe state, or of the ramp out of it, instead of the law: holding,
        ``gamma_dot`` is 0 (the target stops where it is and the vehicle brakes to it);
        resuming, it rises at ``gamma_ddot_max`` to the slowest nominal rate ``1 - gamma_dot_max``,
        where the law takes over again."""
        b = self.mission.bounds
        gamma, gd, gdd, resuming = law.hold_steps(self.state.gamma, self.state.gamma_dot, np.array([self.holding]),
                                                  b.gamma_ddot_max, b.gamma_dot_low, self.mission.dt_s)
        self.resuming = bool(resuming[0])
        self.finish(law.CoordState(gamma, gd, self.state.chi_i, self.state.is_leader), float(gdd[0]))

    def resume_at(self, vehicle_pos_enu_m=None) -> None:
        """Rejoin without neighbours (after a freeze): its own rate, and gamma where its vehicle
        really is on its path near its own last gamma; without a measured vehicle (the agent
        moves its own model, which froze with it) gamma stays where it was."""
        if vehicle_pos_enu_m is not None:
            g, _ = gamma_from_position(self.spec.trajectory, vehicle_pos_enu_m, float(self.state.gamma[0]),
                                       window_s=5.0, gamma_min_s=self.spec.gamma0_s)
            self.state = law.CoordState(np.array([g]), self.state.gamma_dot.copy(), self.state.chi_i.copy(),
                                        self.state.is_leader.copy())
            self.pos = np.asarray(vehicle_pos_enu_m, dtype=float)[None, :].copy()
            self.target = self.spec.trajectory.position_enu_m(g)
        self.joined = True

    def carry_forward(self, seconds: float) -> None:
        """Move gamma on by ``seconds`` at the agent's own rate (a late start, a freeze)."""
        self.state.gamma = self.state.gamma + seconds * self.state.gamma_dot

    def tick(self, k: int, t_s: float, neighbours: dict, pace_target: float | None) -> TickRecord:
        """Record the state at ``t_s`` and advance it by one period.

        ``neighbours`` maps id -> StateMsg (fresh copies only); ``pace_target`` is the pace from
        the ground station, or None when it is stale (the leader then holds its last pace).
        """
        rec, dis = self.begin(k, t_s, neighbours, pace_target)
        if self.outside_law:
            self.hold_step()
            return rec
        st, m = self.state, self.mission
        gamma, gamma_dot, chi, gdd = law.step_one(float(st.gamma[0]), float(st.gamma_dot[0]), float(st.chi_i[0]),
                                                  bool(st.is_leader[0]), dis, self.pace.pace, m.gains, m.bounds,
                                                  m.dt_s, m.anti_windup)
        self.finish(law.CoordState(np.array([gamma]), np.array([gamma_dot]), np.array([chi]), st.is_leader), gdd)
        return rec

    def begin(self, k: int, t_s: float, neighbours: dict, pace_target: float | None) -> tuple[TickRecord, float]:
        """The first half of ``tick``: the record of ``t_s``, the pace update and this agent's
        disagreement ``sum_j (gamma_i - gamma_j)``; the law step itself may then be taken for
        all the agents of a process at once (``step_agents``)."""
        mission = self.mission
        comp = mission.network.delay_compensation
        gamma = float(self.state.gamma[0])
        dis = 0.0
        for m in neighbours.values():
            dis += gamma - (m.gamma + m.gamma_dot * (t_s - m.t_s) if comp else m.gamma)
        stale = pace_target is None
        if self.is_leader and not stale:
            # the ground station already limits the pace; limiting again costs nothing and means
            # a corrupted or replayed pace can never ask this leader for a jump
            self.pace = limit_pace(self.pace, pace_target, mission.bounds, mission.dt_s)
        rec = TickRecord(
            k, t_s, gamma, float(self.state.gamma_dot[0]), self.gdd,
            float(self.state.chi_i[0]) if not self.is_leader else math.nan, self.pace.pace,
            self.pos.copy(), self.target.copy(), self.vel.copy(), len(neighbours), stale,
            1 if self.holding else 2 if self.resuming else 0,
        )
        return rec, dis

    def finish(self, state: law.CoordState, gamma_ddot: float) -> None:
        """The second half of ``tick``: take the stepped state, move the virtual target and the
        vehicle model."""
        dt = self.mission.dt_s
        self.state = state
        self.gdd = gamma_ddot
        g = self.state.gamma[0]
        self.target = self.spec.trajectory.position_enu_m(g)
        ff = self.spec.trajectory.velocity_enu_mps(g) * self.state.gamma_dot[0]
        goal = self.target
        if self.holding and self.hold_pos is not None:
            goal, ff = self.hold_pos, np.zeros_like(ff)
        if self._unicycle is not None:
            self.pos, self.vel = self._unicycle.step(goal, ff, dt)
        else:
            kind, kp, kd, vmax, amax = self._model
            self.pos, self.vel = track(kind, self.pos, self.vel, goal, ff, kp, kd, vmax, amax, dt)

    def published(self, t_s: float) -> tuple[float, float, float]:
        """``(t, gamma, gamma_dot)`` of the state just computed on the tick at ``t_s``, stamped
        with the time it is the state of (``t + dt``): a neighbour reading it on its next tick
        sees no age, as in the simulator."""
        return t_s + self.mission.dt_s, float(self.state.gamma[0]), float(self.state.gamma_dot[0])

    def setpoint(self) -> tuple[np.ndarray, np.ndarray]:
        """Virtual target ``p_i(gamma_i)`` [m, ENU] and its velocity ``p_i'(gamma_i) gamma_dot_i`` [m/s];
        holding, where the vehicle stops, still."""
        if self.holding and self.hold_pos is not None:
            return self.hold_pos[0].copy(), np.zeros(3)
        g = self.state.gamma[0]
        return (self.spec.trajectory.position_enu_m(g)[0],
                self.spec.trajectory.velocity_enu_mps(g)[0] * self.state.gamma_dot[0])


def step_agents(cores: list, dis: list[float]) -> None:
    """One law step (eq. 18) for several agents of one process as one vectorised call, each
    with its own disagreement and pace: the same element-wise arithmetic as one ``law.step``
    per agent, so the same numbers, without numpy's per-call overhead on length-1 arrays."""
    held = [c for c in cores if c.outside_law]
    for c in held:
        c.hold_step()
    if held:
        keep = [i for i, c in enumerate(cores) if not c.outside_law and c not in held]
        cores, dis = [cores[i] for i in keep], [dis[i] for i in keep]
    if not cores:
        return
    mission = cores[0].mission
    state = law.CoordState(np.concatenate([c.state.gamma for c in cores]),
                           np.concatenate([c.state.gamma_dot for c in cores]),
                           np.concatenate([c.state.chi_i for c in cores]),
                           np.concatenate([c.state.is_leader for c in cores]))
    pace = np.array([c.pace.pace for c in cores])
    res = law.step(state, np.asarray(dis, dtype=float), pace, mission.gains, mission.bounds, mission.dt_s,
                   mission.anti_windup)
    for i, c in enumerate(cores):
        s = slice(i, i + 1)
        c.finish(law.CoordState(res.state.gamma[s], res.state.gamma_dot[s], res.state.chi_i[s],
                                res.state.is_leader[s]), float(res.gamma_ddot[i]))

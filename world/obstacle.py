"""``pacekeeper obstacle``: the non-cooperative obstacle, moving on its nominal path at its actual
(secret) pace profile and reporting what a sensor would measure: position and velocity."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from coordination.mission import Mission
from fleetlink.transport import Transport
from fleetlink.lockstep import LockstepClock, SentSince, to_port
from fleetlink.runtime import MissionClock
from records.run_dir import CsvRecorder, fmt
from fleetlink.wire import Keys, SensorMsg, encode_sensor

OBSTACLE_COLUMNS = ("k", "t_s", "s_s", "pace_o", "x_m", "y_m", "z_m")


class ObstacleSim:
    """Same kinematics as the single-process simulator: pace rate-limited toward its profile."""

    def __init__(self, mission: Mission):
        self.ob = mission.obstacle
        self.dt = mission.dt_s
        self.s = 0.0
        self.pace = self.ob.pace.target(0.0)

    def measure(self):
        pos = self.ob.trajectory.position_enu_m(self.s)[0]
        vel = self.ob.trajectory.velocity_enu_mps(self.s)[0] * self.pace
        return pos, vel

    def advance(self, t_s: float) -> None:
        step_max = self.ob.pace_ddot_max * self.dt
        self.s += self.pace * self.dt
        self.pace += float(np.clip(self.ob.pace.target(t_s) - self.pace, -step_max, step_max))


LATE_REPORT_TICKS = 2  # a report this many ticks late is not sent as traffic


def run_obstacle(mission: Mission, transport: Transport, keys: Keys, clock: MissionClock, run_dir: Path | None,
                 traffic=None) -> None:
    """``traffic``: a ``world.traffic.TrafficSender`` to report as MAVLink ADSB_VEHICLE traffic;
    without it the measurements go on the Zenoh sensor key."""
    sim = ObstacleSim(mission)
    rec = CsvRecorder(Path(run_dir) / "parts" / "obstacle.csv", OBSTACLE_COLUMNS) if run_dir else None
    dt = mission.dt_s
    k_end = int(round(mission.duration_s / dt))
    if isinstance(clock, LockstepClock):
        return _run_lockstep(mission, sim, transport, keys, clock, rec, traffic, k_end)
    # started late, it catches up (the obstacle does not wait for anyone), silently over ADS-B
    k = 0
    now_k = max(0, math.ceil(clock.now_s() / dt - 1e-9))
    try:
        while k <= k_end:
            if k >= now_k:
                clock.sleep_until(k * dt)
            pos, vel = sim.measure()
            if traffic is not None:
                # a transponder reports where it is now: after a stall of this process, the ticks it
                # catches up on are recorded but not sent (ADS-B carries no time of its own, so a
                # burst of past positions would reach the ground station as present ones)
                if clock.now_s() - k * dt <= LATE_REPORT_TICKS * dt:
                    traffic.send(pos, vel)
            else:
                transport.publish(keys.sensor(mission.obstacle.id), encode_sensor(SensorMsg(
                    k, k * dt, tuple(float(x) for x in pos), tuple(float(x) for x in vel))))
            if rec is not None:
                rec.add((k, fmt(k * dt), fmt(sim.s), fmt(sim.pace), fmt(pos[0]), fmt(pos[1]), fmt(pos[2])))
            sim.advance(k * dt)
            k += 1
    finally:
        if rec is not None:
            rec.close()


def _run_lockstep(mission: Mission, sim: ObstacleSim, transport: Transport, keys: Keys, clock: LockstepClock,
                  rec, traffic, k_end: int) -> None:
    """Granted ticks: at tick ``k`` the report is for mission time ``(k+1) dt``, read by the ground
    station at tick ``k+1`` (as an agent's state is), so the station's estimate at every tick
    rests on the obstacle's position at that tick, as in the simulator; tick 0's is sent before
    the mission starts."""
    dt = mission.dt_s
    sent = SentSince()
    if traffic is not None:
        channel = to_port(f"adsb{traffic.source_port}", traffic.addr[1])
        clock.before_report = lambda: sent.add(clock.sent, channel, "adsb", traffic.sent)

    def report(k: int) -> None:
        pos, vel = sim.measure()
        if traffic is not None:
            traffic.send(pos, vel)
        else:
            transport.publish(keys.sensor(mission.obstacle.id), encode_sensor(SensorMsg(
                k, k * dt, tuple(float(x) for x in pos), tuple(float(x) for x in vel))))

    clock.on_prime = lambda: report(0)  # counted, read by the ground station at tick 0
    try:
        k = 0
        while k <= k_end:
            clock.sleep_until(k * dt)
            now_k = round(clock.now_s() / dt)
            while k < now_k:  # ticks this process missed (it was stopped): the obstacle moved on meanwhile
                _record(rec, k, dt, sim)
                sim.advance(k * dt)
                k += 1
            _record(rec, k, dt, sim)
            sim.advance(k * dt)
            if k < k_end:
                report(k + 1)
            k += 1
        clock.finish(k_end)
    finally:
        if rec is not None:
            rec.close()


def _record(rec, k: int, dt: float, sim: ObstacleSim) -> None:
    if rec is not None:
        pos = sim.measure()[0]
        rec.add((k, fmt(k * dt), fmt(sim.s), fmt(sim.pace), fmt(pos[0]), fmt(pos[1]), fmt(pos[2])))

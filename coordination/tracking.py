"""Vehicle dynamics tracking a virtual target: the model an agent predicts its vehicle with, and the
simulated vehicles' own dynamics (explicit Euler), vectorised over vehicles.

``ideal``: on the target. ``first_order``: velocity = feed-forward + kp * error, speed-limited.
``second_order``: point mass, acceleration = kp * error + kd * velocity error, acceleration- and
speed-limited. Positions and velocities in the mission frame (ENU) [m, m/s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geo import enu_to_ned, ned_to_enu


def clip_norm(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    return v * scale[:, None]


def track(kind: str, pos: np.ndarray, vel: np.ndarray, target: np.ndarray, ff: np.ndarray,
          kp: np.ndarray, kd: np.ndarray, vmax: np.ndarray, amax: np.ndarray, dt: float):
    """One step of the given model for a group of vehicles; returns new (pos, vel)."""
    if kind == "ideal":
        return target.copy(), ff.copy()
    if kind == "first_order":
        v = clip_norm(ff + kp[:, None] * (target - pos), vmax)
        return pos + v * dt, v
    if kind == "second_order":
        a = clip_norm(kp[:, None] * (target - pos) + kd[:, None] * (ff - vel), amax)
        v = clip_norm(vel + a * dt, vmax)
        return pos + v * dt, v
    raise ValueError(f"unknown vehicle model {kind!r}")


@dataclass
class Limits:
    max_speed_mps: float
    max_accel_mps2: float
    max_yaw_rate_radps: float


@dataclass
class Setpoint:
    pos_ned_m: np.ndarray | None
    vel_ned_mps: np.ndarray | None
    acc_ned_mps2: np.ndarray | None
    yaw_rad: float | None


class Dynamics:  # shared by the MAVLink vehicle and the simulator's unicycle
    """Multirotor: point mass with speed and acceleration limits, tracked by a PD position loop.
    Ground robot: unicycle (heading, forward speed) with Turtlebot3-like limits; ignores altitude."""

    def __init__(self, kind: str, limits: Limits, pos_ned_m, yaw_rad: float = 0.0):
        self.kind, self.limits = kind, limits
        self.pos = np.array(pos_ned_m, dtype=float)
        self.vel = np.zeros(3)
        self.yaw = float(yaw_rad)
        self.yaw_rate = 0.0
        self.kp, self.kd = 1.5, 2.0  # position loop [1/s^2], velocity loop [1/s]

    @property
    def flying(self) -> bool:
        return self.kind == "multirotor" and -self.pos[2] > 0.1

    def step(self, sp: Setpoint | None, dt: float) -> None:
        lim = self.limits
        if self.kind == "multirotor":
            if sp is None:  # hold: brake to zero velocity
                acc = -self.kd * self.vel
            else:
                v_ref = sp.vel_ned_mps if sp.vel_ned_mps is not None else np.zeros(3)
                acc = self.kd * (v_ref - self.vel)
                if sp.pos_ned_m is not None:
                    acc += self.kp * (sp.pos_ned_m - self.pos)
                if sp.acc_ned_mps2 is not None:
                    acc += sp.acc_ned_mps2
            acc = _clip(acc, lim.max_accel_mps2)
            self.vel = _clip(self.vel + acc * dt, lim.max_speed_mps)
            self.pos = self.pos + self.vel * dt
            if self.pos[2] > 0.0:  # the ground
                self.pos[2], self.vel[2] = 0.0, min(self.vel[2], 0.0)
            if np.linalg.norm(self.vel[:2]) > 0.05:
                self.yaw = math.atan2(self.vel[1], self.vel[0])
            return
        # ground robot: unicycle in the horizontal plane
        speed = float(np.linalg.norm(self.vel[:2]))
        if sp is None:
            want = np.zeros(2)
        else:
            want = sp.vel_ned_mps[:2].copy() if sp.vel_ned_mps is not None else np.zeros(2)
            if sp.pos_ned_m is not None:
                want += 1.0 * (sp.pos_ned_m[:2] - self.pos[:2])
        want_speed = float(np.linalg.norm(want))
        if want_speed > 1e-3:
            err = _wrap(math.atan2(want[1], want[0]) - self.yaw)
            self.yaw_rate = float(np.clip(4.0 * err, -lim.max_yaw_rate_radps, lim.max_yaw_rate_radps))
            target_speed = min(want_speed * max(math.cos(err), 0.0), lim.max_speed_mps)
        else:
            self.yaw_rate, target_speed = 0.0, 0.0
        speed += float(np.clip(target_speed - speed, -lim.max_accel_mps2 * dt, lim.max_accel_mps2 * dt))
        self.yaw = _wrap(self.yaw + self.yaw_rate * dt)
        self.vel = np.array([speed * math.cos(self.yaw), speed * math.sin(self.yaw), 0.0])
        self.pos = self.pos + self.vel * dt
        self.pos[2] = 0.0


def _clip(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi



class UnicycleGroup:
    """Ground robots as unicycles with the MAVLink rover's own dynamics and controller, fed the
    same position+velocity setpoint the agent would send, so the simulator can fly the model
    the networked vehicles fly."""

    def __init__(self, pos_enu: np.ndarray, path_vel_enu: np.ndarray, vmax, amax, wmax):
        self.dyn = []
        for p, v, s, a, w in zip(pos_enu, path_vel_enu, vmax, amax, wmax):
            d = Dynamics("ground", Limits(float(s), float(a), float(w)), enu_to_ned(p))
            if np.linalg.norm(v[:2]) > 0:
                d.yaw = math.atan2(v[0], v[1])  # NED heading from north: along the path
            self.dyn.append(d)

    def step(self, target_enu: np.ndarray, ff_enu: np.ndarray, dt: float):
        pos, vel = np.empty_like(target_enu), np.empty_like(target_enu)
        for i, d in enumerate(self.dyn):
            d.step(Setpoint(enu_to_ned(target_enu[i]), enu_to_ned(ff_enu[i]), None, None), dt)
            pos[i], vel[i] = ned_to_enu(d.pos), ned_to_enu(d.vel)
            pos[i, 2] = target_enu[i, 2]  # a ground robot stays on its path's plane
        return pos, vel

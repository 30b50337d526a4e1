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

from .vec import clip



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
        if sp is None:
            want = np.zeros(2)
        else:
            want = sp.vel_ned_mps[:2].copy() if sp.vel_ned_mps is not None else np.zeros(2)
            if sp.pos_ned_m is not None:
                want += 1.0 * (sp.pos_ned_m[:2] - self.pos[:2])
        # unicycle_step for one robot in scalar arithmetic (a third of its cost on arrays of one): the
        # same operations in the same order, so the same numbers (tests/test_batch.py holds them equal)
        vx, vy = float(self.vel[0]), float(self.vel[1])
        wx, wy = float(want[0]), float(want[1])
        speed = math.sqrt(vx * vx + vy * vy)
        want_speed = math.sqrt(wx * wx + wy * wy)
        if want_speed > 1e-3:
            err = _wrap(float(np.arctan2(wy, wx)) - self.yaw)  # numpy's atan2 (its SIMD one differs from libm's)
            self.yaw_rate = min(max(4.0 * err, -lim.max_yaw_rate_radps), lim.max_yaw_rate_radps)
            target_speed = min(want_speed * max(math.cos(err), 0.0), lim.max_speed_mps)
        else:
            self.yaw_rate, target_speed = 0.0, 0.0
        step = lim.max_accel_mps2 * dt
        speed = speed + min(max(target_speed - speed, -step), step)
        self.yaw = _wrap(self.yaw + self.yaw_rate * dt)
        self.vel = np.array([speed * math.cos(self.yaw), speed * math.sin(self.yaw), 0.0])
        self.pos = self.pos + self.vel * dt
        self.pos[2] = 0.0


def unicycle_step(pos_ned: np.ndarray, vel_ned: np.ndarray, yaw_rad: np.ndarray, want_ne_mps: np.ndarray,
                  vmax: np.ndarray, amax: np.ndarray, wmax: np.ndarray, dt: float):
    """One step of ground robots as unicycles, vectorised over robots: turn toward the wanted
    horizontal velocity (yaw rate 4/s per radian of error, limited), drive at its speed times
    the cosine of the heading error (never backwards), speed- and acceleration-limited.
    The simulator steps every robot of every run with it, elementwise; the MAVLink rover steps
    ``Dynamics``, its scalar twin, with the same operations in the same order. Returns (pos, vel, yaw,
    yaw_rate); the robot stays on the ground (down = 0)."""
    speed = np.sqrt(vel_ned[:, 0] * vel_ned[:, 0] + vel_ned[:, 1] * vel_ned[:, 1])
    want_speed = np.sqrt(want_ne_mps[:, 0] * want_ne_mps[:, 0] + want_ne_mps[:, 1] * want_ne_mps[:, 1])
    moving = want_speed > 1e-3
    err = _wrap_many(np.arctan2(want_ne_mps[:, 1], want_ne_mps[:, 0]) - yaw_rad)
    yaw_rate = np.where(moving, clip(4.0 * err, -wmax, wmax), 0.0)
    target_speed = np.where(moving, np.minimum(want_speed * np.maximum(np.cos(err), 0.0), vmax), 0.0)
    step = amax * dt
    speed = speed + clip(target_speed - speed, -step, step)
    yaw = _wrap_many(yaw_rad + yaw_rate * dt)
    vel = np.zeros_like(pos_ned)
    vel[:, 0] = speed * np.cos(yaw)
    vel[:, 1] = speed * np.sin(yaw)
    pos = pos_ned + vel * dt
    pos[:, 2] = 0.0
    return pos, vel, yaw, yaw_rate


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _wrap_many(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, 2 * math.pi) - math.pi


def _clip(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v



class UnicycleGroup:
    """Ground robots as unicycles with the MAVLink rover's own dynamics and controller
    (``unicycle_step``), fed the same position+velocity setpoint the agent would send, so the
    simulator flies the model the networked vehicles fly; vectorised over robots."""

    def __init__(self, pos_enu: np.ndarray, path_vel_enu: np.ndarray, vmax, amax, wmax):
        pos_enu, path_vel_enu = np.asarray(pos_enu, dtype=float), np.asarray(path_vel_enu, dtype=float)
        self.pos_ned = _enu_ned(pos_enu)
        self.vel_ned = np.zeros_like(self.pos_ned)
        along = np.hypot(path_vel_enu[:, 0], path_vel_enu[:, 1]) > 0
        # NED heading from north, along the path where it moves
        self.yaw = np.where(along, np.arctan2(path_vel_enu[:, 0], path_vel_enu[:, 1]), 0.0)
        self.vmax, self.amax, self.wmax = (np.asarray(x, dtype=float) for x in (vmax, amax, wmax))

    def step(self, target_enu: np.ndarray, ff_enu: np.ndarray, dt: float):
        target_ned, ff_ned = _enu_ned(target_enu), _enu_ned(ff_enu)
        want = ff_ned[:, :2] + 1.0 * (target_ned[:, :2] - self.pos_ned[:, :2])
        self.pos_ned, self.vel_ned, self.yaw, _ = unicycle_step(self.pos_ned, self.vel_ned, self.yaw, want,
                                                                self.vmax, self.amax, self.wmax, dt)
        pos, vel = _enu_ned(self.pos_ned), _enu_ned(self.vel_ned)
        pos[:, 2] = target_enu[:, 2]  # a ground robot stays on its path's plane
        return pos, vel


def _enu_ned(v: np.ndarray) -> np.ndarray:
    """ENU <-> NED for rows of vectors (the swap is its own inverse): north = y, east = x, down = -z."""
    return np.stack([v[:, 1], v[:, 0], -v[:, 2]], axis=1)

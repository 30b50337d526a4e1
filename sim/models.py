"""Simulated vehicle dynamics tracking a virtual target (explicit Euler), vectorised over vehicles.

``ideal``: on the target. ``first_order``: velocity = feed-forward + kp * error, speed-limited.
``second_order``: point mass, acceleration = kp * error + kd * velocity error, acceleration- and
speed-limited. Positions and velocities in the mission frame (ENU) [m, m/s].
"""

from __future__ import annotations

import numpy as np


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

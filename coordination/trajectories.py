"""Planned paths p_i(gamma) in the mission frame (ENU, metres) with their derivative dp/dgamma.

Every path is a function of virtual time ``gamma`` [s]; ``velocity_enu_mps(gamma)`` is
``dp/dgamma``, so the velocity feed-forward for a vehicle is ``velocity(gamma_i) * gamma_dot_i``.
Functions accept a scalar or a 1-D array of gammas and return arrays of shape (n, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from math import comb

import numpy as np

from .vec import clip


class TrajectoryError(ValueError):
    """A path definition that cannot be evaluated."""


def _one(gamma) -> float | None:
    """A single finite gamma as a float, else None. A tick evaluates paths at one gamma a few
    dozen times: those take a short path, with the array path's arithmetic in its order (numpy's
    own cos and sin), so both give the same numbers to the bit (tests/test_trajectories.py)."""
    if isinstance(gamma, (float, int)) and math.isfinite(gamma):
        return float(gamma)
    return None


def _gammas(gamma) -> np.ndarray:
    if isinstance(gamma, (float, int)):  # one gamma (np.float64 too): most calls of a tick
        return np.array((gamma,), dtype=float)
    return np.atleast_1d(np.asarray(gamma, dtype=float))


_BY_COLUMN = 64  # gammas from which a line is evaluated a column at a time


def _vec3(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape == (2,):
        arr = np.array([arr[0], arr[1], 0.0])
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise TrajectoryError(f"{name} must be 2 or 3 finite numbers, got {value!r}")
    return arr


class Trajectory:
    """Base class: a planned path parameterised by virtual time."""

    kind = "base"

    def position_enu_m(self, gamma) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def velocity_enu_mps(self, gamma) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def nominal_end_s(self) -> float | None:
        """Virtual time after which the path holds still, or None if it never ends."""
        return None

    def nearest_gamma_s(self, pos_enu_m: np.ndarray) -> float | None:
        """Where the path comes closest to ``pos_enu_m``, for a path whose distance to a point
        falls and then rises along it (a line): a projection's first guess. None otherwise."""
        return None

    def speed_bound_mps(self) -> float | None:
        """An upper bound on ``|dp/dgamma|`` over every gamma, for paths whose ``position_enu_m``
        is elementwise (a point's value does not depend on the others evaluated with it); None:
        not known (a local search then looks at every point of its grid)."""
        return None


@dataclass(frozen=True, eq=False)
class Hover(Trajectory):
    position_m: np.ndarray
    kind = "hover"

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _vec3(self.position_m, "position_m"))

    def position_enu_m(self, gamma) -> np.ndarray:
        if _one(gamma) is not None:
            return self.position_m[None, :].copy()
        g = _gammas(gamma)
        return np.broadcast_to(self.position_m, (g.size, 3)).copy()

    def velocity_enu_mps(self, gamma) -> np.ndarray:
        if _one(gamma) is not None:
            return np.zeros((1, 3))
        return np.zeros((_gammas(gamma).size, 3))

    def speed_bound_mps(self) -> float:
        return 0.0


@dataclass(frozen=True, eq=False)
class Circle(Trajectory):
    """Eq. 29: ``x = cx + r cos(omega gamma + phase)``, ``y = cy + r sin(omega gamma + phase)``."""

    center_m: np.ndarray
    radius_m: float
    omega_radps: float
    phase_rad: float = 0.0
    kind = "circle"

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", _vec3(self.center_m, "center_m"))
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise TrajectoryError(f"radius_m must be > 0, got {self.radius_m!r}")
        if not np.isfinite(self.omega_radps) or self.omega_radps == 0:
            raise TrajectoryError(f"omega_radps must be finite and non-zero, got {self.omega_radps!r}")

    def position_enu_m(self, gamma) -> np.ndarray:
        if (g := _one(gamma)) is not None:
            th = self.omega_radps * g + self.phase_rad
            c = self.center_m
            return np.array([[c[0] + self.radius_m * np.cos(th), c[1] + self.radius_m * np.sin(th), c[2]]])
        th = self.omega_radps * _gammas(gamma) + self.phase_rad
        out = np.empty((th.size, 3))
        out[:, 0] = self.center_m[0] + self.radius_m * np.cos(th)
        out[:, 1] = self.center_m[1] + self.radius_m * np.sin(th)
        out[:, 2] = self.center_m[2]
        return out

    def velocity_enu_mps(self, gamma) -> np.ndarray:
        if (g := _one(gamma)) is not None:
            th = self.omega_radps * g + self.phase_rad
            return np.array([[-self.radius_m * self.omega_radps * np.sin(th),
                              self.radius_m * self.omega_radps * np.cos(th), 0.0]])
        th = self.omega_radps * _gammas(gamma) + self.phase_rad
        out = np.zeros((th.size, 3))
        out[:, 0] = -self.radius_m * self.omega_radps * np.sin(th)
        out[:, 1] = self.radius_m * self.omega_radps * np.cos(th)
        return out

    def speed_bound_mps(self) -> float:
        return abs(self.radius_m * self.omega_radps)


@dataclass(frozen=True, eq=False)
class Line(Trajectory):
    """Straight line from ``start_m`` at ``velocity_mps``; with ``end_m`` it stops there."""

    start_m: np.ndarray
    velocity_mps: np.ndarray
    end_s: float | None = None
    kind = "line"

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_m", _vec3(self.start_m, "start_m"))
        object.__setattr__(self, "velocity_mps", _vec3(self.velocity_mps, "velocity_mps"))
        speed = float(np.linalg.norm(self.velocity_mps))
        if not speed > 0:
            raise TrajectoryError("a line needs a non-zero speed")
        object.__setattr__(self, "_speed_mps", speed)  # asked for at every projection on it

    @classmethod
    def between(cls, start_m, end_m, speed_mps: float) -> "Line":
        start, end = _vec3(start_m, "start_m"), _vec3(end_m, "end_m")
        length = float(np.linalg.norm(end - start))
        if length <= 0 or not speed_mps > 0:
            raise TrajectoryError("a line needs distinct end points and a speed > 0")
        return cls(start, (end - start) / length * speed_mps, end_s=length / speed_mps)

    def _clip(self, g: np.ndarray) -> np.ndarray:
        return g if self.end_s is None else clip(g, 0.0, self.end_s)

    def position_enu_m(self, gamma) -> np.ndarray:
        if (g := _one(gamma)) is not None:
            g = g if self.end_s is None else min(max(g, 0.0), self.end_s)
            return (self.start_m + g * self.velocity_mps)[None, :]
        g = self._clip(_gammas(gamma))
        if g.size < _BY_COLUMN:
            return self.start_m + g[:, None] * self.velocity_mps
        out = np.empty((g.size, 3))  # the same sums, a column at a time: numpy's broadcast of a
        for k in range(3):  # 3-vector is a short inner loop, four times slower on 8,000 gammas
            col = out[:, k]
            np.multiply(g, self.velocity_mps[k], out=col)
            col += self.start_m[k]
        return out

    def velocity_enu_mps(self, gamma) -> np.ndarray:
        if (g := _one(gamma)) is not None:
            moving = self.end_s is None or 0 <= g <= self.end_s
            return self.velocity_mps[None, :].copy() if moving else np.zeros((1, 3))
        g = _gammas(gamma)
        moving = np.ones_like(g, dtype=bool) if self.end_s is None else (g >= 0) & (g <= self.end_s)
        return np.where(moving[:, None], self.velocity_mps, 0.0)

    def nominal_end_s(self) -> float | None:
        return self.end_s

    def speed_bound_mps(self) -> float:
        return self._speed_mps

    def nearest_gamma_s(self, pos_enu_m: np.ndarray) -> float | None:
        g = float((pos_enu_m - self.start_m).dot(self.velocity_mps)) / (self._speed_mps * self._speed_mps)
        return g if self.end_s is None else min(max(g, 0.0), self.end_s)


@dataclass(frozen=True, eq=False)
class Polyline(Trajectory):
    """Waypoints flown at constant speed; holds at the last waypoint."""

    waypoints_m: np.ndarray
    speed_mps: float
    _t: np.ndarray = field(init=False, repr=False)
    kind = "polyline"

    def __post_init__(self) -> None:
        pts = np.asarray(self.waypoints_m, dtype=float)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] not in (2, 3):
            raise TrajectoryError("waypoints_m must be a list of at least two 2-D or 3-D points")
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(len(pts))])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if np.any(seg <= 0) or not self.speed_mps > 0:
            raise TrajectoryError("consecutive waypoints must differ and speed_mps must be > 0")
        object.__setattr__(self, "waypoints_m", pts)
        object.__setattr__(self, "_t", np.concatenate([[0.0], np.cumsum(seg) / self.speed_mps]))

    def _segment(self, g: np.ndarray):
        idx = clip(np.searchsorted(self._t, g, side="right") - 1, 0, len(self._t) - 2)
        return idx

    def position_enu_m(self, gamma) -> np.ndarray:
        g = clip(_gammas(gamma), 0.0, self._t[-1])
        i = self._segment(g)
        frac = (g - self._t[i]) / (self._t[i + 1] - self._t[i])
        return self.waypoints_m[i] + frac[:, None] * (self.waypoints_m[i + 1] - self.waypoints_m[i])

    def velocity_enu_mps(self, gamma) -> np.ndarray:
        g = _gammas(gamma)
        i = self._segment(clip(g, 0.0, self._t[-1]))
        vel = (self.waypoints_m[i + 1] - self.waypoints_m[i]) / (self._t[i + 1] - self._t[i])[:, None]
        moving = (g >= 0) & (g < self._t[-1])
        return np.where(moving[:, None], vel, 0.0)

    def nominal_end_s(self) -> float | None:
        return float(self._t[-1])

    def speed_bound_mps(self) -> float:
        return float(self.speed_mps)


@dataclass(frozen=True, eq=False)
class Bezier(Trajectory):
    """Smooth Bezier curve through ``control_points_m`` over ``duration_s``; holds at the end."""

    control_points_m: np.ndarray
    duration_s: float
    kind = "bezier"

    def __post_init__(self) -> None:
        pts = np.asarray(self.control_points_m, dtype=float)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] not in (2, 3):
            raise TrajectoryError("control_points_m must be a list of at least two 2-D or 3-D points")
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(len(pts))])
        if not self.duration_s > 0:
            raise TrajectoryError("duration_s must be > 0")
        object.__setattr__(self, "control_points_m", pts)

    @staticmethod
    def _bernstein(pts: np.ndarray, u: np.ndarray) -> np.ndarray:
        n = pts.shape[0] - 1
        basis = np.stack([comb(n, i) * u**i * (1 - u) ** (n - i) for i in range(n + 1)], axis=1)
        return basis @ pts

    def position_enu_m(self, gamma) -> np.ndarray:
        u = clip(_gammas(gamma) / self.duration_s, 0.0, 1.0)
        return self._bernstein(self.control_points_m, u)

    def velocity_enu_mps(self, gamma) -> np.ndarray:
        g = _gammas(gamma)
        u = clip(g / self.duration_s, 0.0, 1.0)
        n = self.control_points_m.shape[0] - 1
        deriv_pts = n * np.diff(self.control_points_m, axis=0) / self.duration_s
        vel = self._bernstein(deriv_pts, u)
        moving = (g >= 0) & (g <= self.duration_s)
        return np.where(moving[:, None], vel, 0.0)

    def nominal_end_s(self) -> float | None:
        return self.duration_s


class TrajectoryBank:
    """All vehicles' paths evaluated at once: circles and hovers vectorised, others one by one."""

    def __init__(self, trajectories: list[Trajectory]):
        self.trajectories = list(trajectories)
        n = len(self.trajectories)
        self._circle_idx = np.array([i for i, t in enumerate(self.trajectories) if isinstance(t, Circle)], dtype=int)
        self._hover_idx = np.array([i for i, t in enumerate(self.trajectories) if isinstance(t, Hover)], dtype=int)
        self._other_idx = [i for i, t in enumerate(self.trajectories) if not isinstance(t, (Circle, Hover))]
        circles = [self.trajectories[i] for i in self._circle_idx]
        self._c_center = np.array([c.center_m for c in circles]).reshape(-1, 3)
        self._c_r = np.array([c.radius_m for c in circles])
        self._c_w = np.array([c.omega_radps for c in circles])
        self._c_phase = np.array([c.phase_rad for c in circles])
        self._h_pos = np.array([self.trajectories[i].position_m for i in self._hover_idx]).reshape(-1, 3)
        self.n = n

    def evaluate(self, gamma: np.ndarray, out_pos: np.ndarray, out_vel: np.ndarray) -> None:
        """Fill ``out_pos`` [m] and ``out_vel`` (dp/dgamma) [m/s], both (n, 3), at each vehicle's gamma."""
        if self._circle_idx.size:
            th = self._c_w * gamma[self._circle_idx] + self._c_phase
            c, s = np.cos(th), np.sin(th)
            idx = self._circle_idx
            out_pos[idx, 0] = self._c_center[:, 0] + self._c_r * c
            out_pos[idx, 1] = self._c_center[:, 1] + self._c_r * s
            out_pos[idx, 2] = self._c_center[:, 2]
            out_vel[idx, 0] = -self._c_r * self._c_w * s
            out_vel[idx, 1] = self._c_r * self._c_w * c
            out_vel[idx, 2] = 0.0
        if self._hover_idx.size:
            out_pos[self._hover_idx] = self._h_pos
            out_vel[self._hover_idx] = 0.0
        for i in self._other_idx:
            out_pos[i] = self.trajectories[i].position_enu_m(gamma[i])[0]
            out_vel[i] = self.trajectories[i].velocity_enu_mps(gamma[i])[0]


def min_pairwise_distance_m(trajectories: list[Trajectory], t_end_s: float, step_s: float = 0.05):
    """Eq. 1 check: ``min_t min_{i<j} ||p_i(t) - p_j(t)||`` on a grid, with the pair and time it occurs."""
    if len(trajectories) < 2:
        return float("inf"), None, None
    times = np.arange(0.0, t_end_s + step_s / 2, step_s)
    pos = np.stack([traj.position_enu_m(times) for traj in trajectories])  # (n, T, 3)
    best = (float("inf"), None, None)
    for i in range(len(trajectories)):
        d = np.linalg.norm(pos[i + 1 :] - pos[i], axis=2)  # (n-i-1, T)
        if d.size:
            j, k = np.unravel_index(np.argmin(d), d.shape)
            if d[j, k] < best[0]:
                best = (float(d[j, k]), (i, i + 1 + int(j)), float(times[k]))
    return best

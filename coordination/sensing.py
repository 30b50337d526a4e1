"""Obstacle reports a spoofer cannot use: each report is checked against what the mission
declares about the obstacle before it may move the estimate (docs/security.md, sensing).

The obstacle is non-cooperative but not arbitrary (eq. 15): it keeps to its path ``p_hat_o(s)``
and its pace stays within ``1 +- pace_dev_max``, changing by at most ``pace_ddot_max`` per
second. So from the last plausible report ``(t, s, pace)`` the obstacle can be only between the
bounds of ``obstacle_s_bounds`` on its path, moving along the path's tangent. A report elsewhere,
faster, turning or jumping in pace is refused with a reason, and the estimate is not moved.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from .obstacle import project_on_path
from .safety import obstacle_s_bounds
from .vec import finite, norm

PACE_TOLERANCE = 0.1  # measurement quantisation (ADS-B velocities are in cm/s)
SUSPECT_S = 10.0  # mission seconds of caution after an implausible obstacle report


@dataclass(frozen=True)
class PlausibleReport:
    t_s: float  # the latest the measurement can have been taken
    s_s: float  # where on its path the report puts the obstacle (nominal time)
    pace_o: float
    t_earliest_s: float | None = None  # the earliest (None: exactly at t_s)

    @property
    def t_first_s(self) -> float:
        return self.t_s if self.t_earliest_s is None else self.t_earliest_s


def check_report(obstacle, t_s: float, pos_enu_m, vel_enu_mps, last: PlausibleReport | None, *,
                 tolerance_m: float, t_earliest_s: float | None = None) -> tuple[PlausibleReport | None, str | None]:
    """``(report, None)`` if the measurement is one the declared obstacle could produce after
    ``last`` (none yet: the mission's start, ``s = 0`` at a pace within eq. 15's band), else
    ``(None, reason)``.

    A report read from a socket is known to have been taken some time in ``[t_earliest_s, t_s]``
    (since the previous read): the reachable stretch is then the union over that interval, so a
    backlog read at once after a stall is not mistaken for a jump."""
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_mps, dtype=float)
    if pos.shape != (3,) or vel.shape != (3,) or not (finite(pos) and finite(vel)):
        return None, "non_finite"
    ref = last or PlausibleReport(0.0, 0.0, 1.0)
    if t_s < ref.t_first_s:
        return None, "out_of_order"
    # reports come in the order they were taken: this one is no older than the last one
    first = t_s if t_earliest_s is None else min(max(t_earliest_s, ref.t_first_s), t_s)
    dt_lo, dt_hi = max(0.0, first - ref.t_s), t_s - ref.t_first_s  # the shortest and longest time since
    pace_max = 1.0 + obstacle.pace_dev_max
    if last is None:  # at the start its pace is anywhere within eq. 15's band
        low = obstacle_s_bounds(0.0, 1.0 - obstacle.pace_dev_max, dt_lo, obstacle.pace_ddot_max, pace_max)[0]
        high = obstacle_s_bounds(0.0, pace_max, dt_hi, obstacle.pace_ddot_max, pace_max)[1]
    else:
        low = obstacle_s_bounds(ref.s_s, ref.pace_o, dt_lo, obstacle.pace_ddot_max, pace_max)[0]
        high = obstacle_s_bounds(ref.s_s, ref.pace_o, dt_hi, obstacle.pace_ddot_max, pace_max)[1]
    path = obstacle.trajectory
    speed_ref = norm(path.velocity_enu_mps(ref.s_s)[0])
    tol_s = tolerance_m / max(speed_ref, 1e-3)
    s = project_on_path(path, pos, 0.5 * (low + high), window_s=0.5 * (high - low) + tol_s + 5.0)
    if norm(path.position_enu_m(s)[0] - pos) > tolerance_m:
        return None, "off_path"
    if not (low - tol_s <= s <= high + tol_s):
        return None, "unreachable"
    tangent = path.velocity_enu_mps(s)[0]
    nominal = norm(tangent)
    pace = norm(vel) / nominal if nominal > 0 else 0.0
    if pace > pace_max + PACE_TOLERANCE:
        return None, "too_fast"
    if norm(vel - pace * tangent) > PACE_TOLERANCE * max(nominal, 1e-3):
        return None, "off_tangent"  # not moving along its path
    if last is not None and abs(pace - ref.pace_o) > obstacle.pace_ddot_max * dt_hi + PACE_TOLERANCE:
        return None, "pace_jump"
    return PlausibleReport(t_s, s, pace, None if t_earliest_s is None else first), None


@dataclass
class SensorTrust:
    """Whether the obstacle sensor is believed, report by report (pure: the ground station
    feeds it what it read and acts on what it says).

    Trusted, each report must be one the declared obstacle could produce after the last
    (``check_report``). The first that is not makes the sensor *suspect*: from then on the
    estimate is not moved, and the obstacle is taken to be anywhere the last trusted report
    lets it be by now (``coordination.safety.hold_for_uncertain_obstacle``). Trust returns only
    after ``suspect_s`` without a report that is implausible from there or conflicts with the
    one before it (two streams, one spoofed, take turns), and then from the newest report.

    A measurement is anything with ``t_s``, ``pos_enu_m`` and ``vel_enu_mps``."""

    obstacle: object  # the mission's ObstacleSpec
    suspect_s: float = SUSPECT_S
    trusted: object = None  # the newest trusted measurement
    trusted_report: PlausibleReport | None = None  # and where it put the obstacle
    implausible: dict = field(default_factory=lambda: defaultdict(int))  # refused reports, by reason
    _suspect_until_s: float = -math.inf
    _last_report: PlausibleReport | None = None  # the newest report that passed (for the conflict check)
    _candidate: tuple | None = None  # what trust resumes from

    def suspect(self, t_s: float) -> bool:
        return t_s < self._suspect_until_s

    def update(self, t_s: float, reports: list) -> tuple[object, list[tuple[str, str]]]:
        """Take ``reports``, ``[(measurement, t_earliest_s)]`` in the order they were taken, at
        mission time ``t_s``; returns the newest trusted measurement (None: none yet) and the
        events, ``[(kind, why)]`` with kind ``sensor_suspect`` or ``sensor_trusted``."""
        events = []
        if not self.suspect(t_s) and self._candidate is not None:
            self.trusted, self.trusted_report = self._candidate
            self._candidate = None
            events.append(("sensor_trusted", f"no implausible report for {self.suspect_s:g} s"))
        ob = self.obstacle

        def check(meas, earliest_s, after):
            return check_report(ob, meas.t_s, meas.pos_enu_m, meas.vel_enu_mps, after,
                                tolerance_m=ob.sensor_tolerance_m, t_earliest_s=earliest_s)

        for meas, earliest_s in reports:
            report, why = check(meas, earliest_s, self.trusted_report)
            if not self.suspect(t_s):
                if report is not None:
                    self.trusted, self.trusted_report = meas, report
                    self._last_report = report
                    continue
                self._doubt(t_s, why, events)
                self._last_report = self.trusted_report
                continue
            if report is None:
                self._doubt(t_s, why, events)
                continue
            _, conflict = check(meas, earliest_s, self._last_report)
            self._last_report = report
            if conflict is not None:
                self._doubt(t_s, "conflicting", events)
                continue
            self._candidate = (meas, report)
        return self.trusted, events

    def _doubt(self, t_s: float, why: str, events: list) -> None:
        self.implausible[why] += 1
        if not self.suspect(t_s):
            events.append(("sensor_suspect",
                           f"an implausible obstacle report ({why}): the estimate stays, the obstacle is uncertain"))
        self._suspect_until_s = t_s + self.suspect_s
        self._candidate = None

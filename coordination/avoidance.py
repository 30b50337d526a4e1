"""Collision-avoidance law: mission pace from the obstacle (eq. 22 case 1, section 5.2.2 case 2).

``omega`` measures how hard the obstacle presses on the safety margin; the pace is a C1
smoothing of ``max{1, omega}`` (case 1, speed up to stay ahead) or ``min{1, omega}`` (case 2,
slow down to stay behind). ``rho`` is the cubic smoothstep of the paper, written for both
intervals with the end conditions of the paper (its case-1 typo corrected: ``rho'(1) = 0``).
The resulting raw pace is then bounded and rate limited by eq. 19-20 (``limit_pace``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .law import Bounds
from .vec import clip


class AvoidanceError(ValueError):
    """Invalid avoidance parameters."""


def rho(omega, eta, case):
    """C1 blend on ``[1 - eta, 1]`` (case 1) or ``[1, 1 + eta]`` (case 2), 1 at omega = 1, 0 at the far end.

    Case 1: rho(1-eta)=0, rho'(1-eta)=0, rho(1)=1, rho'(1)=0 (paper's example polynomial).
    Case 2: rho(1)=1, rho'(1)=0, rho(1+eta)=0, rho'(1+eta)=0.
    Elementwise: ``omega``, ``eta`` and ``case`` may be arrays (one entry per conflict).
    """
    x = (np.asarray(omega, dtype=float) - 1.0) / eta
    one = np.asarray(case) == 1
    x = clip(x, np.where(one, -1.0, 0.0), np.where(one, 0.0, 1.0))
    ax = np.abs(x)
    return clip(1.0 - 3.0 * ax**2 + 2.0 * ax**3, 0.0, 1.0)  # clip: rounding at the ends


def rho_derivative(omega, eta: float, case: int):
    """``d rho / d omega`` (zero outside the blend interval)."""
    w = np.asarray(omega, dtype=float)
    x = (w - 1.0) / eta
    inside = (x >= -1.0) & (x <= 0.0) if case == 1 else (x >= 0.0) & (x <= 1.0)
    ax = np.abs(x)
    sign = np.sign(x)
    return np.where(inside, (-6.0 * ax + 6.0 * ax**2) * sign / eta, 0.0)


def omega(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, case):
    """``omega(t)`` of eq. 22 (case 1) or of section 5.2.2 (case 2), elementwise."""
    gd = np.asarray(gamma_delta_s, dtype=float)
    one = np.asarray(case) == 1
    # As the paper writes it, case 1: gamma_delta < 0 gives omega < 0 and so the nominal pace (the
    # law asks nothing once the vehicle is behind the obstacle's point; the safe state, not the
    # pace, acts then). gamma_delta = 0, where the formula divides by zero, is taken from below:
    # any omega <= 0 gives the same pace 1. Both cases are evaluated and one kept per entry, so
    # the other's division may meet a zero, or overflow on a subnormal gamma_delta, never used.
    safe = np.where(gd != 0.0, gd, 1.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        case1 = np.where(gd != 0.0, (gamma_safe_s + epsilon_s) / safe * pace_o, -1.0)
        case2 = gd / (gamma_safe_s - epsilon_s) * pace_o
    return np.where(one, case1, case2)


def avoidance_pace(gamma_delta_s, pace_o, gamma_safe_s: float, epsilon_s: float, eta: float, case: int):
    """Raw mission pace ``gamma_dot_d`` before the eq. 19-20 limits."""
    check_parameters(gamma_safe_s, epsilon_s, eta, case)
    return avoidance_paces(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, eta, case)


def avoidance_paces(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, eta, case):
    """``avoidance_pace`` elementwise over conflicts (arrays of cases and parameters, already
    checked): the batched simulator's, entry for entry the same numbers."""
    w = omega(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, case)
    r = rho(w, eta, case)
    # every branch is evaluated and one kept: an infinite omega (a subnormal gamma_delta) makes
    # (w - 1) rho = inf * 0 in a branch it never takes
    with np.errstate(invalid="ignore"):
        extra1 = np.where(w < 1.0 - eta, 0.0, np.where(w <= 1.0, (w - 1.0) * r, w - 1.0))
        extra2 = np.where(w < 1.0, w - 1.0, np.where(w <= 1.0 + eta, (w - 1.0) * r, 0.0))
    return 1.0 + np.where(np.asarray(case) == 1, extra1, extra2)


def check_parameters(gamma_safe_s: float, epsilon_s: float, eta: float, case: int) -> None:
    if case not in (1, 2):
        raise AvoidanceError(f"case must be 1 or 2, got {case!r}")
    if case == 1 and not gamma_safe_s > 0:
        raise AvoidanceError(f"case 1 needs gamma_safe > 0, got {gamma_safe_s!r}")
    if case == 2 and not gamma_safe_s < 0:
        raise AvoidanceError(f"case 2 needs gamma_safe < 0, got {gamma_safe_s!r}")
    if not (np.isfinite(epsilon_s) and epsilon_s > 0):
        raise AvoidanceError(f"epsilon must be > 0, got {epsilon_s!r}")
    if not (np.isfinite(eta) and 0 < eta < 1):
        raise AvoidanceError(f"eta must lie in (0, 1), got {eta!r}")


@dataclass(frozen=True)
class PaceState:
    pace: float  # gamma_dot_d [s/s]
    pace_dot: float  # gamma_ddot_d [s/s^2] applied over the last step


def limit_pace(prev: PaceState, raw_pace: float, bounds: Bounds, dt_s: float) -> PaceState:
    """Eq. 19-20: clip the pace to ``1 +- pace_dot_max`` and move toward it at most ``pace_ddot_max``.

    A rate-limited pace never asks the followers for a jump, so a commanded step (1 -> 0.9) is
    flown as a ramp of ``0.1 / pace_ddot_max`` seconds.
    """
    pace, pace_dot = limit_paces(prev.pace, raw_pace, bounds.pace_dot_max, bounds.pace_ddot_max, dt_s)
    return PaceState(pace=float(pace), pace_dot=float(pace_dot))


def limit_paces(prev_pace, raw_pace, pace_dot_max, pace_ddot_max, dt_s: float):
    """``limit_pace`` elementwise (one pace per run of a batch): (pace, pace_dot)."""
    raw = np.where(np.isfinite(raw_pace), raw_pace, prev_pace)  # hold: a NaN estimate must not move the mission
    # np.minimum(np.maximum(...)) is np.clip to the bit (NaN passes through both), at a fraction of its call cost
    target = np.minimum(np.maximum(raw, 1.0 - np.asarray(pace_dot_max)), 1.0 + np.asarray(pace_dot_max))
    max_change = np.asarray(pace_ddot_max) * dt_s
    change = np.minimum(np.maximum(target - prev_pace, -max_change), max_change)
    return prev_pace + change, change / dt_s


def combine_paces_by_run(paces, cases, run, n_runs: int) -> np.ndarray:
    """One mission pace per run from its threatened vehicles (entry ``j`` of ``paces`` and
    ``cases`` belongs to run ``run[j]``).

    A conflict whose pace is 1 asks for nothing and takes no part. When the conflicts that ask
    are all of one kind, the most cautious decides: the least pace of the case-2 ones (they keep
    ``min{1, omega}``), the greatest of the case-1 ones (``max{1, omega}``), each with its blending
    band. So one conflict alone gives the paper's pace exactly, smooth through ``omega = 1``
    (a case-2 pace of 1.0259 in the band is kept, not cut to 1). Both kinds asking: the slow-down
    wins (stopping short is recoverable, rushing is not), then the speed-up, else 1.
    """
    paces = np.asarray(paces, dtype=float)
    cases = np.asarray(cases)
    run = np.asarray(run, dtype=np.int64)
    asking = paces != 1.0

    def reduce(mask, ufunc, empty):
        if n_runs == 1:  # one run (the networked station's tick): the same reduction, without the scatter
            sel = paces[mask]
            return np.array([ufunc.reduce(sel) if sel.size else empty]), np.array([sel.size > 0])
        out = np.full(n_runs, empty)
        ufunc.at(out, run[mask], paces[mask])
        return out, np.bincount(run[mask], minlength=n_runs) > 0

    slowest2, any2 = reduce(asking & (cases == 2), np.minimum, np.inf)
    fastest1, any1 = reduce(asking & (cases == 1), np.maximum, -np.inf)
    slow, any_slow = reduce(asking & (cases == 2) & (paces < 1.0), np.minimum, np.inf)
    fast, any_fast = reduce(asking & (cases == 1) & (paces > 1.0), np.maximum, -np.inf)
    both = np.where(any_slow, slow, np.where(any_fast, fast, 1.0))  # slow-down wins, then speed-up
    return np.where(any2 & ~any1, slowest2, np.where(any1 & ~any2, fastest1, np.where(any1 & any2, both, 1.0)))


def combine_paces(paces: list[float], cases: list[int]) -> float:
    """``combine_paces_by_run`` for one run (the networked ground station's tick): the same
    code, not a twin of it."""
    if len(paces) == 0:
        return 1.0
    return float(combine_paces_by_run(paces, cases, np.zeros(len(paces), dtype=np.int64), 1)[0])

"""Collision-avoidance law: mission pace from the obstacle (eq. 22 case 1, section 5.2.2 case 2).

``omega`` measures how hard the obstacle presses on the safety margin; the pace is a C1
smoothing of ``max{1, omega}`` (case 1, speed up to stay ahead) or ``min{1, omega}`` (case 2,
slow down to stay behind). ``rho`` is the cubic smoothstep of the paper, written for both
intervals with the end conditions of the paper (its case-1 typo corrected: ``rho'(1) = 0``).
The resulting raw pace is then bounded and rate limited by eq. 19-20 (``limit_pace``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .law import Bounds
from .vec import FLOATS


class AvoidanceError(ValueError):
    """Invalid avoidance parameters."""


def rho(omega, eta, case, xp=np):
    """C1 blend on ``[1 - eta, 1]`` (case 1) or ``[1, 1 + eta]`` (case 2), 1 at omega = 1, 0 at the far end.

    Case 1: rho(1-eta)=0, rho'(1-eta)=0, rho(1)=1, rho'(1)=0 (paper's example polynomial).
    Case 2: rho(1)=1, rho'(1)=0, rho(1+eta)=0, rho'(1+eta)=0.
    Elementwise: ``omega``, ``eta`` and ``case`` may be arrays (one entry per conflict), or one
    conflict's floats with ``xp = vec.FLOATS``.
    """
    if xp is np:
        omega, case = np.asarray(omega, dtype=float), np.asarray(case)
    x = (omega - 1.0) / eta
    one = case == 1
    x = xp.minimum(xp.maximum(x, xp.where(one, -1.0, 0.0)), xp.where(one, 0.0, 1.0))
    ax = xp.abs(x)
    # products, not powers: numpy's vectorised power and libm's differ in the last bit
    ax2 = ax * ax
    return xp.minimum(xp.maximum(1.0 - 3.0 * ax2 + 2.0 * (ax2 * ax), 0.0), 1.0)  # clipped: rounding at the ends


def rho_derivative(omega, eta: float, case: int):
    """``d rho / d omega`` (zero outside the blend interval)."""
    w = np.asarray(omega, dtype=float)
    x = (w - 1.0) / eta
    inside = (x >= -1.0) & (x <= 0.0) if case == 1 else (x >= 0.0) & (x <= 1.0)
    ax = np.abs(x)
    sign = np.sign(x)
    return np.where(inside, (-6.0 * ax + 6.0 * ax**2) * sign / eta, 0.0)


def omega(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, case, xp=np):
    """``omega(t)`` of eq. 22 (case 1) or of section 5.2.2 (case 2), elementwise (arrays, or one
    conflict's floats with ``xp = vec.FLOATS``)."""
    if xp is np:
        gamma_delta_s, case = np.asarray(gamma_delta_s, dtype=float), np.asarray(case)
    gd, one = gamma_delta_s, case == 1
    # As the paper writes it, case 1: gamma_delta < 0 gives omega < 0 and so the nominal pace (the
    # law asks nothing once the vehicle is behind the obstacle's point; the safe state, not the
    # pace, acts then). gamma_delta = 0, where the formula divides by zero, is taken from below:
    # any omega <= 0 gives the same pace 1. Each entry's own case picks its numerator and
    # denominator before the one division, so no denominator is ever zero (case 1 divides by
    # gamma_delta, made 1 where it is 0; case 2 by gamma_safe - epsilon < 0). A subnormal
    # gamma_delta may still overflow to an infinite omega, which the pace takes as any large one.
    num = xp.where(one, gamma_safe_s + epsilon_s, gd)
    den = xp.where(one, xp.where(gd != 0.0, gd, 1.0), gamma_safe_s - epsilon_s)
    if xp is not np:
        return xp.where(one and gd == 0.0, -1.0, num / den * pace_o)
    with np.errstate(over="ignore"):
        return np.where(one & (gd == 0.0), -1.0, num / den * pace_o)


def avoidance_pace(gamma_delta_s, pace_o, gamma_safe_s: float, epsilon_s: float, eta: float, case: int):
    """Raw mission pace ``gamma_dot_d`` before the eq. 19-20 limits."""
    check_parameters(gamma_safe_s, epsilon_s, eta, case)
    return avoidance_paces(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, eta, case)


def avoidance_paces(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, eta, case, xp=np):
    """``avoidance_pace`` elementwise over conflicts (arrays of cases and parameters, already
    checked): the batched simulator's, entry for entry the same numbers. With ``xp =
    vec.FLOATS``, one conflict's floats (the networked station's), to the same bits."""
    if xp is not np:
        return _avoidance_paces(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, eta, case, xp)
    # every branch is evaluated and one kept: an infinite omega (a subnormal gamma_delta) makes
    # (w - 1) rho = inf * 0 in a branch it never takes (floats do not warn of it)
    with np.errstate(over="ignore", invalid="ignore"):
        return _avoidance_paces(np.asarray(gamma_delta_s, dtype=float), pace_o, gamma_safe_s, epsilon_s, eta,
                                np.asarray(case), xp)


def _avoidance_paces(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, eta, case, xp):
    w = omega(gamma_delta_s, pace_o, gamma_safe_s, epsilon_s, case, xp)
    r = rho(w, eta, case, xp)
    extra1 = xp.where(w < 1.0 - eta, 0.0, xp.where(w <= 1.0, (w - 1.0) * r, w - 1.0))
    extra2 = xp.where(w < 1.0, w - 1.0, xp.where(w <= 1.0 + eta, (w - 1.0) * r, 0.0))
    return 1.0 + xp.where(case == 1, extra1, extra2)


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
    pace, pace_dot = limit_paces(float(prev.pace), float(raw_pace), bounds.pace_dot_max, bounds.pace_ddot_max, dt_s,
                                 FLOATS)
    return PaceState(pace=pace, pace_dot=pace_dot)


def limit_paces(prev_pace, raw_pace, pace_dot_max, pace_ddot_max, dt_s: float, xp=np):
    """``limit_pace`` elementwise (one pace per run of a batch, or one run's floats with ``xp =
    vec.FLOATS``): (pace, pace_dot)."""
    raw = xp.where(xp.isfinite(raw_pace), raw_pace, prev_pace)  # hold: a NaN estimate must not move the mission
    # minimum(maximum(...)) is np.clip to the bit (NaN passes through both), at a fraction of its call cost
    target = xp.minimum(xp.maximum(raw, 1.0 - pace_dot_max), 1.0 + pace_dot_max)
    max_change = pace_ddot_max * dt_s
    change = xp.minimum(xp.maximum(target - prev_pace, -max_change), max_change)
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
    run = np.asarray(run, dtype=np.int64)
    out = []
    for mask, ufunc, empty in zip(_asking(paces, np.asarray(cases)), _REDUCE, _EMPTY):
        if n_runs == 1:  # one run: the same reduction, without the scatter
            sel = paces[mask]
            out += [np.array([ufunc.reduce(sel) if sel.size else empty]), np.array([sel.size > 0])]
        else:
            least = np.full(n_runs, empty)
            ufunc.at(least, run[mask], paces[mask])
            out += [least, np.bincount(run[mask], minlength=n_runs) > 0]
    return _combined(*out, np)


def combine_paces(paces, cases) -> float:
    """``combine_paces_by_run`` for one run, on floats (the networked ground station's tick): its
    groups (``_asking``) and its rule (``_combined``), the same code, entry by entry."""
    # each group's fold starts from its reduction's identity (the empty group's value, unread)
    out = [math.inf, False, -math.inf, False, math.inf, False, -math.inf, False]
    for p, c in zip(paces, cases):
        p = float(p)
        for g, (asks, fold) in enumerate(zip(_asking(p, c), (FLOATS.minimum, FLOATS.maximum) * 2)):
            if asks:
                out[2 * g], out[2 * g + 1] = fold(out[2 * g], p), True
    return float(_combined(*out, FLOATS))


def _asking(paces, cases):
    """The four groups of conflicts that ask for a pace (arrays or one entry's floats): case 2,
    case 1, case 2 slowing, case 1 hurrying."""
    asking = paces != 1.0
    two, one = asking & (cases == 2), asking & (cases == 1)
    return two, one, two & (paces < 1.0), one & (paces > 1.0)


_REDUCE = (np.minimum, np.maximum, np.minimum, np.maximum)
_EMPTY = (np.inf, -np.inf, np.inf, -np.inf)


def _combined(slowest2, any2, fastest1, any1, slow, any_slow, fast, any_fast, xp):
    """The rule on the groups' reductions: one kind asking, its most cautious; both kinds, the
    slow-down, then the speed-up; none, 1."""
    both = xp.where(any_slow, slow, xp.where(any_fast, fast, 1.0))
    return xp.where(any1, xp.where(any2, both, fastest1), xp.where(any2, slowest2, 1.0))

"""Leader-follower time-coordination law (paper eq. 18/21) with the feasibility bounds of eq. 5-6.

Pure functions over numpy arrays: no clock, no I/O. The same step drives one agent (arrays of
length 1) and the whole vectorised simulator (arrays of length N).

Discretisation (zero-order hold on the virtual acceleration, one step of length ``dt``):

    u      = -b (gamma_dot - ref) - a * disagreement            ref = pace (leader) or chi_I
    u      = clip(u, -gamma_ddot_max, +gamma_ddot_max)                          # eq. 6
    gd_new = clip(gamma_dot + u dt, 1 - gamma_dot_max, 1 + gamma_dot_max)       # eq. 5
    u_eff  = (gd_new - gamma_dot) / dt                  # |u_eff| <= gamma_ddot_max still holds
    gamma  = gamma + gamma_dot dt + u_eff dt^2 / 2      # exact for constant u over the step
    chi_I  = chi_I - k * disagreement * dt              # followers only, with anti-wind-up

where ``disagreement_i = sum_{j in N_i} (gamma_i - gamma_j)``.

Anti-wind-up (conditional integration plus clamping): while the follower's command is held
at a bound, the integrator is frozen whenever its update would push ``chi_I`` further in the
direction of that bound, and ``chi_I`` is always clamped to the feasible pace interval
``[1 - gamma_dot_max, 1 + gamma_dot_max]``. The integral then never stores a reference the
vehicle could not fly, so leaving saturation is not followed by an overshoot of the stored
excess. Outside saturation the law is exactly eq. 18.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .vec import FLOATS, row_norms


class CoordinationError(ValueError):
    """Invalid gains, bounds or state passed to the coordination law."""


@dataclass(frozen=True)
class Gains:
    """Coordination gains of eq. 18: ``a`` on gamma disagreement, ``b`` on pace error, ``k`` integral."""

    a: float
    b: float
    k: float

    def __post_init__(self) -> None:
        for name in ("a", "b", "k"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise CoordinationError(f"gain {name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class Bounds:
    """Feasibility bounds: eq. 5-6 for the vehicles, eq. 19-20 for the mission pace."""

    gamma_dot_max: float  # eq. 5: 1 - max <= gamma_dot <= 1 + max, 0 < max < 1
    gamma_ddot_max: float  # eq. 6: |gamma_ddot| <= max
    pace_dot_max: float  # eq. 19: 1 - max <= pace <= 1 + max
    pace_ddot_max: float  # eq. 20: |pace_dot| <= max

    def __post_init__(self) -> None:
        for name in ("gamma_dot_max", "pace_dot_max"):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0.0 < value < 1.0):
                raise CoordinationError(f"bound {name} must lie in (0, 1), got {value!r}")
        for name in ("gamma_ddot_max", "pace_ddot_max"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise CoordinationError(f"bound {name} must be a finite number > 0, got {value!r}")

    @property
    def gamma_dot_low(self) -> float:
        return 1.0 - self.gamma_dot_max

    @property
    def gamma_dot_high(self) -> float:
        return 1.0 + self.gamma_dot_max


@dataclass
class CoordState:
    """Virtual-time state of a set of vehicles (arrays of equal length)."""

    gamma: np.ndarray  # virtual time [s]
    gamma_dot: np.ndarray  # virtual-time rate [s/s]
    chi_i: np.ndarray  # followers' integral term [s/s]; leaders carry the pace they track
    is_leader: np.ndarray  # bool

    @classmethod
    def initial(
        cls,
        is_leader: np.ndarray,
        gamma0: float | np.ndarray = 0.0,
        gamma_dot0: float | np.ndarray = 1.0,
        chi_i0: float | np.ndarray = 1.0,
    ) -> "CoordState":
        """Initial conditions of eq. 18: gamma(0)=0, gamma_dot(0)=1, chi_I(0)=1 unless told otherwise."""
        is_leader = np.asarray(is_leader, dtype=bool)
        n = is_leader.shape[0]
        return cls(
            gamma=np.broadcast_to(np.asarray(gamma0, dtype=float), (n,)).copy(),
            gamma_dot=np.broadcast_to(np.asarray(gamma_dot0, dtype=float), (n,)).copy(),
            chi_i=np.broadcast_to(np.asarray(chi_i0, dtype=float), (n,)).copy(),
            is_leader=is_leader.copy(),
        )

    def copy(self) -> "CoordState":
        return CoordState(self.gamma.copy(), self.gamma_dot.copy(), self.chi_i.copy(), self.is_leader.copy())


@dataclass
class StepResult:
    """State after one step plus what the bounds did to it."""

    state: CoordState
    gamma_ddot: np.ndarray  # acceleration actually applied over the step [s/s^2]
    saturated: np.ndarray  # bool: a bound of eq. 5 or 6 was active


def disagreement(gamma_i: float, neighbour_gammas) -> float:
    """``sum_j (gamma_i - gamma_j)`` over the neighbour gammas an agent currently holds."""
    values = np.fromiter(neighbour_gammas, dtype=float)
    return float(values.size * gamma_i - values.sum())


def step(
    state: CoordState,
    disagreement_s: np.ndarray,
    pace: float | np.ndarray,
    gains: Gains,
    bounds: Bounds,
    dt_s: float,
    anti_windup: bool = True,
) -> StepResult:
    """Advance eq. 18 by ``dt_s`` for every vehicle in ``state``.

    ``disagreement_s[i] = sum_{j in N_i(t)} (gamma_i - gamma_j)`` over the neighbours whose state
    is fresh at this tick (a dropped link simply leaves the sum). ``pace`` is the mission pace
    ``gamma_dot_d`` seen by the leaders; followers ignore it. ``anti_windup=False``: eq. 18 as the
    paper writes it, the integrator never frozen nor clamped (mission field ``law.anti_windup``).
    """
    if not dt_s > 0.0:
        raise CoordinationError(f"dt must be > 0, got {dt_s!r}")
    gamma, gamma_dot, chi, u_eff, saturated = _step(state.gamma, state.gamma_dot, state.chi_i, state.is_leader,
                                                    np.asarray(disagreement_s, dtype=float), pace, gains, bounds,
                                                    dt_s, anti_windup, np)
    return StepResult(state=CoordState(gamma, gamma_dot, chi, state.is_leader), gamma_ddot=u_eff, saturated=saturated)


def step_one(gamma: float, gamma_dot: float, chi_i: float, is_leader: bool, disagreement_s: float, pace: float,
             gains: Gains, bounds: Bounds, dt_s: float, anti_windup: bool = True) -> tuple[float, float, float, float]:
    """``step`` for one vehicle on floats (an agent's tick): the same formula (``vec.FLOATS``),
    so the same bits as its entry of ``step``. Returns ``(gamma, gamma_dot, chi_i, gamma_ddot)``."""
    if not dt_s > 0.0:
        raise CoordinationError(f"dt must be > 0, got {dt_s!r}")
    return _step(gamma, gamma_dot, chi_i, is_leader, disagreement_s, pace, gains, bounds, dt_s, anti_windup, FLOATS)[:4]


def _step(gamma, gamma_dot, chi_i, leader, dis, pace, gains, bounds, dt_s, anti_windup, xp):
    ref = xp.where(leader, pace, chi_i)
    u_cmd = (ref - gamma_dot) * gains.b - gains.a * dis
    u = xp.minimum(xp.maximum(u_cmd, -bounds.gamma_ddot_max), bounds.gamma_ddot_max)
    gd_raw = u * dt_s + gamma_dot
    gd_new = xp.minimum(xp.maximum(gd_raw, bounds.gamma_dot_low), bounds.gamma_dot_high)
    u_eff = (gd_new - gamma_dot) / dt_s
    # Exact double integration of the constant acceleration u_eff over the step.
    gamma_new = gamma + (0.5 * dt_s) * (gamma_dot + gd_new)

    # Saturation direction: +1 while a bound holds the vehicle below what the law asks, -1 above
    # (the acceleration bound and the rate bound always push the same way when both act).
    sat_dir = xp.sign(xp.sign(u_cmd - u) + xp.sign(gd_raw - gd_new))
    saturated = sat_dir != 0.0
    chi_rate = dis * (-gains.k)
    chi_new = chi_rate * dt_s + chi_i
    if anti_windup:
        # Freeze the integrator when it would drive the reference further into the active bound.
        wind_up = saturated & (xp.sign(chi_rate) == sat_dir)
        chi_new = xp.where(wind_up, chi_i, chi_new)
        chi_new = xp.minimum(xp.maximum(chi_new, bounds.gamma_dot_low), bounds.gamma_dot_high)
    chi_new = xp.where(leader, ref, chi_new)
    return gamma_new, gd_new, chi_new, u_eff, saturated


def hold_steps(gamma: np.ndarray, gamma_dot: np.ndarray, holding: np.ndarray, gamma_ddot_max, gamma_dot_low,
               dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A tick of the safe state, or of the ramp out of it, instead of eq. 18 (docs/law.md, safe
    state), elementwise: holding, ``gamma_dot`` is 0 (the target stops where it is and the
    vehicle brakes to it); resuming, it rises at ``gamma_ddot_max`` to the slowest nominal rate
    ``gamma_dot_low``, where the law takes over again. Returns ``(gamma, gamma_dot, gamma_ddot,
    still_resuming)``."""
    holding = np.asarray(holding, dtype=bool)
    new_gd = np.where(holding, 0.0, np.minimum(gamma_dot + gamma_ddot_max * dt_s, gamma_dot_low))
    gamma_new = gamma + 0.5 * (gamma_dot + new_gd) * dt_s
    return gamma_new, new_gd, (new_gd - gamma_dot) / dt_s, ~holding & (new_gd < gamma_dot_low)


def braking_points_enu_m(pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, max_accel_mps2) -> np.ndarray:
    """Where each vehicle comes to rest braking at its limit from ``pos`` at ``vel`` (rows): the
    point a vehicle that begins to hold stops at (one behind it would turn a rover round)."""
    pos = np.asarray(pos_enu_m, dtype=float)
    vel = np.asarray(vel_enu_mps, dtype=float)
    speed = row_norms(vel)
    amax = np.broadcast_to(np.asarray(max_accel_mps2, dtype=float), speed.shape)
    ok = np.isfinite(amax) & (amax > 0) & (speed > 0)
    braking_s = np.where(ok, speed / (2.0 * np.where(ok, amax, 1.0)), 0.0)
    return pos + vel * braking_s[:, None]


@dataclass(frozen=True)
class TrackingTerm:
    """Remark 4's tracking-error term in the mission pace (docs/law.md): the pace drops by
    ``gain_per_m`` for every metre the worst vehicle lags its target along its path beyond
    ``deadband_m``; gain 0 turns it off."""

    gain_per_m: float = 0.5
    deadband_m: float = 0.25
    delta_mps: float = 0.05  # keeps the normalisation finite where a path stands still

    @property
    def on(self) -> bool:
        return self.gain_per_m > 0.0


def along_path_lag_m(tangent_enu: np.ndarray, tracking_error_enu_m: np.ndarray, delta_mps: float) -> np.ndarray:
    """``(p_i'(gamma_i) . x_TT,i) / (|p_i'(gamma_i)| + delta)`` per vehicle, with ``x_TT = p_i(gamma_i)
    - p_hat_i`` (eq. 4): positive while the vehicle is behind its target along its path [m]."""
    tangent = np.asarray(tangent_enu, dtype=float)
    along = np.einsum("ij,ij->i", tangent, np.asarray(tracking_error_enu_m, dtype=float))
    return along / (row_norms(tangent) + delta_mps)


def pace_reductions(worst_lag_m, on, gain_per_m, deadband_m, xp=np) -> np.ndarray:
    """``gain * dz(worst lag)`` per run: how much the worst lag beyond the dead zone takes off the
    mission pace (a vehicle ahead of its target never speeds the fleet up; ``-inf``: no lag
    known). 0 where every vehicle is in the dead zone, and the pace law is then the paper's to
    the bit. One run's floats with ``xp = vec.FLOATS``."""
    if xp is np:
        worst_lag_m, on, gain_per_m = np.asarray(worst_lag_m, dtype=float), np.asarray(on), np.asarray(gain_per_m)
    beyond = worst_lag_m - deadband_m
    return xp.where(on & (beyond > 0.0), gain_per_m * beyond, 0.0)


def pace_reduction(lag_m, term: TrackingTerm) -> float:
    """``pace_reductions`` for one run (the networked ground station's), from each vehicle's lag."""
    if not term.on or lag_m is None:
        return 0.0
    worst = max((x for x in np.asarray(lag_m, dtype=float).tolist() if math.isfinite(x)), default=-math.inf)
    return pace_reductions(worst, True, term.gain_per_m, term.deadband_m, FLOATS)


def coordination_error_s(gamma: np.ndarray) -> float:
    """``max_ij |gamma_i - gamma_j|`` for one instant."""
    return float(np.max(gamma) - np.min(gamma)) if gamma.size else 0.0

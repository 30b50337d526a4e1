"""Gains from the graph: the closed loop of eq. 21 on the nominal graph, its eigenvalues, and a
search for ``a, b, k`` that make it converge fast, robustly and without taking the pace from
the leaders (docs/law.md, "Gains that scale").

Pure: numpy and scipy only, no I/O.

The loop, in the errors from the leaders' reference ``r(t) = int pace`` (``xi = gamma - r``,
``z = gamma_dot - pace``, ``zeta = chi_I - pace``, pace constant):

    xi'    = z
    z'     = -b z + b C zeta - a L xi           (leaders: zeta = 0)
    zeta'  = -k C^T L xi                        (followers only)

It has exactly one zero eigenvalue when the graph is connected (the common offset ``xi = c 1``:
no vehicle knows absolute time, so nobody corrects it); every other eigenvalue is a
coordination mode and must lie in the left half plane.

Two facts fix the shape of good gains (both derived in docs/law.md):

- **Routh-Hurwitz**: a follower-only mode of Laplacian eigenvalue ``l`` has the characteristic
  polynomial ``s^3 + b s^2 + a l s + b k l``: it is stable iff ``a > k``, whatever the graph.
  A symmetric, fault-free run never excites those modes; any loss does.
- **The pace the followers lose**: after a pace step ``D`` the fleet's virtual time ends
  ``pace_lag_s * D`` behind ``int pace``, with ``pace_lag_s = (1 + (N_F / N_L) (a / k)) / b``
  (a conserved sum of eq. 21). Many followers with a large ``a / k`` leave the leader no
  authority: it is dragged along and the avoidance cannot make the shift it asks for.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import law
from .avoidance import PaceState, limit_pace
from .graph import laplacian
from .law import Bounds, Gains

# The search's constraints (docs/law.md). PACE_LAG_MAX_S: the three-robot paper mission runs at
# 4.67 s; STIFFNESS_MAX: |lambda| dt, so the discrete step stays close to eq. 21.
PACE_LAG_MAX_S = 5.0
STIFFNESS_MAX = 0.3
ROBUST_SCALE = 0.5  # every link at half weight: loss, dropped neighbours, switching
ROBUST_RATE_FRACTION = 0.4  # ... keeps at least this fraction of the nominal decay rate
DAMPING_MIN = 0.05
TRIALS = 8  # the fastest linear candidates flown through the real law (bounds, loss) before one is chosen
TRIAL_LOSS = 0.2  # Bernoulli loss on every link in the trial
TRIAL_DELAY_S = 0.1  # ... and this delay at least (the mission's own, where it declares a longer one)
PACE_LAG_FALLBACK = 3.0  # no gains meet the pace lag: the candidates within this factor of the least
TRIAL_SETTLE_MAX_S = 300.0  # a slow graph's trial runs for up to 4 linear settling times, capped here
TRIAL_HOLD_S = 20.0  # the trial's manoeuvre: the pace at its lower bound for this long
TRIAL_SETTLE_S = 40.0  # ... then this long at pace 1, where the error must fall below
SETTLED_S = 1e-2  # ... this, and no step may be saturated in the last
QUIET_S = 10.0  # ... this many seconds


class TuningError(ValueError):
    """No gains meet the constraints on this graph, or the graph is not connected."""


@dataclass(frozen=True)
class LoopAnalysis:
    """The linear closed loop of eq. 21 on one graph, for one set of gains."""

    eigenvalues: np.ndarray  # the coordination modes (the common-offset zero removed), complex
    decay_rate: float  # -max Re over the modes [1/s]: errors shrink like exp(-decay_rate t)
    damping: float  # min over the modes of -Re / |lambda|
    pace_lag_s: float  # virtual time lost per unit pace step (closed form, see the module)
    stiffness: float  # max |lambda| dt

    @property
    def stable(self) -> bool:
        return self.decay_rate > 0.0

    @property
    def settle_s(self) -> float:
        """Time for the slowest mode to fall by 100x (ln 100 / rate)."""
        return float(np.log(100.0) / self.decay_rate) if self.stable else float("inf")


@dataclass(frozen=True)
class Tuned:
    gains: Gains
    nominal: LoopAnalysis
    robust: LoopAnalysis  # with every link at ROBUST_SCALE
    candidates: int  # gain sets tried
    trial: "Trial"
    constraints: dict = field(default_factory=dict)

    @property
    def pace_lag_ok(self) -> bool:
        """False: no gains on this graph keep the leaders' authority; these converge, the avoidance
        may come too late (``check`` says so)."""
        return self.nominal.pace_lag_s <= self.constraints["pace_lag_max_s"]


def closed_loop_matrix(n: int, edges, leaders, gains: Gains, link_scale: float = 1.0) -> np.ndarray:
    """``A`` of ``x' = A x``, ``x = [xi (n), z (n), zeta (followers)]``, see the module."""
    L = laplacian(n, list(edges)) * link_scale
    leader = np.zeros(n, dtype=bool)
    leader[list(leaders)] = True
    fol = np.flatnonzero(~leader)
    nf = fol.size
    C = np.zeros((n, nf))
    C[fol, np.arange(nf)] = 1.0
    A = np.zeros((2 * n + nf, 2 * n + nf))
    A[:n, n:2 * n] = np.eye(n)
    A[n:2 * n, :n] = -gains.a * L
    A[n:2 * n, n:2 * n] = -gains.b * np.eye(n)
    A[n:2 * n, 2 * n:] = gains.b * C
    A[2 * n:, :n] = -gains.k * (C.T @ L)
    return A


def pace_lag_s(gains: Gains, n_followers: int, n_leaders: int) -> float:
    """``(1 + (N_F / N_L) (a / k)) / b``: see the module docstring and docs/law.md."""
    return (1.0 + (n_followers / n_leaders) * (gains.a / gains.k)) / gains.b


def analyse_loop(n: int, edges, leaders, gains: Gains, dt_s: float, link_scale: float = 1.0) -> LoopAnalysis:
    import scipy.linalg as sla  # here: a mission with numeric gains loads without scipy

    if n < 2:
        raise TuningError("a loop needs at least two vehicles")
    A = closed_loop_matrix(n, edges, leaders, gains, link_scale)
    ev = sla.eigvals(A)
    i0 = int(np.argmin(np.abs(ev)))  # the common offset
    modes = np.delete(ev, i0)
    mag = np.abs(modes)
    n_l = len(set(leaders))
    return LoopAnalysis(
        eigenvalues=modes,
        decay_rate=float(-modes.real.max()),
        damping=float(np.min(-modes.real / np.where(mag > 0, mag, 1.0))),
        pace_lag_s=pace_lag_s(gains, n - n_l, n_l),
        stiffness=float(mag.max() * dt_s),
    )


def _connected(n: int, edges) -> bool:
    return n == 1 or float(np.linalg.eigvalsh(laplacian(n, list(edges)))[1]) > 1e-9


@dataclass(frozen=True)
class Trial:
    """The real law (eq. 18 with the bounds of eq. 5-6 and the anti-wind-up) on the graph, with a
    pace manoeuvre, lossy links and a perturbed start: what the linear loop cannot show."""

    settle_s: float  # after the manoeuvre, when the coordination error last exceeded SETTLED_S
    final_error_s: float
    late_saturated_steps: int  # saturated vehicle-steps in the last QUIET_S
    peak_error_s: float

    @property
    def ok(self) -> bool:
        return self.final_error_s < SETTLED_S and self.late_saturated_steps == 0


def trial(n: int, edges, leaders, gains: Gains, bounds: Bounds, dt_s: float, *, loss: float = TRIAL_LOSS,
          delay_s: float = TRIAL_DELAY_S, freshness_s: float = 0.5, seed: int = 0,
          settle_s: float = TRIAL_SETTLE_S) -> Trial:
    """Fly ``gains`` through a standard manoeuvre: 2 s at pace 1, ``TRIAL_HOLD_S`` at the slowest
    pace eq. 19 allows (reached at eq. 20's rate), then ``TRIAL_SETTLE_S`` back at 1, every link
    losing ``loss`` of its messages and delivering the rest ``delay_s`` late (held copies
    extrapolated by their age, as the runners' delay compensation does), gammas starting up to
    50 ms apart."""
    rng = np.random.default_rng(seed)
    d_ticks = int(round(delay_s / dt_s))
    is_leader = np.zeros(n, dtype=bool)
    is_leader[list(leaders)] = True
    src = np.array([i for i, j in edges] + [j for i, j in edges], dtype=int)
    dst = np.array([j for i, j in edges] + [i for i, j in edges], dtype=int)
    state = law.CoordState.initial(is_leader, gamma0=rng.uniform(-0.05, 0.05, n))
    held_g, held_gd = state.gamma[src].copy(), state.gamma_dot[src].copy()
    held_t = np.zeros(src.size)
    sent = [(state.gamma.copy(), state.gamma_dot.copy())] * (d_ticks + 1)  # what left d_ticks ago arrives now
    pace = PaceState(1.0, 0.0)
    t_end_manoeuvre = 2.0 + TRIAL_HOLD_S
    steps = int(round((t_end_manoeuvre + settle_s) / dt_s))
    quiet_from = steps - int(round(QUIET_S / dt_s))
    last_unsettled, late_sat, peak = 0.0, 0, 0.0
    for k in range(steps):
        t = k * dt_s
        sent = sent[1:] + [(state.gamma.copy(), state.gamma_dot.copy())]
        g_sent, gd_sent = sent[0]
        got = rng.random(src.size) >= loss
        held_g = np.where(got, g_sent[src], held_g)
        held_gd = np.where(got, gd_sent[src], held_gd)
        held_t = np.where(got, t - d_ticks * dt_s, held_t)
        fresh = (t - held_t) <= freshness_s
        value = held_g + held_gd * (t - held_t)
        dis = np.bincount(dst, weights=np.where(fresh, state.gamma[dst] - value, 0.0), minlength=n)
        target = 1.0 - bounds.pace_dot_max if 2.0 <= t < t_end_manoeuvre else 1.0
        pace = limit_pace(pace, target, bounds, dt_s)
        res = law.step(state, dis, pace.pace, gains, bounds, dt_s)
        state = res.state
        err = float(state.gamma.max() - state.gamma.min())
        peak = max(peak, err)
        if t >= t_end_manoeuvre and err >= SETTLED_S:
            last_unsettled = t - t_end_manoeuvre
        if k >= quiet_from:
            late_sat += int(np.count_nonzero(res.saturated))
    return Trial(last_unsettled, err, late_sat, peak)


def tune(n: int, edges, leaders, bounds: Bounds, dt_s: float, *, pace_lag_max_s: float = PACE_LAG_MAX_S,
         freshness_s: float = 0.5, delay_s: float = TRIAL_DELAY_S) -> Tuned:
    """The gains that settle fastest in ``trial`` among the ``TRIALS`` fastest of the linear loop
    that keep the leaders' authority (``pace_lag_s <= pace_lag_max_s``), the discrete step close
    to eq. 21 (``STIFFNESS_MAX``), every mode damped (``DAMPING_MIN``) and, with every link at
    half weight, most of the decay rate (``ROBUST_*``).

    The grid: ``b`` up to the stiffness limit, ``a / b`` and ``a / k`` (docs/law.md).
    """
    edges = list(edges)
    leaders = sorted(set(leaders))
    if not leaders:
        raise TuningError("the graph has no leader")
    if not _connected(n, edges):
        raise TuningError("the graph is not connected: no gains make it converge")
    b_max = STIFFNESS_MAX / dt_s
    linear = []
    tried = 0
    for b in np.geomspace(0.5, b_max, 9):
        for a_over_k in (0.25, 0.5, 1.0, 1.5, 2.0, 3.0):
            for a_over_b in np.geomspace(0.02, 4.0, 12):
                gains = Gains(float(a_over_b * b), float(b), float(a_over_b * b / a_over_k))
                tried += 1
                nominal = analyse_loop(n, edges, leaders, gains, dt_s)
                if not (nominal.stable and nominal.damping >= DAMPING_MIN and nominal.stiffness <= STIFFNESS_MAX):
                    continue
                robust = analyse_loop(n, edges, leaders, gains, dt_s, ROBUST_SCALE)
                if robust.decay_rate < ROBUST_RATE_FRACTION * nominal.decay_rate:
                    continue
                linear.append((gains, nominal, robust))
    if not linear:
        raise TuningError(f"no gains on the grid make the loop of eq. 21 converge on this graph at dt = {dt_s:g} s")
    lag_ok = [c for c in linear if c[1].pace_lag_s <= pace_lag_max_s]
    if not lag_ok:
        # the graph cannot give the leaders their authority back (too many followers per leader
        # for its links): converge anyway, as close to it as the graph allows, and say so
        least = min(c[1].pace_lag_s for c in linear)
        lag_ok = [c for c in linear if c[1].pace_lag_s <= PACE_LAG_FALLBACK * least]
    linear = sorted(lag_ok, key=lambda c: -c[1].decay_rate)
    flown = []
    for gains, nominal, robust in linear[:TRIALS]:
        settle = min(max(TRIAL_SETTLE_S, 4.0 * nominal.settle_s), TRIAL_SETTLE_MAX_S)
        result = trial(n, edges, leaders, gains, bounds, dt_s, freshness_s=freshness_s, delay_s=delay_s,
                       settle_s=settle)
        flown.append((not result.ok, result.settle_s, -nominal.decay_rate, gains, nominal, robust, result))
    flown.sort(key=lambda c: c[:3])
    failed, _, _, gains, nominal, robust, result = flown[0]
    if failed:
        raise TuningError(
            f"none of the {len(flown)} fastest gain sets settles below {SETTLED_S:g} s without saturating in "
            f"the trial (best: final error {result.final_error_s:.3g} s, {result.late_saturated_steps} saturated "
            "steps); add leaders or links")
    return Tuned(gains, nominal, robust, tried, result, {
        "pace_lag_max_s": pace_lag_max_s, "stiffness_max": STIFFNESS_MAX, "damping_min": DAMPING_MIN,
        "robust_link_scale": ROBUST_SCALE, "robust_rate_fraction": ROBUST_RATE_FRACTION,
        "trial_loss": TRIAL_LOSS, "trial_delay_s": delay_s})

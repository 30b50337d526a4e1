"""Communication graph tools: topologies, Laplacian, the matrix Q of eq. 9, the PE-like condition
of eq. 10 and the convergence-rate bound of Theorem 1."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class GraphError(ValueError):
    """A topology that cannot be built or used."""


TOPOLOGIES = ("all_to_all", "ring", "line", "star", "random")
# The PE-like condition of eq. 10 is measured from the links actually up for fleets up to this
# size (its schedule is O(N^2) per bin), in bins of this many seconds.
PE_MAX_N = 40
PE_BIN_S = 0.1


def topology_edges(name: str, ids: list[str], *, hub: str | None = None, p: float = 0.3, seed: int = 0):
    """Undirected edges ``(i, j)`` (indices, i < j) of a named topology over ``ids``."""
    n = len(ids)
    if n < 2:
        return []
    if name == "all_to_all":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if name == "line":
        return [(i, i + 1) for i in range(n - 1)]
    if name == "ring":
        edges = [(i, i + 1) for i in range(n - 1)]
        if n > 2:
            edges.append((0, n - 1))
        return edges
    if name == "star":
        c = ids.index(hub) if hub is not None else 0
        return sorted((min(c, j), max(c, j)) for j in range(n) if j != c)
    if name == "random":
        # Erdos-Renyi on top of a random spanning path, so the graph is connected.
        rng = np.random.default_rng(seed)
        perm = rng.permutation(n)
        edges = {tuple(sorted((int(perm[i]), int(perm[i + 1])))) for i in range(n - 1)}
        extra = max(0, int(round(p * n * (n - 1) / 2)) - len(edges))
        if n <= 2000:
            iu, ju = np.triu_indices(n, 1)
            mask = rng.random(iu.size) < p
            edges |= {(int(i), int(j)) for i, j in zip(iu[mask], ju[mask])}
        else:  # sample edge endpoints directly instead of the n^2 pair list
            a = rng.integers(0, n, size=extra)
            b = rng.integers(0, n, size=extra)
            edges |= {(int(min(i, j)), int(max(i, j))) for i, j in zip(a, b) if i != j}
        return sorted(edges)
    raise GraphError(f"unknown topology {name!r}; choose one of {', '.join(TOPOLOGIES)}")


def laplacian(n: int, edges, weights=None) -> np.ndarray:
    """Dense Laplacian ``L = D - A`` of an undirected weighted graph."""
    L = np.zeros((n, n))
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=float)
    for (i, j), wij in zip(edges, w):
        L[i, j] -= wij
        L[j, i] -= wij
        L[i, i] += wij
        L[j, j] += wij
    return L


def directed_laplacian(n: int, src: np.ndarray, dst: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Laplacian of the links that are up, symmetrised: each direction counts one half.

    Eq. 10 is stated for bidirectional links; a one-way loss is half a link.
    """
    return laplacians_from_counts(n, src, dst, np.asarray(up, dtype=float)[None, :])[0]


def q_matrix(n: int) -> np.ndarray:
    """A matrix Q of eq. 9: ``Q 1 = 0``, ``Q Q^T = I_{n-1}``, ``Q^T Q = I - 11^T / n``.

    The rows are an orthonormal basis of the complement of ``1_n`` (Helmert construction).
    """
    if n < 2:
        raise GraphError("Q needs at least two vehicles")
    Q = np.zeros((n - 1, n))
    for k in range(1, n):
        Q[k - 1, :k] = 1.0
        Q[k - 1, k] = -float(k)
        Q[k - 1] /= np.sqrt(k * (k + 1))
    return Q


def pe_mu(laplacians: np.ndarray, dt_s: float, window_s: float) -> float:
    """Eq. 10 measured: ``min_t lambda_min( integral_t^{t+T} Q L(tau) Q^T dtau )``.

    ``laplacians`` is a (steps, n, n) schedule sampled every ``dt_s``. The integral over each
    window is a running sum; the result is the worst window. > 0 means the graph is connected
    in the integral sense over windows of ``window_s``.
    """
    steps, n, _ = laplacians.shape
    w = max(1, int(round(window_s / dt_s)))
    if steps < w:
        raise GraphError(f"the schedule ({steps * dt_s:.2f} s) is shorter than the window T = {window_s} s")
    Q = q_matrix(n)
    lbar = np.einsum("ij,tjk,lk->til", Q, laplacians, Q) * dt_s
    csum = np.concatenate([np.zeros((1, n - 1, n - 1)), np.cumsum(lbar, axis=0)])
    windows = csum[w:] - csum[:-w]
    # Stride through the windows: consecutive ones overlap almost entirely.
    stride = max(1, w // 4)
    eig = np.linalg.eigvalsh(windows[::stride])
    return float(eig[:, 0].min())


def laplacians_from_counts(n: int, src: np.ndarray, dst: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``directed_laplacian`` of each row of ``counts`` (how many ticks each link was up, one row per
    bin, or 0/1 for one tick): the sum of the bin's per-tick Laplacians, exactly (the entries are
    halves of integers)."""
    counts = np.asarray(counts, dtype=float)
    out = np.zeros((counts.shape[0], n, n))
    w = 0.5 * counts
    every = slice(None)
    np.add.at(out, (every, dst, src), -w)
    np.add.at(out, (every, src, dst), -w)
    np.add.at(out, (every, dst, dst), w)
    np.add.at(out, (every, src, src), w)
    return out


class LinkSchedule:
    """The links that were actually up, averaged over bins of ``bin_s``, for eq. 10's ``mu``.

    It keeps per bin how many ticks each link was up. The batched simulator keeps one over the
    links of all its runs and takes each run's with ``links``."""

    def __init__(self, n: int, src: np.ndarray, dst: np.ndarray, dt_s: float, bin_s: float = 0.1):
        self.n, self.src, self.dst, self.dt_s, self.bin_s = n, src, dst, dt_s, bin_s
        self.per_bin = max(1, int(round(bin_s / dt_s)))
        self._dtype = np.uint16 if self.per_bin <= np.iinfo(np.uint16).max else np.int64  # a bin's counts, compact
        self.bins: list[np.ndarray] = []  # per bin, ticks up per link
        self._acc = np.zeros(len(src), dtype=np.int64)
        self._count = 0

    def add(self, up: np.ndarray) -> None:
        """One control tick: ``up[e]`` says whether directed link ``src[e] -> dst[e]`` was fresh."""
        self._acc += up
        self._count += 1
        if self._count == self.per_bin:
            self.bins.append(self._acc.astype(self._dtype))
            self._acc[:] = 0
            self._count = 0

    def links(self, first: int, end: int, first_vehicle: int, n: int) -> "LinkSchedule":
        """The schedule of links ``first:end`` alone, among vehicles ``first_vehicle`` to
        ``first_vehicle + n`` (one run of a batch), renumbered from 0."""
        out = LinkSchedule(n, self.src[first:end] - first_vehicle, self.dst[first:end] - first_vehicle, self.dt_s,
                           self.bin_s)
        out.bins = [b[first:end] for b in self.bins]
        return out

    def mu(self, window_s: float) -> float | None:
        """Eq. 10's ``mu`` for windows of ``window_s``, or None if the schedule is shorter."""
        if len(self.bins) * self.bin_s < window_s:
            return None
        laplacians = laplacians_from_counts(self.n, self.src, self.dst, np.array(self.bins)) / self.per_bin
        return pe_mu(laplacians, self.bin_s, window_s)


def theorem1_rate_bound(a: float, b: float, n: int, n_leaders: int, mu: float, window_s: float) -> float:
    """Theorem 1: ``lambda_TC < (N_L / N) (1 / 4b) mu / (T (1 + (a/b) N T)^2)``."""
    return (n_leaders / n) * (1.0 / (4.0 * b)) * mu / (window_s * (1.0 + (a / b) * n * window_s) ** 2)


@dataclass(frozen=True)
class Theorem1Check:
    gamma_lambda_bar: float  # (a/b) N mu / (T (1 + (a/b) N T)^2), appendix A
    rate_bound: float  # lambda_TC bound of Theorem 1
    pace_bound_ok: bool  # eq. 24: pace_dot_max < gamma_dot_max
    gains_as_in_proof: bool  # a = b / N and k <= gamma_lambda_bar / 4, the choice of appendix A
    kappa1: float
    kappa2: float
    eq25_ok: bool  # eq. 25 with the kappas of (A11)-(A12) and x_TC(0)
    x_tc0_norm: float


def theorem1_check(
    a: float, b: float, k: float, n: int, n_leaders: int, mu: float, window_s: float,
    gamma_dot_max: float, gamma_ddot_max: float, pace_dot_max: float, pace_ddot_max: float,
    x_tc0_norm: float = 0.0,
) -> Theorem1Check:
    """Evaluate the sufficient conditions of Theorem 1 with the constants of appendix A.

    The constants are conservative (Lyapunov bounds), so "not satisfied" is common for gains
    that work well in practice; the check says whether the guarantee applies, not whether the
    mission will work.
    """
    glb = (a / b) * n * mu / (window_s * (1.0 + (a / b) * n * window_s) ** 2)
    rate = theorem1_rate_bound(a, b, n, n_leaders, mu, window_s)
    c3 = k / a
    c1 = c3 / (2 * n)
    c2 = c3 / (2 * glb) if glb > 0 else np.inf
    beta = 2 * c3 / glb if glb > 0 else np.inf
    Q = q_matrix(n) if n >= 2 else np.zeros((0, n))
    nf = n - n_leaders
    C = np.vstack([np.zeros((n_leaders, nf)), np.eye(nf)])
    S = np.block([
        [b * np.eye(n - 1), Q, np.zeros((n - 1, nf))],
        [np.zeros((n, n - 1)), np.eye(n), np.zeros((n, nf))],
        [-(k / a) * C.T @ Q.T, np.zeros((nf, n)), np.eye(nf)],
    ])
    s_norm = np.linalg.norm(S, 2)
    s_inv_norm = np.linalg.norm(np.linalg.inv(S), 2)
    ratio = np.sqrt(max(c2, beta / 2, (a / k) ** 2 * n / n_leaders) / min(c1, beta / 2, (a / k) ** 2))
    low = min(c1, beta / 2, (a / k) ** 2)
    eta_tc = beta * np.sqrt(n) + 2 * (a / k) ** 2 * np.sqrt(nf) * n_leaders / n
    kappa1 = float(s_inv_norm * ratio * s_norm)
    kappa2 = float(s_inv_norm * np.sqrt(ratio**2 * eta_tc / (2 * glb * low))) if glb > 0 else np.inf
    lhs = max(x_tc0_norm, pace_ddot_max)
    rhs = min((gamma_dot_max - pace_dot_max) / (kappa1 + kappa2), gamma_ddot_max / (3 * b * kappa1 + 3 * b * kappa2 + 1))
    return Theorem1Check(
        gamma_lambda_bar=float(glb),
        rate_bound=float(rate),
        pace_bound_ok=pace_dot_max < gamma_dot_max,
        gains_as_in_proof=bool(np.isclose(a, b / n) and k <= glb / 4 + 1e-12),
        kappa1=kappa1,
        kappa2=kappa2,
        eq25_ok=bool(lhs < rhs),
        x_tc0_norm=float(x_tc0_norm),
    )


@dataclass(frozen=True)
class Theorem2Check:
    case: int
    pace_o_max_allowed: float  # largest obstacle pace deviation the theorem tolerates
    epsilon_ok: bool  # epsilon <= |gamma_safe| * gamma_dot_max
    eta_bar: float  # (A17)
    eq27_ok: bool


def theorem2_check(
    case: int, gamma_safe_s: float, epsilon_s: float, eta: float, pace_o_dev_max: float,
    gamma_dot_max: float, gamma_ddot_max: float, pace_ddot_max: float,
) -> Theorem2Check:
    """The conditions of Theorem 2 that do not involve kappa (obstacle bound, epsilon, eq. 27).

    Case 2 uses the mirror of case 1 (Remark 7): with ``g = |gamma_safe|`` the slowest pace the
    law can ask is ``g / (g + epsilon) (1 - pace_o_dev)``, which must stay above
    ``1 - gamma_dot_max``.
    """
    from .avoidance import rho, rho_derivative

    g = abs(gamma_safe_s)
    if case == 1:
        allowed = g / (g + epsilon_s) * (1 + gamma_dot_max - (g + epsilon_s) / g)
        w = np.linspace(1 - eta, 1, 201)
    else:
        allowed = 1.0 - (1.0 - gamma_dot_max) * (g + epsilon_s) / g
        w = np.linspace(1, 1 + eta, 201)
    r, dr = rho(w, eta, case), rho_derivative(w, eta, case)
    eta_bar = float(max(1.0, np.max(np.abs(r - dr + w * dr))))
    c = eta_bar * pace_ddot_max * (1 + pace_o_dev_max) / gamma_ddot_max
    eq27 = g**2 - c * g - c * epsilon_s > 0
    return Theorem2Check(
        case=case,
        pace_o_max_allowed=float(allowed),
        epsilon_ok=bool(epsilon_s <= g * gamma_dot_max),
        eta_bar=eta_bar,
        eq27_ok=bool(eq27),
    )

"""Seeded link fault model, per directed link: loss (Bernoulli or Gilbert-Elliott), delay with
jitter, link-down windows and partitions over mission time.

The model is pure given its random generator: the single-process simulator samples every link
each tick, an agent samples its incoming links; both use this class, so both runners see the
same fault semantics. Randomness comes only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LossSpec:
    """``bernoulli``: drop with probability ``p``. ``gilbert_elliott``: a two-state Markov chain
    per link, stepped once per message, dropping with ``loss_good`` / ``loss_bad`` in each state."""

    model: str = "none"  # none | bernoulli | gilbert_elliott
    p: float = 0.0
    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    @property
    def active(self) -> bool:
        if self.model == "bernoulli":
            return self.p > 0
        return self.model == "gilbert_elliott"

    def mean_loss(self) -> float:
        if self.model == "bernoulli":
            return self.p
        if self.model == "gilbert_elliott":
            denom = self.p_good_to_bad + self.p_bad_to_good
            pi_bad = self.p_good_to_bad / denom if denom > 0 else 0.0
            return pi_bad * self.loss_bad + (1 - pi_bad) * self.loss_good
        return 0.0


@dataclass(frozen=True)
class DelaySpec:
    """Delivery delay ``mean_s + U(-jitter_s, +jitter_s)``, never below zero."""

    mean_s: float = 0.0
    jitter_s: float = 0.0


@dataclass(frozen=True)
class LinkFault:
    loss: LossSpec = LossSpec()
    delay: DelaySpec = DelaySpec()


@dataclass(frozen=True)
class DownWindow:
    """Directed link ``src -> dst`` down over ``[start_s, end_s)``; ``None`` matches any vehicle."""

    start_s: float
    end_s: float
    src: str | None = None
    dst: str | None = None
    both_ways: bool = True


@dataclass(frozen=True)
class Partition:
    """Over ``[start_s, end_s)`` links between different groups are cut. Vehicles in no group
    form one more group together."""

    start_s: float
    end_s: float
    groups: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class FaultSpec:
    default: LinkFault = LinkFault()
    per_link: dict = field(default_factory=dict)  # (src, dst) -> LinkFault
    down: tuple[DownWindow, ...] = ()
    partitions: tuple[Partition, ...] = ()

    def link(self, src: str, dst: str) -> LinkFault:
        return self.per_link.get((src, dst), self.default)

    @property
    def any(self) -> bool:
        faults = [self.default, *self.per_link.values()]
        return bool(self.down or self.partitions or any(f.loss.active or f.delay.mean_s > 0 or f.delay.jitter_s > 0 for f in faults))


class LinkFaultModel:
    """Fault state of a set of directed links (``src[e] -> dst[e]``, vehicle ids)."""

    def __init__(self, src_ids: list[str], dst_ids: list[str], spec: FaultSpec, rng: np.random.Generator):
        self.src_ids, self.dst_ids = list(src_ids), list(dst_ids)
        self.spec, self.rng = spec, rng
        n = len(self.src_ids)
        self.n_links = n
        faults = [spec.link(s, d) for s, d in zip(self.src_ids, self.dst_ids)]
        model = np.array([f.loss.model for f in faults]) if n else np.array([], dtype=str)
        self._bern = model == "bernoulli"
        self._ge = model == "gilbert_elliott"
        self._p = np.array([f.loss.p for f in faults])
        self._g2b = np.array([f.loss.p_good_to_bad for f in faults])
        self._b2g = np.array([f.loss.p_bad_to_good for f in faults])
        self._lg = np.array([f.loss.loss_good for f in faults])
        self._lb = np.array([f.loss.loss_bad for f in faults])
        self._bad = np.zeros(n, dtype=bool)  # Gilbert-Elliott state per link
        self._delay = np.array([f.delay.mean_s for f in faults])
        self._jitter = np.array([f.delay.jitter_s for f in faults])
        self.has_loss = bool(np.any(self._bern & (self._p > 0)) or np.any(self._ge))
        self.has_jitter = bool(np.any(self._jitter > 0))
        self.has_delay = bool(np.any(self._delay > 0) or self.has_jitter)
        self.max_delay_s = float(np.max(self._delay + self._jitter)) if n else 0.0
        self._windows = [(w.start_s, w.end_s, self._window_mask(w)) for w in spec.down]
        self._windows += [(p.start_s, p.end_s, self._partition_mask(p)) for p in spec.partitions]

    def _window_mask(self, w: DownWindow) -> np.ndarray:
        src, dst = np.array(self.src_ids, dtype=object), np.array(self.dst_ids, dtype=object)

        def match(a, b):
            return (np.ones(self.n_links, bool) if w.src is None else a == w.src) & (
                np.ones(self.n_links, bool) if w.dst is None else b == w.dst
            )

        mask = match(src, dst)
        if w.both_ways:
            mask |= match(dst, src)
        return mask

    def _partition_mask(self, p: Partition) -> np.ndarray:
        group_of = {vid: gi for gi, grp in enumerate(p.groups) for vid in grp}
        rest = len(p.groups)
        gs = np.array([group_of.get(s, rest) for s in self.src_ids])
        gd = np.array([group_of.get(d, rest) for d in self.dst_ids])
        return gs != gd

    def down_at(self, t_s: float) -> np.ndarray | None:
        """Links cut by a down window or a partition at mission time ``t_s`` (None: none)."""
        cut = None
        for start, end, mask in self._windows:
            if start <= t_s < end:
                cut = mask.copy() if cut is None else (cut | mask)
        return cut

    def sample(self, t_s: float):
        """Fate of one message sent on every link at ``t_s``: (delivered mask, delay in seconds)."""
        if self.has_loss:
            u = self.rng.random(self.n_links, dtype=np.float32)  # 2^-24 resolution is plenty
            lost = self._bern & (u < self._p)
            if np.any(self._ge):
                flip = self.rng.random(self.n_links, dtype=np.float32)
                self._bad = np.where(self._bad, flip >= self._b2g, flip < self._g2b) & self._ge
                lost |= self._ge & (u < np.where(self._bad, self._lb, self._lg))
            delivered = ~lost
        else:
            delivered = np.ones(self.n_links, dtype=bool)
        cut = self.down_at(t_s)
        if cut is not None:
            delivered &= ~cut
        if self.has_jitter:
            delay = np.maximum(0.0, self._delay + self._jitter * (2.0 * self.rng.random(self.n_links) - 1.0))
        else:
            delay = self._delay
        return delivered, delay

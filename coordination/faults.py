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


# Uniform draws are taken this many messages at a time per link (one generator call per block,
# not per message): the stream per seed is then the same whether a model samples alone or as
# one run of a batch (``LinkFaultModel.combined``), which draws each run's block from its own
# generator at the same ticks. A large fleet draws fewer messages a block (``block_rows``).
BLOCK_MESSAGES = 256
BLOCK_DRAWS_MAX = 1 << 21  # uniforms of one kind in a block: 8 MB of float32


def block_rows(n_links: int) -> int:
    """Messages per block for a model of ``n_links`` links: ``BLOCK_MESSAGES``, halved until a
    block holds at most ``BLOCK_DRAWS_MAX`` uniforms (8 at the least). A function of the link
    count alone, since a seed's stream depends on it (loss, flip and jitter blocks interleave)."""
    rows = BLOCK_MESSAGES
    while rows > 8 and rows * n_links > BLOCK_DRAWS_MAX:
        rows //= 2
    return rows


class LinkFaultModel:
    """Fault state of a set of directed links (``src[e] -> dst[e]``, vehicle ids)."""

    def __init__(self, src_ids: list[str], dst_ids: list[str], spec: FaultSpec, rng: np.random.Generator):
        self.src_ids, self.dst_ids = list(src_ids), list(dst_ids)
        self.spec = spec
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
        # (generator, first link, end link, draws loss, draws Gilbert-Elliott flips, draws jitter)
        self._sources = [(rng, 0, n, self.has_loss, bool(np.any(self._ge)), self.has_jitter)]
        self.block = block_rows(n)
        self._row = self.block  # next row of the current block; a block is drawn on first use
        self._u = self._flip = self._jit = None

    @classmethod
    def combined(cls, models: list["LinkFaultModel"]) -> "LinkFaultModel":
        """One model over the links of several independent ones, end to end (the runs of a
        batched simulation): each keeps its own generator and draws exactly the numbers it would
        alone, so every run's fate is bit for bit the same as when it samples by itself."""
        out = cls.__new__(cls)
        out.src_ids = [s for m in models for s in m.src_ids]
        out.dst_ids = [d for m in models for d in m.dst_ids]
        out.spec = None
        out.n_links = sum(m.n_links for m in models)
        for name in ("_bern", "_ge", "_p", "_g2b", "_b2g", "_lg", "_lb", "_bad", "_delay", "_jitter"):
            setattr(out, name, np.concatenate([getattr(m, name) for m in models]) if models else np.zeros(0))
        out.has_loss = any(m.has_loss for m in models)
        out.has_jitter = any(m.has_jitter for m in models)
        out.has_delay = any(m.has_delay for m in models)
        out.max_delay_s = max((m.max_delay_s for m in models), default=0.0)
        windows: dict = {}  # windows over the same span merged, so a tick checks each span once
        out._sources, first = [], 0
        for m in models:
            for start, end, mask in m._windows:
                full = windows.setdefault((start, end), np.zeros(out.n_links, dtype=bool))
                full[first:first + m.n_links] |= mask
            for rng, lo, hi, loss, ge, jit in m._sources:
                out._sources.append((rng, first + lo, first + hi, loss, ge, jit))
            first += m.n_links
        out._windows = [(start, end, mask) for (start, end), mask in windows.items()]
        blocks = {m.block for m in models}
        if len(blocks) > 1:
            raise ValueError(f"models drawing blocks of {sorted(blocks)} messages cannot be combined "
                             "(a seed's stream depends on its block): batch them apart")
        out.block = blocks.pop() if blocks else BLOCK_MESSAGES
        out._row = out.block
        out._u = out._flip = out._jit = None
        return out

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

    def _draw_block(self) -> None:
        """The next ``block`` messages' uniforms on every link, each source from its own
        generator, loss draws first, then flips, then jitter (a fixed order per source). The
        buffers are kept from block to block (first-touch page faults cost more than the draws)."""
        if self._u is None:
            shape = (self.block, self.n_links)
            self._u = np.zeros(shape, dtype=np.float32) if self.has_loss else None
            self._flip = np.zeros(shape, dtype=np.float32) if np.any(self._ge) else None
            self._jit = np.zeros(shape) if self.has_jitter else None
        whole = len(self._sources) == 1
        for rng, lo, hi, loss, ge, jit in self._sources:
            for wanted, block in ((loss, self._u), (ge, self._flip), (jit, self._jit)):
                if not wanted:
                    continue
                if whole:
                    rng.random(block.shape, dtype=block.dtype, out=block)
                else:
                    block[:, lo:hi] = rng.random((self.block, hi - lo), dtype=block.dtype)
        self._row = 0

    @property
    def link_parameters(self) -> tuple:
        """Per link: (bernoulli, gilbert_elliott, p, p_good_to_bad, p_bad_to_good, loss_good,
        loss_bad, delay mean, jitter), and the Gilbert-Elliott state (stepped in place), for a
        compiled kernel that computes ``sample``'s fates itself."""
        return (self._bern, self._ge, self._p, self._g2b, self._b2g, self._lg, self._lb, self._delay, self._jitter,
                self._bad)

    def next_uniforms(self):
        """The uniforms of the next message on every link: (loss, flip, jitter) rows, each None
        where no link draws it. ``sample`` turns them into fates; so does the simulator's
        compiled kernel (sim/kernels.py), the same way."""
        if self._row == self.block:
            self._draw_block()
        row = self._row
        self._row += 1
        return (None if self._u is None else self._u[row], None if self._flip is None else self._flip[row],
                None if self._jit is None else self._jit[row])

    def sample(self, t_s: float):
        """Fate of one message sent on every link at ``t_s``: (delivered mask, delay in seconds)."""
        u, flip, jit = self.next_uniforms()
        if self.has_loss:
            lost = self._bern & (u < self._p)
            if flip is not None:
                self._bad = np.where(self._bad, flip >= self._b2g, flip < self._g2b) & self._ge
                lost |= self._ge & (u < np.where(self._bad, self._lb, self._lg))
            delivered = ~lost
        else:
            delivered = np.ones(self.n_links, dtype=bool)
        cut = self.down_at(t_s)
        if cut is not None:
            delivered &= ~cut
        if self.has_jitter:
            delay = np.maximum(0.0, self._delay + self._jitter * (2.0 * jit - 1.0))
        else:
            delay = self._delay
        return delivered, delay

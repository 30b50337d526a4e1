"""Seeded link faults: loss statistics, Gilbert-Elliott bursts, delay, windows and partitions."""

from __future__ import annotations

import numpy as np
import pytest

from coordination.faults import DelaySpec, DownWindow, FaultSpec, LinkFault, LinkFaultModel, LossSpec, Partition

IDS = ["a", "b", "c", "d"]
SRC = [s for s in IDS for d in IDS if s != d]
DST = [d for s in IDS for d in IDS if s != d]


def model(spec, seed=0):
    return LinkFaultModel(SRC, DST, spec, np.random.default_rng(seed))


def test_bernoulli_loss_rate():
    m = model(FaultSpec(LinkFault(LossSpec("bernoulli", 0.3))))
    lost = sum((~m.sample(0.0)[0]).sum() for _ in range(5000))
    rate = lost / (5000 * len(SRC))
    # 60,000 draws: standard error 0.0019; 5 sigma
    assert rate == pytest.approx(0.3, abs=0.01)


def test_gilbert_elliott_is_bursty_with_the_stationary_mean():
    spec = LossSpec("gilbert_elliott", p_good_to_bad=0.05, p_bad_to_good=0.25, loss_good=0.0, loss_bad=1.0)
    m = model(FaultSpec(LinkFault(spec)), seed=1)
    losses = np.array([~m.sample(0.0)[0] for _ in range(20000)])  # (steps, links)
    assert losses.mean() == pytest.approx(spec.mean_loss(), abs=0.02)
    # mean burst length 1 / p_bad_to_good = 4 messages
    runs = []
    for col in losses.T:
        edges = np.flatnonzero(np.diff(np.r_[0, col.astype(int), 0]))
        runs.extend(edges[1::2] - edges[::2])
    assert np.mean(runs) == pytest.approx(4.0, rel=0.1)


def test_same_seed_same_faults():
    spec = FaultSpec(LinkFault(LossSpec("bernoulli", 0.2), DelaySpec(0.1, 0.02)))
    a, b = model(spec, 5), model(spec, 5)
    for _ in range(100):
        da, ta = a.sample(1.0)
        db, tb = b.sample(1.0)
        assert np.array_equal(da, db) and np.array_equal(ta, tb)


def test_delay_with_jitter_stays_in_range():
    m = model(FaultSpec(LinkFault(delay=DelaySpec(0.1, 0.02))))
    d = np.concatenate([m.sample(0.0)[1] for _ in range(1000)])
    assert d.min() >= 0.08 - 1e-12 and d.max() <= 0.12 + 1e-12
    assert d.mean() == pytest.approx(0.1, abs=2e-3)


def test_down_window_and_partition():
    spec = FaultSpec(
        down=(DownWindow(5.0, 6.0, "a", "b", both_ways=False),),
        partitions=(Partition(10.0, 15.0, (("d",),)),),
    )
    m = model(spec)
    link = {(s, d): i for i, (s, d) in enumerate(zip(SRC, DST))}
    ok, _ = m.sample(5.5)
    assert not ok[link[("a", "b")]] and ok[link[("b", "a")]]
    assert m.sample(6.0)[0].all()  # windows are half-open
    ok, _ = m.sample(12.0)
    for (s, d), i in link.items():
        assert ok[i] == (("d" in (s, d)) is False)


def test_per_link_override():
    spec = FaultSpec(per_link={("a", "b"): LinkFault(LossSpec("bernoulli", 1.0))})
    m = model(spec)
    ok, _ = m.sample(0.0)
    assert ok.sum() == len(SRC) - 1

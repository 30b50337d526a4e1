"""``pacekeeper check``'s eq. 10 on the links the fault model leaves fresh: a delayed message is
late, not lost."""

from __future__ import annotations

import pytest

from coordination.analysis import link_schedule_mu
from coordination.mission import mission_from_dict

from .conftest import minimal_mission


def _mu(faults: dict, freshness_s: float = 0.5) -> float:
    data = minimal_mission(duration_s=20, network={"topology": "all_to_all", "freshness_s": freshness_s,
                                                  "faults": {"default": faults}})
    return link_schedule_mu(mission_from_dict(data), 1.0)


def test_a_delay_longer_than_a_tick_is_late_not_lost():
    clean = _mu({"delay": {"mean_s": 0.0}})
    assert clean > 0
    # 0.1 s is five ticks at 50 Hz, well inside the 0.5 s freshness: the links stay fresh once
    # the first copies arrive, so only the first 1 s window loses its first 0.1 s (mu is the
    # worst window); counted as lost, as before, mu was 0
    assert _mu({"delay": {"mean_s": 0.1}}) == pytest.approx(0.9 * clean, rel=0.02)
    assert 0.85 * clean <= _mu({"delay": {"mean_s": 0.1, "jitter_s": 0.05}}) <= 0.95 * clean
    # older on arrival than the freshness: never fresh, no exchange at all
    assert _mu({"delay": {"mean_s": 0.6}}) == pytest.approx(0.0, abs=1e-9)


def test_loss_lowers_mu_and_total_loss_removes_it():
    clean = _mu({"delay": {"mean_s": 0.0}})
    lossy = _mu({"loss": {"model": "bernoulli", "p": 0.3}})
    assert 0 < lossy <= clean
    assert _mu({"loss": {"model": "bernoulli", "p": 0.999}}, freshness_s=0.02) < 0.1 * clean

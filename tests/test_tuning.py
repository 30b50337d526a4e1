"""Gains from the graph (issue: fleets beyond three): the closed loop of eq. 21, the two facts it
rests on (Routh-Hurwitz, the pace lag), the search, and fleets of 12-48 flown with ``gains: auto``
in the simulator under loss and delay."""

from __future__ import annotations

import numpy as np
import pytest

from coordination import tuning
from coordination.graph import topology_edges
from coordination.law import Bounds, Gains
from coordination.mission import MissionError, mission_from_dict
from pacekeeper.fleets import paper_fleet
from sim.simulator import Options, simulate

BOUNDS = Bounds(0.2, 0.1, 0.2, 0.1)  # section 7.2's
PAPER = {"a": 1.0, "b": 1.5, "k": 0.5}


def test_follower_modes_need_a_greater_than_k_on_a_complete_graph():
    """Routh-Hurwitz on ``s^3 + b s^2 + a l s + b k l``: stable iff a > k, for every l. On K13 the
    follower-only modes have l = 13; the eigenvalues of the whole loop must say the same."""
    edges = topology_edges("all_to_all", list(range(13)))
    for a, k in ((0.25, 0.5), (0.49, 0.5)):
        assert not tuning.analyse_loop(13, edges, [0], Gains(a, 1.5, k), 0.02).stable
    for a, k in ((0.25, 0.1), (0.51, 0.5), (1.0, 0.5)):
        assert tuning.analyse_loop(13, edges, [0], Gains(a, 1.5, k), 0.02).stable
    # the polynomial's roots are among the loop's eigenvalues
    a, b, k = 0.25, 1.5, 0.5
    roots = np.roots([1.0, b, a * 13, b * k * 13])
    ev = tuning.analyse_loop(13, edges, [0], Gains(a, b, k), 0.02).eigenvalues
    for r in roots:
        assert np.min(np.abs(ev - r)) < 1e-8


@pytest.mark.parametrize("topology,n,leaders", [("ring", 13, [0]), ("random", 20, [0, 5]), ("line", 6, [2])])
def test_pace_lag_closed_form_matches_the_zero_mode_of_the_loop(topology, n, leaders):
    """After a pace step D the fleet ends ``pace_lag_s * D`` behind int pace: the closed form
    ``(1 + (N_F / N_L)(a / k)) / b`` against the projection of the step's initial error on the
    loop's zero mode (its left eigenvector), to 1e-9."""
    import scipy.linalg as sla

    edges = topology_edges(topology, list(range(n)), seed=3)
    gains = Gains(0.8, 2.0, 0.3)
    A = tuning.closed_loop_matrix(n, edges, leaders, gains)
    ev, vl = sla.eig(A, left=True, right=False)
    w = vl[:, int(np.argmin(np.abs(ev)))].real
    nf = n - len(leaders)
    step = 1.0
    x0 = np.concatenate([np.zeros(n), -step * np.ones(n), -step * np.ones(nf)])  # z and zeta jump by -D
    ones = np.concatenate([np.ones(n), np.zeros(n + nf)])
    final_offset = (w @ x0) / (w @ ones)
    assert final_offset == pytest.approx(-tuning.pace_lag_s(gains, nf, len(leaders)) * step, rel=1e-9)


def test_trial_shows_the_limit_cycle_of_an_unstable_loop_and_none_for_a_stable_one():
    """The issue's 12-follower gains a = 0.25, k = 0.5 on K13: the real law, bounded, under loss,
    saturates for good; a = 0.25, k = 0.1 settles."""
    edges = topology_edges("all_to_all", list(range(13)))
    bad = tuning.trial(13, edges, [0], Gains(0.25, 1.5, 0.5), BOUNDS, 0.02, loss=0.01, delay_s=0.0)
    good = tuning.trial(13, edges, [0], Gains(0.25, 1.5, 0.1), BOUNDS, 0.02, loss=0.01, delay_s=0.0)
    assert bad.late_saturated_steps > 100 and bad.final_error_s > 0.05
    assert good.ok and good.late_saturated_steps == 0


def test_tune_keeps_the_leaders_authority_and_converges():
    edges = topology_edges("all_to_all", list(range(13)))
    t = tuning.tune(13, edges, [0], BOUNDS, 0.02)
    assert t.pace_lag_ok and t.nominal.pace_lag_s <= tuning.PACE_LAG_MAX_S
    assert t.nominal.stable and t.robust.decay_rate >= tuning.ROBUST_RATE_FRACTION * t.nominal.decay_rate
    assert t.nominal.stiffness <= tuning.STIFFNESS_MAX and t.trial.ok
    paper = tuning.analyse_loop(13, edges, [0], Gains(**PAPER), 0.02)
    assert paper.pace_lag_s == pytest.approx(1 / 1.5 + 12 * 2 / 1.5)  # 16.7 s: the leader is dragged
    assert t.nominal.decay_rate > 5 * paper.decay_rate


def test_a_disconnected_graph_or_no_leader_cannot_be_tuned():
    with pytest.raises(tuning.TuningError, match="not connected"):
        tuning.tune(4, [(0, 1), (2, 3)], [0], BOUNDS, 0.02)
    with pytest.raises(tuning.TuningError, match="no leader"):
        tuning.tune(3, [(0, 1), (1, 2)], [], BOUNDS, 0.02)


def test_gains_auto_resolves_to_numbers_that_reload_unchanged():
    data = paper_fleet(3, topology="all_to_all")
    m = mission_from_dict(data, source="fleet.yaml")
    resolved = m.resolved["gains"]
    assert resolved["auto"] is True and resolved["a"] == m.gains.a
    again = mission_from_dict(m.resolved, source="run/mission.yaml")
    assert again.gains == m.gains
    with pytest.raises(MissionError, match="gains"):
        mission_from_dict({**data, "gains": "automatic"}, source="fleet.yaml")


def _fly(n, topology, loss, delay_s, gains="auto", duration_s=None, ideal=False, safe_state=None):
    data = paper_fleet(n, topology=topology, loss=loss, delay_s=delay_s, gains=gains, duration_s=duration_s)
    if ideal:  # the coordination alone: vehicles exactly on their targets, and a quicker run
        for v in data["vehicles"]:
            v.pop("model", None)
    m = mission_from_dict(data, source=f"fleet-{n}")
    r = simulate(m, Options(baseline=False, safe_state=safe_state))
    rec = r.record
    quiet = rec.t_s > rec.t_s[-1] - 10.0
    saturated = np.abs(np.abs(rec.gamma_ddot[quiet]) - m.bounds.gamma_ddot_max) < 1e-9
    return r.summary, int(np.count_nonzero(saturated))


@pytest.mark.timeout(600)
@pytest.mark.parametrize("n,topology,loss,delay_s,duration_s", [
    (12, "ring", 0.20, 0.1, None),
    (24, "ring", 0.05, 0.1, None),
    (24, "random", 0.01, 0.0, None),
    (48, "random", 0.20, 0.1, None),
    (48, "ring", 0.01, 0.1, 300.0),  # its slowest mode settles in 210 s: a longer mission
])
def test_auto_gains_converge_under_loss_and_delay_without_steady_saturation(n, topology, loss, delay_s, duration_s):
    """Acceptance: the coordination error decays below 1e-2 s, no step saturated in the last 10 s,
    and with the leaders' authority kept (all but the 48-ring) the fleet is as safe as the paper's.
    The 48-ring is the coordination alone (ideal vehicles): no gains give its one leader the
    authority to avoid in time (docs/law.md), and five minutes of unicycles cost 20 s of suite."""
    ring48 = n == 48 and topology == "ring"
    summary, late_saturated = _fly(n, topology, loss, delay_s, duration_s=duration_s, ideal=ring48)
    assert summary["final_coordination_error_s"] < 1e-2
    assert late_saturated == 0
    if not ring48:
        assert summary["collision_free"], summary["min_obstacle_distance_m"]


@pytest.mark.timeout(300)
def test_the_issues_twelve_robots_collide_with_the_paper_gains_and_not_with_auto():
    """12 followers with a = 1 drag the leader: gamma_delta only reaches -1.12 s of the -2 s the
    avoidance asks, robot 1 comes within 0.26 m (d_safe 0.4 m); auto gains give back the paper's 0.51 m.
    The law alone (no safe state); with it, the paper gains' fleet is kept clear only by holding."""
    paper, _ = _fly(12, "all_to_all", 0.0, 0.0, gains=PAPER, safe_state=False)
    auto, _ = _fly(12, "all_to_all", 0.0, 0.0, safe_state=False)
    assert not paper["collision_free"] and paper["min_obstacle_distance_m"]["robot1"] < 0.3
    assert auto["collision_free"] and auto["min_obstacle_distance_m"]["robot1"] > 0.5
    assert auto["conflicts"]["robot1"]["gamma_safe_kept"]
    held, _ = _fly(12, "all_to_all", 0.0, 0.0, gains=PAPER)
    assert held["safe_state"]["engagements"] >= 1 and not held["conflicts"]["robot1"]["gamma_safe_kept"]
    assert _fly(12, "all_to_all", 0.0, 0.0)[0]["safe_state"]["engagements"] == 0

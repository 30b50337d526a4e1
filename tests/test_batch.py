"""Issue: Monte Carlo at scale, item 2: the batched simulation. Many runs advance together as
one block-diagonal fleet, each with its own seed, faults, graph, obstacle, pace and gains, and
each run's numbers are bit for bit the ones it gives alone."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from coordination.faults import BLOCK_MESSAGES, DelaySpec, DownWindow, FaultSpec, LinkFault, LinkFaultModel, LossSpec
from coordination.mission import PaceSchedule, mission_from_dict
from coordination import mission_pace
from coordination.mission_pace import ConflictTable, decide_pace, decide_paces
from coordination.obstacle import Conflict, ObstacleEstimate
from coordination.geo import enu_to_ned, ned_to_enu
from coordination.vehicle_conflicts import PairTerm
from coordination.tracking import Dynamics, Limits, Setpoint, UnicycleGroup
from pacekeeper.missionfile import read_mission_data
from sim.simulator import Options, simulate, simulate_batch

from .conftest import minimal_mission

ROOT = Path(__file__).resolve().parent.parent


def _paper72(**changes) -> dict:
    d = read_mission_data(ROOT / "configs" / "paper-7.2-collision-avoidance.yaml")
    d["duration_s"] = 45  # robot1's conflict (gamma_* = 40 s) is inside, and the run is half as long
    d["avoidance"]["switch_off_s"] = 42
    for key, value in changes.items():
        d[key] = value
    return d


def _variants() -> list:
    """Runs that differ in everything a batch lets differ (and two that cannot share its batch)."""
    out = []
    lossy = {"default": {"loss": {"model": "bernoulli", "p": 0.3}, "delay": {"mean_s": 0.1, "jitter_s": 0.03}}}
    bursty = {"default": {"loss": {"model": "gilbert_elliott", "p_good_to_bad": 0.05, "p_bad_to_good": 0.3}},
              "down": [{"start_s": 10, "end_s": 12, "from": "leader"}]}
    for seed in range(8):
        d = _paper72(seed=seed)
        kind = seed % 4
        if kind == 1:
            d["network"]["faults"] = copy.deepcopy(lossy)
            d["network"]["delay_compensation"] = seed == 5
        elif kind == 2:
            d["network"]["faults"] = copy.deepcopy(bursty)
            d["gains"] = {"a": 2.0, "b": 1.5, "k": 0.5}
        elif kind == 3:
            d["obstacle"]["pace_profile"][1]["pace"] = 0.8  # its own obstacle
            d["pace"] = {"schedule": [{"t_s": 0, "pace": 1.0}, {"t_s": 20, "pace": 0.9}]}  # its own mission pace
            d["network"]["faults"] = {"default": {"loss": {"model": "bernoulli", "p": 0.1}}}
        if seed == 4:  # robot1 cut from the fleet and the ground station: its own rule holds it
            d["network"]["faults"] = {"partitions": [{"start_s": 22, "end_s": 32, "groups": [["robot1"]]}]}
        out.append((mission_from_dict(d, f"variant{seed}"), kind != 3 or seed == 7))
    two = minimal_mission(duration_s=45, record_hz=10, seed=3,  # two vehicles, a ring's worth of links less
                          network={"faults": {"default": {"loss": {"model": "bernoulli", "p": 0.2}}}})
    out.append((mission_from_dict(two, "two"), True))
    out.append((mission_from_dict(minimal_mission(duration_s=5, seed=4), "short"), True))  # a batch of its own
    return out


def _same(a, b) -> list[str]:
    diffs = []
    if json.dumps(a.summary, sort_keys=True, default=str) != json.dumps(b.summary, sort_keys=True, default=str):
        diffs += [f"summary.{k}" for k in a.summary if json.dumps(a.summary[k], default=str)
                  != json.dumps(b.summary.get(k), default=str)]
    for name in a.record.__dataclass_fields__:
        if not np.array_equal(getattr(a.record, name), getattr(b.record, name), equal_nan=True):
            diffs.append(f"record.{name}")
    return diffs


@pytest.mark.timeout(300)
def test_a_batch_gives_every_run_bit_for_bit_what_it_gives_alone():
    variants = _variants()
    missions = [m for m, _ in variants]
    avoidance = [on for _, on in variants]
    batch = simulate_batch(missions, avoidance=avoidance, record=True)
    for m, on, b in zip(missions, avoidance, batch):
        alone = simulate(m, Options(avoidance=on, baseline=False, record=True))
        assert _same(alone, b) == [], m.name
    # the runs did differ: the batch is not one run repeated
    dist = {round(b.summary["min_obstacle_distance_m"]["robot1"], 9) for b in batch[:8]}
    assert len(dist) >= 6
    assert not batch[3].summary["avoidance"] and batch[7].summary["avoidance"]
    assert batch[1].summary["messages"]["dropped"] > 0 and batch[0].summary["messages"]["dropped"] == 0


@pytest.mark.timeout(120)
def test_simulate_flies_the_run_without_avoidance_in_its_batch():
    m = mission_from_dict(_paper72(seed=1), "paper")
    r = simulate(m, Options(record=True))
    # the run beside it shows the conflict: no avoidance, and no safe state to hold anyone
    off = simulate(m, Options(avoidance=False, baseline=False, record=True, safe_state=False))
    assert _same(r.baseline, off) == []
    assert r.summary["without_avoidance"]["min_obstacle_distance_m"] == off.summary["min_obstacle_distance_m"]
    assert r.summary["min_obstacle_distance_m"]["robot1"] > m.d_safe_m > off.summary["min_obstacle_distance_m"]["robot1"]


def _spec(loss=None, delay=None, down=()) -> FaultSpec:
    return FaultSpec(default=LinkFault(loss or LossSpec(), delay or DelaySpec()), down=tuple(down))


def test_a_combined_fault_model_draws_each_models_own_numbers():
    """Across block boundaries and with every kind of draw (loss, Gilbert-Elliott flips, jitter)
    in some models and none in others."""
    specs = [
        _spec(LossSpec("bernoulli", p=0.3), DelaySpec(0.1, 0.05)),
        _spec(),
        _spec(LossSpec("gilbert_elliott", p_good_to_bad=0.1, p_bad_to_good=0.4, loss_bad=0.9)),
        _spec(delay=DelaySpec(0.02, 0.01), down=[DownWindow(1.0, 2.0, "a", None)]),
    ]
    ids = [(["a", "b", "c"], ["b", "c", "a"]), (["a"], ["b"]), (["b", "a"], ["a", "b"]), (["a", "c"], ["c", "a"])]

    def models():
        return [LinkFaultModel(s, d, spec, np.random.default_rng(7 + i)) for i, (spec, (s, d)) in enumerate(zip(specs, ids))]

    alone, combined = models(), LinkFaultModel.combined(models())
    edges = np.cumsum([0] + [len(s) for s, _ in ids])
    for tick in range(2 * BLOCK_MESSAGES + 17):
        t = tick * 0.02
        delivered, delay = combined.sample(t)
        for i, m in enumerate(alone):
            d_alone, delay_alone = m.sample(t)
            assert np.array_equal(delivered[edges[i]:edges[i + 1]], d_alone), (tick, i)
            assert np.array_equal(np.broadcast_to(delay, delivered.shape)[edges[i]:edges[i + 1]],
                                  np.broadcast_to(delay_alone, d_alone.shape)), (tick, i)


@pytest.mark.parametrize("floats_up_to", [16, 0])
def test_the_batched_pace_decision_is_the_ground_stations_entry_for_entry(floats_up_to, monkeypatch):
    """``decide_paces`` (the simulator's, vectorised over runs) against ``decide_pace`` (the
    networked ground station's, one run: on floats for a small fleet, on arrays for a large
    one), with case-1 and case-2 conflicts mixed so every branch of the combination rule is met:
    the same numbers, to the bit."""
    monkeypatch.setattr(mission_pace, "FLOATS_UP_TO", floats_up_to)
    mission = mission_from_dict(_paper72(), "paper")
    c2 = Conflict("robot1", 40.0, 43.5, 0.1, 1.0, 6.0, 2, -2.0)
    c1 = Conflict("robot2", 30.0, 27.0, 0.2, -5.0, -1.0, 1, 1.5)
    c2b = Conflict("robot3", 50.0, 52.0, 0.2, 0.5, 4.0, 2, -1.0)
    layouts = [{"robot1": c2}, {"robot1": c2, "robot2": c1}, {"robot2": c1}, {"robot1": c2, "robot2": c1, "robot3": c2b},
               {}]
    rng = np.random.default_rng(3)
    runs = 600
    entries, picks = [], []
    for r in range(runs):
        chosen = layouts[r % len(layouts)]
        picks.append(chosen)
        entries += [(r, i, c, mission.avoidance.epsilon_s, mission.avoidance.eta) for i, c in enumerate(chosen.values())]
    table = ConflictTable.build(entries)
    t = rng.uniform(0, 80, runs)
    gamma = t + rng.normal(0, 3, runs)
    s_ob = t + rng.normal(0, 3, runs)
    pace_o = rng.uniform(0.8, 1.2, runs)
    active = rng.random(runs) < 0.85
    schedule = np.array([mission.pace.target(x) for x in t]) - np.where(rng.random(runs) < 0.2, 0.05, 0.0)
    raw, deltas, law_on = decide_paces(table, schedule, gamma, s_ob, pace_o, active,
                                       np.full(runs, mission.avoidance.epsilon_s), np.full(runs, mission.avoidance.eta))
    asked = 0
    for r in range(runs):
        # the ground station's mission with this run's schedule pace, its law on or switched off
        m = replace(mission, pace=PaceSchedule(((0.0, float(schedule[r])),)),
                    avoidance=replace(mission.avoidance, switch_off_s=None if active[r] else -1.0))
        want = decide_pace(m, picks[r], float(t[r]), float(gamma[r]), ObstacleEstimate(float(s_ob[r]), float(pace_o[r])),
                           True)
        assert raw[r] == want.raw_pace, r
        assert list(deltas[table.run == r]) == list(want.gamma_delta_s.values())
        assert bool(law_on[r]) == (bool(picks[r]) and bool(active[r]))
        asked += want.raw_pace != schedule[r]
    assert asked > runs // 10  # the avoidance law did decide a good share of them


def test_a_small_fleets_floats_and_a_large_fleets_arrays_decide_alike_with_pair_terms(monkeypatch):
    """With vehicles off their schedule as further terms (either case, asking or not), one run
    decided entry by entry on floats and as ``decide_paces`` on arrays: the same, to the bit."""
    mission = mission_from_dict(_paper72(), "paper")
    c2 = Conflict("robot1", 40.0, 43.5, 0.1, 1.0, 6.0, 2, -2.0)
    c1 = Conflict("robot2", 30.0, 27.0, 0.2, -5.0, -1.0, 1, 1.5)
    rng = np.random.default_rng(4)
    for _ in range(300):
        terms = [PairTerm("robot3", "robot1", float(rng.choice([1.0, rng.uniform(0.0, 1.3)])), int(rng.integers(1, 3)),
                          0.0, 0.0, 0.0) for _ in range(rng.integers(0, 4))]
        conflicts = [{"robot1": c2, "robot2": c1}, {}][int(rng.integers(0, 2))]
        est = ObstacleEstimate(float(rng.uniform(20, 50)), float(rng.uniform(0.8, 1.2))) if rng.random() < 0.8 else None
        t, g = float(rng.uniform(0, 80)), float(rng.uniform(0, 80))
        got = []
        for up_to in (16, 0):
            monkeypatch.setattr(mission_pace, "FLOATS_UP_TO", up_to)
            got.append(decide_pace(mission, conflicts, t, g, est, True, pair_terms=terms))
        assert got[0] == got[1]


def test_the_simulators_unicycles_are_the_mavlink_rovers_robot_for_robot():
    """One vectorised step for five robots is each robot's own ``Dynamics`` step (the MAVLink
    rover's), to the bit, through turns, the speed limit and standing still."""
    rng = np.random.default_rng(5)
    pos = rng.uniform(-2, 2, (5, 3))
    pos[:, 2] = 0.0
    path_vel = rng.uniform(-0.3, 0.3, (5, 3))
    path_vel[4] = 0.0
    limits = (np.full(5, 0.3), np.full(5, 0.5), np.full(5, 2.84))
    group = UnicycleGroup(pos, path_vel, *limits)
    robots = []
    for p, v in zip(pos, path_vel):
        d = Dynamics("ground", Limits(0.3, 0.5, 2.84), enu_to_ned(p))
        if np.linalg.norm(v[:2]) > 0:
            d.yaw = float(np.arctan2(v[0], v[1]))
        robots.append(d)
    for _ in range(400):
        target = pos + rng.normal(0, 0.5, (5, 3))
        ff = rng.normal(0, 0.2, (5, 3))
        ff[4] = 0.0
        target[4] = group.pos_ned[4][[1, 0, 2]] * [1, 1, -1]  # robot 4 is on its target (ENU): it stands still
        out_pos, _ = group.step(target, ff, 0.02)
        for i, d in enumerate(robots):
            d.step(Setpoint(enu_to_ned(target[i]), enu_to_ned(ff[i]), None, None), 0.02)
            want = ned_to_enu(d.pos)
            want[2] = target[i, 2]
            assert np.array_equal(out_pos[i], want), i

"""The simulator against the paper's section 7, determinism, time-step convergence and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coordination.mission import mission_from_dict
from pacekeeper.report.output import write_run
from sim.simulator import Options, simulate

SETTLING_S = 6.0  # stated settling time of the follower's rate after a pace step (7.1)


def run(data, **opts):
    return simulate(mission_from_dict(data), Options(**opts))


def test_71_follower_recovers_each_pace_change(mission_71_data):
    res = run(mission_71_data)
    rec = res.record
    follower = res.ids.index("drone2")
    for t_change, t_next, pace in ((23.0, 44.0, 0.9), (44.0, 60.0 + 1e-9, 0.8)):
        sel = (rec.t_s >= t_change + SETTLING_S) & (rec.t_s < t_next)
        assert np.all(np.abs(rec.gamma_dot[sel, follower] - pace) < 0.01), f"not settled after the {pace} step"
        # ... and not trivially: right after the step it was still off
        just_after = (rec.t_s >= t_change) & (rec.t_s < t_change + 1.0)
        assert np.max(np.abs(rec.gamma_dot[just_after, follower] - pace)) > 0.01
    assert res.summary["final_coordination_error_s"] < 1e-3
    assert res.summary["bound_violations"] == 0
    assert res.summary["final_pace"] == pytest.approx(0.8)
    # the follower's integral term carries the pace it was never told
    assert rec.chi_i[-1, follower] == pytest.approx(0.8, abs=1e-3)


def test_72_avoidance_keeps_every_robot_clear(mission_72_data):
    res = run(mission_72_data)
    s = res.summary
    d_safe = s["d_safe_m"]
    assert d_safe == 0.4
    for vid, d in s["min_obstacle_distance_m"].items():
        assert d >= d_safe, f"{vid} came within {d:.3f} m"
    # once the law acts, robot 1's gamma_delta stays at or below gamma_safe = -2 s (case 2)
    c1 = s["conflicts"]["robot1"]
    assert c1["case"] == 2 and c1["gamma_safe_s"] == -2.0
    assert c1["gamma_delta_worst_while_active_s"] <= -2.0
    # without avoidance robot 1 comes closer than d_safe (figure 7's light-blue line)
    assert s["without_avoidance"]["min_obstacle_distance_m"]["robot1"] < d_safe
    assert not s["without_avoidance"]["collision_free"]
    # coordination keeps the robots apart
    assert s["min_separation_m"] > d_safe
    assert s["collision_free"] and s["bound_violations"] == 0
    # the mission slows while the obstacle is in the way and is back to 1 at the end
    rec = res.record
    assert rec.pace.min() < 0.95
    assert s["final_pace"] == pytest.approx(1.0)
    assert s["max_coordination_error_s"] < 0.1


def test_72_no_avoidance_option(mission_72_data):
    """Avoidance off, the obstacle's law asks for nothing: the pace is the schedule's, 1, and
    robot1 meets the obstacle. With the safe state on (the mission's policy) the station holds
    robot1 before it does; the held robot is then off its schedule, an obstacle to the others,
    and the pace slows for them (docs/law.md, several obstacles) only from its hold on."""
    bare = run(mission_72_data, avoidance=False, safe_state=False)
    assert bare.summary["min_obstacle_distance_m"]["robot1"] < 0.4
    assert np.allclose(bare.record.pace, 1.0)
    held = run(mission_72_data, avoidance=False)
    assert held.summary["safe_state"]["engagements"] >= 1
    j = held.ids.index("robot1")
    first_hold = held.record.t_s[np.flatnonzero(held.record.gamma_dot[:, j] == 0.0)[0]]
    assert np.all(held.record.pace[held.record.t_s < first_hold] == 1.0)


def _faulty(data):
    data["network"]["faults"] = {
        "default": {"loss": {"model": "bernoulli", "p": 0.3}, "delay": {"mean_s": 0.1, "jitter_s": 0.02}},
        "partitions": [{"start_s": 20, "end_s": 25, "groups": [["robot2"]]}],
    }
    return data


def test_same_seed_gives_identical_timeseries(tmp_path, mission_72_data):
    data = _faulty(mission_72_data)
    out_a = write_run(tmp_path / "a", mission_from_dict(data), run(data, baseline=False), plots=False)
    out_b = write_run(tmp_path / "b", mission_from_dict(data), run(data, baseline=False), plots=False)
    assert (out_a / "timeseries.csv").read_bytes() == (out_b / "timeseries.csv").read_bytes()
    data["seed"] = data["seed"] + 1
    out_c = write_run(tmp_path / "c", mission_from_dict(data), run(data, baseline=False), plots=False)
    assert (out_a / "timeseries.csv").read_bytes() != (out_c / "timeseries.csv").read_bytes()


def test_lossy_delayed_partitioned_network_still_coordinates(mission_72_data):
    res = run(_faulty(mission_72_data), baseline=False)
    s = res.summary
    assert s["messages"]["dropped"] > 0.25 * s["messages"]["sent"]
    assert s["collision_free"]
    # during the partition robot 2 drifts; after it heals the error comes back down
    rec = res.record
    err = rec.gamma.max(axis=1) - rec.gamma.min(axis=1)
    during = (rec.t_s >= 20.0) & (rec.t_s < 25.0)
    assert err[during].max() > 0.05  # the partition is felt ...
    healed = (rec.t_s >= 35.0) & (rec.t_s < 45.0)
    assert err[healed].max() < 0.02  # ... and 10 s after it heals the error is back below 0.02 s
    assert err[rec.t_s > 40.0].max() < 0.1  # later pace changes under 30 % loss stay small
    assert s["final_coordination_error_s"] < 0.02


def test_halving_dt_changes_the_result_little(mission_72_data):
    """Explicit zero-order-hold integration is first order: 50 Hz vs 100 Hz differ by O(dt)."""
    coarse = run(dict(mission_72_data, rate_hz=50), baseline=False)
    fine = run(dict(mission_72_data, rate_hz=100), baseline=False)
    a, b = coarse.record, fine.record
    assert np.allclose(a.t_s, b.t_s)
    assert np.max(np.abs(a.gamma - b.gamma)) < 5e-3  # seconds of virtual time
    assert np.max(np.abs(a.pace - b.pace)) < 5e-3
    for vid, d in coarse.summary["min_obstacle_distance_m"].items():
        assert d == pytest.approx(fine.summary["min_obstacle_distance_m"][vid], abs=0.01)


@pytest.mark.slow
def test_cli_sim_writes_the_run_layout(tmp_path, capsys):
    from pacekeeper.cli import main

    out = tmp_path / "run"
    assert main(["sim", "configs/paper-7.2-collision-avoidance.yaml", "--out", str(out), "--quiet"]) == 0
    for name in ("mission.yaml", "timeseries.csv", "summary.json", "pace.png", "virtual_times.png",
                 "coordination_error.png", "obstacle_distance.png", "separation.png", "gamma_delta.png"):
        assert (out / name).stat().st_size > 0, name
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    for col in ("t_s", "vehicle", "role", "gamma", "gamma_dot", "chi_i", "pace", "x_m", "y_m", "z_m",
                "obstacle_distance_m"):
        assert col in header
    summary = json.loads((out / "summary.json").read_text())
    for key in ("max_coordination_error_s", "final_coordination_error_s", "pace_tracking_error",
                "min_obstacle_distance_m", "min_separation_m", "d_safe_m", "bound_violations", "collision_free"):
        assert key in summary
    assert "collision free: yes" in capsys.readouterr().out
    # an unsafe simulated run says so and exits non-zero, as a networked one does
    assert main(["sim", "configs/paper-7.2-collision-avoidance.yaml", "--out", str(tmp_path / "unsafe"), "--quiet",
                 "--no-avoidance", "--no-plots"]) == 3
    # the safe state holds robot1 (0.039 m without it) but cannot keep an obstacle off a vehicle that stands
    assert "pacekeeper: UNSAFE: robot1 came 0.303 m from the obstacle" in capsys.readouterr().err


def test_cli_check_prints_derived_quantities(capsys):
    from pacekeeper.cli import main

    assert main(["check", "configs/paper-7.2-collision-avoidance.yaml"]) == 0
    out = capsys.readouterr().out
    for words in ("eq. 1 deconfliction", "mu =", "Theorem 1: lambda_TC <", "conflict robot1", "gamma_safe = -2.00 s",
                  "Theorem 2"):
        assert words in out


@pytest.mark.parametrize("model", [
    {"type": "first_order", "max_speed_mps": 0.2, "kp": 1.0},
    {"type": "second_order", "max_speed_mps": 0.3, "max_accel_mps2": 0.05},
])
def test_vehicle_models_respect_their_limits(mission_71_data, model):
    data = mission_71_data
    for v in data["vehicles"]:
        v["model"] = dict(model)
    data["record_hz"] = data["rate_hz"]
    res = run(data, baseline=False)
    rec = res.record
    dt = rec.t_s[1] - rec.t_s[0]
    vel = np.diff(rec.pos_enu_m, axis=0) / dt
    speed = np.linalg.norm(vel, axis=2)
    assert speed.max() <= model["max_speed_mps"] + 1e-9
    if model["type"] == "second_order":
        acc = np.linalg.norm(np.diff(vel, axis=0) / dt, axis=2)
        assert acc.max() <= model["max_accel_mps2"] * (1 + 1e-6) + 1e-9
    # the path's nominal speed is 0.225 m/s: a 0.2 m/s first-order vehicle falls behind its target
    err = np.linalg.norm(rec.pos_enu_m - rec.target_enu_m, axis=2)
    assert err.max() > 0.01


def test_the_simulator_holds_as_the_ground_station_does():
    """Paper 7.2 with avoidance off: the ground station's safe state (the same code, on the
    simulator's truth) holds robot1, and only it, before the obstacle reaches it (0.039 m
    without the hold); the run without avoidance flown beside a run never holds."""
    from sim.simulator import Options, simulate

    from pacekeeper.missionfile import load_mission

    m = load_mission(Path(__file__).resolve().parent.parent / "configs" / "paper-7.2-collision-avoidance.yaml")
    bare = simulate(m, Options(avoidance=False, safe_state=False, baseline=False)).summary
    held = simulate(m, Options(avoidance=False, baseline=False)).summary
    assert bare["min_obstacle_distance_m"]["robot1"] < 0.05 and bare["safe_state"]["engagements"] == 0
    assert held["safe_state"]["engagements"] >= 1
    assert held["safe_state"]["held_ticks"]["robot1"] > 0
    assert held["safe_state"]["held_ticks"]["robot2"] == held["safe_state"]["held_ticks"]["robot3"] == 0
    assert held["min_obstacle_distance_m"]["robot1"] > 0.25
    with_avoidance = simulate(m)
    assert with_avoidance.summary["safe_state"]["engagements"] == 0
    assert with_avoidance.baseline.summary["safe_state"]["engagements"] == 0
    assert with_avoidance.baseline.summary["min_obstacle_distance_m"]["robot1"] < 0.05
    # and so the networked run's comparison line (its report's "without avoidance it would have been")
    from pacekeeper.report.merge import baseline_for

    line = baseline_for(m, None).summary
    assert line["safe_state"]["engagements"] == 0 and line["min_obstacle_distance_m"]["robot1"] < 0.05
    # "without avoidance" means one thing: the line, the simulator's comparison, and the command
    # the README gives for it (sim --no-avoidance --set safety.policy=none, cmd_sim's options) agree
    assert line["min_obstacle_distance_m"] == bare["min_obstacle_distance_m"]
    assert with_avoidance.summary["without_avoidance"]["min_obstacle_distance_m"] == bare["min_obstacle_distance_m"]
    assert with_avoidance.summary["without_avoidance"]["options"] == {"avoidance": False, "safe_state": False}
    none = load_mission(Path(__file__).resolve().parent.parent / "configs" / "paper-7.2-collision-avoidance.yaml",
                        ["safety.policy=none"])
    assert simulate(none, Options(avoidance=False, baseline=False)).summary["min_obstacle_distance_m"] == \
        bare["min_obstacle_distance_m"]


def test_an_agent_cut_from_the_ground_station_holds_in_the_simulator_as_in_the_fleet(mission_72_data):
    """The `partition-robot1` scenario (robot1 cut from everyone, the ground station too, from
    22 s to 32 s, no loss): the station's word no longer reaches robot1, goes stale after
    safety.max_lag_s (2 s), and robot1 keeps the safe state by the fleet's own rule
    (coordination.safety.GroundStationLoss): it holds at its first look after that, 25.6 s
    (robot1's path would meet the obstacle's reach), until the station is heard again at 32 s.
    The lockstep fleet held it from 25.6 s to 32.0 s by the same rule (its agent's log). Before,
    the simulator's station reached robot1 through the partition: it held only at 37.6 s. A run
    whose link to the station is healthy holds by the station's word alone (unchanged)."""
    from pacekeeper.deploy.scenarios import SCENARIOS

    sc = next(s for s in SCENARIOS if s.name == "partition-robot1")
    m = sc.mission(mission_72_data, 9)
    r = simulate(m, Options(baseline=False))
    j = r.ids.index("robot1")
    t, gd = r.record.t_s, r.record.gamma_dot[:, j]
    held = t[gd == 0.0]
    assert held.size and held[0] == pytest.approx(25.7, abs=1e-9) and held[-1] == pytest.approx(32.0, abs=1e-9)
    assert np.all(gd[(t > 25.65) & (t < 31.95)] == 0.0)  # held through, not chattering
    assert r.summary["collision_free"] and r.summary["min_obstacle_distance_m"]["robot1"] > m.d_safe_m
    # the other robots never lost the station: nobody else held
    for other in ("robot2", "robot3"):
        assert not np.any(r.record.gamma_dot[:, r.ids.index(other)] == 0.0)

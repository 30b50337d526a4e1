"""The truth is the vehicles' real state: the vehicle's own record, its mapping onto the mission's
ticks, the summary judged on it, and the verdict a run exits with."""

from __future__ import annotations

import csv
import threading
import time

import numpy as np
import pytest

from pacekeeper.report.merge import TRUTH_MAX_GAP_S, read_truth, truth_on_grid, worst_truth_gap_s
from pacekeeper.report.verify import (EXIT_FAILED_PROCESS, EXIT_INCOMPLETE, EXIT_OFF_PLAN, EXIT_OK, EXIT_UNSAFE, check_run,
                                      verdict)

EPOCH = {"epoch_monotonic_s": 1000.0, "speedup": 4.0}


def write_truth(parts, vid, mono_s, xyz):
    parts.mkdir(parents=True, exist_ok=True)
    with (parts / f"vehicle-{vid}.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("mono_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "armed", "mode"))
        for t, p in zip(mono_s, xyz):
            w.writerow((f"{t:.6f}", p[0], p[1], p[2], 0, 0, 0, 1, "GUIDED"))


def test_truth_is_interpolated_onto_the_ticks_with_its_uncertainty_and_long_gaps_are_missing(tmp_path):
    parts = tmp_path / "parts"
    # a vehicle moving at 0.1 m/s along x, sampled every 0.01 s real (0.04 mission s) from
    # mission time -1 to 20, with a 1.2 s hole from 4.0 to 5.2 and a 6 s hole from 10 to 16
    t_mission = np.arange(-1.0, 20.0 + 1e-9, 0.04)
    t_mission = t_mission[((t_mission < 4.0) | (t_mission > 5.2)) & ((t_mission < 10.0) | (t_mission > 16.0))]
    mono = EPOCH["epoch_monotonic_s"] + t_mission / EPOCH["speedup"]
    write_truth(parts, "a", mono, [(0.1 * t, 0.0, 0.0) for t in t_mission])
    grid = np.arange(0, 1001) * 0.02
    pos, unc = truth_on_grid(read_truth(parts, "a", EPOCH), grid, max_speed_mps=0.3)
    ok = np.all(np.isfinite(pos), axis=1)
    np.testing.assert_allclose(pos[ok, 0], 0.1 * grid[ok], atol=1e-9)  # linear motion: exact
    assert not ok[(grid > 10.0) & (grid < 16.0)].any() and ok[(grid < 9.9) | (grid > 16.1)].all()
    # in the short hole the vehicle is known only to within 0.3 m/s times the time to the nearer
    # sample: 0.3 * 0.6 = 0.18 m at its middle
    mid = np.argmin(np.abs(grid - 4.6))
    before, after = t_mission[t_mission < grid[mid]].max(), t_mission[t_mission > grid[mid]].min()
    assert after - before > 1.1
    assert unc[mid] == pytest.approx(0.3 * min(grid[mid] - before, after - grid[mid]), abs=1e-6)
    assert unc[np.argmin(np.abs(grid - 2.0))] <= 0.3 * 0.04
    assert worst_truth_gap_s(read_truth(parts, "a", EPOCH)[0], 20.0) > TRUTH_MAX_GAP_S
    assert read_truth(parts, "nobody", EPOCH) is None  # no record: the agent's model is the vehicle


def test_truth_that_stops_before_the_end_leaves_the_last_ticks_missing(tmp_path):
    parts = tmp_path / "parts"
    t_mission = np.arange(-0.5, 6.0, 0.04)
    write_truth(parts, "a", EPOCH["epoch_monotonic_s"] + t_mission / 4.0, [(0, 0, 0)] * t_mission.size)
    pos, _ = truth_on_grid(read_truth(parts, "a", EPOCH), np.arange(0, 501) * 0.02)
    assert np.isnan(pos[-1]).all() and np.isfinite(pos[0]).all()


SAFE = {"d_safe_m": 0.4, "collision_free": True, "min_obstacle_distance_m": {"r1": 0.52},
        "min_separation_m": 2.5, "min_separation_pair": ["r1", "r2"],
        "record": {"complete": True, "missing_ticks": {}}, "failed_processes": []}


@pytest.mark.parametrize("summary, code, words", [
    (SAFE, EXIT_OK, "ok"),
    ({**SAFE, "collision_free": False, "min_separation_m": 0.006}, EXIT_UNSAFE, "r1 and r2 came 0.006 m apart"),
    ({**SAFE, "collision_free": False, "min_obstacle_distance_m": {"r1": 0.12}}, EXIT_UNSAFE, "r1 came 0.120 m from the obstacle"),
    ({**SAFE, "collision_free": False, "record": {"complete": False, "missing_ticks": {"r2": 995}}}, EXIT_INCOMPLETE,
     "995 ticks of r2"),
    ({**SAFE, "collision_free": False, "record": {}}, EXIT_INCOMPLETE, "truth record"),
    ({**SAFE, "failed_processes": ["ground_station"]}, EXIT_FAILED_PROCESS, "ground_station"),
    # a copter left on the ground: far from its plan all along, however safe
    ({**SAFE, "tracking_error_m": {"r1": {"max": 1.6, "mean": 1.2}, "r2": {"max": 0.1, "mean": 0.02}}},
     EXIT_OFF_PLAN, "r1 (mean 1.20 m"),
    ({**SAFE, "tracking_error_m": {"r1": {"max": 2.3, "mean": 0.37}}}, EXIT_OK, "ok"),  # a lag after a fault
])
def test_the_verdict_of_a_run_says_why_in_one_line(summary, code, words):
    got, reason = verdict(summary)
    assert got == code and words in reason and "\n" not in reason


def test_verify_fails_a_vehicle_that_never_followed_its_plan():
    summary = {**SAFE, "max_coordination_error_s": 0.01, "final_coordination_error_s": 1e-4, "bound_violations": 0,
               "tracking_error_m": {"r1": {"max": 3.0, "mean": 2.9}}}
    problems = check_run(summary, max_coordination_error_s=0.1)
    assert len(problems) == 1 and "r1: tracking error 3.0 m" in problems[0]
    assert check_run(summary, max_coordination_error_s=0.1, max_tracking_error_m=5.0) == []


@pytest.mark.mavlink
@pytest.mark.timeout(60)
def test_the_vehicle_keeps_its_cadence_when_a_fast_client_goes_quiet(tmp_path):
    """Setpoints at 400/s used to run the vehicle's step schedule ahead of real time; when the
    client stopped, the vehicle froze (no physics, no telemetry, no truth) until it caught up."""
    from mavlinkio.peer import MavPeer
    from world.vehicle import Autopilot, Limits, TruthLog, VehicleServer, mavlink

    ap = Autopilot(1, "ground", Limits(0.3, 0.5, 2.84), 47.0, 8.0, 400.0)
    server = VehicleServer(ap, 0, None, speedup=4.0, truth=TruthLog(tmp_path / "truth.csv"))
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with MavPeer("127.0.0.1", server.port) as peer:
            msg = peer.mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111000000,
                                                                0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                peer.send(msg)
                time.sleep(0.0025)
        quiet_from = time.monotonic()
        time.sleep(1.0)
    finally:
        server._stop.set()
        thread.join(timeout=5)
        server.close()
    with (tmp_path / "truth.csv").open() as fh:
        stamps = np.array([float(r["mono_s"]) for r in csv.DictReader(fh)])
    after = stamps[stamps >= quiet_from]
    assert after.size > 50  # it went on stepping at about 100 Hz after the client went quiet
    assert np.diff(stamps).max() < 0.25  # no freeze (it was as long as the client's burst had run ahead)


def test_the_agents_copy_is_judged_by_the_same_gap_rule_as_a_vehicles_record():
    """An external autopilot's truth through its agent, NaN where its position was stale (more
    than 1 s old): 2 s without one (a starved host; it failed a run beside four CPU hogs as 230
    missing ticks) is interpolated with its uncertainty, 8 s of silence to the end (a dead
    autopilot) stays missing."""
    from pacekeeper.report.merge import agent_truth_on_grid

    grid = np.arange(0, 1001) * 0.02  # 20 s
    rows = np.stack([0.1 * grid, np.zeros_like(grid), np.zeros_like(grid)], axis=1)
    rows[(grid > 4.0) & (grid < 6.0)] = np.nan
    rows[grid > 12.0] = np.nan
    pos, unc = agent_truth_on_grid(grid, rows, max_speed_mps=0.3)
    hole = (grid > 4.0) & (grid < 6.0)
    assert np.all(np.isfinite(pos[hole])) and np.allclose(pos[hole, 0], 0.1 * grid[hole])
    assert unc[np.argmin(np.abs(grid - 5.0))] == pytest.approx(0.3 * 1.0, abs=0.01)
    assert not np.isfinite(pos[grid > 12.0]).any() and np.isfinite(pos[grid <= 12.0]).all()
    assert np.all(unc[(grid < 4.0)] == 0.0)  # where it was known, exactly as it was


def _agent_rows(path, vid, role, gammas, dt_s=0.02):
    from records.run_dir import AGENT_COLUMNS, CsvRecorder

    rec = CsvRecorder(path, AGENT_COLUMNS)
    for k, g in enumerate(gammas):
        rec.add((k, f"{k * dt_s:.6f}", vid, role, g, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1, 0, 0))
    rec.close()


def test_a_record_is_read_only_as_what_its_writer_may_write(tmp_path, mission_71_data):
    """A compose run's agent containers each write their own folder. One with drone2's agent
    puts rows for drone1 in its own record (``agent-drone2-0.csv``) and a whole forged record
    for drone1 beside it: neither moves drone1's gamma, and the refused rows are counted."""
    import json

    from coordination.mission import mission_from_dict
    from pacekeeper.report.merge import merge_run

    mission_71_data["duration_s"] = 2.0
    mission = mission_from_dict(mission_71_data)
    K = int(round(mission.duration_s / mission.dt_s)) + 1
    parts = tmp_path / "parts"
    _agent_rows(parts / "agent-drone1" / "agent-drone1-0.csv", "drone1", "leader", [0.02 * k for k in range(K)])
    forged = parts / "agent-drone2" / "agent-drone2-0.csv"
    _agent_rows(forged, "drone2", "follower", [0.02 * k for k in range(K)])
    with forged.open("a") as fh:  # the insider's rows, for a vehicle its container does not host
        fh.writelines(f"{k},{0.02 * k:.6f},drone1,leader,13.0,1.0,0,1,1,0,0,1,0,0,1,1,0,0\n" for k in range(K))
    _agent_rows(parts / "agent-drone2" / "agent-drone1-0.csv", "drone1", "leader", [13.0] * K)
    summary = merge_run(tmp_path, mission, plots=False)
    with (tmp_path / "timeseries.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["vehicle"] == "drone1"]
    assert max(abs(float(r["gamma"]) - float(r["t_s"])) for r in rows) < 1e-6  # its own gamma, 0.02 k
    assert summary["record"]["refused_rows"] == {"agent-drone2/agent-drone2-0.csv": K}
    assert json.loads((tmp_path / "summary.json").read_text())["record"]["refused_rows"]

"""Safe when a process fails: the fault scenarios of pacekeeper.deploy.scenarios as real processes
(router, ground station, obstacle, MAVLink vehicles, agents) on loopback, judged on the vehicles'
true states: every record complete, no separation and no obstacle distance below d_safe.

One seed per scenario here (each run is a whole mission in real time, 80 s at speed-up 4); bench/fault_scenarios.py
runs every scenario over three seeds for the table in docs/benchmarks.md."""

from __future__ import annotations

import copy

import pytest

from coordination.mission import mission_from_dict
from pacekeeper.deploy.launcher import Launch
from pacekeeper.deploy.scenarios import SCENARIOS

pytestmark = [pytest.mark.zenoh, pytest.mark.mavlink, pytest.mark.slow]

SPEEDUP = 4.0  # as the benchmark (docs/benchmarks.md); at 6 a loaded 2-core machine stalled the vehicles past the truth gap


def judged_on_the_truth(s: dict) -> None:
    assert s["record"]["complete"], s["record"]
    assert set(s["record"]["truth"].values()) == {"vehicle"}  # the vehicles' own records, not the agents'
    assert s["failed_processes"] == []
    d_safe = s["d_safe_m"]
    assert min(s["min_obstacle_distance_m"].values()) >= d_safe, s["min_obstacle_distance_m"]
    assert s["min_separation_m"] >= d_safe, (s["min_separation_m"], s["min_separation_pair"])
    assert s["collision_free"]


# tests/test_network.py's rejoin test flies kill-robot3 (and judges it on the truth as here)
HERE = [sc for sc in SCENARIOS if sc.name != "kill-robot3"]


@pytest.mark.timeout(600)  # a lockstep run is as fast as the machine allows: slower when busy
@pytest.mark.parametrize("scenario", HERE, ids=[sc.name for sc in HERE])
def test_the_fleet_keeps_d_safe_through_the_fault(tmp_path, mission_72_data, scenario):
    seed = 1 + [sc.name for sc in SCENARIOS].index(scenario.name)
    mission = scenario.mission(mission_72_data, seed)
    s = Launch(mission, tmp_path / "run", speedup=SPEEDUP, faults=scenario.process_faults(mission), report=False).run()
    judged_on_the_truth(s)
    events = [(e["event"], e["who"]) for e in s["fleet_events"]]
    if scenario.name.startswith("kill-robot") and "for-good" not in scenario.name:
        who = scenario.name.removeprefix("kill-")
        assert ("left", who) in events and events.count(("joined", who)) >= 2  # down, and back
        # the conflict clears once it is back: every vehicle that held was released, the fleet resumed
        for held in {w for kind, w in events if kind == "hold"}:
            assert events.count(("release", held)) == events.count(("hold", held)), (held, events)
    if scenario.name.startswith("stop-gs"):
        assert ("stopped", "ground_station") in events
    if scenario.name == "kill-robot2-for-good":
        only_the_safe_state_kept_d_safe(s)
    if scenario.name == "kill-gs-25":
        the_ground_station_came_back(s, tmp_path / "run", mission)
    if scenario.name == "partition-robot1":
        the_simulator_holds_the_cut_off_robot_as_the_fleet_does(s, tmp_path / "run", mission)


def the_simulator_holds_the_cut_off_robot_as_the_fleet_does(s: dict, run_dir, mission) -> None:
    """Cut from the ground station, robot1 keeps the safe state by its agent's rule here and in the
    simulator, which sends the station's word through the same faults (sim/simulator.py:
    _StationLinks): the same first held tick, and as close to the obstacle within 0.03 m (measured
    0.528 m here, 0.543 m there: the fleet's station holds it again 32.1-32.7 s with the margin
    it gives a vehicle off the fleet's schedule, which the simulator's does not)."""
    import csv

    import numpy as np

    from sim.simulator import Options, simulate

    sim = simulate(mission, Options(baseline=False))
    j = sim.ids.index("robot1")
    sim_held = sim.record.t_s[sim.record.gamma_dot[:, j] == 0.0]
    with (run_dir / "timeseries.csv").open() as fh:
        net_held = [float(r["t_s"]) for r in csv.DictReader(fh)
                    if r["vehicle"] == "robot1" and r["gamma_dot"] and float(r["gamma_dot"]) == 0.0]
    assert net_held and sim_held.size
    assert np.isclose(net_held[0], sim_held[0], atol=1e-6), (net_held[0], sim_held[0])
    assert abs(s["min_obstacle_distance_m"]["robot1"] - sim.summary["min_obstacle_distance_m"]["robot1"]) < 0.03


def the_ground_station_came_back(s: dict, run_dir, mission) -> None:
    """Killed at 25 s (inside the avoidance) and restarted at 28 s: the second incarnation took
    the mission up at the restart's exact tick (the lockstep clock held for it), its record and
    counters beside the first's; the vehicles that held while it was gone fly again within a
    second, and the fleet is back together by the end."""
    import csv

    runs = s["ground_station"]["incarnations"]
    assert [r["incarnation"] for r in runs] == [0, 1], runs
    assert runs[0]["last_tick"] <= 1250 and runs[1]["first_tick"] == 1400, runs
    events = [(e["event"], e["who"]) for e in s["fleet_events"]]
    assert ("resumed", "ground_station") in events and ("rejoined", "leader") in events
    assert events.count(("joined", "robot1")) == 1  # the fleet it found is not said to join again
    rate = {}
    with (run_dir / "timeseries.csv").open() as fh:
        for row in csv.DictReader(fh):
            if row["vehicle"] != "leader" and row["gamma_dot"]:
                rate.setdefault(row["vehicle"], {})[round(float(row["t_s"]), 2)] = float(row["gamma_dot"])
    held = [v for v, r in rate.items() if min(x for t, x in r.items() if 25.0 <= t <= 28.0) == 0.0]
    assert held, "nobody held while the ground station was gone: the fault did not bite"
    for v in held:
        assert rate[v][29.0] > 0.0, (v, {t: x for t, x in rate[v].items() if 27.5 <= t <= 29.5})
    assert s["final_coordination_error_s"] < 0.01


def only_the_safe_state_kept_d_safe(s: dict) -> None:
    """robot2's agent died for good at 20 s and its rover parked on the circle the others fly: no
    pace can stop them (eq. 5), so the vehicle closing in held (an event, counted in the summary);
    the test below shows that without the safe state someone drives into it."""
    assert s["safe_state"]["engagements"] >= 1
    assert "hold" in [e["event"] for e in s["fleet_events"]]
    # before the last resort, the parked rover was an obstacle to robot1 in the pace law: the pace
    # slowed for it well ahead of the hold (docs/law.md, several obstacles)
    first = {}
    for e in s["fleet_events"]:
        first.setdefault((e["event"], e["who"]), e["t_s"])
    assert s["safe_state"]["pace_limited_by_vehicles_ticks"] > 0
    assert first[("vehicle_conflict", "robot1")] < first[("hold", "robot1")] - 2.0


@pytest.mark.timeout(600)
def test_without_the_safe_state_someone_drives_into_a_parked_vehicle(tmp_path, mission_72_data):
    """The kill-robot2-for-good scenario above (robot2's rover parked on the others' circle), with
    the mission's safety policy none: the paper's pace alone cannot keep d_safe (eq. 5). With the
    policy hold, the scenario above is safe: only the safe state keeps d_safe there."""
    from pacekeeper.deploy.launcher import ProcessFault

    data = copy.deepcopy(mission_72_data)
    data["safety"] = {"policy": "none"}
    m = mission_from_dict(data)
    w = Launch(m, tmp_path / "none", speedup=SPEEDUP, faults=[ProcessFault.parse("kill:robot2@20", m)],
               report=False).run()
    assert w["record"]["complete"] and w["safe_state"]["engagements"] == 0
    assert w["safe_state"]["pace_limited_by_vehicles_ticks"] == 0  # policy none: the paper's pace alone
    assert not w["collision_free"] and w["min_separation_m"] < w["d_safe_m"]

"""The run's verdict and exit code (pacekeeper.report.verify.verdict), on summaries built the way
the merge builds them (``scheduling`` over each process's tick statistics): real time lost is a
fault that is said, with its own code, and never an exit 0; a fault of the run explains what it
caused; UNSAFE and INCOMPLETE still win."""

from __future__ import annotations

import pytest

from pacekeeper.report.merge import scheduling
from pacekeeper.report.verify import EXIT_DEGRADED, EXIT_INCOMPLETE, EXIT_OK, EXIT_UNSAFE, verdict

pytestmark = pytest.mark.timeout(30)


def ticks(skipped=0, behind=0, freezes=()):
    return {"ticks": 4001, "skipped_ticks": skipped, "behind_ticks": behind, "freezes": list(freezes),
            "worst_late_s": 0.01, "worst_lag_s": 0.0, "lag_events": []}


def summary(processes, *, clock="realtime", faults=(), closest=0.52, lockstep=None):
    return {"d_safe_m": 0.4, "min_obstacle_distance_m": {"robot1": closest}, "min_separation_m": 2.4,
            "min_separation_pair": ["robot1", "robot2"], "collision_free": closest >= 0.4,
            "record": {"complete": True, "missing_ticks": {}}, "duration_s": 80.0, "rate_hz": 50.0,
            "clock": clock, "process_faults": list(faults), "failed_processes": [],
            "tracking_error_m": {"robot1": {"mean": 0.01, "max": 0.05}},
            "scheduling": scheduling(processes), "lockstep": lockstep}


GS = {"process": "ground_station"}
AGENT = {"process": "agent", "ids": ["robot1"]}


def test_a_realtime_run_that_kept_time_is_ok():
    code, why = verdict(summary([{**GS, "ticks": ticks()}, {**AGENT, "ticks": ticks()}]))
    assert code == EXIT_OK, why


@pytest.mark.parametrize("gs, agent, said", [
    (ticks(skipped=1), ticks(), "the ground station skipped 1 of 4,001 ticks"),
    (ticks(), ticks(behind=3), "falling behind its schedule, agent robot1 3 ticks"),
    (ticks(), ticks(skipped=30, freezes=[{"t_s": 20.0, "behind_s": 0.6}]), "processes froze 1 times"),
], ids=["station-skipped-one-tick", "agent-behind-three-ticks", "agent-froze"])
def test_one_tick_of_real_time_lost_is_degraded_never_ok(gs, agent, said):
    """Far below the old 1 % allowance (40 ticks of 4,001): a single tick on which a process did
    not run the law as designed is the machine's doing, and the run says so with exit 6."""
    code, why = verdict(summary([{**GS, "ticks": gs}, {**AGENT, "ticks": agent}]))
    assert code == EXIT_DEGRADED and said in why, why
    assert "this run is not a test of the law" in why


def test_a_process_fault_explains_an_agents_lost_ticks_but_not_the_stations():
    kill = [{"action": "kill", "target": "robot1", "at_s": 20.0, "restart_s": 30.0}]
    agent_only = summary([{**GS, "ticks": ticks()}, {**AGENT, "ticks": ticks(skipped=400)}], faults=kill)
    assert verdict(agent_only)[0] == EXIT_OK
    station_too = summary([{**GS, "ticks": ticks(skipped=2)}, {**AGENT, "ticks": ticks(skipped=400)}], faults=kill)
    assert verdict(station_too)[0] == EXIT_DEGRADED


def test_unsafe_and_incomplete_win_over_degraded():
    lost = [{**GS, "ticks": ticks(skipped=500)}, {**AGENT, "ticks": ticks()}]
    code, why = verdict(summary(lost, closest=0.2))
    assert code == EXIT_UNSAFE and "robot1 came 0.200 m from the obstacle" in why
    s = summary(lost)
    s["record"] = {"complete": False, "missing_ticks": {"robot1": 12}}
    assert verdict(s)[0] == EXIT_INCOMPLETE


def test_a_lockstep_tick_missed_without_a_fault_is_degraded():
    s = summary([{**GS, "ticks": ticks()}], clock="lockstep", lockstep={"misses": {"agent-robot1": 1}})
    code, why = verdict(s)
    assert code == EXIT_DEGRADED and "agent-robot1 missed 1 ticks of the lockstep clock" in why
    paused = [{"action": "pause", "target": "robot1", "at_s": 20.0, "restart_s": 30.0}]
    assert verdict(summary([{**GS, "ticks": ticks()}], clock="lockstep", faults=paused,
                           lockstep={"misses": {"agent-robot1": 3}}))[0] == EXIT_OK


def test_verify_judges_a_run_directory_with_the_same_verdict(tmp_path, capsys):
    """Issue 20: ``verify`` said ok to runs that ``run`` had judged otherwise. On a run whose
    coordination and record pass every check of ``verify``'s own, the station's one skipped tick
    still makes it exit 6 with the verdict's words."""
    import json

    from pacekeeper.cli import main

    s = summary([{**GS, "ticks": ticks(skipped=1)}, {**AGENT, "ticks": ticks()}])
    s.update({"max_coordination_error_s": 0.05, "final_coordination_error_s": 0.001, "bound_violations": 0})
    (tmp_path / "summary.json").write_text(json.dumps(s))
    assert main(["verify", str(tmp_path)]) == EXIT_DEGRADED
    assert "DEGRADED: the ground station skipped 1 of 4,001 ticks" in capsys.readouterr().out
    s["scheduling"] = scheduling([{**GS, "ticks": ticks()}])
    (tmp_path / "summary.json").write_text(json.dumps(s))
    assert main(["verify", str(tmp_path)]) == EXIT_OK


def test_a_fault_explains_only_what_the_process_it_hit_lost():
    """robot2's agent killed: its own lost ticks are the fault's; robot1's agent falling behind
    is the machine's. A clock fault explains nobody's timing."""
    kill2 = [{"action": "kill", "target": "robot2", "at_s": 20.0, "restart_s": 30.0}]
    robot2 = {"process": "agent", "ids": ["robot2"], "incarnation": 1}
    ok = summary([{**GS, "ticks": ticks()}, {**robot2, "ticks": ticks(skipped=300, behind=4)}], faults=kill2)
    assert verdict(ok)[0] == EXIT_OK
    bad = summary([{**GS, "ticks": ticks()}, {**AGENT, "ticks": ticks(behind=4)}], faults=kill2)
    code, why = verdict(bad)
    assert code == EXIT_DEGRADED and "agent robot1 4 ticks" in why
    clock = [{"action": "clock", "target": "robot1", "offset_s": 0.5}]
    assert verdict(summary([{**GS, "ticks": ticks()}, {**AGENT, "ticks": ticks(behind=1)}], faults=clock))[0] == EXIT_DEGRADED
    packed = summary([{**GS, "ticks": ticks()}], clock="lockstep", faults=kill2,
                     lockstep={"misses": {"agent-robot1-to-robot2-x2": 5}})
    assert verdict(packed)[0] == EXIT_OK  # the process hosting robot2 is the one killed


def test_the_first_line_counts_the_vehicles_and_the_virtual_leader_apart_and_says_insecure():
    from pacekeeper.report.output import format_summary

    base = {"mission": "m", "runner": "network", "vehicles": 4, "duration_s": 80, "avoidance": True,
            "max_coordination_error_s": 0.06, "final_coordination_error_s": 1e-4, "pace_tracking_error": 0.003,
            "final_pace": 1.0, "bound_violations": 0, "collision_free": True,
            "tracking_error_m": {v: {"max": 0.05, "mean": 0.01} for v in ("r1", "r2", "r3")}}
    first = format_summary(base).splitlines()[0]
    assert first == "mission m (network, 3 vehicles and a virtual leader, 80 s, avoidance on)"
    assert "INSECURE" not in format_summary(base)
    assert "INSECURE (--insecure)" in format_summary({**base, "insecure": True}).splitlines()[1]
    alone = {**base, "vehicles": 2, "tracking_error_m": {"a": {"max": 0, "mean": 0}, "b": {"max": 0, "mean": 0}}}
    assert format_summary(alone).splitlines()[0] == "mission m (network, 2 vehicles, 80 s, avoidance on)"


def test_verify_alone_gives_the_runs_own_verdict_and_its_stricter_checks_are_asked_for(tmp_path, capsys):
    """The README's restart: a safe run whose robot1 lagged 12 s after its restart (2.4 m from its
    plan at worst, 0.2 m on the mean). ``run`` exits 0; ``verify`` alone exits 0 too and says no
    stricter check was asked; ``--strict`` fails it, naming each bound with max or mean."""
    import json

    from pacekeeper.cli import main

    s = summary([{**GS, "ticks": ticks()}, {**AGENT, "ticks": ticks()}],
                faults=[{"action": "kill", "target": "robot1", "at_s": 20.0, "restart_s": 30.0}])
    s.update({"max_coordination_error_s": 12.28, "final_coordination_error_s": 0.001, "bound_violations": 0,
              "tracking_error_m": {"robot1": {"max": 2.383, "mean": 0.2}}})
    (tmp_path / "summary.json").write_text(json.dumps(s))
    assert verdict(s)[0] == EXIT_OK
    assert main(["verify", str(tmp_path)]) == EXIT_OK
    out = capsys.readouterr().out
    assert "the run's verdict: ok" in out and "within 1 m of its plan on the mean" in out
    assert "checks beyond the verdict: none asked" in out
    assert main(["verify", str(tmp_path), "--strict"]) == 1
    out = capsys.readouterr().out
    assert "coordination error (the max after 1 s) <= 0.1 s" in out and "max coordination error 12.28 s" in out
    assert "tracking error (the max of each vehicle) <= 1 m" in out and "robot1: tracking error 2.383 m" in out
    assert main(["verify", str(tmp_path), "--max-coordination-error", "25"]) == EXIT_OK


def test_verify_says_distances_as_a_person_reads_them(tmp_path, capsys):
    import json

    from pacekeeper.cli import main

    s = summary([{**GS, "ticks": ticks()}], closest=0.3034666370752767)
    s.update({"max_coordination_error_s": 0.05, "final_coordination_error_s": 0.001, "bound_violations": 0})
    (tmp_path / "summary.json").write_text(json.dumps(s))
    assert main(["verify", str(tmp_path), "--strict"]) == EXIT_UNSAFE
    out = capsys.readouterr().out
    assert "closest to the obstacle robot1 0.303 m; separation 2.400 m (d_safe 0.4 m)" in out
    assert "0.3034666" not in out and "{" not in out


def test_a_runs_progress_says_how_fast_mission_time_moves_and_what_is_left():
    import io

    from pacekeeper.cli import Progress

    out = io.StringIO()  # not a terminal: a line every 10 %
    clock = iter([100.0, 100.0, 110.0, 130.0])  # start-up to 110 s, then 50 % of the mission in 20 s
    p = Progress("run m lockstep", out, duration_s=80.0, monotonic=lambda: next(clock))
    p(0.0)
    p(0.10)
    p(0.60)
    lines = out.getvalue().splitlines()
    # 50 % of 80 s in 20 s of wall time: 2 mission s a second; 32 s of mission left: 16 s
    assert lines[-1] == "run m lockstep:  60% (30.0 s, x2 mission s/s, ~16 s left)", lines

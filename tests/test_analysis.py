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
    # 0.1 s is five ticks at 50 Hz, well inside the 0.5 s freshness: once the first copies are
    # in (eq. 10 is measured from then on) the links stay fresh, so mu is the lossless mu;
    # counted as lost, as before, mu was 0
    assert _mu({"delay": {"mean_s": 0.1}}) == pytest.approx(clean, rel=1e-9)
    assert _mu({"delay": {"mean_s": 0.1, "jitter_s": 0.05}}) == pytest.approx(clean, rel=1e-9)
    # older on arrival than the freshness: never fresh, no exchange at all
    assert _mu({"delay": {"mean_s": 0.6}}) == pytest.approx(0.0, abs=1e-9)


def test_loss_lowers_mu_and_total_loss_removes_it():
    clean = _mu({"delay": {"mean_s": 0.0}})
    lossy = _mu({"loss": {"model": "bernoulli", "p": 0.3}})
    assert 0 < lossy <= clean
    assert _mu({"loss": {"model": "bernoulli", "p": 0.999}}, freshness_s=0.02) < 0.1 * clean


def _robots_on_one_circle(data: dict, n: int) -> dict:
    """The issue's mission: section 7.2 with n robots spread on its one 1.5 m circle."""
    import copy
    import math

    robot = data["vehicles"][1]
    data["vehicles"] = data["vehicles"][:1]
    for i in range(n):
        r = copy.deepcopy(robot)
        r["id"], r["mavlink"]["sysid"] = f"robot{i + 1}", i + 2
        r["trajectory"]["phase_rad"] = 2 * math.pi * i / n
        data["vehicles"].append(r)
    data["avoidance"]["protect"] = [v["id"] for v in data["vehicles"][1:]]
    return data


def test_conflicts_no_pace_can_keep_fail_check_naming_them(tmp_path, mission_72_data, capsys):
    """Twelve robots on one circle pass the obstacle's crossing 3.5 s apart; it needs about 1.8 s
    clear on each side, so robot 11 (case 2) and robot 3 (case 1) ask for leads that exclude each
    other. The simulator then finds 0.19 m; check now says so first."""
    import yaml

    from coordination.analysis import analyse
    from pacekeeper.cli import main

    data = _robots_on_one_circle(mission_72_data, 12)
    f = analyse(mission_from_dict(data), propose=False)["feasibility"]
    assert not f["feasible"]
    lo, hi = f["lead_interval_s"]
    assert lo > hi  # the two requirements, as leads: D >= lo and D <= hi
    assert set(f["binding"]) == {"robot3", "robot11"}
    assert f["conflicts"]["robot11"]["gamma_delta_needed_s"][1] == pytest.approx(-1.9, abs=0.06)
    assert f["conflicts"]["robot3"]["gamma_delta_needed_s"][0] == pytest.approx(1.9, abs=0.06)
    path = tmp_path / "twelve.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "error: the avoidance cannot keep every conflict" in out and "robot11" in out and "robot3" in out


def test_the_paper_mission_is_feasible_and_its_lead_interval_holds_the_nominal(mission_72_data):
    from coordination.analysis import analyse

    a = analyse(mission_from_dict(mission_72_data), propose=False)
    lo, hi = a["feasibility"]["lead_interval_s"]
    assert a["feasibility"]["feasible"] and lo < 0.0 < hi
    # robot 1 (case 2, gamma_safe -2 s, nominal -3.5 s) allows the fleet at most 1.5 s ahead
    assert hi == pytest.approx(1.5, abs=1e-9) and a["feasibility"]["binding"][1] == "robot1"


def test_a_conflict_beyond_what_the_pace_bounds_can_reach_is_infeasible(mission_72_data):
    """robot 1 asked to be 9 s behind the obstacle at t* = 36.5 s: eq. 19-20 give 7.1 s at most
    (and robot 2's case 1 then cannot hold either)."""
    from coordination.analysis import analyse, reachable_lead_s

    assert reachable_lead_s(36.5, 0.2, 0.1) == pytest.approx(0.2 * (36.5 - 1.0))
    mission_72_data["avoidance"]["vehicles"]["robot1"] = {"case": 2, "gamma_safe_s": -12.5}
    f = analyse(mission_from_dict(mission_72_data), propose=False)["feasibility"]
    assert not f["feasible"]
    assert any("robot1 needs the fleet 9.00 s behind" in p and "allow 7.10 s" in p for p in f["problems"])


def test_an_unstable_loop_fails_check_and_auto_is_proposed(tmp_path, mission_72_data, capsys):
    import yaml

    from pacekeeper.cli import main

    data = _robots_on_one_circle(mission_72_data, 12)
    data["avoidance"]["protect"] = ["robot1"]
    data["network"] = {"topology": "all_to_all"}
    data["gains"] = {"a": 0.25, "b": 1.5, "k": 0.5}  # the limit cycle
    path = tmp_path / "unstable.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "UNSTABLE" in out and "proposed (gains: auto)" in out  # searched without --detail: it is the fix
    assert "error: the coordination loop is unstable" in out


def test_eq25_takes_the_missions_real_initial_error():
    """Issue: what the user sees. Two vehicles 1.6 s apart at the start: ||x_TC(0)|| = ||Q gamma(0)||
    = 1.6 / sqrt(2) = 1.13 s (z(0) = 0, chi_I(0) = pace(0)); it used to be taken as 0."""
    from coordination.analysis import analyse, initial_error_norm

    data = minimal_mission()
    data["vehicles"][1]["initial"] = {"gamma_s": 1.6}
    m = mission_from_dict(data)
    assert initial_error_norm(m) == pytest.approx(1.6 / 2**0.5, rel=1e-12)
    th1 = analyse(m, propose=False)["theorem1"]
    assert th1["x_tc0_norm"] == pytest.approx(1.131, abs=1e-3) and not th1["eq25_ok"]
    data["vehicles"][1]["initial"] = {"gamma_dot": 1.1, "chi_i": 0.9}
    assert initial_error_norm(mission_from_dict(data)) == pytest.approx((0.1**2 + 0.1**2) ** 0.5, rel=1e-12)


def test_theorem1_takes_mu_at_most_one_and_check_says_so(mission_72_data):
    from coordination.analysis import analyse, format_analysis
    from coordination.graph import theorem1_rate_bound

    m = mission_from_dict(mission_72_data)
    a = analyse(m, propose=False)
    assert a["pe"]["mu_nominal"] == pytest.approx(4.0) and a["pe"]["mu_theorem"] == 1.0
    g = m.gains
    assert a["theorem1"]["rate_bound"] == pytest.approx(theorem1_rate_bound(g.a, g.b, 4, 1, 1.0, 1.0))
    assert "Theorem 1 takes mu = 1" in format_analysis(a)


def test_check_speaks_of_conflicts_only_with_an_obstacle_and_of_times_inside_the_mission(mission_71_data, mission_72_data):
    from coordination.analysis import analyse, format_analysis

    text = format_analysis(analyse(mission_from_dict(mission_71_data), propose=False))
    assert "conflict " not in text and "obstacle" not in text  # "deconfliction" (eq. 1) is not a conflict line
    a = analyse(mission_from_dict(mission_72_data), propose=False)
    assert 0.0 <= a["deconfliction"]["at_gamma_s"] <= mission_72_data["duration_s"]


def test_an_obstacle_deviation_beyond_theorem2_is_flagged(mission_72_data):
    from coordination.analysis import analyse, format_analysis

    a = analyse(mission_from_dict(mission_72_data), propose=False)
    t2 = a["theorem2"]["robot1"]
    assert t2["pace_o_dev_declared"] == pytest.approx(0.2) and t2["pace_o_max_allowed"] == pytest.approx(0.08, abs=1e-3)
    assert not t2["deviation_ok"] and "BEYOND it" in format_analysis(a)
    mission_72_data["obstacle"]["pace_dev_max"] = 0.05
    mission_72_data["obstacle"]["pace_profile"] = [{"t_s": 0, "pace": 1.0}, {"t_s": 15, "pace": 0.96}]
    assert analyse(mission_from_dict(mission_72_data), propose=False)["theorem2"]["robot1"]["deviation_ok"]


def _check(tmp_path, data, capsys, *extra):
    import yaml

    from pacekeeper.cli import main

    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    code = main(["check", str(path), *extra])
    return code, capsys.readouterr().out.strip().splitlines()


def test_check_fails_vehicles_that_collide_by_plan(tmp_path, capsys):
    """Two vehicles on one circle at the same phase: eq. 1 fails from the start (their starts
    overlap), exit 1, and the last line counts the errors."""
    data = minimal_mission()
    data["vehicles"][1]["trajectory"]["phase_rad"] = 0.0
    code, lines = _check(tmp_path, data, capsys)
    assert code == 1
    assert any(line.startswith("error: a and b start 0.000 m apart") for line in lines), lines
    assert lines[-1].endswith(": 1 error") or ": 1 error and" in lines[-1], lines[-1]


def test_check_fails_paths_that_meet_later(tmp_path, capsys):
    """b starts 3 m from a and flies onto a's hover point: apart at the start, inside d_safe
    later: an eq. 1 error naming the pair and the gamma."""
    data = minimal_mission()
    data["vehicles"] = [
        {"id": "a", "role": "leader", "trajectory": {"type": "hover", "position_m": [0, 0, 0]}},
        {"id": "b", "role": "follower", "trajectory": {"type": "line", "start_m": [3, 0, 0], "velocity_mps": [-0.5, 0, 0]}},
    ]
    code, lines = _check(tmp_path, data, capsys)
    assert code == 1
    assert any(line.startswith("error: a and b collide by plan") and "gamma 6" in line for line in lines), lines


def test_check_on_the_paper_missions_is_ok_with_warnings_in_plain_words(tmp_path, capsys, mission_72_data):
    code, lines = _check(tmp_path, mission_72_data, capsys)
    assert code == 0
    warnings = [line for line in lines if line.startswith("warning: ")]
    assert lines[-1].endswith(f": OK with {len(warnings)} warnings") and len(warnings) >= 3
    assert any("Theorem 2 keeps d_safe only up to 0.080" in w for w in warnings)
    assert not any(line.startswith("error: ") for line in lines)
    assert "(the gains gains: auto would choose: pacekeeper check --detail)" in lines
    code, lines = _check(tmp_path, mission_72_data, capsys, "--detail")
    assert code == 0 and any("proposed (gains: auto)" in line for line in lines)


def test_check_sitl_gives_each_vehicle_its_sitl_command_and_run_arguments(mission_72_data):
    """7.2's three rovers: ardurover with its airframe, one -I each, the mission's home with its
    heading, a signing key set over serial 0, the run's --vehicle / --vehicle-gcs on serial 1 / 2
    of that instance, both signed, and what the plan asks: 1.5 m at 0.15 rad/s at eq. 5's top
    rate 1.2 is 0.27 m/s and 10.3 deg/s."""
    import math

    from pacekeeper.deploy.sitl import format_sitl_plan, sitl_plan

    mission = mission_from_dict(mission_72_data)
    plan = sitl_plan(mission)
    assert [p["id"] for p in plan] == ["robot1", "robot2", "robot3"]
    for i, p in enumerate(plan):
        assert p["command"].startswith("ardurover -w --model rover ") and f" -I{i} " in p["command"]
        assert p["command"].endswith("--home 47.397742,8.545594,488,0")
        assert p["setup"] == f"tcp:127.0.0.1:{5760 + 10 * i}" and p["key"] == f"keys/{p['id']}.key"
        assert p["vehicle"] == f"{p['id']}=tcp:127.0.0.1:{5762 + 10 * i}"
        assert p["vehicle_gcs"] == f"{p['id']}=tcp:127.0.0.1:{5763 + 10 * i}"
        assert p["speed_mps"] == pytest.approx(1.5 * 0.15 * 1.2, rel=1e-3)
        assert p["turn_rate_radps"] == pytest.approx(0.15 * 1.2, rel=1e-2)
        assert any(q.startswith("CRUISE_SPEED >= 0.27") for q in p["params"])
    text = format_sitl_plan(mission, "m.yaml")
    assert "pacekeeper keys new keys/robot1.key && pacekeeper keys setup --vehicle tcp:127.0.0.1:5760 " in text
    assert ("pacekeeper run m.yaml --speedup 1 --vehicle robot1=tcp:127.0.0.1:5762 --vehicle-gcs "
            "robot1=tcp:127.0.0.1:5763 --signing-key robot1=keys/robot1.key") in text
    assert math.degrees(plan[0]["turn_rate_radps"]) == pytest.approx(10.3, abs=0.1)

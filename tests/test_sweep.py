"""Issue: Monte Carlo at scale, item 1 and item 4: ``pacekeeper sweep``, its statistics, its
reproducibility and the same sweep on a two-worker Dask LocalCluster."""

from __future__ import annotations

import csv
import json

import pytest

from coordination.mission import MissionError
from pacekeeper.sweep import Axis, grid_points, one_run, run_sweep, wilson_interval

from .conftest import minimal_mission


def test_wilson_interval_against_its_closed_form():
    z = 1.959963984540054
    # k = 0: [0, z^2 / (n + z^2)]
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z * z / (10 + z * z), rel=1e-12)
    # k = n mirrors it
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(10 / (10 + z * z), rel=1e-12)
    # 5 of 10: the textbook 0.2366 to 0.7634
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-5) and hi == pytest.approx(0.76341, abs=1e-5)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_grid_axes_read_values_as_yaml_and_combine_last_fastest():
    a = Axis.parse("network.faults.default.loss.p=0,1e-5,0.3")
    assert a.values == (0, 1e-5, 0.3)
    pts = grid_points([a, Axis.parse("gains.a=1,2")])
    assert len(pts) == 6 and pts[0] == {"network.faults.default.loss.p": 0, "gains.a": 1}
    assert pts[1] == {"network.faults.default.loss.p": 0, "gains.a": 2}


def sweep_data() -> dict:
    data = minimal_mission(duration_s=4, network={"faults": {"default": {"loss": {"model": "bernoulli", "p": 0.1}}}})
    data["vehicles"][1]["initial"] = {"gamma_s": 0.5}  # the follower starts half a second ahead: an error to remove
    return data


@pytest.mark.timeout(120)
def test_every_run_is_its_grid_point_and_seed_alone(tmp_path):
    """The two robots fly 3 m apart on their circle: with d_safe 5 m every run violates it; with
    0.4 m none does. Each row is what one run of its point and seed gives on its own."""
    data = sweep_data()
    axes = [Axis.parse("d_safe_m=0.4,5"), Axis.parse("network.faults.default.loss.p=0,0.3")]
    seen = []
    res = run_sweep(data, axes, [1, 2, 3], progress=lambda done, total: seen.append((done, total)))
    assert len(res["runs"]) == 12 and seen[-1] == (12, 12)
    stats = {(s["d_safe_m"], s["network.faults.default.loss.p"]): s for s in res["stats"]}
    assert stats[(0.4, 0)]["violations"] == 0 and stats[(5, 0.3)]["violations"] == 3
    assert stats[(5, 0.3)]["violation_probability"] == 1.0
    assert stats[(5, 0.3)]["wilson95_low"] == pytest.approx(wilson_interval(3, 3)[0])
    row = res["runs"][4]  # point 1 (d_safe 0.4, loss 0.3), seed 2
    assert (row["point"], row["seed"]) == (1, 2)
    assert {"point": 1, **one_run(data, res["points"][1], 2)} == row
    lossy = [r["max_coordination_error_s"] for r in res["runs"] if r["point"] == 1]
    assert len(set(lossy)) > 1  # the seeds differ: each fixes its own loss draws


@pytest.mark.timeout(120)
def test_cli_sweep_writes_the_table_csv_and_plot(tmp_path, capsys):
    import yaml

    from pacekeeper.cli import main

    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(sweep_data()))
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--grid", "d_safe_m=0.4,5", "--seeds", "2", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "P(violation)" in text and "Wilson 95 %" in text
    with (out / "runs.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["d_safe_m"], r["seed"]) for r in rows] == [("0.4", "1"), ("0.4", "2"), ("5", "1"), ("5", "2")]
    assert set(rows[0]) >= {"min_obstacle_distance_m", "min_separation_m", "max_coordination_error_s",
                            "collision_free", "safe_state_engagements"}
    points = json.loads((out / "summary.json").read_text())["points"]
    assert [p["violations"] for p in points] == [0, 2]
    assert (out / "violation_probability.png").stat().st_size > 0 and (out / "points.csv").exists()
    # a bad value names the grid point and the field
    assert main(["sweep", str(path), "--grid", "gains.a=-1", "--seeds", "1", "--out", str(out), "--quiet"]) == 2
    assert "gains.a: must be > 0" in capsys.readouterr().err


def test_a_bad_grid_is_refused_before_any_run():
    with pytest.raises(MissionError, match="gains.b"):
        run_sweep(sweep_data(), [Axis.parse("gains.b=1,-2")], [1])


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_the_sweep_on_a_two_worker_local_cluster_equals_the_sweep_here():
    pytest.importorskip("dask.distributed")
    data = sweep_data()
    axes = [Axis.parse("network.faults.default.loss.p=0.1,0.3")]
    here = run_sweep(data, axes, [1, 2, 3])
    there = run_sweep(data, axes, [1, 2, 3], scheduler="local", chunk_runs=1)
    assert there["runs"] == here["runs"] and there["stats"] == here["stats"]


def test_the_sweep_progress_says_no_eta_before_it_knows_one():
    import io

    from pacekeeper.sweep import SweepProgress

    t = [0.0]
    out = io.StringIO()
    p = SweepProgress(out, clock=lambda: t[0])
    p(0, 10)
    assert "ETA" not in out.getvalue() and "nan" not in out.getvalue()
    t[0] = 4.0
    p(2, 10)
    assert out.getvalue().rstrip().endswith("2/10 runs, 4 s, ETA 16 s")


def test_a_sweep_says_when_its_seeds_cannot_differ_and_never_rounds_a_violation_up(tmp_path, capsys):
    from pacekeeper.cli import main
    from pacekeeper.sweep import Axis, _down, grid_points, seedless_points

    from .conftest import minimal_mission

    data = minimal_mission(duration_s=1)  # no link faults, a fixed graph: a seed draws nothing
    lossy = [Axis.parse("network.faults.default.loss.p=0,0.3")]
    assert seedless_points(data, []) == grid_points([])
    assert seedless_points(data, lossy) == [{"network.faults.default.loss.p": 0}]
    path = tmp_path / "m.yaml"
    import yaml

    path.write_text(yaml.safe_dump(data))
    assert main(["sweep", str(path), "--seeds", "3", "--quiet", "--out", str(tmp_path / "s")]) == 0
    assert "at 1 of 1 grid points the mission has nothing random" in capsys.readouterr().err
    assert main(["sweep", str(path), "--seeds", "1", "--quiet", "--out", str(tmp_path / "t")]) == 0
    assert "nothing random" not in capsys.readouterr().err
    assert _down(0.39999) == "0.399" and _down(0.4) == "0.400" and _down(1.2346) == "1.234"

"""What the figures show (issue: what the user sees): limits, labels and series, read from the
matplotlib objects, not pixels; and what run.mcap holds, read back with the MCAP reader."""

from __future__ import annotations

import copy

import matplotlib.pyplot as plt
import numpy as np
import pytest

from coordination.mission import mission_from_dict
from pacekeeper.report import plots
from sim.simulator import Options, simulate


@pytest.fixture(scope="module")
def run72():
    from .conftest import load_yaml

    mission = mission_from_dict(load_yaml("paper-7.2-collision-avoidance.yaml"))
    return simulate(mission, Options())  # with the run without avoidance beside it


@pytest.fixture(scope="module")
def figs(run72):
    out = plots.figures(run72)
    yield out
    for fig in out.values():
        plt.close(fig)


def labels(ax) -> list[str]:
    return ax.get_legend_handles_labels()[1]


def test_obstacle_distance_is_zoomed_to_d_safe_with_the_run_without_avoidance(run72, figs):
    ax = figs["obstacle_distance.png"].axes[0]
    d_safe = run72.mission.d_safe_m
    lo, hi = ax.get_ylim()
    # the range that matters: 0.51 m against 0.04 m without avoidance is visible (the paths span 20 m)
    assert lo == 0.0 and hi <= max(plots.ZOOM_D_SAFE * d_safe, 2 * 0.8) and hi >= 0.52
    names = labels(ax)
    assert f"d_safe = {d_safe:g} m" in names
    base = next(line for line in ax.get_lines() if line.get_label().startswith("robot1 without avoidance"))
    mine = next(line for line in ax.get_lines() if line.get_label().startswith("robot1: closest"))
    assert np.nanmin(base.get_ydata()) < d_safe < np.nanmin(mine.get_ydata())


def test_every_number_on_the_obstacle_figure_is_the_summarys_and_no_label_can_overlap(run72, figs):
    """The closest approaches are the summary's numbers (issue 23: the figure said 0.844 m where
    the summary said 0.840 m), each marked with a point on its curve; they are in the legend, so
    no two labels can overlap (there is no free text on the figure at all)."""
    ax = figs["obstacle_distance.png"].axes[0]
    assert len(ax.texts) == 0
    said = run72.summary["min_obstacle_distance_m"]
    base = run72.baseline.summary["min_obstacle_distance_m"]
    names = labels(ax)
    for vid in ("robot1", "robot2", "robot3"):
        label = next(n for n in names if n.startswith(f"{vid}: closest "))
        assert label.startswith(f"{vid}: closest {said[vid]:.3f} m at ")
        curve = next(line for line in ax.get_lines() if line.get_label() == label)
        dot = next(line for line in ax.get_lines() if line.get_gid() == f"closest:{vid}")
        assert dot.get_ydata()[0] == pytest.approx(np.nanmin(curve.get_ydata()))
        assert dot.get_ydata()[0] == pytest.approx(said[vid], abs=0.01)  # the tick sample of the truth's minimum
    assert f"robot1 without avoidance: closest {base['robot1']:.3f} m" in names
    assert any(line.get_gid() == "closest:robot1:without" for line in ax.get_lines())


def test_a_figure_without_data_says_why(run72):
    """gamma_delta never recorded (issue 23: only the gamma_safe lines and a legend of curves not
    drawn), the leader's record sparse (the followers' errors vanished): a note, or the curves."""
    r = copy.copy(run72)
    rec = copy.copy(run72.record)
    rec.gamma_delta_s = np.full_like(rec.gamma_delta_s, np.nan)
    rec.gamma = rec.gamma.copy()
    lead = r.roles.index("leader")
    rec.gamma[1::2, lead] = np.nan  # every other tick of the leader missing
    r.record = rec
    out = plots.figures(r)
    try:
        ax = out["gamma_delta.png"].axes[0]
        assert [t.get_gid() for t in ax.texts] == ["empty"] and "no gamma_delta recorded" in ax.texts[0].get_text()
        assert not any(n.startswith(("gamma_safe", "gamma_delta")) for n in labels(ax))
        ax = out["coordination_error.png"].axes[0]
        errors = [line for line in ax.get_lines() if line.get_label().startswith("gamma_robot")]
        assert len(errors) == 3 and all(np.isfinite(line.get_ydata()[1:-1]).all() for line in errors)
        assert not [t for t in ax.texts if t.get_gid() == "empty"]
    finally:
        for fig in out.values():
            plt.close(fig)


def test_paths_are_framed_on_the_vehicles_not_the_obstacles_line(run72, figs):
    """7.2's robots fly a 1.5 m circle, its obstacle a 34 m line: the frame is the robots'."""
    ax = figs["paths.png"].axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x1 - x0 < 6.0 and y1 - y0 < 6.0
    pos = run72.record.pos_enu_m
    for i in (i for i in range(len(run72.ids)) if not run72.virtual[i]):
        p = pos[:, i, :2]
        assert x0 <= np.nanmin(p[:, 0]) and np.nanmax(p[:, 0]) <= x1
        assert y0 <= np.nanmin(p[:, 1]) and np.nanmax(p[:, 1]) <= y1
    ob = next(line for line in ax.get_lines() if line.get_label().startswith("obstacle"))
    assert np.ptp(ob.get_xdata()[np.isfinite(ob.get_xdata())]) > 20.0  # drawn whole, clipped by the frame


def test_snapshots_are_the_papers_figure_6(run72, figs):
    fig = figs["snapshots.png"]
    axes = [a for a in fig.axes if a.get_title().startswith("t = ")]
    assert len(axes) == 3
    times = [float(a.get_title().split()[2]) for a in axes]
    assert times == sorted(times) and times[-1] == pytest.approx(run72.mission.duration_s)
    for ax in axes:
        assert {t.get_text() for t in ax.texts} >= {"robot1", "robot2", "robot3"}
        discs = [p for p in ax.patches if isinstance(p, plots.Circle)]
        assert len(discs) == 1 and discs[0].get_radius() == pytest.approx(run72.mission.d_safe_m)
        assert ax.get_aspect() == 1.0
        # zoomed on the fleet, not the 20 m the obstacle's path spans
        assert np.ptp(ax.get_xlim()) < 25


def test_lines_that_overlap_differ_in_style(figs):
    for name in ("pace.png", "virtual_times.png", "coordination_error.png"):
        ax = figs[name].axes[0]
        styled = [(line.get_color(), str(line.get_linestyle()), line.get_marker()) for line in ax.get_lines()
                  if line.get_label().startswith(("gamma", "robot", "leader"))]
        assert len(styled) >= 3 and len(set(styled)) == len(styled), name


def test_an_outage_is_a_shaded_span_and_the_spread_has_no_gap(run72):
    r = copy.copy(run72)
    rec = copy.copy(run72.record)
    rec.gamma = rec.gamma.copy()
    i = r.ids.index("robot3")
    down = (rec.t_s >= 20.0) & (rec.t_s < 30.0)
    rec.gamma[down, i] = np.nan  # robot3's agent down from 20 s to 30 s
    r.record = rec
    out = plots.figures(r)
    try:
        ax = out["coordination_error.png"].axes[0]
        assert "robot3: agent down" in labels(ax)
        span = next(p for p in ax.patches if p.get_label() == "robot3: agent down")
        x0, x1 = span.get_x(), span.get_x() + span.get_width()
        assert x0 == pytest.approx(20.0, abs=0.11) and x1 == pytest.approx(30.0, abs=0.11)
        spread = next(line for line in ax.get_lines() if line.get_label().startswith("max_ij"))
        assert np.all(np.isfinite(spread.get_ydata()))
        assert plots.outages(rec.t_s, rec.gamma[:, i]) == [(pytest.approx(20.0, abs=0.11), pytest.approx(30.0, abs=0.11))]
    finally:
        for fig in out.values():
            plt.close(fig)


def test_the_run_page_puts_the_summary_beside_every_figure(tmp_path, run72):
    written = plots.plot_run(tmp_path, run72)
    page = (tmp_path / "report.html").read_text()
    pngs = [p.name for p in written if p.suffix == ".png"]
    assert "snapshots.png" in pngs and "obstacle_distance.png" in pngs
    for name in pngs:
        assert f'src="{name}"' in page and (tmp_path / name).stat().st_size > 0
    assert "collision free: yes" in page and "run.mcap" in page


def test_run_mcap_reads_back_with_every_channel_and_tick(tmp_path, run72):
    import json

    from mcap.reader import make_reader

    from pacekeeper.report.foxglove_view import TOPICS, write_mcap

    path = write_mcap(tmp_path / "run.mcap", run72.mission, run72.ids, run72.record,
                      [{"t_s": 0.0, "event": "start", "who": "t"}, {"t_s": 20.0, "event": "hold", "who": "robot1"}])
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
        assert set(counts) == set(TOPICS) and counts["/events"] == 2
        ticks = run72.record.t_s.size
        assert all(counts[t] == ticks for t in ("/scene", "/gamma", "/pace", "/distances"))
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schemas["/scene"] == "foxglove.SceneUpdate" and schemas["/events"] == "foxglove.Log"
        last = None
        for _, channel, message in reader.iter_messages(topics=["/distances"]):
            last = json.loads(message.data)
    i = run72.ids.index("robot1")
    end = float(np.linalg.norm(run72.record.pos_enu_m[-1, i] - run72.record.obstacle_enu_m[-1]))
    assert last["obstacle_robot1"] == pytest.approx(end) and last["d_safe_m"] == run72.mission.d_safe_m


def test_a_run_replaces_the_whole_run_directory_and_never_empties_another(tmp_path, run72):
    """Issue: what the user sees. An earlier run's files (a figure this run does not make, its
    logs) are gone after the next run into the same directory; a directory that holds no run is
    refused, not emptied."""
    from records.run_dir import RunDirError
    from pacekeeper.report.output import write_run

    out = tmp_path / "run"
    write_run(out, run72.mission, run72, plots=False)
    (out / "separation.png").write_text("an older run's figure")
    (out / "logs").mkdir()
    (out / "logs" / "agent-robot1.log").write_text("an older run's log")
    write_run(out, run72.mission, run72, plots=False)
    assert not (out / "separation.png").exists() and not (out / "logs").exists()
    assert {p.name for p in out.iterdir()} == {"mission.yaml", "parts", "timeseries.csv", "summary.json", "run.mcap"}
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(RunDirError, match="holds no earlier run"):
        write_run(mine, run72.mission, run72, plots=False)
    assert (mine / "thesis.tex").read_text() == "precious"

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
    assert f"d_safe = {d_safe:g} m" in names and "robot1 without avoidance" in names
    assert {"robot1", "robot2", "robot3"} <= set(names)
    base = next(line for line in ax.get_lines() if line.get_label() == "robot1 without avoidance")
    assert np.nanmin(base.get_ydata()) < d_safe < np.nanmin(
        next(line for line in ax.get_lines() if line.get_label() == "robot1").get_ydata())
    notes = [t.get_text() for t in ax.texts]
    assert any(n.startswith("robot1 0.5") for n in notes) and any(n.startswith("without avoidance 0.0") for n in notes)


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
    from fleetlink.runtime import RunDirError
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

"""``pacekeeper sweep MISSION``: a grid over mission fields times seeds, each run the
single-process simulator's, reproducible from its grid point and seed alone.

    pacekeeper sweep configs/paper-7.2-collision-avoidance.yaml \\
        --grid network.faults.default.loss.p=0,0.1,0.3 --grid gains.a=1,2 --seeds 20

Writes ``runs.csv`` (one row per run), ``points.csv`` and ``summary.json`` (per grid point: runs,
violations of d_safe, the violation probability with its Wilson 95 % interval) and
``violation_probability.png``. The runs go through the batched simulator (``simulate_batch``), many
runs in one vectorised step, each bit for bit what it gives alone. With ``--scheduler ADDRESS`` the runs go to a Dask distributed
cluster (``--scheduler local``: a LocalCluster on this machine), and come back in order.
"""

from __future__ import annotations

import copy
import csv
import itertools
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from coordination.mission import mission_from_dict
from pacekeeper.missionfile import apply_overrides, parse_override, read_mission_data

WILSON_Z = 1.959963984540054  # the normal quantile of a two-sided 95 % interval
RUN_COLUMNS = ("point", "seed", "min_obstacle_distance_m", "min_separation_m", "max_coordination_error_s",
               "collision_free", "safe_state_engagements")


class SweepError(ValueError):
    """A sweep that cannot be run (a bad grid, no seeds)."""


@dataclass(frozen=True)
class Axis:
    field: str
    values: tuple  # each read as YAML, as --set reads it

    @classmethod
    def parse(cls, text: str) -> "Axis":
        """``field.path=v1,v2,...``"""
        if "=" not in text:
            raise SweepError(f"--grid {text}: expected field=v1,v2,... e.g. gains.a=1,2")
        field, values = text.split("=", 1)
        items = [v.strip() for v in values.split(",") if v.strip()]
        if not field.strip() or not items:
            raise SweepError(f"--grid {text}: expected field=v1,v2,... e.g. gains.a=1,2")
        return cls(field.strip(), tuple(parse_override(f"{field.strip()}={v}")[1] for v in items))


def grid_points(axes: list[Axis]) -> list[dict]:
    """Every combination of the axes' values, the last axis fastest (field -> value)."""
    return [dict(zip([a.field for a in axes], combo)) for combo in itertools.product(*[a.values for a in axes])]


def wilson_interval(k: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson's score interval for a binomial proportion k/n (Wilson 1927): unlike the normal
    approximation it stays inside [0, 1] and is not empty at k = 0 or k = n."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # at k = 0 (k = n) the bound is 0 (1) exactly; the sum would round it a hair away
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def point_data(data: dict, point: dict) -> dict:
    """The mission data at one grid point (a copy: ``data`` is shared by every run)."""
    d = copy.deepcopy(data)
    apply_overrides(d, [f"{k}={json.dumps(v)}" for k, v in point.items()])
    return d


def run_mission(data: dict, point: dict, seed: int):
    """The mission of one run: ``data`` at a grid point, with its seed."""
    d = point_data(data, point)
    d["seed"] = seed
    return mission_from_dict(d, "<sweep>")


def run_row(summary: dict, seed: int) -> dict:
    """A run's row of runs.csv from its summary."""
    obstacle = [v for v in (summary.get("min_obstacle_distance_m") or {}).values() if v is not None]
    return {"seed": seed, "min_obstacle_distance_m": min(obstacle) if obstacle else None,
            "min_separation_m": summary.get("min_separation_m"),
            "max_coordination_error_s": summary.get("max_coordination_error_s"),
            "collision_free": bool(summary.get("collision_free")),
            "safe_state_engagements": int((summary.get("safe_state") or {}).get("engagements", 0))}


def one_run(data: dict, point: dict, seed: int) -> dict:
    """The simulator's run of ``data`` at one grid point and seed, alone: its row of runs.csv.
    Pure in its arguments (the seed fixes every fault draw), so any worker gives the same row."""
    from sim.simulator import Options, simulate

    return run_row(simulate(run_mission(data, point, seed), Options(baseline=False, record=False)).summary, seed)


def _chunk(data: dict, jobs: list, progress: Callable[[float], None] | None = None, kernel: str = "auto") -> list[dict]:
    """One batch of the batched simulator: every job's run advanced together, each bit for bit
    what it gives alone (``one_run``)."""
    from sim.simulator import simulate_batch

    results = simulate_batch([run_mission(data, p, seed) for _, p, seed in jobs], progress=progress, kernel=kernel)
    return [{"point": i, **run_row(r.summary, seed)} for (i, p, seed), r in zip(jobs, results)]


BATCH_RUNS = 1000  # runs per batch: the per-tick cost is shared by more runs, memory grows with them


def run_sweep(data: dict, axes: list[Axis], seeds: list[int], *, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None, chunk_runs: int | None = None,
              kernel: str = "auto") -> dict:
    """Every run of the grid times the seeds, in order (grid point, then seed), in this process
    or on a Dask cluster, in batches of ``chunk_runs`` runs (default ``BATCH_RUNS`` here; on a
    cluster, see ``_on_dask``); and the statistics per grid point."""
    if not seeds:
        raise SweepError("--seeds: at least one seed")
    points = grid_points(axes) if axes else [{}]
    for p in points:  # a bad value fails here, once, naming the field, not in a worker
        mission_from_dict(point_data(data, p), f"--grid {', '.join(f'{k}={v}' for k, v in p.items())}")
    jobs = [(i, p, seed) for i, p in enumerate(points) for seed in seeds]
    if chunk_runs is not None and chunk_runs < 1:
        raise SweepError(f"--batch: at least one run per batch (got {chunk_runs})")
    rows: list[dict] = []
    if scheduler is None:
        for c in _chunks(jobs, chunk_runs or BATCH_RUNS):
            done = len(rows)
            inner = None if progress is None else (
                lambda f, done=done, size=len(c): progress(min(done + int(f * size), done + size - 1), len(jobs)))
            rows += _chunk(data, c, inner, kernel)
            if progress is not None:
                progress(len(rows), len(jobs))
    else:
        rows = _on_dask(scheduler, data, jobs, chunk_runs, progress, kernel)
    return {"points": points, "seeds": seeds, "runs": rows, "stats": point_stats(points, rows)}


def _chunks(jobs: list, size: int) -> list[list]:
    return [jobs[i:i + size] for i in range(0, len(jobs), size)]


def _on_dask(scheduler: str, data: dict, jobs: list, chunk_runs: int | None, progress, kernel: str) -> list[dict]:
    """The jobs in batches on a Dask distributed cluster (``local``: a LocalCluster of two
    workers), merged back in their order whatever order they finish in. Without ``chunk_runs``,
    four batches per worker (so a slow worker does not hold the end), at most ``BATCH_RUNS``."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise SweepError("--scheduler needs Dask: python3 -m pip install -e '.[cluster]'") from None
    logging.getLogger("distributed").setLevel(logging.WARNING)  # its start and stop, line by line, are noise here

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1",
                           silence_logs=logging.WARNING) if scheduler == "local" else None
    try:
        with Client(cluster if cluster is not None else scheduler) as client:
            workers = max(1, len(client.scheduler_info().get("workers", {})))
            chunks = _chunks(jobs, chunk_runs or max(1, min(BATCH_RUNS, math.ceil(len(jobs) / (4 * workers)))))
            total = len(jobs)
            shared = client.scatter(data, broadcast=True)
            futures = [client.submit(_chunk, shared, c, None, kernel, pure=False) for c in chunks]
            order = {f.key: i for i, f in enumerate(futures)}
            done: dict[int, list] = {}
            for fut in as_completed(futures):
                done[order[fut.key]] = fut.result()
                if progress is not None:
                    progress(sum(len(v) for v in done.values()), total)
            return [row for i in range(len(chunks)) for row in done[i]]
    finally:
        if cluster is not None:
            cluster.close()


def point_stats(points: list[dict], rows: list[dict]) -> list[dict]:
    out = []
    for i, p in enumerate(points):
        mine = [r for r in rows if r["point"] == i]
        k = sum(not r["collision_free"] for r in mine)
        lo, hi = wilson_interval(k, len(mine))
        dist = [r["min_obstacle_distance_m"] for r in mine if r["min_obstacle_distance_m"] is not None]
        out.append({"point": i, **p, "runs": len(mine), "violations": k,
                    "violation_probability": k / len(mine) if mine else None, "wilson95_low": lo,
                    "wilson95_high": hi, "min_obstacle_distance_m": min(dist) if dist else None})
    return out


def write_sweep(out: Path, result: dict, axes: list[Axis], mission_name: str) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fields = [a.field for a in axes]
    with (out / "runs.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*fields, *RUN_COLUMNS])
        for r in result["runs"]:
            p = result["points"][r["point"]]
            w.writerow([*[p[f] for f in fields], *[r[c] for c in RUN_COLUMNS]])
    cols = ["point", *fields, "runs", "violations", "violation_probability", "wilson95_low", "wilson95_high",
            "min_obstacle_distance_m"]
    with (out / "points.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for s in result["stats"]:
            w.writerow([s[c] for c in cols])
    (out / "summary.json").write_text(json.dumps({"mission": mission_name, "grid": {a.field: list(a.values)
                                                                                    for a in axes},
                                                  "seeds": result["seeds"], "points": result["stats"]}, indent=2))
    return [out / "runs.csv", out / "points.csv", out / "summary.json", plot_sweep(out, result, axes)]


def plot_sweep(out: Path, result: dict, axes: list[Axis]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stats = result["stats"]
    labels = [", ".join(f"{a.field.split('.')[-1]}={s[a.field]}" for a in axes) or "mission" for s in stats]
    p = [s["violation_probability"] for s in stats]
    lo = [s["violation_probability"] - s["wilson95_low"] for s in stats]
    hi = [s["wilson95_high"] - s["violation_probability"] for s in stats]
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(stats) + 2), 4), layout="constrained")
    ax.errorbar(range(len(stats)), p, yerr=[lo, hi], fmt="o", capsize=4, label="P(any distance < d_safe), Wilson 95 %")
    ax.set_xticks(range(len(stats)), labels, rotation=30, ha="right", fontsize=7)
    ax.set(ylim=(-0.02, 1.02), ylabel="violation probability", title=f"{len(result['seeds'])} seeds per grid point")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    path = out / "violation_probability.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def seedless_points(data: dict, axes: list[Axis]) -> list[dict]:
    """The grid points whose mission has nothing a seed draws (no link fault, no random graph):
    all their seeds give the same run."""
    out = []
    for point in grid_points(axes):
        net = run_mission(data, point, 1).network
        if not net.faults.any and net.topology != "random":
            out.append(point)
    return out


def _down(x: float) -> str:
    """A distance to 3 decimals, rounded down: 0.39999 at d_safe 0.4 prints 0.399, never 0.400."""
    return f"{math.floor(x * 1000.0) / 1000.0:.3f}"


def format_table(result: dict, axes: list[Axis]) -> str:
    fields = [a.field for a in axes]
    head = [*fields, "runs", "violations", "P(violation)", "Wilson 95 %", "min obstacle [m]"]
    rows = [[*[str(s[f]) for f in fields], str(s["runs"]), str(s["violations"]), f"{s['violation_probability']:.3f}",
             f"[{s['wilson95_low']:.3f}, {s['wilson95_high']:.3f}]",
             "n/a" if s["min_obstacle_distance_m"] is None else _down(s["min_obstacle_distance_m"])]
            for s in result["stats"]]
    width = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, width))  # noqa: E731
    return "\n".join([line(head), *map(line, rows)])


class SweepProgress:
    """Runs done, of how many, and the time left at the pace so far (stderr)."""

    def __init__(self, stream, clock=time.monotonic):
        self.stream, self.clock, self.start = stream, clock, clock()

    def __call__(self, done: int, total: int) -> None:
        elapsed = self.clock() - self.start
        # the time left only once a run has finished: before, there is no pace to go by
        eta = f", ETA {elapsed / done * (total - done):.0f} s" if done else ""
        end = "\n" if done >= total else ""
        self.stream.write(f"\rsweep: {done}/{total} runs, {elapsed:.0f} s{eta}   {end}")
        self.stream.flush()


def load_sweep_data(path: str) -> dict:
    """The mission file's data, validated once as it is (a bad file is named before any run)."""
    data = read_mission_data(path)
    mission_from_dict(copy.deepcopy(data), str(path))
    return data

"""Sweep throughput: seeds per second of the paper-7.2 mission (30 % loss, 100 ms delay) in the
simulator, side by side in one run (issue 13): one run at a time; batched in this process, with
the compiled kernels and with the numpy path; batched on a two-worker Dask LocalCluster. Also
the issue's target: the time of ``--seeds`` batched runs against one run alone.

    python3 bench/sweep_throughput.py [--seeds 1000] [--single 20]

Prints a table and writes bench/results/sweep_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from pacekeeper.missionfile import read_mission_data  # noqa: E402
from pacekeeper.sweep import Axis, one_run, run_mission, run_sweep  # noqa: E402
from sim.simulator import Options, kernels_available, simulate, simulate_batch  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
AXES = ["network.faults.default.loss.p=0.3", "network.faults.default.delay.mean_s=0.1"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000, help="seeds for the batched ways (default 1000)")
    ap.add_argument("--single", type=int, default=20, help="seeds for the one-at-a-time way (default 20)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    data = read_mission_data(ROOT / "configs" / "paper-7.2-collision-avoidance.yaml")
    axes = [Axis.parse(a) for a in AXES]
    point = {a.field: a.values[0] for a in axes}
    fast = kernels_available()
    simulate(run_mission(data, point, 1), Options(baseline=False, record=False))  # imports, compiled kernels warm

    rows = []

    def row(way, seeds, wall, violations):
        rows.append({"way": way, "seeds": seeds, "wall_s": wall, "seeds_per_s": seeds / wall, "violations": violations})
        print(f"{way:44} {seeds:6d} {wall:8.1f} {seeds / wall:8.2f}", flush=True)

    print(f"{'way':44} {'seeds':>6} {'wall s':>8} {'seeds/s':>8}")
    single = list(range(1, args.single + 1))
    t0 = time.perf_counter()
    alone = [one_run(data, point, s) for s in single]
    row("one at a time, this process", len(single), time.perf_counter() - t0,
        sum(not r["collision_free"] for r in alone))
    seeds = list(range(1, args.seeds + 1))
    for way, kernel in (("batched, this process, compiled kernels", "numba"), ("batched, this process, numpy", "numpy")):
        if kernel == "numba" and not fast:
            continue
        missions = [run_mission(data, point, s) for s in seeds]
        t0 = time.perf_counter()
        results = simulate_batch(missions, kernel=kernel)
        wall = time.perf_counter() - t0
        row(way, len(seeds), wall, sum(not r.summary["collision_free"] for r in results))
        same = all(results[i].summary["min_obstacle_distance_m"] == simulate(
            missions[i], Options(baseline=False, record=False, kernel=kernel)).summary["min_obstacle_distance_m"]
            for i in (0, len(seeds) // 2, len(seeds) - 1))
        rows[-1]["same_as_alone_checked"] = same
    t0 = time.perf_counter()
    res = run_sweep(data, axes, seeds, scheduler="local")
    row("batched, two-worker LocalCluster", len(seeds), time.perf_counter() - t0, res["stats"][0]["violations"])

    # the target: N seeds batched in at most 10x the time of one run
    one = min(_timed(lambda: simulate(run_mission(data, point, 1), Options(baseline=False, record=False)))
              for _ in range(3))
    batched = rows[1]["wall_s"]
    print(f"one run alone {one:.2f} s; {args.seeds} seeds batched {batched:.1f} s = {batched / one:.1f}x one run "
          f"(target <= 10x); cluster speed-up over one process {batched / rows[-1]['wall_s']:.2f}x on {os.cpu_count()} "
          "cores, its start-up included")
    out = ROOT / "bench" / "results" / "sweep_throughput.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({
        "benchmark": "sweep_throughput", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(),
                    "processor": platform.processor() or platform.machine(), "platform": platform.platform()},
        "mission": "paper-7.2-collision-avoidance", "grid_point": point, "one_run_s": one,
        "batched_over_one_run": batched / one, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()

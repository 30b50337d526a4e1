"""Sweep throughput: seeds per second of the paper-7.2 mission (30 % loss, 100 ms delay) in the
simulator, one at a time in this process and on a two-worker Dask LocalCluster, side by side in
one run (issue 13; the batched simulation is not built yet, so it has no row).

    python3 bench/sweep_throughput.py [--seeds 8]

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

from pacekeeper.missionfile import read_mission_data  # noqa: E402
from pacekeeper.sweep import Axis, run_sweep  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8, help="seeds per way (default 8)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    data = read_mission_data(ROOT / "configs" / "paper-7.2-collision-avoidance.yaml")
    axes = [Axis.parse("network.faults.default.loss.p=0.3"), Axis.parse("network.faults.default.delay.mean_s=0.1")]
    seeds = list(range(1, args.seeds + 1))
    rows = []
    for way, scheduler, chunk in (("one at a time, this process", None, 1), ("two-worker LocalCluster", "local", 1)):
        t0 = time.perf_counter()
        res = run_sweep(data, axes, seeds, scheduler=scheduler, chunk_runs=chunk)
        wall = time.perf_counter() - t0
        rows.append({"way": way, "seeds": len(seeds), "wall_s": wall, "seeds_per_s": len(seeds) / wall,
                     "violations": res["stats"][0]["violations"]})
    same = rows[0]["violations"] == rows[1]["violations"]
    print(f"{'way':30} {'seeds':>5} {'wall s':>8} {'seeds/s':>8}")
    for r in rows:
        print(f"{r['way']:30} {r['seeds']:5d} {r['wall_s']:8.1f} {r['seeds_per_s']:8.3f}")
    print(f"same violations both ways: {same}; cluster speed-up {rows[0]['wall_s'] / rows[1]['wall_s']:.2f}x "
          f"on {os.cpu_count()} cores (the cluster's start-up included)")
    out = ROOT / "bench" / "results" / "sweep_throughput.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": platform.platform(), "cores": os.cpu_count(),
                               "python": platform.python_version(), "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

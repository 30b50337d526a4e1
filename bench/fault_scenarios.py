"""Fault scenarios on the paper-7.2 mission, each over several seeds, as real processes: the
minimum obstacle distance and vehicle separation from the vehicles' true states, whether the
record is complete, how often the safe state engaged, and the final coordination error.
Prints a table and writes bench/results/fault_scenarios.json.

    python3 bench/fault_scenarios.py [--seeds 1,2,3] [--speedup 4] [--only kill-robot1,...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import yaml  # noqa: E402

from pacekeeper.deploy.launcher import Launch  # noqa: E402
from pacekeeper.deploy.scenarios import SCENARIOS  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "configs" / "paper-7.2-collision-avoidance.yaml"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--speedup", type=float, default=4.0)
    ap.add_argument("--only", default="")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    only = set(filter(None, args.only.split(",")))
    data = yaml.safe_load(MISSION.read_text())
    rows = []
    for sc in SCENARIOS:
        if only and sc.name not in only:
            continue
        for seed in seeds:
            m = sc.mission(data, seed)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.monotonic()
                s = Launch(m, Path(tmp) / "run", speedup=args.speedup, faults=sc.process_faults(m)).run()
            ob = min(v for v in s["min_obstacle_distance_m"].values() if v is not None)
            row = {"scenario": sc.name, "what": sc.what, "seed": seed, "min_obstacle_distance_m": ob,
                   "min_separation_m": s["min_separation_m"], "record_complete": s["record"]["complete"],
                   "collision_free": s["collision_free"], "safe_state_engagements": s["safe_state"].get("engagements", 0),
                   "final_coordination_error_s": s["final_coordination_error_s"], "wall_s": time.monotonic() - t0}
            rows.append(row)
            print(f"{sc.name:22s} seed {seed}: obstacle {ob:.3f} m, separation {row['min_separation_m']:.3f} m, "
                  f"complete {row['record_complete']}, safe state x{row['safe_state_engagements']}, "
                  f"final error {row['final_coordination_error_s']:.3f} s", flush=True)
    print("\n| scenario | min obstacle distance [m] | min separation [m] | safe state engaged | all complete and collision-free |")
    print("|---|---:|---:|---:|---|")
    for sc in SCENARIOS:
        mine = [r for r in rows if r["scenario"] == sc.name]
        if mine:
            print(f"| {sc.what} | {min(r['min_obstacle_distance_m'] for r in mine):.3f} | "
                  f"{min(r['min_separation_m'] for r in mine):.3f} | "
                  f"{'/'.join(str(r['safe_state_engagements']) for r in mine)} | "
                  f"{'yes' if all(r['record_complete'] and r['collision_free'] for r in mine) else 'NO'} |")
    out = ROOT / "bench" / "results" / "fault_scenarios.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
                               "speedup": args.speedup, "seeds": seeds, "runs": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    return 0 if all(r["record_complete"] and r["collision_free"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

"""Fleets beyond three: section 7.2 with 12, 24 and 48 robots (pacekeeper/fleets.py) on a ring
and a random graph, under loss and delay, with ``gains: auto`` against the paper's 7.2 gains
(a = 1, b = 1.5, k = 0.5), in the single-process simulator.

Per run: the gains, the final and worst coordination error, saturated vehicle-steps over the
last 10 s, robot 1's closest approach to the obstacle (d_safe 0.4 m), the minimum separation and
the pace lag of the gains' loop (coordination.tuning). Prints a table and writes
bench/results/large_fleets.json.

    python3 bench/large_fleets.py [--sizes 12,24,48] [--loss 0.1] [--delay 0.1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from coordination.mission import mission_from_dict  # noqa: E402
from coordination.tuning import pace_lag_s  # noqa: E402
from pacekeeper.fleets import paper_fleet  # noqa: E402
from sim.simulator import Options, simulate  # noqa: E402

PAPER_GAINS = {"a": 1.0, "b": 1.5, "k": 0.5}


def run(n: int, topology: str, loss: float, delay_s: float, gains) -> dict:
    t0 = time.monotonic()
    m = mission_from_dict(paper_fleet(n, topology=topology, loss=loss, delay_s=delay_s, gains=gains), source="bench")
    t_tune = time.monotonic() - t0
    r = simulate(m, Options(baseline=False))
    s, rec = r.summary, r.record
    quiet = rec.t_s > rec.t_s[-1] - 10.0
    late_sat = int(np.count_nonzero(np.abs(np.abs(rec.gamma_ddot[quiet]) - m.bounds.gamma_ddot_max) < 1e-9))
    return {"n_robots": n, "topology": topology, "loss": loss, "delay_s": delay_s,
            "gains_source": "auto" if gains == "auto" else "paper 7.2",
            "gains": m.gains.__dict__, "pace_lag_s": pace_lag_s(m.gains, n, 1),
            "final_coordination_error_s": s["final_coordination_error_s"],
            "max_coordination_error_s": s["max_coordination_error_s"],
            "late_saturated_steps": late_sat, "saturated_steps": s["saturated_steps"],
            "robot1_obstacle_m": s["min_obstacle_distance_m"]["robot1"],
            "min_obstacle_m": min(s["min_obstacle_distance_m"].values()),
            "min_separation_m": s["min_separation_m"], "collision_free": s["collision_free"],
            "tune_s": t_tune, "sim_s": time.monotonic() - t0 - t_tune}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="12,24,48")
    parser.add_argument("--topologies", default="ring,random")
    parser.add_argument("--loss", type=float, default=0.1)
    parser.add_argument("--delay", type=float, default=0.1)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "large_fleets.json"))
    args = parser.parse_args(argv)
    rows = []
    print(f"{'N':>3} {'graph':>7} {'gains':>9} {'a':>7} {'b':>6} {'k':>7} {'lag s':>6} {'final err s':>11} "
          f"{'max err s':>9} {'sat last10':>10} {'robot1 m':>8} {'min sep m':>9} {'safe':>4}")
    for n in [int(x) for x in args.sizes.split(",") if x]:
        for topology in [x for x in args.topologies.split(",") if x]:
            for gains in (PAPER_GAINS, "auto"):
                r = run(n, topology, args.loss, args.delay, gains)
                rows.append(r)
                g = r["gains"]
                print(f"{n:>3} {topology:>7} {r['gains_source']:>9} {g['a']:>7.3g} {g['b']:>6.3g} {g['k']:>7.3g} "
                      f"{r['pace_lag_s']:>6.1f} {r['final_coordination_error_s']:>11.2e} {r['max_coordination_error_s']:>9.3f} "
                      f"{r['late_saturated_steps']:>10d} {r['robot1_obstacle_m']:>8.3f} {r['min_separation_m']:>9.3f} "
                      f"{'yes' if r['collision_free'] else 'NO':>4}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                           "platform": platform.platform()},
                               "loss": args.loss, "delay_s": args.delay, "rows": rows}, indent=2))
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

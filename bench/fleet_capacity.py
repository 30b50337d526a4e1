"""Fleet capacity: the largest fleet that runs at 50 Hz with fewer than 1 % of ticks late by more
than 2 ms, as real processes over Zenoh on this machine.

Two layouts: one agent per process, and the agents split over as many processes as cores.
Each trial is a ring of N agents (one leader), ideal vehicles, 10 mission seconds at speed-up 1,
through ``pacekeeper run``'s launcher (router, ground station, agents), with the default secure
link (mutual TLS, the router's ACL) and with ``--insecure``, side by side. Prints a table and
writes bench/results/fleet_capacity.json.

    python3 bench/fleet_capacity.py [--per-process 10,25,50,100] [--packed 25,50,100,200,400]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from coordination.mission import mission_from_dict  # noqa: E402
from pacekeeper.deploy.launcher import Launch  # noqa: E402

LATE_FRACTION_MAX = 0.01


def mission(n: int, duration_s: float) -> dict:
    return {
        "version": 1, "name": f"capacity-{n}", "duration_s": duration_s, "rate_hz": 50.0, "record_hz": 5.0,
        "d_safe_m": 0.1, "gains": {"a": 1.0, "b": 1.5, "k": 0.5},
        "bounds": {"gamma_dot_max": 0.2, "gamma_ddot_max": 0.1, "pace_dot_max": 0.2, "pace_ddot_max": 0.1},
        "vehicles": [{"id": f"v{i}", "role": "leader" if i == 0 else "follower",
                      "trajectory": {"type": "circle", "center_m": [4.0 * i, 0, 0], "radius_m": 1.0,
                                     "omega_radps": 0.2}} for i in range(n)],
        "network": {"topology": "ring"},
    }


def trial(n: int, per_process: int, duration_s: float, insecure: bool) -> dict:
    m = mission_from_dict(mission(n, duration_s), source="bench")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        summary = Launch(m, Path(tmp), speedup=1.0, agents_per_process=per_process, mavlink=False,
                         insecure=insecure).run()
        wall = time.monotonic() - t0
        procs = json.loads((Path(tmp) / "messages.json").read_text())["processes"]
    agent_procs = [p for p in procs if p["process"] == "agent"]
    ticks = sum(p["ticks"]["ticks"] for p in agent_procs)
    late = sum(p["ticks"]["late_ticks"] for p in agent_procs)
    worst = max((p["ticks"]["worst_late_s"] for p in agent_procs), default=0.0)
    return {"n": n, "agents_per_process": per_process, "processes": len(agent_procs), "ticks": ticks,
            "late_ticks": late, "late_fraction": late / ticks if ticks else 1.0, "worst_late_ms": worst * 1e3,
            "failed_processes": summary.get("failed_processes"), "final_coordination_error_s":
            summary.get("final_coordination_error_s"), "wall_s": wall,
            "ok": bool(ticks and late / ticks < LATE_FRACTION_MAX and not summary.get("failed_processes"))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-process", default="10,25,50,100", help="fleet sizes, one agent per process")
    parser.add_argument("--packed", default="25,50,100,200,400", help="fleet sizes, agents split over the cores")
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--security", default="secure,insecure",
                        help="links to measure: secure (mutual TLS, ACL; the default), insecure, or both")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "fleet_capacity.json"))
    args = parser.parse_args(argv)
    cores = os.cpu_count() or 1
    rows, best = [], {}
    print(f"{'link':>8} {'layout':>16} {'N':>5} {'procs':>5} {'late %':>7} {'worst ms':>9} {'ok':>3}")
    for link in [x for x in args.security.split(",") if x]:
        for layout, sizes in (("one-per-process", args.per_process), ("packed", args.packed)):
            for n in [int(x) for x in sizes.split(",") if x]:
                per = 1 if layout == "one-per-process" else -(-n // cores)
                r = trial(n, per, args.duration, insecure=(link == "insecure"))
                r["layout"], r["link"] = layout, link
                rows.append(r)
                print(f"{link:>8} {layout:>16} {n:>5} {r['processes']:>5} {100 * r['late_fraction']:>7.2f} "
                      f"{r['worst_late_ms']:>9.1f} {'yes' if r['ok'] else 'no':>3}", flush=True)
                if not r["ok"]:
                    break
                best[f"{link} {layout}"] = n
    print("largest fleet at 50 Hz with < 1 % of ticks late by > 2 ms: "
          + ", ".join(f"{k}: {v}" for k, v in best.items()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "fleet_capacity", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "cpus": cores, "criterion": "late ticks (> 2 ms) < 1 % at 50 Hz",
                               "largest": best, "trials": rows}, indent=2) + "\n")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

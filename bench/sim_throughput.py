"""Simulator throughput in ns per agent-step, beside a naive numpy implementation of the bare law.

For each fleet size N and topology (ring, random), the full simulator runs with the bounds,
a seeded 10 % Bernoulli loss on every link and recording at the mission's record rate, once
with the compiled kernels (sim/kernels.py) and once on the numpy path; the floor is the bare
eq. 18 with a fixed scipy CSR Laplacian (no bounds, no faults, no record). Setup is excluded
by timing two run lengths and dividing the difference by the extra steps.

    python3 bench/sim_throughput.py [--sizes 10,100,1000,10000,100000] [--out bench/results/sim_throughput.json]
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
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from coordination.graph import topology_edges  # noqa: E402
from coordination.mission import mission_from_dict  # noqa: E402
from sim.simulator import Options, kernels_available, simulate  # noqa: E402

RATE_HZ = 50.0


def fleet_mission(n: int, topology: str, steps: int, loss: float = 0.1) -> dict:
    vehicles = [
        {"id": f"v{i}", "role": "leader" if i % 100 == 0 else "follower",
         "trajectory": {"type": "circle", "center_m": [3.0 * (i % 300), 3.0 * (i // 300), 0.0],
                        "radius_m": 1.0, "omega_radps": 0.2, "phase_rad": 0.01 * i}}
        for i in range(n)
    ]
    network = {"topology": topology}
    if topology == "random":
        network["random_p"] = min(1.0, 4.0 / max(n - 1, 1))
    if loss > 0:
        network["faults"] = {"default": {"loss": {"model": "bernoulli", "p": loss}}}
    return {
        "version": 1, "name": f"bench-{topology}-{n}", "duration_s": steps / RATE_HZ, "rate_hz": RATE_HZ,
        "record_hz": 10.0, "d_safe_m": 0.1, "seed": 1,
        "gains": {"a": 1.0, "b": 1.5, "k": 0.5},
        "bounds": {"gamma_dot_max": 0.2, "gamma_ddot_max": 0.1, "pace_dot_max": 0.2, "pace_ddot_max": 0.1},
        "initial": {"gamma_s": 0.0},
        "vehicles": vehicles, "network": network,
    }


REPEATS = 3  # best of, against the noise of a shared machine


def time_full(n: int, topology: str, steps: int, kernel: str) -> float:
    """Seconds per step of the full simulator (setup excluded), best of REPEATS."""
    missions = {s: mission_from_dict(fleet_mission(n, topology, s), source="bench") for s in (steps, 2 * steps)}
    best = {s: float("inf") for s in missions}
    for _ in range(REPEATS):
        for s, mission in missions.items():
            t0 = time.perf_counter()
            simulate(mission, Options(record=True, baseline=False, kernel=kernel))
            best[s] = min(best[s], time.perf_counter() - t0)
    return max(best[2 * steps] - best[steps], 1e-12) / steps


def time_floor(n: int, topology: str, steps: int) -> float:
    """Seconds per step of the bare law: CSR matvec and the explicit update, nothing else."""
    edges = np.array(topology_edges(topology, [f"v{i}" for i in range(n)], p=min(1.0, 4.0 / max(n - 1, 1)), seed=1))
    rows = np.r_[edges[:, 0], edges[:, 1]]
    cols = np.r_[edges[:, 1], edges[:, 0]]
    A = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    L = (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()
    a, b, k, dt = 1.0, 1.5, 0.5, 1.0 / RATE_HZ
    leader = np.arange(n) % 100 == 0
    gamma, gdot, chi = np.zeros(n), np.ones(n), np.ones(n)
    gamma[1::2] += 0.01

    def run(count):
        nonlocal gamma, gdot, chi
        for _ in range(count):
            lg = L @ gamma
            ref = np.where(leader, 1.0, chi)
            u = -b * (gdot - ref) - a * lg
            chi = chi - k * lg * dt
            gamma = gamma + gdot * dt
            gdot = gdot + u * dt

    best_1 = best_2 = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        run(steps)
        t1 = time.perf_counter()
        run(2 * steps)
        t2 = time.perf_counter()
        best_1, best_2 = min(best_1, t1 - t0), min(best_2, t2 - t1)
    return max(best_2 - best_1, 1e-12) / steps


def steps_for(n: int) -> int:
    return int(np.clip(4_000_000 // n, 40, 2000))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10,100,1000,10000,100000")
    parser.add_argument("--topologies", default="ring,random")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "sim_throughput.json"))
    args = parser.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",")]
    kernels = ["numba", "numpy"] if kernels_available() else ["numpy"]
    rows = []
    print(f"{'topology':>8} {'N':>7} {'steps':>6} " + " ".join(f"{k + ' ns':>10} {'ratio':>6}" for k in kernels)
          + f" {'floor ns':>9}   (ns per agent-step)")
    for topology in args.topologies.split(","):
        for n in sizes:
            steps = steps_for(n)
            floor = time_floor(n, topology, steps)
            row = {"topology": topology, "n": n, "steps": steps, "floor_ns_per_agent_step": floor / n * 1e9}
            for kernel in kernels:
                full = time_full(n, topology, steps, kernel)
                row[f"{kernel}_ns_per_agent_step"] = full / n * 1e9
                row[f"{kernel}_ratio"] = full / floor
            rows.append(row)
            print(f"{topology:>8} {n:>7} {steps:>6} " + " ".join(
                f"{row[k + '_ns_per_agent_step']:>10.1f} {row[k + '_ratio']:>6.2f}" for k in kernels)
                + f" {row['floor_ns_per_agent_step']:>9.1f}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "benchmark": "sim_throughput",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(),
                    "processor": platform.processor() or platform.machine()},
        "conditions": "full: bounds eq. 5-6, 10 % Bernoulli loss per link, freshness, recording at 10 Hz, "
                      "compiled kernels (numba) and numpy path; floor: bare eq. 18 with a fixed CSR Laplacian",
        "results": rows,
    }, indent=2) + "\n")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

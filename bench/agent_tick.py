"""Agent tick cost: microseconds per agent-tick of ``AgentHost.step`` for the agents of one
process, the law taken as one vectorised call (``step_agents``) beside one ``law.step`` per
agent, in the same run, on the in-memory link (so the figure is the process's own work:
law, trajectories, vehicle model, codec, inbox validation, records off).

    python3 bench/agent_tick.py [--agents 10,100,400] [--ticks 200]

Prints a table and writes bench/results/agent_tick.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import agent.process as process  # noqa: E402
from coordination.agent_core import step_agents  # noqa: E402
from coordination import law  # noqa: E402
from coordination.mission import mission_from_dict  # noqa: E402
from fleetlink import wire  # noqa: E402
from fleetlink.transport import MemoryBus, MemoryTransport  # noqa: E402
from fleetlink.runtime import MissionClock  # noqa: E402


def one_step_per_agent(cores, dis):
    for c, d in zip(cores, dis):
        res = law.step(c.state, np.array([d]), c.pace.pace, c.mission.gains, c.mission.bounds, c.mission.dt_s)
        c.finish(res.state, float(res.gamma_ddot[0]))


def fleet(n: int):
    return mission_from_dict({
        "version": 1, "name": f"tick-{n}", "duration_s": 1000, "rate_hz": 50, "d_safe_m": 0.1,
        "gains": {"a": 1.0, "b": 1.5, "k": 0.5},
        "bounds": {"gamma_dot_max": 0.2, "gamma_ddot_max": 0.1, "pace_dot_max": 0.2, "pace_ddot_max": 0.1},
        "vehicles": [{"id": f"v{i}", "role": "leader" if i == 0 else "follower",
                      "trajectory": {"type": "circle", "center_m": [4.0 * i, 0, 0], "radius_m": 1.0,
                                     "omega_radps": 0.2}} for i in range(n)],
        "network": {"topology": "ring"},
    }, source="bench")


def measure(n: int, ticks: int, stepper) -> float:
    mission = fleet(n)
    now = {"t": 0.0}
    clock = MissionClock(0.0, 1.0, monotonic=lambda: now["t"], sleep=lambda s: None)
    keys = wire.Keys("pk", mission.name)
    process.step_agents = stepper
    with MemoryTransport(MemoryBus()) as tr:
        host = process.AgentHost(mission, mission.ids, tr, keys, clock, None)
        best = float("inf")
        for rnd in range(3):  # the best of three rounds: the least disturbed by the machine
            start = time.perf_counter()
            for j in range(ticks):
                k = rnd * ticks + j
                now["t"] = k * mission.dt_s
                tr.publish(keys.pace, wire.encode_pace(wire.PaceMsg(k, now["t"], 1.0, 0.0)))
                host.step(k, now["t"])
            best = min(best, (time.perf_counter() - start) / ticks / n)
        host.close()
    process.step_agents = step_agents
    return best * 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="10,100,400")
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "agent_tick.json"))
    args = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    rows = []
    print(f"{'agents':>7} {'batched us':>11} {'per-agent us':>13} {'ratio':>6}")
    for n in [int(x) for x in args.agents.split(",") if x]:
        batched = measure(n, args.ticks, step_agents)
        single = measure(n, args.ticks, one_step_per_agent)
        rows.append({"agents": n, "batched_us_per_agent_tick": batched, "per_agent_us_per_agent_tick": single,
                     "ratio": single / batched})
        print(f"{n:>7} {batched:>11.1f} {single:>13.1f} {single / batched:>6.2f}")
    out = {"benchmark": "agent_tick", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "python": platform.python_version(), "link": "in-memory", "ticks_per_round": args.ticks, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

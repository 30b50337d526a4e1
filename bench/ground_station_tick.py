"""Ground-station tick cost: milliseconds per tick of ``GroundStation.step`` on the paper-7.2
mission, over the in-memory link (so the figure is the station's own work: the avoidance law,
the proxies and the safe state on the vehicles' telemetry, codec, records), with the robots on
their plan and the obstacle reported on the sensor key every tick. A second pass runs with the
sensor suspect (a spoofer's doing), when the station also checks every protected vehicle's
path against the obstacle's whole reach; a third with one robot 1 s behind its plan, an
obstacle to the others in the pace law.

    python3 bench/ground_station_tick.py [--ticks 2000] [--fleets 12,48,100] [--profile] [--instructions]

Prints CPU per tick (this thread's CPU time: a busy host stretches the wall time, not the work) and
the wall time, with --profile the top functions, and writes
bench/results/ground_station_tick.json. At speed-up 4 and dt 0.02 s a tick has 5 ms of real time.

A shared virtual machine's CPU time still moves with its host's load (the same code took 0.32 ms
and 0.70 ms a tick an hour apart), so the figures come with the time a fixed pure-Python loop
took beside them, and --instructions counts the instructions the station executes a tick under
valgrind (cachegrind; every 3-robot pass, the larger fleets' trusted one), which no load
changes: the count of a longer run minus a shorter one's, less the same difference with the
station's step a no-op (this harness's own).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import logging
import os
import platform
import pstats
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pacekeeper.missionfile import load_mission  # noqa: E402
from fleetlink.runtime import MissionClock  # noqa: E402
from fleetlink.transport import MemoryBus, MemoryTransport  # noqa: E402
from fleetlink.wire import DEFAULT_PREFIX, Keys, SensorMsg, StateMsg, encode_sensor, encode_state  # noqa: E402
from ground_station.station import GroundStation  # noqa: E402
from ground_station.vehicles import Seen  # noqa: E402
from world.obstacle import ObstacleSim  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LAG_S = 1.0  # the third pass: one robot this far behind its plan (off its schedule: the pair look runs)


class PlannedVehicles:
    """Stands in for the MAVLink watch: every vehicle exactly where its plan puts it at gamma = t."""

    def __init__(self, mission, ids, lag_s: float):
        self.mission, self.ids, self.seen, self.lag_s = mission, ids, {}, lag_s
        self.received = {vid: 0 for vid in ids}  # the station's counters read it

    def at(self, t_s: float) -> None:
        for i, vid in enumerate(self.ids):
            traj = self.mission.vehicle(vid).trajectory
            g = max(0.0, t_s - (self.lag_s if i == 0 else 0.0))  # the first vehicle lags its plan
            self.seen[vid] = Seen(traj.position_enu_m(g)[0], traj.velocity_enu_mps(g)[0], t_s)

    def poll(self) -> None:
        pass

    def truth(self, vid, t_s, max_age_s):
        return self.seen.get(vid)

    def hold(self, vid):
        return False

    def give_back(self, vid):
        return False

    def close(self):
        pass


def run(ticks: int, suspect: bool, profile: cProfile.Profile | None, lag_s: float = 0.0, robots: int = 3) -> dict:
    if robots == 3:
        mission = load_mission(ROOT / "configs" / "paper-7.2-collision-avoidance.yaml")
    else:  # section 7.2 with a column of further robots (pacekeeper.fleets)
        from coordination.mission import mission_from_dict
        from pacekeeper.fleets import paper_fleet

        # the paper's gains: the station's work does not depend on them, and `gains: auto` finds
        # none that settles a 12-robot ring with one leader (a mission error, not a cost)
        mission = mission_from_dict(paper_fleet(robots, gains={"a": 1.0, "b": 1.5, "k": 0.5}))
    bus = MemoryBus()
    keys = Keys(DEFAULT_PREFIX, mission.name)
    now = {"t": 0.0}
    clock = MissionClock(0.0, 1.0, monotonic=lambda: now["t"])
    with tempfile.TemporaryDirectory() as tmp:
        gs = GroundStation(mission, MemoryTransport(bus), keys, clock, Path(tmp))
        watch = PlannedVehicles(mission, gs.remote, lag_s)
        gs.vehicles = watch  # the pair look and the safe state follow from it
        gs.core.watching = True
        pub = MemoryTransport(bus)
        ob = ObstacleSim(mission)
        dt = mission.dt_s
        times, cpu = [], []  # wall and this thread's CPU (the figure: a busy host stretches wall time)
        for k in range(ticks):
            t = k * dt
            now["t"] = t
            watch.at(t)
            for vid in gs.remote:
                pub.publish(keys.state(vid), encode_state(StateMsg(vid, k, t, t, 1.0, mission.vehicle(vid).role)))
            pos, vel = ob.measure()
            pub.publish(keys.sensor(mission.obstacle.id), encode_sensor(SensorMsg(k, t, tuple(pos), tuple(vel))))
            ob.advance(t)
            if suspect:
                gs.trust._suspect_until_s = t + 10.0
            if profile is not None:
                profile.enable()
            c0, t0 = time.thread_time(), time.perf_counter()
            gs.step(k, t)
            cpu.append(time.thread_time() - c0)
            times.append(time.perf_counter() - t0)
            if profile is not None:
                profile.disable()
        gs.close()
    ms, cpu_ms = np.array(times) * 1e3, np.array(cpu) * 1e3
    return {"robots": robots, "sensor": "suspect" if suspect else "trusted", "lag_s": lag_s, "ticks": ticks,
            "cpu_median_ms": float(np.median(cpu_ms)), "cpu_mean_ms": float(cpu_ms.mean()),
            "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
            "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean())}


def reference_loop_ms() -> float:
    """This thread's CPU time for a fixed pure-Python loop: how fast the host runs Python now."""
    c0, acc = time.thread_time(), 0.0
    for i in range(300_000):
        acc += i * 0.5
    return (time.thread_time() - c0) * 1e3


def instructions_per_tick(robots: int, short: int, long: int, suspect: bool = False,
                          lag_s: float = 0.0) -> int | None:
    """The station's instructions a tick under valgrind (the pass ``suspect``, ``lag_s``), or None
    without valgrind."""
    if shutil.which("valgrind") is None:
        return None

    def count(ticks: int, harness: bool) -> int:
        argv = ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null",
                sys.executable, __file__, "--count-ticks", str(ticks), "--count-robots", str(robots),
                "--count-lag", str(lag_s)] + (["--count-suspect"] if suspect else [])
        out = subprocess.run(argv + (["--count-harness"] if harness else []), capture_output=True, text=True,
                             timeout=3600, check=True, env=dict(os.environ, PYTHONHASHSEED="0"))
        return int(re.search(r"I\s+refs:\s+([\d,]+)", out.stderr).group(1).replace(",", ""))

    station = count(long, False) - count(short, False) - (count(long, True) - count(short, True))
    return station // (long - short)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=2000, help="ticks per pass (50 per mission second)")
    ap.add_argument("--profile", action="store_true", help="print the top 25 functions by cumulative time")
    ap.add_argument("--fleets", type=lambda t: [int(x) for x in t.split(",") if x], default=[12, 48, 100],
                    metavar="N,N", help="further fleet sizes to time (default 12,48,100)")
    ap.add_argument("--instructions", action="store_true",
                    help="also count the station's instructions a tick under valgrind (minutes)")
    ap.add_argument("--count-ticks", type=int, help=argparse.SUPPRESS)  # one run for the count, under valgrind
    ap.add_argument("--count-robots", type=int, default=3, help=argparse.SUPPRESS)
    ap.add_argument("--count-harness", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--count-suspect", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--count-lag", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.count_ticks is not None:
        if args.count_harness:
            GroundStation.step = lambda self, k, t_s: None
        run(args.count_ticks, args.count_suspect, None, args.count_lag, robots=args.count_robots)
        return
    prof = cProfile.Profile() if args.profile else None
    loop_before_ms = reference_loop_ms()
    rows = [run(args.ticks, False, prof), run(args.ticks, True, None), run(args.ticks, False, None, LAG_S)]
    # larger fleets (fewer ticks: the figure is per tick), trusted sensor, everyone on plan
    rows += [run(max(200, args.ticks // 4), False, None, robots=n) for n in args.fleets]
    loop_ms = [loop_before_ms, reference_loop_ms()]
    if args.instructions:  # ticks 100 to 600 of paper 7.2 (the larger fleets: 50 to 250)
        for r in rows:
            if r["robots"] == 3 or (r["sensor"] == "trusted" and r["lag_s"] == 0.0):
                r["instructions_per_tick"] = instructions_per_tick(r["robots"], *((100, 600) if r["robots"] <= 12
                                                                                   else (50, 250)),
                                                                   suspect=r["sensor"] == "suspect", lag_s=r["lag_s"])
    print(f"{'robots':>6} {'sensor':10} {'robot lag s':>11} {'CPU median ms':>13} {'CPU mean ms':>11} "
          f"{'CPU p99 ms':>10} {'wall median ms':>14}")
    for r in rows:
        print(f"{r['robots']:6d} {r['sensor']:10} {r['lag_s']:11.1f} {r['cpu_median_ms']:13.3f} {r['cpu_mean_ms']:11.3f} "
              f"{r['cpu_p99_ms']:10.3f} {r['median_ms']:14.3f}")
    print(f"the host: a fixed pure-Python loop took {loop_ms[0]:.1f} ms of CPU before and {loop_ms[1]:.1f} ms after")
    for r in rows:
        if r.get("instructions_per_tick") is not None:
            print(f"{r['robots']:6d} robots, sensor {r['sensor']}, lag {r['lag_s']:g} s: "
                  f"{r['instructions_per_tick']:,} instructions a tick (valgrind)")
        elif "instructions_per_tick" in r:
            print("instructions: valgrind is not installed")
    if prof is not None:
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
    out = ROOT / "bench" / "results" / "ground_station_tick.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": platform.platform(), "python": platform.python_version(),
                               "reference_loop_ms": loop_ms, "rows": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

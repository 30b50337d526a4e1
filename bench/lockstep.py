"""Where a lockstep tick's round goes: the barrier alone over real Zenoh (the router hosting the
authority, participants doing no work), then the default demo mission (paper 7.2: MAVLink rovers,
ADS-B sensing, mutual TLS, signed MAVLink) in lockstep beside the same mission at speed-up 4 in
realtime.

    python3 bench/lockstep.py [--participants 8] [--ticks 2000] [--no-missions]

Prints a table and writes bench/results/lockstep.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fleetlink.lockstep import LockstepClock, TickAuthority  # noqa: E402
from fleetlink.transport import ZenohOptions, ZenohTransport  # noqa: E402
from fleetlink.wire import Keys  # noqa: E402
from pacekeeper.deploy.launcher import free_port  # noqa: E402

KEYS = Keys("pk", "bench")
DT = 0.02


def barrier(participants: int, ticks: int) -> dict:
    """Round time of the barrier with nothing to do: grant, every participant's report, next grant.
    Participants are threads with a Zenoh session each (one process: the GIL is shared, so this is
    an upper bound on what separate processes see on an idle machine)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohTransport(ZenohOptions(listen=(endpoint,), mode="router", insecure=True))
    names = [f"p{i}" for i in range(participants)]
    clients = [ZenohTransport(ZenohOptions(connect=(endpoint,), insecure=True)) for _ in names]
    auth = TickAuthority(router, KEYS, DT, ticks - 1, names, step_timeout_s=5.0)
    clocks = [LockstepClock(c, KEYS, n, DT) for c, n in zip(clients, names)]

    def run(clock):
        for k in range(ticks):
            clock.sleep_until(k * DT)
        clock.finish(ticks - 1)

    threads = [threading.Thread(target=run, args=(c,), daemon=True) for c in clocks]
    for t in threads:
        t.start()
    rounds = []
    orig_grant = auth._grant

    def timed_grant(k, end=False):
        rounds.append(time.perf_counter())
        orig_grant(k, end)

    auth._grant = timed_grant
    stats = auth.run()
    for t in threads:
        t.join(10)
    for c in clocks:
        c.close()
    auth.close()
    for c in clients:
        c.close()
    router.close()
    gaps = [(b - a) * 1e3 for a, b in zip(rounds[2:], rounds[3:])]
    return {"participants": participants, "ticks": ticks, "round_median_ms": statistics.median(gaps),
            "round_p99_ms": sorted(gaps)[int(0.99 * len(gaps))], "misses": stats["misses"]}


def mission_runs() -> dict:
    import yaml

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch

    data = yaml.safe_load((Path(__file__).resolve().parent.parent / "configs" /
                           "paper-7.2-collision-avoidance.yaml").read_text())
    mission = mission_from_dict(data)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, kw in (("lockstep", {}), ("realtime x4", {"clock": "realtime", "speedup": 4.0})):
            t0 = time.monotonic()
            run_dir = Path(tmp) / name.replace(" ", "-")
            s = Launch(mission, run_dir, report=False, **kw).run()
            wall = time.monotonic() - t0
            ls = s.get("lockstep") or {}
            sched = s.get("scheduling") or {}
            out[name] = {"wall_s": wall, "ticks_wall_s": ls.get("wall_s"), "misses": ls.get("misses"),
                         "collision_free": s["collision_free"], "robot1_m": s["min_obstacle_distance_m"]["robot1"],
                         "skipped_ticks": sched.get("skipped_ticks"), "max_coordination_error_s": s["max_coordination_error_s"]}
            if ls:  # where the round goes: the clock's own record
                note = json.loads((run_dir / "parts" / "lockstep.json").read_text())
                out[name]["round"] = {k: note.get(k) for k in ("round_mean_s", "first_report_mean_s",
                                                                "last_report_mean_s", "last_to_report")}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=8, help="barrier participants (the demo has 8)")
    ap.add_argument("--ticks", type=int, default=2000, help="ticks of the barrier run")
    ap.add_argument("--no-missions", action="store_true", help="the barrier alone")
    args = ap.parse_args()
    result = {"when": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.processor() or platform.machine(),
              "barrier": barrier(args.participants, args.ticks)}
    b = result["barrier"]
    print(f"barrier over Zenoh, {b['participants']} participants, no work: round median {b['round_median_ms']:.2f} ms, "
          f"p99 {b['round_p99_ms']:.2f} ms")
    if not args.no_missions:
        result["missions"] = mission_runs()
        for name, r in result["missions"].items():
            print(f"paper 7.2, {name}: {r['wall_s']:.1f} s of wall time for 80 s of mission "
                  f"(ticks {r['ticks_wall_s'] and round(r['ticks_wall_s'], 1)} s), robot1 {r['robot1_m']:.3f} m, "
                  f"collision free {r['collision_free']}, max coordination error {r['max_coordination_error_s']:.4f} s, "
                  f"skipped {r['skipped_ticks']}, misses {r['misses']}")
            rd = r.get("round")
            if rd:
                last = ", ".join(f"{m} {100 * f:.0f} %" for m, f in list(rd["last_to_report"].items())[:4])
                print(f"  a round {1e3 * rd['round_mean_s']:.2f} ms: the first report after "
                      f"{1e3 * rd['first_report_mean_s']:.2f} ms, the last after {1e3 * rd['last_report_mean_s']:.2f} ms; "
                      f"last to report: {last}")
    path = Path(__file__).resolve().parent / "results" / "lockstep.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

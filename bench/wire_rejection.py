"""What a hostile payload costs a receiver: microseconds to reject the worst payload of each
kind that passes the size check (nested containers, wide maps, long strings, made to fit the
kind's cap), beside a real message's decode, and the CPU a receiver spends per message of a
flood (within the cap, over the sender's rate budget) on the in-memory link.

    python3 bench/wire_rejection.py [--repeat 2000]

Prints a table and writes bench/results/wire_rejection.json. The target (issue 24): the worst
within-cap payload rejected at under 10x a real state's decode.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from coordination.faults import FaultSpec  # noqa: E402
from fleetlink import wire  # noqa: E402
from fleetlink.inbox import Inbox  # noqa: E402
from fleetlink.transport import MemoryBus, MemoryTransport  # noqa: E402

KEYS = wire.Keys("pk", "bench")


def _fit(make, cap: int) -> bytes:
    """The largest payload ``make(n)`` gives within ``cap`` bytes (n found by doubling and bisection)."""
    lo, hi = 1, 2
    while len(make(hi)) <= cap:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if len(make(mid)) <= cap else (lo, mid)
    return make(lo)


def bombs(kind: str) -> dict[str, bytes]:
    """Hostile payloads of one kind, each as large as the kind's cap allows."""
    cap = wire.LIMITS[kind].max_bytes
    head = {"v": wire.SCHEMA, "type": kind}
    return {
        "list of lists": _fit(lambda n: msgpack.packb({**head, "x": [[1]] * n}), cap),
        "deep nesting": _fit(lambda n: b"\x91" * n + b"\x01", cap),
        "wide map": _fit(lambda n: msgpack.packb({**head, **{f"k{i}": i for i in range(n)}}), cap),
        "map of maps": _fit(lambda n: msgpack.packb({**head, "x": {f"{i}": {} for i in range(n)}}), cap),
        "long string": _fit(lambda n: msgpack.packb({**head, "x": "y" * n}), cap),
        "bare list of lists": _fit(lambda n: msgpack.packb([[1]] * n), cap),
    }


def _decode(payload: bytes, decode) -> None:
    try:
        decode(payload)
    except wire.WireError:
        pass


def per_call_us(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(5):  # the best of five passes: the machine's noise is not the payload's cost
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeat * 1e6)
    return best


def flood_cpu_us(payload: bytes, n: int = 20_000) -> tuple[float, dict]:
    """CPU per message of a flood of ``payload`` on one sender's key, all at one mission instant."""
    logging.getLogger("fleetlink.inbox").setLevel(logging.ERROR)
    bus = MemoryBus()
    tx, rx = MemoryTransport(bus), MemoryTransport(bus)
    inbox = Inbox(rx, KEYS, "b", ["a"], ["a", "b"], FaultSpec(), 0, lambda: 10.0, dt_s=0.02)
    t0 = time.process_time()
    for _ in range(n):
        tx.publish(KEYS.state("a"), payload)
    cpu = (time.process_time() - t0) / n * 1e6
    return cpu, inbox.counters()["a->b"]["rejected"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=2000, help="calls per timing pass")
    args = ap.parse_args()
    real = {
        "state": (wire.encode_state(wire.StateMsg("robot1", 123, 1.0, 2.0, 1.0, "follower")), wire.decode_state),
        "clock_req": (wire.encode_clock_request(wire.ClockRequestMsg(3, 1.8e9)), wire.decode_clock_request),
        "sensor": (wire.encode_sensor(wire.SensorMsg(4, 1.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3))), wire.decode_sensor),
        "safe": (wire.encode_safe(wire.SafeMsg(5, 1.0, ("robot1", "robot2"))), wire.decode_safe),
        "obstacle": (wire.encode_map("obstacle", {"seq": 1, "t": 1.0, "s": 2.0, "pace_o": 1.0,
                                                  "gamma_delta": {"robot1": 0.5}}), wire.decode_obstacle),
    }
    state_us = per_call_us(lambda: wire.decode_state(real["state"][0]), args.repeat)
    rows = []
    for kind, (good, decode) in real.items():
        good_us = per_call_us(lambda: decode(good), args.repeat)
        for name, payload in bombs(kind).items():
            us = per_call_us(lambda: _decode(payload, decode), max(50, args.repeat // 10))
            rows.append({"kind": kind, "payload": name, "bytes": len(payload), "reject_us": us,
                         "real_decode_us": good_us, "x_real_state": us / state_us})
    worst = max(rows, key=lambda r: r["reject_us"])
    flood_bomb = bombs("state")["list of lists"]
    flood_us, flood_counts = flood_cpu_us(flood_bomb)
    genuine_flood_us, genuine_counts = flood_cpu_us(real["state"][0])
    print(f"real state decode: {state_us:.2f} us")
    print(f"{'kind':<10} {'payload':<20} {'bytes':>6} {'reject us':>10} {'x state':>8}")
    for r in rows:
        print(f"{r['kind']:<10} {r['payload']:<20} {r['bytes']:>6} {r['reject_us']:>10.2f} {r['x_real_state']:>8.2f}")
    print(f"worst: {worst['kind']} {worst['payload']}, {worst['x_real_state']:.2f}x a real state (target < 10x)")
    print(f"flood of 20,000 within-cap bombs on one key: {flood_us:.2f} us CPU a message {flood_counts}")
    print(f"flood of 20,000 genuine states at one instant: {genuine_flood_us:.2f} us CPU a message {genuine_counts}")
    out = Path(__file__).resolve().parent / "results" / "wire_rejection.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({
        "when": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(), "msgpack": msgpack.version, "real_state_decode_us": state_us,
        "rows": rows, "worst": worst, "target_x": 10.0,
        "flood": {"bomb_cpu_us_per_message": flood_us, "bomb_rejected": flood_counts,
                  "genuine_cpu_us_per_message": genuine_flood_us, "genuine_rejected": genuine_counts},
    }, indent=2) + "\n")
    print(f"wrote {out}")
    return 0 if worst["x_real_state"] < 10 else 1


if __name__ == "__main__":
    sys.exit(main())

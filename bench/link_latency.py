"""One-way gamma latency through the project's link, beside bare zenoh-python and raw UDP.

All three in one process on loopback, so send and receive share one clock:
- project: ZenohTransport.publish(encode_state) -> router -> ZenohTransport subscriber ->
  the inbox's handler (key check, decode, validation, seq, fault model);
- zenoh: a bare zenoh-python publisher and subscriber exchanging the same bytes via the router;
- udp: a datagram socket pair.
The two Zenoh paths run twice: over plain TCP (``--insecure``) and over the default secure link
(mutual TLS to a router enforcing the fleet ACL), side by side in one run: what security costs.
Prints median and p99 and writes bench/results/link_latency.json.

    python3 bench/link_latency.py [--messages 3000] [--rate-hz 500]
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from coordination.faults import FaultSpec  # noqa: E402
from fleetlink import wire  # noqa: E402
from fleetlink.inbox import Inbox  # noqa: E402
from fleetlink.transport import ZenohOptions, ZenohTransport  # noqa: E402
from pacekeeper.deploy.launcher import free_port  # noqa: E402

KEYS = wire.Keys("pk", "bench")


def payload(seq: int) -> bytes:
    return wire.encode_state(wire.StateMsg("a", seq, seq * 0.02, seq * 0.02, 1.0, "leader"))


def drive(send, received: dict, n: int, rate_hz: float, warmup: int) -> np.ndarray:
    sent = {}
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    for seq in range(n + warmup):
        wait = t_next - time.perf_counter()
        if wait > 0:
            time.sleep(wait)  # sleep, not spin: a spinning sender would starve the receiving threads of the GIL
        sent[seq] = time.perf_counter()
        send(seq)
        t_next += period
    deadline = time.monotonic() + 5.0
    while len(received) < n + warmup and time.monotonic() < deadline:
        time.sleep(0.01)
    lat = [received[s] - sent[s] for s in range(warmup, n + warmup) if s in received]
    return np.array(lat) * 1e6


class Link:
    """How the bench's clients reach the router: plain TCP, or mutual TLS with the fleet ACL
    (the sender is agent ``a``'s process, the receiver the ground station)."""

    def __init__(self, tmp: Path | None):
        port = free_port()
        self.secure = tmp is not None
        if not self.secure:
            endpoint = f"tcp/127.0.0.1:{port}"
            self.router = ZenohOptions(listen=(endpoint,), mode="router", insecure=True)
            self.tx = self.rx = ZenohOptions(connect=(endpoint,), insecure=True)
            return
        from fleetlink.security import (FleetPki, client_config, fleet_grants, router_acl, router_config,
                                        write_config)

        ids = FleetPki(tmp / "pki").ensure(["router", "agent-a", "ground_station"])
        endpoint = f"tls/127.0.0.1:{port}"
        grants = fleet_grants(KEYS, agents={"agent-a": ["a"]}, virtual=[], real=["a"], obstacle=None)
        cfg = {"router": router_config(ids["router"], [endpoint], router_acl(KEYS, grants)),
               "tx": client_config(ids["agent-a"], [endpoint]), "rx": client_config(ids["ground_station"], [endpoint])}
        paths = {k: str(write_config(tmp / f"{k}.json5", c)) for k, c in cfg.items()}
        self.router = ZenohOptions(config_file=paths["router"])
        self.tx, self.rx = ZenohOptions(config_file=paths["tx"]), ZenohOptions(config_file=paths["rx"])


RAW_KEY = KEYS.telemetry("a")  # a key agent a may put: the bare path passes the same ACL


def bench_project(link: Link, n: int, rate: float, warmup: int) -> np.ndarray:
    received = {}
    with ZenohTransport(link.rx) as rx, ZenohTransport(link.tx) as tx:
        inbox = Inbox.__new__(Inbox)  # the inbox's receive path, without its own subscription
        # the receive path as the agents run it, its rate accounting on at the bench's rate
        Inbox.__init__(inbox, rx, KEYS, "b", [], ["a", "b"], FaultSpec(), 0, lambda: 1e9, dt_s=1.0 / rate)
        from fleetlink.inbox import _Channel

        inbox.channels["a"] = _Channel("a", "b", FaultSpec(), 0)
        handler = inbox._state_handler("a")

        def on(key, data):
            handler(key, data)
            received[inbox.channels["a"].last_seq] = time.perf_counter()

        rx.subscribe(KEYS.state("a"), on)
        time.sleep(0.5)
        lat = drive(lambda s: tx.publish(KEYS.state("a"), payload(s)), received, n, rate, warmup)
        inbox.close()
    return lat


def bench_zenoh(link: Link, n: int, rate: float, warmup: int) -> np.ndarray:
    import zenoh

    received = {}
    with zenoh.open(link.rx.to_config()) as rx, zenoh.open(link.tx.to_config()) as tx:
        def on(sample):
            data = sample.payload.to_bytes()
            received[int.from_bytes(data[-4:], "big")] = time.perf_counter()

        sub = rx.declare_subscriber(RAW_KEY, on)
        pub = tx.declare_publisher(RAW_KEY)
        time.sleep(0.5)
        size = len(payload(0))
        lat = drive(lambda s: pub.put(bytes(size - 4) + s.to_bytes(4, "big")), received, n, rate, warmup)
        pub.undeclare()
        sub.undeclare()
    return lat


def bench_udp(n: int, rate: float, warmup: int) -> np.ndarray:
    received = {}
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = rx.getsockname()
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            try:
                data = rx.recv(2048)
            except socket.timeout:
                continue
            received[int.from_bytes(data[-4:], "big")] = time.perf_counter()

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    size = len(payload(0))
    try:
        lat = drive(lambda s: tx.sendto(bytes(size - 4) + s.to_bytes(4, "big"), addr), received, n, rate, warmup)
    finally:
        stop.set()
        th.join(timeout=2)
        rx.close()
        tx.close()
    return lat


def stats(lat: np.ndarray) -> dict:
    return {"count": int(lat.size), "median_us": float(np.median(lat)), "p99_us": float(np.percentile(lat, 99)),
            "mean_us": float(lat.mean())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=3000)
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "link_latency.json"))
    args = parser.parse_args(argv)
    warmup = 200
    names = ["project_link", "bare_zenoh", "project_link_tls", "bare_zenoh_tls", "raw_udp"]
    pooled = {name: [] for name in names}
    per_round = max(1, args.messages // args.rounds)
    with tempfile.TemporaryDirectory() as tmp:
        for secure in (False, True):
            link = Link(Path(tmp) if secure else None)
            suffix = "_tls" if secure else ""
            with ZenohTransport(link.router):
                # rounds in alternating order, pooled: neither path always gets the warm router
                for r in range(args.rounds):
                    order = ["project_link", "bare_zenoh"] if r % 2 == 0 else ["bare_zenoh", "project_link"]
                    for name in order:
                        fn = bench_project if name == "project_link" else bench_zenoh
                        pooled[name + suffix].append(fn(link, per_round, args.rate_hz, warmup))
    for _ in range(args.rounds):
        pooled["raw_udp"].append(bench_udp(per_round, args.rate_hz, warmup))
    results = {name: stats(np.concatenate(parts)) for name, parts in pooled.items()}
    ratio = results["project_link"]["median_us"] / results["bare_zenoh"]["median_us"]
    ratio_tls = results["project_link_tls"]["median_us"] / results["bare_zenoh_tls"]["median_us"]
    tls_cost = results["project_link_tls"]["median_us"] / results["project_link"]["median_us"]
    for name, r in results.items():
        print(f"{name:>16}: median {r['median_us']:8.1f} us   p99 {r['p99_us']:8.1f} us   ({r['count']} messages)")
    print(f"project link / bare zenoh (median): {ratio:.2f}x over TCP, {ratio_tls:.2f}x over TLS (target <= 1.5x)")
    print(f"secure project link / insecure project link (median): {tls_cost:.2f}x")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "link_latency", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "messages": args.messages, "rounds": args.rounds, "rate_hz": args.rate_hz, "payload_bytes": len(payload(0)),
                               "results": results, "project_over_zenoh_median": ratio,
                               "project_over_zenoh_median_tls": ratio_tls, "tls_over_tcp_project_median": tls_cost},
                              indent=2) + "\n")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""MAVLink throughput of the simulated vehicle's codec and the setpoint-to-telemetry round trip.

1. Messages per second encoded (LOCAL_POSITION_NED, the vehicle's busiest stream) and parsed
   (SET_POSITION_TARGET_LOCAL_NED, what the agent sends) with the vehicle's pymavlink codec.
2. Round trip over real UDP on loopback: a SET_POSITION_TARGET_LOCAL_NED with a new target,
   until a LOCAL_POSITION_NED arrives that the vehicle produced after handling it (the
   vehicle streams at 200 Hz here), beside a bare pymavlink echo loop (a socket that answers
   each setpoint with one LOCAL_POSITION_NED, nothing else) in the same run, reached through the
   project's link (pymavlink's mavutil) and through a raw socket with the same codec.
Prints the figures and writes bench/results/mavlink_vehicle.json.

    python3 bench/mavlink_vehicle.py [--count 20000] [--trips 500]
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavlinkio.peer import MavPeer  # noqa: E402
from world.vehicle import Autopilot, Limits, VehicleServer, mavlink  # noqa: E402

POS_ONLY = 0b110111111000


def codec_rates(count: int) -> dict:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = time.perf_counter()
    for i in range(count):
        mav.local_position_ned_encode(i, 1.0, 2.0, -3.0, 0.1, 0.2, 0.0).pack(mav)
    enc = count / (time.perf_counter() - t0)
    sender = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    frame = sender.set_position_target_local_ned_encode(0, 1, 1, 1, POS_ONLY, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0).pack(sender)
    parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser.robust_parsing = True
    t0 = time.perf_counter()
    for _ in range(count):
        parser.parse_buffer(frame)
    dec = count / (time.perf_counter() - t0)
    return {"encode_msgs_per_s": enc, "parse_msgs_per_s": dec}


def vehicle_round_trip(trips: int) -> np.ndarray:
    ap = Autopilot(1, "multirotor", Limits(5.0, 10.0, 3.0), 47.0, 8.0, 400.0)
    srv = VehicleServer(ap, 0, None, rate_hz=400.0)
    ap.intervals[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] = 0.005
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    out = []
    with MavPeer("127.0.0.1", srv.port, sysid=250, compid=191) as p:
        p.send(p.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        p.wait_for("HEARTBEAT", 3)
        p.command(1, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        p.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        # in the air first: ArduCopter's GUIDED flies no target on the ground
        p.command(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0)
        p.wait_for("LOCAL_POSITION_NED", 10, lambda m: m.z < -0.9)
        for i in range(trips):
            handled_before = ap.counters.setpoints
            t0 = time.perf_counter()
            p.send(p.mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY,
                                                              0.001 * i, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0))
            # telemetry produced after the vehicle handled this setpoint
            while True:
                msgs = p.poll(0.05)
                if ap.counters.setpoints > handled_before and any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                    break
            out.append(time.perf_counter() - t0)
            p.inbox.clear()
            time.sleep(0.002)
    srv.stop()
    th.join(timeout=5)
    srv.close()
    return np.array(out) * 1e6


class RawSocketClient:
    """The agent's link as a bare socket and pymavlink codec (what the client was before it used
    mavutil), for the comparison."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
        self.mav.robust_parsing = True

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def wait_for(self, kind: str, timeout_s: float):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            ready, _, _ = select.select([self.sock], [], [], max(0.0, end - time.monotonic()))
            if ready:
                data, _ = self.sock.recvfrom(65535)
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_type() == kind:
                        return m
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.sock.close()


def bare_round_trip(trips: int, client: str = "mavutil") -> np.ndarray:
    """A setpoint answered by one LOCAL_POSITION_NED from a bare echo loop; the client is the
    project's link (``MavPeer``, pymavlink's mavutil underneath) or a raw socket."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    stop = threading.Event()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def echo():
        parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        while not stop.is_set():
            ready, _, _ = select.select([rx], [], [], 0.1)
            if not ready:
                continue
            data, addr = rx.recvfrom(2048)
            for m in parser.parse_buffer(data) or []:
                rx.sendto(mav.local_position_ned_encode(0, m.x, m.y, m.z, 0, 0, 0).pack(mav), addr)

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    out = []
    port = rx.getsockname()[1]
    with (MavPeer("127.0.0.1", port, sysid=250, compid=191) if client == "mavutil" else RawSocketClient(port)) as p:
        for i in range(trips):
            t0 = time.perf_counter()
            p.send(p.mav.set_position_target_local_ned_encode(0, 1, 1, 1, POS_ONLY, 0.001 * i, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0))
            p.wait_for("LOCAL_POSITION_NED", 1.0)
            out.append(time.perf_counter() - t0)
            time.sleep(0.002)
    stop.set()
    th.join(timeout=2)
    rx.close()
    return np.array(out) * 1e6


def stats(us: np.ndarray) -> dict:
    return {"count": int(us.size), "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=20000)
    parser.add_argument("--trips", type=int, default=500)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "mavlink_vehicle.json"))
    args = parser.parse_args(argv)
    codec = codec_rates(args.count)
    vehicle = stats(vehicle_round_trip(args.trips))
    bare = stats(bare_round_trip(args.trips))
    raw = stats(bare_round_trip(args.trips, client="socket"))
    print(f"codec: {codec['encode_msgs_per_s']:,.0f} msgs/s encoded, {codec['parse_msgs_per_s']:,.0f} msgs/s parsed")
    print(f"setpoint -> telemetry round trip, vehicle (200 Hz stream): median {vehicle['median_us']:.0f} us, "
          f"p99 {vehicle['p99_us']:.0f} us")
    print(f"bare echo loop, the project's link (mavutil):      median {bare['median_us']:.0f} us, p99 {bare['p99_us']:.0f} us")
    print(f"bare echo loop, a raw socket client:              median {raw['median_us']:.0f} us, p99 {raw['p99_us']:.0f} us")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "mavlink_vehicle", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "codec": codec, "round_trip_vehicle": vehicle, "round_trip_bare_pymavlink": bare,
                               "round_trip_bare_raw_socket": raw},
                              indent=2) + "\n")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A MAVLink 2 peer over UDP: a socket plus pymavlink's v2 codec (no hand-written bytes).

Used by the agent's vehicle client and by the tests: ``udpout`` style, it sends to the
vehicle's endpoint and reads what comes back.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .signing import signed_codec, stamp


class MavPeer:
    def __init__(self, host: str, port: int, *, sysid: int = 255, compid: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
                 signing_key: bytes | None = None):
        self.addr = (socket.gethostbyname(host), port)  # once: a container's service name, say
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # a loopback socket cannot reach another host (a container): bind wide only when needed
        self.sock.bind(("127.0.0.1" if ipaddress.ip_address(self.addr[0]).is_loopback else "0.0.0.0", 0))
        self.sock.setblocking(False)
        self.mav = signed_codec(sysid, compid, signing_key)  # with a key: nothing unsigned, forgeries move nothing
        self.inbox: list = []
        self.send_errors = 0
        self.last_send_error: str | None = None

    def send(self, msg) -> None:
        stamp(self.mav)
        self.send_raw(msg.pack(self.mav))

    def send_raw(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.addr)
        except OSError as exc:  # no route to the vehicle for now: counted, and the missing
            self.send_errors += 1  # heartbeats report the lost link; UDP is fire-and-forget anyway
            self.last_send_error = exc.strerror

    def poll(self, timeout_s: float = 0.0, *, full: bool = False) -> list:
        """What has arrived: returns as soon as something has (after draining the socket), or
        after ``timeout_s``; ``full=True`` collects for the whole ``timeout_s``."""
        out = []
        deadline = time.monotonic() + timeout_s
        while True:
            wait = max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self.sock], [], [], wait)
            if not ready:
                break
            while True:
                try:
                    data, _ = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                out.extend(m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
            if out and not full:
                break
        self.inbox.extend(out)
        return out

    def wait_for(self, kind: str, timeout_s: float = 5.0, predicate=None):
        """The first message of ``kind`` (and matching ``predicate``) within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i, m in enumerate(self.inbox):
                if m.get_type() == kind and (predicate is None or predicate(m)):
                    return self.inbox.pop(i)
            self.poll(min(0.05, max(0.0, deadline - time.monotonic())))
        return None

    def latest(self, kind: str, timeout_s: float = 2.0):
        """The newest ``kind`` message after dropping everything already received."""
        self.poll(0.0)
        self.inbox.clear()
        first = self.wait_for(kind, timeout_s)
        self.poll(0.0)
        newer = [m for m in self.inbox if m.get_type() == kind]
        return newer[-1] if newer else first

    def command(self, target: int, cmd: int, *params, timeout_s: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.inbox = [m for m in self.inbox if m.get_type() != "COMMAND_ACK"]
        self.send(self.mav.command_long_encode(target, 1, cmd, 0, *p))
        return self.wait_for("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

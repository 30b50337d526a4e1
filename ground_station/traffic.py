"""The ground station's obstacle sensor over MAVLink: the newest valid ADSB_VEHICLE report from
the obstacle's transponder, as a ``SensorMsg``."""

from __future__ import annotations

import math
import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleetlink.wire import SensorMsg
from mavlinkio.adsb import FLAGS, ICAO_ADDRESS, decode_adsb
from mavlinkio.codec import drop_partial_frame, new_codec


class TrafficReceiver:
    def __init__(self, port: int, home: tuple[float, float, float], now_s, host: str = "127.0.0.1",
                 icao_address: int = ICAO_ADDRESS):
        self.icao_address = icao_address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.home, self.now_s = home, now_s
        self.mav = new_codec(255, mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self.value: SensorMsg | None = None
        self.last_read_s = -float("inf")
        self.received = 0
        self.rejected: dict = {}
        self._seq = 0
        # lockstep: only ``take`` reads the socket, and ``new_reports`` hands over what it took
        self.gated = False
        self._taken: list = []
        self.counted_source: int | None = None  # lockstep: the port the obstacle's reports come from

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def get(self) -> SensorMsg | None:
        self.new_reports()
        return self.value

    def new_reports(self) -> list[tuple[SensorMsg, float]]:
        """Every valid report since the last call, oldest first, each with the earliest mission
        time it can have been taken (the previous call; it is stamped with this call's): each can
        be judged on its own, so a flood of spoofed reports cannot hide the genuine ones."""
        since = self.last_read_s
        self.last_read_s = self.now_s()
        if self.gated:
            fresh, self._taken = [(m, since) for m in self._taken], []
            return fresh
        return [(m, since) for m in self._read(None)]

    def take(self, limit: int | None) -> int:
        """Lockstep's counted read: datagrams until ``limit`` messages (None: all there are)."""
        got = self._read(limit)
        self._taken.extend(got)
        return self._last_read_count

    def _read(self, limit: int | None) -> list[SensorMsg]:
        fresh = []
        self._last_read_count = 0
        while limit is None or self._last_read_count < limit:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, OSError):
                break
            self.received += 1
            msgs = self.mav.parse_buffer(data) or []
            if self.counted_source is None or addr[1] == self.counted_source:
                self._last_read_count += sum(1 for m in msgs if m.get_type() != "BAD_DATA")
            if drop_partial_frame(self.mav):
                self._reject("truncated")
            for m in msgs:
                if m.get_type() != "ADSB_VEHICLE":
                    self._reject("bad_data" if m.get_type() == "BAD_DATA" else "other_message")
                    continue
                if m.ICAO_address != self.icao_address or (m.flags & FLAGS) != FLAGS:
                    self._reject("unknown_or_incomplete")
                    continue
                pos, vel = decode_adsb(m, self.home)
                if not all(math.isfinite(x) for x in (*pos, *vel)):
                    self._reject("non_finite")
                    continue
                self._seq += 1
                self.value = SensorMsg(self._seq, self.now_s(), pos, vel)
                fresh.append(self.value)
        return fresh

    def close(self) -> None:
        self.sock.close()

"""The obstacle as MAVLink traffic: ADSB_VEHICLE reports over UDP (pymavlink codec), sent by
the obstacle simulator and read by the ground station's obstacle sensing."""

from __future__ import annotations

import math
import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from coordination.geo import enu_to_geodetic, geodetic_to_enu
from pacekeeper.wire import SensorMsg

TRAFFIC_SYSID = 200
ICAO_ADDRESS = 0x50_4B_01  # a fixed, made-up address for the simulated intruder
FLAGS = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_HEADING
         | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN)


class TrafficSender:
    def __init__(self, host: str, port: int, home: tuple[float, float, float], callsign: str = "INTRUDER"):
        self.addr = (host, port)
        self.home = home
        self.callsign = callsign.encode()[:9]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink.MAVLink(None, srcSystem=TRAFFIC_SYSID, srcComponent=mavlink.MAV_COMP_ID_ADSB)

    def send(self, pos_enu_m, vel_enu_mps) -> None:
        lat, lon, alt = enu_to_geodetic(pos_enu_m[0], pos_enu_m[1], pos_enu_m[2], self.home)
        ve, vn, vu = vel_enu_mps
        heading_cdeg = int(round(math.degrees(math.atan2(ve, vn)) % 360 * 100)) % 36000
        msg = self.mav.adsb_vehicle_encode(
            ICAO_ADDRESS, int(round(lat * 1e7)), int(round(lon * 1e7)), mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
            int(round(alt * 1000)), heading_cdeg, int(round(math.hypot(ve, vn) * 100)), int(round(vu * 100)),
            self.callsign, mavlink.ADSB_EMITTER_TYPE_UAV, 0, FLAGS, 0)
        try:
            self.sock.sendto(msg.pack(self.mav), self.addr)
        except OSError:
            pass  # the ground station is not listening (yet): traffic is fire-and-forget

    def close(self) -> None:
        self.sock.close()


class TrafficReceiver:
    """The ground station's obstacle sensor: the newest valid ADSB_VEHICLE, as a ``SensorMsg``."""

    def __init__(self, port: int, home: tuple[float, float, float], now_s, host: str = "127.0.0.1"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.home, self.now_s = home, now_s
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self.mav.robust_parsing = True
        self.value: SensorMsg | None = None
        self.received = 0
        self.rejected: dict = {}
        self._seq = 0

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def get(self) -> SensorMsg | None:
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError, OSError):
                break
            self.received += 1
            msgs = self.mav.parse_buffer(data) or []
            if self.mav.buf_len() > 0:  # a truncated frame: drop it, do not let it eat the next datagram
                self._reject("truncated")
                self.mav.buf = bytearray()
                self.mav.buf_index = 0
                self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            for m in msgs:
                if m.get_type() != "ADSB_VEHICLE":
                    self._reject("bad_data" if m.get_type() == "BAD_DATA" else "other_message")
                    continue
                if m.ICAO_address != ICAO_ADDRESS or (m.flags & FLAGS) != FLAGS:
                    self._reject("unknown_or_incomplete")
                    continue
                e, n, u = geodetic_to_enu(m.lat / 1e7, m.lon / 1e7, m.altitude / 1000.0, self.home)
                speed = m.hor_velocity / 100.0
                hdg = math.radians(m.heading / 100.0)
                vel = (speed * math.sin(hdg), speed * math.cos(hdg), m.ver_velocity / 100.0)
                if not all(math.isfinite(x) for x in (e, n, u, *vel)):
                    self._reject("non_finite")
                    continue
                self._seq += 1
                self.value = SensorMsg(self._seq, self.now_s(), (e, n, u), vel)
        return self.value

    def close(self) -> None:
        self.sock.close()

"""The simulated obstacle's ADS-B transponder: ADSB_VEHICLE reports over UDP (pymavlink codec),
read by the ground station's obstacle sensing (``ground_station.traffic``)."""

from __future__ import annotations

import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlinkio.adsb import ICAO_ADDRESS, TRAFFIC_SYSID, encode_adsb


class TrafficSender:
    def __init__(self, host: str, port: int, home: tuple[float, float, float], callsign: str = "INTRUDER",
                 icao_address: int = ICAO_ADDRESS):
        self.addr = (host, port)
        self.icao_address = icao_address
        self.home = home
        self.callsign = callsign.encode()[:9]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # bound now, so the port its reports come from is known before the first (lockstep counts
        # the reports from it: a spoofer's are read, judged and never counted)
        self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
        self.source_port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=TRAFFIC_SYSID, srcComponent=mavlink.MAV_COMP_ID_ADSB)
        self.sent = 0  # reports sent (lockstep counts them per tick)

    def send(self, pos_enu_m, vel_enu_mps) -> None:
        msg = encode_adsb(self.mav, pos_enu_m, vel_enu_mps, self.home, self.callsign, self.icao_address)
        try:
            self.sock.sendto(msg.pack(self.mav), self.addr)
            self.sent += 1
        except OSError:
            pass  # the ground station is not listening (yet): traffic is fire-and-forget

    def close(self) -> None:
        self.sock.close()

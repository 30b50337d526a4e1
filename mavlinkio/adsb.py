"""The obstacle as ADS-B traffic: one ADSB_VEHICLE message <-> its position and velocity in the
mission's ENU frame about a home point."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from coordination.geo import enu_to_geodetic, geodetic_to_enu

TRAFFIC_SYSID = 200
ICAO_ADDRESS = 0x50_4B_01  # the simulated intruder's default (a mission's obstacle.icao_address)
FLAGS = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_HEADING
         | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN)


def encode_adsb(mav: mavlink.MAVLink, pos_enu_m, vel_enu_mps, home: tuple[float, float, float],
                callsign: bytes, icao_address: int = ICAO_ADDRESS) -> mavlink.MAVLink_adsb_vehicle_message:
    lat, lon, alt = enu_to_geodetic(pos_enu_m[0], pos_enu_m[1], pos_enu_m[2], home)
    ve, vn, vu = vel_enu_mps
    heading_cdeg = int(round(math.degrees(math.atan2(ve, vn)) % 360 * 100)) % 36000
    return mav.adsb_vehicle_encode(
        icao_address, int(round(lat * 1e7)), int(round(lon * 1e7)), mavlink.ADSB_ALTITUDE_TYPE_GEOMETRIC,
        int(round(alt * 1000)), heading_cdeg, int(round(math.hypot(ve, vn) * 100)), int(round(vu * 100)),
        callsign, mavlink.ADSB_EMITTER_TYPE_UAV, 0, FLAGS, 0)


def decode_adsb(m, home: tuple[float, float, float]) -> tuple[tuple, tuple]:
    """``(pos_enu_m, vel_enu_mps)`` of one ADSB_VEHICLE message (cm/s velocities, cdeg heading)."""
    e, n, u = geodetic_to_enu(m.lat / 1e7, m.lon / 1e7, m.altitude / 1000.0, home)
    speed = m.hor_velocity / 100.0
    hdg = math.radians(m.heading / 100.0)
    return (e, n, u), (speed * math.sin(hdg), speed * math.cos(hdg), m.ver_velocity / 100.0)

"""Local ENU (metres) <-> geodetic (degrees, metres) about a home point, flat-earth.

Good to millimetres over the few hundred metres of a mission; MAVLink carries positions as
degrees * 1e7 and millimetres, so both the vehicles and the obstacle's traffic reports use this.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius


def enu_to_geodetic(east_m: float, north_m: float, up_m: float, home: tuple[float, float, float]):
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 + up_m


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float, home: tuple[float, float, float]):
    lat0, lon0, alt0 = home
    north = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
    east = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return east, north, alt_m - alt0

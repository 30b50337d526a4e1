"""Frames: the mission's local ENU (metres) <-> MAVLink's local NED, and <-> geodetic (degrees,
metres) about a home point, flat-earth.

Good to millimetres over the few hundred metres of a mission; MAVLink carries positions as
degrees * 1e7 and millimetres, so both the vehicles and the obstacle's traffic reports use this.
"""

from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius
DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # the usual SITL home (Zurich), overridable per vehicle


def enu_to_ned(v) -> np.ndarray:
    """``north = y, east = x, down = -z``."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


def ned_to_enu(v) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]], dtype=float)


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

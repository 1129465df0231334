"""Local NED <-> geodetic, for GPS_RAW_INT (the SITL encodes with it, the service decodes).

Azimuthal equidistant projection on a sphere of radius 6 371 km about a reference point, as PX4's
``map_projection`` does; over a flight's few kilometres its error is far below a GPS's. Altitude is
AMSL, positive up, so ``alt = alt_ref - d``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_371_000.0


@dataclass(frozen=True)
class GeoReference:
    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_geodetic(self, n_m: float, e_m: float, d_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of a NED offset from the reference."""
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        x, y = n_m / EARTH_RADIUS_M, e_m / EARTH_RADIUS_M
        c = math.hypot(x, y)
        if c < 1e-15:
            return self.lat_deg, self.lon_deg, self.alt_m - d_m
        sin_c, cos_c = math.sin(c), math.cos(c)
        sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
        lat = math.asin(cos_c * sin_lat0 + x * sin_c * cos_lat0 / c)
        lon = lon0 + math.atan2(y * sin_c, c * cos_lat0 * cos_c - x * sin_lat0 * sin_c)
        return math.degrees(lat), math.degrees(lon), self.alt_m - d_m

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """NED offset (m) of a geodetic point from the reference (inverse of to_geodetic)."""
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        cos_dlon = math.cos(lon - lon0)
        arg = max(-1.0, min(1.0, sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_dlon))
        c = math.acos(arg)
        k = c / math.sin(c) if c > 1e-15 else 1.0
        n = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_dlon) * EARTH_RADIUS_M
        e = k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS_M
        return n, e, self.alt_m - alt_m


def wind_from_direction_deg(wind_ned) -> float:
    """Meteorological convention: the direction the wind comes FROM, degrees clockwise from north."""
    return float((math.degrees(math.atan2(-wind_ned[1], -wind_ned[0])) + 360.0) % 360.0)

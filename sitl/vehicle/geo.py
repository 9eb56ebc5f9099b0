"""Flat-earth conversions between WGS84 latitude/longitude and local NED around an origin.

Good to millimetres over the few kilometres a simulated mission covers. Altitudes are metres AMSL;
``down_m`` is positive below the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6378137.0  # WGS84 equatorial radius [m]


@dataclass(frozen=True)
class GeoOrigin:
    """The point (lat, lon, alt AMSL) at which local NED is (0, 0, 0)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(north_m, east_m, down_m) of a global point relative to this origin."""
        north_m = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east_m = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return north_m, east_m, self.alt_m - alt_m

    def to_global(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of a local NED point."""
        lat_deg = self.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon_deg = self.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat_deg, lon_deg, self.alt_m - down_m


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi

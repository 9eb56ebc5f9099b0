"""WGS-84 latitude/longitude <-> local NED around an origin.

A local tangent plane with the ellipsoid's radii of curvature at the origin: errors stay below
a centimetre within a few kilometres, which covers a companion's working area. Degrees and metres
here; MAVLink's 1e7-degree integers are converted in ``companion.io`` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_A = 6378137.0  # WGS-84 semi-major axis [m]
_E2 = 6.69437999014e-3  # first eccentricity squared


@dataclass(frozen=True)
class GeoOrigin:
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL [m]

    def _radii(self) -> tuple[float, float]:
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - _E2 * s * s)
        r_meridian = _A * (1.0 - _E2) / w**3  # north-south radius of curvature
        r_normal = _A / w  # east-west radius of curvature
        return r_meridian, r_normal

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """(north_m, east_m, down_m) of a geodetic position relative to this origin."""
        rm, rn = self._radii()
        north = math.radians(lat_deg - self.lat_deg) * rm
        east = math.radians(lon_deg - self.lon_deg) * rn * math.cos(math.radians(self.lat_deg))
        return north, east, self.alt_m - alt_m

    def to_geodetic(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of a local NED position; inverse of :meth:`to_ned`."""
        rm, rn = self._radii()
        lat = self.lat_deg + math.degrees(north_m / rm)
        lon = self.lon_deg + math.degrees(east_m / (rn * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_m - down_m

"""The planning frame on the globe: ENU metres about a geodetic origin, through pymap3d.

The planning frame is x east, y north, z up, in metres from a :class:`GeoOrigin` (WGS 84
latitude and longitude in degrees, altitude in metres above the ellipsoid). Vehicles
report and take positions as latitude, longitude and altitude; these two functions are the
only place the adapters convert between the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """Where the planning frame's (0, 0, 0) is on the globe."""

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat) and -90.0 <= self.lat <= 90.0):
            raise ValueError(f"origin latitude must be in [-90, 90] degrees, got {self.lat}")
        if not (math.isfinite(self.lon) and -180.0 <= self.lon <= 180.0):
            raise ValueError(f"origin longitude must be in [-180, 180] degrees, got {self.lon}")
        if not math.isfinite(self.alt):
            raise ValueError(f"origin altitude must be finite, got {self.alt}")


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A geodetic position: degrees, and metres above the ellipsoid."""

    lat: float
    lon: float
    alt: float


def to_geodetic(origin: GeoOrigin, x: float, y: float, z: float = 0.0) -> GeoPoint:
    """The planning-frame point (x east, y north, z up, metres) as latitude, longitude, altitude."""
    lat, lon, alt = pymap3d.enu2geodetic(x, y, z, origin.lat, origin.lon, origin.alt)
    return GeoPoint(float(lat), float(lon), float(alt))


def to_planning(
    origin: GeoOrigin, lat: float, lon: float, alt: float | None = None
) -> tuple[float, float, float]:
    """The geodetic point as planning-frame (x, y, z); ``alt`` None is taken as the origin's."""
    x, y, z = pymap3d.geodetic2enu(
        lat, lon, origin.alt if alt is None else alt, origin.lat, origin.lon, origin.alt
    )
    return float(x), float(y), float(z)

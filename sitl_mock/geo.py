"""Geodetic ↔ local NED conversion as PX4's ``MapProjection`` (azimuthal equidistant).

Mirrors PX4 ``src/lib/geo/geo.cpp`` (``MapProjection::project`` / ``reproject``) on a sphere
of radius ``CONSTANTS_RADIUS_OF_EARTH`` = 6 371 000 m (``src/lib/geo/geo.h``), so a ground
station that maps GLOBAL_POSITION_INT of a mock vehicle into its own frame gets what it would
with real PX4. Altitude is AMSL metres, NED down = −(alt − ref_alt). No I/O.

The bridge has its own copy (``offboard.frames``; the mock imports nothing of the bridge);
both are checked against what a real PX4 SITL reported (``tests/data/px4_projection.json``,
``tests/test_px4_projection.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

EARTH_RADIUS_M = 6_371_000.0
"""PX4 ``CONSTANTS_RADIUS_OF_EARTH`` (``src/lib/geo/geo.h``), m."""


@dataclass(frozen=True)
class GeoOrigin:
    """Reference point of a local NED frame: latitude/longitude in degrees, altitude AMSL in m.

    Latitude in [−90, 90] and longitude in [−180, 180], the origins PX4's EKF accepts
    (``checkLatLonValidity``, ``src/modules/ekf2/EKF/ekf_helper.cpp``)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"GeoOrigin.{name} must be finite")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"GeoOrigin.lat_deg must be in [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"GeoOrigin.lon_deg must be in [-180, 180], got {self.lon_deg}")

    def to_ned(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> NDArray:
        """Geodetic → local NED metres, shape (..., 3) (PX4 ``MapProjection::project``)."""
        lat, lon = np.radians(lat_deg), np.radians(lon_deg)
        lat0, lon0 = np.radians(self.lat_deg), np.radians(self.lon_deg)
        cos_dlon = np.cos(lon - lon0)
        arg = np.clip(np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * cos_dlon, -1, 1)
        c = np.arccos(arg)
        k = np.where(np.abs(c) > 1e-12, c / np.where(c == 0.0, 1.0, np.sin(c)), 1.0)
        north = k * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * cos_dlon)
        east = k * np.cos(lat) * np.sin(lon - lon0)
        down = -(np.asarray(alt_m, dtype=float) - self.alt_m)
        return np.stack(np.broadcast_arrays(north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, down),
                        axis=-1)

    def to_geodetic(self, p_ned: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Local NED metres (..., 3) → (lat_deg, lon_deg, alt_m) (PX4 ``reproject``; longitude
        wrapped to [−180, 180) as MAVLink carries it)."""
        p = np.asarray(p_ned, dtype=float)
        if p.shape[-1:] != (3,):
            raise ValueError(f"p_ned must have shape (..., 3), got {p.shape}")
        x, y = p[..., 0] / EARTH_RADIUS_M, p[..., 1] / EARTH_RADIUS_M
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
        c = np.hypot(x, y)
        sin_c, cos_c = np.sin(c), np.cos(c)
        # At c = 0 (x = y = 0) every term with x or y vanishes: asin(sin lat0) = lat0 and
        # atan2(0, 0) = 0 give the origin without a branch.
        sinc = sin_c / np.where(c > 0.0, c, 1.0)
        lat = np.arcsin(np.clip(cos_c * sin_lat0 + (x * cos_lat0) * sinc, -1.0, 1.0))
        lon = lon0 + np.arctan2(y * sin_c, (c * cos_lat0) * cos_c - (x * sin_lat0) * sin_c)
        lon_deg = (np.degrees(lon) + 180.0) % 360.0 - 180.0
        return np.degrees(lat), lon_deg, self.alt_m - p[..., 2]

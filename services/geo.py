"""Geodetic coordinates and the local tangent plane (east, north, up) around an anchor.

The robot's local frame is anchored at the first valid GPS fix, or a configured origin. A
point's latitude, longitude and altitude come from its local (east, north, up) through the
WGS84 ellipsoid: geodetic to earth-centred earth-fixed (ECEF), then rotated into the local
frame at the anchor. This is exact, not a flat-earth approximation, so it holds over the
40 m yard of Açıkel & Gökçen and beyond. (Constants: NIMA TR8350.2, WGS84.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from services.geometry import Array

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


@dataclass(frozen=True)
class GeoAnchor:
    """The local frame's origin: degrees and metres above the ellipsoid (or MSL, as given)."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float = 0.0


def geodetic_to_ecef(lat_deg: Any, lon_deg: Any, alt_m: Any) -> Array:
    lat, lon = (
        np.radians(np.asarray(lat_deg, dtype=np.float64)),
        np.radians(np.asarray(lon_deg, dtype=np.float64)),
    )
    h = np.asarray(alt_m, dtype=np.float64)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - WGS84_E2) + h) * np.sin(lat),
        ],
        axis=-1,
    )


def ecef_to_geodetic(ecef: Any) -> tuple[Array, Array, Array]:
    """Bowring's method, iterated: better than a millimetre near the surface."""
    p = np.asarray(ecef, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    lon = np.arctan2(y, x)
    rho = np.hypot(x, y)
    lat = np.arctan2(z, rho * (1.0 - WGS84_E2))
    for _ in range(5):
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = rho / np.cos(lat) - n
        lat = np.arctan2(z, rho * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    h = rho / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), h


def _rotation(anchor: GeoAnchor) -> Array:
    lat, lon = np.radians(anchor.latitude_deg), np.radians(anchor.longitude_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def geodetic_to_enu(anchor: GeoAnchor, lat_deg: Any, lon_deg: Any, alt_m: Any) -> Array:
    """Geodetic positions to (N, 3) east, north, up metres from the anchor."""
    origin = geodetic_to_ecef(anchor.latitude_deg, anchor.longitude_deg, anchor.altitude_m)
    delta = geodetic_to_ecef(lat_deg, lon_deg, alt_m) - origin
    result: Array = delta @ _rotation(anchor).T
    return result


def enu_to_geodetic(anchor: GeoAnchor, enu: Any) -> tuple[Array, Array, Array]:
    """(N, 3) east, north, up metres from the anchor to latitude, longitude, altitude."""
    origin = geodetic_to_ecef(anchor.latitude_deg, anchor.longitude_deg, anchor.altitude_m)
    ecef = np.asarray(enu, dtype=np.float64) @ _rotation(anchor) + origin
    return ecef_to_geodetic(ecef)

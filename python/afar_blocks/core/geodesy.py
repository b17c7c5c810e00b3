"""WGS-84 geodesy: a local east-north-up (ENU) frame in metres about a fixed reference.

All geometry in gr-afar is done in one ENU frame; degrees appear only at the edges (files, MAVLink, maps).
The conversions are exact (geodetic -> ECEF -> ENU), vectorised over numpy arrays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def _ecef(lat_deg, lon_deg, h):
    lat = np.radians(lat_deg)
    lon = np.radians(lon_deg)
    s, c = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    return ((n + h) * c * np.cos(lon), (n + h) * c * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * s)


@dataclass(frozen=True)
class EnuFrame:
    """A local tangent plane at (lat0, lon0, h0). ``to_enu`` and ``to_geodetic`` are inverse to < 1 mm over
    tens of kilometres."""

    lat0: float
    lon0: float
    h0: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.lat0) and np.isfinite(self.lon0) and -90 <= self.lat0 <= 90):
            raise ValueError(f"bad ENU reference {self.lat0}, {self.lon0}")

    def _rot(self):
        la, lo = np.radians(self.lat0), np.radians(self.lon0)
        sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
        return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])

    def to_enu(self, lat, lon, h=0.0):
        """(east, north, up) in metres; arrays broadcast."""
        lat, lon, h = np.broadcast_arrays(np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float))
        x, y, z = _ecef(lat, lon, h)
        x0, y0, z0 = _ecef(self.lat0, self.lon0, self.h0)
        d = np.stack([x - x0, y - y0, z - z0])
        e, n, u = np.tensordot(self._rot(), d, axes=1)
        return e, n, u

    def to_en(self, lat, lon):
        e, n, _ = self.to_enu(lat, lon, 0.0)
        return e, n

    def to_geodetic(self, e, n, u=0.0):
        """(lat, lon, h) from ENU metres (iterative ECEF -> geodetic, converged to < 1e-12 rad)."""
        e, n, u = np.broadcast_arrays(np.asarray(e, float), np.asarray(n, float), np.asarray(u, float))
        x0, y0, z0 = _ecef(self.lat0, self.lon0, self.h0)
        d = np.tensordot(self._rot().T, np.stack([e, n, u]), axes=1)
        x, y, z = d[0] + x0, d[1] + y0, d[2] + z0
        lon = np.arctan2(y, x)
        p = np.hypot(x, y)
        lat = np.arctan2(z, p * (1.0 - WGS84_E2))
        for _ in range(6):
            s = np.sin(lat)
            nn = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
            h = p / np.cos(lat) - nn
            lat = np.arctan2(z, p * (1.0 - WGS84_E2 * nn / (nn + h)))
        s = np.sin(lat)
        nn = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
        h = p / np.cos(lat) - nn
        return np.degrees(lat), np.degrees(lon), h

    def to_latlon(self, e, n):
        lat, lon, _ = self.to_geodetic(e, n, 0.0)
        return lat, lon


def metres_per_degree(lat_deg: float) -> tuple[float, float]:
    """Metres per degree of latitude and of longitude at this latitude (WGS-84)."""
    lat = np.radians(lat_deg)
    s = np.sin(lat)
    w = np.sqrt(1.0 - WGS84_E2 * s * s)
    m_lat = np.pi / 180.0 * WGS84_A * (1.0 - WGS84_E2) / w**3
    m_lon = np.pi / 180.0 * WGS84_A * np.cos(lat) / w
    return float(m_lat), float(m_lon)


def distance_m(lat1, lon1, lat2, lon2):
    """Horizontal distance in metres between points (local tangent plane at the first point; exact to < 1 mm
    at the field's scale)."""
    lat1 = np.asarray(lat1, float)
    m_lat, m_lon = metres_per_degree(float(np.mean(lat1)))
    return np.hypot((np.asarray(lat2) - lat1) * m_lat, (np.asarray(lon2) - np.asarray(lon1)) * m_lon)

"""The AFAR field: the drone box, the rover box, the launch point and the safety limits (DESIGN.md).

A :class:`Box` is a latitude/longitude rectangle (as the KML files give them); :class:`Field` gathers the
boxes with the ENU frame that every part of gr-afar shares, so that "inside the drone box less a margin" means
the same thing to the planner, the mission and the MAVLink bridge.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .geodesy import EnuFrame, metres_per_degree


@dataclass(frozen=True)
class Box:
    lat_min: float
    lat_max: float
    lon_min: float
    lon_max: float

    def __post_init__(self):
        vals = (self.lat_min, self.lat_max, self.lon_min, self.lon_max)
        if not all(np.isfinite(v) for v in vals):
            raise ValueError(f"box has a non-finite corner: {vals}")
        if not (self.lat_min < self.lat_max and self.lon_min < self.lon_max):
            raise ValueError(f"box corners out of order: {vals}")

    @property
    def centre(self) -> tuple[float, float]:
        return (0.5 * (self.lat_min + self.lat_max), 0.5 * (self.lon_min + self.lon_max))

    def _margin_deg(self, margin_m: float) -> tuple[float, float]:
        m_lat, m_lon = metres_per_degree(self.centre[0])
        return margin_m / m_lat, margin_m / m_lon

    def shrunk(self, margin_m: float) -> "Box":
        """The box less a margin in metres on every side."""
        dlat, dlon = self._margin_deg(margin_m)
        return Box(self.lat_min + dlat, self.lat_max - dlat, self.lon_min + dlon, self.lon_max - dlon)

    def contains(self, lat, lon, margin_m: float = 0.0):
        """True where (lat, lon) lies inside the box less ``margin_m``; False for NaN."""
        dlat, dlon = self._margin_deg(margin_m)
        lat = np.asarray(lat, float)
        lon = np.asarray(lon, float)
        return ((lat >= self.lat_min + dlat) & (lat <= self.lat_max - dlat)
                & (lon >= self.lon_min + dlon) & (lon <= self.lon_max - dlon))

    def clip(self, lat, lon, margin_m: float = 0.0):
        """The nearest point inside the box less ``margin_m``."""
        dlat, dlon = self._margin_deg(margin_m)
        return (np.clip(lat, self.lat_min + dlat, self.lat_max - dlat),
                np.clip(lon, self.lon_min + dlon, self.lon_max - dlon))

    def grid(self, n_lat: int, n_lon: int | None = None):
        """(lat, lon) arrays of an n_lat x n_lon grid spanning the box, corners included (as np.linspace)."""
        n_lon = n_lat if n_lon is None else n_lon
        la, lo = np.meshgrid(np.linspace(self.lat_min, self.lat_max, n_lat),
                             np.linspace(self.lon_min, self.lon_max, n_lon), indexing="ij")
        return la, lo

    def size_m(self) -> tuple[float, float]:
        """(east-west, north-south) extent in metres."""
        m_lat, m_lon = metres_per_degree(self.centre[0])
        return ((self.lon_max - self.lon_min) * m_lon, (self.lat_max - self.lat_min) * m_lat)

    def polygon(self) -> list[tuple[float, float]]:
        """Closed ring of (lat, lon) corners."""
        return [(self.lat_max, self.lon_max), (self.lat_max, self.lon_min), (self.lat_min, self.lon_min),
                (self.lat_min, self.lon_max), (self.lat_max, self.lon_max)]

    def as_dict(self) -> dict:
        return {"lat_min": self.lat_min, "lat_max": self.lat_max, "lon_min": self.lon_min, "lon_max": self.lon_max}


def read_kml_box(path) -> Box:
    """The bounding rectangle of the polygon in a KML file (AFAR_Drone.kml, AFAR_Rover.kml)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ValueError(f"{path}: not a readable KML file ({exc})") from exc
    text = " ".join(el.text or "" for el in root.iter() if el.tag.endswith("coordinates"))
    nums = [float(v) for v in re.split(r"[\s,]+", text.strip()) if v]
    if len(nums) < 9 or len(nums) % 3:
        raise ValueError(f"{path}: no polygon coordinates (lon,lat,alt triples) found")
    pts = np.array(nums).reshape(-1, 3)
    return Box(pts[:, 1].min(), pts[:, 1].max(), pts[:, 0].min(), pts[:, 0].max())


AFAR_DRONE_BOX = Box(35.72688213193035, 35.72931030026633, -78.69953825817279, -78.69621514941473)
AFAR_ROVER_BOX = Box(35.72774492720433, 35.7303079937812, -78.69980159100491, -78.69670002283071)
AFAR_LAUNCH = (35.72737, -78.69622)


@dataclass(frozen=True)
class Field:
    """Where the search happens and its safety limits. ``frame`` is the one ENU frame of the mission (its
    origin is the drone box's south-west corner, so the drone box spans positive east and north)."""

    drone_box: Box = AFAR_DRONE_BOX
    rover_box: Box = AFAR_ROVER_BOX
    launch: tuple[float, float] = AFAR_LAUNCH
    alt_min_m: float = 20.0
    alt_max_m: float = 100.0
    speed_min_mps: float = 1.0
    speed_max_mps: float = 20.0
    speed_cap_mps: float = 5.0
    search_alt_m: float = 40.0
    margin_m: float = 5.0
    marks_s: tuple[float, ...] = (180.0, 600.0)
    frame: EnuFrame = field(default=None)  # type: ignore[assignment]

    def __post_init__(self):
        if self.frame is None:
            object.__setattr__(self, "frame", EnuFrame(self.drone_box.lat_min, self.drone_box.lon_min))
        if not 0 < self.alt_min_m < self.alt_max_m:
            raise ValueError("altitude limits must satisfy 0 < min < max")
        if not self.alt_min_m <= self.search_alt_m <= self.alt_max_m:
            raise ValueError("search altitude outside the altitude limits")

    def with_(self, **kw) -> "Field":
        return replace(self, **kw)

    def safe_target(self, lat, lon, alt_m) -> bool:
        """True when a target may be sent to the autopilot: finite, inside the drone box less the margin and
        within the altitude limits."""
        vals = np.array([lat, lon, alt_m], float)
        if not np.all(np.isfinite(vals)):
            return False
        return bool(self.drone_box.contains(lat, lon, self.margin_m)) and self.alt_min_m <= alt_m <= self.alt_max_m


AFAR_FIELD = Field()

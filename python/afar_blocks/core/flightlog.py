"""Flight records in the CSV format of ../shared/data/afar-testbed, with their truth and takeoff time.

Two layouts are read (see that folder's README): the testbed flights (``t_s, radio_utc, lat, lon, alt_m,
yaw_deg, pitch_deg, roll_deg, speed_mps, vz_mps, power_db, quality_db``) and the emulator flight (``t_s,
radio_utc, gps_utc, lat, lon, alt_m, heading_deg, vn_mps, ve_mps, vd_mps, roll_rad, pitch_rad, yaw_rad, gps_fix,
gps_sats, power_db, quality_db``). Either becomes a :class:`FlightRecord` of numpy arrays with the same names.
Truth and takeoff time come from a ``*-flights.json`` / ``*-flight.json`` beside the CSV when it names the
flight; takeoff defaults to the first reading above 1 m.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REQUIRED = ("t_s", "lat", "lon", "alt_m", "power_db", "quality_db")


@dataclass
class FlightRecord:
    name: str
    path: Path
    t_s: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt_m: np.ndarray
    heading_deg: np.ndarray
    speed_mps: np.ndarray
    vz_mps: np.ndarray
    power_db: np.ndarray
    quality_db: np.ndarray
    takeoff_s: float
    truth: tuple[float, float] | None = None
    meta: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def __len__(self):
        return self.t_s.size

    @property
    def t_mission(self) -> np.ndarray:
        """Seconds since takeoff (the mission clock: marks are at 180 s and 600 s)."""
        return self.t_s - self.takeoff_s

    def until(self, t_mission: float) -> np.ndarray:
        """Boolean mask of the readings taken up to ``t_mission`` seconds after takeoff."""
        return self.t_mission <= t_mission


def _float_col(rows, idx, path, name):
    try:
        return np.array([r[idx] if r[idx] != "" else "nan" for r in rows], dtype=float)
    except (ValueError, IndexError) as exc:
        raise ValueError(f"{path}: column {name!r} has a value that is not a number ({exc})") from exc


def find_flight_meta(csv_path) -> dict:
    """The entry for this flight in a ``*-flights.json`` or ``*-flight.json`` beside it, or {}."""
    csv_path = Path(csv_path)
    name = csv_path.stem
    for meta_path in sorted(csv_path.parent.glob("*.json")):
        if not (meta_path.name.endswith("-flights.json") or meta_path.name.endswith("-flight.json")):
            continue
        try:
            entries = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{meta_path}: not valid JSON ({exc})") from exc
        if isinstance(entries, dict):
            entries = [entries]
        for e in entries:
            if isinstance(e, dict) and e.get("flight") == name:
                return dict(e, _meta_path=str(meta_path))
    return {}


def read_flight(path, *, takeoff_s: float | None = None, truth: tuple[float, float] | None = None,
                takeoff_alt_m: float = 1.0) -> FlightRecord:
    """Read a flight record. ``takeoff_s`` and ``truth`` override what the JSON beside it says."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such flight record")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: empty file") from None
        rows = [r for r in reader if r]
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ValueError(f"{path}: not a flight record: lacks column(s) {', '.join(missing)}")
    if not rows:
        raise ValueError(f"{path}: flight record has no readings")
    bad = [i for i, r in enumerate(rows) if len(r) != len(header)]
    if bad:
        raise ValueError(f"{path}: line {bad[0] + 2} has {len(rows[bad[0]])} fields, header has {len(header)}")
    col = {h: i for i, h in enumerate(header)}

    def get(name, default=None):
        if name in col:
            return _float_col(rows, col[name], path, name)
        return None if default is None else np.full(len(rows), default, float)

    t = get("t_s")
    if np.any(~np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError(f"{path}: t_s must be finite and non-decreasing")
    heading = get("yaw_deg")
    if heading is None:
        heading = get("heading_deg", np.nan)
    speed = get("speed_mps")
    vz = get("vz_mps")
    extra = {}
    if "vn_mps" in col and "ve_mps" in col:
        vn, ve = get("vn_mps"), get("ve_mps")
        extra.update(vn_mps=vn, ve_mps=ve)
        if speed is None:
            speed = np.hypot(vn, ve)
    if vz is None:
        vz = -get("vd_mps") if "vd_mps" in col else np.full(t.size, np.nan)
    if speed is None:
        speed = np.full(t.size, np.nan)
    for name in ("pitch_deg", "roll_deg", "roll_rad", "pitch_rad", "yaw_rad", "gps_fix", "gps_sats"):
        if name in col:
            extra[name] = get(name)
    if "radio_utc" in col:
        extra["radio_utc"] = [r[col["radio_utc"]] for r in rows]

    meta = find_flight_meta(path)
    alt = get("alt_m")
    if takeoff_s is None:
        takeoff_s = meta.get("takeoff_s")
    if takeoff_s is None:
        up = np.flatnonzero(alt > takeoff_alt_m)
        takeoff_s = float(t[up[0]]) if up.size else float(t[0])
    if truth is None and isinstance(meta.get("rover_truth"), dict):
        truth = (float(meta["rover_truth"]["lat"]), float(meta["rover_truth"]["lon"]))
    return FlightRecord(name=path.stem, path=path, t_s=t, lat=get("lat"), lon=get("lon"), alt_m=alt,
                        heading_deg=heading, speed_mps=speed, vz_mps=vz, power_db=get("power_db"),
                        quality_db=get("quality_db"), takeoff_s=float(takeoff_s), truth=truth, meta=meta,
                        extra=extra)


def list_flights(directory) -> list[Path]:
    """Every flight record (CSV with the required columns) in a folder, sorted by name."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"{directory}: not a folder of flight records")
    out = []
    for p in sorted(directory.glob("*.csv")):
        with open(p, newline="") as f:
            header = [h.strip() for h in next(csv.reader(f), [])]
        if all(c in header for c in REQUIRED):
            out.append(p)
    return out

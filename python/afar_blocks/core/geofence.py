"""The geofence: the last gate between the mission and the autopilot (DESIGN.md, "Safety first").

A target may reach the autopilot only when it is finite, inside the drone box less the margin and within the
altitude limits (20..100 m above home by default). :class:`Geofence` decides, for every target, whether it
passes, is clipped onto the nearest allowed point (``mode="clip"``) or is refused (``mode="refuse"``, and always
for non-finite or non-numeric values), and it does so on the values *as they will be encoded on the wire*:
latitude and longitude as int32 degrees x 1e7, altitude as a float32, so that rounding cannot carry a clipped
target a centimetre outside the box. :meth:`Geofence.allows_wire` is the final check the MAVLink bridge runs on
the encoded fields of every SET_POSITION_TARGET_GLOBAL_INT just before the bytes are written.

Speed is capped, not fenced: a requested speed is clipped to ``speed_min_mps .. speed_cap_mps`` (1..5 m/s by
default) in both modes; a missing or non-positive speed means "leave the autopilot's speed as it is".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .field import AFAR_FIELD, Box, Field
from .geodesy import metres_per_degree

E7 = 10_000_000
MODES = ("clip", "refuse")


class GeofenceViolation(RuntimeError):
    """Raised by the bridge's send path when an encoded target fails the final check (it is then not sent)."""


@dataclass(frozen=True)
class FenceDecision:
    """What the geofence made of one target.

    ``action`` is "pass" (sent unchanged, up to the wire's 1e-7 degree rounding), "clipped" (sent, moved onto the
    allowed region) or "refused" (not sent). For a target that may be sent, ``lat_e7``/``lon_e7``/``alt_m`` are
    exactly what goes on the wire; ``heading_deg`` is None when no yaw is to be sent, ``speed_mps`` None when
    the speed is to be left alone."""

    ok: bool
    action: str
    lat: float
    lon: float
    alt_m: float
    lat_e7: int
    lon_e7: int
    heading_deg: float | None
    speed_mps: float | None
    reason: str

    def as_dict(self) -> dict:
        return {"ok": self.ok, "action": self.action, "lat": self.lat, "lon": self.lon, "alt_m": self.alt_m,
                "heading_deg": self.heading_deg, "speed_mps": self.speed_mps, "reason": self.reason}


def _num(v) -> float | None:
    """A float from an int/float (numpy scalars included); None for anything else (bool, str, None, ...)."""
    if isinstance(v, (bool, np.bool_)) or v is None:
        return None
    if isinstance(v, (int, float, np.integer, np.floating)):
        return float(v)
    return None


def _f32(x: float) -> float:
    return float(np.float32(x))


class Geofence:
    """The fence of one field: the drone box less ``margin_m`` and ``alt_min_m .. alt_max_m`` above home.

    Defaults come from ``field`` (AFAR_FIELD: drone box, 5 m margin, 20..100 m, 1..5 m/s)."""

    def __init__(self, field: Field = AFAR_FIELD, *, mode: str = "clip", box: Box | None = None,
                 margin_m: float | None = None, alt_min_m: float | None = None, alt_max_m: float | None = None,
                 speed_cap_mps: float | None = None, speed_min_mps: float | None = None):
        if mode not in MODES:
            raise ValueError(f"geofence mode must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.box = field.drone_box if box is None else box
        self.margin_m = float(field.margin_m if margin_m is None else margin_m)
        self.alt_min_m = float(field.alt_min_m if alt_min_m is None else alt_min_m)
        self.alt_max_m = float(field.alt_max_m if alt_max_m is None else alt_max_m)
        self.speed_cap_mps = float(field.speed_cap_mps if speed_cap_mps is None else speed_cap_mps)
        self.speed_min_mps = float(field.speed_min_mps if speed_min_mps is None else speed_min_mps)
        vals = (self.margin_m, self.alt_min_m, self.alt_max_m, self.speed_cap_mps, self.speed_min_mps)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"geofence limits must be finite: {vals}")
        if self.margin_m < 0:
            raise ValueError("geofence margin must be >= 0")
        if not 0 < self.alt_min_m < self.alt_max_m:
            raise ValueError(f"geofence altitude limits must satisfy 0 < min < max, got "
                             f"{self.alt_min_m}..{self.alt_max_m}")
        if not 0 < self.speed_min_mps <= self.speed_cap_mps:
            raise ValueError(f"geofence speeds must satisfy 0 < min <= cap, got {self.speed_min_mps}.."
                             f"{self.speed_cap_mps}")
        if self.speed_cap_mps > field.speed_max_mps:
            raise ValueError(f"speed cap {self.speed_cap_mps} m/s above the safety limit {field.speed_max_mps} m/s")
        w, h = self.box.size_m()
        if 2 * self.margin_m >= min(w, h):
            raise ValueError(f"margin {self.margin_m} m leaves nothing of a {w:.0f} x {h:.0f} m box")
        self._m_lat, self._m_lon = metres_per_degree(self.box.centre[0])
        # The allowed region in wire units (int32 degrees x 1e7), every value of which passes contains().
        inner = self.box.shrunk(self.margin_m)
        self._lat_e7 = self._int_range(inner.lat_min, inner.lat_max, lambda v: self._inside(v, self.box.centre[1]))
        self._lon_e7 = self._int_range(inner.lon_min, inner.lon_max, lambda v: self._inside(self.box.centre[0], v))
        lo = _f32(self.alt_min_m)
        self._alt_lo = lo if lo >= self.alt_min_m else float(np.nextafter(np.float32(lo), np.float32(np.inf)))
        hi = _f32(self.alt_max_m)
        self._alt_hi = hi if hi <= self.alt_max_m else float(np.nextafter(np.float32(hi), np.float32(-np.inf)))
        lo = _f32(self.speed_min_mps)
        self._speed_lo = lo if lo >= self.speed_min_mps else float(np.nextafter(np.float32(lo), np.float32(np.inf)))
        hi = _f32(self.speed_cap_mps)
        self._speed_hi = hi if hi <= self.speed_cap_mps else float(np.nextafter(np.float32(hi), np.float32(-np.inf)))

    # -- geometry --------------------------------------------------------------------------------------------
    def _inside(self, lat: float, lon: float) -> bool:
        return bool(self.box.contains(lat, lon, self.margin_m))

    @staticmethod
    def _int_range(lo: float, hi: float, ok) -> tuple[int, int]:
        a, b = math.ceil(lo * E7), math.floor(hi * E7)
        while not ok(a / E7):
            a += 1
        while not ok(b / E7):
            b -= 1
        if a > b:
            raise ValueError("geofence region is empty at 1e-7 degree resolution")
        return a, b

    def allows(self, lat, lon, alt_m) -> bool:
        """True when a point may be flown to: finite, inside the box less the margin, within the altitudes."""
        vals = (_num(lat), _num(lon), _num(alt_m))
        if any(v is None or not math.isfinite(v) for v in vals):
            return False
        return self._inside(vals[0], vals[1]) and self.alt_min_m <= vals[2] <= self.alt_max_m

    def allows_wire(self, lat_e7, lon_e7, alt_f32) -> bool:
        """The final check, on the encoded SET_POSITION_TARGET_GLOBAL_INT fields (as the autopilot will decode
        them: degrees = int / 1e7, altitude a float32 above home)."""
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (lat_e7, lon_e7)):
            return False
        if not -2**31 <= lat_e7 < 2**31 or not -2**31 <= lon_e7 < 2**31:
            return False
        return self.allows(lat_e7 / E7, lon_e7 / E7, _f32(alt_f32))

    def outside_by_m(self, lat: float, lon: float) -> float:
        """How far (m) a finite point lies outside the box less the margin (0 inside)."""
        inner = self.box.shrunk(self.margin_m)
        dn = max(inner.lat_min - lat, 0.0, lat - inner.lat_max) * self._m_lat
        de = max(inner.lon_min - lon, 0.0, lon - inner.lon_max) * self._m_lon
        return float(math.hypot(dn, de))

    # -- decisions -------------------------------------------------------------------------------------------
    def _refuse(self, reason: str, lat=math.nan, lon=math.nan, alt=math.nan) -> FenceDecision:
        def f(v):
            v = _num(v)
            return math.nan if v is None else v
        return FenceDecision(False, "refused", f(lat), f(lon), f(alt), 0, 0, None, None, reason)

    def check_speed(self, speed_mps) -> tuple[float | None, str]:
        """(speed to command or None to leave it, note)."""
        v = _num(speed_mps)
        if v is None or not math.isfinite(v) or v <= 0:
            return None, ""
        if v > self.speed_cap_mps:
            return self._speed_hi, f"speed {v:g} -> {self.speed_cap_mps:g} m/s (cap)"
        if v < self.speed_min_mps:
            return self._speed_lo, f"speed {v:g} -> {self.speed_min_mps:g} m/s (minimum)"
        return min(max(_f32(v), self._speed_lo), self._speed_hi), ""

    def clamp_speed(self, v: float) -> float:
        """A speed inside min..cap that stays inside once rounded to the wire's float32."""
        return min(max(_f32(v), self._speed_lo), self._speed_hi)

    def check_altitude(self, alt_m) -> tuple[bool, float, str, str]:
        """For a take-off altitude: (ok, altitude to send as float32, action, reason)."""
        a = _num(alt_m)
        if a is None or not math.isfinite(a):
            return False, math.nan, "refused", f"altitude {alt_m!r} is not a finite number"
        if self.alt_min_m <= a <= self.alt_max_m:
            return True, min(max(_f32(a), self._alt_lo), self._alt_hi), "pass", "inside the altitude limits"
        why = f"altitude {a:g} m outside {self.alt_min_m:g}..{self.alt_max_m:g} m"
        if self.mode == "refuse":
            return False, a, "refused", why
        return True, self._alt_lo if a < self.alt_min_m else self._alt_hi, "clipped", why

    def check(self, lat, lon, alt_m, heading_deg=None, speed_mps=None) -> FenceDecision:
        """Decide on one target (values of any type: non-numbers and non-finite numbers are refused)."""
        la, lo, al = _num(lat), _num(lon), _num(alt_m)
        for name, raw, v in (("lat", lat, la), ("lon", lon, lo), ("alt_m", alt_m, al)):
            if v is None:
                return self._refuse(f"{name} {raw!r} is not a number", lat, lon, alt_m)
            if not math.isfinite(v):
                return self._refuse(f"{name} is not finite ({v})", lat, lon, alt_m)
        notes = []
        inside = self._inside(la, lo)
        alt_ok = self.alt_min_m <= al <= self.alt_max_m
        if not inside:
            notes.append(f"{self.outside_by_m(la, lo):.1f} m outside the drone box less its {self.margin_m:g} m margin")
        if not alt_ok:
            notes.append(f"altitude {al:g} m outside {self.alt_min_m:g}..{self.alt_max_m:g} m")
        if notes and self.mode == "refuse":
            return self._refuse("; ".join(notes), la, lo, al)
        action = "clipped" if notes else "pass"
        # Clip in degrees, then to the integer wire grid (every point of which is inside).
        la_c = min(max(la, -90.0), 90.0)
        lo_c = min(max(lo, -360.0), 360.0)
        lat_e7 = min(max(int(round(la_c * E7)), self._lat_e7[0]), self._lat_e7[1])
        lon_e7 = min(max(int(round(lo_c * E7)), self._lon_e7[0]), self._lon_e7[1])
        alt = min(max(_f32(min(max(al, -1e6), 1e6)), self._alt_lo), self._alt_hi)
        if not self.allows_wire(lat_e7, lon_e7, alt):  # cannot happen; never send if it does
            return self._refuse("internal: clipped target failed the wire check", la, lo, al)
        hd = _num(heading_deg)
        heading = (hd % 360.0) if hd is not None and math.isfinite(hd) else None
        if heading is not None and heading >= 360.0:  # -1e-14 % 360 == 360.0
            heading = 0.0
        speed, snote = self.check_speed(speed_mps)
        reason = "; ".join(notes) if notes else "inside the geofence"
        if snote:
            reason += f"; {snote}"
        return FenceDecision(True, action, lat_e7 / E7, lon_e7 / E7, alt, lat_e7, lon_e7, heading, speed, reason)

    def check_target(self, msg) -> FenceDecision:
        """Decide on a ``target`` message dict (keys lat, lon, alt_m; optional heading_deg, speed_mps)."""
        if not isinstance(msg, dict):
            return self._refuse(f"target must be a dict, got {type(msg).__name__}")
        missing = [k for k in ("lat", "lon", "alt_m") if k not in msg]
        if missing:
            return self._refuse(f"target lacks {', '.join(missing)}")
        return self.check(msg["lat"], msg["lon"], msg["alt_m"], msg.get("heading_deg"), msg.get("speed_mps"))

    def describe(self) -> dict:
        b = self.box
        return {"lat_min": b.lat_min, "lat_max": b.lat_max, "lon_min": b.lon_min, "lon_max": b.lon_max,
                "margin_m": self.margin_m, "alt_min_m": self.alt_min_m, "alt_max_m": self.alt_max_m,
                "speed_min_mps": self.speed_min_mps, "speed_cap_mps": self.speed_cap_mps, "mode": self.mode}

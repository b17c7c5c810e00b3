"""The message contract between the blocks (DESIGN.md, "Data flow and messages").

Messages are plain dicts here (PMT dicts on the wire between GNU Radio blocks, JSON on ZMQ and in logs).
SI units, degrees for lat/lon, seconds on one mission clock. :func:`check` validates a message against its
keys, so that a malformed message is refused with a clear error where it enters a block.
"""
from __future__ import annotations

import math

KEYS = {
    "meas": ("t", "power_db", "quality_db", "snr_db", "rss_dbfs", "cfo_hz", "delay_samples"),
    "telemetry": ("t", "lat", "lon", "alt_m", "heading_deg", "vn_mps", "ve_mps", "vd_mps", "armed", "mode",
                  "gps_fix"),
    "sample": ("t_start", "t_end", "lat", "lon", "alt_m", "power_db", "power_var", "quality_mean",
               "quality_var", "n", "accepted", "reason"),
    "target": ("lat", "lon", "alt_m", "heading_deg", "speed_mps", "reason"),
    "command": ("action", "alt_m"),
    "estimate": ("t_mission", "lat", "lon", "sigma_m", "mark"),
    # a radio-map snapshot for monitors: box = {lat_min, lat_max, lon_min, lon_max}; mu and sigma are lists of
    # rows (south to north) of a coarse grid over that box, in dB (mu may be a posterior density instead:
    # then "quantity" says so)
    "map": ("t_mission", "box", "mu", "sigma"),
    "status": ("t", "source", "event"),
}

COMMAND_ACTIONS = ("guided", "arm", "disarm", "takeoff", "hold", "rtl", "land")
ESTIMATE_MARKS = ("3min", "10min", "live")

# Keys that must be finite numbers when present (NaN is allowed only where a reading can be missing).
_FINITE = {
    "telemetry": ("t",),
    "target": ("lat", "lon", "alt_m"),
    "estimate": ("t_mission", "lat", "lon"),
    "sample": ("t_start", "t_end"),
    "meas": ("t",),
}


class MessageError(ValueError):
    """A message that does not follow the contract."""


def check(kind: str, msg, *, required=None) -> dict:
    """Return ``msg`` as a dict if it has every key of ``kind`` (or of ``required``); raise MessageError."""
    if kind not in KEYS:
        raise MessageError(f"unknown message kind {kind!r}")
    if not isinstance(msg, dict):
        raise MessageError(f"{kind} message must be a dict, got {type(msg).__name__}")
    need = KEYS[kind] if required is None else required
    missing = [k for k in need if k not in msg]
    if missing:
        raise MessageError(f"{kind} message lacks {', '.join(missing)}")
    for k in _FINITE.get(kind, ()):
        if k in msg:
            v = msg[k]
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise MessageError(f"{kind} message has a non-finite {k}: {v!r}")
    if kind == "command" and msg["action"] not in COMMAND_ACTIONS:
        raise MessageError(f"command action {msg['action']!r} is not one of {COMMAND_ACTIONS}")
    return msg


def clean(msg: dict) -> dict:
    """Plain Python types (numpy scalars to float/int/bool) so that PMT and JSON conversions are exact."""
    out = {}
    for k, v in msg.items():
        if hasattr(v, "item") and not isinstance(v, (str, bytes)):
            v = v.item()
        out[k] = v
    return out

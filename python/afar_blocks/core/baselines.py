"""The baselines every estimator is measured against (issue 6: ``max`` and ``mle``).

- :func:`strongest_sample`: the position of the strongest measured sample (the naive answer; the antenna null
  overhead puts it on a ring of radius ~h around the transmitter, not over it).
- :func:`mle_logdistance`: the log-distance maximum-likelihood position with the exponent fixed (2 by default):
  for every node of a grid over the rover box, the offset P0 is solved in closed form and the position with
  the least squared error wins (i.i.d. Gaussian errors in dB make least squares the ML).

Both take arrays (ENU metres, altitudes above home, powers in dB) or, through :func:`samples_arrays`, the sample
dicts of the filter (measured ones only: a censored or rejected sample has no power to fit). Both always answer:
with no usable sample, the rover box centre.
"""
from __future__ import annotations

import math

import numpy as np

from .field import AFAR_FIELD, Field


def samples_arrays(samples, field: Field = AFAR_FIELD, kinds=("measured", "saturated")):
    """(e, n, alt, power) arrays of the accepted samples of the given kinds (finite values only)."""
    rows = [(s["lat"], s["lon"], s["alt_m"], s["power_db"]) for s in samples
            if s.get("accepted") and s.get("kind", "measured") in kinds
            and all(math.isfinite(float(s[k])) for k in ("lat", "lon", "alt_m", "power_db"))]
    if not rows:
        z = np.zeros(0)
        return z, z, z, z
    a = np.array(rows, float)
    e, n = field.frame.to_en(a[:, 0], a[:, 1])
    return np.asarray(e), np.asarray(n), a[:, 2], a[:, 3]


def _centre(field: Field):
    lat, lon = field.rover_box.centre
    return {"lat": float(lat), "lon": float(lon), "n": 0}


def strongest_sample(e, n, power, field: Field = AFAR_FIELD) -> dict:
    """The position of the strongest sample (lat, lon); the rover box centre if there is none."""
    power = np.asarray(power, float)
    ok = np.isfinite(power)
    if not ok.any():
        return _centre(field)
    k = int(np.flatnonzero(ok)[np.argmax(power[ok])])
    lat, lon = field.frame.to_latlon(float(np.asarray(e)[k]), float(np.asarray(n)[k]))
    return {"lat": float(lat), "lon": float(lon), "n": int(ok.sum()), "power_db": float(power[k])}


def mle_logdistance(e, n, alt, power, field: Field = AFAR_FIELD, *, exponent: float = 2.0, grid_m: float = 2.5,
                    tx_h_m: float = 1.5, chunk: int = 2048) -> dict:
    """Grid-search ML position under ``power = P0 - 10 exponent log10(d)`` (d the 3-D distance), P0 free.
    Returns lat, lon, the fitted P0 and the residual rms."""
    e, n, alt, power = (np.asarray(v, float) for v in (e, n, alt, power))
    ok = np.isfinite(e) & np.isfinite(n) & np.isfinite(alt) & np.isfinite(power)
    if ok.sum() < 2:
        return _centre(field)
    e, n, alt, y = e[ok], n[ok], alt[ok], power[ok]
    if not (math.isfinite(exponent) and exponent > 0):
        raise ValueError(f"exponent must be positive, got {exponent!r}")
    f = field.frame
    e0, n0 = f.to_en(field.rover_box.lat_min, field.rover_box.lon_min)
    e1, n1 = f.to_en(field.rover_box.lat_max, field.rover_box.lon_max)
    GE, GN = np.meshgrid(np.arange(float(e0), float(e1) + 1e-6, grid_m), np.arange(float(n0), float(n1) + 1e-6, grid_m))
    ge, gn = GE.ravel(), GN.ravel()
    dz2 = np.maximum(alt - tx_h_m, 0.5) ** 2
    best = (math.inf, 0, 0.0)
    for a in range(0, ge.size, chunk):
        d2 = (e[None, :] - ge[a:a + chunk, None]) ** 2 + (n[None, :] - gn[a:a + chunk, None]) ** 2 + dz2[None, :]
        r = y[None, :] + 5.0 * exponent * np.log10(d2)      # = P0 + residual
        p0 = r.mean(1)
        sse = ((r - p0[:, None]) ** 2).sum(1)
        k = int(np.argmin(sse))
        if sse[k] < best[0]:
            best = (float(sse[k]), a + k, float(p0[k]))
    lat, lon = f.to_latlon(ge[best[1]], gn[best[1]])
    return {"lat": float(lat), "lon": float(lon), "p0_db": best[2], "rms_db": math.sqrt(best[0] / y.size),
            "n": int(y.size), "exponent": float(exponent)}

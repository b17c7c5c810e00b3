"""Physics of the received pilot power that the radio map's default preset builds on.

The mean reading at a drone position, for a transmitter at ground level (antenna ``tx_h_m`` above ground), is

    m = P0 - 10 n log10(d) + a * g(elevation)

with ``d`` the 3-D distance, ``elevation`` the angle of the drone above the transmitter's horizon and ``g`` the
elevation pattern of the antennas (0 dB at its peak near 40 degrees, a null straight overhead). ``P0`` (the
uncalibrated offset), ``n`` (the path-loss exponent) and the transmitter position are unknowns; ``g`` is a
physical constant of the AFAR hardware, fitted once across the four testbed flights (see
``bench/calibrate_radio_map.py``, which reproduces :data:`AFAR_PATTERN_DB`).

What the records showed (bench/calibrate_radio_map.py; the four testbed flights, transmitter at its known
position, the default filter's 1-s samples):
- the pattern, relative to 40 degrees: 0 dB over 30..50 degrees, -4.1 dB at 60, -6.5 dB at 70 and -10.4 dB
  straight overhead (the null that puts the strongest reading on a ring of radius ~h around the transmitter,
  not over it); below 20 degrees it falls too (-7.8 dB at 10 degrees: ground clutter around the rover at
  grazing angles; few samples lie below 10 degrees, so that end is the least certain). Refitted with each
  flight left out, the part above 40 degrees moves by at most 3 dB;
- the shadowing about that mean: exponential in distance, 9.1 dB over 39 m by maximum likelihood, plus 3.6 dB
  that decorrelates within one sample (a single exponential gives 8.9 dB over 16 m + 2.2 dB white);
- the path-loss exponent per flight 2.2..3.8 with that pattern: an unknown per flight, with a prior.

Everything here is vectorised: candidates x drone positions arrays, no Python loop over either.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Elevation knots (degrees) and the AFAR pattern (dB, 0 at 40 degrees), fitted jointly on the four testbed
# flights by bench/calibrate_radio_map.py (per-flight P0 and exponent, shared pattern, correlated shadowing).
AFAR_PATTERN_KNOTS_DEG = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)
AFAR_PATTERN_DB = (-14.79, -7.89, -1.85, 0.39, 0.0, -0.94, -4.06, -6.48, -8.55, -10.4)
LUT_DEG = 0.005
LUT_X = 40001


def dipole_db(el_rad):
    """Power pattern (dB) of a vertical half-wave dipole versus elevation: 0 at the horizon, a null overhead."""
    el = np.asarray(el_rad, float)
    c = np.maximum(np.cos(el), 1e-9)
    return 20.0 * np.log10(np.maximum(np.cos(0.5 * np.pi * np.sin(el)) / c, 1e-9))


@dataclass(frozen=True)
class ElevationPattern:
    """An elevation pattern in dB (knots in degrees, 0..90), evaluated on radians: piecewise linear, with a
    smooth (quadratic, zero-slope) last segment into a null at 90 degrees."""

    knots_deg: tuple = AFAR_PATTERN_KNOTS_DEG
    gain_db: tuple = AFAR_PATTERN_DB

    def __post_init__(self):
        k = np.asarray(self.knots_deg, float)
        g = np.asarray(self.gain_db, float)
        if k.ndim != 1 or k.size < 2 or k.size != g.size:
            raise ValueError("pattern needs as many gains as knots (at least two)")
        if np.any(np.diff(k) <= 0) or k[0] < 0 or k[-1] > 90:
            raise ValueError("pattern knots must increase within 0..90 degrees")
        if not np.all(np.isfinite(g)):
            raise ValueError("pattern gains must be finite")
        # lookup tables (the map evaluates the pattern at ~10^7 geometries per rebuild): every LUT_DEG of
        # elevation, and over x = cos^2(elevation) = r^2 / d^2 in LUT_X steps (no arctan needed)
        grid = np.radians(np.arange(0.0, 90.0 + LUT_DEG / 2, LUT_DEG))
        j, w = self._segment(grid)
        object.__setattr__(self, "_lut", g[j] * (1.0 - w) + g[j + 1] * w)
        xs = np.linspace(0.0, 1.0, LUT_X)
        j, w = self._segment(np.arccos(np.sqrt(xs)))
        object.__setattr__(self, "_lut_x", g[j] * (1.0 - w) + g[j + 1] * w)

    def __call__(self, el_rad):
        """Gain (dB) at elevations in radians (clipped to 0..90 degrees); exact at the table's nodes, within
        0.002 dB of the interpolation between them."""
        x = np.asarray(el_rad, float) * (1.0 / math.radians(LUT_DEG))
        i = np.rint(x, out=x if isinstance(x, np.ndarray) and x is not el_rad else None)
        i = np.minimum(np.maximum(i, 0), self._lut.size - 1).astype(np.intp)
        return self._lut[i]

    def of_cos2(self, x):
        """Gain at elevations given by x = cos^2(elevation) = r^2 / (r^2 + dz^2), x in [0, 1] (overwrites a
        float array x passed in). Within 0.01 dB of the interpolation above 1 degree of elevation."""
        x = np.asarray(x, float)
        x *= LUT_X - 1
        np.rint(x, out=x)
        return self._lut_x[x.astype(np.intp)]

    def exact(self, el_rad):
        """The interpolation itself, without the table."""
        j, w = self._segment(el_rad)
        g = np.asarray(self.gain_db, float)
        return g[j] * (1.0 - w) + g[j + 1] * w

    def _segment(self, el_rad):
        k = np.asarray(self.knots_deg, float)
        el = np.minimum(np.maximum(np.degrees(np.asarray(el_rad, float)), k[0]), k[-1])
        j = np.clip(np.searchsorted(k, el, side="right") - 1, 0, k.size - 2)
        w = (el - k[j]) / (k[j + 1] - k[j])
        if k[-1] == 90.0:
            w = np.where(j == k.size - 2, 1.0 - (1.0 - w) ** 2, w)
        return j, w

    def basis(self, el_rad):
        """Interpolation weights of the knots at each elevation (shape el.shape + (knots,)): linear in
        elevation, except on the last segment when the last knot is 90 degrees, where it is quadratic with zero
        slope overhead (a null is a smooth minimum: a linear segment would give the mean power a cusp in the
        horizontal distance right under the drone)."""
        j, w = self._segment(el_rad)
        out = np.zeros(np.shape(j) + (len(self.knots_deg),))
        np.put_along_axis(out, j[..., None], (1.0 - w)[..., None], axis=-1)
        np.put_along_axis(out, (j + 1)[..., None], w[..., None], axis=-1)
        return out

    @property
    def null_depth_db(self) -> float:
        """How far the pattern overhead lies below its peak."""
        return float(max(self.gain_db) - self.gain_db[-1])

    def as_dict(self) -> dict:
        return {"knots_deg": list(self.knots_deg), "gain_db": list(self.gain_db)}

    @classmethod
    def from_config(cls, cfg) -> "ElevationPattern":
        """From None (AFAR), "afar", "none" (flat), "dipole", or a dict with knots_deg and gain_db."""
        if cfg is None or cfg == "afar":
            return cls()
        if cfg == "none":
            return cls((0.0, 90.0), (0.0, 0.0))
        if cfg == "dipole":
            k = np.arange(0.0, 90.1, 2.5)
            return cls(tuple(k), tuple(np.maximum(dipole_db(np.radians(k)), -40.0)))
        if isinstance(cfg, ElevationPattern):
            return cfg
        if isinstance(cfg, dict):
            return cls(tuple(float(v) for v in cfg["knots_deg"]), tuple(float(v) for v in cfg["gain_db"]))
        raise ValueError(f"unknown elevation pattern {cfg!r}: give 'afar', 'none', 'dipole' or knots/gains")


AFAR_PATTERN = ElevationPattern()


def geometry(cand_e, cand_n, e, n, h, tx_h_m: float = 1.0):
    """Horizontal distance, 3-D distance and elevation (radians) between every candidate transmitter position
    (arrays of C) and every drone position (arrays of N): three C x N arrays. The drone is ``h`` metres above
    the ground the transmitter stands on; its antenna is ``tx_h_m`` up."""
    ce = np.asarray(cand_e, float).reshape(-1, 1)
    cn = np.asarray(cand_n, float).reshape(-1, 1)
    e = np.asarray(e, float).reshape(1, -1)
    n = np.asarray(n, float).reshape(1, -1)
    dz = np.maximum(np.asarray(h, float).reshape(1, -1) - tx_h_m, 0.5)
    dh = np.hypot(e - ce, n - cn)
    d = np.hypot(dh, dz)
    el = np.arctan2(dz, dh)
    return dh, d, el


def features(cand_e, cand_n, e, n, h, pattern=AFAR_PATTERN, tx_h_m: float = 1.0):
    """The two candidate-dependent regressors of the mean: u = -10 log10(d) (its coefficient is the exponent
    n) and g = pattern(elevation) (its coefficient is the pattern amplitude a). C x N arrays each."""
    ce = np.asarray(cand_e, float).reshape(-1, 1)
    cn = np.asarray(cand_n, float).reshape(-1, 1)
    dz = np.maximum(np.asarray(h, float).reshape(1, -1) - tx_h_m, 0.5)
    dx = np.asarray(e, float).reshape(1, -1) - ce
    r2 = dx * dx
    dy = np.asarray(n, float).reshape(1, -1) - cn
    r2 += dy * dy
    del dx, dy
    d2 = r2 + dz * dz
    r2 /= d2                                   # cos^2(elevation)
    u = np.log10(d2, out=d2)
    u *= -5.0
    return u, pattern.of_cos2(r2)


def exp_corr(pa, pb, corr_m: float):
    """Exponential correlation exp(-|pa - pb| / corr_m) between rows of two (k, 3) arrays of ENU positions."""
    pa = np.atleast_2d(np.asarray(pa, float))
    pb = np.atleast_2d(np.asarray(pb, float))
    d2 = (np.sum(pa * pa, 1)[:, None] + np.sum(pb * pb, 1)[None, :] - 2.0 * pa @ pb.T)
    return np.exp(-np.sqrt(np.maximum(d2, 0.0)) / corr_m)

"""Credible regions of the transmitter posterior: the highest-posterior-density (HPD) regions a monitor draws.

:func:`hpd_levels` gives, for every cell of a posterior grid, the probability mass of the smallest region
that contains the cell (the cells sorted by probability, most probable first, their masses summed): the 50 %
credible region is where the level is <= 0.5, the 90 % one where it is <= 0.9, and a contour of the levels at
0.5 and 0.9 draws both. :func:`credible_payload` makes that small enough to publish with a ``map`` message
(every other cell, in steps of 2 %, one printable character per cell: ~3.5 kB of JSON for the default map's
115 x 113 candidates, against ~30 kB for its mu and sigma), :func:`credible_grid` reads it back.
"""
from __future__ import annotations

import numpy as np


def hpd_levels(p) -> np.ndarray:
    """Per cell, the mass of the smallest HPD region holding it (0..1, shaped like ``p``). ``p``: non-negative
    probabilities (any scale; normalised here). Raises ValueError on an empty, negative or all-zero grid."""
    p = np.asarray(p, float)
    if p.size == 0 or not np.all(np.isfinite(p)) or (p < 0).any() or p.sum() <= 0:
        raise ValueError("a posterior grid needs finite, non-negative probabilities with a positive sum")
    flat = p.ravel() / p.sum()
    order = np.argsort(-flat, kind="stable")
    cum = np.cumsum(flat[order])
    lev = np.empty_like(flat)
    lev[order] = cum
    return np.minimum(lev, 1.0).reshape(p.shape)


LEVEL_STEP = 0.02   # the published levels' resolution
LEVEL_CODE0 = 35    # level k * LEVEL_STEP is the character chr(35 + k): '#' (0) .. 'U' (1.0), none JSON escapes


def credible_payload(p, e_m, n_m, origin, stride: int = 2) -> dict:
    """The HPD levels of posterior ``p`` (rows south to north, columns west to east) on the regular grid of
    axes ``e_m`` (columns) and ``n_m`` (rows), metres in the ENU frame at ``origin`` (lat, lon), every
    ``stride``-th cell: ``{"origin": [lat, lon], "e_m": [...], "n_m": [...], "step": 0.02, "rows": ["...", ...]}``,
    one string per row, the level of a cell ``(ord(char) - 35) * step``. The levels are computed on the full
    grid, then subsampled."""
    lev = hpd_levels(p)
    e_m, n_m = np.asarray(e_m, float), np.asarray(n_m, float)
    if lev.shape != (n_m.size, e_m.size):
        raise ValueError(f"posterior of shape {lev.shape} on axes of {n_m.size} rows x {e_m.size} columns")
    s = max(1, int(stride))
    k = np.rint(lev[::s, ::s] / LEVEL_STEP).astype(int) + LEVEL_CODE0
    return {"origin": [float(origin[0]), float(origin[1])], "e_m": np.round(e_m[::s], 1).tolist(),
            "n_m": np.round(n_m[::s], 1).tolist(), "step": LEVEL_STEP,
            "rows": ["".join(map(chr, row)) for row in k.tolist()]}


def credible_grid(payload) -> tuple:
    """(origin, e_m, n_m, level) from a :func:`credible_payload` dict: level in 0..1, rows along n_m. Raises
    ValueError when the payload is malformed."""
    try:
        origin = (float(payload["origin"][0]), float(payload["origin"][1]))
        e = np.asarray(payload["e_m"], float)
        n = np.asarray(payload["n_m"], float)
        rows = [np.frombuffer(r.encode("ascii"), np.uint8) for r in payload["rows"]]
        if len({r.size for r in rows}) != 1:
            raise ValueError("rows of different lengths")
        lev = (np.array(rows, float) - LEVEL_CODE0) * float(payload["step"])
    except (KeyError, TypeError, IndexError, ValueError, AttributeError, UnicodeEncodeError) as exc:
        raise ValueError(f"malformed credible-region payload: {exc!r}") from None
    if lev.shape != (n.size, e.size) or n.size < 2 or e.size < 2 or lev.min() < 0 or lev.max() > 1.0 + 1e-9:
        raise ValueError(f"credible-region payload: levels {lev.shape} on axes {n.size} x {e.size}")
    return origin, e, n, lev


def posterior_credible(radio_map, stride: int = 2) -> dict | None:
    """The :func:`credible_payload` of a radio map that has a transmitter posterior on a regular ENU grid
    (``posterior()``, ``cand_e``/``cand_n``, ``grid_shape``, ``frame``), or None for one that has not."""
    if not (hasattr(radio_map, "posterior") and hasattr(radio_map, "grid_shape")):
        return None
    E = np.asarray(radio_map.cand_e, float).reshape(radio_map.grid_shape)
    N = np.asarray(radio_map.cand_n, float).reshape(radio_map.grid_shape)
    fr = radio_map.frame
    return credible_payload(radio_map.posterior(), E[0, :], N[:, 0], (fr.lat0, fr.lon0), stride)

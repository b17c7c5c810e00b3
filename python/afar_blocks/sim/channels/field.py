"""``field``: a gridded map of the received pilot's power, read from a file and interpolated bilinearly in the
drone's horizontal position, so that a ray tracer's map or a measured one can be flown.

Parameters (the config's ``channel`` section): ``path`` (one file, a list of files, or a glob pattern: a set of
maps, each mission flying the one its seed selects, seed mod their number, or ``index``; default: the example
set shipped beside this file, ``field_example.npz`` and ``field_example_1..9.npz``), ``quantity`` (``ecn0_db``
or ``power_dbm``; default: whichever the file has), ``noise_figure_db`` (only for ``power_dbm``: Ec/N0 = P -
(-174 + 10 log10(chip_rate) + NF), the receiver's noise in the 125 kHz chip band; default 6 dB, a B210's at 3.2
GHz), ``relative`` (the axes are offsets from the rover, so that one map serves every rover draw; default: the
file's own flag, else true; false: absolute ENU of ``AFAR_FIELD.frame``, the map then holds for one rover
position only), ``offset_db`` (added).

File formats (pick what you have):

- ``.npz`` (numpy): ``east_m`` (nx,), ``north_m`` (ny,) strictly increasing axes, ``ecn0_db`` or ``power_dbm``
  (ny, nx); optional ``relative`` (bool) and ``alt_m``: a scalar (the altitude a one-layer map is for:
  information), or an axis (nz,) of at least two strictly increasing altitudes above home, the map then
  (nz, ny, nx), one layer per altitude (a ray tracer's maps at several heights);
- ``.csv``: a header with ``east_m,north_m`` and ``ecn0_db`` or ``power_dbm`` (and optionally ``alt_m``), one
  row per node of a full regular grid, in any order (a ray tracer's or a spreadsheet's export).

Bilinear in the horizontal position, and with an altitude axis linear in altitude between the two layers
around the drone's. Outside the grid the nearest edge value holds, in altitude too (a map should cover the
drone box around every rover: the example covers +-500 m; and the altitudes flown). A one-layer map holds at
every altitude. Per-flight draws: only the receiver's (power offset, oscillator); the map itself is fixed.
Each node should hold the mean power over its cell, not a point value: a coherent ray sum beats faster than
any practical grid (the direct and ground-reflected rays at 3.24 GHz, 40 m over a 1.5 m antenna, have a
period of 7.7e-4 d^2 m: 1.9 m at 50 m out), and point samples alias that lobing into a false structure of
several dB which no receiver averaging over a second of flight sees. :func:`cell_mean_map` makes such a map
from any channel model.

The example set: ten maps, each the ``two-ray`` model's mean (free space, ground reflection, antenna pattern)
at 40 m plus one frozen draw of its 5.2 dB / 28 m shadowing (seeds 0..9; ``field_example.npz`` is draw 0),
each node the linear-power mean over its 5 x 5 m cell, on a 5 m grid (``bench/make_field_example.py``). Its
axes are relative, so one map puts the same shadowing around every rover; a set makes a campaign sample the
shadowing as well as the rovers and paths.
"""
from __future__ import annotations

import csv
import glob
from pathlib import Path

import numpy as np

from . import ChannelModel

EXAMPLE_DRAWS = 10
# the example set, by name (not a glob: another file written beside them must not join it): draw 0, then 1..9
EXAMPLE_SET = [str(Path(__file__).with_name("field_example.npz" if k == 0 else f"field_example_{k}.npz"))
               for k in range(EXAMPLE_DRAWS)]
EXAMPLE_PATH = Path(EXAMPLE_SET[0])
QUANTITIES = ("ecn0_db", "power_dbm")


def cell_mean_map(model, east_m, north_m, alt_m, sub: int = 20) -> np.ndarray:
    """Ec/N0 (dB) of ``model`` (any ChannelModel) on the grid ``east_m`` x ``north_m``, each node the mean in
    linear power over its cell (``sub`` x ``sub`` points; the cell is the grid step around the node; ``sub`` 1:
    the point value). ``alt_m`` one altitude: (ny, nx); several: (nz, ny, nx), a layer per altitude."""
    east_m = np.asarray(east_m, float)
    north_m = np.asarray(north_m, float)
    if np.ndim(alt_m) > 0:
        return np.stack([cell_mean_map(model, east_m, north_m, float(h), sub) for h in np.ravel(alt_m)])
    step_e = float(np.diff(east_m[:2])[0]) if east_m.size > 1 else 0.0
    step_n = float(np.diff(north_m[:2])[0]) if north_m.size > 1 else step_e
    if sub < 1:
        raise ValueError("sub must be at least 1")
    frac = (np.arange(sub) + 0.5) / sub - 0.5 if sub > 1 else np.zeros(1)
    oe, on = (a.ravel() for a in np.meshgrid(frac * step_e, frac * step_n))
    out = np.empty((north_m.size, east_m.size))
    e = east_m[:, None] + oe[None, :]
    for i, north in enumerate(north_m):       # one grid row at a time: nx x sub^2 points
        n = np.broadcast_to(north + on[None, :], e.shape)
        lin = 10.0 ** (model.ecn0_db(e, n, np.full(e.shape, float(alt_m))) / 10.0)
        out[i] = 10.0 * np.log10(lin.mean(1))
    return out


def _check_axis(a, name, path):
    a = np.asarray(a, float).ravel()
    if a.size < 2 or not np.all(np.isfinite(a)) or not np.all(np.diff(a) > 0):
        raise ValueError(f"{path}: {name} must be at least 2 finite, strictly increasing values")
    return a


def read_field(path) -> dict:
    """The map in a file: {east_m, north_m, alt_m (the altitude axis, or None for one layer), quantity, values
    ((ny, nx), or (nz, ny, nx) with an altitude axis), relative (None if the file is silent)}."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such field map")
    if p.suffix.lower() == ".npz":
        try:
            z = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{p}: not a readable .npz ({exc})") from exc
        q = [k for k in QUANTITIES if k in z.files]
        for k in ("east_m", "north_m"):
            if k not in z.files:
                raise ValueError(f"{p}: lacks array {k!r} (has {', '.join(z.files)})")
        if not q:
            raise ValueError(f"{p}: lacks a map: ecn0_db or power_dbm (has {', '.join(z.files)})")
        e, n, v = z["east_m"], z["north_m"], np.asarray(z[q[0]], float)
        rel = bool(z["relative"]) if "relative" in z.files else None
        h = np.asarray(z["alt_m"], float) if "alt_m" in z.files else None
        h = h if h is not None and h.ndim >= 1 and h.size > 1 else None
    elif p.suffix.lower() == ".csv":
        with open(p, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            raise ValueError(f"{p}: empty file")
        head = [h.strip() for h in rows[0]]
        q = [k for k in QUANTITIES if k in head]
        if "east_m" not in head or "north_m" not in head or not q:
            raise ValueError(f"{p}: header must have east_m, north_m and ecn0_db or power_dbm (has {', '.join(head)})")
        names = ("east_m", "north_m", q[0]) + (("alt_m",) if "alt_m" in head else ())
        ci = [head.index(k) for k in names]
        try:
            a = np.array([[float(r[i]) for i in ci] for r in rows[1:] if r], float)
        except (ValueError, IndexError) as exc:
            raise ValueError(f"{p}: a row is not {len(ci)} numbers ({exc})") from exc
        if a.shape[0] == 0:
            raise ValueError(f"{p}: no rows under the header")
        if a.shape[1] == 3:                      # no alt_m column: one layer
            a = np.c_[a, np.zeros(a.shape[0])]
        e, n, h = np.unique(a[:, 0]), np.unique(a[:, 1]), np.unique(a[:, 3])
        if a.shape[0] != e.size * n.size * h.size:
            dims = (h.size, n.size, e.size) if h.size > 1 else (n.size, e.size)
            raise ValueError(f"{p}: {a.shape[0]} rows do not fill a regular grid of {' x '.join(map(str, dims))} nodes")
        v = np.full((h.size, n.size, e.size), np.nan)
        v[np.searchsorted(h, a[:, 3]), np.searchsorted(n, a[:, 1]), np.searchsorted(e, a[:, 0])] = a[:, 2]
        h, v = (h, v) if h.size > 1 else (None, v[0])
        rel = None
    else:
        raise ValueError(f"{p}: a field map is .npz or .csv")
    e = _check_axis(e, "east_m", p)
    n = _check_axis(n, "north_m", p)
    if h is not None:
        h = _check_axis(h, "alt_m", p)
        if v.shape != (h.size, n.size, e.size):
            raise ValueError(f"{p}: {q[0]} has shape {v.shape}, the axes say ({h.size}, {n.size}, {e.size}) "
                             "(altitude, north, east)")
    elif v.shape != (n.size, e.size):
        raise ValueError(f"{p}: {q[0]} has shape {v.shape}, the axes say ({n.size}, {e.size}) (north, east)")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{p}: {q[0]} has {int((~np.isfinite(v)).sum())} non-finite values (or missing nodes)")
    return {"east_m": e, "north_m": n, "alt_m": h, "quantity": q[0], "values": v, "relative": rel}


def _bracket(ax, x):
    """Per value of x: the index of the axis interval it falls in and its fraction there, clamped to the axis."""
    x = np.clip(np.asarray(x, float), ax[0], ax[-1])
    i = np.clip(np.searchsorted(ax, x, side="right") - 1, 0, ax.size - 2)
    return i, (x - ax[i]) / (ax[i + 1] - ax[i])


def interpolate(m: dict, e, n, alt=0.0):
    """The map ``m`` (:func:`read_field`'s, ``values`` already in the wanted quantity) at (e, n, alt), arrays:
    bilinear in (e, n), and with an altitude axis linear in altitude between the two layers around each point;
    the nearest edge value outside the axes. A one-layer map ignores ``alt``."""
    v = m["values"]
    layered = m.get("alt_m") is not None
    if layered:
        k, fz = _bracket(m["alt_m"], alt)
    else:
        v, k, fz = v[None], 0, 0.0
    e, n, k, fz = np.broadcast_arrays(np.asarray(e, float), np.asarray(n, float), k, fz)
    i, fx = _bracket(m["east_m"], e)       # the horizontal weights, shared by both layers
    j, fy = _bracket(m["north_m"], n)

    def on(layer):
        return ((1 - fx) * (1 - fy) * v[layer, j, i] + fx * (1 - fy) * v[layer, j, i + 1]
                + (1 - fx) * fy * v[layer, j + 1, i] + fx * fy * v[layer, j + 1, i + 1])

    return (1.0 - fz) * on(k) + fz * on(k + 1) if layered else on(k)


def map_paths(path=None) -> list[str]:
    """The files a ``path`` parameter names, in the order missions take them: one file; a list of files; or a
    glob pattern (``*``, ``?`` or ``[``), sorted by name. None: the example set (:data:`EXAMPLE_SET`)."""
    if path is None or path == "":
        path = EXAMPLE_SET
    if isinstance(path, (list, tuple)):
        out = [str(x) for x in path]
        if not out:
            raise ValueError("field path: an empty list of maps")
        return out
    path = str(path)
    if any(c in path for c in "*?["):
        out = sorted(glob.glob(path))
        if not out:
            raise ValueError(f"field path {path!r}: no file matches")
        return out
    return [path]


class FieldMap(ChannelModel):
    """The ``field`` channel (module docstring). With several maps (a list, a glob, the example set) each flight
    flies one: ``index`` if given, else the mission's seed modulo their number (an even share of the missions
    per map, the map independent of the rover's draw). ``map_path`` and ``map_index`` say which."""

    name = "field"
    DEFAULTS = {"path": None, "index": None, "quantity": None, "noise_figure_db": 6.0, "relative": None,
                "offset_db": 0.0, "exponent": 2.0}

    def setup(self, rng):
        p = self.params
        paths = map_paths(p["path"])
        if p["index"] is not None:
            k = int(p["index"])
            if not 0 <= k < len(paths):
                raise ValueError(f"field index {k}: the path names {len(paths)} map(s)")
        elif len(paths) == 1:
            k = 0
        elif isinstance(self.seed, (int, np.integer)):
            k = int(self.seed) % len(paths)
        else:    # a Generator for a seed: the map drawn from it (a single map draws nothing)
            k = int(rng.integers(len(paths)))
        self.map_index, self.map_path = k, paths[k]
        m = read_field(self.map_path)
        q = p["quantity"] or m["quantity"]
        if q != m["quantity"]:
            raise ValueError(f"{self.map_path}: has {m['quantity']}, not {q}")
        v = m["values"]
        if q == "power_dbm":
            v = v - (-174.0 + 10 * np.log10(float(p["chip_rate"])) + float(p["noise_figure_db"]))
        self.map = dict(m, values=v + float(p["offset_db"]))
        rel = p["relative"] if p["relative"] is not None else m["relative"]
        self.relative = True if rel is None else bool(rel)
        return {"exponent": float(p["exponent"])}

    def describe(self) -> dict:
        return dict(super().describe(), map_path=self.map_path, map_index=self.map_index)

    def ecn0_db(self, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, t=None):
        e = np.asarray(e, float)
        n = np.asarray(n, float)
        if self.relative:
            e, n = e - self.rover[0], n - self.rover[1]
        v = interpolate(self.map, e, n, alt)
        return np.broadcast_to(v, np.broadcast(e, n, np.asarray(alt)).shape).copy()

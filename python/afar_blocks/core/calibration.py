"""The two-altitude calibration flight: what the shared flight records cannot tell, measured over a transmitter
whose position is known.

The four shared testbed flights were each flown at one altitude (20..46 m), and of their samples 6 in 2 061 lie
above 70 degrees of elevation. Two things the default cannot be built on without a flight that measures them:

- **the antenna pattern above those altitudes** and near the overhead null (the twin and the map, both fitted
  on those flights, differ by up to 13 dB above 70 degrees: docs/STUDIES.md);
- **whether the shadowing seen at one altitude is seen at another.** The twin assumes it is (a field over the
  horizontal position only), and on that assumption legs at two altitudes would bound a rover north of the
  drone box at 16 / 42 m instead of ~45 / 120 m (``bench/bound_geometry.py``).

:func:`two_altitude_plan` lays out the flight: a cross through the transmitter (a north-south and an east-west
line through it, or through the nearest point inside the drone box), flown at the low altitude, then at the
high one, then at the low one again, so that every point is sampled at both altitudes and revisited at the
same one. :func:`analyse_two_altitude` fits the log-distance law and the elevation pattern to the flight's
samples with the transmitter's position known and compares the residuals of samples taken over the same
ground: at the other altitude (``across``) and at the same altitude a while later (``same``). Shadowing that
is a field over the horizontal position gives ``across`` as high as ``same``; shadowing of its own at each
altitude gives ``across`` near 0.
"""
from __future__ import annotations

import math

import numpy as np

from .field import AFAR_FIELD, Field
from .pathloss import AFAR_PATTERN_KNOTS_DEG, ElevationPattern, exp_corr, geometry

PATTERN_KNOTS_DEG = AFAR_PATTERN_KNOTS_DEG   # the map's knots, so a fitted pattern is a map's ``pattern``
PATTERN_REF_DEG = 40.0          # the pattern's 0 dB, as the map's calibration (core/pathloss.py)


def two_altitude_plan(rover_lat: float, rover_lon: float, field: Field = AFAR_FIELD, alts_m=(40.0, 100.0),
                      half_m: float = 120.0, revisit: bool = True) -> list[tuple[float, float, float]]:
    """The waypoints (lat, lon, alt_m) of the calibration flight over a transmitter at (rover_lat, rover_lon):
    the cross through it (each line ``half_m`` either side, cut to the drone box less its margin and a metre)
    at ``alts_m[0]``, then ``alts_m[1]``, then (``revisit``) ``alts_m[0]`` again. A transmitter outside the
    drone box is crossed at the nearest point inside it. Every waypoint is one the autopilot may be sent
    (``Field.safe_target``); a plan that cannot be is refused with ValueError."""
    try:
        vals = [float(v) for v in (rover_lat, rover_lon, half_m, *alts_m)]
    except (TypeError, ValueError):
        vals = None
    if vals is None or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"calibration plan: rover, altitudes and half_m must be finite numbers, got "
                         f"{(rover_lat, rover_lon, half_m, alts_m)!r}")
    rover_lat, rover_lon, half_m = vals[:3]
    alts_m = tuple(vals[3:])
    if len(alts_m) != 2 or half_m <= 0:
        raise ValueError("calibration plan: two altitudes and a positive half_m are required")
    for a in alts_m:
        if not field.alt_min_m <= a <= field.alt_max_m:
            raise ValueError(f"calibration plan: altitude {a} m is outside the limits "
                             f"{field.alt_min_m:g}..{field.alt_max_m:g} m")
    f = field.frame
    box = field.drone_box.shrunk(field.margin_m + 1.0)
    e0, n0 = (float(v) for v in f.to_en(box.lat_min, box.lon_min))
    e1, n1 = (float(v) for v in f.to_en(box.lat_max, box.lon_max))
    re_, rn_ = (float(v) for v in f.to_en(rover_lat, rover_lon))
    ce, cn = min(max(re_, e0), e1), min(max(rn_, n0), n1)
    ns = [(ce, min(cn + half_m, n1)), (ce, max(cn - half_m, n0))]
    ew = [(max(ce - half_m, e0), cn), (min(ce + half_m, e1), cn)]
    levels = [alts_m[0], alts_m[1]] + ([alts_m[0]] if revisit else [])
    out = []
    for i, alt in enumerate(levels):
        a, b = (ns, ew) if i % 2 == 0 else (ew[::-1], ns[::-1])
        for e, n in (*a, *b):
            lat, lon = f.to_latlon(e, n)
            out.append((float(lat), float(lon), float(alt)))
    for w in out:
        if not field.safe_target(*w):
            raise ValueError(f"calibration plan: waypoint {w} is outside the drone box or the altitude limits")
    return out


def write_qgc_wpl(path, waypoints, home, speed_mps: float = 5.0) -> None:
    """The plan as a QGroundControl WPL 110 mission file (what Mission Planner and QGroundControl load, and
    pymavlink's ``mavwp`` reads): home, take-off to the first altitude, a speed change, the waypoints (altitudes
    relative to home), return to launch."""
    rows = [(0, 1, 0, 16, 0, 0, 0, 0, home[0], home[1], home[2] if len(home) > 2 else 0.0, 1),
            (1, 0, 3, 22, 0, 0, 0, 0, home[0], home[1], waypoints[0][2], 1),
            (2, 0, 3, 178, 1, speed_mps, -1, 0, 0, 0, 0, 1)]
    for lat, lon, alt in waypoints:
        rows.append((len(rows), 0, 3, 16, 0, 0, 0, 0, lat, lon, alt, 1))
    rows.append((len(rows), 0, 3, 20, 0, 0, 0, 0, 0, 0, 0, 1))
    with open(path, "w") as fh:
        fh.write("QGC WPL 110\n")
        for r in rows:
            fh.write("\t".join([str(int(v)) for v in r[:4]] + [f"{float(v):.8f}" for v in r[4:11]] + [str(r[11])]))
            fh.write("\n")


def _hat(el_deg, knots=PATTERN_KNOTS_DEG):
    """The map's interpolation basis of the pattern's knots at these elevations (ElevationPattern.basis): (N, K)."""
    return ElevationPattern(tuple(knots), tuple(0.0 for _ in knots)).basis(np.radians(el_deg))


def _pairs(e, n, t, band, match_m, min_dt_s):
    """Index pairs (i, j) of samples within ``match_m`` of each other horizontally: across the altitude bands,
    and within one band at least ``min_dt_s`` apart (a revisit, not the next sample along the same pass)."""
    d = np.hypot(e[:, None] - e[None, :], n[:, None] - n[None, :])
    iu, ju = np.triu_indices(e.size, 1)
    near = d[iu, ju] <= match_m
    iu, ju = iu[near], ju[near]
    across = band[iu] != band[ju]
    same = ~across & (np.abs(t[iu] - t[ju]) >= min_dt_s)
    return (iu[across], ju[across]), (iu[same], ju[same])


def _corr(r, ij) -> dict:
    i, j = ij
    if i.size < 3:
        return {"rho": None, "rho_rank": None, "pairs": int(i.size), "ci95": None}
    rho = float(np.corrcoef(r[i], r[j])[0, 1])
    rank = np.empty(r.size)
    rank[np.argsort(r, kind="stable")] = np.arange(r.size)
    rho_rank = float(np.corrcoef(rank[i], rank[j])[0, 1])   # Spearman's: blockage drop-outs weigh less
    # Fisher's z with the number of distinct samples in the pairs as the sample size (pairs share samples)
    m = max(4, min(np.unique(i).size, np.unique(j).size))
    z, s = math.atanh(max(min(rho, 0.999999), -0.999999)), 1.0 / math.sqrt(m - 3)
    return {"rho": rho, "rho_rank": rho_rank, "pairs": int(i.size),
            "ci95": [math.tanh(z - 1.96 * s), math.tanh(z + 1.96 * s)]}


def analyse_two_altitude(samples, truth, field: Field = AFAR_FIELD, tx_h_m: float = 1.5, match_m: float = 5.0,
                         min_dt_s: float = 30.0, band_m: float = 10.0, shadow_db: float = 5.2, corr_m: float = 28.0,
                         white_db: float = 2.0) -> dict:
    """Fit ``P0 - 10 n log10(d) + pattern(elevation)`` (the pattern on 10-degree knots, 0 dB at 40 degrees) by
    least squares to the accepted measured samples (dicts with lat, lon, alt_m, power_db, t_end) of a flight
    over a transmitter at ``truth`` (lat, lon), and compare the residuals over the same ground (see the module
    docstring). Altitudes are grouped in ``band_m`` bands; the two most sampled are the flight's two levels.
    Returns the fit (exponent, P0, pattern with standard errors and the samples per knot), the pattern fitted
    at each level alone where both see the same elevations, and the two correlations. The fit is generalised
    least squares with the calibrated channel's clear-sky shadowing (``shadow_db`` over ``corr_m``, exponential
    in the 3-D distance between samples, plus ``white_db``: ``sim.channel.bound_model``'s values), so its
    standard errors count the samples of one pass as the few independent ones they are."""
    if truth is None or len(truth) != 2 or not all(math.isfinite(float(v)) for v in truth):
        raise ValueError(f"calibration analysis: the transmitter's position (lat, lon) is required, got {truth!r}")
    keys = ("lat", "lon", "alt_m", "power_db", "t_end")
    rows = [s for s in samples if s.get("kind", "measured") == "measured" and s.get("accepted", True)]
    arr = np.array([[float(s.get(k, math.nan)) for k in keys] for s in rows], float).reshape(-1, len(keys))
    arr = arr[np.all(np.isfinite(arr), axis=1)]
    f = field.frame
    e, n = (np.asarray(v, float) for v in f.to_en(arr[:, 0], arr[:, 1]))
    h, y, t = arr[:, 2], arr[:, 3], arr[:, 4]
    band = np.rint(h / band_m).astype(int)
    levels, counts = np.unique(band, return_counts=True)
    if levels.size < 2 or np.sort(counts)[-2] < 20:
        raise ValueError(f"calibration analysis: the flight needs at least 20 measured samples at each of two "
                         f"altitudes; it has {dict(zip((levels * band_m).tolist(), counts.tolist()))} (m: samples)")
    top = levels[np.argsort(counts)[-2:]]
    keep = np.isin(band, top)
    e, n, h, y, t, band = e[keep], n[keep], h[keep], y[keep], t[keep], band[keep]
    te, tn = (float(v) for v in f.to_en(*truth))
    _, d, el = (v[0] for v in geometry(te, tn, e, n, h, tx_h_m))
    el = np.degrees(el)
    knots = np.asarray(PATTERN_KNOTS_DEG)
    H = _hat(el)
    ref = int(np.flatnonzero(knots == PATTERN_REF_DEG)[0])
    seen = H.sum(0) > 0.5                       # knots the flight informs (about one sample's weight or more)
    seen[ref] = False
    X = np.column_stack([np.ones(y.size), -10.0 * np.log10(d), H[:, seen]])
    # generalised least squares with the calibrated clear-sky shadowing over the 3-D distance between samples
    # (a revisit at the other altitude is tens of metres away, so the fit does not assume the premise the
    # coherence tests): along one pass the samples are far from independent, and the standard errors say so
    P = np.column_stack([e, n, h])
    K = shadow_db ** 2 * exp_corr(P, P, corr_m) + white_db ** 2 * np.eye(y.size)
    L = np.linalg.cholesky(K)
    Xw = np.linalg.solve(L, X)
    yw = np.linalg.solve(L, y)
    beta, *_ = np.linalg.lstsq(Xw, yw, rcond=None)
    r = y - X @ beta
    rw = yw - Xw @ beta
    s2 = float(r @ r) / max(1, y.size - X.shape[1])
    cov = np.linalg.pinv(Xw.T @ Xw)
    gain = np.full(knots.size, np.nan)
    se = np.full(knots.size, np.nan)
    gain[ref], se[ref] = 0.0, 0.0
    gain[seen], se[seen] = beta[2:], np.sqrt(np.diag(cov)[2:])
    # each level alone, on the knots both levels inform, with the joint fit's exponent (one level's distances
    # span too little to tell the exponent from the pattern) and its own P0: does the pattern agree?
    by_level = {}
    both = seen & (H[band == top[0]].sum(0) > 0.5) & (H[band == top[1]].sum(0) > 0.5)
    for lv in top:
        m = band == lv
        Xl = np.column_stack([np.ones(m.sum()), H[m][:, both]])
        Ll = np.linalg.cholesky(K[np.ix_(m, m)])
        bl, *_ = np.linalg.lstsq(np.linalg.solve(Ll, Xl), np.linalg.solve(Ll, y[m] + 10.0 * beta[1] * np.log10(d[m])),
                                 rcond=None)
        g = np.full(knots.size, np.nan)
        g[ref] = 0.0
        g[both] = bl[1:]
        by_level[f"{float(np.median(h[band == lv])):.0f}"] = {"gain_db": _nan_none(g), "p0_db": float(bl[0])}
    across, same = _pairs(e, n, t, band, match_m, min_dt_s)
    out = {
        "samples": int(y.size),
        "levels_m": sorted(float(np.median(h[band == lv])) for lv in top),
        "exponent": float(beta[1]), "exponent_se": float(math.sqrt(cov[1, 1])), "p0_db": float(beta[0]),
        "residual_db": math.sqrt(s2), "whitened_residual_rms": float(np.sqrt(np.mean(rw ** 2))),
        "pattern": {"knots_deg": knots.tolist(), "gain_db": _nan_none(gain), "se_db": _nan_none(se),
                    "samples_per_knot": np.round(H.sum(0), 1).tolist(), "ref_deg": PATTERN_REF_DEG},
        "pattern_by_level": by_level,
        "coherence": {"across": _corr(r, across), "same": _corr(r, same), "match_m": match_m,
                      "min_dt_s": min_dt_s},
    }
    a, s = out["coherence"]["across"]["rho"], out["coherence"]["same"]["rho"]
    out["coherence"]["ratio"] = (a / s) if (a is not None and s is not None and s > 0.1) else None
    return out


def _nan_none(x):
    return [None if not math.isfinite(v) else float(v) for v in np.asarray(x, float)]


def describe(out: dict) -> list[str]:
    """A few lines for the terminal: the fit, the pattern where the flight saw it, and the coherence."""
    p = out["pattern"]
    lines = [f"{out['samples']} samples at {' and '.join(f'{a:.0f}' for a in out['levels_m'])} m: exponent "
             f"{out['exponent']:.2f}, P0 {out['p0_db']:.1f} dB, residual {out['residual_db']:.1f} dB rms",
             "pattern (dB, 0 at 40 deg; +- the independent-residual standard error):"]
    for k, g, s, c in zip(p["knots_deg"], p["gain_db"], p["se_db"], p["samples_per_knot"]):
        if g is not None:
            lines.append(f"  {k:4.0f} deg  {g:6.1f} +- {s:4.1f}   ({c:.0f} samples' weight)")
    for lv, v in out["pattern_by_level"].items():
        gs = [f"{k:.0f}: {g:.1f}" for k, g in zip(p["knots_deg"], v["gain_db"]) if g is not None and k != p["ref_deg"]]
        lines.append(f"  at {lv} m alone: " + ", ".join(gs))
    c = out["coherence"]
    for name, what in (("same", "revisited at the same altitude"), ("across", "seen at the other altitude")):
        v = c[name]
        if v["rho"] is None:
            lines.append(f"residual correlation, {what}: too few pairs ({v['pairs']})")
        else:
            lines.append(f"residual correlation, {what} (within {c['match_m']:g} m): {v['rho']:.2f} "
                         f"(95 % {v['ci95'][0]:.2f}..{v['ci95'][1]:.2f}; rank {v['rho_rank']:.2f}; {v['pairs']} pairs)")
    if c["ratio"] is not None:
        lines.append(f"across / same: {c['ratio']:.2f} (1: the shadowing is a field over the ground, the two-altitude "
                     f"bound's premise; 0: each altitude has its own)")
    return lines

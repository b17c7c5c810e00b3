"""Radio-map pictures shared by the apps (afar_replay --flight, afar_sim, afar_rx_usrp): one PNG per mark with
the power map's mean and standard deviation over both boxes, the transmitter posterior when the map has one,
the path, the samples, the estimate and the truth.

The map is read once, into plain arrays (:func:`map_layers`), so that a mission can take the picture at the
very moment of its mark (in the mission's thread, under the strategy's lock) and draw it later elsewhere.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.mission_record import map_layers  # noqa: F401 - re-exported for the apps


def plot_map(path, title, field, layers, samples, est, truth=None, track=None):
    """One PNG at ``path``: panels mu and sigma (when ``layers`` has views) and the posterior (when it has one),
    or a single panel of the field without a map. Over each: both boxes, the ``track`` flown ((lat, lon) arrays;
    else the samples' positions joined), the samples (measured black, pilot lost red), the estimate with its
    sigma circle, the truth."""
    import warnings

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = field.frame
    views = (layers or {}).get("views") or {}
    post = (layers or {}).get("posterior")
    panels = (["mu", "sigma"] if views else ["field"]) + (["posterior"] if post is not None else [])
    warnings.filterwarnings("ignore", message="The input coordinates to pcolormesh")  # ENU of a lat/lon grid
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 5.0), constrained_layout=True)
    vals = np.concatenate([np.ravel(v["mu"]) for v in views.values()]) if views else np.array([])
    vals = vals[np.isfinite(vals)]
    lo_hi = (np.percentile(vals, 2), np.percentile(vals, 98)) if vals.size else (None, None)
    ok = [s for s in samples if math.isfinite(s.get("lat", math.nan) if s.get("lat") is not None else math.nan)]
    pe = np.array([s["lat"] for s in ok])
    po = np.array([s["lon"] for s in ok])
    for ax, what in zip(np.atleast_1d(axes), panels):
        if what == "posterior":
            p = post["p"]
            im = ax.pcolormesh(post["e"], post["n"], np.log10(np.maximum(p, 1e-12)), vmin=-8,
                               vmax=float(np.log10(max(p.max(), 1e-12))), shading="auto", cmap="magma")
            fig.colorbar(im, ax=ax, label="log10 P(transmitter here)")
        elif what in ("mu", "sigma"):
            im = None
            for v in ("rover", "drone"):
                if v not in views:
                    continue
                E, N = frame.to_en(views[v]["lat"], views[v]["lon"])
                z = views[v][what]
                if not np.isfinite(z).any():
                    continue
                kw = dict(vmin=lo_hi[0], vmax=lo_hi[1]) if what == "mu" and lo_hi[0] is not None else {}
                im = ax.pcolormesh(E, N, z, shading="auto", cmap="viridis" if what == "mu" else "cividis", **kw)
            if im is not None:
                fig.colorbar(im, ax=ax, label="power mu (dB)" if what == "mu" else "power sigma (dB)")
        else:
            ax.set_facecolor("0.25")
        for box, style in ((field.drone_box, "w-"), (field.rover_box, "w--")):
            ring = np.array(box.polygon())
            be, bn = frame.to_en(ring[:, 0], ring[:, 1])
            ax.plot(be, bn, style, lw=1.0)
        if track is not None and len(track[0]):
            te_, tn_ = frame.to_en(np.asarray(track[0], float), np.asarray(track[1], float))
            ax.plot(te_, tn_, "-", color="0.85", lw=0.6, label="path")
        if pe.size:
            se, sn = frame.to_en(pe, po)
            if track is None:
                ax.plot(se, sn, "-", color="0.85", lw=0.6)
            kinds = [s.get("kind", "measured") for s in ok]
            cens = np.array([k == "censored" for k in kinds])
            acc = np.array([k in ("measured", "saturated") for k in kinds])
            if acc.any():
                ax.scatter(se[acc], sn[acc], s=5, c="k", label="samples")
            if cens.any():
                ax.scatter(se[cens], sn[cens], s=8, marker="x", c="r", lw=0.6, label="pilot lost")
        if est is not None:
            ee, en = frame.to_en(est["lat"], est["lon"])
            ax.plot(ee, en, "P", color="m", ms=11, mec="w", label="estimate")
            sig = est.get("sigma_m")
            if isinstance(sig, (int, float)) and math.isfinite(sig) and sig > 0:
                a = np.linspace(0, 2 * np.pi, 100)
                ax.plot(ee + sig * np.cos(a), en + sig * np.sin(a), "m:", lw=1)
        if truth is not None:
            te, tn = frame.to_en(*truth)
            ax.plot(te, tn, "*", color="r", ms=14, mec="w", label="truth")
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title({"mu": "power map: mean", "sigma": "power map: standard deviation",
                      "posterior": "transmitter posterior", "field": "path and samples"}[what], fontsize=10)
    fig.suptitle(title, fontsize=11)
    np.atleast_1d(axes)[0].legend(loc="lower left", fontsize=7)
    fig.savefig(path, dpi=90)
    plt.close(fig)

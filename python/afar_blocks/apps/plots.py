"""Radio-map pictures shared by the apps (afar_replay --flight, afar_sim, afar_rx_usrp) and afar_monitor's live view:
one style for both. Axes in metres east and north of the launch point; the drone box a solid blue line, the
rover box a dashed orange one; samples coloured by power (with a colour bar), pilot-lost samples as grey
crosses; the transmitter posterior's 50 % and 90 % highest-posterior-density regions as purple contours; the
estimate as a magenta cross with its sigma_m circle; the truth (a simulation's rover) as a red star.

:func:`plot_map` writes one PNG per mark with the power map's mean and standard deviation over both boxes and
the transmitter posterior when the map has one. The map is read once, into plain arrays (:func:`map_layers`),
so that a mission can take the picture at the very moment of its mark (in the mission's thread, under the
strategy's lock) and draw it later elsewhere. The ``draw_*`` helpers are the pieces afar_monitor uses too.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.credible import hpd_levels
from ..core.geodesy import EnuFrame
from ..core.mission_record import map_layers  # noqa: F401 - re-exported for the apps

DRONE_BOX = dict(color="#1f4e9c", ls="-", lw=2.0, label="drone box")
ROVER_BOX = dict(color="#e07b00", ls="--", lw=2.0, label="rover box")
PATH = dict(color="0.3", lw=0.9, alpha=0.8, label="path")
CREDIBLE = ((0.5, "-", "50 % region"), (0.9, "--", "90 % region"))
CREDIBLE_COLOR = "#7b2cbf"
ESTIMATE_COLOR = "#d6006f"
TRUTH_COLOR = "#e00000"
POWER_CMAP = "viridis"
MARGIN_M = 25.0


def launch_frame(field) -> EnuFrame:
    """The pictures' frame: metres east/north of the launch point."""
    return EnuFrame(float(field.launch[0]), float(field.launch[1]))


def _en(frame, lat, lon):
    e, n = frame.to_en(np.asarray(lat, float), np.asarray(lon, float))
    return np.asarray(e, float), np.asarray(n, float)


def finite_latlon(lat, lon) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (lat, lon))


def zoom_half_m(sigma_m) -> float:
    """Half the width of a zoom around an estimate: 2 sigma_m, within 25..150 m (60 m without a sigma)."""
    sig = sigma_m if isinstance(sigma_m, (int, float)) and math.isfinite(sigma_m) and sigma_m > 0 else 30.0
    return float(min(max(2.0 * sig, 25.0), 150.0))


def setup_axes(ax, field, frame):
    """Labels in metres, equal aspect, limits holding both boxes and the launch point, a light grid, the
    launch point marked."""
    pts = np.array(field.drone_box.polygon() + field.rover_box.polygon() + [tuple(field.launch)])
    e, n = _en(frame, pts[:, 0], pts[:, 1])
    ax.set_xlim(e.min() - MARGIN_M, e.max() + MARGIN_M)
    ax.set_ylim(n.min() - MARGIN_M, n.max() + MARGIN_M)
    ax.set_aspect("equal")
    ax.set_xlabel("east of launch (m)")
    ax.set_ylabel("north of launch (m)")
    ax.grid(True, color="0.85", lw=0.5, zorder=0)
    ax.set_axisbelow(True)
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.plot([0], [0], marker="s", color="k", ms=6, ls="none", label="launch", zorder=6)


def draw_boxes(ax, field, frame):
    for box, style in ((field.drone_box, DRONE_BOX), (field.rover_box, ROVER_BOX)):
        ring = np.array(box.polygon())
        e, n = _en(frame, ring[:, 0], ring[:, 1])
        ax.plot(e, n, zorder=4, **style)


def draw_track(ax, frame, lat, lon):
    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    ok = np.isfinite(lat) & np.isfinite(lon)
    if ok.sum() >= 2:
        e, n = _en(frame, lat[ok], lon[ok])
        ax.plot(e, n, zorder=3, **PATH)


def power_norm(*arrays):
    """One colour scale (2nd..98th percentile) for the power map and the samples."""
    from matplotlib.colors import Normalize
    vals = np.concatenate([np.ravel(np.asarray(a, float)) for a in arrays if a is not None and np.size(a)] or [[]])
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return Normalize(-100.0, -40.0)
    lo, hi = np.percentile(vals, 2), np.percentile(vals, 98)
    if hi - lo < 1.0:
        lo, hi = lo - 0.5, hi + 0.5
    return Normalize(float(lo), float(hi))


def draw_samples(ax, frame, samples, norm, cmap=POWER_CMAP, size=16):
    """Samples (dicts with lat, lon, power_db, kind/accepted): measured and saturated ones coloured by power,
    pilot-lost (censored) ones grey crosses, rejected ones left out. Returns the scatter (for a colour bar)."""
    ok = [s for s in samples if finite_latlon(s.get("lat"), s.get("lon"))]
    kinds = [s.get("kind") or ("measured" if s.get("accepted", True) else "rejected") for s in ok]
    meas = [s for s, k in zip(ok, kinds) if k in ("measured", "saturated")
            and isinstance(s.get("power_db"), (int, float)) and math.isfinite(s["power_db"])]
    lost = [s for s, k in zip(ok, kinds) if k == "censored"]
    sc = None
    if meas:
        e, n = _en(frame, [s["lat"] for s in meas], [s["lon"] for s in meas])
        sc = ax.scatter(e, n, c=[s["power_db"] for s in meas], cmap=cmap, norm=norm, s=size, edgecolors="k",
                        linewidths=0.3, zorder=5, label="samples (power)")
    if lost:
        e, n = _en(frame, [s["lat"] for s in lost], [s["lon"] for s in lost])
        ax.scatter(e, n, marker="x", c="k", s=1.6 * size, linewidths=1.0, zorder=5, label="pilot lost")
    return sc


def draw_credible(ax, E, N, level, filled=True, labels=True):
    """The 50 % and 90 % HPD regions from HPD ``level`` (0..1) on the grid E, N (metres, launch frame): contour
    lines above the samples, in the legend and (``labels``) labelled on the map, the 50 % region lightly
    shaded (``filled``)."""
    from matplotlib.lines import Line2D
    if filled:
        ax.contourf(E, N, level, levels=[0.0, 0.5], colors=["w"], alpha=0.35, zorder=2)
    for lev, ls, label in CREDIBLE:
        cs = ax.contour(E, N, level, levels=[lev], colors=[CREDIBLE_COLOR], linestyles=[ls], linewidths=2.0,
                        zorder=6)
        if labels:
            ax.clabel(cs, fmt={lev: f"{lev:.0%}"}, fontsize=8, inline=True)
        ax.add_line(Line2D([], [], color=CREDIBLE_COLOR, ls=ls, lw=2.0, label=label))  # the legend's entry


def draw_estimate(ax, frame, est, label="estimate", color=ESTIMATE_COLOR, ms=13, circle=True):
    """The estimate as a cross with its sigma_m circle (a Circle patch, dotted)."""
    from matplotlib.patches import Circle
    if est is None or not finite_latlon(est.get("lat"), est.get("lon")):
        return None
    e, n = _en(frame, est["lat"], est["lon"])
    e, n = float(e), float(n)
    sig = est.get("sigma_m")
    if circle and isinstance(sig, (int, float)) and math.isfinite(sig) and sig > 0:
        ax.add_patch(Circle((e, n), sig, fill=False, ec=color, ls=":", lw=1.6, zorder=6,
                            label=f"sigma {sig:.0f} m", gid="sigma_circle"))
    return ax.plot([e], [n], marker="P", color=color, ms=ms, mec="w", mew=1.0, ls="none", zorder=7, label=label)[0]


def draw_truth(ax, frame, truth):
    if truth is None or not finite_latlon(truth[0], truth[1]):
        return None
    e, n = _en(frame, truth[0], truth[1])
    return ax.plot([float(e)], [float(n)], marker="*", color=TRUTH_COLOR, ms=17, mec="k", mew=0.8, ls="none",
                   zorder=8, label="truth (twin)")[0]


def legend(ax, **kw):
    return ax.legend(loc=kw.pop("loc", "upper left"), fontsize=kw.pop("fontsize", 7.5), framealpha=0.9, **kw)


def plot_map(path, title, field, layers, samples, est, truth=None, track=None):
    """One PNG at ``path`` of :func:`map_figure`."""
    import matplotlib.pyplot as plt
    fig = map_figure(title, field, layers, samples, est, truth, track)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def map_figure(title, field, layers, samples, est, truth=None, track=None):
    """The mark picture (a matplotlib Figure, Agg): panels mu and sigma (when ``layers`` has views) and the
    posterior (when it has one), or a single panel of the field without a map. Over each: both boxes, the
    ``track`` flown ((lat, lon) arrays; else the samples' positions joined), the samples, the posterior's
    50/90 % regions, the estimate with its sigma circle, the truth."""
    import warnings

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = launch_frame(field)
    ffr = field.frame
    views = (layers or {}).get("views") or {}
    post = (layers or {}).get("posterior")
    panels = (["mu", "sigma"] if views else ["field"]) + (["posterior"] if post is not None else [])
    warnings.filterwarnings("ignore", message="The input coordinates to pcolormesh")  # ENU of a lat/lon grid
    from mpl_toolkits.axes_grid1 import make_axes_locatable
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 6.0), squeeze=False)
    axes = list(axes[0])
    fig.subplots_adjust(left=0.06 / len(panels) ** 0.5, right=0.96, top=0.9, bottom=0.2, wspace=0.4)

    def colorbar(mappable, ax, label):  # beside its panel (equal aspect leaves a gap otherwise)
        fig.colorbar(mappable, cax=make_axes_locatable(ax).append_axes("right", size="4%", pad=0.06), label=label)
    mus = [views[v]["mu"] for v in views]
    sp = [s.get("power_db") for s in samples if isinstance(s.get("power_db"), (int, float))]
    norm = power_norm(*(mus or [None]), np.asarray(sp, float) if sp else None)
    cred = None
    if post is not None:
        plat, plon = ffr.to_latlon(post["e"], post["n"])  # the posterior's grid: field frame -> launch frame
        PE, PN = _en(frame, plat, plon)
        try:
            cred = (PE, PN, hpd_levels(post["p"]))
        except ValueError:
            cred = None
    for ax, what in zip(axes, panels):
        setup_axes(ax, field, frame)
        if what == "posterior":
            p = post["p"]
            im = ax.pcolormesh(PE, PN, np.log10(np.maximum(p, 1e-12)), vmin=-8,
                               vmax=float(np.log10(max(p.max(), 1e-12))), shading="auto", cmap="magma", zorder=1)
            colorbar(im, ax, "log10 P(transmitter here)")
        elif what in ("mu", "sigma"):
            im = None
            for v in ("rover", "drone"):
                if v not in views:
                    continue
                E, N = _en(frame, views[v]["lat"], views[v]["lon"])
                z = views[v][what]
                if not np.isfinite(z).any():
                    continue
                kw = dict(norm=norm, cmap=POWER_CMAP) if what == "mu" else dict(cmap="cividis")
                im = ax.pcolormesh(E, N, z, shading="auto", alpha=0.85, zorder=1, **kw)
            if im is not None and what == "sigma":
                colorbar(im, ax, "power map sigma (dB)")
        if track is not None and len(track[0]):
            draw_track(ax, frame, track[0], track[1])
        elif samples:
            draw_track(ax, frame, [s.get("lat", math.nan) for s in samples], [s.get("lon", math.nan) for s in samples])
        draw_boxes(ax, field, frame)
        sc = draw_samples(ax, frame, samples, norm)
        if what in ("mu", "field"):
            from matplotlib.cm import ScalarMappable
            colorbar(sc if sc is not None else ScalarMappable(norm=norm, cmap=POWER_CMAP), ax,
                     "power (dB): map mean and samples" if what == "mu" else "sample power (dB)")
        if cred is not None:
            draw_credible(ax, *cred, filled=what != "posterior")
        draw_estimate(ax, frame, est)
        draw_truth(ax, frame, truth)
        name = {"mu": "power map: mean", "sigma": "power map: standard deviation",
                "posterior": "transmitter posterior", "field": "path and samples"}[what]
        if what == "posterior" and est is not None and finite_latlon(est.get("lat"), est.get("lon")):
            half = zoom_half_m(est.get("sigma_m"))  # late in a flight the regions are tens of metres across
            ee, en = (float(v) for v in _en(frame, est["lat"], est["lon"]))
            ax.set_xlim(ee - half, ee + half)
            ax.set_ylim(en - half, en + half)
            name += f" (zoom: {2 * half:.0f} m around the estimate)"
        ax.set_title(name, fontsize=10)
    fig.suptitle(title, fontsize=11)
    h, lab = axes[0].get_legend_handles_labels()  # under the panels: nothing of the map hidden
    fig.legend(h, lab, loc="lower center", ncol=min(len(h), 4 if len(panels) < 2 else 6 if len(panels) < 3 else 10),
               fontsize=8.5, frameon=False)
    return fig

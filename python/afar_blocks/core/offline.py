"""Offline replay of a flight record through the sample filter and a radio map, in time order.

A record (``flightlog.FlightRecord``) holds every reading with the drone's position at that moment. The replay
splits it back into the two streams a live system has, on the mission clock (seconds after takeoff): telemetry
(the position fixes: rows where the position changed, and at least one every ``hold_s`` while it did not) and
readings (t, power_db, quality_db). It feeds both to :class:`~.sample_filter.SampleFilter` in chunks of
``chunk_s`` seconds, interleaved as they would arrive, then the samples to the map one by one, and takes the
estimate at each mark from the samples that ended by then.

The paper preset sampled only while hovering: :func:`hover_windows` finds where the drone hovered from the
record's ground speed, and the replay asks the filter for a ``hover_s`` sample at each (the ``control`` port's
command, as the mission would). The default preset samples the whole path continuously.
"""
from __future__ import annotations

import math

import numpy as np

from .baselines import mle_logdistance, samples_arrays, strongest_sample
from .field import AFAR_FIELD, Field
from .geodesy import distance_m
from .radio_map import PhysicsRadioMap, make_radio_map
from .sample_filter import SampleFilter, filter_config

PRESETS = ("paper", "default")


def record_streams(rec, hold_s: float = 0.2):
    """(telemetry, readings) of a record on the mission clock: dicts of arrays."""
    t = rec.t_mission
    moved = np.r_[True, (np.diff(rec.lat) != 0) | (np.diff(rec.lon) != 0) | (np.diff(rec.alt_m) != 0)]
    keep = moved.copy()
    # while the position stands still, keep a fix every hold_s (the vehicle is hovering, not silent)
    last = -math.inf
    idx = np.flatnonzero(moved)
    if idx.size < t.size:
        # vectorised: index of the last moved row at or before each row, and time since it
        last_moved = np.maximum.accumulate(np.where(moved, np.arange(t.size), 0))
        since = t - t[last_moved]
        bucket = np.floor(since / hold_s).astype(np.int64)
        first_in_bucket = np.r_[True, (bucket[1:] != bucket[:-1]) | (last_moved[1:] != last_moved[:-1])]
        keep |= first_in_bucket
    del last
    tel = dict(t=t[keep], lat=rec.lat[keep], lon=rec.lon[keep], alt_m=rec.alt_m[keep])
    rd = dict(t=t, power_db=rec.power_db, quality_db=rec.quality_db)
    return tel, rd


def hover_windows(rec, hover_s: float = 6.0, v_max: float = 0.5, min_s: float = 4.0, alt_min_m: float = 10.0):
    """Start times (mission clock) of hover samples: runs of ground speed below ``v_max`` above ``alt_min_m``
    after takeoff lasting at least ``min_s``, cut into consecutive ``hover_s`` windows (a run shorter than
    hover_s but at least min_s gives one window)."""
    t = rec.t_mission
    sp = rec.speed_mps
    if not np.isfinite(sp).any():
        raise ValueError(f"{rec.name}: the record has no ground speed: hovers cannot be found")
    slow = (np.nan_to_num(sp, nan=np.inf) < v_max) & (rec.alt_m > alt_min_m) & (t > 0)
    edges = np.diff(np.r_[0, slow.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    out = []
    for a, b in zip(starts, ends):
        t0, t1 = t[a], t[b]
        if t1 - t0 < min_s:
            continue
        k = max(1, int((t1 - t0) // hover_s))
        out += [float(t0 + i * hover_s) for i in range(k)]
    return out


def filter_record(rec, preset: str = "default", overrides: dict | None = None, chunk_s: float = 2.0,
                  hovers=None):
    """Run a record through the sample filter of a preset; returns (samples, filter). For the paper preset the
    hover windows are found from the speed (or given)."""
    cfg = filter_config(preset, overrides)
    f = SampleFilter(cfg)
    tel, rd = record_streams(rec)
    t = rd["t"]
    edges = np.arange(t[0], t[-1] + chunk_s, chunk_s)
    commands = []
    if cfg.rule == "quality_var" or preset == "paper":
        hv = hover_windows(rec, cfg.hover_s, alt_min_m=cfg.alt_min_m) if hovers is None else list(hovers)
        commands = [(h, {"mode": "hover", "duration_s": cfg.hover_s, "t_start": h}) for h in hv]
        edges = np.union1d(edges, [h for h, _ in commands])
    elif cfg.mode == "off":
        commands = [(t[0], {"mode": "continuous"})]
    cmd_at = {}
    for tc, c in commands:
        cmd_at.setdefault(float(tc), []).append(c)
    ti = np.searchsorted(tel["t"], edges, side="left")
    ri = np.searchsorted(t, edges, side="left")
    out = []
    for k in range(edges.size):
        for c in cmd_at.get(float(edges[k]), ()):
            out += f.control(c)
        a, b = ti[k], (ti[k + 1] if k + 1 < edges.size else tel["t"].size)
        if b > a:
            out += f.add_telemetry(tel["t"][a:b], tel["lat"][a:b], tel["lon"][a:b], tel["alt_m"][a:b])
        a, b = ri[k], (ri[k + 1] if k + 1 < edges.size else t.size)
        if b > a:
            out += f.add_readings(t[a:b], rd["power_db"][a:b], rd["quality_db"][a:b])
    out += f.flush()
    return out, f


def _error(rec, lat, lon):
    if rec.truth is None:
        return None
    return float(distance_m(rec.truth[0], rec.truth[1], lat, lon))


def replay_record(rec, presets=PRESETS, marks=(180.0, 600.0), *, map_overrides: dict | None = None,
                  filter_overrides: dict | None = None, field: Field = AFAR_FIELD, baselines: bool = False,
                  on_mark=None):
    """Estimates of each preset (and, with ``baselines``, of ``max`` and ``mle``) at each mark: a list of dicts
    {preset, mark_s, lat, lon, sigma_m, error_m (None without truth), n_samples, ...}. ``map_overrides`` and
    ``filter_overrides`` map a preset name to its overrides. ``on_mark(preset, mark, map, samples)`` is called
    at each mark (for plots)."""
    map_overrides = map_overrides or {}
    filter_overrides = filter_overrides or {}
    marks = sorted(float(m) for m in marks)
    out = []
    default_samples = None
    for preset in presets:
        samples, filt = filter_record(rec, preset, filter_overrides.get(preset))
        if preset == "default":
            default_samples = samples
        m = make_radio_map(preset, map_overrides.get(preset), field)
        refit = isinstance(m, PhysicsRadioMap) and m.cfg.refit
        next_refit = m.cfg.refit_every if refit else math.inf
        i = 0
        for mark in marks:
            while i < len(samples) and samples[i]["t_end"] <= mark:
                m.add_sample(samples[i])
                i += 1
                if refit and m.n_measured >= next_refit:
                    m = m.refit_hyper()
                    next_refit = m.n_measured + m.cfg.refit_every
            est = m.estimate()
            used = m.samples
            row = {"preset": preset, "mark_s": mark, "lat": est["lat"], "lon": est["lon"],
                   "sigma_m": est["sigma_m"], "error_m": _error(rec, est["lat"], est["lon"]),
                   "n_samples": len(used), "n_measured": m.n_measured, "t_last_s": samples[i - 1]["t_end"] if i else None}
            for k in ("exponent", "p0_db", "map_lat", "map_lon", "expected_error_m"):
                if k in est:
                    row[k] = est[k]
            if isinstance(m, PhysicsRadioMap):
                row["hyper"] = dict(m.hyper)
            out.append(row)
            if on_mark is not None:
                on_mark(preset, mark, m, samples[:i])
        if preset == "paper":
            out[-1]["filter_counts"] = dict(filt.counts)
    if baselines:
        if default_samples is None:
            default_samples, _ = filter_record(rec, "default", filter_overrides.get("default"))
        for mark in marks:
            sel = [s for s in default_samples if s["t_end"] <= mark]
            e, n, h, p = samples_arrays(sel, field)
            for name, est in (("max", strongest_sample(e, n, p, field)), ("mle", mle_logdistance(e, n, h, p, field))):
                out.append({"preset": name, "mark_s": mark, "lat": est["lat"], "lon": est["lon"], "sigma_m": None,
                            "error_m": _error(rec, est["lat"], est["lon"]), "n_samples": est.get("n", 0)})
    return out

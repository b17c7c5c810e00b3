"""From sounder readings and telemetry to radio-map samples (DESIGN.md "sample"; issue 3, "Sample filter").

Each reading (``meas``: t, power_db, quality_db, ...) gets the drone's position at its own time stamp, linearly
interpolated between the telemetry messages around it. A reading is *not used*, and counted, when its power or
quality is NaN, when no telemetry lies within ``telemetry_window_s`` on both sides of it, when it follows a gap in
the reading stream (time step above ``gap_s``, or a reading marked ``gap``), or when the drone is below
``alt_min_m``. Used readings are grouped into samples:

- ``hover`` mode (the mission asks for it through :meth:`SampleFilter.control`): every reading of the next
  ``duration_s`` seconds makes one sample, as the published method hovered 6 s per sample;
- ``continuous`` mode: bins closed after ``bin_s`` seconds or ``bin_m`` metres of travel, whichever comes first,
  or at a stream gap.

Two rules decide what a sample means (``rule``):

- ``"quality_var"`` (the paper preset): accepted when the variance of quality over the sample is below a
  threshold; the threshold starts at ``var_threshold_db2`` (5 dB^2) and, until the first sample is accepted,
  grows by 2^k at the k-th rejection (7, 11, 19, 35, 67, ...: DESIGN.md's "5 + 2^k" sequence); it then
  stays where it was. Power is the
  mean of the readings in dB.
- ``"censor"`` (the default): what the real records showed. A reading has *lost the pilot* when its quality is
  below ``q_lock_db`` **and** its power is within ``lost_margin_db`` of the noise floor (a strong reading with a
  low quality is a distorted strong signal, not noise). The floor is the power of the noise-only readings,
  estimated on the fly as the lower component of a two-Gaussian mixture over the readings with quality below
  ``q_noise_db``. A sample whose readings are mostly lost is *censored*: the pilot was weaker than
  ``bound_db`` = floor + margin (an upper bound the map uses as such); otherwise its power is the mean of the
  linear power of its readings that had the pilot (less sensitive to deep fast fades than a mean of dB). A
  sample within ``sat_margin_db`` of the strongest sample so far is flagged *saturated* (a lower bound).

Every sample is emitted, accepted or not, as a dict with the DESIGN.md keys (t_start, t_end, lat, lon, alt_m,
power_db, power_var, quality_mean, quality_var, n, accepted, reason) plus ``kind`` ("measured", "censored",
"saturated" or "rejected"), ``bound_db`` (the bound of a censored or saturated sample, else NaN) and
``floor_db``.

The work is vectorised over readings: Python loops run over telemetry batches and samples, never over readings.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from .messages import MessageError

MODES = ("continuous", "hover", "off")
RULES = ("censor", "quality_var")


@dataclass(frozen=True)
class FilterConfig:
    """Every parameter of the sample filter; :func:`filter_config` builds one from a preset name and a dict of
    overrides (a config file's section)."""

    rule: str = "censor"
    mode: str = "continuous"          # the mode the filter starts in
    bin_s: float = 1.0
    bin_m: float = 5.0
    hover_s: float = 6.0
    min_readings: int = 8             # a sample with fewer used readings is rejected
    telemetry_window_s: float = 0.5   # telemetry needed within this on both sides of a reading
    telemetry_timeout_s: float = 2.0  # a reading waits this long for telemetry after it, then is judged
    gap_s: float = 0.2                # a step between readings above this is a stream gap (6 PN periods)
    gap_guard: int = 1                # readings not used after a gap (their window may straddle it)
    alt_min_m: float = 10.0
    # "censor" rule
    q_lock_db: float = 60.0
    q_noise_db: float = 50.0
    lost_margin_db: float = 15.0
    lost_fraction: float = 0.5
    floor_min_readings: int = 30
    sat_margin_db: float = 1.0
    sat_min_samples: int = 30
    # "quality_var" rule
    var_threshold_db2: float = 5.0
    var_growth: bool = True

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"sample filter rule must be one of {RULES}, got {self.rule!r}")
        if self.mode not in MODES:
            raise ValueError(f"sample filter mode must be one of {MODES}, got {self.mode!r}")
        for name in ("bin_s", "bin_m", "hover_s", "telemetry_window_s", "telemetry_timeout_s", "gap_s",
                     "var_threshold_db2", "lost_margin_db"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"sample filter {name} must be a positive number, got {v!r}")
        if not 0 < self.lost_fraction <= 1:
            raise ValueError("lost_fraction must be in (0, 1]")
        if self.min_readings < 1:
            raise ValueError("min_readings must be at least 1")

    def as_dict(self) -> dict:
        return asdict(self)


FILTER_PRESETS = {
    "default": {},
    "paper": {"rule": "quality_var", "mode": "off", "bin_s": 6.0, "bin_m": 1e6, "min_readings": 30},
}


def filter_config(preset: str = "default", overrides: dict | None = None) -> FilterConfig:
    """The configuration of a preset ("default" or "paper"), with any field overridden by ``overrides``."""
    if preset not in FILTER_PRESETS:
        raise ValueError(f"unknown sample filter preset {preset!r} (have {', '.join(FILTER_PRESETS)})")
    cfg = dict(FILTER_PRESETS[preset])
    if overrides:
        known = {f.name for f in fields(FilterConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ValueError(f"unknown sample filter option(s): {', '.join(bad)}")
        cfg.update(overrides)
    return FilterConfig(**cfg)


class _Grow:
    """A growable set of float64 columns (amortised O(1) appends of whole batches)."""

    def __init__(self, names, cap=1024):
        self.names = tuple(names)
        self.n = 0
        self._a = np.empty((len(self.names), cap))

    def extend(self, **cols):
        k = len(next(iter(cols.values())))
        if self.n + k > self._a.shape[1]:
            new = np.empty((len(self.names), max(2 * self._a.shape[1], self.n + k)))
            new[:, : self.n] = self._a[:, : self.n]
            self._a = new
        for i, nm in enumerate(self.names):
            self._a[i, self.n: self.n + k] = cols[nm]
        self.n += k

    def col(self, name):
        return self._a[self.names.index(name), : self.n]

    def drop_before(self, k):
        """Forget the first k rows."""
        if k <= 0:
            return
        self._a[:, : self.n - k] = self._a[:, k: self.n]
        self.n -= k


class TelemetryTrack:
    """The drone's positions over time, from telemetry messages; interpolates many times at once."""

    def __init__(self):
        self._g = _Grow(("t", "lat", "lon", "alt_m"), 256)

    def __len__(self):
        return self._g.n

    @property
    def last_t(self) -> float:
        return float(self._g.col("t")[-1]) if self._g.n else -math.inf

    def add(self, t, lat, lon, alt_m) -> int:
        """Append fixes (scalars or arrays). Out-of-order or non-finite fixes are skipped; returns how many
        were kept."""
        t, lat, lon, alt = (np.atleast_1d(np.asarray(v, float)) for v in (t, lat, lon, alt_m))
        ok = np.isfinite(t) & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
        t, lat, lon, alt = t[ok], lat[ok], lon[ok], alt[ok]
        if t.size == 0:
            return 0
        # keep strictly increasing times after the ones held
        keep = np.concatenate(([t[0] > self.last_t], np.diff(t) > 0))
        keep &= t > self.last_t
        if not keep.any():
            return 0
        self._g.extend(t=t[keep], lat=lat[keep], lon=lon[keep], alt_m=alt[keep])
        return int(keep.sum())

    def forget_before(self, t: float) -> None:
        """Drop the fixes before time t, keeping the last one before it (no reading older than t is to come)."""
        tt = self._g.col("t")
        k = int(np.searchsorted(tt, t)) - 1
        if k > 0:
            self._g.drop_before(k)

    def interpolate(self, t, window_s: float):
        """(lat, lon, alt_m, ok) at times t: ok where telemetry lies within ``window_s`` both before and after
        (a reading exactly on a fix needs only that fix)."""
        t = np.asarray(t, float)
        tt = self._g.col("t")
        if tt.size == 0:
            nan = np.full(t.shape, np.nan)
            return nan, nan, nan, np.zeros(t.shape, bool)
        i = np.searchsorted(tt, t, side="right")        # tt[i-1] <= t < tt[i]
        prev_t = np.where(i > 0, tt[np.maximum(i - 1, 0)], -np.inf)
        next_t = np.where(i < tt.size, tt[np.minimum(i, tt.size - 1)], np.inf)
        exact = (t - prev_t) == 0
        ok = exact | (((t - prev_t) <= window_s) & ((next_t - t) <= window_s))
        lat = np.interp(t, tt, self._g.col("lat"))
        lon = np.interp(t, tt, self._g.col("lon"))
        alt = np.interp(t, tt, self._g.col("alt_m"))
        return lat, lon, alt, ok


def _gmm_lower_mode(values: np.ndarray, iters: int = 60) -> float | None:
    """Mean of the lower component of a two-Gaussian mixture fitted by EM on a 0.5-dB histogram (the noise-only
    readings' power, when the set also holds strong distorted readings); None for too few values."""
    v = values[np.isfinite(values)]
    if v.size < 10:
        return None
    lo, hi = np.floor(v.min()), np.ceil(v.max()) + 0.5
    edges = np.arange(lo, hi + 0.5, 0.5)
    cnt, edges = np.histogram(v, edges)
    x = 0.5 * (edges[1:] + edges[:-1])
    w = cnt.astype(float)
    mu = np.percentile(v, [20.0, 80.0])
    sd = np.full(2, max(v.std() / 2.0, 1.0))
    pi = np.array([0.5, 0.5])
    for _ in range(iters):
        ll = -0.5 * ((x[:, None] - mu) / sd) ** 2 - np.log(sd) + np.log(pi)
        ll -= ll.max(1, keepdims=True)
        g = np.exp(ll)
        g /= g.sum(1, keepdims=True)
        g *= w[:, None]
        nk = g.sum(0) + 1e-12
        pi = nk / nk.sum()
        mu = (g * x[:, None]).sum(0) / nk
        sd = np.sqrt((g * (x[:, None] - mu) ** 2).sum(0) / nk) + 0.5
    k = int(np.argmin(mu))
    if pi[k] < 0.15:   # one cluster only: its bulk is the floor
        k = int(np.argmax(pi))
    return float(mu[k])


class SampleFilter:
    """Readings + telemetry -> samples. Feed with :meth:`add_telemetry` and :meth:`add_readings` (or the
    message forms :meth:`telemetry_msg` / :meth:`meas_msg`), steer with :meth:`control`; each call returns the
    samples it completed (dicts, in time order). :meth:`flush` closes what is open (end of a replay)."""

    def __init__(self, config: FilterConfig | None = None, **overrides):
        cfg = config or FilterConfig()
        if overrides:
            cfg = replace(cfg, **overrides)
        self.cfg = cfg
        self.track = TelemetryTrack()
        self.mode = cfg.mode
        self._hover = None                 # (t_start or None, duration)
        self._pending = _Grow(("t", "p", "q", "gap"), 1024)   # readings waiting for telemetry
        self._bin = None                   # dict of arrays of the open sample
        self._last_t = -math.inf           # time of the last reading seen (for gaps)
        self._since_gap = 10**9           # readings since the last stream gap
        self.threshold_db2 = cfg.var_threshold_db2
        self._k_reject = 0
        self._first_accepted = False
        self._lowq = []                    # power of noise-like readings, for the floor
        self._lowq_n = 0
        self._lowq_at_fit = 0
        self.floor_db: float | None = None
        self._max_sample_db = -math.inf
        self._n_samples_measured = 0
        self.counts = dict(readings=0, used=0, nan=0, no_telemetry=0, gap=0, below_alt=0, out_of_order=0,
                           lost=0, samples=0, accepted=0, rejected=0, censored=0, saturated=0)

    # ------------------------------------------------------------------ inputs
    def telemetry_msg(self, msg: dict) -> list[dict]:
        for k in ("t", "lat", "lon", "alt_m"):
            if k not in msg:
                raise MessageError(f"telemetry message lacks {k}")
        return self.add_telemetry(msg["t"], msg["lat"], msg["lon"], msg["alt_m"])

    def meas_msg(self, msg: dict) -> list[dict]:
        for k in ("t", "power_db", "quality_db"):
            if k not in msg:
                raise MessageError(f"meas message lacks {k}")
        return self.add_readings([msg["t"]], [msg["power_db"]], [msg["quality_db"]],
                                 gap=[bool(msg.get("gap", False))])

    def add_telemetry(self, t, lat, lon, alt_m) -> list[dict]:
        self.track.add(t, lat, lon, alt_m)
        return self._process(now=None)

    def add_readings(self, t, power_db, quality_db, gap=None) -> list[dict]:
        """Readings in time order (arrays); ``gap`` marks readings that follow a discontinuity of the stream."""
        t = np.atleast_1d(np.asarray(t, float))
        p = np.atleast_1d(np.asarray(power_db, float))
        q = np.atleast_1d(np.asarray(quality_db, float))
        if not (t.shape == p.shape == q.shape) or t.ndim != 1:
            raise ValueError("readings: t, power_db and quality_db must be 1-D arrays of one length")
        g = np.zeros(t.shape, bool) if gap is None else np.atleast_1d(np.asarray(gap, bool))
        if g.shape != t.shape:
            raise ValueError("readings: gap must have the length of t")
        if t.size == 0:
            return []
        if not np.all(np.isfinite(t)):
            raise ValueError("readings: every reading needs a finite time stamp")
        # readings out of order (earlier than one already seen) are counted and dropped
        prev = np.concatenate(([self._last_t], t[:-1]))
        run_max = np.maximum.accumulate(np.concatenate(([self._last_t], t)))[:-1]
        ooo = t < run_max
        if ooo.any():
            self.counts["out_of_order"] += int(ooo.sum())
            self.counts["readings"] += int(ooo.sum())
            t, p, q, g, prev = t[~ooo], p[~ooo], q[~ooo], g[~ooo], prev[~ooo]
            prev = np.concatenate(([self._last_t], t[:-1]))
        if t.size == 0:
            return []
        g = g | ((t - prev) > self.cfg.gap_s) & np.isfinite(prev)
        self._last_t = float(t[-1])
        self._pending.extend(t=t, p=p, q=q, gap=g.astype(float))
        return self._process(now=None)

    def control(self, cmd: dict) -> list[dict]:
        """``{"mode": "hover", "duration_s": 6[, "t_start": t]}``, ``{"mode": "continuous"}`` or
        ``{"mode": "off"}``. Changing mode closes the open sample."""
        if not isinstance(cmd, dict) or cmd.get("mode") not in MODES:
            raise MessageError(f"control message needs mode in {MODES}, got {cmd!r}")
        out = self._close_bin(reason_if_short="mode change")
        mode = cmd["mode"]
        if mode == "hover":
            dur = float(cmd.get("duration_s", self.cfg.hover_s))
            if not (math.isfinite(dur) and dur > 0):
                raise MessageError(f"hover duration must be positive, got {dur!r}")
            t0 = cmd.get("t_start")
            self._hover = (None if t0 is None else float(t0), dur)
        else:
            self._hover = None
        self.mode = mode
        return out + self._process(now=None)

    @property
    def n_pending(self) -> int:
        """Readings waiting for telemetry after them."""
        return self._pending.n

    @property
    def pending_span(self) -> tuple[float, float] | None:
        """(first, last) time of the readings waiting for telemetry, or None."""
        if self._pending.n == 0:
            return None
        t = self._pending.col("t")
        return float(t[0]), float(t[-1])

    def expire(self) -> list[dict]:
        """Judge every reading still waiting for telemetry now (a live system calls this when no telemetry has
        come for a while by its own clock), without closing the open sample."""
        return self._process(now=math.inf)

    def flush(self) -> list[dict]:
        """Judge every pending reading now (as if the telemetry timeout had passed) and close the open sample."""
        out = self._process(now=math.inf)
        return out + self._close_bin(reason_if_short="end")

    # ------------------------------------------------------------------ core
    def _process(self, now):
        P = self._pending
        if P.n == 0:
            return []
        t = P.col("t")
        horizon = self.track.last_t
        # readings are judged once telemetry after them has arrived, or once they have waited long enough
        wait_until = self._last_t if now is None else now
        ready = (t <= horizon) | (t <= wait_until - self.cfg.telemetry_timeout_s)
        k = int(np.argmin(ready)) if not ready.all() else ready.size   # a prefix (time order)
        if k == 0:
            return []
        t = t[:k].copy()
        p = P.col("p")[:k].copy()
        q = P.col("q")[:k].copy()
        gap = P.col("gap")[:k] > 0
        P.drop_before(k)
        out = self._judge(t, p, q, gap)
        self.track.forget_before(float(t[-1]) - self.cfg.telemetry_window_s - 1.0)
        return out

    def _judge(self, t, p, q, gap):
        cfg = self.cfg
        n = t.size
        self.counts["readings"] += n
        lat, lon, alt, tel_ok = self.track.interpolate(t, cfg.telemetry_window_s)
        finite = np.isfinite(p) & np.isfinite(q)
        # the reading after a gap and the next gap_guard - 1 are not used (their window may straddle the gap)
        idx = np.arange(n)
        last_gap = np.maximum.accumulate(np.where(gap, idx, -1))
        since = np.where(last_gap >= 0, idx - last_gap, self._since_gap + idx + 1)
        guard = since < cfg.gap_guard
        self._since_gap = int(since[-1]) if n else self._since_gap
        low = alt < cfg.alt_min_m
        self.counts["nan"] += int((~finite).sum())
        self.counts["gap"] += int((finite & guard).sum())
        self.counts["no_telemetry"] += int((finite & ~guard & ~tel_ok).sum())
        self.counts["below_alt"] += int((finite & ~guard & tel_ok & low).sum())
        use = finite & ~guard & tel_ok & ~low
        self.counts["used"] += int(use.sum())
        # bins never span a gap; and the noise floor is refitted at fixed counts of noise-like readings, the
        # samples closed before such a point using the floor from before it: split the batch there too, so
        # that the samples do not depend on how the readings were batched
        cuts = set(np.flatnonzero(gap).tolist())
        refit_at = []
        if cfg.rule == "censor":
            lowq = use & (q < cfg.q_noise_db)
            cum = self._lowq_n + np.cumsum(lowq)
            nxt = self._next_floor_fit()
            while cum.size and cum[-1] >= nxt:
                k = int(np.searchsorted(cum, nxt))      # the reading that reaches the count
                refit_at.append(k + 1)
                nxt = self._floor_schedule(nxt)
            cuts |= set(refit_at)
        out = []
        bounds = sorted(c for c in cuts if 0 < c < n)
        starts = [0] + bounds
        ends = bounds + [n]
        refit_set = set(refit_at)
        for a, b in zip(starts, ends):
            if gap[a] if a < n else False:
                out += self._close_bin(reason_if_short="stream gap")
            if b > a:
                out += self._bin_readings(t[a:b], p[a:b], q[a:b], lat[a:b], lon[a:b], alt[a:b], use[a:b])
                if cfg.rule == "censor":
                    self._update_floor(p[a:b][use[a:b]], q[a:b][use[a:b]], refit=b in refit_set)
        return out

    def _floor_schedule(self, n_at_fit):
        return max(self.cfg.floor_min_readings, int(math.ceil(1.25 * n_at_fit)) + 30)

    def _next_floor_fit(self):
        return self.cfg.floor_min_readings if self.floor_db is None and self._lowq_at_fit == 0 \
            else self._floor_schedule(self._lowq_at_fit)

    def _update_floor(self, p, q, refit: bool):
        cfg = self.cfg
        sel = p[q < cfg.q_noise_db]
        if sel.size:
            self._lowq.append(sel)
            self._lowq_n += sel.size
        if refit:
            allv = np.concatenate(self._lowq)
            self._lowq = [allv[-20000:]]
            self.floor_db = _gmm_lower_mode(self._lowq[0])
            self._lowq_at_fit = self._lowq_n

    def _bin_readings(self, t, p, q, lat, lon, alt, use):
        """Add judged readings (time order, no gap inside) to samples according to the mode."""
        cfg = self.cfg
        out = []
        if self.mode == "off":
            return out
        if self.mode == "hover":
            if self._hover is None:
                return out
            t0, dur = self._hover
            if t0 is None:
                t0 = float(t[0])
                self._hover = (t0, dur)
            inside = (t >= t0) & (t <= t0 + dur)
            self._append(t[inside], p[inside], q[inside], lat[inside], lon[inside], alt[inside], use[inside])
            if np.any(t > t0 + dur):
                out += self._close_bin(reason_if_short="hover")
                self._hover = None
                self.mode = "off"
            return out
        # continuous: close at bin_s seconds or bin_m metres from the bin's first used reading
        i = 0
        n = t.size
        m_lat = 110_950.0
        m_lon = 111_320.0 * math.cos(math.radians(float(np.nanmean(lat)) if np.isfinite(lat).any() else 35.7))
        while i < n:
            if self._bin is None or self._bin["n"] == 0:
                t_ref, la_ref, lo_ref = t[i], lat[i], lon[i]
            else:
                t_ref, la_ref, lo_ref = self._bin["t0"], self._bin["lat0"], self._bin["lon0"]
            seg_t = t[i:]
            dist = np.hypot((lat[i:] - la_ref) * m_lat, (lon[i:] - lo_ref) * m_lon)
            over = (seg_t - t_ref >= cfg.bin_s) | (np.nan_to_num(dist, nan=0.0) >= cfg.bin_m)
            j = int(np.argmax(over)) if over.any() else seg_t.size
            if j == 0 and self._bin is not None and self._bin["n"] > 0:
                out += self._close_bin(reason_if_short="short")
                continue
            j = max(j, 1)
            self._append(t[i:i + j], p[i:i + j], q[i:i + j], lat[i:i + j], lon[i:i + j], alt[i:i + j],
                         use[i:i + j])
            i += j
            if i < n:
                out += self._close_bin(reason_if_short="short")
        return out

    def _append(self, t, p, q, lat, lon, alt, use):
        if t.size == 0:
            return
        if self._bin is None:
            self._bin = {"n": 0, "t0": float(t[0]), "lat0": float(lat[0]), "lon0": float(lon[0]),
                         "parts": [], "t_first": float(t[0])}
        b = self._bin
        b["parts"].append((t, p, q, lat, lon, alt, use))
        b["n"] += t.size
        b["t_last"] = float(t[-1])

    def _close_bin(self, reason_if_short: str):
        b, self._bin = self._bin, None
        if b is None or b["n"] == 0:
            return []
        t, p, q, lat, lon, alt, use = (np.concatenate([part[k] for part in b["parts"]]) for k in range(7))
        return [self._make_sample(t, p, q, lat, lon, alt, use, reason_if_short)]

    def _make_sample(self, t, p, q, lat, lon, alt, use, why):
        cfg = self.cfg
        nu = int(use.sum())
        s = {"t_start": float(t[0]), "t_end": float(t[-1]), "n": nu, "bound_db": math.nan,
             "floor_db": math.nan if self.floor_db is None else float(self.floor_db)}
        if nu:
            pu, qu = p[use], q[use]
            s.update(lat=float(lat[use].mean()), lon=float(lon[use].mean()), alt_m=float(alt[use].mean()),
                     power_db=float(pu.mean()), power_var=float(pu.var()), quality_mean=float(qu.mean()),
                     quality_var=float(qu.var()))
        else:
            fin = np.isfinite(lat)
            s.update(lat=float(lat[fin].mean()) if fin.any() else math.nan,
                     lon=float(lon[fin].mean()) if fin.any() else math.nan,
                     alt_m=float(alt[fin].mean()) if fin.any() else math.nan,
                     power_db=math.nan, power_var=math.nan, quality_mean=math.nan, quality_var=math.nan)
        self.counts["samples"] += 1
        if nu < cfg.min_readings:
            return self._reject(s, f"too few usable readings ({nu} < {cfg.min_readings})" if nu else
                                f"no usable reading ({why})")
        if cfg.rule == "quality_var":
            return self._judge_quality_var(s)
        return self._judge_censor(s, p[use], q[use])

    def _reject(self, s, reason):
        s.update(accepted=False, reason=reason, kind="rejected")
        self.counts["rejected"] += 1
        return s

    def _accept(self, s, reason, kind):
        s.update(accepted=True, reason=reason, kind=kind)
        self.counts["accepted"] += 1
        return s

    def _judge_quality_var(self, s):
        thr = self.threshold_db2
        s["threshold_db2"] = thr
        if s["quality_var"] < thr:
            self._first_accepted = True
            return self._accept(s, f"quality variance {s['quality_var']:.2f} < {thr:g} dB^2", "measured")
        if self.cfg.var_growth and not self._first_accepted:
            self._k_reject += 1
            self.threshold_db2 += 2.0 ** self._k_reject       # 5, 7, 11, 19, 35, 67, ...
        return self._reject(s, f"quality variance {s['quality_var']:.2f} >= {thr:g} dB^2")

    def _judge_censor(self, s, p, q):
        cfg = self.cfg
        floor = self.floor_db
        if floor is not None:
            bound = floor + cfg.lost_margin_db
            lost = (q < cfg.q_lock_db) & (p < bound)
        else:
            lost = q < cfg.q_lock_db
            # no floor yet: the lost readings themselves are noise, their median power is this sample's floor
            bound = (float(np.median(p[lost])) + cfg.lost_margin_db) if lost.any() else math.nan
        nl = int(lost.sum())
        self.counts["lost"] += nl
        s["n_lost"] = nl
        if nl >= cfg.lost_fraction * p.size:
            s["bound_db"] = float(bound)
            self.counts["censored"] += 1
            return self._accept(s, f"pilot lost in {nl}/{p.size} readings: weaker than {bound:.1f} dB", "censored")
        keep = ~lost
        lin = np.mean(10.0 ** (0.1 * p[keep]))
        s["power_db"] = float(10.0 * np.log10(lin))
        s["power_var"] = float(p[keep].var())
        self._n_samples_measured += 1
        sat = (self._n_samples_measured > cfg.sat_min_samples and
               s["power_db"] >= self._max_sample_db - cfg.sat_margin_db)
        self._max_sample_db = max(self._max_sample_db, s["power_db"])
        if sat:
            s["bound_db"] = s["power_db"]
            self.counts["saturated"] += 1
            return self._accept(s, f"at the strongest level seen ({self._max_sample_db:.1f} dB): saturated, "
                                   "a lower bound", "saturated")
        return self._accept(s, "pilot present" + (f" ({nl} lost readings left out)" if nl else ""), "measured")

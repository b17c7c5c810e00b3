"""Radio maps and the rover estimate: the published GP ("paper" preset) and ours ("default").

Both take the sample dicts of :mod:`.sample_filter` one at a time (:meth:`add_sample`), give the rover estimate
at any moment (:meth:`estimate`: lat, lon, sigma_m, always, even with no sample) and the power map on the drone
box for the planner (:meth:`predict`). Make one with :func:`make_radio_map` (preset name + dict of overrides).

Paper preset (:class:`PaperRadioMap`), as the team flew it (DESIGN.md): scikit-learn's GaussianProcessRegressor
with kernel ``C(1) * RBF(0.00276, (0.001, 0.004)) + WhiteKernel(0.33)`` on (lat, lon) in degrees, the readings
offset by +50 dB (a constant mean of -50 dB), hyperparameters by L-BFGS-B with restarts, refitted at every
accepted sample; two 50 x 50 grids (drone box, rover box); the estimate is the argmax of mu - 2 sigma over the
rover grid, refined on a 10 x 10 grid of 1e-5 degrees around it.

Default preset (:class:`PhysicsRadioMap`): the posterior of the transmitter position itself.

- Mean: ``P0 - 10 n log10(d) + a g(elevation)`` (:mod:`.pathloss`); P0 has a flat prior, the exponent n a
  Gaussian prior truncated to a physical range, the pattern amplitude a is fixed (or free with a prior).
- Shadowing: a Gaussian process over the drone positions, exponential covariance ``sig_s^2 exp(-r / corr_m)``,
  plus ``sig_e^2`` white (what one sample's fast fading leaves).
- For every candidate position c on a fine grid over the rover box (``grid_m``, 2.5 m by default: 115 x 113
  candidates) the linear coefficients are integrated out exactly, giving the marginal likelihood of c.
- Censored samples (pilot lost: an upper bound) and saturated ones (a lower bound) enter as probit terms
  ``log((1 - eps) Phi(z) + eps)`` at each candidate's posterior coefficients, with the shadowing's marginal
  spread and a weight 1 / (number of correlated bounds around) so that a long censored leg counts as the few
  independent facts it holds; ``eps`` is the chance of a loss that distance does not explain (a deep fade).
- Model worlds (``hyp``): (pattern amplitude, factor on both spreads) pairs, default ``(1, 1)`` (the
  calibrated AFAR world) and ``(0, 0.25)`` (no null, little shadowing: free space with a clipping receiver);
  each candidate's likelihood is the weighted sum over the worlds (a common factor k on the spreads divides
  every whitened sum by k^2 and adds n log k: no new factorisation), its coefficients the most probable
  world's, and the kriged variances follow the MAP candidate's world (:meth:`PhysicsRadioMap.spread_scale`).
- The estimate is the posterior mean over the credible peak (candidates within ``hpd_nats`` of the maximum);
  ``sigma_m`` is the root-mean-square distance of the whole posterior, tempered (``sigma_temper``), from it. It may lie outside the drone box.

Online: the shadowing covariance K depends only on the drone positions, so its Cholesky factor L grows by one
row per sample, and the whitened regressors ``L^-1 u_c``, ``L^-1 g_c`` of every candidate gain one row in
O(n C); the per-candidate sufficient statistics are updated by rank-one additions. A new sample therefore
updates the posterior without refitting; the hyperparameters (sig_s, corr_m, sig_e) are refitted by type-II
maximum likelihood at the current estimate, warm-started, with a log-normal prior around the configured
values, and the state is rebuilt from the samples (``refit_hyper``; the block runs it in its own thread and
swaps the result in, :class:`BackgroundRefit`).
"""
from __future__ import annotations

import math
import threading
import warnings
from dataclasses import asdict, dataclass, fields

import numpy as np
import scipy.linalg as sla
import scipy.optimize as sopt
from scipy.special import log_ndtr, ndtr

from . import estimate as _est
from .estimate import RULES as ESTIMATE_RULES
from .field import AFAR_FIELD, Box, Field
from .pathloss import ElevationPattern, features

# ---------------------------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class MapConfig:
    """Every parameter of both radio maps (each preset reads its own); see :func:`map_config`."""

    preset: str = "default"
    # grids
    grid_m: float = 2.5            # candidate transmitter positions over the rover box (default preset)
    view_n: int = 50               # n x n power-map grids on the drone box and the rover box (both presets)
    # default preset: model
    pattern: object = "afar"       # "afar", "none", "dipole" or {"knots_deg": [...], "gain_db": [...]}
    tx_h_m: float = 1.5
    sig_s_db: float = 5.0
    corr_m: float = 60.0
    sig_e_db: float = 4.0
    p0_sd_db: float = 1000.0       # effectively flat
    n0: float = 2.5
    n_sd: float = 1.0
    n_lim: tuple = (1.5, 6.0)
    a0: float = 1.0
    a_sd: float = 0.0              # 0: the pattern amplitude is fixed at a0
    a_lim: tuple = (0.0, 4.0)
    # model hypotheses mixed per candidate: (pattern amplitude, factor on both sig_s and sig_e) pairs, e.g.
    # ((1, 1), (0, 0.25)): the calibrated AFAR world, or a clean one without the null; () = ((a0, 1),)
    hyp: tuple = ((1.0, 1.0), (0.0, 0.25))
    hyp_w: tuple = ()              # their prior weights (default: equal)
    censor_eps: float = 0.1
    hpd_nats: float = 3.0
    sigma_temper: float = 2.0      # sigma_m is the RMS spread of the posterior to the power 1/sigma_temper
    estimate_rule: str = "auto"    # "peak" (mean over the credible peak), "geomedian", "mean", "auto" (core/estimate.py)
    estimate_temper: float = 2.0   # the posterior to the power 1/estimate_temper for geomedian / mean
    active_nats: float = 20.0      # bounds are evaluated where the Gaussian part is within this of its top
    refit: bool = False            # refit the hyperparameters (offline replay: at refit_every samples)
    refit_every: int = 60
    refit_params: str = "scale"    # "scale": one factor on sig_s and sig_e (corr_m kept); "all": the three
    store_dtype: str = "float32"   # the n x candidates whitened regressors ("float64": exact, twice the memory)
    hyper_prior_sd: float = 0.3    # log-normal prior sd around sig_s_db, corr_m, sig_e_db
    # paper preset
    offset_db: float = 50.0
    restarts: int = 5
    rbf_length_deg: float = 0.00276
    rbf_bounds_deg: tuple = (0.001, 0.004)
    white_level: float = 0.33
    refine_step_deg: float = 1e-5
    refine_n: int = 10
    seed: int = 0

    def __post_init__(self):
        for name in ("grid_m", "sig_s_db", "corr_m", "sig_e_db", "p0_sd_db", "hpd_nats", "sigma_temper",
                     "active_nats", "refine_step_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"radio map {name} must be a positive number, got {v!r}")
        if self.view_n < 2 or self.refine_n < 1:
            raise ValueError("view_n must be at least 2 and refine_n at least 1")
        if not 0 <= self.censor_eps < 1:
            raise ValueError("censor_eps must be in [0, 1)")
        if self.n_sd <= 0:
            raise ValueError("n_sd must be positive")
        if self.a_sd < 0:
            raise ValueError("a_sd must be >= 0")
        hyp = tuple(tuple(h) if isinstance(h, (list, tuple)) else (h,) for h in self.hyp)
        object.__setattr__(self, "hyp", hyp)
        if not all(len(h) == 2 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in h) and h[1] > 0
                   for h in hyp):
            raise ValueError(f"hyp must be (pattern amplitude, spread factor > 0) pairs, got {self.hyp!r}")
        w = tuple(self.hyp_w)
        if w and (len(w) != len(hyp) or not all(isinstance(v, (int, float)) and v > 0 for v in w)):
            raise ValueError("hyp_w must give one positive weight per hyp")
        if self.store_dtype not in ("float32", "float64"):
            raise ValueError("store_dtype must be 'float32' or 'float64'")
        if self.estimate_rule not in ESTIMATE_RULES:
            raise ValueError(f"estimate_rule must be one of {', '.join(ESTIMATE_RULES)}, got {self.estimate_rule!r}")
        if not (isinstance(self.estimate_temper, (int, float)) and self.estimate_temper > 0):
            raise ValueError(f"estimate_temper must be a positive number, got {self.estimate_temper!r}")

    def as_dict(self) -> dict:
        d = asdict(self)
        if isinstance(d["pattern"], ElevationPattern):
            d["pattern"] = d["pattern"].as_dict()
        return d


MAP_PRESETS = {"default": {"preset": "default"}, "paper": {"preset": "paper"}}


def map_config(preset: str = "default", overrides: dict | None = None) -> MapConfig:
    if preset not in MAP_PRESETS:
        raise ValueError(f"unknown radio map preset {preset!r} (have {', '.join(MAP_PRESETS)})")
    cfg = dict(MAP_PRESETS[preset])
    if overrides:
        known = {f.name for f in fields(MapConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ValueError(f"unknown radio map option(s): {', '.join(bad)}")
        cfg.update({k: (tuple(v) if isinstance(v, list) else v) for k, v in overrides.items()})
    return MapConfig(**cfg)


def make_radio_map(preset: str = "default", overrides: dict | None = None, field: Field = AFAR_FIELD):
    """A radio map of the preset ("paper" or "default") with any option overridden."""
    cfg = map_config(preset, overrides)
    return PaperRadioMap(cfg, field) if cfg.preset == "paper" else PhysicsRadioMap(cfg, field)


# ---------------------------------------------------------------------------------------------- helpers

def _sample_ok(s: dict) -> bool:
    return bool(s.get("accepted")) and all(math.isfinite(float(s.get(k, math.nan))) for k in ("lat", "lon", "alt_m"))


def _box_grid_enu(box: Box, frame, step_m: float):
    """A regular ENU grid over a box, edges included, with spacing at most step_m (the box's south-west and
    north-east corners in the frame span it)."""
    e0, n0 = frame.to_en(box.lat_min, box.lon_min)
    e1, n1 = frame.to_en(box.lat_max, box.lon_max)
    ne = int(math.ceil((float(e1) - float(e0)) / step_m - 1e-9)) + 1
    nn = int(math.ceil((float(n1) - float(n0)) / step_m - 1e-9)) + 1
    E, N = np.meshgrid(np.linspace(float(e0), float(e1), ne), np.linspace(float(n0), float(n1), nn))
    return E, N


class _Rows:
    """A growable (rows x cols) matrix; rows appended one at a time (capacity grows by a quarter)."""

    def __init__(self, cols: int, cap: int = 64, dtype=np.float64):
        self.a = np.empty((cap, cols), dtype=dtype)
        self.n = 0

    def _grow(self, need):
        if need > self.a.shape[0]:
            new = np.empty((max(need, int(1.25 * self.a.shape[0]) + 32), self.a.shape[1]), dtype=self.a.dtype)
            new[: self.n] = self.a[: self.n]
            self.a = new

    def append(self, row):
        self._grow(self.n + 1)
        self.a[self.n] = row
        self.n += 1

    def set(self, M, spare: int = 64):
        """Replace the contents by the rows of M (capacity for ``spare`` more)."""
        self.a = np.empty((M.shape[0] + spare, M.shape[1]), dtype=self.a.dtype)
        self.a[: M.shape[0]] = M
        self.n = M.shape[0]

    @property
    def v(self):
        return self.a[: self.n]


class _Lower:
    """A growable lower-triangular Cholesky factor."""

    def __init__(self, cap: int = 64):
        self.a = np.zeros((cap, cap))
        self.n = 0

    def append(self, l, d):
        if self.n == self.a.shape[0]:
            m = int(1.25 * self.n) + 32
            new = np.zeros((m, m))
            new[: self.n, : self.n] = self.a[: self.n, : self.n]
            self.a = new
        self.a[self.n, : self.n] = l
        self.a[self.n, self.n] = d
        self.n += 1

    def set(self, L, spare: int = 64):
        m = L.shape[0]
        self.a = np.zeros((m + spare, m + spare))
        self.a[:m, :m] = L
        self.n = m

    @property
    def v(self):
        return self.a[: self.n, : self.n]


# ---------------------------------------------------------------------------------------------- default preset

class PhysicsRadioMap:
    """The default preset: the posterior of the transmitter position under a physical mean and correlated
    shadowing (module docstring). Not thread-safe by itself; see :class:`BackgroundRefit` for the block."""

    preset = "default"

    def __init__(self, config: MapConfig | None = None, field: Field = AFAR_FIELD, *, _hyper=None):
        self.cfg = config or MapConfig()
        self.field = field
        self.frame = field.frame
        self.pattern = ElevationPattern.from_config(self.cfg.pattern)
        self.hyper = dict(sig_s_db=self.cfg.sig_s_db, corr_m=self.cfg.corr_m, sig_e_db=self.cfg.sig_e_db)
        if _hyper:
            self.hyper.update(_hyper)
        E, N = _box_grid_enu(field.rover_box, self.frame, self.cfg.grid_m)
        self.grid_shape = E.shape
        self.cand_e, self.cand_n = E.ravel(), N.ravel()
        self.cand_lat, self.cand_lon = self.frame.to_latlon(self.cand_e, self.cand_n)
        C = self.cand_e.size
        # power-map grids (lat/lon n x n on each box, as the paper's)
        self.views = {}
        for name, box in (("drone", field.drone_box), ("rover", field.rover_box)):
            la, lo = box.grid(self.cfg.view_n)
            ve, vn = self.frame.to_en(la.ravel(), lo.ravel())
            self.views[name] = dict(lat=la, lon=lo, e=np.asarray(ve), n=np.asarray(vn))
        # prior precision and means of (P0, n, a); which are free
        self._free = np.array([True, True, self.cfg.a_sd > 0])
        self._m = np.array([0.0, self.cfg.n0, self.cfg.a0])
        sds = np.array([self.cfg.p0_sd_db, self.cfg.n_sd, self.cfg.a_sd if self.cfg.a_sd > 0 else 1.0])
        self._lam = 1.0 / sds**2
        self._reset_state(C)
        self.samples: list[dict] = []
        self.n_added = 0
        self._cache = None

    # ------------------------------------------------------------------ state
    def _reset_state(self, C):
        self._P = _Rows(3)
        self._y = []
        self._L = _Lower()
        dt = np.dtype(self.cfg.store_dtype)
        self._Ut = _Rows(C, dtype=dt)
        self._Gt = _Rows(C, dtype=dt)
        self._ot = []
        self._yt = []
        self._Wv = {k: _Rows(v["e"].size) for k, v in self.views.items()}
        self._w2 = {k: np.zeros(v["e"].size) for k, v in self.views.items()}
        z = np.zeros(C)
        self._st = dict(oo=0.0, yo=0.0, yy=0.0, ou=z.copy(), og=z.copy(), uu=z.copy(), ug=z.copy(), gg=z.copy(),
                        yu=z.copy(), yg=z.copy())
        # bounds (censored: sign +1, upper bound; saturated: sign -1, lower bound)
        self._B = _Rows(3)
        self._Bv = []
        self._Bs = []
        self._Bu = _Rows(C, dtype=dt)
        self._Bg = _Rows(C, dtype=dt)
        self._Bw = np.zeros(0)

    @property
    def n_measured(self) -> int:
        return self._L.n

    @property
    def n_bounds(self) -> int:
        return self._B.n

    def _kern(self, pa, pb):
        h = self.hyper
        pa = np.atleast_2d(pa)
        pb = np.atleast_2d(pb)
        d = np.sqrt(np.maximum(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1), 0.0))
        return h["sig_s_db"] ** 2 * np.exp(-d / h["corr_m"])

    def _enu(self, s):
        e, n = self.frame.to_en(float(s["lat"]), float(s["lon"]))
        return np.array([float(e), float(n), float(s["alt_m"])])

    def add_sample(self, s: dict) -> bool:
        """Take one sample (any dict from the filter); returns True if it changed the posterior."""
        if not _sample_ok(s):
            return False
        kind = s.get("kind", "measured")
        if kind in ("censored", "saturated"):
            bound = float(s.get("bound_db", math.nan))
            if not math.isfinite(bound):
                return False
            self._add_bound(self._enu(s), bound, +1.0 if kind == "censored" else -1.0)
        else:
            y = float(s["power_db"])
            if not math.isfinite(y):
                return False
            self._add_measured(self._enu(s), y)
        self.samples.append(dict(s))
        self.n_added += 1
        self._cache = None
        return True

    def _add_measured(self, p, y):
        h = self.hyper
        n = self._L.n
        u, g = features(self.cand_e, self.cand_n, [p[0]], [p[1]], [p[2]], self.pattern, self.cfg.tx_h_m)
        u, g = u[:, 0], g[:, 0]
        kpp = h["sig_s_db"] ** 2 + h["sig_e_db"] ** 2
        if n:
            k = self._kern(self._P.v, p[None])[:, 0]
            l = sla.solve_triangular(self._L.v, k, lower=True, check_finite=False)
            d2 = kpp - l @ l
            d = math.sqrt(max(d2, 1e-9 * kpp))
            ls = l.astype(self._Ut.a.dtype)          # a gemv in the storage precision
            ut = (u - ls @ self._Ut.v) / d
            gt = (g - ls @ self._Gt.v) / d
            ot = (1.0 - l @ np.asarray(self._ot)) / d
            yt = (y - l @ np.asarray(self._yt)) / d
        else:
            l = np.zeros(0)
            d = math.sqrt(kpp)
            ut, gt, ot, yt = u / d, g / d, 1.0 / d, y / d
        for name, v in self.views.items():
            kv = self._kern(np.c_[v["e"], v["n"], np.full(v["e"].size, p[2])], p[None])[:, 0]
            wv = (kv - l @ self._Wv[name].v) / d if n else kv / d
            self._Wv[name].append(wv)
            self._w2[name] += wv * wv
        self._L.append(l, d)
        self._P.append(p)
        self._y.append(y)
        self._Ut.append(ut)
        self._Gt.append(gt)
        ut = self._Ut.a[self._Ut.n - 1].astype(np.float64)    # the statistics from the values as stored
        gt = self._Gt.a[self._Gt.n - 1].astype(np.float64)
        self._ot.append(ot)
        self._yt.append(yt)
        st = self._st
        st["oo"] += ot * ot
        st["yo"] += yt * ot
        st["yy"] += yt * yt
        st["ou"] += ot * ut
        st["og"] += ot * gt
        st["uu"] += ut * ut
        st["ug"] += ut * gt
        st["gg"] += gt * gt
        st["yu"] += yt * ut
        st["yg"] += yt * gt

    def _add_bound(self, p, bound, sign):
        u, g = features(self.cand_e, self.cand_n, [p[0]], [p[1]], [p[2]], self.pattern, self.cfg.tx_h_m)
        self._B.append(p)
        self._Bv.append(bound)
        self._Bs.append(sign)
        self._Bu.append(u[:, 0])
        self._Bg.append(g[:, 0])
        B = self._B.v
        R = np.exp(-np.sqrt(np.maximum(((B[:, None, :] - B[None, :, :]) ** 2).sum(-1), 0.0)) / self.hyper["corr_m"])
        self._Bw = 1.0 / R.sum(1)

    # ------------------------------------------------------------------ posterior
    def _normal_equations(self):
        """Per candidate: S = X^T K^-1 X (C x 3 x 3) and X^T K^-1 y (C x 3), from the running sums."""
        st = self._st
        C = self.cand_e.size
        S = np.empty((C, 3, 3))
        S[:, 0, 0] = st["oo"]
        S[:, 0, 1] = S[:, 1, 0] = st["ou"]
        S[:, 0, 2] = S[:, 2, 0] = st["og"]
        S[:, 1, 1] = st["uu"]
        S[:, 1, 2] = S[:, 2, 1] = st["ug"]
        S[:, 2, 2] = st["gg"]
        bx = np.empty((C, 3))
        bx[:, 0] = st["yo"]
        bx[:, 1] = st["yu"]
        bx[:, 2] = st["yg"]
        return S, bx

    def _linear_posterior(self, mvec=None, normal=None, scale: float = 1.0):
        """Per candidate: Gaussian-part log marginal likelihood, posterior mean and variances of (P0, n, a), for
        the prior means mvec (default the configured ones) and the shadowing and white spreads both multiplied
        by ``scale`` (K -> scale^2 K: every whitened sum is divided by scale^2 and log det K grows by
        2 n log scale, so a scale costs no new factorisation); ``normal``: :meth:`_normal_equations` if known."""
        st = self._st
        C = self.cand_e.size
        mvec = self._m if mvec is None else np.asarray(mvec, float)
        q = 1.0 / (scale * scale)
        free = np.flatnonzero(self._free)
        beta = np.tile(mvec, (C, 1))
        cov = np.zeros((C, 3, 3))
        if free.size == 2 and free[0] == 0 and free[1] == 1:
            # (P0, n) free, the pattern amplitude fixed (the default): 2 x 2 in closed form from the sums
            # (no C x 3 x 3 arrays). r = y - X m; b = X^T K^-1 r; rr = r^T K^-1 r
            m1, m2 = float(mvec[1]), float(mvec[2])
            b1 = q * (st["yo"] - st["ou"] * m1 - st["og"] * m2)
            b2 = q * (st["yu"] - st["uu"] * m1 - st["ug"] * m2)
            rr = q * (st["yy"] - 2.0 * (st["yu"] * m1 + st["yg"] * m2)
                      + st["uu"] * m1 * m1 + 2.0 * st["ug"] * m1 * m2 + st["gg"] * m2 * m2)
            a = q * st["oo"] + self._lam[0]
            bb = q * st["ou"]
            c = q * st["uu"] + self._lam[1]
            l11 = math.sqrt(a)
            l21 = bb / l11
            l22 = np.sqrt(c - l21 * l21)
            z1 = b1 / l11
            z2 = (b2 - l21 * z1) / l22
            ll = -0.5 * (rr - z1 * z1 - z2 * z2) - math.log(l11) - np.log(l22)
            det = a * c - bb * bb
            cov[:, 0, 0], cov[:, 1, 1] = c / det, a / det
            cov[:, 0, 1] = cov[:, 1, 0] = -bb / det
            beta[:, 0] += (c * b1 - bb * b2) / det
            beta[:, 1] += (a * b2 - bb * b1) / det
        else:
            S, bx = self._normal_equations() if normal is None else normal
            b = q * (bx - S @ mvec)
            rr = q * (st["yy"] - 2.0 * (bx @ mvec) + ((S @ mvec) * mvec).sum(1))
            A = q * S[:, free][:, :, free] + np.diag(self._lam[free])
            bf = b[:, free]
            Lc = np.linalg.cholesky(A)
            z = np.linalg.solve(Lc, bf[..., None])[..., 0]
            ll = -0.5 * (rr - (z * z).sum(1)) - np.log(np.diagonal(Lc, axis1=1, axis2=2)).sum(1)
            Ainv = np.linalg.inv(A)
            beta[:, free] += (Ainv @ bf[..., None])[..., 0]
            cov[np.ix_(np.arange(C), free, free)] = Ainv
        if scale != 1.0:
            ll = ll - self._L.n * math.log(scale)
        var = np.diagonal(cov, axis1=1, axis2=2)
        # truncated priors: log P(coefficient within its limits | data, c)
        for j, lim in ((1, self.cfg.n_lim), (2, self.cfg.a_lim)):
            if not self._free[j] or lim is None:
                continue
            sd = np.sqrt(var[:, j])
            p = ndtr((lim[1] - beta[:, j]) / sd) - ndtr((lim[0] - beta[:, j]) / sd)
            ll = ll + np.log(np.maximum(p, 1e-300))
        return ll, beta, cov

    def _bound_terms(self, beta, idx, scale: float = 1.0):
        """Sum over bounded samples of the weighted probit log-likelihood, for candidates idx (the spreads
        multiplied by ``scale``)."""
        if self._B.n == 0:
            return np.zeros(idx.size)
        U = self._Bu.v[:, idx]
        G = self._Bg.v[:, idx]
        mu = beta[idx, 0][None, :] + beta[idx, 1][None, :] * U + beta[idx, 2][None, :] * G
        s = scale * math.hypot(self.hyper["sig_s_db"], self.hyper["sig_e_db"])
        sign = np.asarray(self._Bs)[:, None]
        zz = sign * (np.asarray(self._Bv)[:, None] - mu) / s
        eps = self.cfg.censor_eps
        if eps > 0:      # log((1 - eps) Phi(z) + eps): bounded below by log(eps), no underflow to fear
            lz = np.log(ndtr(zz) * (1.0 - eps) + eps)
        else:
            lz = log_ndtr(zz)
        return self._Bw @ lz

    def log_posterior(self):
        """(log posterior over the candidates up to a constant, posterior coefficients (C x 3))."""
        if self._cache is not None:
            return self._cache
        C = self.cand_e.size
        if self._L.n == 0:
            ll = np.zeros(C)
            beta = np.tile(self._m, (C, 1))
            self._cov = np.zeros((C, 3, 3))
            self._cov[:, 0, 0] = self.cfg.p0_sd_db ** 2
            self._cov[:, 1, 1] = self.cfg.n_sd ** 2
            self._cov[:, 2, 2] = self.cfg.a_sd ** 2
            self._cache = (ll, beta)
            return self._cache
        # hypotheses (pattern amplitude, spread factor), mixed per candidate with their prior weights
        pairs = self.cfg.hyp or ((float(self._m[2]), 1.0),)
        w = np.asarray(self.cfg.hyp_w or [1.0] * len(pairs), float)
        hyps = [(float(a), float(k), math.log(x)) for (a, k), x in zip(pairs, w / w.sum())]
        normal = self._normal_equations() if not (self._free[0] and self._free[1] and not self._free[2]) else None
        best = tot = None
        for h, (a, k, lw) in enumerate(hyps):
            mvec = self._m.copy()
            mvec[2] = a
            ll, beta, cov = self._hyp_posterior(mvec, normal, k)
            ll += lw
            if best is None:
                best, tot = [ll, beta, cov, (a, k)], ll.copy()
                if len(hyps) > 1:
                    self._hyp_best = np.zeros(C, np.intp)
            else:
                tot = np.logaddexp(tot, ll)
                take = np.flatnonzero(ll > best[0])   # the coefficients of each candidate's most probable one
                best[0][take] = ll[take]
                best[1][take] = beta[take]
                best[2][take] = cov[take]
                self._hyp_best[take] = h
        if len(hyps) == 1:
            self._hyp_best = None
        self._hyps = hyps
        ll, beta, self._cov = tot, best[1], best[2]
        self._cache = (ll, beta)
        return self._cache

    def spread_scale(self) -> float:
        """The spread factor of the most probable candidate's hypothesis (``hyp``): the kriged power maps'
        variances scale with it (their means do not: the kriging weights ignore a common factor on K)."""
        if self._L.n == 0:
            return 1.0
        ll, _ = self.log_posterior()
        if self._hyp_best is None:
            return self._hyps[0][1]
        return self._hyps[int(self._hyp_best[int(np.argmax(ll))])][1]

    def _hyp_posterior(self, mvec, normal=None, scale: float = 1.0):
        """log_posterior's work for one hypothesis (prior means, spread scale): the Gaussian part and the
        bounds."""
        C = self.cand_e.size
        llg, beta, cov = self._linear_posterior(mvec, normal, scale)
        ll = llg.copy()
        if self._B.n:
            top = llg.max()
            idx = np.flatnonzero(llg >= top - self.cfg.active_nats)
            lb = self._bound_terms(beta, idx, scale)
            ll[idx] = llg[idx] + lb
            if (ll[idx].max() < top - self.cfg.active_nats + 10.0) and idx.size < C:
                idx = np.arange(C)
                ll = llg + self._bound_terms(beta, idx, scale)
        return ll, beta, cov

    def posterior(self) -> np.ndarray:
        """Posterior probabilities of the candidate positions (sum 1), shaped like the candidate grid."""
        ll, _ = self.log_posterior()
        w = np.exp(ll - ll.max())
        return (w / w.sum()).reshape(self.grid_shape)

    def estimate(self) -> dict:
        """The rover estimate: lat, lon, sigma_m, expected_error_m (and e_m, n_m, the MAP, the posterior
        coefficients). The point is ``estimate_rule`` (core/estimate.py); ``sigma_m`` is the RMS distance from
        it, and ``expected_error_m`` the mean distance, under the posterior tempered by ``sigma_temper``."""
        ll, beta = self.log_posterior()
        cfg = self.cfg
        e, n = _est.point_estimate(cfg.estimate_rule, ll, self.cand_e, self.cand_n, hpd_nats=cfg.hpd_nats,
                                   temper=cfg.estimate_temper, outside=self.outside_drone_box())
        # sigma_m from the tempered posterior: the model is not the world (the pattern, blockage, the
        # exponent's prior), and the exact posterior is then overconfident exactly where it is wrong (a false
        # peak); to the power 1/2 it is calibrated on the twin (afar_bench closed-loop, 100 missions: error >
        # 2 sigma_m in 1 % / 4 % at 180 / 600 s instead of 7 % / 30 %; > sigma_m in 19 % / 37 %, a 2-D
        # Gaussian's 37 %), and it stays conservative on the real flights
        wtemp = _est.weights(ll, cfg.sigma_temper)
        exp_err, sig = _est.expected_error(wtemp, self.cand_e, self.cand_n, e, n)
        k = int(np.argmax(ll))
        lat, lon = self.frame.to_latlon(e, n)
        return {"lat": float(lat), "lon": float(lon), "sigma_m": sig, "expected_error_m": exp_err,
                "e_m": e, "n_m": n, "rule": cfg.estimate_rule,
                "map_lat": float(self.cand_lat[k]), "map_lon": float(self.cand_lon[k]),
                "p0_db": float(beta[k, 0]), "exponent": float(beta[k, 1]), "pattern_amp": float(beta[k, 2]),
                "exponent_sd": float(math.sqrt(max(self._cov[k, 1, 1], 0.0))),
                "n_measured": self._L.n, "n_bounds": self._B.n, "preset": self.preset}

    def outside_drone_box(self) -> np.ndarray:
        """True for the candidates outside the drone box (cached: the grid does not change)."""
        if getattr(self, "_outside", None) is None:
            self._outside = ~np.asarray(self.field.drone_box.contains(self.cand_lat, self.cand_lon), bool)
        return self._outside

    def particles(self, k: int = 200, temper: float = 1.0):
        """k candidates drawn from the posterior by systematic resampling (deterministic: strata midpoints), so
        that a broad posterior gives spread particles and a sharp one repeats its mode: dict of e, n, weight
        (multiplicity / k), beta (m x 3), cov (m x 3 x 3), index, for the m distinct candidates drawn.
        ``temper`` > 1 draws from the posterior to the power 1/temper (broader: alternatives the data have not
        quite ruled out keep some particles)."""
        ll, beta = self.log_posterior()
        w = np.exp((ll - ll.max()) / max(float(temper), 1e-9))
        cdf = np.cumsum(w)
        cdf /= cdf[-1]
        picks = np.searchsorted(cdf, (np.arange(k) + 0.5) / k)
        idx, mult = np.unique(np.minimum(picks, ll.size - 1), return_counts=True)
        return {"e": self.cand_e[idx], "n": self.cand_n[idx], "w": mult / mult.sum(), "beta": beta[idx],
                "cov": self._cov[idx], "idx": idx}

    def _whitened_residual(self, c, beta_c):
        yt = np.asarray(self._yt)
        ot = np.asarray(self._ot)
        return yt - beta_c[0] * ot - beta_c[1] * self._Ut.v[:, c] - beta_c[2] * self._Gt.v[:, c]

    def predict(self, view: str = "drone", alt_m: float | None = None):
        """Power map (mu, sigma) on the n x n lat/lon grid of a box ("drone" or "rover"): the physical mean at
        the most probable transmitter plus the shadowing kriged from the samples. With no measured sample,
        mu is NaN and sigma the prior spread."""
        v = self.views[view]
        shape = v["lat"].shape
        h = self.hyper
        if self._L.n == 0:
            return np.full(shape, np.nan), np.full(shape, math.hypot(h["sig_s_db"], h["sig_e_db"]))
        ll, beta = self.log_posterior()
        c = int(np.argmax(ll))
        alt = float(np.median(self._P.v[:, 2])) if alt_m is None else float(alt_m)
        u, g = features([self.cand_e[c]], [self.cand_n[c]], v["e"], v["n"], np.full(v["e"].size, alt),
                        self.pattern, self.cfg.tx_h_m)
        mean = beta[c, 0] + beta[c, 1] * u[0] + beta[c, 2] * g[0]
        rt = self._whitened_residual(c, beta[c])
        mu = mean + self._Wv[view].v.T @ rt
        var = self.spread_scale() ** 2 * (np.maximum(h["sig_s_db"] ** 2 - self._w2[view], 0.0) + h["sig_e_db"] ** 2)
        return mu.reshape(shape), np.sqrt(var).reshape(shape)

    def predict_particles(self, pe, pn, alt_m, parts):
        """Predicted sample power at points (pe, pn) for each particle: (k x T) means and the (T,) predictive
        variance (shadowing not yet explained by the samples + white). Used by the planner."""
        pe = np.asarray(pe, float)
        pn = np.asarray(pn, float)
        h = self.hyper
        u, g = features(parts["e"], parts["n"], pe, pn, np.full(pe.size, alt_m), self.pattern, self.cfg.tx_h_m)
        b = parts["beta"]
        mean = b[:, :1] + b[:, 1:2] * u + b[:, 2:3] * g
        if self._L.n == 0:
            return mean, np.full(pe.size, h["sig_s_db"] ** 2 + h["sig_e_db"] ** 2)
        P = self._P.v
        kx = self._kern(np.c_[pe, pn, np.full(pe.size, alt_m)], P)            # T x n
        W = sla.solve_triangular(self._L.v, kx.T, lower=True, check_finite=False)   # n x T
        Rt = (np.asarray(self._yt)[:, None] - np.asarray(self._ot)[:, None] * b[:, 0][None, :]
              - self._Ut.v[:, parts["idx"]] * b[:, 1][None, :] - self._Gt.v[:, parts["idx"]] * b[:, 2][None, :])
        mean = mean + (W.T @ Rt).T
        var = self.spread_scale() ** 2 * (np.maximum(h["sig_s_db"] ** 2 - (W * W).sum(0), 0.0) + h["sig_e_db"] ** 2)
        return mean, var

    def predict_particles_view(self, view, alt_m, parts, nodes=None):
        """As :meth:`predict_particles` on the nodes of a view grid ("drone"), using the kriging weights the map
        keeps up to date (O(n x nodes x particles), no solve). Returns (k x T) means, (k x T) variances of each
        particle's prediction (its coefficients' uncertainty included) and the (T,) shadowing + white
        variance. ``nodes``: only these (flat) node indices."""
        v = self.views[view]
        h = self.hyper
        nodes = np.arange(v["e"].size) if nodes is None else np.asarray(nodes)
        ve, vn = v["e"][nodes], v["n"][nodes]
        u, g = features(parts["e"], parts["n"], ve, vn, np.full(ve.size, alt_m), self.pattern, self.cfg.tx_h_m)
        b = parts["beta"]
        mean = b[:, :1] + b[:, 1:2] * u + b[:, 2:3] * g
        cov = parts["cov"]
        # phi^T Sigma phi with phi = (1, u, g)
        coef_var = (cov[:, 0, 0][:, None] + cov[:, 1, 1][:, None] * u * u + cov[:, 2, 2][:, None] * g * g
                    + 2 * cov[:, 0, 1][:, None] * u + 2 * cov[:, 0, 2][:, None] * g + 2 * cov[:, 1, 2][:, None] * u * g)
        if self._L.n == 0:
            return mean, np.maximum(coef_var, 0.0), np.full(ve.size, h["sig_s_db"] ** 2 + h["sig_e_db"] ** 2)
        idx = parts["idx"]
        Rt = (np.asarray(self._yt)[:, None] - np.asarray(self._ot)[:, None] * b[:, 0][None, :]
              - self._Ut.v[:, idx] * b[:, 1][None, :] - self._Gt.v[:, idx] * b[:, 2][None, :])
        mean = mean + Rt.T @ self._Wv[view].v[:, nodes]
        var = self.spread_scale() ** 2 * (np.maximum(h["sig_s_db"] ** 2 - self._w2[view][nodes], 0.0)
                                          + h["sig_e_db"] ** 2)
        return mean, np.maximum(coef_var, 0.0), var

    # ------------------------------------------------------------------ hyperparameters
    def hyper_data(self):
        """What a hyperparameter fit needs, copied (safe to use from another thread)."""
        if self._L.n < 10:
            return None
        ll, beta = self.log_posterior()
        c = int(np.argmax(ll))
        P = self._P.v.copy()
        u, g = features([self.cand_e[c]], [self.cand_n[c]], P[:, 0], P[:, 1], P[:, 2], self.pattern,
                        self.cfg.tx_h_m)
        h = self._hyps[int(self._hyp_best[c])] if self._hyp_best is not None else self._hyps[0]
        return dict(P=P, y=np.asarray(self._y, float).copy(), u=u[0], g=g[0], n_added=self.n_added,
                    amp=float(h[0]), scale=float(h[1]))

    def fit_hyper(self, data) -> dict:
        """Type-II maximum likelihood of (sig_s, corr_m, sig_e) at the current estimate, with a log-normal
        prior around the configured values, warm-started at the current ones (L-BFGS-B, a few dozen Cholesky
        factorisations of n x n)."""
        if data is None:
            return dict(self.hyper)
        cfg = self.cfg
        P, y = data["P"], data["y"]
        X = np.c_[np.ones(y.size), data["u"], data["g"]]
        free = np.flatnonzero(self._free)
        # in the MAP candidate's world (hyp): its pattern amplitude, and its spreads (the configured ones times
        # its factor k); the fitted spreads are stored divided by k, so every world keeps its own ratio
        mvec = self._m.copy()
        mvec[2] = data.get("amp", mvec[2])
        kw = float(data.get("scale", 1.0))
        r0 = y - X @ mvec
        Xf = X[:, free]
        lam = np.diag(self._lam[free])
        D = np.sqrt(np.maximum(((P[:, None, :] - P[None, :, :]) ** 2).sum(-1), 0.0))
        prior_mu = np.log([cfg.sig_s_db * kw, cfg.corr_m, cfg.sig_e_db * kw])
        eye = np.eye(y.size)

        def nll(th):
            s, l, e = np.exp(th)
            K = s * s * np.exp(-D / l) + e * e * eye
            try:
                L = np.linalg.cholesky(K)
            except np.linalg.LinAlgError:
                return 1e12
            Xt = sla.solve_triangular(L, Xf, lower=True, check_finite=False)
            rt = sla.solve_triangular(L, r0, lower=True, check_finite=False)
            A = Xt.T @ Xt + lam
            bb = Xt.T @ rt
            La = np.linalg.cholesky(A)
            z = sla.solve_triangular(La, bb, lower=True)
            val = 0.5 * (rt @ rt - z @ z) + np.log(np.diag(L)).sum() + np.log(np.diag(La)).sum()
            return val + 0.5 * np.sum(((th - prior_mu) / cfg.hyper_prior_sd) ** 2)

        cur = np.log([self.hyper["sig_s_db"] * kw, self.hyper["corr_m"], self.hyper["sig_e_db"] * kw])
        bounds = [(math.log(0.3), math.log(20.0)), (math.log(2.0), math.log(400.0)), (math.log(0.1), math.log(15.0))]
        if cfg.refit_params == "scale":
            # one log-scale k on both spreads: th = prior_mu + (k, 0, k)
            def nll_k(k):
                return nll(prior_mu + np.array([k[0], 0.0, k[0]]))
            k0 = [float(cur[0] - prior_mu[0])]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = sopt.minimize(nll_k, k0, method="L-BFGS-B", bounds=[(-2.0, 2.0)], options=dict(maxiter=30))
            th = prior_mu + np.array([res.x[0], 0.0, res.x[0]])
        elif cfg.refit_params == "all":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = sopt.minimize(nll, cur, method="L-BFGS-B", bounds=bounds, options=dict(maxiter=30))
            th = res.x
        else:
            raise ValueError(f"refit_params must be 'scale' or 'all', got {cfg.refit_params!r}")
        s, l, e = np.exp(th)
        return dict(sig_s_db=float(s / kw), corr_m=float(l), sig_e_db=float(e / kw))

    def rebuilt(self, hyper: dict, samples=None) -> "PhysicsRadioMap":
        """A new map with these hyperparameters holding the same samples (batch build)."""
        new = PhysicsRadioMap(self.cfg, self.field, _hyper=hyper)
        new._batch_add(self.samples if samples is None else samples)
        return new

    def _batch_add(self, samples):
        """Add many samples at once: one Cholesky and one triangular solve instead of n updates."""
        used, meas, bounded = [], [], []
        for s in samples:
            if not _sample_ok(s):
                continue
            if s.get("kind", "measured") in ("censored", "saturated"):
                if math.isfinite(float(s.get("bound_db", math.nan))):
                    bounded.append(s)
                    used.append(s)
            elif math.isfinite(float(s["power_db"])):
                meas.append(s)
                used.append(s)
        if meas:
            P = np.array([self._enu(s) for s in meas])
            y = np.array([float(s["power_db"]) for s in meas])
            h = self.hyper
            K = self._kern(P, P) + h["sig_e_db"] ** 2 * np.eye(y.size)
            L = np.linalg.cholesky(K)
            m = y.size
            ot = sla.solve_triangular(L, np.ones(m), lower=True, check_finite=False)
            yt = sla.solve_triangular(L, y, lower=True, check_finite=False)
            self._L.set(L)
            self._P.set(P)
            self._ot, self._yt, self._y = list(ot), list(yt), list(y)
            C = self.cand_e.size
            dt = self._Ut.a.dtype
            Ut = np.empty((m + 64, C), dt)
            Gt = np.empty((m + 64, C), dt)
            st = self._st
            st["oo"], st["yo"], st["yy"] = float(ot @ ot), float(yt @ ot), float(yt @ yt)
            for a in range(0, C, 2048):                 # candidates in chunks: small transients
                b = min(C, a + 2048)
                u, g = features(self.cand_e[a:b], self.cand_n[a:b], P[:, 0], P[:, 1], P[:, 2], self.pattern,
                                self.cfg.tx_h_m)
                Z = sla.solve_triangular(L, np.concatenate([u.T, g.T], axis=1), lower=True, check_finite=False)
                Ut[:m, a:b] = Z[:, : b - a]
                Gt[:m, a:b] = Z[:, b - a:]
                U = Ut[:m, a:b].astype(np.float64)       # statistics from the stored values
                G = Gt[:m, a:b].astype(np.float64)
                st["ou"][a:b], st["og"][a:b] = ot @ U, ot @ G
                st["uu"][a:b], st["gg"][a:b] = np.einsum("ij,ij->j", U, U), np.einsum("ij,ij->j", G, G)
                st["ug"][a:b] = np.einsum("ij,ij->j", U, G)
                st["yu"][a:b], st["yg"][a:b] = yt @ U, yt @ G
            self._Ut.a, self._Ut.n = Ut, m
            self._Gt.a, self._Gt.n = Gt, m
            for name, v in self.views.items():
                W = sla.solve_triangular(L, self._kern_alt(P, v), lower=True, check_finite=False)
                self._Wv[name].set(W)
                self._w2[name] = (W * W).sum(0)
        for s in bounded:
            self._add_bound(self._enu(s), float(s["bound_db"]), +1.0 if s["kind"] == "censored" else -1.0)
        self.samples = [dict(s) for s in used]
        self.n_added = len(self.samples)
        self._cache = None

    def _kern_alt(self, P, v):
        """Kernel between samples P (n x 3) and view points at each sample's own altitude (n x T)."""
        h = self.hyper
        d = np.hypot(P[:, 0:1] - v["e"][None, :], P[:, 1:2] - v["n"][None, :])
        return h["sig_s_db"] ** 2 * np.exp(-d / h["corr_m"])

    def refit_hyper(self) -> "PhysicsRadioMap":
        """Refit the hyperparameters and return the rebuilt map (synchronous; the block uses
        :class:`BackgroundRefit`)."""
        hyper = self.fit_hyper(self.hyper_data())
        return self.rebuilt(hyper)

    def status(self) -> dict:
        return {"preset": self.preset, "n_measured": self._L.n, "n_bounds": self._B.n,
                "candidates": int(self.cand_e.size), "grid_m": self.cfg.grid_m, **self.hyper}


class BackgroundRefit:
    """Runs the hyperparameter refit of a :class:`PhysicsRadioMap` in a thread without blocking updates.

    ``holder`` is any object with a ``map`` attribute and a ``lock``; :meth:`start` snapshots the samples,
    fits and rebuilds in the thread, then (under the lock, briefly) replays onto the new map the samples that
    arrived meanwhile and swaps it in."""

    def __init__(self, holder):
        self.holder = holder
        self._thread = None
        self.n_done = 0
        self.last_error = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> bool:
        if self.running:
            return False
        with self.holder.lock:
            m = self.holder.map
            if not isinstance(m, PhysicsRadioMap):
                return False
            data = m.hyper_data()
            samples = list(m.samples)
        self._thread = threading.Thread(target=self._run, args=(m, data, samples), daemon=True,
                                        name="afar-map-refit")
        self._thread.start()
        return True

    def _run(self, m, data, samples):
        try:
            hyper = m.fit_hyper(data)
            new = m.rebuilt(hyper, samples)
            with self.holder.lock:
                cur = self.holder.map
                for s in cur.samples[len(samples):]:
                    new.add_sample(s)
                self.holder.map = new
            self.n_done += 1
        except Exception as exc:  # keep the last good map
            self.last_error = repr(exc)

    def join(self, timeout=None):
        if self._thread is not None:
            self._thread.join(timeout)


# ---------------------------------------------------------------------------------------------- paper preset

class PaperRadioMap:
    """The published GP (module docstring), with scikit-learn, refitted at every accepted sample."""

    preset = "paper"

    def __init__(self, config: MapConfig | None = None, field: Field = AFAR_FIELD):
        from sklearn.gaussian_process import GaussianProcessRegressor  # noqa: F401  (import cost paid once)
        self.cfg = config or map_config("paper")
        self.field = field
        self.frame = field.frame
        self.views = {}
        for name, box in (("drone", field.drone_box), ("rover", field.rover_box)):
            la, lo = box.grid(self.cfg.view_n)
            self.views[name] = dict(lat=la, lon=lo)
        self.X = []
        self.y = []
        self.samples: list[dict] = []
        self.gp = None
        self.n_added = 0
        self._pred = {}
        self._rng = np.random.RandomState(self.cfg.seed)

    @property
    def n_measured(self) -> int:
        return len(self.y)

    def kernel(self):
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel as C, WhiteKernel
        c = self.cfg
        return C(1.0) * RBF(c.rbf_length_deg, tuple(c.rbf_bounds_deg)) + WhiteKernel(c.white_level)

    def add_sample(self, s: dict) -> bool:
        if not _sample_ok(s) or s.get("kind", "measured") not in ("measured", None) \
                or not math.isfinite(float(s.get("power_db", math.nan))):
            return False
        self.X.append((float(s["lat"]), float(s["lon"])))
        self.y.append(float(s["power_db"]) + self.cfg.offset_db)
        self.samples.append(dict(s))
        self.n_added += 1
        self.refit()
        return True

    def refit(self):
        from sklearn.gaussian_process import GaussianProcessRegressor
        self._pred = {}
        if not self.y:
            self.gp = None
            return
        gp = GaussianProcessRegressor(kernel=self.kernel(), normalize_y=False,
                                      n_restarts_optimizer=self.cfg.restarts,
                                      random_state=self._rng.randint(2**31 - 1))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # ConvergenceWarning at bounds, as the team would have seen
            gp.fit(np.array(self.X), np.array(self.y))
        self.gp = gp

    def _predict_ll(self, lat, lon):
        if self.gp is None:
            return np.full(lat.shape, -self.cfg.offset_db), np.full(lat.shape, 1.0)
        mu, sd = self.gp.predict(np.c_[lat.ravel(), lon.ravel()], return_std=True)
        return (mu - self.cfg.offset_db).reshape(lat.shape), sd.reshape(lat.shape)

    def predict(self, view: str = "drone", alt_m=None):
        if view not in self._pred:
            v = self.views[view]
            self._pred[view] = self._predict_ll(v["lat"], v["lon"])
        return self._pred[view]

    def estimate(self) -> dict:
        """argmax of mu - 2 sigma over the rover grid, refined on a 10 x 10 grid of 1e-5 degrees around it.
        With no accepted sample: the rover box centre, with the box's spread as sigma_m."""
        box = self.field.rover_box
        if self.gp is None:
            lat, lon = box.centre
            w, h = box.size_m()
            return {"lat": lat, "lon": lon, "sigma_m": float(math.sqrt((w * w + h * h) / 12.0)),
                    "n_measured": 0, "preset": self.preset}
        mu, sd = self.predict("rover")
        v = self.views["rover"]
        k = np.unravel_index(np.argmax(mu - 2.0 * sd), mu.shape)
        lat0, lon0 = v["lat"][k], v["lon"][k]
        off = (np.arange(self.cfg.refine_n) - 0.5 * (self.cfg.refine_n - 1)) * self.cfg.refine_step_deg
        la, lo = np.meshgrid(lat0 + off, lon0 + off, indexing="ij")
        mu2, sd2 = self._predict_ll(la, lo)
        j = np.unravel_index(np.argmax(mu2 - 2.0 * sd2), mu2.shape)
        lat, lon = float(la[j]), float(lo[j])
        # sigma_m: the spread of the region whose upper bound mu + 2 sd reaches the estimate's lower bound
        best_lcb = float((mu2 - 2.0 * sd2)[j])
        reach = (mu + 2.0 * sd) >= best_lcb
        e, n = self.frame.to_en(v["lat"][reach], v["lon"][reach])
        e0, n0 = self.frame.to_en(lat, lon)
        sig = float(np.sqrt(np.mean((np.asarray(e) - e0) ** 2 + (np.asarray(n) - n0) ** 2))) if reach.any() else 0.0
        return {"lat": lat, "lon": lon, "sigma_m": max(sig, 1.0), "n_measured": len(self.y), "preset": self.preset,
                "kernel": str(self.gp.kernel_)}

    def status(self) -> dict:
        return {"preset": self.preset, "n_measured": len(self.y),
                "kernel": None if self.gp is None else str(self.gp.kernel_)}

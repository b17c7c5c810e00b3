"""Point estimates and their expected error from a posterior over candidate positions (pure numpy).

The radio map's posterior is a weight per candidate transmitter position (ENU metres). What single point to
report depends on the loss: the AFAR score is the distance error, whose Bayes estimate is the *geometric
median* of the posterior (the minimiser of E[|x - c|]), not its mode (a bet on one peak) nor its mean (pulled
between two far modes into a place neither supports). Which rule, and on which tempering of the posterior,
is chosen on the twin's tuning seeds (README, "The presets").

- :func:`weights`: posterior weights from log-posterior values, tempered (``temper`` > 1 flattens).
- :func:`peak_mean`: the weighted mean over the credible peak (candidates within ``hpd_nats`` of the top).
- :func:`geometric_median`: Weiszfeld's iteration on the weighted candidates.
- :func:`expected_error`: E[distance] from a point under a posterior, and the RMS distance (``sigma_m``).
- :func:`point_estimate`: one of the rules by name (``auto``: the geomedian only while most of the posterior
  lies outside the drone box, else the peak).
"""
from __future__ import annotations

import math

import numpy as np

RULES = ("peak", "geomedian", "mean", "auto")


def weights(ll, temper: float = 1.0) -> np.ndarray:
    """Normalised weights exp((ll - max) / temper) of log-posterior values ``ll`` (any shape, flattened)."""
    ll = np.asarray(ll, float).ravel()
    if ll.size == 0 or not np.isfinite(ll).any():
        raise ValueError("a posterior needs at least one finite log-weight")
    t = float(temper)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"temper must be a positive number, got {temper!r}")
    w = np.exp((np.where(np.isfinite(ll), ll, -np.inf) - np.nanmax(ll)) / t)
    return w / w.sum()


def peak_mean(ll, e, n, hpd_nats: float = 3.0) -> tuple[float, float]:
    """The posterior mean over the candidates within ``hpd_nats`` of the most probable one."""
    ll = np.asarray(ll, float).ravel()
    w = weights(ll) * (ll >= np.nanmax(ll) - hpd_nats)
    w /= w.sum()
    return float(w @ e), float(w @ n)


def geometric_median(w, e, n, start=None, iters: int = 60, tol_m: float = 0.05, support: float = 1e-7):
    """argmin_c sum_k w_k |x_k - c| (Weiszfeld), on the candidates holding more than ``support`` of the mass
    (the rest changes the answer by less than that share of the box). Starts at ``start`` (e, n) or at the
    weighted mean."""
    w = np.asarray(w, float).ravel()
    e = np.asarray(e, float).ravel()
    n = np.asarray(n, float).ravel()
    keep = w > support * w.max()
    w, e, n = w[keep] / w[keep].sum(), e[keep], n[keep]
    ce, cn = (float(w @ e), float(w @ n)) if start is None else (float(start[0]), float(start[1]))
    for _ in range(int(iters)):
        d = np.hypot(e - ce, n - cn)
        near = d < 1e-6
        if near.any():            # the iterate sits on a candidate: nudge off it (the sub-gradient rule)
            d = np.where(near, 1e-6, d)
        q = w / d
        ne, nn = float(q @ e / q.sum()), float(q @ n / q.sum())
        step = math.hypot(ne - ce, nn - cn)
        ce, cn = ne, nn
        if step < tol_m:
            break
    return ce, cn


def expected_error(w, e, n, ce: float, cn: float) -> tuple[float, float]:
    """(E[distance], RMS distance) from (ce, cn) under weights w over candidates (e, n)."""
    w = np.asarray(w, float).ravel()
    d2 = (np.asarray(e, float).ravel() - ce) ** 2 + (np.asarray(n, float).ravel() - cn) ** 2
    return float(w @ np.sqrt(d2)), float(math.sqrt(w @ d2))


def point_estimate(rule: str, ll, e, n, *, hpd_nats: float = 3.0, temper: float = 1.0, outside=None,
                   gate: float = 0.5) -> tuple[float, float]:
    """The point estimate (e, n) of a rule: ``peak`` (:func:`peak_mean`), ``geomedian`` (of the posterior
    tempered by ``temper``), ``mean`` (of the same), or ``auto``: the geomedian when at least ``gate`` of the
    exact posterior lies where ``outside`` (a boolean per candidate: beyond the drone box, where the drone
    cannot fly and the distance is poorly told) is true, else the peak."""
    if rule == "auto":
        if outside is None:
            raise ValueError("the auto rule needs the candidates outside the drone box")
        share = float(weights(ll) @ np.asarray(outside, bool).ravel())
        rule = "geomedian" if share >= gate else "peak"
    if rule == "peak":
        return peak_mean(ll, e, n, hpd_nats)
    if rule == "geomedian":
        w = weights(ll, temper)
        return geometric_median(w, e, n, start=peak_mean(ll, e, n, hpd_nats))
    if rule == "mean":
        w = weights(ll, temper)
        return float(w @ np.asarray(e, float).ravel()), float(w @ np.asarray(n, float).ravel())
    raise ValueError(f"unknown estimate rule {rule!r} (have {', '.join(RULES)})")

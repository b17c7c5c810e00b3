"""The Cramér-Rao lower bound on the transmitter position for a path actually flown.

Model (the one the digital twin draws from, less its non-Gaussian parts): the mean reading at drone position
p_i is ``P0 - 10 n log10(d_i) + g(elevation_i)`` with the transmitter position (x, y), P0 and n unknown, and
the readings' errors are Gaussian with covariance ``sigma_s^2 exp(-|p_i - p_j| / L) + sigma_w^2 / m_i`` on the
diagonal (correlated shadowing of standard deviation sigma_s and correlation distance L, plus the per-reading
spread averaged over the m_i readings of a sample). The Fisher information is ``J = D^T C^-1 D`` with D the
Jacobian of the mean with respect to (x, y, P0, n); the bound on the horizontal position error is
``sqrt(trace((J^-1)[:2, :2]))`` (root-mean-square metres). Censored readings (pilot lost) carry less
information than the bound grants them; it is therefore a true lower bound only over the uncensored samples,
which is what :func:`position_crlb` takes.
"""
from __future__ import annotations

import numpy as np

LN10 = np.log(10.0)


def _mean_jacobian(e, n, h, tx_e, tx_n, tx_h, exponent, pattern=None):
    """Jacobian (N x 4) of the mean reading with respect to (tx_e, tx_n, P0, exponent)."""
    de, dn = e - tx_e, n - tx_n
    r2 = de * de + dn * dn
    dh = h - tx_h
    d2 = r2 + dh * dh
    d = np.sqrt(d2)
    jac = np.empty((e.size, 4))
    # d(-10 n log10 d)/d tx = -10 n / (ln10 d) * dd/dtx, dd/dtx_e = -(e - tx_e)/d
    jac[:, 0] = 10.0 * exponent * de / (LN10 * d2)
    jac[:, 1] = 10.0 * exponent * dn / (LN10 * d2)
    jac[:, 2] = 1.0
    jac[:, 3] = -10.0 * np.log10(d)
    if pattern is not None:
        # g(elevation) with elevation = atan2(dh, r): numeric derivative of g, chain rule through r.
        r = np.sqrt(r2) + 1e-9
        el = np.arctan2(dh, r)
        eps = 1e-4
        dg = (pattern(el + eps) - pattern(el - eps)) / (2 * eps)
        del_dr = -dh / d2  # d elevation / d r
        dr_dtx_e, dr_dtx_n = -de / r, -dn / r
        jac[:, 0] += dg * del_dr * dr_dtx_e
        jac[:, 1] += dg * del_dr * dr_dtx_n
    return jac


def shadowing_covariance(e, n, sigma_s_db: float, corr_m: float, sigma_w_db: float = 0.0, counts=None):
    """Exponential (Gudmundson) shadowing covariance between positions, plus white per-sample noise."""
    e = np.asarray(e, float)
    n = np.asarray(n, float)
    dist = np.hypot(e[:, None] - e[None, :], n[:, None] - n[None, :])
    cov = sigma_s_db**2 * np.exp(-dist / max(corr_m, 1e-9))
    m = np.ones(e.size) if counts is None else np.maximum(np.asarray(counts, float), 1.0)
    cov[np.diag_indices_from(cov)] += sigma_w_db**2 / m + 1e-9
    return cov


# the nuisance columns' (unit-norm, whitened) singular value under which P0 and the exponent count as one
# direction: 1e-6 is a spread of distances of a few parts in a million over the path, far below anything a
# path can resolve and far above rounding (a lat/lon round trip of a circle round the transmitter: 2e-10)
_NUISANCE_TOL = 1e-6
# the position information's determinant, relative to its scale squared, under which a direction is undetermined
_DET_TOL = 1e-12


def position_crlb(e, n, h, tx_e, tx_n, *, exponent: float, sigma_s_db: float, corr_m: float,
                  sigma_w_db: float = 0.0, counts=None, tx_h: float = 1.5, pattern=None,
                  known_exponent: bool = False) -> float:
    """Root-mean-square horizontal position bound (metres) for samples at (e, n, h) in the ENU frame.

    ``pattern`` is the antenna's gain in dB as a function of elevation (radians), or None. With
    ``known_exponent`` the exponent is not estimated (a looser model gives a larger bound). Returns inf when
    the samples cannot determine the position (fewer than 4, or no information on a horizontal direction).

    The position's bound is the inverse of the Schur complement of the nuisance parameters (P0 and the exponent)
    in the Fisher information: the position columns of the whitened Jacobian with their projection on the
    nuisance columns' span removed. Where the nuisance parameters cannot be told apart (every sample at one
    distance: a circle round the transmitter) that span has a lower rank, the full information matrix is
    singular, and the position is still determined; the span's rank is taken from its singular values
    (``_NUISANCE_TOL``), so rounding cannot turn one such path into another."""
    e = np.asarray(e, float)
    n = np.asarray(n, float)
    h = np.broadcast_to(np.asarray(h, float), e.shape)
    if e.size < (3 if known_exponent else 4):
        return float("inf")
    jac = _mean_jacobian(e, n, h, tx_e, tx_n, tx_h, exponent, pattern)
    if known_exponent:
        jac = jac[:, :3]
    cov = shadowing_covariance(e, n, sigma_s_db, corr_m, sigma_w_db, counts)
    try:
        chol = np.linalg.cholesky(cov)
        w = np.linalg.solve(chol, jac)  # C^-1/2 D
        wp, wz = w[:, :2], w[:, 2:]
        u, sv, _ = np.linalg.svd(wz / np.maximum(np.linalg.norm(wz, axis=0), 1e-300), full_matrices=False)
        u = u[:, sv > _NUISANCE_TOL * max(float(sv.max(initial=0.0)), 1e-300)]
        r = wp - u @ (u.T @ wp)       # the position columns, the nuisance span projected out
        info = r.T @ r
        scale = float(np.trace(wp.T @ wp))
        if not (np.isfinite(info).all() and np.linalg.det(info) > _DET_TOL * scale * scale):
            return float("inf")
        inv = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return float("inf")
    var = inv[0, 0] + inv[1, 1]
    return float(np.sqrt(var)) if np.isfinite(var) and var > 0 else float("inf")


def model_kwargs(model: dict) -> dict:
    """``position_crlb``'s keyword arguments from a channel's bound model (``ChannelModel.bound_model()``: the
    exponent, the shadowing std and correlation distance, the per-reading std, the rover antenna's height and,
    when it has one, the pattern ``-depth |sin el|^sharpness``)."""
    kw = {k: float(model[k]) for k in ("exponent", "sigma_s_db", "corr_m", "sigma_w_db", "tx_h")}
    if "pattern_depth_db" in model:
        depth, k = float(model["pattern_depth_db"]), float(model["pattern_sharpness"])

        def pattern(el):
            return -depth * np.abs(np.sin(el)) ** k
        kw["pattern"] = pattern
    return kw


def samples_crlb(samples, tx_e: float, tx_n: float, model: dict, frame, until_t: float = np.inf) -> float:
    """The bound (m) from a mission's radio-map samples (the filter's dicts) that ended by ``until_t``: the
    accepted measured (and saturated) ones with a finite position, each weighted by its count of readings;
    ``frame`` maps lat/lon to the ENU metres of (tx_e, tx_n)."""
    s = [x for x in samples if x.get("accepted") and x.get("kind", "measured") in ("measured", "saturated")
         and x["t_end"] <= until_t and all(np.isfinite(float(x[k])) for k in ("lat", "lon", "alt_m"))]
    if len(s) < 4:
        return float("inf")
    e, n = frame.to_en(np.array([x["lat"] for x in s]), np.array([x["lon"] for x in s]))
    h = np.array([x["alt_m"] for x in s], float)
    counts = np.array([max(1, int(x.get("n", 1))) for x in s], float)
    return position_crlb(np.asarray(e, float), np.asarray(n, float), h, float(tx_e), float(tx_n), counts=counts,
                         **model_kwargs(model))


def bin_path(t, e, n, h, bin_s: float = 1.0):
    """Average a path into bins of ``bin_s`` seconds: (e, n, h, counts) per bin (the samples of the bound)."""
    t = np.asarray(t, float)
    if t.size == 0:
        z = np.zeros(0)
        return z, z, z, z
    idx = np.floor((t - t[0]) / bin_s).astype(int)
    _, inv, counts = np.unique(idx, return_inverse=True, return_counts=True)

    def mean(x):
        return np.bincount(inv, weights=np.asarray(x, float)) / counts

    return mean(e), mean(n), mean(h), counts.astype(float)

"""Calibrate the default radio map's physics on the real testbed flights (the numbers in core/pathloss.py and the
README's "what the records showed").

With the transmitter at its known position, on the default filter's measured samples (1-s bins, pilot present)
of the four testbed flights:

1. the elevation pattern shared by the flights, with per-flight offset P0 and exponent n (Gaussian prior), the
   shadowing an exponential GP, fitted jointly by restricted maximum likelihood; and the same with each flight
   left out (the pattern must not hinge on one flight);
2. the shadowing's structure: one exponential component, then two (short + long range), by maximum likelihood.
3. ``--select``: the default preset's (sig_s, corr_m, sig_e) chosen by localization error, leave-one-flight-out
   (the pattern fitted without the held-out flight, the hyperparameters chosen on the other three, the
   held-out flight's error at marks 120..600 s reported). Slow (minutes).

    .venv/bin/python bench/calibrate_radio_map.py [--select] [-o out/bench/radio_map_calibration.json]
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import scipy.optimize as sopt

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from afar_blocks.core import flightlog  # noqa: E402
from afar_blocks.core.field import AFAR_FIELD  # noqa: E402
from afar_blocks.core.offline import filter_record, replay_record  # noqa: E402
from afar_blocks.core.pathloss import ElevationPattern, geometry  # noqa: E402
from afar_blocks.core.paths import repo_dir, testbed_dir  # noqa: E402

KNOTS = np.arange(0.0, 90.1, 10.0)
REF = 4  # the 40-degree knot is the pattern's 0 dB
TX_H = 1.5


def flight_data(rec, mark=600.0):
    samples, _ = filter_record(rec, "default")
    s = [x for x in samples if x["kind"] == "measured" and x["t_end"] <= mark]
    lat = np.array([x["lat"] for x in s])
    lon = np.array([x["lon"] for x in s])
    e, n = AFAR_FIELD.frame.to_en(lat, lon)
    h = np.array([x["alt_m"] for x in s])
    y = np.array([x["power_db"] for x in s])
    te, tn = AFAR_FIELD.frame.to_en(*rec.truth)
    _, d, el = geometry([te], [tn], e, n, h, TX_H)
    P = np.c_[e, n, h]
    D = np.sqrt(((P[:, None] - P[None]) ** 2).sum(-1))
    return dict(D=D, d=d[0], el=np.degrees(el[0]), y=y)


def hat(el_deg):
    """The pattern's interpolation basis (core.pathloss.ElevationPattern.basis) at these elevations."""
    return ElevationPattern(tuple(KNOTS), tuple(np.zeros(KNOTS.size))).basis(np.radians(el_deg))


def joint_pattern(data, names, theta, ret=False):
    """-log REML of the joint model (per-flight P0 and n, shared pattern) for theta = log(sig_s, corr, sig_e),
    n0, log(n_sd)."""
    ls, lc, le, n0, lsn = theta
    sig_s, corr, sig_e, sn = np.exp(ls), np.exp(lc), np.exp(le), np.exp(lsn)
    nf, npat = len(names), KNOTS.size - 1
    dim = 2 * nf + npat
    XtX = np.zeros((dim, dim))
    Xty = np.zeros(dim)
    yty = logdet = 0.0
    for j, nm in enumerate(names):
        D, d, el, y = data[nm]["D"], data[nm]["d"], data[nm]["el"], data[nm]["y"]
        K = sig_s**2 * np.exp(-D / corr) + sig_e**2 * np.eye(y.size)
        L = np.linalg.cholesky(K)
        X = np.zeros((y.size, dim))
        X[:, 2 * j] = 1.0
        X[:, 2 * j + 1] = -10 * np.log10(d)
        X[:, 2 * nf:] = np.delete(hat(el), REF, 1)
        yy = y - n0 * X[:, 2 * j + 1]
        Xt = sla.solve_triangular(L, X, lower=True)
        yt = sla.solve_triangular(L, yy, lower=True)
        XtX += Xt.T @ Xt
        Xty += Xt.T @ yt
        yty += yt @ yt
        logdet += 2 * np.log(np.diag(L)).sum()
    Pr = np.zeros((dim, dim))
    for j in range(nf):
        Pr[2 * j + 1, 2 * j + 1] = 1 / sn**2
    Dm = np.zeros((KNOTS.size - 2, KNOTS.size))
    for k in range(KNOTS.size - 2):
        Dm[k, k:k + 3] = [1, -2, 1]
    Dm = np.delete(Dm, REF, 1) / 3.0          # smoothness: second differences ~ N(0, 3 dB)
    Pr[2 * nf:, 2 * nf:] += Dm.T @ Dm + np.eye(npat) / 20.0**2
    A = XtX + Pr
    cf = np.linalg.solve(A, Xty)
    nll = 0.5 * (yty - Xty @ cf) + 0.5 * logdet + 0.5 * np.linalg.slogdet(A)[1] + nf * np.log(sn)
    if ret:
        pat = np.insert(cf[2 * nf:], REF, 0.0)
        return nll, pat, cf[:2 * nf].reshape(nf, 2)
    return nll


def fit_joint(data, names):
    th0 = [math.log(6), math.log(15), math.log(1.5), 2.5, 0.0]
    res = sopt.minimize(lambda th: joint_pattern(data, names, th), th0, method="Nelder-Mead",
                        options=dict(maxiter=3000, xatol=1e-3, fatol=1e-3))
    nll, pat, cf = joint_pattern(data, names, res.x, ret=True)
    s, c, e = np.exp(res.x[:3])
    return dict(nll=float(nll), sig_s_db=float(s), corr_m=float(c), sig_e_db=float(e), n0=float(res.x[3]),
                pattern_db=[round(float(v), 2) for v in pat],
                per_flight={nm: {"p0_db": float(cf[j, 0]), "exponent": float(res.x[3] + cf[j, 1])}
                            for j, nm in enumerate(names)})


def kernel_fit(data, names, pattern_db, two=False):
    """-log REML of each flight (P0, n with N(2.5, 1) prior; the pattern fixed) summed, for one or two
    exponential shadowing components."""
    def nll(th):
        tot = 0.0
        for nm in names:
            D, d, el, y = data[nm]["D"], data[nm]["d"], data[nm]["el"], data[nm]["y"]
            if two:
                s1, l1, s2, l2, e = np.exp(th)
                K = s1**2 * np.exp(-D / l1) + s2**2 * np.exp(-D / l2) + e**2 * np.eye(y.size)
            else:
                s1, l1, e = np.exp(th)
                K = s1**2 * np.exp(-D / l1) + e**2 * np.eye(y.size)
            try:
                L = np.linalg.cholesky(K)
            except np.linalg.LinAlgError:
                return 1e12
            X = np.c_[np.ones(y.size), -10 * np.log10(d)]
            r = y - hat(el) @ np.asarray(pattern_db) - 2.5 * X[:, 1]
            Xt = sla.solve_triangular(L, X, lower=True)
            rt = sla.solve_triangular(L, r, lower=True)
            A = Xt.T @ Xt + np.diag([1e-6, 1.0])
            b = Xt.T @ rt
            tot += 0.5 * (rt @ rt - b @ np.linalg.solve(A, b)) + np.log(np.diag(L)).sum() + 0.5 * np.linalg.slogdet(A)[1]
        return tot
    th0 = np.log([4, 5, 8, 40, 1]) if two else np.log([6, 15, 2])
    res = sopt.minimize(nll, th0, method="Nelder-Mead", options=dict(maxiter=4000, xatol=1e-3, fatol=1e-3))
    v = np.exp(res.x)
    if two:
        return dict(nll=float(res.fun), short_std_db=float(v[0]), short_corr_m=float(v[1]), long_std_db=float(v[2]),
                    long_corr_m=float(v[3]), white_db=float(v[4]))
    return dict(nll=float(res.fun), std_db=float(v[0]), corr_m=float(v[1]), white_db=float(v[2]))


def select(recs, names, lofo_patterns, marks=tuple(range(120, 601, 60))):
    grid = list(itertools.product((3.0, 4.0, 5.0), (40.0, 60.0, 90.0), (2.0, 3.0, 4.0)))
    table = {}
    for held in names:
        pat = {"knots_deg": list(KNOTS), "gain_db": lofo_patterns[held]}
        for g in grid:
            ov = {"default": dict(pattern=pat, sig_s_db=g[0], corr_m=g[1], sig_e_db=g[2])}
            for nm in names:
                res = replay_record(recs[nm], ("default",), marks, map_overrides=ov)
                table[(held, g, nm)] = float(np.mean([r["error_m"] for r in res]))
    out = {}
    for held in names:
        train = [n for n in names if n != held]
        scores = sorted((np.mean([table[(held, g, n)] for n in train]), g) for g in grid)
        best = scores[0][1]
        out[held] = {"chosen": list(best), "train_mean_m": float(scores[0][0]),
                     "held_out_mean_m": table[(held, best, held)]}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default=str(repo_dir() / "out" / "bench" / "radio_map_calibration.json"))
    ap.add_argument("--select", action="store_true", help="also choose (sig_s, corr_m, sig_e) by LOFO error (slow)")
    args = ap.parse_args(argv)
    t0 = time.time()
    recs = {p.stem: flightlog.read_flight(p) for p in flightlog.list_flights(testbed_dir())}
    names = [n for n, r in recs.items() if "emulator" not in n and r.truth is not None]
    data = {nm: flight_data(recs[nm]) for nm in names}
    out = {"flights": names, "tx_h_m": TX_H, "knots_deg": list(KNOTS)}
    out["joint"] = fit_joint(data, names)
    print("joint pattern (dB at", list(KNOTS), "):", out["joint"]["pattern_db"])
    print("   shadowing %.2f dB over %.1f m, white %.2f dB; exponents %s" % (
        out["joint"]["sig_s_db"], out["joint"]["corr_m"], out["joint"]["sig_e_db"],
        {k[9:16]: round(v["exponent"], 2) for k, v in out["joint"]["per_flight"].items()}))
    out["lofo_pattern_db"] = {}
    for held in names:
        fj = fit_joint(data, [n for n in names if n != held])
        out["lofo_pattern_db"][held] = fj["pattern_db"]
        print("   without", held[9:16], fj["pattern_db"])
    pat = out["joint"]["pattern_db"]
    out["shadowing_one"] = kernel_fit(data, names, pat, two=False)
    out["shadowing_two"] = kernel_fit(data, names, pat, two=True)
    print("shadowing, one component:", {k: round(v, 2) for k, v in out["shadowing_one"].items()})
    print("shadowing, two components:", {k: round(v, 2) for k, v in out["shadowing_two"].items()})
    if args.select:
        out["select"] = select(recs, names, out["lofo_pattern_db"])
        for k, v in out["select"].items():
            print("LOFO", k[9:16], v)
        print("LOFO mean held-out error (marks 120..600 s): %.1f m" % np.mean([v["held_out_mean_m"] for v in out["select"].values()]))
    out["seconds"] = time.time() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print("wrote", args.out, "in %.0f s" % out["seconds"])
    return 0


if __name__ == "__main__":
    sys.exit(main())

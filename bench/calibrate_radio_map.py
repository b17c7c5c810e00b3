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
   held-out flight's error at 180 and 600 s reported), by each rule of ``PROTOCOLS``: how the rule alone moves
   the held-out figure with three training flights. Slow (~5 min with ``--jobs 2``).

    .venv/bin/python bench/calibrate_radio_map.py [--select [--jobs 2]] [-o out/bench/radio_map_calibration.json]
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


GRID = list(itertools.product((3.0, 4.0, 5.0), (40.0, 60.0, 90.0), (2.0, 3.0, 4.0)))
SELECT_MARKS = tuple(range(120, 601, 60))
# How the held-out flight's values are chosen from the other three flights' errors (each a score per grid point,
# from the training flights' mean errors over the marks; the lowest wins). "mean" is the protocol the README's
# headline uses, fixed before any was compared; the others show how much the choice of rule alone moves the
# held-out figure with three training flights (they were compared after "mean"'s result was known).
PROTOCOLS = {
    "mean": ("the mean of the training flights' mean errors over marks 120..600 s", "mean", SELECT_MARKS),
    "marks": ("the same at the two scored marks only (180 and 600 s)", "mean", (180, 600)),
    "minimax": ("the worst training flight's mean error over 120..600 s", "max", SELECT_MARKS),
    "logmean": ("the mean of the log of each training flight's mean error over 120..600 s", "log", SELECT_MARKS),
}


def _select_errors(held, pattern_db, name, rec, marks):
    """The error (m) of ``name``'s record at each mark, for every grid point, with ``held``'s LOFO pattern."""
    import threadpoolctl
    pat = {"knots_deg": list(KNOTS), "gain_db": list(pattern_db)}
    out = {}
    with threadpoolctl.threadpool_limits(1):
        for g in GRID:
            ov = {"default": dict(pattern=pat, sig_s_db=g[0], corr_m=g[1], sig_e_db=g[2])}
            res = replay_record(rec, ("default",), marks, map_overrides=ov)
            out[g] = {int(r["mark_s"]): float(r["error_m"]) for r in res}
    return held, name, out


def select(recs, names, lofo_patterns, marks=SELECT_MARKS, jobs=1):
    """Leave-one-flight-out choice of (sig_s, corr_m, sig_e) on the 27-point grid, by each rule of PROTOCOLS:
    {protocol: {held: {chosen, train_score, held_out_mean_m, held_out_m: {mark: error}}}, plus the mean over the
    held-out flights at 180 / 600 s}. Every (held-out flight, grid point, flight) replay is run once (``jobs``
    processes) and shared by the rules."""
    from joblib import Parallel, delayed
    marks = tuple(sorted(set(int(m) for m in marks) | {180, 600}))
    runs = Parallel(n_jobs=jobs)(delayed(_select_errors)(h, lofo_patterns[h], n, recs[n], marks)
                                 for h in names for n in names)
    table = {(h, g, n): errs for h, n, out in runs for g, errs in out.items()}
    res = {}
    for proto, (_, agg, pmarks) in PROTOCOLS.items():
        per = {}
        for held in names:
            train = [n for n in names if n != held]

            def score(g):
                m = [float(np.mean([table[(held, g, n)][k] for k in pmarks])) for n in train]
                return {"mean": np.mean(m), "max": np.max(m), "log": np.mean(np.log(m))}[agg]
            best = min(GRID, key=score)
            e = table[(held, best, held)]
            per[held] = {"chosen": list(best), "train_score": float(score(best)),
                         "held_out_mean_m": float(np.mean([e[k] for k in SELECT_MARKS])),
                         "held_out_m": {str(k): e[k] for k in (180, 600)}}
        per["mean_180_m"] = float(np.mean([per[h]["held_out_m"]["180"] for h in names]))
        per["mean_600_m"] = float(np.mean([per[h]["held_out_m"]["600"] for h in names]))
        res[proto] = per
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default=str(repo_dir() / "out" / "bench" / "radio_map_calibration.json"))
    ap.add_argument("--select", action="store_true", help="also choose (sig_s, corr_m, sig_e) by LOFO error (slow)")
    ap.add_argument("--jobs", type=int, default=1, help="processes for --select's replays")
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
        out["select"] = select(recs, names, out["lofo_pattern_db"], jobs=args.jobs)
        for proto, per in out["select"].items():
            print("LOFO, values chosen by %s (%s):" % (proto, PROTOCOLS[proto][0]))
            for nm in names:
                v = per[nm]
                print("   %s  %s  held out %.1f / %.1f m at 180 / 600 s" % (
                    nm[9:16], tuple(v["chosen"]), v["held_out_m"]["180"], v["held_out_m"]["600"]))
            print("   mean over the held-out flights: %.1f / %.1f m" % (per["mean_180_m"], per["mean_600_m"]))
    out["seconds"] = time.time() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print("wrote", args.out, "in %.0f s" % out["seconds"])
    return 0


if __name__ == "__main__":
    sys.exit(main())

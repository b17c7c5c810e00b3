#!/usr/bin/env python3
"""Fit the digital twin's channel on the real AFAR flights, write afar_channel.json, and compare the twin with
the records (plots in out/calibration/, a table on screen, out/calibration/summary.json).

    .venv/bin/python bench/calibrate_twin.py [--data DIR] [--out out/calibration] [--json PATH] [--no-write]

What is fitted, on the four testbed flights (the emulator flight is fitted the same way but only reported: it
is AERPAW's own twin, not reality):

1. the noise floor of each flight: the power_db of readings that are noise only (quality < 48), located by
   the lower tail of their distribution against the sounder model's noise-only distribution;
2. the mean link in Ec/N0 (dB): per-flight budget at 1 m, a pooled path-loss exponent, the pooled antenna
   pattern's null depth and sharpness, on the 3-D distance, elevation and attitude of every reading, by a
   censored (Tobit) likelihood: clean readings (quality >= 66) are measurements, noise-only readings
   (quality < 55 at the noise floor) say "weaker than Ec/N0 = -12 dB", saturated readings say "stronger
   than the plateau"; readings in between, or with a poor quality but a strong power (the receiver's quality
   flicker seen on two flights), are left out;
3. the spread around that mean: total std from the same likelihood; the correlated part (std and
   correlation distance) from an exponential variogram of the residuals of 1-s bins over the drone's
   horizontal position; the fast part from hovering readings (detrended by a 1-s running median);
4. the heading effect (harmonics of the rover's bearing relative to the nose) on the residuals;
5. the saturation plateau (99.9th percentile of power over the noise floor) -> the receiver's noise level
   relative to full scale.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))

from afar_blocks.core import flightlog, paths  # noqa: E402
from afar_blocks.core.field import AFAR_FIELD  # noqa: E402
from afar_blocks.sim import channel as chmod  # noqa: E402
from afar_blocks.sim.twin_readings import ReadingTwin, sounder_readings  # noqa: E402

FRAME = AFAR_FIELD.frame
Q_CLEAN = 66.0      # quality at or above: a clean reading (model: Ec/N0 > ~-3 dB)
Q_NOISE = 55.0      # quality below, at the noise floor: censored (model: Ec/N0 < ~-12 dB)
ECN0_CENSOR = -12.0
Q_LOST = 60.0       # the team's "pilot lost" threshold, for the loss-vs-distance comparison
SAT_MARGIN = 1.5    # readings within this of the plateau are right-censored


# ------------------------------------------------------------------------------------------------- data
def load(path):
    r = flightlog.read_flight(path)
    e, n, _ = FRAME.to_enu(r.lat, r.lon, 0.0)
    te, tn = FRAME.to_en(*r.truth) if r.truth else (np.nan, np.nan)
    air = (r.t_mission > 0) & (r.alt_m > 15.0)
    pitch = r.extra.get("pitch_deg")
    roll = r.extra.get("roll_deg")
    if pitch is None and "pitch_rad" in r.extra:
        pitch = np.degrees(r.extra["pitch_rad"])
        roll = np.degrees(r.extra["roll_rad"])
    pitch = np.zeros(len(r)) if pitch is None else np.nan_to_num(pitch)
    roll = np.zeros(len(r)) if roll is None else np.nan_to_num(roll)
    return {"name": r.name, "rec": r, "t": r.t_s, "e": e, "n": n, "alt": r.alt_m, "yaw": np.nan_to_num(r.heading_deg),
            "pitch": pitch, "roll": roll, "speed": np.nan_to_num(r.speed_mps), "P": r.power_db, "Q": r.quality_db,
            "air": air, "rover": (float(te), float(tn)), "hd": np.hypot(e - te, n - tn)}


def sounder_reference(noise_dbfs=-30.0, seed=0):
    """The sounder model's noise-only power distribution and the clean-reading power per dB of Ec/N0."""
    rng = np.random.default_rng(seed)
    noise = sounder_readings(np.full(20000, -80.0), noise_dbfs, rng)["power_db"]
    clean = sounder_readings(np.full(2000, 0.0), noise_dbfs, rng)["power_db"]
    return {"noise_med": float(np.median(noise)), "noise_p10": float(np.percentile(noise, 10)),
            "clean0": float(np.median(clean))}


def noise_floor(f, ref):
    """Power of a noise-only reading on this flight (the median), from the lower tail of its noise-only
    readings: robust to strong-power readings with a poor quality."""
    s = f["air"] & (f["Q"] < 48.0)
    if s.sum() < 30:
        s = f["Q"] < 48.0
    if s.sum() < 30:
        return np.nan
    return float(np.percentile(f["P"][s], 10) - (ref["noise_p10"] - ref["noise_med"]))


# ------------------------------------------------------------------------------------------ mean model
def design(f, ch: chmod.AfarChannel):
    """The parts of the mean that do not depend on the fitted parameters."""
    m = f["air"]
    e, n, alt = f["e"][m], f["n"][m], f["alt"][m]
    hd, d3, el = ch.geometry(e, n, alt)
    return {"mask": m, "logd": np.log10(d3), "ground": ch.ground_db(hd, alt), "e": e, "n": n, "alt": alt,
            "el_deg": np.degrees(el),
            "yaw": f["yaw"][m], "pitch": f["pitch"][m], "roll": f["roll"][m]}


def pattern_parts(f, d, ch):
    """|sin| of the two elevations (rover side, drone side in its body frame) of this flight's readings."""
    el_r, el_d = ch.elevations(d["e"], d["n"], d["alt"], d["yaw"], d["pitch"], d["roll"])
    return np.abs(np.sin(el_r)), np.abs(np.sin(el_d))


def prepare(f, ref, c0, base):
    """A flight made ready for :func:`tobit_fit`: its C0, plateau and noise floor set on ``f``, its design
    (with the pattern's |sin| parts) returned. ``ref``: :func:`sounder_reference`; ``base``: channel params."""
    f["c0"] = c0
    a = f["air"]
    f["psat"] = float(np.percentile(f["P"][a], 99.9))
    f["nf"] = noise_floor(f, ref)
    if not np.isfinite(f["nf"]):  # no noise-only readings (the emulator): put the floor far below
        f["nf"] = float(np.min(f["P"][a]) - 40.0)
    ch = chmod.AfarChannel(f["rover"], base, seed=0)
    d = design(f, ch)
    d["pr"], d["pd"] = pattern_parts(f, d, ch)
    return d


def consistent(f, P):
    """Clean readings whose power the sounder's physics allows: a quality >= 66 needs Ec/N0 > ~-3 dB, so
    a power more than 5 dB below (noise floor + C0) is a receiver artefact (two flights show many: power
    falling while quality stays clean), not a measurement of the channel."""
    return P >= f["nf"] + f["c0"] - 5.0


def tobit_fit(flights, datas, fixed=None, sub=3):
    """Censored likelihood of a two-state mixture over the flights: at each reading the link is either clear
    (Gaussian spread ``std`` around the mean) or blocked (``block_db`` further down, spread ``block_std``),
    blocked with a probability that falls with the elevation angle (logistic in degrees: the air-to-ground
    line-of-sight model). Shared: exponent, the pattern's null depth and sharpness, the mixture; per flight: the link.
    A design's ``pat_extra`` (dB per reading) is a fixed pattern added to the mean (bench/pattern_study.py).
    Clean readings are measurements, noise-floor readings "weaker than Ec/N0 = -12 dB", saturated readings
    "stronger than the plateau"."""
    from scipy.optimize import minimize
    from scipy.special import expit, log_ndtr, logsumexp

    obs = []
    for k, (f, d) in enumerate(zip(flights, datas)):
        m = d["mask"]
        P, Q = f["P"][m], f["Q"][m]
        y = P - f["nf"] - f["c0"]               # Ec/N0 measured by a clean reading
        psat = f["psat"]
        clean = (Q >= Q_CLEAN) & (P < psat - SAT_MARGIN) & consistent(f, P)
        cens = (Q < Q_NOISE) & (P < f["nf"] + 6.0)
        sat = (Q >= Q_CLEAN) & (P >= psat - SAT_MARGIN)
        idx = np.arange(P.size) % sub == 0
        obs.append({"k": k, "y": y, "clean": clean & idx, "cens": cens & idx, "sat": sat & idx,
                    "ysat": psat - SAT_MARGIN - f["nf"] - f["c0"], "logd": d["logd"], "g": d["ground"],
                    "pr": d["pr"], "pd": d["pd"], "el": d["el_deg"], "px": d.get("pat_extra", 0.0)})
    K = len(flights)
    names = ["exponent", "depth_db", "sharpness", "log_std", "block_db", "log_block_std", "block_c0", "block_c1",
             "block_c2"]

    def unpack(x):
        v = dict(zip(names, x[:9]))
        v["link"] = x[9:9 + K]
        return v

    def mean(o, v):
        pat = -0.5 * v["depth_db"] * (o["pr"] ** v["sharpness"] + o["pd"] ** v["sharpness"])
        return v["link"][o["k"]] - 10 * v["exponent"] * o["logd"] + pat + o["px"] + o["g"]

    def nll(x):
        v = unpack(x)
        s1, s2, A = np.exp(v["log_std"]), np.exp(v["log_block_std"]), v["block_db"]
        tot = 0.0
        for o in obs:
            mu = mean(o, v)
            pb = np.clip(expit(v["block_c0"] + v["block_c1"] * (o["el"] - 30.0) / 10.0
                               + v["block_c2"] * (o["logd"] - 2.0)), 1e-6, 1 - 1e-6)
            lp1, lp2 = np.log1p(-pb), np.log(pb)
            c = o["clean"]
            z1 = (o["y"][c] - mu[c]) / s1
            z2 = (o["y"][c] - mu[c] + A) / s2
            tot -= np.sum(logsumexp([lp1[c] - 0.5 * z1 * z1 - np.log(s1), lp2[c] - 0.5 * z2 * z2 - np.log(s2)], axis=0))
            c = o["cens"]
            tot -= np.sum(logsumexp([lp1[c] + log_ndtr((ECN0_CENSOR - mu[c]) / s1),
                                     lp2[c] + log_ndtr((ECN0_CENSOR - mu[c] + A) / s2)], axis=0))
            c = o["sat"]
            tot -= np.sum(logsumexp([lp1[c] + log_ndtr((mu[c] - o["ysat"]) / s1),
                                     lp2[c] + log_ndtr((mu[c] - A - o["ysat"]) / s2)], axis=0))
        return tot

    x0 = np.r_[2.5, 12.0, 4.0, np.log(6.0), 20.0, np.log(8.0), -1.5, -0.5, 0.0, np.full(K, 110.0)]
    bounds = ([(1.5, 6.0), (0.0, 40.0), (0.5, 40.0), (np.log(1), np.log(30)), (5.0, 50.0), (np.log(1), np.log(30)),
               (-8.0, 4.0), (-5.0, 5.0), (-10.0, 10.0)] + [(40, 200)] * K)
    if fixed:
        for i, v in fixed.items():
            bounds[i] = (v, v)
            x0[i] = v
    res = minimize(nll, x0, method="L-BFGS-B", bounds=bounds)
    v = unpack(res.x)
    return {"exponent": float(v["exponent"]), "depth_db": float(v["depth_db"]), "sharpness": float(v["sharpness"]),
            "std_db": float(np.exp(v["log_std"])), "block_db": float(v["block_db"]),
            "block_std_db": float(np.exp(v["log_block_std"])), "block_c0": float(v["block_c0"]),
            "block_c1": float(v["block_c1"]), "block_c2": float(v["block_c2"]), "link_db": [float(u) for u in v["link"]], "nll": float(res.fun),
            "n_obs": int(sum(o[c].sum() for o in obs for c in ("clean", "cens", "sat"))),
            "converged": bool(res.success)}, None


def pattern_at(fit, el_deg):
    """Both antennas' pattern (dB) at an elevation, drone level."""
    return -fit["depth_db"] * abs(np.sin(np.radians(el_deg))) ** fit["sharpness"]


def p_block(fit, el_deg, logd=None):
    """P(blocked) at an elevation (deg) and log10 distance (default: that of 40 m altitude)."""
    from scipy.special import expit
    el = np.asarray(el_deg, float)
    if logd is None:
        logd = np.log10((40.0 - 1.5) / np.maximum(np.sin(np.radians(el)), 1e-3))
    return expit(fit["block_c0"] + fit["block_c1"] * (el - 30.0) / 10.0 + fit.get("block_c2", 0.0) * (logd - 2.0))


def mean_for(f, d, fit, k):
    pat = -0.5 * fit["depth_db"] * (d["pr"] ** fit["sharpness"] + d["pd"] ** fit["sharpness"])
    return fit["link_db"][k] - 10 * fit["exponent"] * d["logd"] + pat + d["ground"]


# ----------------------------------------------------------------------------------------- variogram
def bin_residuals(t, e, n, r, bin_s=1.0, min_n=10):
    idx = np.floor((t - t[0]) / bin_s).astype(int)
    u, inv, cnt = np.unique(idx, return_inverse=True, return_counts=True)
    keep = cnt >= min_n

    def mean(x):
        return (np.bincount(inv, weights=x) / cnt)[keep]

    return mean(e), mean(n), mean(r), cnt[keep]


def variogram(e, n, r, edges):
    """Empirical semivariogram: (bin centres, gamma, pair counts)."""
    de = e[:, None] - e[None, :]
    dn = n[:, None] - n[None, :]
    h = np.hypot(de, dn)
    g = 0.5 * (r[:, None] - r[None, :]) ** 2
    iu = np.triu_indices(e.size, 1)
    h, g = h[iu], g[iu]
    b = np.digitize(h, edges) - 1
    ok = (b >= 0) & (b < edges.size - 1)
    cnt = np.bincount(b[ok], minlength=edges.size - 1)
    s = np.bincount(b[ok], weights=g[ok], minlength=edges.size - 1)
    with np.errstate(invalid="ignore"):
        gam = s / cnt
    return 0.5 * (edges[:-1] + edges[1:]), gam, cnt


def fit_variogram(hc, gam, cnt):
    """Exponential model nugget + s2 (1 - exp(-h/L)) by weighted least squares (weights: pairs / gamma^2)."""
    from scipy.optimize import least_squares
    ok = (cnt > 20) & np.isfinite(gam)
    h, g, c = hc[ok], gam[ok], cnt[ok]

    def f(x):
        nug, s2, L = x
        m = nug + s2 * (1 - np.exp(-h / L))
        return np.sqrt(c) * (g - m) / np.maximum(m, 1e-3)

    x0 = [max(g[0] * 0.3, 0.1), max(np.median(g), 1.0), 30.0]
    res = least_squares(f, x0, bounds=([0, 0.01, 2.0], [np.inf, np.inf, 500.0]))
    nug, s2, L = res.x
    return {"nugget_db2": float(nug), "std_db": float(np.sqrt(s2)), "corr_m": float(L)}


# ------------------------------------------------------------------------------------------ fast fading
def posterior_blocked(fit, y, mu, el_deg, logd):
    """Posterior probability that a clean reading came from the blocked state of the mixture."""
    pb = np.clip(p_block(fit, el_deg, logd), 1e-9, 1 - 1e-9)
    s1, s2, A = fit["std_db"], fit["block_std_db"], fit["block_db"]
    l1 = np.log1p(-pb) - 0.5 * ((y - mu) / s1) ** 2 - np.log(s1)
    l2 = np.log(pb) - 0.5 * ((y - mu + A) / s2) ** 2 - np.log(s2)
    return 1.0 / (1.0 + np.exp(np.clip(l1 - l2, -50, 50)))


def fast_fading(f, d):
    """Reading-to-reading spread: std (MAD) of clean readings around a 31-reading (1 s) running median and
    its lag-1 correlation, at hover (< 0.3 m/s) and moving (> 2 m/s)."""
    from scipy.ndimage import median_filter
    m = d["mask"]
    P, Q = f["P"][m], f["Q"][m]
    speed = f["speed"][m]
    clean = (Q >= Q_CLEAN) & (P < f["psat"] - SAT_MARGIN)
    res = P - median_filter(P, size=31, mode="nearest")
    out = {}
    for name, sel in (("hover", speed < 0.3), ("moving", speed > 2.0)):
        ok = clean & sel
        ok2 = ok[1:] & ok[:-1]
        if ok.sum() < 200 or ok2.sum() < 100:
            out[name] = None
            continue
        rr = res[ok]
        sd = 1.4826 * np.median(np.abs(rr - np.median(rr)))
        a, b = res[1:][ok2], res[:-1][ok2]
        out[name] = {"std_db": float(sd), "lag1": float(np.corrcoef(a, b)[0, 1]), "n": int(ok.sum())}
    return out


def flicker_episodes(f, d):
    """Spells where quality is noise-like while the power is well above the noise floor: the share of
    such readings in a 3-s window above 0.15 (duty: the share of the time; lengths in s)."""
    from scipy.ndimage import uniform_filter1d
    m = d["mask"]
    P, Q = f["P"][m], f["Q"][m]
    fl = (Q < Q_NOISE) & (P >= f["nf"] + 6.0)
    ep = uniform_filter1d(fl.astype(float), 91) > 0.15
    dd = np.diff(np.r_[0, ep.astype(int), 0])
    st, en = np.flatnonzero(dd == 1), np.flatnonzero(dd == -1)
    period = float(np.median(np.diff(f["t"][m])))
    return {"duty": float(ep.mean()), "lengths_s": ((en - st) * period).tolist()}


def lost_persistence(t, e, n, lost, lags=(2.0, 5.0, 10.0, 20.0, 40.0)):
    """P(lost at path distance s + lag | lost at s), along the flown path (horizontal metres)."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(e), np.diff(n)))])
    out = []
    li = np.flatnonzero(lost)
    for lag in lags:
        j = np.searchsorted(s, s[li] + lag)
        ok = j < s.size
        out.append(float(np.mean(lost[j[ok]])) if ok.sum() > 20 else np.nan)
    return np.array(out)


# ------------------------------------------------------------------------------------------------ main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help="folder of flight records (default: the shared testbed)")
    ap.add_argument("--out", default=str(REPO / "out" / "calibration"))
    ap.add_argument("--json", default=str(chmod.PARAMS_PATH), help="where to write the fitted parameters")
    ap.add_argument("--no-write", action="store_true", help="do not write the JSON")
    ap.add_argument("--seeds", type=int, default=10, help="twin runs per flight for the comparison")
    args = ap.parse_args(argv)
    t_start = time.time()
    data_dir = Path(args.data) if args.data else paths.testbed_dir()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    recs = [load(p) for p in flightlog.list_flights(data_dir)]
    testbed = [f for f in recs if "emulator" not in f["name"]]
    emulator = [f for f in recs if "emulator" in f["name"]]
    base = chmod.load_params(overrides={"shadowing": {"std_db": 0.0}})
    noise_dbfs0 = -30.0
    ref = sounder_reference(noise_dbfs0)
    c0 = ref["clean0"] - ref["noise_med"]  # clean power at Ec/N0 = 0 dB over the noise-only median
    print(f"sounder model: noise-only median power {ref['noise_med']:.1f} dB, clean at Ec/N0 0 dB "
          f"{ref['clean0']:.1f} dB (C0 = {c0:.1f} dB)")

    datas = [prepare(f, ref, c0, base) for f in testbed + emulator]
    dt = datas[:len(testbed)]
    de_ = datas[len(testbed):]

    # ---- 2. mean link and the clear/blocked mixture, pooled; per flight the exponent, spread and link
    pooled, _ = tobit_fit(testbed, dt)
    fixed = {1: pooled["depth_db"], 2: pooled["sharpness"], 4: pooled["block_db"],
             5: np.log(pooled["block_std_db"]), 6: pooled["block_c0"], 7: pooled["block_c1"], 8: pooled["block_c2"]}
    per = [tobit_fit([f], [d], fixed=fixed)[0] for f, d in zip(testbed, dt)]
    emu = [tobit_fit([f], [d], fixed=fixed)[0] for f, d in zip(emulator, de_)]

    # ---- 3. spatial correlation of the clear-state residuals, fast fading
    edges = np.arange(0.0, 155.0, 5.0)
    hc = 0.5 * (edges[:-1] + edges[1:])
    vg_sum, vg_cnt = np.zeros(hc.size), np.zeros(hc.size)
    table = []
    resid_real = {}
    for k, (f, d) in enumerate(zip(testbed + emulator, dt + de_)):
        is_emu = k >= len(testbed)
        fit_k = emu[k - len(testbed)] if is_emu else per[k]
        mu = mean_for(f, d, fit_k, 0)
        m = d["mask"]
        P, Q = f["P"][m], f["Q"][m]
        y = P - f["nf"] - f["c0"]
        clean = (Q >= Q_CLEAN) & (P < f["psat"] - SAT_MARGIN) & consistent(f, P)
        artefact = float(np.mean((Q >= Q_CLEAN) & ~consistent(f, P)))
        flicker = float(np.mean((Q < Q_NOISE) & (P >= f["nf"] + 6.0)))
        wb = posterior_blocked(fit_k, y, mu, d["el_deg"], d["logd"])
        clear = clean & (wb < 0.5)
        r = y - mu
        resid_real[f["name"]] = (r, clear)
        be, bn, br, _ = bin_residuals(f["t"][m][clear], d["e"][clear], d["n"][clear], r[clear])
        _, gam, cnt = variogram(be, bn, br, edges)
        vf = fit_variogram(hc, gam, cnt)
        if not is_emu:
            vg_sum += np.nan_to_num(gam * cnt)
            vg_cnt += cnt
        ff = fast_fading(f, d)
        lost = Q < Q_LOST
        pers = lost_persistence(f["t"][m], d["e"], d["n"], lost)
        table.append({"flight": f["name"], "exponent": fit_k["exponent"], "link_db": fit_k["link_db"][0],
                      "clear_std_db": fit_k["std_db"], "vario_std_db": vf["std_db"], "corr_m": vf["corr_m"],
                      "nugget_db2": vf["nugget_db2"], "blocked_frac": float(np.mean(wb[clean] > 0.5)),
                      "noise_floor_power_db": f["nf"], "plateau_power_db": f["psat"],
                      "plateau_over_floor_db": f["psat"] - f["nf"], "fast_hover": ff.get("hover"),
                      "fast_moving": ff.get("moving"), "lost_frac": float(np.mean(lost)),
                      "lost_persistence": pers.tolist(), "clean_n": int(clean.sum()), "reality": not is_emu,
                      "artefact_clean_but_weak": artefact, "artefact_poor_quality_strong_power": flicker})
    with np.errstate(invalid="ignore"):
        gam_pool = vg_sum / vg_cnt
    vpool = fit_variogram(hc, gam_pool, vg_cnt)

    # ---- 4. heading effect (pooled, clear-state residuals less their flight mean)
    X, Y = [], []
    for f, d in zip(testbed, dt):
        r, clear = resid_real[f["name"]]
        bearing = np.arctan2(f["rover"][0] - d["e"], f["rover"][1] - d["n"])
        phi = bearing - np.radians(d["yaw"])
        X.append(np.c_[np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi)][clear])
        Y.append((r - np.mean(r[clear]))[clear])
    X, Y = np.vstack(X), np.concatenate(Y)
    hcoef = np.linalg.lstsq(X, Y, rcond=None)[0]
    harmonics = [[float(hcoef[0]), float(hcoef[1])], [float(hcoef[2]), float(hcoef[3])]]

    # ---- 5. pooled values
    rows = [t for t in table if t["reality"]]
    period = 0.03276

    def pool(key, field):
        v = [(t[key][field], t[key]["n"]) for t in rows if t[key]]
        if not v:
            return None
        w = np.array([b for _, b in v], float)
        x = np.array([a for a, _ in v], float)
        return float(np.sqrt(np.sum(w * x * x) / w.sum())) if field == "std_db" else float(np.sum(w * x) / w.sum())

    fast_move = pool("fast_moving", "std_db") or 1.0
    fast_hover = pool("fast_hover", "std_db") or fast_move
    lag1_h = pool("fast_hover", "lag1") or 0.5
    lag1_m = pool("fast_moving", "lag1") or 0.0
    tau = float(-period / np.log(min(max(lag1_h, 0.01), 0.99)))
    step = float(np.median(np.concatenate([f["speed"][f["air"] & (f["speed"] > 2)] for f in testbed]))) * period
    cm = lag1_m / max(np.exp(-period / tau), 1e-3)
    corr_fast = float(-step / np.log(min(max(cm, 1e-3), 0.999)))
    clear_std = float(np.sqrt(max(pooled["std_db"] ** 2 - fast_move ** 2, 1.0)))
    links = np.array(pooled["link_db"])
    nfs = np.array([f["nf"] for f in testbed])
    plateau = float(np.median([t["plateau_over_floor_db"] for t in rows]))
    rng = np.random.default_rng(3)
    twin_plateau = float(np.percentile(sounder_readings(np.full(4000, 90.0), noise_dbfs0, rng)["power_db"], 99.9))
    noise_dbfs = noise_dbfs0 - (plateau - (twin_plateau - ref["noise_med"]))
    twin_noise_med = ref["noise_med"] + (noise_dbfs - noise_dbfs0)
    offsets = nfs - twin_noise_med

    params = chmod.load_params()
    params.pop("fit", None)
    # per flight the exponent differs (and the link at 1 m with it): draw the exponent per flight and the
    # Ec/N0 at 100 m, where the flights' links agree best
    exps = np.array([fk["exponent"] for fk in per])
    link100 = np.array([fk["link_db"][0] - 20.0 * fk["exponent"] for fk in per])
    params["path_loss"] = {"exponent": round(pooled["exponent"], 3), "exponent_std": round(float(exps.std(ddof=1)), 3),
                           "exponent_min": 2.0, "exponent_max": 5.0, "ref_m": 100.0,
                           "link_ref_db_mean": round(float(np.mean(links - 20.0 * pooled["exponent"])), 2),
                           "link_ref_db_std": round(float(link100.std(ddof=1)), 2),
                           "link_db_mean": round(float(links.mean()), 2), "link_db_std": round(float(links.std(ddof=1)), 2)}
    params["pattern"] = {"shape": "power", "depth_db": round(pooled["depth_db"], 2),
                         "sharpness": round(pooled["sharpness"], 2)}
    params["shadowing"].update({"std_db": round(clear_std, 2), "corr_m": round(vpool["corr_m"], 1),
                                "block_db": round(pooled["block_db"], 2), "block_std_db": round(pooled["block_std_db"], 2),
                                "block_c0": round(pooled["block_c0"], 3), "block_c1": round(pooled["block_c1"], 3),
                                "block_c2": round(pooled["block_c2"], 3)})
    params["fast_fading"] = {"std_db": round(fast_move, 2), "hover_std_db": round(fast_hover, 2),
                             "tau_s": round(tau, 3), "corr_m": round(corr_fast, 3)}
    params["yaw"] = {"harmonics": [[round(a, 2), round(b, 2)] for a, b in harmonics]}
    params["receiver"].update({"noise_dbfs": round(float(noise_dbfs), 2),
                               "power_offset_db_mean": round(float(offsets.mean()), 2),
                               "power_offset_db_std": round(float(offsets.std(ddof=1)), 2)})
    # ---- 6. interference episodes (quality noise-like while the power holds): their share of the time and
    # length from the records; the INR level matched on the share of such readings along the real paths
    duty, lens = [], []
    for f, d in zip(testbed, dt):
        fl = flicker_episodes(f, d)
        duty.append(fl["duty"])
        lens += fl["lengths_s"]
    params["receiver"]["interference"] = {"duty": round(float(np.mean(duty)), 3),
                                          "mean_s": round(float(np.mean(lens)) if lens else 5.0, 2),
                                          "inr_db_mean": 25.0, "inr_db_std": 10.0}
    real_flick = float(np.mean([t["artefact_poor_quality_strong_power"] for t in rows]))
    iscore = []
    for mu_i in (10.0, 15.0, 20.0, 25.0, 30.0, 35.0):
        trial = json.loads(json.dumps(params))
        trial["receiver"]["interference"]["inr_db_mean"] = mu_i
        sh = []
        for k, (f, d) in enumerate(zip(testbed, dt)):
            ch = chmod.AfarChannel(f["rover"], trial, seed=700 + k, link_db=pooled["link_db"][k],
                                   exponent=pooled["exponent"], power_offset_db=offsets[k])
            r = ReadingTwin(ch).readings(f["t"][d["mask"]], d["e"], d["n"], d["alt"], d["yaw"], d["pitch"], d["roll"])
            sh.append(np.mean((r["quality_db"] < Q_NOISE) & (r["power_db"] >= f["nf"] + 6.0)))
        iscore.append((abs(float(np.mean(sh)) - real_flick), mu_i, float(np.mean(sh))))
    best = min(iscore)
    params["receiver"]["interference"]["inr_db_mean"] = best[1]
    # ---- 7. the blockage field's correlation distance: match the persistence of lost readings along the
    # real paths (indirect inference over a few candidates)
    real_pers = np.nanmean([t["lost_persistence"] for t in rows], axis=0)
    cand = [10.0, 15.0, 20.0, 30.0, 45.0, 70.0, 100.0]
    scores = []
    for Lb in cand:
        trial = json.loads(json.dumps(params))
        trial["shadowing"]["block_corr_m"] = Lb
        pers = []
        for k, (f, d) in enumerate(zip(testbed, dt)):
            for s_ in range(8):
                ch = chmod.AfarChannel(f["rover"], trial, seed=500 + 10 * k + s_, link_db=pooled["link_db"][k],
                                       exponent=pooled["exponent"], power_offset_db=offsets[k])
                r = ReadingTwin(ch).readings(f["t"][d["mask"]], d["e"], d["n"], d["alt"], d["yaw"], d["pitch"], d["roll"])
                pers.append(lost_persistence(f["t"][d["mask"]], d["e"], d["n"], r["quality_db"] < Q_LOST))
        tp = np.nanmean(pers, axis=0)
        # short lags only: at 40 m the persistence is the distance trend's, not the blockage's
        scores.append(float(np.nansum((tp[:4] - real_pers[:4]) ** 2)))
    block_corr = cand[int(np.argmin(scores))]
    params["shadowing"]["block_corr_m"] = block_corr
    # ---- 8. check the clear-state correlation distance indirectly: the same variogram procedure on the twin
    # along the same paths, for a few candidate distances
    def twin_vario(trial, seeds=(0, 1, 2, 3, 4, 5)):
        acc = [np.zeros(hc.size), np.zeros(hc.size)]
        for k, (f, d) in enumerate(zip(testbed, dt)):
            mu = mean_for(f, d, pooled, k)
            for s_ in seeds:
                ch = chmod.AfarChannel(f["rover"], trial, seed=900 + 10 * k + s_, link_db=pooled["link_db"][k],
                                       exponent=pooled["exponent"], power_offset_db=offsets[k])
                r = ReadingTwin(ch).readings(f["t"][d["mask"]], d["e"], d["n"], d["alt"], d["yaw"], d["pitch"], d["roll"])
                y = r["power_db"] - f["nf"] - f["c0"]
                clean = (r["quality_db"] >= Q_CLEAN) & (r["power_db"] < f["psat"] - SAT_MARGIN)
                clear = clean & (posterior_blocked(pooled, y, mu, d["el_deg"], d["logd"]) < 0.5)
                be, bn, br, _ = bin_residuals(f["t"][d["mask"]][clear], d["e"][clear], d["n"][clear], (y - mu)[clear])
                _, g_, c_ = variogram(be, bn, br, edges)
                acc[0] += np.nan_to_num(g_ * c_)
                acc[1] += c_
        with np.errstate(invalid="ignore"):
            return acc[0] / acc[1]

    near = (hc <= 100) & (vg_cnt > 20)
    vscore = []
    for Lc in (10.0, 15.0, 20.0, 25.0, 30.0, 40.0):
        trial = json.loads(json.dumps(params))
        trial["shadowing"]["corr_m"] = Lc
        g_t = twin_vario(trial)
        # the twin's std scaled so that the sills (60..100 m) agree, then the shape compared
        sill_r = np.nanmean(gam_pool[(hc >= 60) & (hc <= 100)])
        sill_t = np.nanmean(g_t[(hc >= 60) & (hc <= 100)])
        scale = sill_r / max(sill_t, 1e-6)
        vscore.append((float(np.nansum((g_t[near] * scale - gam_pool[near]) ** 2)), Lc, float(scale)))
    vbest = min(vscore)
    # Reported only: the scores do not single out a value (the paths' geometry, not the field, shapes the
    # binned variogram beyond ~40 m); the twin keeps the direct variogram fit, which compare() re-measures.
    ch_eff = chmod.AfarChannel((0.0, 0.0), params, seed=0)
    eff_std = ch_eff.shadowing_std_db()
    params["shadowing"]["effective_std_db_at_40m_100m"] = round(eff_std, 2)
    params["fit"] = {
        "source": "bench/calibrate_twin.py on " + ", ".join(f["name"] for f in testbed),
        "pooled": {"exponent": pooled["exponent"], "pattern_depth_db": pooled["depth_db"],
                   "pattern_sharpness": pooled["sharpness"], "clear_std_db_with_fast": pooled["std_db"],
                   "block_db": pooled["block_db"], "block_std_db": pooled["block_std_db"],
                   "block_probability_at_deg": {str(a): float(p_block(pooled, a)) for a in (5, 10, 20, 30, 45, 60)},
                   "link_db": pooled["link_db"], "variogram": vpool, "fast_moving_std_db": fast_move,
                   "fast_hover_std_db": fast_hover, "fast_lag1_hover": lag1_h, "fast_lag1_moving": lag1_m,
                   "plateau_over_floor_db": plateau, "noise_floor_power_db": nfs.tolist(),
                   "power_offset_db": offsets.tolist(), "yaw_harmonics": harmonics,
                   "block_corr_candidates_m": cand, "block_corr_scores": scores,
                   "lost_persistence_real": real_pers.tolist(), "effective_shadow_std_db": eff_std,
                   "interference_share_real": real_flick, "interference_scores": iscore,
                   "corr_indirect_scores": vscore},
        "per_flight": table,
    }
    tobit_pool = pooled["std_db"]
    # ---- print the table
    print("\nper flight (exponent, clear std and link fitted per flight with the pooled mixture; vstd, L: variogram "
          "of 1-s clear residuals)")
    print(f"{'flight':24s} {'n':>5s} {'link':>6s} {'std':>5s} {'vstd':>5s} {'L m':>5s} {'fastH':>5s} {'fastM':>5s} "
          f"{'blk':>5s} {'floor':>6s} {'plat':>5s} {'lost':>5s} {'art1':>5s} {'art2':>5s}")
    for t in table:
        fh = t["fast_hover"]["std_db"] if t["fast_hover"] else float("nan")
        fm = t["fast_moving"]["std_db"] if t["fast_moving"] else float("nan")
        print(f"{t['flight']:24s} {t['exponent']:5.2f} {t['link_db']:6.1f} {t['clear_std_db']:5.1f} {t['vario_std_db']:5.1f} "
              f"{t['corr_m']:5.1f} {fh:5.2f} {fm:5.2f} {t['blocked_frac']:5.2f} {t['noise_floor_power_db']:6.1f} "
              f"{t['plateau_over_floor_db']:5.1f} {t['lost_frac']:5.2f} {t['artefact_clean_but_weak']:5.2f} "
              f"{t['artefact_poor_quality_strong_power']:5.2f}" + ("" if t["reality"] else "  (AERPAW emulator: not used)"))
    print("(blk: clean readings in the blocked state; art1: clean quality at a power the physics forbids; art2: "
          "noise-like quality at a strong power; both artefacts are left out of the fit)")
    print(f"{'pooled (4 testbed)':24s} {pooled['exponent']:5.2f} {links.mean():6.1f} {tobit_pool:5.1f} {vpool['std_db']:5.1f} "
          f"{vpool['corr_m']:5.1f} {fast_hover:5.2f} {fast_move:5.2f} {'':5s} {'':6s} {plateau:5.1f}")
    print(f"\npattern: null {pooled['depth_db']:.1f} dB straight up, |sin el|^{pooled['sharpness']:.1f} per end "
          f"({pattern_at(pooled, 30):.1f} dB at 30 deg, {pattern_at(pooled, 60):.1f} at 60, {pattern_at(pooled, 80):.1f} at 80); clear-LoS shadowing {clear_std:.1f} dB over {vpool['corr_m']:.0f} m; "
          f"blocked: -{pooled['block_db']:.1f} dB (std {pooled['block_std_db']:.1f}), P(blocked) "
          + ", ".join(f"{a} deg {p_block(pooled, a):.2f}" for a in (5, 10, 20, 30, 45)) +
          f"; blockage correlation {block_corr:.0f} m (scores {np.round(scores, 3).tolist()})")
    print(f"clear-state correlation: {params['shadowing']['corr_m']:.0f} m from the records' variogram (indirect check, "
          f"the twin's variogram along the same paths vs the records' for 10..40 m: scores "
          f"{[round(v[0], 1) for v in vscore]})")
    print(f"effective shadowing std at 40 m altitude, 100 m out: {eff_std:.1f} dB; fast fading moving "
          f"{fast_move:.2f} dB, hover {fast_hover:.2f} dB (tau {tau:.2f} s), corr {corr_fast:.3f} m")
    itf = params["receiver"]["interference"]
    print(f"interference episodes: {100 * itf['duty']:.0f} % of the time, mean {itf['mean_s']:.1f} s, INR "
          f"{itf['inr_db_mean']:.0f} +- {itf['inr_db_std']:.0f} dB (noise-like quality at strong power: real "
          f"{real_flick:.3f}, twin {best[2]:.3f} of the readings)")
    print(f"per-flight exponent {exps.mean():.2f} +- {exps.std(ddof=1):.2f} (drawn per flight around the pooled "
          f"{pooled['exponent']:.2f}); Ec/N0 at 100 m {params['path_loss']['link_ref_db_mean']:.1f} +- "
          f"{params['path_loss']['link_ref_db_std']:.1f} dB")
    print(f"heading harmonics (dB) {np.round(harmonics, 2).tolist()}; noise {noise_dbfs:.1f} dBFS; power offset "
          f"{offsets.mean():.1f} +- {offsets.std(ddof=1):.1f} dB; link {links.mean():.1f} +- {links.std(ddof=1):.1f} dB")

    if not args.no_write:
        Path(args.json).write_text(json.dumps(params, indent=1) + "\n")
        print(f"wrote {args.json}")

    # ---- comparison with the twin along the same paths
    comparison = compare(testbed, dt, params, pooled, out, args.seeds, gam_pool, vg_cnt, hc, real_pers)
    summary = {"params": params, "comparison": comparison, "seconds": time.time() - t_start}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    print(f"wrote {out}/*.png and summary.json in {time.time() - t_start:.0f} s")
    return 0


def compare(testbed, datas, params, pooled, out, seeds, gam_pool, cnt_pool, hc, real_pers):
    """Run the reading-level twin along each real path (its own link and power offset, the pooled shape) and
    compare with the records: power and loss vs distance, residual spread, variogram, persistence of the
    losses, the overhead null. Writes the PNGs; returns the figures."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fitp = params["fit"]["pooled"]
    bins = np.array([0, 10, 20, 30, 40, 60, 80, 100, 130, 160, 200, 250, 300, 400.0])
    bc = 0.5 * (bins[:-1] + bins[1:])
    res = {"flights": []}
    fig1, ax1 = plt.subplots(2, 2, figsize=(12, 9))
    fig2, ax2 = plt.subplots(2, 2, figsize=(12, 9))
    fig3, ax3 = plt.subplots(1, 3, figsize=(17, 4.8))
    fig4, ax4 = plt.subplots(1, 2, figsize=(12, 4.5))
    twin_resid, real_resid = [], []
    edges = np.arange(0.0, 155.0, 5.0)
    vg_t = [np.zeros(hc.size), np.zeros(hc.size)]
    pers_t = []
    eb = np.arange(0, 95, 5.0)
    ebc = 0.5 * (eb[:-1] + eb[1:])
    for k, (f, d) in enumerate(zip(testbed, datas)):
        m = d["mask"]
        hd = f["hd"][m]
        P, Q = f["P"][m], f["Q"][m]
        mu = mean_for(f, d, pooled, k)
        tw_P, tw_Q = [], []
        for s in range(seeds):
            ch = chmod.AfarChannel(f["rover"], params, seed=1000 * k + s, link_db=pooled["link_db"][k],
                                   exponent=pooled["exponent"], power_offset_db=fitp["power_offset_db"][k])
            r = ReadingTwin(ch).readings(f["t"][m], d["e"], d["n"], d["alt"], d["yaw"], d["pitch"], d["roll"])
            tw_P.append(r["power_db"])
            tw_Q.append(r["quality_db"])
            y = r["power_db"] - f["nf"] - f["c0"]
            clean = (r["quality_db"] >= Q_CLEAN) & (r["power_db"] < f["psat"] - SAT_MARGIN)
            clear = clean & (posterior_blocked(pooled, y, mu, d["el_deg"], d["logd"]) < 0.5)
            twin_resid.append((y - mu)[clean])
            be, bn, br, _ = bin_residuals(f["t"][m][clear], d["e"][clear], d["n"][clear], (y - mu)[clear])
            _, g_, c_ = variogram(be, bn, br, edges)
            vg_t[0] += np.nan_to_num(g_ * c_)
            vg_t[1] += c_
            pers_t.append(lost_persistence(f["t"][m], d["e"], d["n"], r["quality_db"] < Q_LOST))
        tw_P, tw_Q = np.array(tw_P), np.array(tw_Q)
        y = P - f["nf"] - f["c0"]
        clean = (Q >= Q_CLEAN) & (P < f["psat"] - SAT_MARGIN) & consistent(f, P)
        real_resid.append((y - mu)[clean])
        b = np.digitize(hd, bins) - 1
        rowsP, rowsL = [], []
        for i in range(bc.size):
            sel = b == i
            if sel.sum() < 30:
                rowsP.append([np.nan] * 6)
                rowsL.append([np.nan, np.nan])
                continue
            rowsP.append([*np.percentile(P[sel], [10, 50, 90]), *np.percentile(tw_P[:, sel], [10, 50, 90])])
            rowsL.append([np.mean(Q[sel] < Q_LOST), np.mean(tw_Q[:, sel] < Q_LOST)])
        rowsP, rowsL = np.array(rowsP), np.array(rowsL)
        a = ax1.flat[k]
        a.fill_between(bc, rowsP[:, 0], rowsP[:, 2], color="C0", alpha=0.25, label="real 10-90 %")
        a.plot(bc, rowsP[:, 1], "C0o-", label="real median")
        a.fill_between(bc, rowsP[:, 3], rowsP[:, 5], color="C1", alpha=0.25, label=f"twin 10-90 % ({seeds} seeds)")
        a.plot(bc, rowsP[:, 4], "C1s--", label="twin median")
        a.set_title(f["name"] + " (twin along the same path)")
        a.set_xlabel("horizontal distance to the rover (m)")
        a.set_ylabel("power_db")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
        a = ax2.flat[k]
        a.plot(bc, rowsL[:, 0], "C0o-", label="real")
        a.plot(bc, rowsL[:, 1], "C1s--", label="twin")
        a.set_title(f["name"] + ": share of readings with quality < 60")
        a.set_xlabel("horizontal distance (m)")
        a.set_ylim(-0.02, 1.02)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
        inner, ring = hd < 20, (hd >= 20) & (hd < 40)
        ok_r, ok_t = Q >= Q_CLEAN, tw_Q >= Q_CLEAN
        null_real = (float(np.median(P[inner & ok_r]) - np.median(P[ring & ok_r]))
                     if (inner & ok_r).sum() > 30 and (ring & ok_r).sum() > 30 else None)
        null_twin = (float(np.median(tw_P[:, inner][ok_t[:, inner]]) - np.median(tw_P[:, ring][ok_t[:, ring]]))
                     if (inner & ok_r).sum() > 30 and (ring & ok_r).sum() > 30 else None)
        lost_r, lost_t = float(np.mean(Q < Q_LOST)), float(np.mean(tw_Q < Q_LOST))
        el = d["el_deg"]
        mr, mt = [], []
        for lo, hi in zip(eb[:-1], eb[1:]):
            sel = (el >= lo) & (el < hi)
            mr.append(np.median(P[sel & ok_r]) if (sel & ok_r).sum() > 30 else np.nan)
            mt.append(np.median(tw_P[:, sel][ok_t[:, sel]]) if (sel & ok_r).sum() > 30 and ok_t[:, sel].any() else np.nan)
        top = np.nanmax(mr)
        ax4[0].plot(ebc, np.array(mr) - top, f"C{k}o-", label=f["name"][9:] + " real")
        ax4[0].plot(ebc, np.array(mt) - top, f"C{k}s--", alpha=0.7, label=f["name"][9:] + " twin")
        res["flights"].append({"flight": f["name"], "null_real_db": null_real, "null_twin_db": null_twin,
                               "lost_real": lost_r, "lost_twin": lost_t, "bins_m": bins.tolist(),
                               "median_power_real": rowsP[:, 1].tolist(), "median_power_twin": rowsP[:, 4].tolist(),
                               "p10_real": rowsP[:, 0].tolist(), "p10_twin": rowsP[:, 3].tolist(),
                               "p90_real": rowsP[:, 2].tolist(), "p90_twin": rowsP[:, 5].tolist(),
                               "lost_real_by_h": rowsL[:, 0].tolist(), "lost_twin_by_h": rowsL[:, 1].tolist()})
        fmt = (lambda v: "n/a" if v is None else f"{v:+.1f}")
        print(f"  {f['name']}: overhead null (clean power <20 m minus 20-40 m ring) real {fmt(null_real)} dB, "
              f"twin {fmt(null_twin)} dB; quality<60 real {lost_r:.2f}, twin {lost_t:.2f}")
    ax4[0].set_xlabel("elevation of the drone seen from the rover (deg)")
    ax4[0].set_ylabel("median clean power_db re the real maximum (dB)")
    ax4[0].set_title("overhead null: power against elevation")
    ax4[0].grid(alpha=0.3)
    ax4[0].legend(fontsize=6, ncol=2)
    elv = np.linspace(0, 90, 181)
    pat = params["pattern"]
    ax4[1].plot(elv, -pat["depth_db"] * np.abs(np.sin(np.radians(elv))) ** pat["sharpness"], label="fitted")
    ax4[1].plot(elv, 2 * chmod.dipole_db(np.radians(elv)), ":", label="two half-wave dipoles")
    ax4[1].set_ylim(-30, 1)
    ax4[1].legend()
    ax4[1].set_xlabel("elevation (deg)")
    ax4[1].set_ylabel("both antennas' pattern (dB)")
    ax4[1].set_title(f"fitted pattern: -{pat['depth_db']:.1f} dB |sin el|^{pat['sharpness']:.1f}")
    ax4[1].grid(alpha=0.3)
    for fig, name in ((fig1, "power_vs_distance"), (fig2, "pilot_lost_vs_distance"), (fig4, "null_overhead")):
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=90)
    rr, rt = np.concatenate(real_resid), np.concatenate(twin_resid)
    hb = np.linspace(-50, 30, 81)
    ax3[0].hist(rr, hb, density=True, alpha=0.5, label=f"real (std {rr.std():.1f} dB)")
    ax3[0].hist(rt, hb, density=True, alpha=0.5, label=f"twin (std {rt.std():.1f} dB)")
    ax3[0].set_yscale("log")
    ax3[0].set_xlabel("clean readings around the fitted mean (dB)")
    ax3[0].set_title("residual spread (blocked state: the left shoulder)")
    ax3[0].legend()
    with np.errstate(invalid="ignore"):
        gt = vg_t[0] / vg_t[1]
    vt = fit_variogram(hc, gt, vg_t[1])
    vp = fitp["variogram"]
    ax3[1].plot(hc, gam_pool, "C0o-", label="real (4 flights pooled)")
    ax3[1].plot(hc, gt, "C1s--", label="twin along the same paths")
    ax3[1].plot(hc, vp["nugget_db2"] + vp["std_db"] ** 2 * (1 - np.exp(-hc / vp["corr_m"])), "k:",
                label=f"fit: std {vp['std_db']:.1f} dB, L {vp['corr_m']:.0f} m")
    ax3[1].set_xlabel("separation of 1-s bins (m)")
    ax3[1].set_ylabel("semivariance (dB^2)")
    ax3[1].set_title("spatial correlation of clear-state residuals")
    ax3[1].grid(alpha=0.3)
    ax3[1].legend(fontsize=8)
    lags = [2, 5, 10, 20, 40]
    tp = np.nanmean(pers_t, axis=0)
    ax3[2].plot(lags, real_pers, "C0o-", label="real")
    ax3[2].plot(lags, tp, "C1s--", label="twin")
    ax3[2].set_xscale("log")
    ax3[2].set_xlabel("distance further along the path (m)")
    ax3[2].set_ylabel("P(still lost | lost)")
    ax3[2].set_title(f"persistence of losses (blockage corr {params['shadowing']['block_corr_m']:.0f} m)")
    ax3[2].set_ylim(0, 1)
    ax3[2].grid(alpha=0.3)
    ax3[2].legend()
    fig3.tight_layout()
    fig3.savefig(out / "residuals_variogram.png", dpi=90)
    res.update({"residual_std_real_db": float(rr.std()), "residual_std_twin_db": float(rt.std()),
                "residual_p5_real_db": float(np.percentile(rr, 5)), "residual_p5_twin_db": float(np.percentile(rt, 5)),
                "variogram_real": vp, "variogram_twin": vt, "lost_persistence_real": list(map(float, real_pers)),
                "lost_persistence_twin": list(map(float, tp))})
    print(f"  clean-reading residuals: std real {rr.std():.1f} dB, twin {rt.std():.1f} dB; 5th percentile real "
          f"{np.percentile(rr, 5):.1f}, twin {np.percentile(rt, 5):.1f} dB")
    print(f"  variogram (clear state): real std {vp['std_db']:.1f} dB L {vp['corr_m']:.0f} m; twin std {vt['std_db']:.1f} dB "
          f"L {vt['corr_m']:.0f} m; loss persistence at {lags} m: real {np.round(real_pers, 2).tolist()}, twin "
          f"{np.round(tp, 2).tolist()}")
    plt.close("all")
    return res


if __name__ == "__main__":
    sys.exit(main())

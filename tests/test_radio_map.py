"""The radio maps: the default preset's posterior against a direct solve, online updates against a batch build,
localisation on a synthetic field against the Cramer-Rao bound, the fall-back with no sample, the background
refit, and the paper preset's published GP and estimate rule."""
import math
import threading
import time

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from afar_blocks.core.bound import position_crlb
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.pathloss import AFAR_PATTERN, features
from afar_blocks.core.radio_map import (BackgroundRefit, PaperRadioMap, PhysicsRadioMap, make_radio_map,
                                        map_config)

F = AFAR_FIELD
TX = (205.0, 140.0)   # ENU of a synthetic transmitter inside the drone box


def synthetic(n=200, seed=0, tx=TX, sig_s=5.0, corr=60.0, sig_e=4.0, p0=60.0, exponent=2.6, alt=40.0,
              lawnmower=True, censor_below=None, pattern_amp=1.0):
    """Samples of a drone flying a lawnmower (or random points) over the drone box, drawn from the default
    preset's own model: P0 - 10 n log10 d + pattern + exponential GP shadowing + white noise."""
    rng = np.random.default_rng(seed)
    if lawnmower:
        s = np.linspace(0, 1, n)
        legs = 6
        leg = np.minimum((s * legs).astype(int), legs - 1)
        frac = s * legs - leg
        e = 15 + 270 * np.where(leg % 2 == 0, frac, 1 - frac)
        nn = 15 + 240 * leg / (legs - 1)
    else:
        e = rng.uniform(10, 290, n)
        nn = rng.uniform(10, 260, n)
    h = np.full(n, alt)
    u, g = features([tx[0]], [tx[1]], e, nn, h, AFAR_PATTERN, 1.5)
    P = np.c_[e, nn, h]
    D = np.sqrt(((P[:, None] - P[None]) ** 2).sum(-1))
    K = sig_s**2 * np.exp(-D / corr) + 1e-9 * np.eye(n)
    y = p0 + exponent * u[0] + pattern_amp * g[0] + np.linalg.cholesky(K) @ rng.standard_normal(n) + sig_e * rng.standard_normal(n)
    lat, lon = F.frame.to_latlon(e, nn)
    out = []
    for i in range(n):
        kind = "measured"
        bound = math.nan
        if censor_below is not None and y[i] < censor_below:
            kind, bound = "censored", censor_below
        out.append({"t_start": float(i), "t_end": i + 0.9, "lat": float(lat[i]), "lon": float(lon[i]), "alt_m": alt,
                    "power_db": float(y[i]), "power_var": 1.0, "quality_mean": 72.0, "quality_var": 0.2, "n": 30,
                    "accepted": True, "reason": "synthetic", "kind": kind, "bound_db": bound})
    return out, (e, nn, h, y)


def test_posterior_equals_a_direct_dense_solve():
    """Per candidate, the map's marginal likelihood (coefficients integrated out in whitened form from running
    sums) equals scipy's multivariate normal density of y under N(X m, K + X S X^T), up to a constant."""
    samples, (e, n, h, y) = synthetic(40, seed=3, lawnmower=False)
    for a_sd in (0.0, 0.5):
        cfg = map_config("default", {"p0_sd_db": 30.0, "n_lim": None, "a_lim": None, "a_sd": a_sd, "hyp": []})
        m = PhysicsRadioMap(cfg)
        for s in samples:
            m.add_sample(s)
        ll, _ = m.log_posterior()
        P = np.c_[e, n, h]
        D = np.sqrt(((P[:, None] - P[None]) ** 2).sum(-1))
        K = cfg.sig_s_db**2 * np.exp(-D / cfg.corr_m) + cfg.sig_e_db**2 * np.eye(y.size)
        idx = np.random.default_rng(0).choice(ll.size, 6, replace=False)
        direct = []
        for c in idx:
            u, g = features([m.cand_e[c]], [m.cand_n[c]], e, n, h, AFAR_PATTERN, cfg.tx_h_m)
            X = np.c_[np.ones(y.size), u[0], g[0]]
            mean = X @ np.array([0.0, cfg.n0, cfg.a0])
            S = np.diag([cfg.p0_sd_db**2, cfg.n_sd**2, a_sd**2])
            direct.append(multivariate_normal(mean, K + X @ S @ X.T).logpdf(y))
        direct = np.array(direct)
        # differences between candidates: the constants (log det K, log det S) cancel
        assert np.allclose(ll[idx] - ll[idx[0]], direct - direct[0], atol=1e-6)


def test_online_updates_equal_a_batch_build():
    samples, _ = synthetic(150, seed=4, censor_below=-5.0)
    sat = dict(samples[75], kind="saturated", bound_db=samples[75]["power_db"])
    samples = samples[:75] + [sat] + samples[76:]
    assert any(s["kind"] == "censored" for s in samples)
    exact = {"store_dtype": "float64"}
    online = make_radio_map("default", exact)
    for s in samples:
        online.add_sample(s)
    batch = make_radio_map("default", exact)
    batch._batch_add(samples)
    assert online.n_measured == batch.n_measured and online.n_bounds == batch.n_bounds
    l1, b1 = online.log_posterior()
    l2, b2 = batch.log_posterior()
    assert np.allclose(l1 - l1.max(), l2 - l2.max(), atol=1e-6)
    assert np.allclose(b1, b2, atol=1e-8)
    for view in ("drone", "rover"):
        mu1, sd1 = online.predict(view)
        mu2, sd2 = batch.predict(view)
        assert np.allclose(mu1, mu2, atol=1e-8) and np.allclose(sd1, sd2, atol=1e-8)
    e1, e2 = online.estimate(), batch.estimate()
    assert abs(e1["lat"] - e2["lat"]) < 1e-9 and abs(e1["sigma_m"] - e2["sigma_m"]) < 1e-6
    # the default stores the whitened regressors in float32 (half the memory): the posterior moves by less
    # than 0.01 nats (float32 keeps 7 digits of terms summed over 150 samples) and the estimate by < 1 cm
    lite = make_radio_map("default")
    for s in samples:
        lite.add_sample(s)
    l3, _ = lite.log_posterior()
    top = l1 > l1.max() - 20
    assert np.max(np.abs((l3 - l3.max()) - (l1 - l1.max()))[top]) < 0.01
    e3 = lite.estimate()
    assert distance_m(e1["lat"], e1["lon"], e3["lat"], e3["lon"]) < 0.01


def test_localises_a_synthetic_transmitter_within_the_cramer_rao_bound():
    samples, (e, n, h, y) = synthetic(300, seed=5)
    m = make_radio_map("default")
    for s in samples:
        m.add_sample(s)
    est = m.estimate()
    te, tn = TX
    err = math.hypot(est["e_m"] - te, est["n_m"] - tn)
    crlb = position_crlb(e, n, h, te, tn, exponent=2.6, sigma_s_db=5.0, corr_m=60.0, sigma_w_db=4.0,
                         pattern=AFAR_PATTERN, tx_h=1.5)
    # the bound is an RMS over draws; one draw is within 3 x the bound (plus the 2.5 m grid) except in ~1 %
    assert err <= 3 * crlb + 2.5, (err, crlb)
    # sigma_m is an honest spread: not an order of magnitude below the bound, nor far above it
    assert 0.5 * crlb <= est["sigma_m"] <= 10 * crlb + 5, (est["sigma_m"], crlb)
    # the path-loss exponent comes back within 3 of its posterior standard deviations (at the MAP position)
    # (and the samples have narrowed its prior, sd 1, clearly)
    assert abs(est["exponent"] - 2.6) < 3 * est["exponent_sd"] and est["exponent_sd"] < 0.75


def test_transmitter_outside_the_drone_box_is_found_there():
    tx = (120.0, 330.0)        # in the rover box's northern strip, ~60 m north of the drone box
    assert not F.drone_box.contains(*F.frame.to_latlon(*tx))
    samples, _ = synthetic(300, seed=6, tx=tx)
    m = make_radio_map("default")
    for s in samples:
        m.add_sample(s)
    est = m.estimate()
    assert est["n_m"] > 270.0                       # north of the drone box (its north edge is at ~270 m)
    assert math.hypot(est["e_m"] - tx[0], est["n_m"] - tx[1]) < 30.0


def test_no_sample_gives_the_rover_box_centre_with_its_spread():
    m = make_radio_map("default")
    est = m.estimate()
    clat, clon = F.rover_box.centre
    w, hgt = F.rover_box.size_m()
    assert distance_m(clat, clon, est["lat"], est["lon"]) < 2.0
    # RMS distance of a uniform box from its centre: sqrt((w^2 + h^2) / 12) = 115 m
    assert abs(est["sigma_m"] - math.sqrt((w * w + hgt * hgt) / 12)) < 3.0
    mu, sd = m.predict("drone")
    assert np.isnan(mu).all() and np.isfinite(sd).all()
    # samples that are not accepted change nothing
    assert not m.add_sample({"accepted": False, "lat": clat, "lon": clon, "alt_m": 40.0, "power_db": 1.0})
    p = make_radio_map("paper").estimate()
    assert distance_m(clat, clon, p["lat"], p["lon"]) < 2.0 and p["sigma_m"] > 100


def test_background_refit_never_blocks_updates_and_swaps_in():
    samples, _ = synthetic(260, seed=7, sig_s=8.0, sig_e=2.0)

    class Holder:
        lock = threading.Lock()
        map = make_radio_map("default", {"refit": True, "refit_params": "all"})

    for s in samples[:200]:
        Holder.map.add_sample(s)
    before = dict(Holder.map.hyper)
    r = BackgroundRefit(Holder)
    assert r.start()
    t0 = time.perf_counter()
    waits = []
    for s in samples[200:]:                       # updates go on while the refit runs
        a = time.perf_counter()
        with Holder.lock:
            Holder.map.add_sample(s)
        waits.append(time.perf_counter() - a)
    r.join(30)
    assert not r.running and r.last_error is None and r.n_done == 1
    assert Holder.map.n_measured == 260            # the samples added meanwhile were replayed onto the new map
    assert Holder.map.hyper != before
    # the field was drawn with 8 dB shadowing and 2 dB white: the refit moves the spreads that way
    assert Holder.map.hyper["sig_s_db"] > before["sig_s_db"]
    assert time.perf_counter() - t0 < 30
    # a batch rebuild with the new hyperparameters equals the swapped-in map (to float32 storage: 0.01 nats)
    ref = Holder.map.rebuilt(Holder.map.hyper)
    a, b = ref.log_posterior()[0], Holder.map.log_posterior()[0]
    top = a > a.max() - 20
    assert np.max(np.abs((a - a.max()) - (b - b.max()))[top]) < 0.01


def test_paper_preset_is_the_published_gp():
    m = PaperRadioMap(map_config("paper"))
    k = m.kernel()
    p = k.get_params()
    assert p["k1__k1__constant_value"] == 1.0 and p["k1__k2__length_scale"] == 0.00276
    assert tuple(p["k1__k2__length_scale_bounds"]) == (0.001, 0.004) and p["k2__noise_level"] == 0.33
    assert m.views["drone"]["lat"].shape == (50, 50) and m.views["rover"]["lat"].shape == (50, 50)
    samples, _ = synthetic(25, seed=8, lawnmower=False)
    for s in samples:
        m.add_sample(s)
    assert m.n_measured == 25 and m.gp.n_features_in_ == 2
    # the GP is fitted on degrees with the readings offset by +50 dB
    assert np.allclose(m.gp.y_train_, np.array([s["power_db"] for s in samples]) + 50.0)
    est = m.estimate()
    mu, sd = m.predict("rover")
    v = m.views["rover"]
    k0 = np.unravel_index(np.argmax(mu - 2 * sd), mu.shape)
    # refined on a 10 x 10 grid of 1e-5 degrees around the coarse argmax: within 4.5e-5 degrees of it
    assert abs(est["lat"] - v["lat"][k0]) <= 4.5e-5 + 1e-12 and abs(est["lon"] - v["lon"][k0]) <= 4.5e-5 + 1e-12
    off = (np.arange(10) - 4.5) * 1e-5
    la, lo = np.meshgrid(v["lat"][k0] + off, v["lon"][k0] + off, indexing="ij")
    mu2, sd2 = m._predict_ll(la, lo)
    j = np.unravel_index(np.argmax(mu2 - 2 * sd2), mu2.shape)
    assert est["lat"] == la[j] and est["lon"] == lo[j]


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="unknown radio map preset"):
        make_radio_map("best")
    with pytest.raises(ValueError, match="unknown radio map option"):
        make_radio_map("default", {"sigma": 3})
    with pytest.raises(ValueError, match="positive"):
        make_radio_map("default", {"corr_m": 0})
    with pytest.raises(ValueError, match="pattern"):
        make_radio_map("default", {"pattern": "isotropic"})
    with pytest.raises(ValueError, match="hyp"):
        make_radio_map("default", {"hyp": [[1.0, math.nan]]})
    with pytest.raises(ValueError, match="hyp"):
        make_radio_map("default", {"hyp": [[1.0, 0.0]]})
    with pytest.raises(ValueError, match="hyp_w"):
        make_radio_map("default", {"hyp": [[1, 1], [0, 0.25]], "hyp_w": [1.0]})


def test_sigma_m_is_the_tempered_posterior_spread_and_leaves_the_estimate_alone():
    """sigma_temper only widens the reported spread (the posterior to the power 1/T, T = 2 by default); the
    position is the untempered credible peak's, so it must not move at all."""
    samples, _ = synthetic(150, seed=7)
    maps = {t: make_radio_map("default", {"sigma_temper": t}) for t in (1.0, 2.0)}
    for m in maps.values():
        for s in samples:
            m.add_sample(s)
    e1, e2 = maps[1.0].estimate(), maps[2.0].estimate()
    assert e1["lat"] == e2["lat"] and e1["lon"] == e2["lon"]
    ll, _ = maps[1.0].log_posterior()
    cand_e, cand_n = maps[1.0].cand_e, maps[1.0].cand_n
    for t, est in ((1.0, e1), (2.0, e2)):
        w = np.exp((ll - ll.max()) / t)
        w /= w.sum()
        want = math.sqrt(w @ ((cand_e - est["e_m"]) ** 2 + (cand_n - est["n_m"]) ** 2))
        assert abs(est["sigma_m"] - want) < 1e-6 * max(want, 1.0), (t, est["sigma_m"], want)
    assert e2["sigma_m"] > e1["sigma_m"]
    with pytest.raises(ValueError):
        make_radio_map("default", {"sigma_temper": 0.0})


def test_model_hypotheses_are_an_average_that_finds_the_right_world():
    """The default mixes two worlds per candidate (``hyp``): the calibrated one (the AFAR pattern's null,
    shadowing 5 dB + 4 dB white) and a clean one (no null, both spreads x 0.25). The mixture is the log of the
    weighted sum of each hypothesis' marginal likelihood (checked against maps holding one each); on data drawn
    from either world the most probable candidate takes that world, and the estimate is within 3 x the bound
    (+ the 2.5 m grid) as for a map that knows it."""
    for amp, k in ((1.0, 1.0), (0.0, 0.25)):
        samples, (e, n, h, y) = synthetic(250, seed=11, pattern_amp=amp, sig_s=5.0 * k, sig_e=4.0 * k)
        maps = {"mix": make_radio_map("default", {"store_dtype": "float64", "hyp_w": [0.7, 0.3]})}
        for key, pair in (("w1", [1.0, 1.0]), ("w0", [0.0, 0.25])):
            maps[key] = make_radio_map("default", {"store_dtype": "float64", "hyp": [pair]})
        for m in maps.values():
            m._batch_add(samples)
        l1, _ = maps["w1"].log_posterior()
        l0, _ = maps["w0"].log_posterior()
        lm, beta = maps["mix"].log_posterior()
        want = np.logaddexp(l1 + math.log(0.7), l0 + math.log(0.3))
        assert np.allclose(lm - lm.max(), want - want.max(), atol=1e-6)
        est = maps["mix"].estimate()
        assert est["pattern_amp"] == amp and maps["mix"].spread_scale() == k
        te, tn = TX
        crlb = position_crlb(e, n, h, te, tn, exponent=2.6, sigma_s_db=5.0 * k, corr_m=60.0, sigma_w_db=4.0 * k,
                             pattern=AFAR_PATTERN if amp else None, tx_h=1.5)
        assert math.hypot(est["e_m"] - te, est["n_m"] - tn) <= 3 * crlb + 2.5, (amp, est, crlb)
        # the kriged power map's spread follows the world: x k against the calibrated world's
        _, sd = maps["mix"].predict("drone")
        _, sd1 = maps["w1"].predict("drone")
        assert np.allclose(sd, k * sd1)

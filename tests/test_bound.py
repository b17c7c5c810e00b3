"""The Cramér-Rao bound: it scales as the physics says, and an efficient estimator reaches it."""
import numpy as np
from scipy.optimize import least_squares

from afar_blocks.core import bound


def _circle(n=40, r=60.0, h=40.0):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return r * np.cos(a), r * np.sin(a), np.full(n, h)


def test_bound_scales_with_noise_and_samples():
    e, n, h = _circle()
    kw = dict(exponent=2.0, corr_m=1e-6, sigma_w_db=0.0)
    b1 = bound.position_crlb(e, n, h, 5.0, -3.0, sigma_s_db=1.0, **kw)
    b2 = bound.position_crlb(e, n, h, 5.0, -3.0, sigma_s_db=2.0, **kw)
    assert np.isfinite(b1) and abs(b2 / b1 - 2.0) < 1e-6  # linear in the noise std
    # white errors: four times the samples on the same circle halves the bound
    e4, n4, h4 = _circle(160)
    b4 = bound.position_crlb(e4, n4, h4, 5.0, -3.0, sigma_s_db=1.0, **kw)
    assert abs(b1 / b4 - 2.0) < 0.05
    # correlated shadowing: densifying the same path helps much less than independent samples would
    kwc = dict(exponent=2.0, corr_m=50.0, sigma_w_db=0.0)
    c1 = bound.position_crlb(e, n, h, 5.0, -3.0, sigma_s_db=1.0, **kwc)
    c4 = bound.position_crlb(e4, n4, h4, 5.0, -3.0, sigma_s_db=1.0, **kwc)
    assert c1 / c4 < 1.3
    assert bound.position_crlb(e[:3], n[:3], h[:3], 0, 0, sigma_s_db=1, exponent=2, corr_m=1) == float("inf")


def test_a_circle_round_the_transmitter_still_fixes_the_position():
    """Every sample at one distance: P0 and the exponent cannot be told apart (the information matrix is
    singular), but the position can. Then not knowing the exponent costs nothing, so the bound equals the one
    with the exponent known; off the centre, where the exponent matters, it costs something. The same circle
    moved by the rounding of a lat/lon round trip (~1e-7 m) must give the same bound."""
    e, n, h = _circle(40, 60.0, 40.0)
    e, n = e + 150.0, n + 130.0            # where the field's frame puts it (the old inverse failed here)
    kw = dict(exponent=2.5, sigma_s_db=5.0, corr_m=30.0, sigma_w_db=1.0, counts=np.full(40, 30.0))
    b = bound.position_crlb(e, n, h, 150.0, 130.0, **kw)
    bk = bound.position_crlb(e, n, h, 150.0, 130.0, known_exponent=True, **kw)
    assert np.isfinite(b) and abs(b - bk) < 1e-6 * bk
    rng = np.random.default_rng(3)
    bj = bound.position_crlb(e + rng.normal(0, 2e-7, 40), n + rng.normal(0, 2e-7, 40), h, 150.0, 130.0, **kw)
    assert abs(bj - b) < 1e-6 * b
    off = bound.position_crlb(e, n, h, 170.0, 130.0, **kw)
    off_k = bound.position_crlb(e, n, h, 170.0, 130.0, known_exponent=True, **kw)
    assert np.isfinite(off) and off > 1.05 * off_k


def test_ml_estimator_reaches_the_bound():
    """Small noise: the ML estimate of (x, y, P0, n) is efficient, so its RMS error over many draws matches the
    bound; 400 draws give the RMS to about +-3.5 % (1/sqrt(2*400)), so +-15 % covers it with margin."""
    rng = np.random.default_rng(7)
    # a 6 x 6 grid of samples 40 m apart at 40 m altitude, the transmitter off-centre
    g = np.arange(6) * 40.0 - 100.0
    e, n = (v.ravel() for v in np.meshgrid(g, g))
    h = np.full(e.size, 40.0)
    tx = np.array([12.0, -8.0])
    sig = 0.3
    cov = bound.shadowing_covariance(e, n, sig, 30.0)
    chol = np.linalg.cholesky(cov)
    crlb = bound.position_crlb(e, n, h, *tx, exponent=2.0, sigma_s_db=sig, corr_m=30.0)

    def mean(theta):
        d = np.sqrt((e - theta[0]) ** 2 + (n - theta[1]) ** 2 + (h - 1.5) ** 2)
        return theta[2] - 10 * theta[3] * np.log10(d)

    truth = np.array([*tx, -30.0, 2.0])
    errs = []
    for _ in range(400):
        y = mean(truth) + chol @ rng.standard_normal(e.size)
        fit = least_squares(lambda th: np.linalg.solve(chol, mean(th) - y), truth + [3, -3, 1, 0.1])
        errs.append(np.hypot(*(fit.x[:2] - tx)))
    rms = np.sqrt(np.mean(np.square(errs)))
    assert abs(rms / crlb - 1.0) < 0.15, (rms, crlb)


def test_bin_path():
    t = np.arange(0, 10, 1 / 30)
    e, n, h, c = bound.bin_path(t, t, 2 * t, np.full(t.size, 40.0), 1.0)
    assert e.size == 10 and np.all(c == 30) and np.allclose(n, 2 * e)


def test_samples_crlb_takes_the_accepted_measured_samples_by_the_mark():
    """The bound from a mission's samples is position_crlb on the accepted measured/saturated ones that ended by
    the mark, each counted by its readings; censored, rejected and late samples add nothing."""
    from afar_blocks.core.field import AFAR_FIELD
    f = AFAR_FIELD.frame
    e, n, h = _circle(40, 60.0, 40.0)
    e, n = e + 150.0, n + 130.0
    lat, lon = f.to_latlon(e, n)
    good = [{"lat": a, "lon": b, "alt_m": c, "t_end": float(k), "accepted": True, "kind": "measured", "n": 30}
            for k, (a, b, c) in enumerate(zip(lat, lon, h))]
    noise = [dict(good[0], kind="censored"), dict(good[1], accepted=False), dict(good[2], t_end=1e6)]
    model = {"exponent": 2.5, "sigma_s_db": 5.0, "corr_m": 30.0, "sigma_w_db": 1.0, "tx_h": 1.5,
             "pattern_depth_db": 20.0, "pattern_sharpness": 8.0}
    b = bound.samples_crlb(good + noise, 150.0, 130.0, model, f, until_t=1000.0)
    ref = bound.position_crlb(e, n, h, 150.0, 130.0, counts=np.full(40, 30.0), **bound.model_kwargs(model))
    assert np.isfinite(b) and abs(b - ref) < 1e-3 * ref        # (the lat/lon round trip moves the points by ~mm)
    # the pattern is part of the model: a deeper null tells more about the elevation, so the bound changes
    assert abs(bound.samples_crlb(good, 150.0, 130.0, dict(model, pattern_depth_db=0.0), f) - b) > 1e-3 * b
    assert bound.samples_crlb(good[:3], 150.0, 130.0, model, f) == float("inf")

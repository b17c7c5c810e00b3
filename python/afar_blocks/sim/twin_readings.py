"""The reading-level digital twin: the sounder's readings straight from the channel, no samples.

For the drone's true state at the reading times, :class:`ReadingTwin` gives what ``pn_sounder`` reports on
the IQ-level twin (``twin_source``), one reading per PN period (30.53/s): ``t, power_db, quality_db, snr_db,
rss_dbfs, cfo_hz, delay_samples``, as numpy arrays (or meas dicts with :func:`to_meas`).

It does not draw readings from fitted histograms: it draws the few random variables that the sounder's
correlation is made of, per reading, at the Ec/N0 the channel gives. With the correlation normalised so that
the noise on one chip-spaced lag has unit variance and N = 4095 chips (peak SNR rho = N * Ec/N0):

- the lag at the code phase: ``sqrt(rho) e^{j theta} + CN(0, 1)``; its neighbours one chip away: the pilot's
  sidelobe ``s * sqrt(rho)`` plus CN(0, 1) each;
- the strongest of the other lags (noise only, M_eff independent candidates over the oversampled search):
  ``|U|^2 = ln(M_eff) + Gumbel``; the sounder locks on whichever is larger, so a weak pilot is lost to the
  noise (quality ~44 +- 6 dB, power the noise floor) exactly as the real receiver does;
- the complex mean of the 1000 far lags: the pilot's far sidelobe ``f * sqrt(rho)`` plus CN(0, 0.76/1000)
  (the lags' noise is correlated -1/N through the m-sequence) (and, when locked on noise, the true peak itself
  with probability 1000/4095).

power_db, quality_db follow AERPAW's definitions from these; snr_db and rss_dbfs from the peak energy over
the far-lag noise energy; cfo_hz and delay_samples are the channel's true values plus estimation noise of the
size the correlation supports (uniform when the pilot is lost). Saturation is the I/Q clipper's effect on the
pilot (a table computed from the pilot itself). The constants of the pilot (s, f, M_eff, the correlation
energy) are computed from ``core.waveform`` once; ``tests/test_twin.py`` checks the result against the real
``pn_sounder`` on the IQ-level twin.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..core.waveform import AFAR_PILOT, PilotSpec
from .channel import AfarChannel
from .channels import ecn0

SOUNDER_DEFAULTS = {
    "m_noise": 4094.0,       # chip-spaced lags the peak search sees besides the pilot's
    "far_lags": 1000,        # c[2000:3000]
    "detect_threshold_db": 10.0,  # pn_sounder's detection: |peak|^2 over the lag noise variance
    "noise_lags": 4078,      # lags more than 8 chips from the peak, where the sounder measures the noise
    "power_scale_db": 0.0,   # extra dB on power_db (0: pn_sounder's convention, clean power = rss + 72.24)
    "cfo_k": 1.0,
    "delay_k": 1.0,
    "t_offset_periods": 0.5,  # a reading's time stamp: start of its window + this many periods
    "clip_far_noise": 0.07,  # share of the clipping distortion that varies per period (fitted on pn_sounder)
}


@lru_cache(maxsize=8)
def pilot_constants(spec: PilotSpec = AFAR_PILOT) -> dict:
    """The pilot's correlation constants (the sounder's template is the pilot's own pulse, so the clean
    correlation is the raised-cosine-shaped m-sequence autocorrelation): energy of one period, per-sample power,
    the sidelobe one chip away and the complex mean of the 1000 far chip-spaced lags (relative to the peak),
    the clean correlation at half-chip lags within +-2 chips (relative to the peak) and the correlation of
    the noise between those lags."""
    p = spec.period.astype(np.complex128)
    sps = spec.samples_per_chip
    ep = float(np.sum(np.abs(p) ** 2))
    c = np.fft.ifft(np.fft.fft(p) * np.conj(np.fft.fft(p)))
    cc = c[(sps * np.arange(-2, spec.chips - 2)) % p.size]  # peak at lag 0 -> index 2
    peak = cc[2].real
    half = np.arange(-4, 5) * (sps // 2)
    shape = (c[half % p.size].real / peak)
    # noise through the correlation with the pilot: its covariance between lags is the pilot's autocorrelation
    lag = half[:, None] - half[None, :]
    cov = c[lag % p.size].real / peak
    # interference is in-band: white noise through the pilot's own pulse filter at unit passband gain;
    # band_share is its total power per unit of in-band density (~ the band over the sample rate)
    h = spec.taps / np.max(np.abs(np.fft.fft(spec.taps, 8192)))
    return {
        "band_taps": tuple(h.tolist()),
        "band_share": float(np.sum(h ** 2)),
        "n_chips": spec.chips,
        "energy": ep,
        "sample_power": float(np.mean(np.abs(p) ** 2)),
        "side": float((cc[1].real + cc[3].real) / (2 * peak)),
        "far": float(np.mean(cc[2000:3000]).real / peak),
        "half_shape": tuple(shape.tolist()),
        "kappa": float(np.sum(shape ** 2)),
        "half_chol": tuple(map(tuple, np.linalg.cholesky(cov + 1e-9 * np.eye(half.size)).tolist())),
        "period_s": spec.period_s,
        "period_samples": spec.period_samples,
        "samp_rate": spec.samp_rate,
        "sps": sps,
    }


def clip_iq(x, level: float = 1.0):
    """The ADC's saturation: I and Q clipped separately at +-level."""
    return np.clip(x.real, -level, level) + 1j * np.clip(x.imag, -level, level)


@lru_cache(maxsize=8)
def _clip_table(spec: PilotSpec = AFAR_PILOT, level: float = 1.0):
    """The I/Q clipper's effect on the pilot's correlation, against the pilot's amplitude a before it (dB re
    ``level``; the carrier turning through all phases over the period, as a carrier offset makes it): the
    peak's gain, the variance of the distortion over the lags away from the peak as white-equivalent noise
    power per sample (what the sounder's noise estimate sees), and the complex mean of the far lags relative
    to the peak (the quality's denominator). One FFT of a period per tabulated amplitude."""
    p = spec.period.astype(np.complex128)
    L = p.size
    sps = spec.samples_per_chip
    nch = spec.chips
    ramp = np.exp(2j * np.pi * 97.37 * np.arange(L) / L)
    P = np.conj(np.fft.fft(p))
    e = float(np.sum(np.abs(p) ** 2))
    amps_db = np.arange(-12.0, 41.0, 1.0)
    gain, dist, far, p3, e9 = (np.empty_like(amps_db) for _ in range(5))
    k = np.arange(nch)
    away = np.abs((k + nch // 2) % nch - nch // 2) > 8
    for i, adb in enumerate(amps_db):
        a = 10 ** (adb / 20) * level
        y = clip_iq(a * p * ramp, level) * np.conj(ramp)
        cf = np.fft.ifft(np.fft.fft(y) * P)
        c = cf[::sps]  # chip-spaced lags, peak at 0
        e9[i] = 10 * np.log10(np.sum(np.abs(cf[(np.arange(-4, 5) * (sps // 2)) % L]) ** 2) / abs(cf[0]) ** 2)
        pk = c[0]
        gain[i] = abs(pk) / (a * e)
        co = c[away]
        dist[i] = float(np.mean(np.abs(co - co.mean()) ** 2)) / e
        cr = np.roll(c, 2)
        far[i] = abs(np.mean(cr[2000:3000])) / abs(pk)
        p3[i] = 20 * np.log10(abs(cr[1] + cr[2] + cr[3]) / abs(pk))
    p3 -= p3[0]  # relative to an unclipped pilot
    e9 -= e9[0]
    return (amps_db + 20 * np.log10(level), 20 * np.log10(np.maximum(gain, 1e-12)),
            10 * np.log10(np.maximum(dist, 1e-30)), far, p3, e9)


def clipped_amplitude_db(amp_db, level: float = 1.0, spec: PilotSpec = AFAR_PILOT):
    """For pilot amplitudes ``amp_db`` (20 log10 a) before the clipper: the amplitude after it (dB), the
    distortion as white-equivalent noise (dBFS per sample), the far lags' mean relative to the peak and the
    change (dB) of the three-lag sum and of the energy within +-2 chips, relative to the peak."""
    a_db, g_db, d_db, far, p3, e9 = _clip_table(spec, level)
    amp_db = np.asarray(amp_db, float)
    lo = amp_db < a_db[0]
    hi = amp_db > a_db[-1]  # hard limiting: the output no longer grows
    out = np.where(lo, amp_db, np.where(hi, a_db[-1] + g_db[-1], amp_db + np.interp(amp_db, a_db, g_db)))
    dist = np.where(lo, -300.0, np.interp(amp_db, a_db, d_db))
    f = np.where(lo, far[0], np.interp(amp_db, a_db, far))
    q = np.where(lo, 0.0, np.interp(amp_db, a_db, p3))
    w = np.where(lo, 0.0, np.interp(amp_db, a_db, e9))
    return out, dist, f, q, w


def sounder_readings(ecn0_db, noise_dbfs: float, rng: np.random.Generator, *, power_offset_db: float = 0.0,
                     rx_gain_db: float = 0.0, clip: float = 1.0, cfo_hz=0.0, delay_samples=0.0, inr_db=None,
                     sounder: dict | None = None, spec: PilotSpec = AFAR_PILOT) -> dict:
    """The sounder's readings for pilots received at Ec/N0 ``ecn0_db`` (before the receiver's clipper) with
    thermal noise at ``noise_dbfs`` per complex sample (plus white interference ``inr_db`` above it, per
    reading, where given), the stream then scaled by ``power_offset_db``.

    Returns arrays power_db, quality_db, snr_db, rss_dbfs, cfo_hz, delay_samples (the last four NaN where the
    pilot is not detected, as pn_sounder gives them), detected and locked (the pilot's lag won the peak)."""
    s = dict(SOUNDER_DEFAULTS, **(sounder or {}))
    k = pilot_constants(spec)
    ecn0_db = np.atleast_1d(np.asarray(ecn0_db, float))
    n = ecn0_db.size
    nch = k["n_chips"]
    sps_db = 10 * np.log10(spec.samples_per_chip)
    # the noise (thermal + interference) per complex sample, dBFS
    nz_db = np.full(n, float(noise_dbfs))
    inr_lin = np.zeros(n)
    if inr_db is not None:
        inr_lin = 10 ** (np.nan_to_num(np.broadcast_to(np.asarray(inr_db, float), (n,)), nan=-300.0) / 10)
        nz_db = nz_db + 10 * np.log10(1.0 + inr_lin)
    # amplitude of the pilot (rx = a * period): a^2 * sample_power = thermal noise power * Ec/N0 / sps
    amp_db = noise_dbfs + ecn0_db - sps_db - 10 * np.log10(k["sample_power"])  # 20 log10(a)
    if clip > 0:
        amp_eff_db, dist_db, far_ratio, p3_db, e9_db = clipped_amplitude_db(amp_db, clip, spec)
    else:
        amp_eff_db, dist_db, far_ratio, p3_db, e9_db = (amp_db, np.full(n, -300.0), np.full(n, abs(k["far"])),
                                                        np.zeros(n), np.zeros(n))
    if clip > 0 and inr_lin.any():
        # strong interference drives the clipper: a weak pilot in it is scaled by the limiter's linear gain on
        # Gaussian input (Bussgang: P(|x| < clip) per I/Q), as is the noise, so the SNR holds but the power drops
        from scipy.special import erf
        p_ni = 10 ** (noise_dbfs / 10) * (1.0 + inr_lin * k["band_share"])
        g_b = 20 * np.log10(np.maximum(erf(clip / np.sqrt(p_ni)), 1e-6))
        amp_eff_db = amp_eff_db + g_b
        nz_db = nz_db + g_b
    rss_true = amp_eff_db + 10 * np.log10(k["sample_power"])      # the pilot's power after the clipper, dBFS
    # clipping distortion: the sounder's noise estimate sees it, the lags' random part is the noise alone
    nz_th = nz_db
    nz_db = 10 * np.log10(10 ** (nz_db / 10) + 10 ** (dist_db / 10))
    f_th = 10 ** ((nz_th - nz_db) / 10)
    # peak SNR of the correlation |a E|^2 / (sigma^2 E); normalised units: unit noise variance per lag
    rho = 10 ** ((rss_true - nz_db) / 10) * nch * spec.samples_per_chip
    sr = np.sqrt(rho)
    ph = np.exp(1j * rng.uniform(0, 2 * np.pi, n))

    def cn(var, size=n):
        return np.sqrt(var * f_th / 2) * (rng.standard_normal(size) + 1j * rng.standard_normal(size))

    # the 9 half-chip lags within +-2 chips of the code phase (index 4: the peak, 2 and 6: one chip away)
    shape = np.asarray(k["half_shape"])
    chol = np.asarray(k["half_chol"])
    w = ((rng.standard_normal((n, shape.size)) + 1j * rng.standard_normal((n, shape.size))) / np.sqrt(2) @ chol.T
         * np.sqrt(f_th)[:, None])
    lags = sr[:, None] * ph[:, None] * shape[None, :] + w
    c1, c2, c3 = lags[:, 2], lags[:, 4], lags[:, 6]
    # the m-sequence's -1 sidelobe (distorted by clipping) plus the lags' noise; the clipping distortion's own
    # far mean changes from period to period (the carrier's phase path differs): as clip_far_noise of its power
    # (the m-sequence makes the lags' noise correlated -1/N with each other: the mean of M lags has variance
    # (1 - (M - 1) / N) / M, a quarter below 1/M for M = 1000)
    far_var = (f_th + s["clip_far_noise"] * (1.0 - f_th)) / s["far_lags"] * (1.0 - (s["far_lags"] - 1) / nch)
    far = -far_ratio * sr * ph + np.sqrt(far_var / 2) * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    noise_hat = rng.chisquare(2 * s["noise_lags"], n) / (2 * s["noise_lags"])
    detected = np.abs(c2) ** 2 / noise_hat >= 10 ** (s["detect_threshold_db"] / 10)
    # the strongest of the other chip-spaced lags (noise only): max of M exponentials
    u2 = np.log(s["m_noise"]) + rng.gumbel(0.0, 1.0, n)
    u = np.sqrt(np.maximum(u2, 1e-9))
    locked = detected | (np.abs(c2) >= u)
    peak_noise = np.abs(u * np.exp(1j * rng.uniform(0, 2 * np.pi, n)) + cn(2.0))
    peak3 = np.where(locked, np.abs(c1 + c2 + c3) * 10 ** (p3_db / 20), peak_noise)
    in_window = rng.uniform(size=n) < s["far_lags"] / nch
    far = np.where(~locked & in_window, far + c2 / s["far_lags"], far)
    quality = 20 * np.log10(peak3) - 20 * np.log10(np.maximum(np.abs(far), 1e-12))
    # one unit of normalised correlation in power_db: clean power = rss + 20 log10(N (1 + 2 side))
    unit_db = nz_db + 10 * np.log10(nch) - sps_db
    power = 20 * np.log10(peak3) + unit_db + s["power_scale_db"] + power_offset_db - rx_gain_db
    # pilot energy within +-2 chips less the noise there, over the lag noise (pn_sounder's Ec/N0)
    p_hat = (np.sum(np.abs(lags) ** 2, axis=1) * 10 ** (e9_db / 10) - shape.size * noise_hat) / k["kappa"]
    good = detected & (p_hat > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        snr = np.where(good, 10 * np.log10(np.maximum(p_hat, 1e-30) / noise_hat) - 10 * np.log10(nch), np.nan)
        rss = np.where(good, rss_true + 10 * np.log10(np.maximum(p_hat, 1e-30) / np.maximum(rho, 1e-30)), np.nan)
    rss = rss + power_offset_db
    # estimation noise of the carrier (two halves of the period) and of the code phase
    rho_s = np.maximum(rho, 1e-6)
    sd_cfo = s["cfo_k"] * np.sqrt(2.0 / rho_s) / (np.pi * k["period_s"])
    sd_del = s["delay_k"] * k["sps"] / (np.pi * np.sqrt(2 * rho_s))
    cfo = np.asarray(cfo_hz, float) + sd_cfo * rng.standard_normal(n)
    dly = np.asarray(delay_samples, float) + sd_del * rng.standard_normal(n)
    cfo = np.where(detected, cfo, np.nan)
    dly = np.where(detected, np.mod(dly, k["period_samples"]), np.nan)
    return {"power_db": power, "quality_db": quality, "snr_db": snr, "rss_dbfs": rss, "cfo_hz": cfo,
            "delay_samples": dly, "detected": detected, "locked": locked}


class Interference:
    """Interference seen by the receiver, as INR (dB over the thermal noise) per reading time: random episodes
    (the records show, on every flight, spells of a few seconds where quality falls to noise-like values while
    the power holds: strong in-band interference) and explicit bursts (the fault hook). Episodes alternate
    with quiet spells (exponential lengths, mean ``mean_s`` and the ``duty`` share of the time); within an
    episode each reading's INR is drawn from N(inr_db_mean, inr_db_std). Deterministic for its generator."""

    def __init__(self, params: dict | None, rng: np.random.Generator):
        p = dict({"duty": 0.0, "mean_s": 5.0, "inr_db_mean": 25.0, "inr_db_std": 10.0}, **(params or {}))
        self.duty = float(p["duty"])
        self.mean_s = float(p["mean_s"])
        self.mu = float(p["inr_db_mean"])
        self.sd = float(p["inr_db_std"])
        self.rng = rng
        self._ep_rng = np.random.default_rng(rng.integers(2**63 - 1))
        self._starts = np.zeros(0)
        self._ends = np.zeros(0)
        self._horizon = 0.0
        self.bursts: list[tuple[float, float, float]] = []

    def add_burst(self, start_s: float, duration_s: float, inr_db: float) -> None:
        if not duration_s > 0:
            raise ValueError("interference duration must be positive")
        self.bursts.append((float(start_s), float(start_s) + float(duration_s), float(inr_db)))

    def _extend(self, t_max: float) -> None:
        if self.duty <= 0 or (self._ends.size and self._ends[-1] > t_max):
            return
        quiet = self.mean_s * (1 - self.duty) / max(self.duty, 1e-9)
        st, en = list(self._starts), list(self._ends)
        t = self._horizon if not en else en[-1]
        while t <= t_max:
            t0 = t + self._ep_rng.exponential(quiet)
            t1 = t0 + self._ep_rng.exponential(self.mean_s)
            st.append(t0)
            en.append(t1)
            t = t1
        self._starts, self._ends = np.array(st), np.array(en)
        self._horizon = t

    def in_episode(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        if self.duty <= 0 or t.size == 0:
            return np.zeros(t.shape, bool)
        self._extend(float(t.max()) + 60.0)
        i = np.searchsorted(self._starts, t, side="right") - 1
        return (i >= 0) & (t < self._ends[np.maximum(i, 0)])

    def inr_db(self, t) -> np.ndarray | None:
        """INR (dB) at these times (NaN: none); None when there is no interference at all."""
        t = np.atleast_1d(np.asarray(t, float))
        if self.duty <= 0 and not self.bursts:
            return None
        lin = np.zeros(t.shape)
        ep = self.in_episode(t)
        if ep.any():
            lin[ep] += 10 ** ((self.mu + self.sd * self.rng.standard_normal(int(ep.sum()))) / 10)
        for b0, b1, inr in self.bursts:
            sel = (t >= b0) & (t < b1)
            lin[sel] += 10 ** (inr / 10)
        with np.errstate(divide="ignore"):
            return np.where(lin > 0, 10 * np.log10(np.maximum(lin, 1e-300)), np.nan)


def _interp_state(t, ts, *cols):
    out = []
    for c in cols:
        c = np.broadcast_to(np.asarray(c, float), np.shape(ts))
        out.append(np.interp(t, ts, c))
    return out


class ReadingTwin:
    """Readings of one simulated flight, produced chunk by chunk as the drone flies (closed loop).

    ``channel``: an :class:`AfarChannel` or any model of ``sim.channels`` (the interface: its ``ecn0_db``,
    checked for shape and NaN on every call, its draw and its receiver parameters); ``seed``: the readings' own random stream (default: derived from
    the channel's seed). Call :meth:`readings` with the drone's true state at the reading times (see
    :meth:`times` and :meth:`along`). Deterministic: the same channel seed, seed and calls give the same
    readings."""

    def __init__(self, channel: AfarChannel, seed=None, spec: PilotSpec = AFAR_PILOT):
        self.channel = channel
        self.spec = spec
        ss = np.random.SeedSequence(channel.fast_seed if seed is None else seed)
        r1, r2 = ss.spawn(2)
        self.rng = np.random.default_rng(r1)
        self._ff_rng = np.random.default_rng(r2)
        self.sounder = dict(SOUNDER_DEFAULTS, **channel.params.get("sounder", {}))
        rx = channel.params["receiver"]
        self.noise_dbfs = float(rx["noise_dbfs"])
        self.clip = float(rx["clip"])
        self.rx_gain_db = float(rx.get("rx_gain_db", 0.0))
        self._ff_state = None  # (last AR value, last e, last n)
        r3 = np.random.default_rng(np.random.SeedSequence([channel.fast_seed % (2**32), 0x1F]))
        self.interference = Interference(rx.get("interference"), r3)
        self.gaps: list[tuple[float, float]] = []
        self.period_s = spec.period_s

    def add_interference(self, start_s: float, duration_s: float, inr_db: float) -> None:
        """Fault hook: white interference ``inr_db`` above the thermal noise during [start_s, +duration_s)."""
        self.interference.add_burst(start_s, duration_s, inr_db)

    def add_gap(self, t_s: float, n_samples: int) -> None:
        """Fault hook: a sample-stream gap of ``n_samples`` at ``t_s``: the readings whose PN period overlaps
        it are not produced (``readings`` leaves them out)."""
        if int(n_samples) <= 0:
            raise ValueError("a gap drops at least one sample")
        self.gaps.append((float(t_s), float(t_s) + int(n_samples) / self.spec.samp_rate))

    def times(self, t_start: float, t_end: float) -> np.ndarray:
        """Reading times in [t_start, t_end): one per PN period on the grid of periods since t = 0."""
        k0 = int(np.ceil(t_start / self.period_s - self.sounder["t_offset_periods"] - 1e-9))
        k1 = int(np.ceil(t_end / self.period_s - self.sounder["t_offset_periods"] - 1e-9))
        return (np.arange(k0, k1) + self.sounder["t_offset_periods"]) * self.period_s

    def fast_fading(self, t, e, n):
        """Fast fading (dB) at these reading times along the path: an AR(1) in time (tau_s) while hovering,
        white as the drone moves (weight exp(-step / corr_m) on the AR part). Advances the process."""
        ff = self.channel.params["fast_fading"]
        t = np.atleast_1d(np.asarray(t, float))
        e = np.broadcast_to(np.asarray(e, float), t.shape)
        n = np.broadcast_to(np.asarray(n, float), t.shape)
        m = t.size
        if m == 0 or (ff["std_db"] <= 0 and ff.get("hover_std_db", 0.0) <= 0):
            return np.zeros(m)
        rho = float(np.exp(-self.period_s / max(ff["tau_s"], 1e-6)))
        z1 = self._ff_rng.standard_normal(m)
        z2 = self._ff_rng.standard_normal(m)
        from scipy.signal import lfilter
        if self._ff_state is None:  # stationary start
            a_prev, e_prev, n_prev = float(self._ff_rng.standard_normal()), e[0], n[0]
        else:
            a_prev, e_prev, n_prev = self._ff_state
        a = lfilter([np.sqrt(1 - rho * rho)], [1.0, -rho], z1, zi=np.array([rho * a_prev]))[0]
        step = np.hypot(np.diff(e, prepend=e_prev), np.diff(n, prepend=n_prev))
        c = np.exp(-step / max(ff["corr_m"], 1e-6))
        self._ff_state = (float(a[-1]), float(e[-1]), float(n[-1]))
        hover = float(ff.get("hover_std_db", ff["std_db"]))
        return np.sqrt(c) * hover * a + np.sqrt(1.0 - c) * float(ff["std_db"]) * z2

    def ecn0_db(self, t, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0):
        """The Ec/N0 (dB) at the receiver input for these readings, fast fading included (advances the
        fading state)."""
        return ecn0(self.channel, e, n, alt, yaw_deg, pitch_deg, roll_deg, t=t) + self.fast_fading(t, e, n)

    def readings(self, t, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, *, vel=None) -> dict:
        """Readings at times ``t`` (arrays; the drone's true ENU position, altitude above the rover's ground,
        attitude in degrees at those times). ``vel``: optional (ve, vn, vu) m/s for the Doppler (otherwise
        from the positions). Returns a dict of arrays with the meas keys and ``locked``, ``ecn0_true_db``."""
        t = np.atleast_1d(np.asarray(t, float))
        e, n, alt, yaw, pitch, roll = (np.broadcast_to(np.asarray(x, float), t.shape).astype(float)
                                       for x in (e, n, alt, yaw_deg, pitch_deg, roll_deg))
        ch = self.channel
        ecn0 = self.ecn0_db(t, e, n, alt, yaw, pitch, roll)
        if vel is not None:
            ve, vn, vu = (np.broadcast_to(np.asarray(v, float), t.shape) for v in vel)
            de, dn, dz = e - ch.rover[0], n - ch.rover[1], alt - ch.rover_h
            d = np.maximum(np.sqrt(de * de + dn * dn + dz * dz), 1e-6)
            dop = -(ve * de + vn * dn + vu * dz) / d / ch.wavelength
        else:
            dop = ch.doppler_hz(t, e, n, alt) if t.size > 1 else np.zeros(t.shape)
        cfo = ch.draw.cfo_hz + dop
        dly = ch.delay_samples(t, e, n, alt, self.spec.period_samples)
        r = sounder_readings(ecn0, self.noise_dbfs, self.rng, power_offset_db=ch.draw.power_offset_db,
                             rx_gain_db=self.rx_gain_db, clip=self.clip, cfo_hz=cfo, delay_samples=dly,
                             inr_db=self.interference.inr_db(t), sounder=self.sounder, spec=self.spec)
        r["t"] = t
        r["ecn0_true_db"] = ecn0
        if self.gaps:
            half = 0.5 * self.period_s
            keep = np.ones(t.shape, bool)
            for g0, g1 in self.gaps:
                keep &= ~((t + half > g0) & (t - half < g1))
            if not keep.all():
                r = {k: v[keep] for k, v in r.items()}
        return r

    def along(self, t_state, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, *, t_start=None,
              t_end=None) -> dict:
        """Readings along a trajectory given at any times ``t_state`` (linearly interpolated, heading
        unwrapped), for the reading times in [t_start, t_end) (default: the trajectory's span)."""
        ts = np.asarray(t_state, float)
        t0 = ts[0] if t_start is None else t_start
        t1 = ts[-1] if t_end is None else t_end
        t = self.times(t0, t1)
        yaw_u = np.degrees(np.unwrap(np.radians(np.broadcast_to(np.asarray(yaw_deg, float), ts.shape))))
        ee, nn, aa, yy, pp, rr = _interp_state(t, ts, e, n, alt, yaw_u, pitch_deg, roll_deg)
        return self.readings(t, ee, nn, aa, np.mod(yy, 360.0), pp, rr)


def twin_readings(channel: AfarChannel, t_state, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, *,
                  seed=None, t_start=None, t_end=None) -> dict:
    """One-shot: the readings of a whole flight along a known trajectory (see :meth:`ReadingTwin.along`)."""
    return ReadingTwin(channel, seed).along(t_state, e, n, alt, yaw_deg, pitch_deg, roll_deg, t_start=t_start,
                                            t_end=t_end)


MEAS_KEYS = ("t", "power_db", "quality_db", "snr_db", "rss_dbfs", "cfo_hz", "delay_samples")


def to_meas(readings: dict) -> list[dict]:
    """The readings as a list of ``meas`` message dicts (plain floats)."""
    cols = [np.asarray(readings[k], float) for k in MEAS_KEYS]
    return [dict(zip(MEAS_KEYS, map(float, row))) for row in zip(*cols)]

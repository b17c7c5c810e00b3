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
- the complex mean of the 1000 far lags: the pilot's far sidelobe ``f * sqrt(rho)`` plus CN(0, 1/1000)
  (and, when locked on noise, the true peak itself with probability 1000/4095).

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

SOUNDER_DEFAULTS = {
    "m_eff": 15195.0,        # effective number of independent noise lags the peak search sees (oversampled x16)
    "far_lags": 1000,        # c[2000:3000]
    "power_scale_db": 0.0,   # power_db = 20 log10 |c1+c2+c3| (correlation with the unit pilot period) + this
    "cfo_search_hz": 10000.0,
    "cfo_k": 1.0,
    "delay_k": 1.0,
    "t_offset_periods": 0.5,  # a reading's time stamp: start of its period + this many periods
}


@lru_cache(maxsize=8)
def pilot_constants(spec: PilotSpec = AFAR_PILOT) -> dict:
    """The pilot's correlation constants: energy of one period, per-sample power, the sidelobe at one chip
    and the complex mean of the 1000 far chip-spaced lags (both relative to the peak)."""
    p = spec.period.astype(np.complex128)
    sps = spec.samples_per_chip
    ep = float(np.sum(np.abs(p) ** 2))
    c = np.fft.ifft(np.fft.fft(p) * np.conj(np.fft.fft(p)))
    cc = c[(sps * np.arange(-2, spec.chips - 2)) % p.size]  # peak at lag 0 -> index 2
    peak = cc[2].real
    return {
        "n_chips": spec.chips,
        "energy": ep,
        "sample_power": float(np.mean(np.abs(p) ** 2)),
        "side": float((cc[1].real + cc[3].real) / (2 * peak)),
        "far": float(np.mean(cc[2000:3000]).real / peak),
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
    """Effective pilot amplitude after the I/Q clipper, as a function of the amplitude before it (the
    projection of clip(a e^{j th} p) on e^{j th} p, averaged over carrier phases)."""
    p = spec.period[: 16 * 1024].astype(np.complex128)
    amps_db = np.linspace(-40.0, 40.0, 161)
    amps = 10 ** (amps_db / 20) * level
    ph = np.exp(1j * np.linspace(0, np.pi / 2, 8, endpoint=False))
    out = np.empty_like(amps)
    e = np.sum(np.abs(p) ** 2)
    for i, a in enumerate(amps):
        x = a * ph[:, None] * p[None, :]
        y = clip_iq(x, level)
        out[i] = np.mean(np.real(np.sum(y * np.conj(ph[:, None] * p[None, :]), axis=1))) / e
    return amps_db, 20 * np.log10(np.maximum(out, 1e-12))


def clipped_amplitude_db(amp_db, level: float = 1.0, spec: PilotSpec = AFAR_PILOT):
    """Pilot amplitude (dB re 1) after the clipper, for amplitudes (dB re 1) before it."""
    a_db, o_db = _clip_table(spec, level)
    amp_db = np.asarray(amp_db, float)
    lin = amp_db < a_db[0]
    out = np.interp(amp_db, a_db, o_db)
    return np.where(lin, amp_db, out)


def sounder_readings(ecn0_db, noise_dbfs: float, rng: np.random.Generator, *, power_offset_db: float = 0.0,
                     rx_gain_db: float = 0.0, clip: float = 1.0, cfo_hz=0.0, delay_samples=0.0,
                     sounder: dict | None = None, spec: PilotSpec = AFAR_PILOT) -> dict:
    """The sounder's readings for pilots received at Ec/N0 ``ecn0_db`` (before the receiver's clipper) with
    thermal noise at ``noise_dbfs`` per complex sample, the stream then scaled by ``power_offset_db``.
    Returns arrays power_db, quality_db, snr_db, rss_dbfs, cfo_hz, delay_samples and locked (bool)."""
    s = dict(SOUNDER_DEFAULTS, **(sounder or {}))
    k = pilot_constants(spec)
    ecn0_db = np.asarray(ecn0_db, float)
    n = ecn0_db.size
    nch = k["n_chips"]
    sps_db = 10 * np.log10(spec.samples_per_chip)
    # amplitude scale of the pilot (rx = a * period): a^2 * sample_power = noise power * EcN0 / sps
    amp_db = noise_dbfs + ecn0_db - sps_db - 10 * np.log10(k["sample_power"])  # 20 log10(a)
    amp_eff_db = clipped_amplitude_db(amp_db, clip, spec)
    noise_var = 10 ** (noise_dbfs / 10)
    # peak SNR of the correlation: |a E|^2 / (sigma^2 E)
    rho = 10 ** (2 * amp_eff_db / 20) * k["energy"] / noise_var
    sr = np.sqrt(rho)
    th = rng.uniform(0, 2 * np.pi, n)
    ph = np.exp(1j * th)

    def cn(var, size=n):
        return np.sqrt(var / 2) * (rng.standard_normal(size) + 1j * rng.standard_normal(size))

    c2 = sr * ph + cn(1.0)
    c1 = k["side"] * sr * ph + cn(1.0)
    c3 = k["side"] * sr * ph + cn(1.0)
    far = k["far"] * sr * ph + cn(1.0 / s["far_lags"])
    # strongest noise lag elsewhere: max of M exponentials
    u2 = np.log(s["m_eff"]) + rng.gumbel(0.0, 1.0, n)
    u = np.sqrt(np.maximum(u2, 1e-9))
    locked = np.abs(c2) >= u
    peak_noise = np.abs(u * np.exp(1j * rng.uniform(0, 2 * np.pi, n)) + cn(2.0))
    peak3 = np.where(locked, np.abs(c1 + c2 + c3), peak_noise)
    in_window = rng.uniform(size=n) < s["far_lags"] / nch
    far = np.where(~locked & in_window, far + c2 / s["far_lags"], far)
    quality = 20 * np.log10(peak3) - 20 * np.log10(np.maximum(np.abs(far), 1e-12))
    corr_unit_db = 10 * np.log10(noise_var * k["energy"])  # one unit of normalised correlation, in dB
    power = 20 * np.log10(peak3) + corr_unit_db + s["power_scale_db"] + power_offset_db - rx_gain_db
    # noise energy per lag from the far window (chi-square with 2 * far_lags degrees of freedom)
    noise_hat = rng.chisquare(2 * s["far_lags"], n) / (2 * s["far_lags"])
    pk_energy = np.where(locked, np.abs(c2) ** 2, u2)
    rho_hat = np.maximum(pk_energy - noise_hat, 1e-3 * noise_hat)
    snr = 10 * np.log10(rho_hat / noise_hat) - 10 * np.log10(nch)
    rss = snr + noise_dbfs - sps_db + power_offset_db
    # estimation noise of CFO (phase of two half-period correlations) and code phase
    rho_s = np.maximum(rho, 1e-6)
    sd_cfo = s["cfo_k"] * np.sqrt(2.0 / rho_s) / (np.pi * k["period_s"])
    sd_del = s["delay_k"] * k["sps"] / (np.pi * np.sqrt(rho_s))
    cfo = np.asarray(cfo_hz, float) + sd_cfo * rng.standard_normal(n)
    dly = np.asarray(delay_samples, float) + sd_del * rng.standard_normal(n)
    cfo = np.where(locked, cfo, rng.uniform(-s["cfo_search_hz"], s["cfo_search_hz"], n))
    dly = np.where(locked, np.mod(dly, k["period_samples"]), rng.uniform(0, k["period_samples"], n))
    return {"power_db": power, "quality_db": quality, "snr_db": snr, "rss_dbfs": rss, "cfo_hz": cfo,
            "delay_samples": dly, "locked": locked}


def _interp_state(t, ts, *cols):
    out = []
    for c in cols:
        c = np.broadcast_to(np.asarray(c, float), np.shape(ts))
        out.append(np.interp(t, ts, c))
    return out


class ReadingTwin:
    """Readings of one simulated flight, produced chunk by chunk as the drone flies (closed loop).

    ``channel``: an :class:`AfarChannel`; ``seed``: the readings' own random stream (default: derived from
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
        self._ff_state = None  # (last AR value, last e, last n, last t)
        self.period_s = spec.period_s

    def times(self, t_start: float, t_end: float) -> np.ndarray:
        """Reading times in [t_start, t_end): one per PN period on the grid of periods since t = 0."""
        k0 = int(np.ceil(t_start / self.period_s - self.sounder["t_offset_periods"] - 1e-9))
        k1 = int(np.ceil(t_end / self.period_s - self.sounder["t_offset_periods"] - 1e-9))
        return (np.arange(k0, k1) + self.sounder["t_offset_periods"]) * self.period_s

    def _fast(self, t, e, n):
        ff = self.channel.params["fast_fading"]
        m = t.size
        if m == 0 or ff["std_db"] <= 0:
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
        return ff["std_db"] * (np.sqrt(c) * a + np.sqrt(1.0 - c) * z2)

    def ecn0_db(self, t, e, n, alt, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0):
        """The Ec/N0 (dB) at the receiver input for these readings, fast fading included (advances the
        fading state)."""
        return self.channel.ecn0_db(e, n, alt, yaw_deg, pitch_deg, roll_deg) + self._fast(t, e, n)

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
                             sounder=self.sounder, spec=self.spec)
        r["t"] = t
        r["ecn0_true_db"] = ecn0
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

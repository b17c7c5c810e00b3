"""The IQ-level twin's core (pure numpy): the pilot's complex samples as the drone's B210 receives them.

:class:`IqTwin` turns the drone's state over time (telemetry messages, interpolated; or a true-state callable
such as ``VehicleSim.state_at``) into the received samples, chunk by chunk, through the same
:class:`~afar_blocks.sim.channel.AfarChannel` the reading-level twin uses:

    y[k] = clip_IQ( a[k] p(k - tau[k]) e^{j phi[k]} + w[k] + i[k] ) * 10^(power_offset_db / 20)

- a[k]: the pilot's amplitude from the channel's Ec/N0 (path loss, patterns, two-ray, shadowing and blockage,
  heading) evaluated every 2 ms along the path and interpolated in dB, times the fast fading (one value per
  PN period, the reading-level twin's process);
- p(k - tau): the periodic pilot (core/waveform), delayed by the code phase tau (flight's start phase,
  propagation delay, sample-clock drift of the oscillator's ppm), linearly interpolated (16x oversampled);
- phi: carrier offset (ppm x carrier) plus Doppler, integrated sample by sample (piecewise-constant frequency
  per 2 ms);
- w: thermal noise at ``receiver.noise_dbfs`` per complex sample; i: white interference, in random episodes
  (``receiver.interference``, one INR per PN period, the reading-level twin's process) and bursts (fault hook);
- clip_IQ: saturation of I and Q at full scale; the per-flight power offset scales the stream.

Gaps (fault hook) drop samples: the time and the signal's phase move on as if they had been received, and the
next sample is reported with its time (for an ``rx_time`` tag). Everything is deterministic per seed.
"""
from __future__ import annotations

import bisect
import math
from collections import deque

import numpy as np

from ..core.field import AFAR_FIELD
from ..core.waveform import AFAR_PILOT, PilotSpec
from .channel import AfarChannel, C_LIGHT
from .channels import ecn0 as checked_ecn0, make_channel
from .twin_readings import ReadingTwin, clip_iq, pilot_constants

KNOT = 4096  # samples between channel evaluations (2 ms at 2 Msps: 1 cm at 5 m/s)


def _geom(phase0: float, step: float, n: int) -> np.ndarray:
    """exp(1j * (phase0 + k * step)), k < n, as an outer product of two short exponentials."""
    b = int(math.isqrt(max(n - 1, 0))) + 1
    a = (n + b - 1) // b
    # the phases in float64 (no drift over a long chunk), the product in complex64 (relative error ~1e-7)
    hi = np.exp(1j * (phase0 + step * b * np.arange(a))).astype(np.complex64)
    lo = np.exp(1j * step * np.arange(b)).astype(np.complex64)
    return np.multiply.outer(hi, lo).ravel()[:n]


def _geom_rows(phase0: np.ndarray, step: np.ndarray, k: np.ndarray) -> np.ndarray:
    """exp(1j * (phase0[j] + i * step[j])) for i < k[j], row after row, concatenated (complex64): the outer
    product of two short exponentials per row, as :func:`_geom`, for all rows in a few array operations."""
    kmax = int(k.max()) if k.size else 0
    if kmax <= 0:
        return np.empty(0, np.complex64)
    b = int(math.isqrt(max(kmax - 1, 0))) + 1
    a = (kmax + b - 1) // b
    hi = np.exp(1j * (phase0[:, None] + (step * b)[:, None] * np.arange(a)[None, :])).astype(np.complex64)
    lo = np.exp(1j * step[:, None] * np.arange(b)[None, :]).astype(np.complex64)
    g = (hi[:, :, None] * lo[:, None, :]).reshape(len(k), a * b)
    if np.all(k == a * b):
        return g.ravel()
    return g[np.arange(a * b)[None, :] < k[:, None]]


def telemetry_position(d: dict) -> tuple[float, float, float, float]:
    """(t, lat, lon, alt_m) of a ``telemetry`` dict, or ValueError if any is not finite."""
    vals = (float(d["t"]), float(d["lat"]), float(d["lon"]), float(d["alt_m"]))
    if not all(map(math.isfinite, vals)):
        raise ValueError("telemetry with a non-finite t/lat/lon/alt_m")
    return vals


def check_burst(duration_s) -> None:
    if not duration_s > 0:
        raise ValueError("interference duration must be positive")


def check_gap(n_samples) -> None:
    if int(n_samples) <= 0:
        raise ValueError("a gap drops at least one sample")


def truth_rows(truth, t) -> list:
    """The true states a ``truth`` callable gives at times ``t``: per time a row (lat, lon, alt_m, heading_deg,
    pitch_deg, roll_deg, ve_mps, vn_mps, vu_mps) or None where it has none. A truth with a ``many(t)`` method
    (the twin's process asking its parent: :mod:`.twin_process`) answers for all times at once."""
    many = getattr(truth, "many", None)
    if many is not None:
        return many(t)
    rows = []
    for ti in np.ravel(t):
        s = truth(float(ti))
        if s is None:
            rows.append(None)
            continue
        g = (lambda k, s=s: float(s[k] if isinstance(s, dict) else getattr(s, k)))
        rows.append((g("lat"), g("lon"), g("alt_m"), g("heading_deg"), g("pitch_deg"), g("roll_deg"),
                     g("ve_mps"), g("vn_mps"), -g("vd_mps")))
    return rows


class IqTwin:
    """Received samples of one simulated flight. ``rover_lat``, ``rover_lon``: the transmitter; ``seed``; the
    channel's ``params``/``overrides``/``link_db``/``power_offset_db``/``ppm`` (see AfarChannel); ``t0``:
    mission time of the first sample; ``start_*``: the drone's position before any telemetry (default: the
    launch point, on the ground); ``truth``: optional callable t -> state (attributes or keys lat, lon, alt_m,
    heading_deg, pitch_deg, roll_deg, vn_mps, ve_mps, vd_mps) used instead of telemetry for the channel;
    ``channel``: a plug-in model of ``sim.channels`` instead of the calibrated one (a name, ``module:Class``
    or a config section ``{model: ..., parameters}``; ``overrides`` are then its parameters)."""

    def __init__(self, rover_lat: float, rover_lon: float, *, seed=0, params=None, overrides=None, t0: float = 0.0,
                 start_lat=None, start_lon=None, start_alt_m: float = 0.0, link_db=None, power_offset_db=None,
                 ppm=None, truth=None, spec: PilotSpec = AFAR_PILOT, frame=None, extrapolate_s: float = 1.0,
                 channel=None):
        self.frame = AFAR_FIELD.frame if frame is None else frame
        if channel in (None, "", "afar") or channel == {"model": "afar"}:
            self.channel = AfarChannel.from_latlon(rover_lat, rover_lon, params=params, overrides=overrides,
                                                   seed=seed, frame=self.frame, link_db=link_db,
                                                   power_offset_db=power_offset_db, ppm=ppm)
        else:  # a plug-in model (sim.channels): name, module:Class or a config section; overrides its parameters
            draws = {k: v for k, v in (("link_db", link_db), ("power_offset_db", power_offset_db), ("ppm", ppm))
                     if v is not None}
            self.channel = make_channel(channel, tuple(float(v) for v in self.frame.to_en(rover_lat, rover_lon)),
                                        seed=seed, frame=self.frame, params=overrides, **draws)
        self.spec = spec
        self.fs = float(spec.samp_rate)
        self.L = spec.period_samples
        self.pilot = np.ascontiguousarray(spec.period.real.astype(np.float32))  # BPSK: the pilot is real
        self.pilot_ext = np.concatenate([self.pilot, self.pilot[:1]])
        self.pilot2 = np.concatenate([self.pilot, self.pilot, self.pilot[:1]])  # slices up to a period long
        k = pilot_constants(spec)
        self._amp_ref_db = -10 * math.log10(spec.samples_per_chip) - 10 * math.log10(k["sample_power"])
        rx = self.channel.params["receiver"]
        self.noise_dbfs = float(rx["noise_dbfs"])
        self.clip = float(rx["clip"])
        self.gain = 10 ** (self.channel.draw.power_offset_db / 20)
        self._band_taps = np.asarray(k["band_taps"], np.float32)
        self.sigma = 10 ** (self.noise_dbfs / 20)
        # the samples' own noise stream, derived from the channel's seed (deterministic, independent)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.channel.fast_seed % (2**32), 0x1E7]))
        self._fading = ReadingTwin(self.channel)  # its fast-fading process, one value per PN period
        self._fade_vals: dict[int, float] = {}
        self._inr_vals: dict[int, float] = {}
        self._fade_next = None
        self.truth = truth
        self.extrapolate_s = float(extrapolate_s)
        le, ln = self.frame.to_en(*(AFAR_FIELD.launch if start_lat is None else (start_lat, start_lon)))
        self._start = (float(le), float(ln), float(start_alt_m))
        self._tele = deque(maxlen=4096)  # (t, e, n, alt, yaw_unwrapped, pitch, roll, ve, vn, vu)
        self.t0 = float(t0)
        self.v = 0              # virtual sample index (received or dropped) of the next sample
        self.emitted = 0
        self.phase = self.channel.draw.phase0
        self.bursts: list[tuple[float, float, float]] = []
        self.gaps: list[tuple[float, int]] = []
        self.dropped = 0
        self._tag_next = True

    # --- time
    @property
    def t(self) -> float:
        """Mission time of the next sample."""
        return self.t0 + self.v / self.fs

    def set_time(self, t: float) -> None:
        """Start at mission time ``t`` (before the first sample only)."""
        if self.v:
            raise RuntimeError("set_time only before the first sample")
        self.t0 = float(t)

    # --- inputs
    def add_telemetry(self, d: dict) -> None:
        """A ``telemetry`` dict (t, lat, lon, alt_m, heading_deg, vn/ve/vd_mps; optional pitch_deg, roll_deg).
        Out-of-order or repeated times are ignored."""
        t, lat, lon, alt = telemetry_position(d)
        if self._tele and t <= self._tele[-1][0]:
            return
        e, n = self.frame.to_en(lat, lon)
        yaw = float(d.get("heading_deg", 0.0) or 0.0)
        if self._tele:
            prev = self._tele[-1][4]
            yaw = prev + ((yaw - prev + 180.0) % 360.0 - 180.0)
        self._tele.append((t, float(e), float(n), alt, yaw, float(d.get("pitch_deg", 0.0) or 0.0),
                           float(d.get("roll_deg", 0.0) or 0.0), float(d.get("ve_mps", 0.0) or 0.0),
                           float(d.get("vn_mps", 0.0) or 0.0), -float(d.get("vd_mps", 0.0) or 0.0)))

    @property
    def last_telemetry_t(self):
        return self._tele[-1][0] if self._tele else None

    def add_interference(self, start_s: float, duration_s: float, inr_db: float) -> None:
        """White interference ``inr_db`` above the thermal noise during [start_s, start_s + duration_s)."""
        check_burst(duration_s)
        self.bursts.append((float(start_s), float(start_s) + float(duration_s), float(inr_db)))

    def add_gap(self, t_s: float, n_samples: int) -> None:
        """Drop ``n_samples`` samples starting at mission time ``t_s`` (a stream gap, as an overflow)."""
        check_gap(n_samples)
        bisect.insort(self.gaps, (float(t_s), int(n_samples)))

    # --- the drone's state
    def state(self, t: np.ndarray):
        """(e, n, alt, yaw, pitch, roll, ve, vn, vu) arrays at times t: the true state if given, else telemetry
        interpolated (extrapolated with its velocity for up to extrapolate_s past the last point, then held)."""
        t = np.asarray(t, float)
        if self.truth is not None:
            rows = truth_rows(self.truth, t)
            if any(r is not None for r in rows):
                # times the truth does not cover yet (its physics a step behind the clock): hold the nearest
                ok = [i for i, r in enumerate(rows) if r is not None]
                rows = [rows[min(ok, key=lambda j: abs(j - i))] if r is None else r for i, r in enumerate(rows)]
                a = np.array(rows, float)
                a[:, 0], a[:, 1] = self.frame.to_en(a[:, 0], a[:, 1])  # one call for all knots (was a quarter of
                #                                                        the twin's time, knot by knot)
                a[:, 3] = np.degrees(np.unwrap(np.radians(a[:, 3])))
                return tuple(a.T)
        if not self._tele:
            z = np.zeros(t.shape)
            return (z + self._start[0], z + self._start[1], z + self._start[2], z, z, z, z, z, z)
        h = np.array(self._tele, float)
        ts = h[:, 0]
        out = [np.interp(t, ts, h[:, i]) for i in range(1, 10)]
        last = h[-1]
        beyond = t > ts[-1]
        if beyond.any():
            dt = np.clip(t[beyond] - ts[-1], 0.0, self.extrapolate_s)
            out[0][beyond] = last[1] + last[7] * dt
            out[1][beyond] = last[2] + last[8] * dt
            out[2][beyond] = last[3] + last[9] * dt
        return tuple(out)

    # --- samples
    def _fade_db(self, periods: np.ndarray, e_of, n_of) -> np.ndarray:
        """Fast fading (dB) for PN-period indices (consecutive, increasing), computed once each in order."""
        need = [p for p in np.unique(periods) if p not in self._fade_vals]
        if need:
            pt = self.t0 + (np.asarray(need, float) + 0.5) * self.spec.period_s
            vals = self._fading.fast_fading(pt, e_of(pt), n_of(pt))
            self._fade_vals.update(zip(need, vals))
            if len(self._fade_vals) > 64:
                keep = sorted(self._fade_vals)[-16:]
                self._fade_vals = {k: self._fade_vals[k] for k in keep}
        return np.array([self._fade_vals[p] for p in periods])

    def _inr_db(self, periods: np.ndarray):
        """INR (dB, NaN: none) of the random interference episodes for these PN periods (cached in order)."""
        itf = self._fading.interference
        if itf.duty <= 0:
            return None
        need = [p for p in periods if p not in self._inr_vals]
        if need:
            pt = self.t0 + (np.asarray(need, float) + 0.5) * self.spec.period_s
            itf_b, itf.bursts = itf.bursts, []
            vals = itf.inr_db(pt)
            itf.bursts = itf_b
            self._inr_vals.update(zip(need, vals))
            if len(self._inr_vals) > 64:
                keep = sorted(self._inr_vals)[-16:]
                self._inr_vals = {k: self._inr_vals[k] for k in keep}
        return np.array([self._inr_vals[p] for p in periods])

    def _synth(self, v0: int, m: int) -> np.ndarray:
        """m received samples at virtual indices v0.. (advances the carrier phase)."""
        ch = self.channel
        nk = max(2, int(math.ceil(m / KNOT)) + 1)
        kv = np.linspace(v0, v0 + m, nk)
        tk = self.t0 + kv / self.fs
        e, n, alt, yaw, pitch, roll, ve, vn, vu = self.state(tk)
        ecn0 = checked_ecn0(ch, e, n, alt, np.mod(yaw, 360.0), pitch, roll, t=tk)
        amp_db = self.noise_dbfs + ecn0 + self._amp_ref_db
        # code phase (unwrapped, samples) and carrier frequency at the knots
        _, d3, _ = ch.geometry(e, n, alt)
        tau = ch.draw.delay0_samples + d3 / C_LIGHT * self.fs + ch.draw.ppm * 1e-6 * self.fs * (tk - self.t0)
        de, dn, dz = e - ch.rover[0], n - ch.rover[1], alt - ch.rover_h
        rr = (ve * de + vn * dn + vu * dz) / np.maximum(d3, 1e-6)
        freq = ch.draw.cfo_hz - rr / ch.wavelength
        step = (kv[1] - kv[0]) if nk > 1 else float(m)
        # fast fading, one value per PN period of the mission clock (per sample: each period's value repeated
        # over its samples, cheaper than a per-sample index)
        p_first, p_last = v0 // self.L, (v0 + m - 1) // self.L
        pers = np.arange(p_first, p_last + 1)
        fade = self._fade_db(pers, lambda tt: np.interp(tt, tk, e), lambda tt: np.interp(tt, tk, n))
        edges = np.clip(pers * self.L - v0, 0, m)
        counts = np.diff(np.append(edges, m))
        per_sample = lambda v: np.repeat(v, counts)  # noqa: E731 - values per PN period -> per sample
        # Per knot interval (KNOT samples, 2 ms): the pilot delayed by tau, at its amplitude, on its carrier.
        # Delay and amplitude are taken constant over an interval (their midpoint values): in 2 ms the code
        # phase moves by less than 0.01 sample (2 ppm of clock, 5 m/s) and the amplitude by far less than 0.01
        # dB, so the delayed pilot is the period at a constant fractional delay per interval (linear interpolation)
        # and the carrier a short geometric series, piecewise constant in frequency, integrated.
        # All the intervals at once (a few array operations per chunk, not a few per interval: each releases
        # and retakes Python's GIL, and a thread that retakes it while another runs Python code waits up to
        # the switch interval, which starved the wall-clock producer while the map refitted).
        L = self.L
        jj = np.arange(nk - 1)
        lo = np.minimum(np.round(jj * step), m).astype(np.int64)
        hi = np.minimum(np.round((jj + 1) * step), m).astype(np.int64)
        k = np.maximum(hi - lo, 0)
        x0 = (v0 + lo) - 0.5 * (tau[:-1] + tau[1:])
        i0 = np.floor(x0)
        mu = x0 - i0
        s0 = i0.astype(np.int64) % L
        gain = 10.0 ** (0.5 * (amp_db[:-1] + amp_db[1:]) / 20.0)
        w = 2 * math.pi * 0.5 * (freq[:-1] + freq[1:]) / self.fs
        ph_k = (self.phase + np.concatenate(([0.0], np.cumsum(w * k)[:-1]))) % (2 * math.pi)
        # per sample, by repeating each interval's values over its samples: the index of the delayed pilot's
        # sample (the interval's start in the period, plus the place in the interval) and the two weights
        idx = np.repeat((s0 - lo).astype(np.int32), k)
        idx += np.arange(m, dtype=np.int32)
        P2 = self.pilot2
        env = P2.take(idx)
        env *= np.repeat((gain * (1 - mu)).astype(np.float32), k)   # the pilot (real), delayed and scaled
        idx += 1
        env += P2.take(idx) * np.repeat((gain * mu).astype(np.float32), k)
        sig = _geom_rows(ph_k, w, k)                                  # on its carrier
        sig *= env
        self.phase = float((ph_k[-1] + w[-1] * k[-1]) % (2 * math.pi))
        # the fast fading (dB per PN period -> amplitude, float32 exp: 1e-7 relative error), period by period
        fa = np.exp(fade.astype(np.float32) * np.float32(math.log(10.0) / 20.0))
        for a0, c, f in zip(edges, counts, fa):
            if c:
                sig[a0:a0 + c] *= f
        # noise, interference, clipper, offset
        s = np.float32(self.sigma / math.sqrt(2))
        y = self.rng.standard_normal(2 * m, dtype=np.float32).view(np.complex64)
        y *= s
        y += sig
        # interference: random episodes (one INR per PN period, the reading twin's process) and bursts
        inr_p = self._inr_db(pers)
        lin = np.zeros(m)
        if inr_p is not None and np.isfinite(inr_p).any():
            lin += per_sample(np.nan_to_num(10 ** (inr_p / 10), nan=0.0))
        if self.bursts:
            tt = self.t0 + (v0 + np.arange(m, dtype=np.float64)) / self.fs
            for b0, b1, inr in self.bursts:
                if b1 <= tt[0] or b0 > tt[-1]:
                    continue
                lin[(tt >= b0) & (tt < b1)] += 10 ** (inr / 10)
        if lin.any():
            # in-band interference: white noise of density lin x the thermal's, through the pilot's pulse filter
            from scipy.signal import oaconvolve
            wi = self.rng.standard_normal(2 * m, dtype=np.float32).view(np.complex64)
            wi *= (self.sigma * np.sqrt(lin / 2)).astype(np.float32)
            y += oaconvolve(wi, self._band_taps, mode="same").astype(np.complex64)
        if self.clip > 0:
            yr = y.view(np.float32)  # minimum/maximum: 5x faster than np.clip here (numpy 1.24), same result
            np.minimum(yr, np.float32(self.clip), out=yr)
            np.maximum(yr, np.float32(-self.clip), out=yr)
        if self.gain != 1.0:
            y *= np.float32(self.gain)
        return y

    def skip(self, n: int) -> None:
        """Move on by ``n`` samples without making them (a wall-clock producer that fell behind: they never
        reach the receiver, the next sample is tagged). Cheap: the carrier phase moves by the drawn offset
        only, the fading is drawn afresh for the periods ahead as for any later time."""
        n = int(n)
        if n <= 0:
            return
        self.phase = (self.phase + 2 * math.pi * self.channel.draw.cfo_hz * n / self.fs) % (2 * math.pi)
        self.v += n
        self.dropped += n
        self._tag_next = True

    def generate(self, n: int):
        """The next ``n`` output samples and the time tags [(offset, t)] to attach (the first sample of the
        stream and the first after each gap)."""
        out = np.empty(n, np.complex64)
        tags = []
        done = 0
        while done < n:
            if self._tag_next:
                tags.append((done, self.t))
                self._tag_next = False
            # next gap inside what is left?
            want = n - done
            if self.gaps:
                g_t, g_n = self.gaps[0]
                g_v = int(round((g_t - self.t0) * self.fs))
                if g_v <= self.v:
                    self.gaps.pop(0)
                    # the dropped samples are synthesised (the phase and the fading move on) but not output
                    left = g_n
                    while left > 0:
                        k = min(left, 1 << 20)
                        self._synth(self.v, k)
                        self.v += k
                        left -= k
                    self.dropped += g_n
                    self._tag_next = True
                    continue
                want = min(want, g_v - self.v)
            out[done:done + want] = self._synth(self.v, want)
            self.v += want
            done += want
            self.emitted += want
        return out, tags

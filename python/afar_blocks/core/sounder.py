"""The PN channel sounder: one reading per PN period, without any carrier or timing loop to tune.

Pure numpy/scipy (no GNU Radio). :class:`PnSounder` takes the received complex samples one PN period (a
*window* of ``spec.period_samples`` samples) at a time and returns one reading per window, a dict with the
``meas`` keys of :mod:`afar_blocks.core.messages`.

How it works
------------
The pilot is periodic, so any window of one period holds one whole cyclic shift of it, and the circular
cross-correlation of the window with the known period finds the code phase at once. The template ``q`` is the
period as AERPAW's receiver saw it after its matched filter: the zero-stuffed chips through the pulse-shaping
root-raised cosine at unit DC gain (``firdes.root_raised_cosine(1, ...)``), so that the correlation sampled at
one sample per chip *is* AERPAW's correlation vector ``c``.

*Acquisition* (no lock yet): a search over carrier offset and code phase at once. The window's spectrum X is
computed once; each carrier hypothesis d (an integer number of FFT bins, 1/T = 30.5 Hz apart, so that the coherent
integration over the whole 32.76 ms period is kept) is a shift of X, multiplied by the template's spectrum over
the pilot's band only and inverse transformed at a small size (8192 points: lags 8 samples apart, half a chip), in
place, eight hypotheses per batch; the mean power of each row comes from Parseval. The +-``max_cfo_hz`` range is
split into sub-ranges searched one per window, starting at the last known offset and alternating right and left of
it (``acq_bins_per_period``, 16, per window: a sweep of +-12 kHz in 51 windows, 1.7 s, at full sensitivity). A
sweep costs about 790 inverse FFTs of 8192 points however it is cut: splitting the period into sub-periods would
not make it cheaper (the code spans the whole period, so each sub-period still needs all 8192 lags, and the fewer
carrier hypotheses are paid back in sub-periods): the cells cost what they cost, so a faster search must look at
fewer or cheaper cells. After a reset, the start-up search (``acq_start_windows``, 6) takes one window of that
sweep in three; the two others scan for a strong pilot, the inner (+-6 kHz) then the outer half of the 789
carrier hypotheses at once on the centre of the band only (``strong_band_bins``, 128 bins, 1/32 of the matched filter's
energy: cells 1/32 the price, 15 dB less sensitive), which finds a pilot present from the start at Ec/N0 >=
about -3 dB on the 2nd or 3rd window wherever its carrier is; a weaker one is found by the sweep (near the last known carrier within two windows, elsewhere when
the sweep gets there). Then the sweep starts again from the centre. Once a lock was had, the known offset's
own sub-range is searched every other window, so a pilot back after a fade is found again within two windows. A
peak at the edge of a sub-range (a strong signal's leakage) extends the search to the neighbour on the same
window. About 1.3e5 cells are searched per window, so noise alone peaks near 10.7 dB above the mean correlation power: the few strongest cells above 10.5 dB are candidates. The best one, if above 12
dB, is refined by a tracking step and believed at once if its refined post-correlation SNR clears 15 dB (noise
never does); the others, and it otherwise, are verified on the next window, on independent data: first on their
own 45 cells of that window's search grid (8 dB; noise passes about once in 12 windows), then by a tracking step
at 11 dB (a false lock about once in 1000 windows of noise: measured 2 in 2000, bench_sounder.py --mc; the search
before the gate, on the same noise: 2 in its first 1873). A lock is refined once more from where it stopped, so
that its first reading is as good as the next. This acquires within two windows of the sweep reaching the pilot
down to Ec/N0 ~ -21 dB (post-correlation SNR ~15 dB); once locked, the pilot is held down to ~ -25 dB. AERPAW's
quality is within one standard deviation of its pure-noise value from about -20 dB down, so the lock outlasts the
information AERPAW's reading carried.

*Tracking* (locked): the carrier and the code phase are predicted from the previous period (the code phase drift
from a sample-clock offset, about 1.3 samples per period at 20 ppm, is measured and carried forward). Per window:
the pilot is wiped off with the template at the predicted code phase, the wiped samples are summed over 80 blocks
and the residual carrier offset is the peak of their periodogram within +-100 Hz (maximum likelihood, refined by
Newton steps); the window is then de-rotated by the refined offset, transformed once (scipy FFT, complex64),
multiplied by the template spectrum over the band, and the code phase is refined to a fraction of a sample by
Newton's method on |r(tau)|^2, evaluated directly from the band spectrum (r, r', r'' as sums over the band),
started at the prediction (after a miss or on a fresh lock, at the best point of a 4-per-chip lattice within +-8
samples of it). The correlation at one sample per chip, at the refined fractional phase, is a 4095-point inverse
FFT of the band spectrum folded modulo the number of chips.

Readings (per window)
---------------------
- ``power_db``, ``quality_db``: AERPAW's exactly, from ``c`` at 1 sample per chip rolled so that its peak
  (argmax |c|) sits at index 2: power = 20 log10|c1+c2+c3| - rx_gain_db, quality = that minus
  20 log10|mean(c[2000:3000])| (complex mean). For the m-sequence, a clean pilot gives
  20 log10(4093) = 72.24 dB; pure noise gives about 44 +- 6 dB. For a clean pilot, power_db = rss_dbfs +
  72.24 - rx_gain_db. When the pilot is not detected, ``c`` is taken at the last known (or zero) carrier and
  phase, so these two read what AERPAW's receiver read on noise.
- ``snr_db``: Ec/N0 = S / (N0 * chip rate) = post-correlation SNR / chips, where the noise variance is measured
  on the correlation lags away from the peak (noise in the pilot's own band, so noise outside it does not
  count) and the pilot energy is the energy of the correlation within +-2 chips of the peak minus the noise
  there (so sub-chip multipath is counted whole). With white noise over the sample rate this equals
  10 log10(S/N_total) + 10 log10(samples_per_chip).
- ``rss_dbfs``: S, the pilot's own power, noise removed, in dB relative to a unit-amplitude complex sample.
- ``cfo_hz``: carrier offset (positive: received above nominal); ``delay_samples``: the code phase in samples,
  fractional, in [0, period_samples): where the period's first sample sits in the window.
- ``snr_db``, ``rss_dbfs``, ``cfo_hz`` and ``delay_samples`` are NaN when the pilot is not detected in that
  window (post-correlation SNR below ``detect_threshold_db``): there is nothing calibrated to measure. The lock is
  held through up to ``max_misses`` such windows before acquiring again.

Bad samples
-----------
NaN/inf samples are counted (``bad_samples``) and zeroed; a window with more than ``max_bad_fraction`` of them
(1 % by default) yields no reading (``process_period`` returns None, ``dropped_periods`` counts it) and does
not touch the lock. A window with fewer is read with the zeroed samples left out (the energy loss is corrected).
A window whose readings come out non-finite (all zeros, overflow) is dropped the same way.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.fft as sfft

from .fftplan import Plan
from .messages import KEYS
from .waveform import AFAR_PILOT, PilotSpec

_TWO_PI = 2.0 * math.pi


def _geom(phase0: float, step: float, n: int, dtype=np.complex128) -> np.ndarray:
    """exp(1j * (phase0 + k * step)) for k = 0..n-1, as an outer product of two short exponentials (one
    complex exponential per sqrt(n) samples instead of one per sample)."""
    b = int(math.isqrt(max(n - 1, 0))) + 1
    a = (n + b - 1) // b
    hi = np.exp(1j * (phase0 + step * b * np.arange(a))).astype(dtype, copy=False)
    lo = np.exp(1j * step * np.arange(b)).astype(dtype, copy=False)
    return np.multiply.outer(hi, lo).ravel()[:n]


def _abs2(F: np.ndarray, out: np.ndarray) -> np.ndarray:
    """|F|^2 into ``out`` (float32), squaring F's own float view in place (F is scratch: it is destroyed)."""
    v = F.view(np.float32).reshape(F.shape + (2,))
    np.multiply(v, v, out=v)
    return np.add(v[..., 0], v[..., 1], out=out)


def _wrap(d: float, period: float) -> float:
    """d wrapped into [-period/2, period/2)."""
    return (d + period / 2.0) % period - period / 2.0


@dataclasses.dataclass
class _Track:
    cfo_hz: float
    delay: float  # code phase of the last window, samples
    drift: float = 0.0  # code phase change per window, samples
    misses: int = 0
    n_fixes: int = 0


class PnSounder:
    """The PN channel sounder. Feed it windows of ``period_samples`` samples (``process_period``) or a whole
    array (``process``); each window gives one reading dict (``meas`` keys) or None for a dropped window.

    Parameters: ``spec`` (the pilot, :class:`PilotSpec`), ``rx_gain_db`` (subtracted from power_db, as AERPAW
    did), ``max_cfo_hz`` (carrier search range, +-), ``max_bad_fraction`` (NaN/inf share above which a window
    gives no reading), ``detect_threshold_db`` (post-correlation SNR for a detection while locked; 10 dB is a
    false alarm about once in 2000 windows, and sits below where AERPAW's quality is pure noise),
    ``acq_threshold_db`` / ``confirm_threshold_db`` / ``strong_threshold_db`` (acquisition: candidate cells,
    their verification on the next window, immediate lock), ``acq_candidates`` (candidates per window),
    ``acq_bins_per_period`` (carrier hypotheses searched per window while acquiring: the cost knob),
    ``acq_start_windows`` (windows of the start-up search after a reset), ``strong_band_bins`` /
    ``strong_threshold_scan_db`` (its strong-pilot scan: sub-band width, threshold over the mean),
    ``max_misses`` (windows without detection before acquiring again), ``track_cfo_hz`` (how far the carrier
    may move between two windows).

    Counters: ``periods`` (windows seen), ``readings``, ``detections``, ``dropped_periods``, ``bad_samples``,
    ``acq_steps`` (full refinement/verification steps while acquiring); ``locked``; ``acq_sweep_periods``
    (windows per steady sweep of the carrier range), ``acq_start_windows``, ``searching_fast`` (the start-up
    search is on); ``last_info`` (diagnostics of the last window).
    """

    def __init__(self, spec: PilotSpec = AFAR_PILOT, *, rx_gain_db: float = 0.0, max_cfo_hz: float = 12e3,
                 max_bad_fraction: float = 0.01, detect_threshold_db: float = 10.0,
                 acq_threshold_db: float = 10.5, confirm_threshold_db: float = 11.0,
                 strong_threshold_db: float = 15.0, acq_candidates: int = 3,
                 acq_bins_per_period: int = 16, acq_start_windows: int = 6, strong_band_bins: int = 128,
                 strong_threshold_scan_db: float = 13.5,
                 max_misses: int = 4, track_cfo_hz: float = 100.0):
        if not isinstance(spec, PilotSpec):
            raise TypeError(f"spec must be a PilotSpec, got {type(spec).__name__}")
        if not 0 <= max_cfo_hz < spec.samp_rate / 4:
            raise ValueError(f"max_cfo_hz must be in [0, samp_rate/4), got {max_cfo_hz}")
        if not 0 <= max_bad_fraction < 0.5:
            raise ValueError(f"max_bad_fraction must be in [0, 0.5), got {max_bad_fraction}")
        if acq_bins_per_period < 1 or acq_start_windows < 0 or max_misses < 0:
            raise ValueError("acq_bins_per_period must be >= 1, acq_start_windows and max_misses >= 0")
        if not 16 <= strong_band_bins <= 2048:
            raise ValueError(f"strong_band_bins must be in [16, 2048], got {strong_band_bins}")
        self.spec = spec
        self.rx_gain_db = float(rx_gain_db)
        self.max_cfo_hz = float(max_cfo_hz)
        self.max_bad_fraction = float(max_bad_fraction)
        self.detect_threshold = 10.0 ** (detect_threshold_db / 10.0)
        self.acq_threshold = 10.0 ** (acq_threshold_db / 10.0)
        self.acq_strong = 10.0 ** (13.0 / 10.0)  # a peak this strong is not noise (1e-3 per search of 1e6 cells)
        self.refine_threshold = 10.0 ** (12.0 / 10.0)  # the best cell of a window is refined at once above this
        self.gate_threshold = 10.0 ** (8.0 / 10.0)  # a pending candidate's own cells, before its verification
        self.confirm_threshold_db = float(confirm_threshold_db)
        self.strong_threshold_db = float(strong_threshold_db)
        self.acq_candidates = int(acq_candidates)
        self.acq_bins_per_period = int(acq_bins_per_period)
        self._start_windows = int(acq_start_windows)
        self.strong_scan_threshold = 10.0 ** (strong_threshold_scan_db / 10.0)
        self.max_misses = int(max_misses)
        self.track_cfo_hz = float(track_cfo_hz)
        self.track_radius = 2.0  # samples: how far the code phase may stray from its prediction while tracking

        L = self.L = spec.period_samples
        N = self.N = spec.chips
        sps = self.sps = spec.samples_per_chip
        self.fs = float(spec.samp_rate)
        self.df = self.fs / L  # FFT bin = 1 / period
        # Template: the chips through the RRC at unit DC gain (AERPAW's matched filter output per chip).
        q = dataclasses.replace(spec, amplitude=1.0).period.real.astype(np.float64) / sps
        self.q = q.astype(np.float32)
        self._qc = q.astype(np.complex64)
        self.Eq = float(np.dot(q, q))
        Q = np.fft.fft(q)
        # The pilot's band: +-(1 + rolloff)/2 chip rate, in bins of 1/period (N bins per chip rate). The
        # truncated RRC leaks about -50 dB of its energy outside; that is left out.
        bh = min(N - 1, int(math.ceil((1.0 + spec.rolloff) / 2.0 * N)))
        self.bh = bh
        self.band_f = np.arange(-bh, bh + 1)  # signed bins
        self.W = self.band_f.size
        self.band_idx = self.band_f % L  # positions in an L-point FFT
        self.Qc_band = np.conj(Q[self.band_idx]).astype(np.complex128)
        self.Qc_band64 = self.Qc_band.astype(np.complex64)
        self._Q2_band = (np.abs(self.Qc_band) ** 2).astype(np.float32)
        self.omega = _TWO_PI * self.band_f / L  # rad per sample of lag
        # folding the band modulo the number of chips (for the 1 sample/chip correlation), as a reshape: the band
        # placed at its first bin's position modulo N in rows of N, summed
        self._fold_o = int(self.band_f[0] % N)
        self._fold_rows = -(-(self._fold_o + self.W) // N)
        # the N-point inverse transforms of folded bands (complex128: the readings' precision), 1, 2 or 4 at once
        self._ifft_n = {k: Plan((k, N), inverse=True, inplace=True, dtype=np.complex128) for k in (1, 2, 4)}
        # acquisition: lags on an M-point grid (M >= band width)
        self.M = sfft.next_fast_len(self.W)
        self.acq_lag_step = L / self.M
        self._acq_pos = (self.band_f % self.M)
        self.max_bin = int(math.ceil(self.max_cfo_hz / self.df))
        # CFO estimation: block sums of the wiped samples
        divs = [d for d in range(8, 257) if L % d == 0]
        nb = min(divs, key=lambda d: abs(d - 80)) if divs else 1
        self.nblocks = nb
        self.tb = (np.arange(nb) + 0.5) * (L / nb) / self.fs  # block centre times, s
        if nb / (2 * L / self.fs) <= self.track_cfo_hz:
            raise ValueError("track_cfo_hz too large for this period")
        self._pgram: dict = {}
        self._derivw = np.stack([np.ones(self.W), 1j * self.omega, -(self.omega ** 2)]).T / L  # r, r', r''
        self._blk = L // nb
        # planned transforms over buffers of their own (core.fftplan: FFTW when installed): the tracking step's
        # window (its input buffer is the step's scratch), the search's window, the search's batched inverse
        self._fft_trk = Plan(L)
        self._buf = self._fft_trk.inp  # scratch for one window
        self._fft_acq = Plan(L)
        self._ifft_acq = Plan((self._CHUNK, self.M), inverse=True, inplace=True)
        # search scratch, reused (fresh megabyte arrays per call cost as much as the transforms on a busy machine)
        self._bbuf = self._ifft_acq.inp
        self._pbuf = np.empty((self._CHUNK, self.M), np.float32)
        self._xc_half = self.bh + self.max_bin + 2
        # the start-up's strong-pilot scan: the whole carrier range at once, on the centre of the band only
        hs = min(int(strong_band_bins) // 2, bh)
        self._s_half = hs
        self._s_M = 2 * (2 * hs)  # lags at twice the rate the sub-band needs (a grid loss of <= 0.9 dB)
        qs = self.Qc_band[bh - hs:bh + hs]  # bins -hs..hs-1
        self._s_Q = qs.astype(np.complex64)
        self._s_Q2 = (np.abs(qs) ** 2).astype(np.float32)
        self._s_H = 2 * self.max_bin + 1
        H = 2 * self.max_bin + 1
        self._s_ifft = Plan((H, self._s_M), inverse=True, inplace=True)
        self._s_p = np.zeros((H, self._s_M), np.float32)
        # clean correlation energy within +-2 chips at 2 samples per chip, relative to the peak^2
        self._mp_half = 4  # +-2 chips at 2 per chip
        c2 = self._corr2(Q[self.band_idx] * self.Qc_band, 0.0)
        k0 = int(np.argmax(np.abs(c2)))
        win = (k0 + np.arange(-self._mp_half, self._mp_half + 1)) % c2.size
        self.kappa = float(np.sum(np.abs(c2[win]) ** 2) / np.abs(c2[k0]) ** 2)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the lock and the counters."""
        self.track: _Track | None = None
        self._had_lock = False
        self.last_cfo_hz = 0.0
        self.last_delay = 0.0
        self._acq_queue: list[tuple[int, int]] = []
        self._acq_windows = 0  # windows searched since the reset
        self._steady = False  # the steady search has begun (its sweep restarted from the centre)
        self._acq_h = 0  # hypotheses per window of the current queue
        self._pending: list[tuple[float, float]] = []
        self.periods = 0
        self.readings = 0
        self.detections = 0
        self.dropped_periods = 0
        self.bad_samples = 0
        self.acq_steps = 0  # full refinement/verification steps run while acquiring (the costly part on noise)
        self.last_info: dict = {}

    @property
    def locked(self) -> bool:
        return self.track is not None

    @property
    def period_samples(self) -> int:
        return self.L

    @property
    def acq_sweep_periods(self) -> int:
        """Windows one sweep of the whole carrier range takes while acquiring (sub-ranges of
        ``acq_bins_per_period`` hypotheses, one per window): a pilot is found within this many windows, plus
        one for its verification. Once a lock was had, the known carrier's own sub-range takes every other
        window (found again within two), and the rest of the sweep twice as long."""
        return len(self._subranges(self.acq_bins_per_period))

    @property
    def searching_fast(self) -> bool:
        """True while the next window, if searched, gets the start-up search."""
        return self.track is None and not self._had_lock and self._acq_windows < self.acq_start_windows

    @property
    def acq_start_windows(self) -> int:
        """Windows of the start-up search after a reset, before any lock: each adds to the steady search a scan
        of the whole carrier range for a strong pilot (see _strong_scan), so that a pilot present from the start
        at Ec/N0 >= about -3 dB is found on the first window wherever its carrier is."""
        return self._start_windows

    def shift(self, samples: float) -> None:
        """Tell the sounder that the stream jumped by ``samples`` (a gap, from the time stamps): the predicted
        code phase moves with it, modulo the period."""
        if self.track is not None:
            self.track.delay = (self.track.delay - samples) % self.L
        self.last_delay = (self.last_delay - samples) % self.L
        self._pending = [(cfo, (tau - samples) % self.L) for cfo, tau in self._pending]

    # ------------------------------------------------------------------ public processing
    def process(self, samples: np.ndarray, start_time: float = 0.0) -> list[dict]:
        """Readings of every whole window of ``samples`` (windows start at sample 0; a partial last window is
        ignored); t = start_time + middle of the window / samp_rate. Dropped windows give no reading."""
        x = np.asarray(samples)
        out = []
        for k in range(x.size // self.L):
            t = start_time + (k * self.L + self.L / 2.0) / self.fs
            r = self.process_period(x[k * self.L:(k + 1) * self.L], t)
            if r is not None:
                out.append(r)
        return out

    def process_period(self, x: np.ndarray, t: float) -> dict | None:
        """One reading from one window of exactly ``period_samples`` samples, time-stamped ``t`` (the middle of
        the window on the mission clock). None (and ``dropped_periods`` += 1) for a window of garbage."""
        if x.shape != (self.L,):
            raise ValueError(f"a window must hold {self.L} samples, got shape {x.shape}")
        self.periods += 1
        x = np.asarray(x, dtype=np.complex64)
        n_bad = 0
        if not math.isfinite(float(np.sum(x.view(np.float32)))):  # cheap test first (NaN/inf, or a float32 overflow)
            finite = np.isfinite(x)
            n_bad = int(self.L - np.count_nonzero(finite))
        if n_bad:
            self.bad_samples += n_bad
            if n_bad > self.max_bad_fraction * self.L:
                return self._drop(f"{n_bad} bad samples")
            x = np.where(finite, x, np.complex64(0))
        good = 1.0 - n_bad / self.L
        with np.errstate(all="ignore"):
            if self.track is not None:
                # a fresh lock or a missed window: look +-8 samples around the prediction (a lattice first);
                # otherwise the prediction (drift carried forward) is within a sample: Newton from it directly
                tr = self.track
                radius = 8.0 if (tr.misses or tr.n_fixes < 3) else self.track_radius
                res = self._track_step(x, tr.cfo_hz, self._predict_delay(), radius, good)
                if res["detected"]:
                    self._update_track(res)
                else:
                    tr = self.track
                    tr.misses += 1
                    tr.delay = (tr.delay + tr.drift) % self.L
                    if tr.misses > self.max_misses:
                        self._start_acquisition()
            else:
                res = self._acquire(x, good)
        reading = self._reading(res, t)
        if reading is None:
            return self._drop("non-finite reading")
        self.readings += 1
        self.detections += bool(res["detected"])
        self.last_info = {k: v for k, v in res.items() if k not in ("c",)}
        self.last_info["n_bad"] = n_bad
        return reading

    # ------------------------------------------------------------------ internals
    def _drop(self, why: str):
        self.dropped_periods += 1
        self.last_info = {"dropped": why}
        if self.track is not None:
            self.track.delay = (self.track.delay + self.track.drift) % self.L
        return None

    def _predict_delay(self) -> float:
        tr = self.track
        return (tr.delay + tr.drift) % self.L

    def _update_track(self, res: dict) -> None:
        tr = self.track
        step = _wrap(res["delay"] - tr.delay, self.L) / (tr.misses + 1)
        if tr.n_fixes == 0:
            tr.drift = 0.0 if abs(step) > 16 else step
        else:
            tr.drift += 0.3 * (step - tr.drift)
        tr.delay = res["delay"]
        tr.cfo_hz = res["cfo_hz"]
        tr.misses = 0
        tr.n_fixes += 1
        self.last_cfo_hz = tr.cfo_hz
        self.last_delay = tr.delay

    def _start_acquisition(self) -> None:
        self.track = None
        self._acq_queue = []
        self._pending = []

    def _reading(self, res: dict, t: float) -> dict | None:
        c = res["c"]
        n = c.size
        k0 = int(np.argmax(c.real ** 2 + c.imag ** 2))
        # AERPAW's c rolled so that its peak is at index 2 (cr[i] = c[(i + k0 - 2) mod n]), read without the roll
        peak3 = abs(complex(c[(k0 - 1) % n] + c[k0] + c[(k0 + 1) % n]))
        a, b = (2000, 3000) if n >= 3000 else (n // 2, n)
        s0 = (a + k0 - 2) % n
        seg = c[s0:s0 + (b - a)]
        if seg.size < b - a:
            seg = np.concatenate((seg, c[:b - a - seg.size]))
        floor = abs(complex(np.mean(seg)))
        with np.errstate(divide="ignore", invalid="ignore"):
            power_db = 20.0 * math.log10(peak3) - self.rx_gain_db if peak3 > 0 else -math.inf
            quality_db = 20.0 * math.log10(peak3) - 20.0 * math.log10(floor) if peak3 > 0 and floor > 0 else math.nan
        if not (math.isfinite(power_db) and math.isfinite(quality_db) and math.isfinite(t)):
            return None
        nan = math.nan
        if res["detected"]:
            snr_db, rss_dbfs = res["snr_db"], res["rss_dbfs"]
            cfo, delay = res["cfo_hz"], res["delay"]
        else:
            snr_db = rss_dbfs = cfo = delay = nan
        vals = (float(t), power_db, quality_db, snr_db, rss_dbfs, cfo, delay)
        return dict(zip(KEYS["meas"], (float(v) for v in vals)))

    # -- correlation helpers (R = band spectrum of the correlation, i.e. X[band] * conj(Q[band]))
    def _fold(self, R: np.ndarray, phi: float, out: np.ndarray | None = None) -> np.ndarray:
        """The band spectrum, phase-ramped by a lag of ``phi`` samples and folded modulo the chips (into ``out``,
        N complex128, if given): its inverse N-point FFT / sps is r(phi + sps * k), k = 0..N-1."""
        Z = np.zeros(self._fold_rows * self.N, dtype=np.complex128)
        o = self._fold_o
        np.multiply(R, _geom(self.omega[0] * phi, _TWO_PI * phi / self.L, self.W), out=Z[o:o + self.W])
        return Z.reshape(self._fold_rows, self.N).sum(axis=0, out=out)

    def _folded_ifft(self, R: np.ndarray, phis) -> np.ndarray:
        """r at phi + sps * k (k = 0..N-1) for each phi of ``phis`` (1, 2 or 4 of them): rows of a new array."""
        plan = self._ifft_n[len(phis)]
        for i, phi in enumerate(phis):
            self._fold(R, phi, out=plan.inp[i])
        return plan() * (1.0 / self.L)  # unnormalised inverse: x (1/N) x (N/L)

    def _band(self, X: np.ndarray, shift: int) -> np.ndarray:
        """X at the band's bins + shift (an L-point spectrum), complex128, from two slices (no fancy index)."""
        lo = (self.band_f[0] + shift) % self.L
        if lo + self.W <= self.L:
            return X[lo:lo + self.W].astype(np.complex128)
        return np.concatenate((X[lo:], X[:lo + self.W - self.L])).astype(np.complex128)

    def _c_from_R(self, R: np.ndarray, phi: float) -> np.ndarray:
        """AERPAW's correlation vector: r at phi + sps*k, one sample per chip."""
        return self._folded_ifft(R, (phi,))[0]

    def _corr2(self, R: np.ndarray, phi: float) -> np.ndarray:
        """r at 2 samples per chip from phi: element 2k is r(phi + sps*k), 2k+1 is r(phi + sps*(k + 1/2))."""
        c = self._folded_ifft(R, (phi, phi + self.sps / 2.0))
        return c.T.ravel()

    def _lattice_from_R(self, R: np.ndarray, phi0: float) -> np.ndarray:
        """r on a lattice of 4 points per chip starting at phi0: element 4k+i is r(phi0 + sps*(k + i/4))."""
        step = self.sps / 4.0
        lat = self._folded_ifft(R, [phi0 + i * step for i in range(4)])
        return lat.T.ravel()

    def _r_derivs(self, R: np.ndarray, tau: float):
        e = R * _geom(self.omega[0] * tau, _TWO_PI * tau / self.L, self.W)
        return e @ self._derivw

    def _newton_delay(self, R: np.ndarray, tau: float, radius: float) -> tuple[float, complex]:
        t0 = tau
        r0 = None
        for _ in range(4):
            r0, r1, r2 = self._r_derivs(R, tau)
            g = 2.0 * (r0.conjugate() * r1).real
            h = 2.0 * (abs(r1) ** 2 + (r0.conjugate() * r2).real)
            if h >= 0:
                r0 = None
                break
            stepv = max(-2.0, min(2.0, -g / h))
            tau += stepv
            r0 = None
            if abs(stepv) < 1e-3:
                break
        if abs(_wrap(tau - t0, self.L)) > radius + 2.0:
            tau = t0
        if r0 is None:
            r0 = self._r_derivs(R, tau)[0]
        return tau % self.L, r0

    def _periodogram_cfo(self, z: np.ndarray, span_hz: float) -> tuple[float, float]:
        """ML frequency of the block sums z (at block centre times self.tb) within +-span_hz: grid, then
        Newton on |Z(nu)|^2. Returns (nu, |Z(nu)|)."""
        T = self.L / self.fs
        step = 0.25 / T
        key = round(span_hz, 6)
        if key not in self._pgram:
            grid = np.arange(-span_hz, span_hz + step / 2, step)
            self._pgram[key] = (grid, np.exp(-1j * _TWO_PI * np.outer(grid, self.tb)))
        grid, E = self._pgram[key]
        P = np.abs(E @ z)
        i = int(np.argmax(P))
        nu = float(grid[i])
        tt = self.tb - self.tb.mean()
        zc = z * np.exp(-1j * _TWO_PI * nu * self.tb)
        for _ in range(3):
            # |Z(nu + d)|^2 with Z(nu+d) = sum zc e^{-j 2 pi d t}
            e = zc
            Z0 = e.sum()
            Z1 = (e * (-1j * _TWO_PI * tt)).sum()
            Z2 = (e * (-(_TWO_PI * tt) ** 2)).sum()
            g = 2.0 * (Z0.conjugate() * Z1).real
            h = 2.0 * (abs(Z1) ** 2 + (Z0.conjugate() * Z2).real)
            if h >= 0:
                break
            d = max(-step, min(step, -g / h))
            nu += d
            zc = zc * np.exp(-1j * _TWO_PI * d * self.tb)
            if abs(d) < 1e-4:
                break
        return nu, abs(zc.sum())

    def _track_step(self, x: np.ndarray, cfo_pred: float, delay_pred: float, radius: float, good: float) -> dict:
        """One window with a known approximate carrier and code phase: refine both, measure, detect."""
        L, fs, nb, blk = self.L, self.fs, self.nblocks, self._blk
        # 1. residual carrier: the pilot wiped off at the predicted code phase, de-rotated by the predicted
        #    carrier block-wise (the in-block rotation is the same for every block: one matrix-vector product)
        w = -_TWO_PI * cfo_pred / fs
        sh = int(round(delay_pred)) % L
        xq = self._buf  # x * roll(q, sh), without making the rolled template
        np.multiply(x[sh:], self._qc[:L - sh], out=xq[sh:])  # (complex64 x complex64: no casting loop)
        np.multiply(x[:sh], self._qc[L - sh:], out=xq[:sh])
        z = (xq.reshape(nb, blk) @ _geom(0.0, w, blk, np.complex64)).astype(np.complex128)
        z *= _geom(0.0, w * blk, nb)
        nu, _ = self._periodogram_cfo(z, self.track_cfo_hz)
        cfo = cfo_pred + nu
        # 2. de-rotate by the refined carrier, one FFT, band spectrum of the correlation
        np.multiply(x, _geom(0.0, -_TWO_PI * cfo / fs, L, np.complex64), out=xq)
        X = self._fft_trk()  # of xq (the plan's input buffer)
        R = self._band(X, 0) * self.Qc_band
        return self._measure(R, delay_pred, radius, good, cfo)

    def _measure(self, R: np.ndarray, delay_pred: float, radius: float, good: float, cfo: float) -> dict:
        L, sps, N = self.L, self.sps, self.N
        start = delay_pred
        if radius > sps / 4.0:
            # far from the peak (just acquired): best point of a 4-per-chip lattice near the prediction first
            phi0 = delay_pred % (sps / 4.0)
            lat = self._lattice_from_R(R, phi0)
            lat_tau = phi0 + np.arange(lat.size) * (sps / 4.0)
            dist = np.abs((lat_tau - delay_pred + L / 2) % L - L / 2)
            cand = np.flatnonzero(dist <= radius + sps / 4.0)
            start = float(lat_tau[cand[np.argmax(np.abs(lat[cand]))]])
        tau, rpk = self._newton_delay(R, start, radius + sps / 4.0)
        # AERPAW's c at the refined phase (and the half-chip points), noise from the lags away from the peak
        phi = tau % sps
        kpk = int(round((tau - phi) / sps)) % N
        c2 = self._corr2(R, phi)
        c = c2[0::2]
        off = np.abs((np.arange(N) - kpk + N // 2) % N - N // 2) > 8
        co = c[off]
        var_c = float(np.mean(np.abs(co - co.mean()) ** 2))
        # pilot energy within +-2 chips (sub-chip multipath counted whole), noise removed
        win = (2 * kpk + np.arange(-self._mp_half, self._mp_half + 1)) % c2.size
        e_win = float(np.sum(np.abs(c2[win]) ** 2))
        p_hat = (e_win - win.size * var_c) / self.kappa  # |g|^2 Eq^2, single-path equivalent
        stat = abs(rpk) ** 2 / var_c if var_c > 0 else 0.0
        detected = bool(stat >= self.detect_threshold and p_hat > 0)
        # corrections for zeroed bad samples: signal amplitude scales by good, noise variance by good
        c = c / good
        snr_db = rss_dbfs = math.nan
        if p_hat > 0 and var_c > 0:
            p_sig = p_hat / good ** 2
            var_n = var_c / good
            snr_db = 10.0 * math.log10(p_sig / var_n) - 10.0 * math.log10(N)
            rss_dbfs = 10.0 * math.log10(p_sig / (self.Eq * L))
        return {"detected": detected, "stat_db": 10 * math.log10(stat) if stat > 0 else -math.inf,
                "cfo_hz": cfo, "delay": tau, "snr_db": snr_db, "rss_dbfs": rss_dbfs, "c": c}

    # -- acquisition
    def _subranges(self, H: int) -> list[tuple[int, int]]:
        """Carrier hypotheses (in bins) split into sub-ranges, nearest to the last known offset first."""
        D = self.max_bin
        centre = int(round(self.last_cfo_hz / self.df))
        centre = max(-D, min(D, centre))
        lo0 = max(-D, centre - H // 2)
        hi0 = min(D, lo0 + H - 1)
        out = [(lo0, hi0)]
        left, right = lo0 - 1, hi0 + 1
        while left >= -D or right <= D:
            if right <= D:
                out.append((right, min(D, right + H - 1)))
                right += H
            if left >= -D:
                out.append((max(-D, left - H + 1), left))
                left -= H
        return out

    _CHUNK = 8  # hypotheses per batched inverse FFT (8 rows of 64 kB: in cache from fill to power)

    def _search_power(self, X: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Correlation power over hypotheses lo..hi (bins) and all lags (M-point grid): (p, scale), p the H x M
        |r|^2 (float32, a view of a buffer reused by the next call), scale per row 1 / the mean over the lags,
        from Parseval (sum over the lags of |r|^2 = sum over the band of |X Q*|^2 / M), so that each row costs
        one in-place M-point inverse FFT (unnormalised: the mean is then the band energy itself) and one pass
        for |r|^2."""
        W, M, bh = self.W, self.M, self.bh
        H = hi - lo + 1
        a = self._xc_half + self.band_f[0] + lo
        Xs = X[a:a + W + H - 1]  # X is the centred spectrum (see _centred): the rows are views of one slice
        view = np.lib.stride_tricks.as_strided(Xs, shape=(H, W), strides=(Xs.strides[0], Xs.strides[0]),
                                               writeable=False)
        ax2 = Xs.real ** 2 + Xs.imag ** 2
        energy = np.correlate(ax2, self._Q2_band, "valid")  # sum over the band of |X Q*|^2, per row
        scale = 1.0 / np.maximum(energy.astype(np.float64), 1e-30)
        if self._pbuf.shape[0] < H:
            self._pbuf = np.empty((H, M), np.float32)
        out = self._pbuf[:H]
        B = self._bbuf
        for s in range(0, H, self._CHUNK):
            v = view[s:s + self._CHUNK]
            n = v.shape[0]
            Bv = B[:n]
            Bv[:, bh + 1:M - bh] = 0
            np.multiply(v[:, bh:], self.Qc_band64[bh:], out=Bv[:, :bh + 1])
            np.multiply(v[:, :bh], self.Qc_band64[:bh], out=Bv[:, M - bh:])
            F = self._ifft_acq.rows(n)()  # in place in the buffer
            _abs2(F, out[s:s + n])
        return out, scale

    def _search(self, X: np.ndarray, lo: int, hi: int):
        """Per hypothesis lo..hi: the peak over the mean correlation power of its lags, and the lag of that peak
        (samples)."""
        p, scale = self._search_power(X, lo, hi)
        am = np.argmax(p, axis=1)
        return p[np.arange(p.shape[0]), am] * scale, am * self.acq_lag_step

    def _centred(self, X: np.ndarray) -> np.ndarray:
        """The bins -K..K of an L-point spectrum as one contiguous array (K = band half-width + carrier range +
        the two bins the search and the gate look beyond it): every search row is then a slice of it."""
        K = self._xc_half
        return np.concatenate((X[self.L - K:], X[:K + 1]))

    def _scan_rows(self, Xc: np.ndarray, i0: int, H: int) -> tuple[np.ndarray, np.ndarray]:
        """The strong-pilot scan's rows i0..i0+H-1 (carrier bins i - max_bin): per row the peak over the mean of
        the sub-band correlation power, and the lag of that peak (in steps of L / _s_M samples)."""
        hs, Ms, D = self._s_half, self._s_M, self.max_bin
        a = self._xc_half - D - hs + i0
        Xs = Xc[a:a + H + 2 * hs - 1]
        view = np.lib.stride_tricks.as_strided(Xs, shape=(H, 2 * hs), strides=(Xs.strides[0], Xs.strides[0]),
                                               writeable=False)
        energy = np.correlate(Xs.real ** 2 + Xs.imag ** 2, self._s_Q2, "valid")
        plan = self._s_ifft.rows(H)
        B = plan.inp
        B[:, hs:Ms - hs] = 0
        np.multiply(view[:, hs:], self._s_Q[hs:], out=B[:, :hs])
        np.multiply(view[:, :hs], self._s_Q[:hs], out=B[:, Ms - hs:])
        p = _abs2(plan(), self._s_p[:H])
        am = np.argmax(p, axis=1)
        return p[np.arange(H), am] / np.maximum(energy.astype(np.float64), 1e-30), am

    def _strong_scan(self, x: np.ndarray, X: np.ndarray, Xc: np.ndarray, good: float,
                     part: int = 0) -> tuple[dict | None, float]:
        """The start-up's scan for a strong pilot: the carrier hypotheses of +-max_cfo_hz (789 bins), the inner
        half of them (part 0: within +-max_cfo_hz/2) or the outer half (part 1), at once, each on the centre of
        the band only (``strong_band_bins``, 128: +-2 kHz of the +-124 kHz; its share of the matched filter's
        energy is 2 x 64/4095 x 0.5 x (1 + 1) ~ 1/32, i.e. 15 dB less than the full band) with lags every L/256
        samples (the sub-band's correlation peak is L/128 wide). The cells cost 1/32 of the full-band ones: the
        whole range costs about as much as 25 full-band hypotheses, half of it per window. A pilot present
        from the start at post-correlation SNR 36 dB (Ec/N0 0 dB) peaks there at ~20 dB over the mean, less
        the carrier and lag grid losses (<= 3.9 and 0.9 dB); noise, over ~1e5 independent cells, passes the
        13.5 dB threshold about once in 5e4 windows, and a peak that passes is refined on the full band (3
        carrier bins, all lags) and by a tracking step before it is believed (the strong threshold, 15 dB)."""
        Hs, D = self._s_H, self.max_bin
        q = Hs // 4
        pieces = [(q, Hs - 2 * q)] if part == 0 else [(0, q), (Hs - q, q)]
        got = [self._scan_rows(Xc, i0, H) for i0, H in pieces]
        ratio = np.concatenate([g[0] for g in got])
        am = np.concatenate([g[1] for g in got])
        rows = np.concatenate([np.arange(i0, i0 + H) for i0, H in pieces])
        Ms = self._s_M
        i = int(np.argmax(ratio))
        best = float(ratio[i])
        if best < self.strong_scan_threshold:
            return None, best
        d = int(rows[i]) - D
        tau_c = am[i] * (self.L / Ms)
        # the full band at that carrier (and its neighbours): the code phase to half a chip, near the coarse one
        lo, hi = max(-D, d - 1), min(D, d + 1)
        pf, scale = self._search_power(Xc, lo, hi)
        lags = np.arange(self.M) * self.acq_lag_step
        near = np.abs((lags - tau_c + self.L / 2) % self.L - self.L / 2) <= 2 * self.L / Ms
        cols = np.flatnonzero(near)
        sub = pf[:, cols] * scale[:, None]
        r, c = np.unravel_index(int(np.argmax(sub)), sub.shape)
        self.acq_steps += 1
        res = self._track_step(x, (lo + r) * self.df, float(lags[cols[c]]), self.acq_lag_step, good)
        if res["detected"] and res["stat_db"] >= self.strong_threshold_db:
            return self._locked(x, res, good, best), best
        return None, best

    def _gate(self, X: np.ndarray, cfo: float, tau: float) -> bool:
        """A candidate of the previous window, looked at on this one before the full verification: its own
        cells only (the nearest carrier bin and its two neighbours, lags within +-2 grid steps, which holds the
        code phase drift of 20 ppm many times over), at least ``gate_threshold`` over the mean. On noise a
        window's 45 cells (3 candidates) pass 8 dB about once in 12 windows, so the full step runs rarely;
        a candidate that is a pilot at the acquisition threshold passes almost always."""
        d0 = max(-self.max_bin, min(self.max_bin, int(round(cfo / self.df))))
        m0 = int(round(tau / self.acq_lag_step))
        p, scale = self._search_power(X, d0 - 1, d0 + 1)
        cols = (m0 + np.arange(-2, 3)) % self.M
        return bool((p[:, cols].max(axis=1) * scale).max() >= self.gate_threshold)

    def _locked(self, x: np.ndarray, res: dict, good: float, ratio: float) -> dict:
        # A candidate refined from a cell a few bins off (a strong pilot's leakage into the next sub-range) may
        # stop short of the carrier (its periodogram spans +-track_cfo_hz): refine again from where it stopped,
        # so that the first reading of a lock is as good as the ones that follow.
        for _ in range(2):
            res2 = self._track_step(x, res["cfo_hz"], res["delay"], self.track_radius, good)
            if not res2["detected"] or res2["stat_db"] < res["stat_db"] + 0.1:
                break
            res = res2
        self._had_lock = True
        self.track = _Track(cfo_hz=res["cfo_hz"], delay=res["delay"])
        self.track.n_fixes = 1
        self.last_cfo_hz = res["cfo_hz"]
        self.last_delay = res["delay"]
        self._pending = []
        res["acq_ratio_db"] = 10 * math.log10(max(ratio, 1e-30))
        return res

    def _acquire(self, x: np.ndarray, good: float) -> dict:
        # candidates of the previous window, verified on this one
        np.copyto(self._fft_acq.inp, x)
        X = self._fft_acq()  # valid until the next window's search (the tracking step has its own buffers)
        Xc = self._centred(X)
        pending, self._pending = self._pending, []
        for cfo, tau in pending:
            if not self._gate(Xc, cfo, tau):
                continue
            self.acq_steps += 1
            res = self._track_step(x, cfo, tau, self.acq_lag_step + 2.0, good)
            if res["detected"] and res["stat_db"] >= self.confirm_threshold_db:
                return self._locked(x, res, good, 0.0)
        # the start-up search: windows of the sweep at full sensitivity from the last known carrier outwards
        # (the 1st, 4th, ...) and of the scan for a strong pilot, the inner carriers on the 2nd, 5th, ... and the
        # outer ones on the 3rd, 6th, ... (each about the cost of a sweep's window: the start-up costs what the
        # steady search does); once it is over, the sweep starts again from the centre
        if self.searching_fast:
            self._acq_windows += 1
            phase = (self._acq_windows - 1) % 3
            if phase:
                res, best = self._strong_scan(x, X, Xc, good, phase - 1)
                return res if res is not None else self._not_found(X, good, best)
        elif not self._steady:
            self._steady = True
            self._acq_queue = []
        H = self.acq_bins_per_period
        if not self._acq_queue or H != self._acq_h:
            self._acq_h = H
            self._acq_queue = self._subranges(H)
            self._acq_pos_i = 0
            self._acq_tick = 0
        n = len(self._acq_queue)
        if self._had_lock and n > 1:
            # the carrier was known: its own sub-range (the first) every other window, the sweep in between,
            # so that a pilot back after a fade is found within two windows however long it was away
            if self._acq_tick % 2 == 0:
                i = 0
            else:
                i = 1 + self._acq_pos_i % (n - 1)
                self._acq_pos_i += 1
        else:
            i = self._acq_pos_i % n
            self._acq_pos_i = (i + 1) % n
        self._acq_tick += 1
        lo, hi = self._acq_queue[i]
        r, g = self._search(Xc, lo, hi)
        bins, ratios, lags = [np.arange(lo, hi + 1)], [r], [g]
        searched = {(lo, hi)}
        # a strong peak at the edge of the sub-range may be the Doppler sidelobe of a pilot next door: look there
        for _ in range(n):
            j = int(np.argmax(r))
            if r[j] < self.refine_threshold:
                break
            d = lo + j
            if d - lo <= 1 and lo > -self.max_bin:
                nb = (max(-self.max_bin, lo - H), lo - 1)
            elif hi - d <= 1 and hi < self.max_bin:
                nb = (hi + 1, min(self.max_bin, hi + H))
            else:
                break
            if nb in searched:
                break
            searched.add(nb)
            lo, hi = nb
            r, g = self._search(Xc, lo, hi)
            bins.append(np.arange(lo, hi + 1))
            ratios.append(r)
            lags.append(g)
        bins, ratios, lags = np.concatenate(bins), np.concatenate(ratios), np.concatenate(lags)
        best = float(ratios.max())
        # Candidates: the strongest cells above the acquisition threshold (not sidelobes of one another). With
        # ~1e6 cells searched, noise alone reaches ~11.6 dB, so a candidate is believed on this window only if
        # its refined peak is far above that (strong_threshold_db); otherwise it is verified on the next window,
        # independent data, where only its own few cells are looked at (confirm_threshold_db).
        order = np.argsort(ratios)[::-1]
        picked = []
        for k in order[: 8 * self.acq_candidates]:
            if ratios[k] < self.acq_threshold or len(picked) >= self.acq_candidates:
                break
            d, tau = int(bins[k]), float(lags[k])
            if any(abs(d - d2) <= 1 and abs(_wrap(tau - t2, self.L)) <= 2 * self.acq_lag_step for d2, t2, _ in picked):
                continue
            picked.append((d, tau, float(ratios[k])))
        self._pending = []
        for n_c, (d, tau, ratio) in enumerate(picked):
            if n_c == 0 and ratio >= self.refine_threshold:
                # strong enough to be worth refining now (noise gets here about once in 60 windows)
                self.acq_steps += 1
                res = self._track_step(x, d * self.df, tau, self.acq_lag_step, good)
                if res["detected"] and res["stat_db"] >= self.strong_threshold_db:
                    return self._locked(x, res, good, best)
                self._pending.append((res["cfo_hz"], res["delay"]))
            else:
                self._pending.append((d * self.df, tau))
        return self._not_found(X, good, best)

    def _not_found(self, X: np.ndarray, good: float, best: float) -> dict:
        """Not found: AERPAW's readings at the last known carrier and phase, nothing calibrated."""
        dl = int(round(self.last_cfo_hz / self.df))
        R = self._band(X, dl) * self.Qc_band
        c = self._c_from_R(R, self.last_delay % self.sps) / good
        return {"detected": False, "c": c, "acq_ratio_db": 10 * math.log10(max(best, 1e-30)),
                "cfo_hz": math.nan, "delay": math.nan}

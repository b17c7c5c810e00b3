"""The sounder's cold start and its planned FFTs (core only, numpy signals: fast).

- The start-up search scans the whole +-12 kHz for a strong pilot on the centre of the band (128 of the 8151
  band bins): that sub-band holds 2 x 64/4095 x (1 + cos 0) / 2 ~ 1/32 of the matched filter's energy (the
  raised-cosine spectrum is flat near its centre), i.e. 15 dB less than the full band. At Ec/N0 0 dB the full
  band gives a post-correlation SNR of 0 + 10 log10(4095) = 36.1 dB; the scan's cells then hold >= 36.1 - 15 -
  3.9 (half a carrier bin) - 0.9 (half a lag step at twice the sub-band's rate) = 16.3 dB, over its 13.5 dB
  threshold, wherever the carrier is. The scan takes the lower carriers on the 2nd start-up window and the
  upper ones on the 3rd (the 1st is the sweep's centre), so the first calibrated reading is at window 1 or 2,
  with the right carrier.
- core.fftplan: FFTW (pyfftw) and pocketfft plans give numpy's unnormalised transforms to float32 rounding.
"""
import math

import numpy as np
import pytest

from afar_blocks.core import fftplan
from afar_blocks.core.fftplan import Plan
from afar_blocks.core.sounder import PnSounder
from afar_blocks.core.waveform import AFAR_PILOT

L = AFAR_PILOT.period_samples
FS = AFAR_PILOT.samp_rate
SPS = AFAR_PILOT.samples_per_chip


def _pilot(n_periods, snr_db, cfo_hz, seed, start):
    """n periods of the pilot (code phase ``start``), carrier offset, white noise at Ec/N0 ``snr_db``."""
    rng = np.random.default_rng(seed)
    n = np.arange(n_periods * L)
    p = AFAR_PILOT.period.astype(np.complex128)
    s = p[(n + start) % L] * np.exp(2j * np.pi * cfo_hz / FS * n + 1j * rng.uniform(0, 2 * np.pi))
    nv = math.sqrt(float(np.mean(np.abs(p) ** 2)) * SPS / 10 ** (snr_db / 10))
    return (s + nv * (rng.standard_normal(s.size) + 1j * rng.standard_normal(s.size)) / math.sqrt(2)).astype(np.complex64)


@pytest.mark.parametrize("snr_db,cfo_hz,seed", [(0.0, -11_817.3, 1), (0.0, 11_503.9, 2), (0.0, 6_015.2, 3),
                                                (10.0, -4_444.4, 4)])
def test_strong_pilot_found_anywhere_by_the_start_up_scan(snr_db, cfo_hz, seed):
    snd = PnSounder()
    x = _pilot(4, snr_db, cfo_hz, seed, start=7777 * seed)
    first = None
    for k in range(4):
        r = snd.process_period(x[k * L:(k + 1) * L], k)
        if r is not None and not math.isnan(r["cfo_hz"]):
            # the ML carrier over a 32.76 ms period at post-correlation SNR >= 36 dB: well within 50 Hz
            assert abs(r["cfo_hz"] - cfo_hz) < 50.0, r
            first = k if first is None else first
    assert first is not None and first <= 2, first
    assert snd.acq_start_windows >= 2  # the scan's window is within the start-up


@pytest.mark.parametrize("backend", ["pocketfft"] + (["fftw"] if fftplan.BACKEND == "fftw" else []))
def test_planned_ffts_equal_numpy(backend):
    rng = np.random.default_rng(0)
    x = (rng.standard_normal(L) + 1j * rng.standard_normal(L)).astype(np.complex64)
    f = Plan(L, backend=backend)
    f.inp[:] = x
    ref = np.fft.fft(x.astype(np.complex128))
    # float32 FFT rounding: ~1e-7 x log2(n) relative to the largest bin (sqrt(L) x the rms input here)
    assert np.max(np.abs(f() - ref)) < 1e-5 * np.max(np.abs(ref))
    b = Plan((8, 8192), inverse=True, inplace=True, backend=backend)
    y = (rng.standard_normal((8, 8192)) + 1j * rng.standard_normal((8, 8192))).astype(np.complex64)
    b.inp[:] = y
    ref = np.fft.ifft(y.astype(np.complex128), axis=1) * 8192  # unnormalised
    assert np.max(np.abs(b() - ref)) < 1e-5 * np.max(np.abs(ref))
    b.inp[:3] = y[:3]  # a plan over the leading rows only leaves the others alone
    b.inp[3:] = 0
    out = b.rows(3)()
    assert out.shape == (3, 8192) and np.max(np.abs(out - ref[:3])) < 1e-5 * np.max(np.abs(ref))
    assert not np.any(b.out[3:])
    with pytest.raises(ValueError, match="backend"):
        Plan(16, backend="mkl")

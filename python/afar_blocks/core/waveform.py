"""The AERPAW AFAR pilot: a BPSK pseudo-noise sequence, zero-stuffed and shaped by a root-raised cosine.

Pure numpy re-implementations of the GNU Radio pieces the AERPAW transmitter used, so that the waveform is
known to the receiver and to the digital twin without a flowgraph:

- :func:`glfsr_bits` is ``digital.glfsr_source_b(degree, True, mask, seed)`` (a Galois LFSR),
- :func:`root_raised_cosine` is ``filter.firdes.root_raised_cosine(gain, fs, rs, alpha, ntaps)``,
- :class:`PilotSpec` holds every parameter (defaults: DESIGN.md "Waveform") and builds one period of the
  transmitted samples, as the GNU Radio chain glfsr -> chunks_to_symbols -> interp_fir_filter(x16) -> x0.6
  produces it once its filter is full.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

# GNU Radio's default (primitive) masks, digital.glfsr.glfsr_mask(degree), for degree 1..32.
GLFSR_MASKS = (
    0x1, 0x3, 0x5, 0x9, 0x12, 0x21, 0x41, 0x8E, 0x108, 0x204, 0x402, 0x829, 0x100D, 0x2015, 0x4001, 0x8016,
    0x10004, 0x20013, 0x40013, 0x80004, 0x100002, 0x200001, 0x400010, 0x80000D, 0x1000004, 0x2000023,
    0x4000013, 0x8000004, 0x10000002, 0x20000029, 0x40000004, 0x80000057,
)


def glfsr_mask(degree: int) -> int:
    """GNU Radio's default feedback mask for a Galois LFSR of this degree."""
    if not 1 <= degree <= len(GLFSR_MASKS):
        raise ValueError(f"LFSR degree must be 1..{len(GLFSR_MASKS)}, got {degree}")
    return GLFSR_MASKS[degree - 1]


def glfsr_bits(degree: int = 12, mask: int = 0, seed: int = 1, n: int | None = None) -> np.ndarray:
    """Bits of GNU Radio's ``glfsr_source_b(degree, repeat=True, mask, seed)``; one period (2**degree - 1) by
    default. mask=0 means GNU Radio's default mask for the degree, as in the block."""
    if mask == 0:
        mask = glfsr_mask(degree)
    if seed == 0:
        raise ValueError("an LFSR seeded with 0 stays at 0: give a non-zero seed")
    period = (1 << degree) - 1
    count = period if n is None else int(n)
    # The LFSR is a scalar recurrence; it runs once per period at set-up, never per received sample.
    out = np.empty(min(count, period), dtype=np.uint8)
    sr = seed
    for i in range(out.size):
        bit = sr & 1
        sr >>= 1
        if bit:
            sr ^= mask
        out[i] = bit
    if count > period:
        out = np.resize(out, count)
    return out


def root_raised_cosine(gain: float, fs: float, rs: float, alpha: float, ntaps: int) -> np.ndarray:
    """``gnuradio.filter.firdes.root_raised_cosine`` in numpy (same formula, same normalisation: taps sum to
    ``gain``)."""
    ntaps = int(ntaps) | 1
    spb = fs / rs
    idx = np.arange(ntaps) - ntaps // 2
    x1 = np.pi * idx / spb
    x2 = 4.0 * alpha * idx / spb
    x3 = x2 * x2 - 1.0
    taps = np.empty(ntaps)
    with np.errstate(divide="ignore", invalid="ignore"):
        regular = np.abs(x3) >= 1e-6
        centre = idx == 0
        num = np.where(
            centre,
            np.cos((1 + alpha) * x1) + (1 - alpha) * np.pi / (4 * alpha),
            np.cos((1 + alpha) * x1) + np.sin((1 - alpha) * x1) / (4 * alpha * idx / spb),
        )
        taps_regular = 4 * alpha * num / (x3 * np.pi)
        # The two points where the formula is 0/0: GNU Radio's limit expression.
        y3 = (1 - alpha) * x1
        y2 = (1 + alpha) * x1
        num_s = (np.sin(y2) * (1 + alpha) * np.pi - np.cos(y3) * ((1 - alpha) * np.pi * spb) / (4 * alpha * idx)
                 + np.sin(y3) * spb * spb / (4 * alpha * idx * idx))
        den_s = -32 * np.pi * alpha * alpha * idx / spb
        taps_special = 4 * alpha * num_s / den_s
    taps[:] = np.where(regular, taps_regular, taps_special)
    if alpha == 1:
        taps[~regular] = -1.0
    return taps * gain / taps.sum()


@dataclass(frozen=True)
class PilotSpec:
    """Every parameter of the pilot; the defaults are AERPAW's AFAR channel sounder."""

    degree: int = 12
    mask: int = 0
    seed: int = 1
    samples_per_chip: int = 16
    samp_rate: float = 2e6
    rolloff: float = 0.99
    ntaps: int = 161
    amplitude: float = 0.6
    carrier_hz: float = 3.24e9

    def __post_init__(self):
        if self.samples_per_chip < 2:
            raise ValueError("samples_per_chip must be at least 2")
        if not 0 < self.rolloff <= 1:
            raise ValueError("rolloff must be in (0, 1]")
        if self.samp_rate <= 0:
            raise ValueError("samp_rate must be positive")

    @property
    def chip_rate(self) -> float:
        return self.samp_rate / self.samples_per_chip

    @property
    def chips(self) -> int:
        return (1 << self.degree) - 1

    @property
    def period_samples(self) -> int:
        return self.chips * self.samples_per_chip

    @property
    def period_s(self) -> float:
        return self.period_samples / self.samp_rate

    def as_dict(self) -> dict:
        return asdict(self)

    @cached_property
    def symbols(self) -> np.ndarray:
        """One period of chips as +-1 (bit 0 -> -1, bit 1 -> +1), float64."""
        return glfsr_bits(self.degree, self.mask, self.seed).astype(np.float64) * 2.0 - 1.0

    @cached_property
    def taps(self) -> np.ndarray:
        """The pulse-shaping taps, as GNU Radio's firdes builds them (gain = samples per chip)."""
        return root_raised_cosine(self.samples_per_chip, self.samp_rate, self.chip_rate, self.rolloff, self.ntaps)

    @cached_property
    def period(self) -> np.ndarray:
        """One period of the transmitted complex samples in steady state (complex64): the circular convolution
        of the zero-stuffed chips with the taps, times the amplitude. Sample k of the stream of a GNU Radio
        chain started at time 0 equals period[k % period_samples] for k >= ntaps - 1."""
        up = np.zeros(self.period_samples)
        up[:: self.samples_per_chip] = self.symbols
        h = np.zeros(self.period_samples)
        h[: self.taps.size] = self.taps
        y = np.fft.ifft(np.fft.fft(up) * np.fft.fft(h)).real * self.amplitude
        return y.astype(np.complex64)

    def stream(self, n: int, start: int = 0) -> np.ndarray:
        """Samples start..start+n of the transmitted stream, including the filter's start-up transient of a
        chain started at sample 0 (so that it equals GNU Radio's chain exactly)."""
        idx = np.arange(start, start + n)
        out = self.period[idx % self.period_samples].copy()
        head = idx < self.ntaps - 1
        if head.any():
            up = np.zeros(self.ntaps - 1)
            sps = self.samples_per_chip
            nchips = (self.ntaps - 2) // sps + 1
            up[: nchips * sps: sps] = self.symbols[:nchips]
            lin = np.convolve(up, self.taps)[: self.ntaps - 1] * self.amplitude
            out[head] = lin[idx[head]].astype(np.complex64)
        return out


AFAR_PILOT = PilotSpec()

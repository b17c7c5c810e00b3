"""Planned FFTs over fixed buffers: FFTW (through pyfftw, Debian's python3-pyfftw) when it is installed, else
scipy's pocketfft, with the same results to float32 rounding.

The sounder's transforms have fixed sizes (a 65520-point window, batches of 8192-point inverse transforms), so
each gets a plan over a buffer of its own, made once. FFTW with ``FFTW_ESTIMATE`` (no measuring: a plan costs
microseconds) is 2.3..2.8x faster than pocketfft at these sizes on one core (65520 points: 0.28 vs 0.79 ms;
8192 points: 25 vs 58 us; bench/bench_sounder.py prints the backend it ran with).

Both directions are unnormalised (the inverse is not divided by the size): callers scale where they need to.
``AFAR_FFT=scipy`` in the environment forces the pocketfft path (to compare the two).
"""
from __future__ import annotations

import os

import numpy as np
import scipy.fft as sfft

try:  # pragma: no cover - depends on the machine
    import pyfftw as _pyfftw
except ImportError:  # pragma: no cover
    _pyfftw = None

if os.environ.get("AFAR_FFT", "").lower() == "scipy":
    _pyfftw = None

BACKEND = "fftw" if _pyfftw is not None else "pocketfft"


def _empty(shape, dtype):
    if _pyfftw is not None:
        return _pyfftw.empty_aligned(shape, dtype=dtype)
    return np.empty(shape, dtype)


def _fftw_plan(inp, out, inverse: bool):
    """FFTW's plan along the last axis of ``inp`` into ``out``, measured by estimate only (microseconds)."""
    return _pyfftw.FFTW(inp, out, axes=(-1,), direction="FFTW_BACKWARD" if inverse else "FFTW_FORWARD",
                        flags=("FFTW_ESTIMATE",), threads=1)


class Plan:
    """An unnormalised FFT along the last axis of the fixed buffer ``inp`` (complex), into ``out`` (the same
    buffer when ``inplace``). Fill ``inp`` (or a leading slice of its rows, see ``rows``), call, read ``out``:
    the result is overwritten by the next call."""

    def __init__(self, shape, *, inverse: bool = False, inplace: bool = False, dtype=np.complex64,
                 backend: str | None = None):
        if backend not in (None, "fftw", "pocketfft"):
            raise ValueError(f"backend must be 'fftw' or 'pocketfft', got {backend!r}")
        if backend == "fftw" and _pyfftw is None:
            raise ValueError("backend 'fftw' asked for, but pyfftw is not installed (Debian: python3-pyfftw)")
        use_fftw = _pyfftw is not None and backend != "pocketfft"
        self.shape = tuple(int(s) for s in np.atleast_1d(shape))
        self.inverse = bool(inverse)
        self.inp = _empty(self.shape, dtype)
        self.inp[...] = 0
        self.out = self.inp if inplace else _empty(self.shape, dtype)
        self._fftw = _fftw_plan(self.inp, self.out, self.inverse) if use_fftw else None
        self._sub: dict[int, Plan] = {}

    def __call__(self) -> np.ndarray:
        if self._fftw is not None:
            self._fftw.execute()  # raw FFTW: unnormalised both ways (__call__ would scale one of them)
        elif self.inverse:
            self.out[...] = sfft.ifft(self.inp, axis=-1, norm="forward", workers=1,
                                      overwrite_x=self.out is self.inp)
        else:
            self.out[...] = sfft.fft(self.inp, axis=-1, workers=1)
        return self.out

    def rows(self, n: int) -> "Plan":
        """A plan over the first ``n`` rows of this (2-D) plan's buffers (views: fill ``self.inp[:n]``)."""
        if n == self.shape[0]:
            return self
        p = self._sub.get(n)
        if p is None:
            p = Plan.__new__(Plan)
            p.shape = (n,) + self.shape[1:]
            p.inverse = self.inverse
            p.inp = self.inp[:n]
            p.out = self.out[:n] if self.out is not self.inp else p.inp
            p._sub = {}
            # the same backend as this plan
            p._fftw = _fftw_plan(p.inp, p.out, self.inverse) if self._fftw is not None else None
            self._sub[n] = p
        return p

"""realtime_source: samples on the wall clock that do not wait for the flowgraph, dropped as UHD drops them.

A thin GNU Radio shell over :mod:`afar_blocks.core.realtime`: a :class:`~afar_blocks.core.realtime.WallClockProducer`
thread (UHD's transport thread) makes the samples of a generator at ``samp_rate`` as their time comes, into a
bounded :class:`~afar_blocks.core.realtime.DropRing` (``buffer_s`` seconds of samples: UHD's frames plus the
flowgraph's buffer); what the downstream does not take in time is lost, as after a B210 overflow: an "O" on
stderr (at most one line a second), and the next sample delivered carries a fresh ``rx_time`` tag, the tuple
(uint64 secs, double frac) of gr-uhd (the first sample too, with ``rx_rate``).

The generator: ``kind`` "pn" (the AFAR pilot at ``ecn0_db`` Ec/N0 and ``cfo_hz`` in white noise), "file" (a
cfile at ``path``, in a loop), "noise" (white noise only: the pilot absent), or any Python callable given as
``generator`` (n -> samples, or (samples, [(offset, t)]) for a generator with gaps of its own, e.g.
``IqTwin.generate``; optional ``.skip(n)``, or ``skip=``). ``epoch``: the time of the first sample (seconds;
"now": the host's UNIX time at start, as a B210 after set_time_now; or a callable called at start).
``on_gap(dict)`` is called (in the block's thread) for every gap as the first sample after it leaves: t (its
time), lost_samples, overflows (the count so far).

Counters: ``overflows()``, ``lost_samples()``, ``late_samples()`` (the generator itself could not keep up:
skipped, counted apart), ``stats()`` (all of them, JSON-ready).
"""
import sys
import threading
import time

import numpy as np
import pmt
from gnuradio import gr

from .core.realtime import FileGenerator, PilotGenerator, WallClockProducer

_RX_TIME = pmt.intern("rx_time")
_RX_RATE = pmt.intern("rx_rate")


def rx_time_pmt(secs: int, frac: float):
    """gr-uhd's rx_time tag value: (uint64 whole seconds, double fraction)."""
    return pmt.make_tuple(pmt.from_uint64(max(int(secs), 0)), pmt.from_double(float(frac)))


def make_generator(kind, samp_rate, path="", ecn0_db=10.0, cfo_hz=0.0, seed=0):
    """The generator of a ``kind`` (see the module documentation)."""
    from .core.waveform import PilotSpec
    if kind == "pn":
        return PilotGenerator(PilotSpec(samp_rate=float(samp_rate)), ecn0_db=ecn0_db, cfo_hz=cfo_hz, seed=seed)
    if kind == "noise":
        rng = np.random.default_rng(seed)
        s = np.float32(np.sqrt(0.5))
        return lambda n: rng.standard_normal(2 * int(n), dtype=np.float32).view(np.complex64) * s
    if kind == "file":
        if not path:
            raise ValueError("realtime_source: kind 'file' needs a path")
        return FileGenerator(path)
    raise ValueError(f"realtime_source: unknown kind {kind!r} (pn, noise, file, or a generator)")


class realtime_source(gr.sync_block):
    """Samples made on the wall clock, dropped when not taken (see the module documentation)."""

    def __init__(self, samp_rate=2e6, kind="pn", path="", ecn0_db=10.0, cfo_hz=0.0, seed=0, generator=None,
                 epoch=0.0, buffer_s=0.25, chunk=16384, print_overflows=True, on_time=None, skip=None,
                 on_gap=None):
        gr.sync_block.__init__(self, name="afar_realtime_source", in_sig=None, out_sig=[np.complex64])
        self.fs = float(samp_rate)
        gen = generator if generator is not None else make_generator(kind, samp_rate, path, ecn0_db, cfo_hz, seed)
        if not callable(gen) and hasattr(gen, "generate"):
            gen = gen.generate
        if not buffer_s > 0:
            raise ValueError(f"realtime_source: buffer_s must be positive, got {buffer_s!r}")
        self._epoch = epoch
        self.print_overflows = bool(print_overflows)
        self._o_last = 0.0
        self._o_pending = 0
        self._o_lock = threading.Lock()
        if skip is None:
            skip = getattr(generator if generator is not None else gen, "skip", None)
        self.producer = WallClockProducer(gen, self.fs, epoch=0.0 if (epoch == "now" or callable(epoch))
                                          else float(epoch), chunk=int(chunk),
                                          capacity=max(int(chunk), int(round(buffer_s * self.fs))),
                                          skip=skip, on_overflow=self._on_overflow, on_time=on_time)
        self.ring = self.producer.ring
        self.on_gap = on_gap
        self.gaps = 0
        self._gap_list = []
        self._next_v = None
        self._first = True

    # -- counters
    def overflows(self):
        return self.ring.overflows

    def lost_samples(self):
        return self.ring.lost

    def late_samples(self):
        return self.producer.stats.late

    def stats(self):
        return self.producer.snapshot()

    def gap_list(self):
        """The gaps in the delivered stream (overflows, and the generator's own lateness or gaps), as the
        downstream sees them: dicts offset (first sample after), t, lost_samples, overflows (the most recent)."""
        return list(self._gap_list)

    # -- UHD's "O"
    def _on_overflow(self, n):
        if not self.print_overflows:
            return
        with self._o_lock:
            self._o_pending += n
            now = time.monotonic()
            if now - self._o_last < 1.0:
                return
            self._o_last = now
            k, self._o_pending = self._o_pending, 0
        sys.stderr.write("O" if k == 1 else f"O[{k}]")
        sys.stderr.flush()

    # -- streaming
    def start(self):
        if self._epoch == "now" or callable(self._epoch):
            t = time.time() if self._epoch == "now" else float(self._epoch())
            p = self.producer
            p.epoch_s, p.epoch_f = int(t // 1), float(t - t // 1)
        self.producer.start()
        return True

    def stop(self):
        self.producer.stop()
        return True

    def work(self, input_items, output_items):
        out = output_items[0]
        x, marks = self.ring.get(len(out), timeout=0.1)
        n = len(x)
        if n == 0:
            if not self.producer.running:
                if self.producer.error is not None:
                    self.logger.error(f"the generator failed: {self.producer.error!r}")
                return -1
            return 0
        out[:n] = x
        base = self.nitems_written(0)
        base_v = self._next_v  # the virtual index sample 0 of this call has, were the stream continuous
        for off, v in marks:
            secs, frac = self.producer.time_of(v)
            self.add_item_tag(0, base + off, _RX_TIME, rx_time_pmt(secs, frac))
            if self._first:
                self.add_item_tag(0, base + off, _RX_RATE, pmt.from_double(self.fs))
                self._first = False
            if base_v is not None and v != base_v + off:
                self.gaps += 1
                g = {"offset": base + off, "t": secs + frac, "lost_samples": int(v - (base_v + off)),
                     "overflows": self.ring.overflows}
                self._gap_list.append(g)
                if len(self._gap_list) > 10000:
                    del self._gap_list[:5000]
                if self.on_gap is not None:
                    self.on_gap(g)
            base_v = v - off
        self._next_v = None if base_v is None else base_v + n
        return n

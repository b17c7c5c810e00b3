"""A receiver that does not wait (pure numpy): samples made on the wall clock, dropped when nobody takes them.

A B210 delivers its 2 Msps whether or not the host is ready. UHD's transport holds a bounded number of frames;
when the host does not take them in time the device overflows: the samples are lost, UHD prints an "O", and
the next sample that reaches the host carries a fresh ``rx_time`` tag (a tuple (uint64 secs, double frac)).
This module reproduces that for the twin, a file or the pilot waveform:

- :class:`DropRing`: the bounded buffer between the producer and the flowgraph. ``put`` keeps what fits and
  drops the rest (an overflow: counted, with the samples lost); the first sample kept after a drop (and the
  very first one) is marked with its time, so the consumer can tag it as UHD does.
- :class:`WallClockProducer`: a thread (like UHD's transport thread) that makes the samples of a generator as
  their time comes on the wall clock (a chunk exists once its last sample's time has passed) and puts them in
  a DropRing. If the generator itself cannot keep up by more than the ring's length the samples it owes are
  skipped too (counted apart, as ``late``: the simulation's deficit, not the receiver's).
- :class:`GapCounter`: the other end: from a stream's rx_time tags (offset, secs, frac), the overflows and
  lost samples a receiver had (a tag that disagrees with the sample count), for the apps' status, logs and
  SigMF annotations.

Times are kept as an integer epoch (whole seconds) plus a virtual sample index: no precision lost at UNIX
times (a double at 1.7e9 s resolves only 0.24 us, half a sample at 2 Msps).
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np


def split_time(secs: int, frac: float) -> tuple[int, float]:
    """(whole seconds, fraction in [0, 1)) of secs + frac."""
    w = math.floor(frac)
    return int(secs) + int(w), float(frac - w)


class DropRing:
    """A bounded FIFO of complex64 samples with UHD's overflow semantics (see the module documentation).

    ``capacity``: samples it holds. Each sample has a virtual index (its place in the stream the device made,
    dropped samples included): ``put(x, v0)`` offers samples v0 .. v0+len(x)-1. ``get(n)`` returns up to n
    samples and the marks [(offset in the returned array, virtual index)] where the consumer must tag the
    time: the first sample ever and the first after every drop or jump in virtual index.

    Counters: ``overflows`` (drop events; a run of consecutive drops is one), ``lost`` (samples dropped),
    ``delivered``, ``max_fill`` (the most samples it ever held). Thread-safe for one producer and one consumer.
    """

    def __init__(self, capacity: int):
        capacity = int(capacity)
        if capacity <= 0:
            raise ValueError(f"a DropRing holds at least one sample, got capacity {capacity}")
        self.capacity = capacity
        self._buf = np.zeros(capacity, np.complex64)
        self._r = 0          # samples read so far (ring position = _r % capacity)
        self._w = 0          # samples written so far
        self._marks: deque[tuple[int, int]] = deque()  # (write count, virtual index) of samples to tag
        self._next_v = None  # virtual index the next kept sample must have to continue the stream
        self._dropping = False
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self.overflows = 0
        self.lost = 0
        self.delivered = 0
        self.max_fill = 0
        self.gaps: list[tuple[int, int]] = []  # (virtual index of the first lost sample, samples lost), recent
        self._closed = False

    def fill(self) -> int:
        with self._lock:
            return self._w - self._r

    def put(self, x: np.ndarray, v0: int) -> int:
        """Offer samples of virtual indices v0.. ; returns how many were kept (the rest is lost)."""
        x = np.asarray(x, np.complex64)
        n = len(x)
        with self._cv:
            free = self.capacity - (self._w - self._r)
            k = min(n, free)
            if k > 0:
                if self._next_v is None or v0 != self._next_v:
                    self._marks.append((self._w, int(v0)))
                p = self._w % self.capacity
                a = min(k, self.capacity - p)
                self._buf[p:p + a] = x[:a]
                if k > a:
                    self._buf[:k - a] = x[a:k]
                self._w += k
                self._dropping = False
                self.max_fill = max(self.max_fill, self._w - self._r)
                self._next_v = int(v0) + k
                self._cv.notify_all()
            if k < n:
                lost = n - k
                if not self._dropping:
                    self.overflows += 1
                    self.gaps.append((int(v0) + k, lost))
                    if len(self.gaps) > 1000:
                        del self.gaps[:500]
                else:
                    v, m = self.gaps[-1]
                    self.gaps[-1] = (v, m + lost)
                self._dropping = True
                self.lost += lost
                self._next_v = None  # whatever comes next is tagged
        return k

    def skip(self, v0: int, n: int) -> None:
        """Samples v0 .. v0+n-1 never reach the ring (the producer could not make them in time): the next
        kept sample is tagged; nothing is counted here (the producer counts them as late)."""
        if n > 0:
            with self._lock:
                self._next_v = None

    def get(self, n: int, timeout: float = 0.0):
        """Up to ``n`` samples (waiting up to ``timeout`` s for the first) and their marks [(offset, v)]."""
        with self._cv:
            if self._w == self._r and timeout > 0 and not self._closed:
                self._cv.wait(timeout)
            k = min(int(n), self._w - self._r)
            if k <= 0:
                return np.zeros(0, np.complex64), []
            p = self._r % self.capacity
            a = min(k, self.capacity - p)
            out = np.empty(k, np.complex64)
            out[:a] = self._buf[p:p + a]
            if k > a:
                out[a:] = self._buf[:k - a]
            marks = []
            while self._marks and self._marks[0][0] < self._r + k:
                w, v = self._marks.popleft()
                marks.append((w - self._r, v))
            self._r += k
            self.delivered += k
            return out, marks

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()


@dataclass
class ProducerStats:
    produced: int = 0      # samples the generator made (kept or dropped)
    late_events: int = 0   # times the generator fell behind the wall clock by more than the ring
    late: int = 0          # samples skipped because of it
    max_lag_s: float = 0.0  # the most the producer ever trailed the wall clock
    cpu_s: float = 0.0     # CPU time of the producer thread (time.thread_time)
    wall_s: float = 0.0


class WallClockProducer:
    """Makes ``generator``'s samples on the wall clock into a :class:`DropRing` from a thread of its own.

    ``generator(n)`` returns n complex samples, or (samples, tags) with tags [(offset, t)] where the
    generator's own stream jumps in time (the IQ twin's injected gaps: ``t`` in seconds on the stream's time
    base). Optional ``generator.skip(n)`` (or ``skip=``): advance n samples without making them (used when the
    producer is late; otherwise they are made and thrown away).

    ``samp_rate``; ``epoch`` (s): the time of virtual sample 0, an int + fraction, e.g. the mission time or the
    UNIX time at start; ``chunk``: samples per generator call; ``capacity``: the ring's size (samples);
    ``on_overflow(n_overflows_since_last_call)``: called from the producer thread after a drop (the block prints
    UHD's "O" there, rate-limited); ``on_time(t)``: called with the stream time of the next sample after each
    chunk (the IQ mission drives its clock with it). The stream starts when :meth:`start` is called.
    """

    def __init__(self, generator, samp_rate: float, *, epoch: float = 0.0, chunk: int = 16384,
                 capacity: int | None = None, skip=None, on_overflow=None, on_time=None, ring: DropRing | None = None):
        if not (samp_rate > 0 and math.isfinite(samp_rate)):
            raise ValueError(f"samp_rate must be positive, got {samp_rate!r}")
        if int(chunk) <= 0:
            raise ValueError("chunk must be at least one sample")
        self.gen = generator
        self.fs = float(samp_rate)
        self.chunk = int(chunk)
        self.ring = ring if ring is not None else DropRing(capacity if capacity is not None else 8 * self.chunk)
        self.epoch_s, self.epoch_f = split_time(math.floor(epoch), epoch - math.floor(epoch))
        self._skip = skip if skip is not None else getattr(generator, "skip", None)
        self.on_overflow = on_overflow
        self.on_time = on_time
        self.stats = ProducerStats()
        self.v = 0  # virtual index of the next sample
        self._stop = threading.Event()
        self._thread = None
        self._wall0 = None
        self.error = None
        self._seen_overflows = 0

    # -- time
    def time_of(self, v: int) -> tuple[int, float]:
        """(secs, frac) of virtual sample v."""
        return split_time(self.epoch_s, self.epoch_f + v / self.fs)

    def t_of(self, v: int) -> float:
        """Time of virtual sample v as one float (relative times, logs)."""
        s, f = self.time_of(v)
        return s + f

    # -- thread
    def start(self) -> "WallClockProducer":
        if self._thread is None:
            self._stop.clear()
            self._wall0 = time.monotonic() - self.v / self.fs
            self._thread = threading.Thread(target=self._run, name="afar-rt-producer", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.ring.close()
        th, self._thread = self._thread, None
        if th is not None and th is not threading.current_thread():
            th.join(5.0)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _make(self, n: int):
        r = self.gen(n)
        if isinstance(r, tuple):
            x, tags = r
        else:
            x, tags = r, ()
        x = np.asarray(x, np.complex64)
        if len(x) != n:
            raise ValueError(f"the generator returned {len(x)} samples for {n}")
        return x, list(tags)

    def _advance(self, n: int) -> None:
        if self._skip is not None:
            self._skip(n)
        else:
            left = n
            while left > 0:
                k = min(left, self.chunk)
                self._make(k)
                left -= k

    def _run(self):
        c0 = time.thread_time()
        w0 = time.monotonic()
        ring, fs = self.ring, self.fs
        try:
            while not self._stop.is_set():
                now = time.monotonic() - self._wall0
                due = int(now * fs) - self.v  # samples whose time has passed and that are not made yet
                if due < self.chunk:
                    self._stop.wait((self.chunk - due) / fs)
                    continue
                lag = due / fs
                self.stats.max_lag_s = max(self.stats.max_lag_s, lag)
                if due > ring.capacity + self.chunk:
                    # the generator is behind by more than the ring could ever have held: those samples are
                    # gone whatever the consumer does; skip them (a deficit of the simulation, counted apart)
                    k = due - self.chunk
                    self._advance(k)
                    ring.skip(self.v, k)
                    self.v += k
                    self.stats.late_events += 1
                    self.stats.late += k
                    continue
                x, tags = self._make(self.chunk)
                self.stats.produced += self.chunk
                self._put(x, tags)
                if ring.overflows != self._seen_overflows and self.on_overflow is not None:
                    d = ring.overflows - self._seen_overflows
                    self._seen_overflows = ring.overflows
                    self.on_overflow(d)
                if self.on_time is not None:
                    self.on_time(self.t_of(self.v))
                self.stats.cpu_s = time.thread_time() - c0
                self.stats.wall_s = time.monotonic() - w0
        except Exception as exc:  # noqa: BLE001 - kept for the consumer to report, not raised in a thread
            self.error = exc
        finally:
            self.stats.cpu_s = time.thread_time() - c0
            self.stats.wall_s = time.monotonic() - w0
            ring.close()

    def _put(self, x, tags):
        """Samples of one chunk into the ring; a generator tag (a jump of its own time) moves the virtual
        index on, so the pace and the tags follow the generator's time."""
        cuts = sorted((int(o), float(t)) for o, t in tags if 0 <= int(o) < len(x))
        pos = 0
        for o, t in cuts:
            if o > pos:
                self.ring.put(x[pos:o], self.v)
                self.v += o - pos
                pos = o
            v_t = int(round((t - (self.epoch_s + self.epoch_f)) * self.fs))
            if v_t > self.v:  # a gap of the generator's own: no samples for that time
                self.ring.skip(self.v, v_t - self.v)
                self.v = v_t
        if pos < len(x):
            self.ring.put(x[pos:], self.v)
            self.v += len(x) - pos

    def snapshot(self) -> dict:
        """Counters as one dict (JSON-ready)."""
        r = self.ring
        s = self.stats
        return {"samp_rate": self.fs, "produced": s.produced, "delivered": r.delivered, "overflows": r.overflows,
                "lost_samples": r.lost, "late_events": s.late_events, "late_samples": s.late,
                "max_lag_s": s.max_lag_s, "ring_capacity": r.capacity, "ring_max_fill": r.max_fill,
                "producer_cpu_s": s.cpu_s, "producer_wall_s": s.wall_s}


class GapCounter:
    """The overflows a receiver had, from its stream's rx_time tags: a tag whose time disagrees with the
    previous tag's plus the samples since then by more than ``tolerance`` samples is a gap (UHD tags the first
    sample after an overflow). ``tag(offset, secs, frac)`` returns None or a gap dict: offset (first sample
    after the gap), t (its time), lost_samples (the gap's length in samples; negative: time went back),
    gap_s. Counters ``overflows``, ``lost_samples`` (forward gaps only), ``gaps`` (the last ``keep``)."""

    def __init__(self, samp_rate: float, tolerance: float = 1.5, keep: int = 10000):
        if not samp_rate > 0:
            raise ValueError("samp_rate must be positive")
        self.fs = float(samp_rate)
        self.tolerance = float(tolerance)
        self.keep = int(keep)
        self._ref = None  # (offset, secs, frac)
        self.overflows = 0
        self.lost_samples = 0
        self.gaps: list[dict] = []

    def expected(self, offset: int):
        """(secs, frac) the stream's time says sample ``offset`` has, or None before the first tag."""
        if self._ref is None:
            return None
        o, s, f = self._ref
        return split_time(s, f + (offset - o) / self.fs)

    def tag(self, offset: int, secs: int, frac: float):
        exp = self.expected(offset)
        self._ref = (int(offset), int(secs), float(frac))
        if exp is None:
            return None
        d = ((int(secs) - exp[0]) + (float(frac) - exp[1])) * self.fs
        if abs(d) <= self.tolerance:
            return None
        lost = int(round(d))
        self.overflows += 1
        if lost > 0:
            self.lost_samples += lost
        g = {"offset": int(offset), "t": int(secs) + float(frac), "lost_samples": lost, "gap_s": lost / self.fs}
        self.gaps.append(g)
        if len(self.gaps) > self.keep:
            del self.gaps[: self.keep // 2]
        return g

    def snapshot(self) -> dict:
        return {"overflows": self.overflows, "lost_samples": self.lost_samples}


class PilotGenerator:
    """The pilot waveform (a :class:`~afar_blocks.core.waveform.PilotSpec`'s stream) at ``ecn0_db`` Ec/N0 in
    white noise of unit power per sample (None: no noise), with a carrier offset ``cfo_hz``; ``seed`` for the
    noise. ``generate(n)`` / ``skip(n)`` continue the stream (the carrier phase and the code stay continuous
    across skipped samples, as a transmitter that never stopped)."""

    def __init__(self, spec=None, ecn0_db=None, cfo_hz: float = 0.0, seed: int = 0):
        from .waveform import AFAR_PILOT
        self.spec = AFAR_PILOT if spec is None else spec
        self.k = 0
        self.cfo_hz = float(cfo_hz)
        self.rng = np.random.default_rng(seed)
        p = self.spec.period
        ps = float(np.mean(np.abs(p) ** 2))
        if ecn0_db is None:
            self.amp, self.sigma = 1.0, 0.0
        else:
            # Ec/N0 = S/N_total x samples per chip (DESIGN.md): unit noise, the pilot scaled to that S
            s = 10 ** (float(ecn0_db) / 10) / self.spec.samples_per_chip
            self.amp, self.sigma = math.sqrt(s / ps), 1.0

    def __call__(self, n: int) -> np.ndarray:
        return self.generate(n)

    def generate(self, n: int) -> np.ndarray:
        n = int(n)
        x = self.spec.stream(n, start=self.k) * np.float32(self.amp)
        if self.cfo_hz:
            w = 2 * math.pi * self.cfo_hz / self.spec.samp_rate
            x = x * np.exp(1j * w * np.arange(self.k, self.k + n)).astype(np.complex64)
        if self.sigma:
            x = x + self.rng.standard_normal(2 * n, dtype=np.float32).view(np.complex64) * np.float32(
                self.sigma / math.sqrt(2))
        self.k += n
        return x.astype(np.complex64, copy=False)

    def skip(self, n: int) -> None:
        self.k += int(n)


class FileGenerator:
    """A cfile (complex64) played in a loop (``repeat``) or once (then zeros: a receiver hears noise when the
    file ends; ``ended`` tells). ``skip(n)`` moves through the file without reading it."""

    def __init__(self, path, repeat: bool = True):
        self.data = np.memmap(path, dtype=np.complex64, mode="r")
        if self.data.size == 0:
            raise ValueError(f"{path}: an empty file has no samples to play")
        self.repeat = bool(repeat)
        self.pos = 0
        self.ended = False

    def __call__(self, n: int) -> np.ndarray:
        return self.generate(n)

    def generate(self, n: int) -> np.ndarray:
        n = int(n)
        out = np.zeros(n, np.complex64)
        done = 0
        N = self.data.size
        while done < n:
            if self.pos >= N:
                if not self.repeat:
                    self.ended = True
                    break
                self.pos %= N
            k = min(n - done, N - self.pos)
            out[done:done + k] = self.data[self.pos:self.pos + k]
            self.pos += k
            done += k
        return out

    def skip(self, n: int) -> None:
        self.pos += int(n)
        if self.repeat:
            self.pos %= self.data.size

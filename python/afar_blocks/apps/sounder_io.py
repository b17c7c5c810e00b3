"""Plumbing shared by the sounder apps (afar_tx, afar_record, afar_replay, afar_rx_usrp): a message sink that
writes/prints readings, a stream sink that writes SigMF with the stream's rx_time tags as captures, and a
runner that stops a top block cleanly on SIGINT/SIGTERM/SIGHUP while printing progress."""
from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
import pmt
from gnuradio import gr

from ..core.readings import COLUMNS, ReadingsCsvWriter
from ..core.realtime import GapCounter
from ..core.recording import SigmfWriter
from ..pmtutil import from_pmt
from ..pn_sounder import rx_time_of
from .common import StopFlag


class ReadingsSink(gr.basic_block):
    """``meas`` messages in; each reading is written to a CSV (``csv_path``), printed (``print_file``), and
    passed to ``callback``. Counts what it got."""

    def __init__(self, csv_path=None, print_file=None, callback=None):
        gr.basic_block.__init__(self, name="afar_readings_sink", in_sig=None, out_sig=None)
        self.csv = ReadingsCsvWriter(csv_path) if csv_path else None
        self.print_file = print_file
        self.callback = callback
        self.count = 0
        self.detected = 0
        self.last = None
        self._lock = threading.Lock()
        self.message_port_register_in(pmt.intern("meas"))
        self.set_msg_handler(pmt.intern("meas"), self.handle_meas)

    def handle_meas(self, msg):
        try:
            r = from_pmt(msg)
        except ValueError:
            return
        with self._lock:
            self.count += 1
            self.detected += not math.isnan(r.get("snr_db", math.nan))
            self.last = r
            if self.csv is not None and not self.csv._f.closed:
                self.csv.write(r)
            if self.print_file is not None:
                print(format_reading(r), file=self.print_file, flush=True)
        if self.callback is not None:
            self.callback(r)

    def close(self):
        with self._lock:
            if self.csv is not None:
                self.csv.close()

    def stop(self):
        self.close()
        return True


def format_reading(r: dict) -> str:
    """One line for a terminal."""
    def f(k, w, p):
        v = r.get(k, math.nan)
        return f"{v:{w}.{p}f}" if isinstance(v, (int, float)) and math.isfinite(v) else " " * (w - 3) + "nan"
    return (f"t={r['t']:.3f} power={f('power_db', 7, 2)} dB quality={f('quality_db', 6, 2)} dB "
            f"snr={f('snr_db', 6, 2)} dB rss={f('rss_dbfs', 7, 2)} dBFS cfo={f('cfo_hz', 9, 1)} Hz "
            f"delay={f('delay_samples', 9, 2)}")


class SigmfFileSink(gr.sync_block):
    """Writes its input to a SigMF recording (core.recording.SigmfWriter). Input complex64 (``ci16=False``) or
    int16 I/Q pairs as UHD's sc16 gives them (``ci16=True``, written as they are). Every ``rx_time`` tag
    becomes a capture segment whose core:datetime is that tag's time (the first sample, and each discontinuity
    such as an overflow); ``first_time`` (seconds) stands in when the stream carries no tag at sample 0. A tag
    that disagrees with the sample count (a USRP overflow: samples lost) is also an annotation of the gap
    (core.recording.SigmfWriter.annotate_gap), counted in ``overflows()`` / ``lost_samples()``; ``new_gaps()``
    hands the app the gaps not yet reported. The metadata is rewritten every ``meta_every`` seconds of samples
    and at stop."""

    def __init__(self, path, samp_rate, *, datatype="cf32_le", ci16_input=False, frequency=None, first_time=None,
                 description="", hw="", meta_every=10.0):
        if ci16_input and datatype != "ci16_le":
            raise ValueError("int16 input is written as ci16_le")
        gr.sync_block.__init__(self, name="afar_sigmf_file_sink",
                               in_sig=[(np.int16, 2)] if ci16_input else [np.complex64], out_sig=None)
        self.writer = SigmfWriter(path, samp_rate, datatype=datatype, frequency=frequency,
                                  description=description, hw=hw)
        self.first_time = first_time
        self._meta_every = int(max(1.0, meta_every * samp_rate))
        self._next_meta = self._meta_every
        self.captures = 0
        self.gap_counter = GapCounter(samp_rate)
        self._reported = 0
        self._closed = False

    def overflows(self):
        return self.gap_counter.overflows

    def lost_samples(self):
        return self.gap_counter.lost_samples

    def new_gaps(self):
        """The gaps seen since the last call (dicts offset, t, lost_samples, gap_s)."""
        g = self.gap_counter.gaps
        self._reported = min(self._reported, len(g))
        out, self._reported = g[self._reported:], len(g)
        return out

    def work(self, input_items, output_items):
        x = input_items[0]
        n = len(x)
        base = self.nitems_read(0)
        tags = self.get_tags_in_range(0, base, base + n, pmt.intern("rx_time"))
        if base == 0 and self.writer.num_samples == 0 and not any(t.offset == 0 for t in tags):
            ft = self.first_time
            self.writer.add_capture(0, rx_time=None if ft is None else (math.floor(ft), ft - math.floor(ft)))
            if ft is not None:
                self.gap_counter.tag(0, math.floor(ft), ft - math.floor(ft))
        for t in tags:
            rt = rx_time_of(t.value)
            if rt is not None:
                self.writer.add_capture(int(t.offset), rx_time=rt)
                self.captures += 1
                gap = self.gap_counter.tag(int(t.offset), *rt)
                if gap is not None:
                    self.writer.annotate_gap(int(t.offset), gap["lost_samples"], t=gap["t"])
        self.writer.write(x)
        if self.writer.num_samples >= self._next_meta:
            self.writer.flush_meta()
            self._next_meta += self._meta_every
        return n

    def close(self):
        if not self._closed:
            self._closed = True
            self.writer.close()

    def stop(self):
        self.close()
        return True


def run(tb: gr.top_block, *, progress=None, every: float = 1.0, duration: float | None = None, stop=None,
        until=None) -> bool:
    """Start ``tb`` and wait until it finishes, ``duration`` seconds pass, ``until()`` turns true (checked every
    ``every`` seconds, after ``progress()``), or a stop signal arrives (``stop``: the app's installed
    :class:`~afar_blocks.apps.common.StopFlag`; without one, one is installed for the run); then stop it and wait
    for it. A stop signal before the start does not start it. True if it ran to its own end."""
    own = stop is None
    if own:
        stop = StopFlag().install()
    done = threading.Event()
    finished = {"end": False}

    def waiter():
        tb.wait()
        finished["end"] = not stop and (deadline is None or time.monotonic() < deadline)
        done.set()

    deadline = None if duration is None else time.monotonic() + float(duration)
    try:
        if stop:
            return False
        tb.start()
        th = threading.Thread(target=waiter, name="afar-wait", daemon=True)
        th.start()
        while not done.is_set():
            timeout = every
            if deadline is not None:
                timeout = max(0.0, min(every, deadline - time.monotonic()))
            if stop.wait(timeout) or (deadline is not None and time.monotonic() >= deadline):
                break
            if progress is not None and not done.is_set():
                progress()
            if until is not None and until():
                break
        tb.stop()
        th.join()
        return finished["end"]
    finally:
        if own:  # give the signals back (tests run many flowgraphs in one process)
            stop.restore()


class Progress:
    """A progress line on stderr: carriage-return updates on a terminal, a line every 5 s otherwise."""

    def __init__(self, label, stream=sys.stderr):
        self.label = label
        self.stream = stream
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self._last = 0.0
        self._shown = False

    def show(self, text):
        now = time.monotonic()
        if self.tty:
            self.stream.write(f"\r{self.label}: {text}\x1b[K")
            self.stream.flush()
            self._shown = True
        elif now - self._last >= 5.0:
            self.stream.write(f"{self.label}: {text}\n")
            self.stream.flush()
            self._last = now

    def end(self):
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()


__all__ = ["ReadingsSink", "SigmfFileSink", "run", "Progress", "format_reading", "COLUMNS"]

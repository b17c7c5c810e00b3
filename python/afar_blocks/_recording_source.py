"""Shared work of the two recording sources (sigmf_source, cfile_source): stream a validated
core.recording.Recording, emitting its time stamps as UHD-style tags; and the check of the path a GRC parameter
gives them (a flowgraph run before its path is filled in: one line naming the parameter, nothing written)."""
import os
import sys

import numpy as np
import pmt
from gnuradio import gr

from .core.recording import RecordingError, open_cfile, open_sigmf, to_complex64


def given_path(path, label, param):
    """``path`` stripped, or RecordingError naming the GRC parameter to fill in (its ``label`` and ``param``, the id
    or the command-line option) when it is empty: GRC's default for a file parameter, and a generated script's."""
    text = "" if path is None else os.fspath(path).strip()
    if not text:
        raise RecordingError(f"the parameter '{label}' ({param}) is empty: fill in the path of the file to replay")
    return text


def require_recording(path, label, param, samp_rate=None):
    """For a flowgraph's 'Init - Before Blocks' snippet: opens and validates the recording that the flowgraph's
    parameter ``param`` names (SigMF; a raw .cfile when ``samp_rate`` is given) before any block is made, so that
    the file sinks made next write nothing when it is empty, missing or bad. Failure ends the script as an argparse
    usage error does: one line on stderr, ``PROG: error: ...`` naming the parameter, exit status 1 (SystemExit)."""
    option = "--" + param.replace("_", "-")
    try:
        text = given_path(path, label, option)
        return open_sigmf(text) if samp_rate is None else open_cfile(text, samp_rate)
    except (RecordingError, OSError) as exc:
        why = str(exc) if isinstance(exc, RecordingError) else f"{exc.filename or path}: {exc.strerror or exc}"
        if not why.startswith("the parameter"):
            why = f"the parameter '{label}' ({option}): {why}"
        raise SystemExit(f"{os.path.basename(sys.argv[0]) or 'flowgraph'}: error: {why}") from None


class RecordingSource(gr.sync_block):
    """Streams ``rec`` (a core.recording.Recording) as complex64. Tags, as gr-uhd's source emits them:
    ``rx_rate`` (double) and, when known, ``rx_freq`` (double) on the first sample; ``rx_time`` (uint64 seconds,
    double fraction) at the first sample of every capture that has a time stamp. With ``repeat`` it starts over
    at the end (and its time stamps jump back: a sounder downstream treats that as a gap)."""

    def __init__(self, name, rec, repeat=False, chunk=1 << 16):
        gr.sync_block.__init__(self, name=name, in_sig=None, out_sig=[np.complex64])
        self.rec = rec
        self.repeat = bool(repeat)
        self._raw = rec.memmap()
        self._n = rec.num_samples
        self._pos = 0
        self._chunk = int(chunk)
        self._times = rec.rx_times()
        self._first = True
        self.passes = 0
        self.set_output_multiple(1)

    # -- what the file says
    def samp_rate(self):
        return self.rec.samp_rate

    def frequency(self):
        return self.rec.frequency

    def num_samples(self):
        return self._n

    def position(self):
        return self._pos

    def _tag(self, offset, key, value):
        self.add_item_tag(0, offset, pmt.intern(key), value, pmt.intern(self.name()))

    def work(self, input_items, output_items):
        out = output_items[0]
        if self._pos >= self._n:
            if not self.repeat:
                return -1  # WORK_DONE
            self._pos = 0
            self.passes += 1
            self._first = True
        n = min(len(out), self._n - self._pos, self._chunk)
        base = self.nitems_written(0)
        if self._first:
            self._tag(base, "rx_rate", pmt.from_double(self.rec.samp_rate))
            if self.rec.frequency is not None:
                self._tag(base, "rx_freq", pmt.from_double(self.rec.frequency))
            self._first = False
        for off, secs, frac in self._times:
            if self._pos <= off < self._pos + n:
                self._tag(base + off - self._pos, "rx_time",
                          pmt.make_tuple(pmt.from_uint64(int(secs)), pmt.from_double(float(frac))))
        out[:n] = to_complex64(self._raw[self._pos:self._pos + n], self.rec.datatype)
        self._pos += n
        return n

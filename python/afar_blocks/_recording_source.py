"""Shared work of the two recording sources (sigmf_source, cfile_source): stream a validated
core.recording.Recording, emitting its time stamps as UHD-style tags."""
import numpy as np
import pmt
from gnuradio import gr

from .core.recording import to_complex64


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

"""pn_sounder: the PN channel sounder as a GNU Radio block (a thin shell over core.sounder.PnSounder).

Complex samples in; per PN period (window of chips x samples_per_chip samples) one reading out, on two float
streams (power_db, quality_db: one item per period) and as a ``meas`` message (a PMT dict with the DESIGN.md
keys t, power_db, quality_db, snr_db, rss_dbfs, cfo_hz, delay_samples).

Time stamps: ``t`` is the time of the middle of the window the reading came from. It comes from the last UHD
``rx_time`` tag (a tuple (uint64 seconds, double fraction), as gr-uhd and afar_blocks.sigmf_source emit it) plus
the samples since then / samp_rate; without any rx_time tag, from ``start_time`` + sample count / samp_rate.
A tag whose time disagrees with the sample count by more than 1.5 samples (a receiver overflow, a gap in a
recording) restarts the window at the tag: the partial window before it gives no reading (and no item on the
float outputs), and the sounder's code phase prediction is moved by the gap. Every such gap is counted
(``overflows()``, ``lost_samples()``, ``gap_list()``: core.realtime.GapCounter), so that an app can report the
receiver's overflows; a reading never spans a gap and its time is always the tag's plus the samples since.

A window of bad samples (more than ``max_bad_fraction`` NaN/inf) gives no ``meas`` message and NaN on both float
outputs, so that the streams stay one item per period. Counters: ``bad_samples()``, ``dropped_periods()``.
"""
import math

import numpy as np
import pmt
from gnuradio import gr

from .core.realtime import GapCounter
from .core.sounder import PnSounder
from .core.waveform import PilotSpec
from .pmtutil import to_pmt

_RX_TIME = pmt.intern("rx_time")
_RX_RATE = pmt.intern("rx_rate")


def rx_time_of(value):
    """(whole seconds, fraction) of an rx_time tag value, or None if it is not one."""
    try:
        if pmt.is_tuple(value) and pmt.length(value) == 2:
            secs = pmt.tuple_ref(value, 0)
            frac = pmt.tuple_ref(value, 1)
            s = pmt.to_uint64(secs) if pmt.is_uint64(secs) else int(pmt.to_python(secs))
            return int(s), float(pmt.to_double(frac) if pmt.is_real(frac) else pmt.to_python(frac))
    except Exception:  # noqa: BLE001 - a malformed tag is ignored, not fatal
        return None
    return None


class pn_sounder(gr.basic_block):
    """The PN channel sounder. See the module documentation and afar_blocks.core.sounder."""

    def __init__(self, samp_rate=2e6, rx_gain_db=0.0, start_time=0.0, max_cfo_hz=12e3, degree=12, mask=0, seed=1,
                 samples_per_chip=16, rolloff=0.99, ntaps=161, max_bad_fraction=0.01, detect_threshold_db=10.0):
        gr.basic_block.__init__(self, name="afar_pn_sounder", in_sig=[np.complex64],
                                out_sig=[np.float32, np.float32])
        spec = PilotSpec(degree=int(degree), mask=int(mask), seed=int(seed), samples_per_chip=int(samples_per_chip),
                         samp_rate=float(samp_rate), rolloff=float(rolloff), ntaps=int(ntaps))
        self.sounder = PnSounder(spec, rx_gain_db=float(rx_gain_db), max_cfo_hz=float(max_cfo_hz),
                                 max_bad_fraction=float(max_bad_fraction),
                                 detect_threshold_db=float(detect_threshold_db))
        self.L = spec.period_samples
        self.fs = float(samp_rate)
        self.start_time = float(start_time)
        # time reference: sample offset -> (whole seconds, fraction)
        self._ref_off = 0
        self._ref_s, self._ref_f = math.floor(self.start_time), self.start_time - math.floor(self.start_time)
        self._have_tag = False
        self._base_s = self._ref_s
        self._last_start_time = None  # time (less _base_s) of the previous processed window's first sample
        self.gaps = 0
        self.gap_counter = GapCounter(self.fs)
        self._fed_tag = -1  # offset of the last tag the gap counter saw (a restarted window sees a tag twice)
        self._warned_rate = False
        self.set_relative_rate(1.0 / self.L)
        self.set_tag_propagation_policy(gr.TPP_DONT)
        self._meas_port = pmt.intern("meas")
        self.message_port_register_out(self._meas_port)

    # -- counters for tests, apps and GRC
    def readings(self):
        return self.sounder.readings

    def periods(self):
        return self.sounder.periods

    def bad_samples(self):
        return self.sounder.bad_samples

    def dropped_periods(self):
        return self.sounder.dropped_periods + self.gaps

    def overflows(self):
        """Gaps in the stream (rx_time tags that disagree with the sample count: a receiver's overflows)."""
        return self.gap_counter.overflows

    def lost_samples(self):
        """Samples missing in those gaps (from the tags' times)."""
        return self.gap_counter.lost_samples

    def gap_list(self):
        """The gaps seen: dicts offset, t, lost_samples, gap_s (the most recent ones)."""
        return list(self.gap_counter.gaps)

    def locked(self):
        return self.sounder.locked

    def set_rx_gain_db(self, g):
        self.sounder.rx_gain_db = float(g)

    # -- scheduler
    def forecast(self, noutput_items, ninputs):
        return [noutput_items * self.L] * ninputs

    def _time_at(self, offset):
        return self._ref_s + (self._ref_f + (offset - self._ref_off) / self.fs)

    def _rel_at(self, offset):
        """Time of sample ``offset`` less the whole seconds ``_base_s`` (small: no precision lost at UNIX time)."""
        return (self._ref_s - self._base_s) + self._ref_f + (offset - self._ref_off) / self.fs

    def _check_tags(self, start, end):
        """Take the rx_time tags in [start, end) (absolute offsets) as the time reference. Returns the offset
        of the first one that is a discontinuity after ``start`` (the window must restart there), else None."""
        for tag in self.get_tags_in_range(0, start, end, _RX_TIME):
            rt = rx_time_of(tag.value)
            if rt is None:
                continue
            if tag.offset > self._fed_tag:
                self._fed_tag = tag.offset
                self.gap_counter.tag(tag.offset, rt[0], rt[1])
            # seconds and fraction apart: no precision lost at UNIX times
            since = self._ref_f + (tag.offset - self._ref_off) / self.fs  # expected time less _ref_s
            jump = abs((rt[0] - self._ref_s) + rt[1] - since) * self.fs > 1.5
            self._ref_off, self._ref_s, self._ref_f = tag.offset, rt[0], rt[1]
            if not self._have_tag:  # the first tag's whole seconds: the base of the relative times
                if self._last_start_time is not None:
                    self._last_start_time += self._base_s - rt[0]
                self._base_s = rt[0]
            self._have_tag = True
            if jump and tag.offset > start:
                return tag.offset
        if not self._warned_rate:
            for tag in self.get_tags_in_range(0, start, end, _RX_RATE):
                try:
                    rate = pmt.to_double(tag.value)
                except Exception:  # noqa: BLE001 - not a rate
                    continue
                if abs(rate - self.fs) > 1e-6 * self.fs:
                    self.logger.warn(f"stream rate {rate:g} S/s differs from samp_rate {self.fs:g}: readings' "
                                     "times and carrier offsets assume samp_rate")
                    self._warned_rate = True
        return None

    def general_work(self, input_items, output_items):
        inp = input_items[0]
        o_pow, o_q = output_items
        nread = self.nitems_read(0)
        n_in = len(inp)
        n_out = min(len(o_pow), len(o_q))
        consumed = produced = 0
        L = self.L
        while produced < n_out and n_in - consumed >= L:
            start = nread + consumed
            restart = self._check_tags(start, start + L)
            if restart is not None:  # a gap inside this window: the part before it gives no reading
                consumed = restart - nread
                self.gaps += 1
                continue
            t_start = self._rel_at(start)
            if self._last_start_time is not None:
                gap = (t_start - (self._last_start_time + L / self.fs)) * self.fs
                if abs(gap) > 1.5:
                    self.sounder.shift(gap)
            reading = self.sounder.process_period(inp[consumed:consumed + L],
                                                  self._base_s + (t_start + (L / 2.0) / self.fs))
            self._last_start_time = t_start
            if reading is None:
                o_pow[produced] = np.nan
                o_q[produced] = np.nan
            else:
                o_pow[produced] = reading["power_db"]
                o_q[produced] = reading["quality_db"]
                self.message_port_pub(self._meas_port, to_pmt(reading))
            produced += 1
            consumed += L
        if consumed:
            self.consume(0, consumed)
        return produced

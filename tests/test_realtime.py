"""A receiver that does not wait: the drop ring's accounting (pure numpy), the wall-clock source dropping what a
stalled consumer cannot take and tagging the gap as UHD does (a real flowgraph on the wall clock), and the
sounder re-timing on every rx_time tag (readings after gaps timed right, never spanning one)."""
import math
import threading
import time

import numpy as np
import pmt
import pytest
from gnuradio import blocks, gr

import afar_blocks
from afar_blocks.core.realtime import DropRing, GapCounter, PilotGenerator, WallClockProducer, split_time
from afar_blocks.core.waveform import AFAR_PILOT
from afar_blocks.pmtutil import from_pmt
from afar_blocks.pn_sounder import rx_time_of

L = AFAR_PILOT.period_samples
FS = AFAR_PILOT.samp_rate


# --- the ring ------------------------------------------------------------------------------------------------
def test_drop_ring_keeps_what_fits_and_marks_the_first_sample_after_a_drop():
    r = DropRing(10)
    x = np.arange(25, dtype=np.complex64)
    assert r.put(x[:6], 0) == 6
    assert r.put(x[6:14], 6) == 4          # 4 fit, 4 lost: one overflow
    assert (r.overflows, r.lost) == (1, 4)
    assert r.put(x[14:16], 14) == 0        # still full: the same overflow goes on
    assert (r.overflows, r.lost) == (1, 6)
    y, marks = r.get(7)
    assert np.array_equal(y, x[:7]) and marks == [(0, 0)]  # the very first sample is tagged
    assert r.put(x[16:20], 16) == 4        # after the drop: tagged with its own virtual index
    y, marks = r.get(100)
    assert np.array_equal(y, np.r_[x[7:10], x[16:20]]) and marks == [(3, 16)]
    assert r.put(x[20:22], 20) == 2        # continuous again: no new mark
    y, marks = r.get(100)
    assert marks == [] and r.delivered == 16 and r.gaps == [(10, 6)]
    assert r.max_fill == 10


def test_drop_ring_wraps_around():
    r = DropRing(8)
    v = 0
    got = []
    for k in range(50):  # put 5, take 3 then 2: the write position runs round the ring many times
        x = np.arange(v, v + 5, dtype=np.complex64)
        assert r.put(x, v) == 5
        v += 5
        got.append(r.get(3)[0])
        got.append(r.get(2)[0])
    assert np.array_equal(np.concatenate(got), np.arange(v, dtype=np.complex64)) and r.lost == 0


def test_gap_counter_and_time_split():
    g = GapCounter(FS)
    assert g.tag(0, 1_700_000_000, 0.25) is None
    assert g.tag(1000, 1_700_000_000, 0.25 + 1000 / FS) is None          # continuous: not a gap
    gap = g.tag(3000, 1_700_000_000, 0.25 + (3000 + 777) / FS)            # 777 samples lost
    assert gap["lost_samples"] == 777 and gap["offset"] == 3000
    assert g.tag(4000, 1_700_000_001, 0.25 + (4000 + 777) / FS - 1.0) is None  # the seconds roll over
    assert (g.overflows, g.lost_samples) == (1, 777)
    assert split_time(5, 1.75) == (6, 0.75) and split_time(5, -0.25) == (4, 0.75)


def test_producer_counts_its_own_lateness_apart():
    """A generator slower than the wall clock cannot be dropped by the consumer: what it owes beyond the
    ring is skipped and counted as late (the simulation's deficit), the ring's overflows stay its own."""
    def slow(n):
        time.sleep(2 * n / FS)  # half real time
        return np.zeros(n, np.complex64)
    p = WallClockProducer(slow, FS, chunk=20000, capacity=40000).start()
    taken = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:
        taken += len(p.ring.get(1 << 20, timeout=0.05)[0])
    p.stop()
    assert p.stats.late > 0 and p.stats.late_events > 0
    assert p.ring.lost == 0  # the consumer took everything offered


# --- the block on the wall clock -------------------------------------------------------------------------------
class StallSink(gr.sync_block):
    """Takes samples, but stalls once for ``stall_s`` (wall) after ``after`` samples; keeps the samples' first
    values after each rx_time tag and every tag."""

    def __init__(self, stall_s, after):
        gr.sync_block.__init__(self, name="stall_sink", in_sig=[np.complex64], out_sig=None)
        self.stall_s, self.after = stall_s, after
        self.stalled = False
        self.n = 0
        self.tags = []
        self.head = {}

    def work(self, input_items, output_items):
        x = input_items[0]
        base = self.nitems_read(0)
        for t in self.get_tags_in_range(0, base, base + len(x)):
            key = pmt.symbol_to_string(t.key)
            self.tags.append((t.offset, key, t.value))
            if key == "rx_time" and t.offset - base + 64 <= len(x):
                self.head[t.offset] = np.array(x[t.offset - base: t.offset - base + 64])
        self.n += len(x)
        if not self.stalled and self.n >= self.after:
            self.stalled = True
            time.sleep(self.stall_s)
        return len(x)


def _run_for(src, sink, seconds):
    """src -> sink for ``seconds`` of wall time; the source's counters."""
    tb = gr.top_block()
    tb.connect(src, sink)
    tb.start()
    time.sleep(seconds)
    tb.stop()
    tb.wait()
    return src.stats()


def test_realtime_source_drops_when_its_consumer_stalls_and_tags_the_gap_as_uhd():
    """The pilot (no noise: every sample known) at 2 Msps on the wall clock into a consumer that stalls 0.6 s:
    the 0.1-s ring holds what it can, the rest is lost as one overflow, and the first sample delivered after it
    carries rx_time = epoch + (its index in the transmitted stream) / fs: the lost samples are exactly those
    missing between the two tags. The stall is wall time, so lost ~ (0.6 - 0.1 - GNU Radio's buffer) x 2e6; the
    bounds below are loose (the machine is shared) but a source that waited, instead of dropping, loses 0."""
    epoch = 1_700_000_000.375
    src = afar_blocks.realtime_source(samp_rate=FS, kind="pn", ecn0_db=None, epoch=epoch, buffer_s=0.1,
                                      print_overflows=False)
    sink = StallSink(0.6, after=int(0.3 * FS))
    st = _run_for(src, sink, 1.6)
    assert st["overflows"] >= 1 and st["late_samples"] == 0
    assert 0.25 * FS < st["lost_samples"] < 0.6 * FS
    times = [(o, rx_time_of(v)) for o, k, v in sink.tags if k == "rx_time"]
    assert times[0][0] == 0 and times[0][1] == split_time(int(epoch), epoch - int(epoch))
    assert any(k == "rx_rate" and o == 0 and pmt.to_double(v) == FS for o, k, v in sink.tags)
    assert len(times) == 1 + st["overflows"]
    lost = 0
    spec = AFAR_PILOT
    for off, (s, f) in times:
        # index in the transmitted stream of this sample, from its tag: the pilot there must be what arrived
        v = round(((s - int(epoch)) + f - (epoch - int(epoch))) * FS)
        lost = v - off
        if off in sink.head:
            assert np.allclose(sink.head[off], spec.stream(64, start=v), atol=1e-6), off
    assert lost == st["lost_samples"]  # the tags tell exactly how many samples went missing


def test_realtime_source_keeps_up_with_a_consumer_that_does():
    """The same source into a null sink for 1.5 s: nothing lost, one rx_time tag, ~3e6 samples."""
    src = afar_blocks.realtime_source(samp_rate=FS, kind="noise", buffer_s=0.25, print_overflows=False)
    sink = StallSink(0.0, after=1 << 62)  # never stalls
    st = _run_for(src, sink, 1.5)
    assert st["lost_samples"] == 0 and st["overflows"] == 0 and st["late_samples"] == 0
    assert [k for _, k, _ in sink.tags] == ["rx_time", "rx_rate"]
    assert 0 <= st["delivered"] - sink.n <= 1 << 17  # at most what sat in GNU Radio's buffer at the stop
    # ~1.5 s of samples (the wall clock: start-up and the last chunk in flight allow some slack)
    assert 1.0 * FS < st["delivered"] <= 1.6 * FS


# --- the sounder after gaps ------------------------------------------------------------------------------------
def _tag(offset, secs, frac):
    return gr.tag_utils.python_to_tag((offset, pmt.intern("rx_time"),
                                       pmt.make_tuple(pmt.from_uint64(secs), pmt.from_double(frac)),
                                       pmt.intern("test")))


class _Meas(gr.basic_block):
    def __init__(self):
        gr.basic_block.__init__(self, name="meas_keep", in_sig=None, out_sig=None)
        self.got = []
        self.message_port_register_in(pmt.intern("meas"))
        self.set_msg_handler(pmt.intern("meas"), self.handle)

    def handle(self, msg):
        self.got.append(from_pmt(msg))


def test_sounder_readings_after_gaps_are_timed_right_and_never_span_one():
    """A pilot at Ec/N0 +10 dB, 2 kHz CFO, cut by five overflows of every kind: at a window boundary, in the
    middle of a window, two in one window, one of a whole number of periods, one of a single sample past the
    1.5-sample tolerance... Every reading must lie whole inside one contiguous segment, its t must be the
    segment tag's time plus the samples since (exactly, to float precision), and its code phase must be the
    true one of its window (the pilot's period starts where (-v) mod L says, v its first sample's index in the
    transmitted stream; 0.5 sample: the sounder's fractional delay on a clean pilot is far better). The gaps
    are counted with the samples lost."""
    gen = PilotGenerator(ecn0_db=10.0, cfo_hz=2000.0, seed=7)
    total = 40 * L
    x = gen.generate(total)
    # (where the kept stream is cut, samples lost there), in transmitted-stream indices
    cuts = [(6 * L, 3 * L), (int(12.5 * L), 12_345), (int(17.2 * L), 1000), (int(17.6 * L), 2),
            (22 * L + 77, 5 * L), (int(30.1 * L), 99_999)]
    keep = np.ones(total, bool)
    for c, n in cuts:
        keep[c:c + n] = False
    v_of = np.flatnonzero(keep)          # transmitted index of each delivered sample
    y = x[keep]
    t0s, t0f = 1_700_000_000, 0.6
    starts = [0] + [int(np.searchsorted(v_of, c + n)) for c, n in cuts]
    tags = [_tag(o, *split_time(t0s, t0f + v_of[o] / FS)) for o in starts]
    tb = gr.top_block()
    src = blocks.vector_source_c(y.tolist(), False, 1, tags)
    snd = afar_blocks.pn_sounder(samp_rate=FS)
    meas = _Meas()
    nulls = [blocks.null_sink(gr.sizeof_float) for _ in range(2)]
    tb.connect(src, snd)
    tb.connect((snd, 0), nulls[0])
    tb.connect((snd, 1), nulls[1])
    tb.msg_connect(snd, "meas", meas, "meas")
    tb.run()
    assert snd.overflows() == len(cuts)
    assert snd.lost_samples() == sum(n for _, n in cuts)
    bounds = starts + [len(y)]
    seg_t0 = [t0f + v_of[o] / FS for o in starts]
    n_expected = 0
    for i in range(len(starts)):
        n_expected += (bounds[i + 1] - bounds[i]) // L
    got = meas.got
    assert len(got) == n_expected  # every whole period of every segment, and nothing else
    rel = np.array([g["t"] - t0s for g in got])
    j = 0
    for i in range(len(starts)):
        for k in range((bounds[i + 1] - bounds[i]) // L):
            assert rel[j] == pytest.approx(seg_t0[i] + (k + 0.5) * L / FS, abs=2e-7)
            w = v_of[starts[i]] + k * L   # the window's first sample, transmitted index
            if not math.isnan(got[j]["delay_samples"]):
                d = (got[j]["delay_samples"] - (-w) % L + L / 2) % L - L / 2
                assert abs(d) < 0.5, (i, k, got[j]["delay_samples"], (-w) % L)
            j += 1
    # the lock survived the gaps: the code phase prediction moved with them, so every reading has the pilot
    assert sum(math.isnan(g["snr_db"]) for g in got) <= 6  # at most the first acquisition


def test_generators_file_and_pilot(tmp_path):
    """The file generator plays a cfile in a loop (skip moves through it); the pilot generator's noise has unit
    power and its pilot the power Ec/N0 / samples per chip asks (DESIGN.md: Ec/N0 = S/N_total x 16); over 20
    periods the measured powers are within a few % (the noise estimate's relative error is 1/sqrt(N))."""
    from afar_blocks.core.realtime import FileGenerator
    from afar_blocks.realtime_source import make_generator
    data = (np.arange(10) + 1j * np.arange(10)).astype(np.complex64)
    data.tofile(tmp_path / "x.cfile")
    g = FileGenerator(tmp_path / "x.cfile")
    assert np.array_equal(g(25), np.r_[data, data, data[:5]])
    g.skip(7)
    assert np.array_equal(g(3), data[2:5])
    with pytest.raises(ValueError, match="needs a path"):
        make_generator("file", FS)
    with pytest.raises(ValueError, match="unknown kind"):
        make_generator("sine", FS)
    p = PilotGenerator(ecn0_db=0.0, seed=1)
    x = p(20 * L)
    clean = PilotGenerator(ecn0_db=None)
    s_unit = np.mean(np.abs(clean(20 * L)) ** 2)
    s = s_unit * p.amp ** 2
    assert s == pytest.approx(1 / AFAR_PILOT.samples_per_chip, rel=1e-3)  # (the filter start-up aside)
    assert np.mean(np.abs(x) ** 2) == pytest.approx(1 + s, rel=0.01)


def test_mission_time_check_finds_a_reading_timed_by_its_count_across_a_gap():
    """IqMission's check of each reading's time against the producer's own sample times (afar_sim --iq --realtime
    reports it): readings on the grid of their segment pass; one stamped by its sample count alone after a gap
    (early by the samples lost) is off the grid, and one whose window runs into the next segment is outside it."""
    from types import SimpleNamespace

    from afar_blocks.apps.iq_mission import IqMission
    fs, L = AFAR_PILOT.samp_rate, AFAR_PILOT.period_samples
    period = L / fs
    epoch, lost = 10.0, 12345  # a gap after 5 periods and 40000 samples: the period it cuts gives no reading
    resume = epoch + (5 * L + 40000 + lost) / fs
    m = SimpleNamespace(stream_epoch=epoch, overflow_log=[{"t_resume": resume}])
    good = [epoch + (j + 0.5) * period for j in range(5)] + [resume + (j + 0.5) * period for j in range(4)]
    r = IqMission._time_errors(m, np.array(good), period)
    assert r["time_error_max_s"] < 1e-9 and r["time_errors_over_1us"] == 0
    assert r["readings_outside_their_segment"] == 0
    # timed by the count of samples delivered (the lost ones forgotten): 12345 samples = 6.2 ms early
    by_count = epoch + (5 * L + 40000 + (1 + 0.5) * L) / fs
    r = IqMission._time_errors(m, np.array(good + [by_count]), period)
    assert r["time_errors_over_1us"] == 1 and r["time_error_max_s"] > 1e-3
    # a reading of the period the gap cut (its middle before the gap, its end past it): outside its segment
    r = IqMission._time_errors(m, np.array(good + [epoch + 5.5 * period]), period)
    assert r["readings_outside_their_segment"] == 1

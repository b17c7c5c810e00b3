"""afar_rx_usrp and afar_record count the USRP's overflows. The B210 is not here: its source is swapped for
afar_blocks.realtime_source (the pilot made on the wall clock at 2 Msps, dropped as UHD drops when the host
does not take it) followed by a block that stalls once for 0.5 s, as a busy host would; everything after it is
the app's own. What the apps report must be exactly what the source lost (its own count), since both are
derived from the same gap: the source counts what it dropped, the apps only see rx_time tags."""
import time

import numpy as np
import pytest
from gnuradio import gr

import afar_blocks
from afar_blocks.core import recording

FS = 2e6


class StallOnce(gr.sync_block):
    """Passes samples through, but sleeps ``stall_s`` once after ``after`` samples (a host that is late)."""

    def __init__(self, stall_s=0.5, after=int(0.4 * FS)):
        gr.sync_block.__init__(self, name="stall_once", in_sig=[np.complex64], out_sig=[np.complex64])
        self.stall_s, self.after, self.n, self.done = stall_s, after, 0, False

    def work(self, input_items, output_items):
        n = len(input_items[0])
        output_items[0][:n] = input_items[0]
        self.n += n
        if not self.done and self.n >= self.after:
            self.done = True
            time.sleep(self.stall_s)
        return n


def _stand_in(tb, epoch):
    """realtime_source (0.1 s buffer: the stall overflows it) -> StallOnce, kept on the top block."""
    tb.rt = afar_blocks.realtime_source(samp_rate=FS, kind="pn", ecn0_db=15.0, epoch=epoch, buffer_s=0.1,
                                        print_overflows=False)
    tb.stall = StallOnce()
    tb.connect(tb.rt, tb.stall)
    return tb.stall


def test_rx_usrp_reports_the_overflows(tmp_path, capsys):
    from afar_blocks.apps import rx_usrp

    class RtRx(rx_usrp.RxUsrp):
        stream_start_time = 0.0

        def make_source(self):
            return _stand_in(self, "now")  # a B210 after set_time_now: UNIX time
    holder = {}

    class Keep(RtRx):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            holder["tb"] = self
    rc = rx_usrp.main(["--csv", str(tmp_path / "r.csv"), "-q", "--duration", "2.0"], flowgraph=Keep)
    assert rc == 0
    tb = holder["tb"]
    st = tb.rt.stats()
    err = capsys.readouterr().err
    assert st["overflows"] >= 1 and st["lost_samples"] > 0.2 * FS  # 0.5 s stall, 0.1 s buffer
    # the sounder saw every gap from the tags alone, where it was and with the samples lost (the gaps of the
    # samples still in GNU Radio's buffers at the stop excepted), and the app said so
    snd, src = tb.sounder.gap_list(), tb.rt.gap_list()
    assert 1 <= len(snd) <= len(src)
    assert [(g["offset"], g["lost_samples"]) for g in snd] == [(g["offset"], g["lost_samples"]) for g in src][:len(snd)]
    assert err.count(f"{rx_usrp.PROG}: overflow:") == len(snd) == tb.sounder.overflows()
    assert f"{len(snd)} overflows ({sum(g['lost_samples'] for g in snd)} samples lost)" in err


def test_record_annotates_the_overflows(tmp_path, capsys):
    from afar_blocks.apps import record
    holder = {}

    class RtRecorder(record.Recorder):
        def make_source(self):
            holder["tb"] = self
            self.start_time = None
            return _stand_in(self, 1_700_000_400.0)
    import afar_blocks.apps.record as rmod
    old = rmod.Recorder
    rmod.Recorder = RtRecorder
    try:
        rc = record.main(["-o", str(tmp_path / "rec"), "--datatype", "cf32_le", "--duration", "2.0"])
    finally:
        rmod.Recorder = old
    assert rc == 0
    tb = holder["tb"]
    st = tb.rt.stats()
    assert st["overflows"] >= 1
    rec = recording.open_sigmf(tmp_path / "rec")
    ann = [a for a in rec.meta["annotations"] if a.get("core:label") == "overflow"]
    # every gap the source made, where it made it, with the samples lost (those of samples still in GNU
    # Radio's buffers at the stop excepted)
    src = tb.rt.gap_list()
    assert 1 <= len(ann) <= len(src)
    assert [(a["core:sample_start"], a["afar:lost_samples"]) for a in ann] == \
        [(g["offset"], g["lost_samples"]) for g in src][:len(ann)]
    assert rec.meta["global"]["afar:lost_samples"] == sum(a["afar:lost_samples"] for a in ann)
    # each gap's annotation sits where its capture starts, and that capture's time says how much was lost
    caps = {c.sample_start: c for c in rec.captures}
    # (every rx_time tag starts a capture; a tag that agrees with the sample count to the gap counter's 1.5
    # samples is no gap: the stand-in, unlike UHD, which drops whole packets, can drop a single sample when
    # its buffer is one short, as a loaded CI machine once made it do, 1 sample after the 0.4-s gap)
    t = rec.rx_times()
    by_start = {a["core:sample_start"]: a for a in ann}
    assert len(t) >= 1 + len(ann) and set(by_start) <= set(caps)
    assert set(by_start) <= {s1 for s1, _, _ in t[1:]}  # each annotation's time jump is checked below
    for (s0, sec0, f0), (s1, sec1, f1) in zip(t, t[1:]):
        d = round(((sec1 - sec0) + (f1 - f0)) * FS) - (s1 - s0)
        if s1 in by_start:
            assert d == by_start[s1]["afar:lost_samples"]
        else:
            assert abs(d) <= 1.5, (s1, d)
    err = capsys.readouterr().err
    assert f"{len(ann)} overflows, {rec.meta['global']['afar:lost_samples']} samples lost" in err

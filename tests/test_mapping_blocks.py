"""sample_filter and radio_mapper in a real GNU Radio flowgraph, fed a real flight record's readings and
positions as meas and telemetry messages."""
import math
import threading
import time

import numpy as np
import pmt
import pytest
from gnuradio import blocks, gr

import afar_blocks
from afar_blocks.core import flightlog
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.offline import filter_record, record_streams
from afar_blocks.core.radio_map import make_radio_map
from afar_blocks.pmtutil import from_pmt, to_pmt


class feeder(gr.basic_block):
    """Publishes telemetry and meas messages of a record, in time order, from its own thread."""

    def __init__(self, tel, rd, t_end):
        gr.basic_block.__init__(self, name="test_feeder", in_sig=None, out_sig=None)
        self.message_port_register_out(pmt.intern("meas"))
        self.message_port_register_out(pmt.intern("telemetry"))
        ti = tel["t"] <= t_end
        ri = rd["t"] <= t_end
        ev = [(t, 0, i) for i, t in enumerate(tel["t"][ti])] + [(t, 1, i) for i, t in enumerate(rd["t"][ri])]
        ev.sort()
        self.events = ev
        self.tel, self.rd = tel, rd
        self.done = threading.Event()
        self.publish_s = None

    def start(self):
        threading.Thread(target=self._run, daemon=True).start()
        return True

    def _run(self):
        t0 = time.perf_counter()
        pm, pt = pmt.intern("meas"), pmt.intern("telemetry")
        for t, kind, i in self.events:
            if kind == 0:
                msg = {"t": float(t), "lat": float(self.tel["lat"][i]), "lon": float(self.tel["lon"][i]),
                       "alt_m": float(self.tel["alt_m"][i]), "heading_deg": 0.0, "vn_mps": 0.0, "ve_mps": 0.0,
                       "vd_mps": 0.0, "armed": True, "mode": "GUIDED", "gps_fix": 3}
                self.message_port_pub(pt, to_pmt(msg))
            else:
                msg = {"t": float(t), "power_db": float(self.rd["power_db"][i]),
                       "quality_db": float(self.rd["quality_db"][i]), "snr_db": math.nan, "rss_dbfs": math.nan,
                       "cfo_hz": 0.0, "delay_samples": 0.0}
                self.message_port_pub(pm, to_pmt(msg))
        self.publish_s = time.perf_counter() - t0
        self.done.set()


def _messages(dbg):
    return [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())]


@pytest.fixture(scope="module")
def record(testbed):
    return flightlog.read_flight(testbed / "afar2023-team301-loc2.csv")


def test_filter_and_mapper_in_a_flowgraph(record):
    t_end = 200.0                    # seconds after takeoff: past the 3-minute mark
    tel, rd = record_streams(record)
    tb = gr.top_block()
    src = feeder(tel, rd, t_end)
    filt = afar_blocks.sample_filter("default")
    mapper = afar_blocks.radio_mapper("default", takeoff_t=0.0)
    d_samples, d_est, d_tgt, d_status = (blocks.message_debug() for _ in range(4))
    tb.msg_connect(src, "meas", filt, "meas")
    tb.msg_connect(src, "telemetry", filt, "telemetry")
    tb.msg_connect(src, "telemetry", mapper, "telemetry")
    tb.msg_connect(filt, "sample", mapper, "sample")
    tb.msg_connect(filt, "sample", d_samples, "store")
    tb.msg_connect(mapper, "estimate", d_est, "store")
    tb.msg_connect(mapper, "target", d_tgt, "store")
    tb.msg_connect(mapper, "status", d_status, "store")
    tb.start()
    assert src.done.wait(120)
    n_tel = sum(1 for _, kind, _ in src.events if kind == 0)
    deadline = time.time() + 120
    # wait until every message reached the filter's handlers and was handled, then the same for the mapper
    # (its inputs: the filter's samples and the telemetry)
    while time.time() < deadline and (filt._n_in < len(src.events) or filt.pending() or mapper.pending()
                                      or mapper._n_in < filt.n_out + n_tel):
        time.sleep(0.05)
    tb.stop()
    tb.wait()
    samples = _messages(d_samples)
    # the handlers only enqueue: publishing ~12000 messages took no longer than converting them (the map's
    # work, ~200 updates of a few ms, ran in the mapper's thread meanwhile)
    assert src.publish_s < 30
    # the same samples as the core filter on the same streams (the floor estimate may be refreshed at other
    # moments with other batches: the counts by kind agree to within a couple of samples)
    ref, _ = filter_record(record, "default")
    ref = [s for s in ref if s["t_end"] <= t_end]
    assert abs(len(samples) - len(ref)) <= 2
    for kind in ("measured", "censored", "rejected"):
        assert abs(sum(s["kind"] == kind for s in samples) - sum(s["kind"] == kind for s in ref)) <= 3, kind
    # the block's map equals a core map fed the published samples
    core = make_radio_map("default")
    for s in mapper.samples:
        core.add_sample(s)
    est_block, est_core = mapper.estimate(), core.estimate()
    assert abs(est_block["lat"] - est_core["lat"]) < 1e-9 and abs(est_block["lon"] - est_core["lon"]) < 1e-9
    ests = _messages(d_est)
    assert ests and all(e["mark"] in ("live", "3min") for e in ests)
    three = [e for e in ests if e["mark"] == "3min"]
    assert len(three) == 1 and 180.0 <= three[0]["t_mission"] < 181.0
    targets = _messages(d_tgt)
    assert targets and all(AFAR_FIELD.safe_target(t["lat"], t["lon"], t["alt_m"]) for t in targets)
    status = _messages(d_status)
    assert status and mapper.errors == 0 and filt.errors == 0
    # one update (sample -> posterior, estimate, and a target when due) stays well inside a reading period x 30
    assert np.median(mapper.update_ms) < 100


def test_bad_messages_are_counted_not_fatal():
    tb = gr.top_block()
    filt = afar_blocks.sample_filter("paper")
    mapper = afar_blocks.radio_mapper("paper", plan=False)
    tb.msg_connect(filt, "sample", mapper, "sample")
    tb.start()
    filt._post(pmt.intern("meas"), pmt.intern("not a dict"))
    filt._post(pmt.intern("meas"), to_pmt({"t": 1.0, "power_db": 3.0}))       # lacks quality_db
    filt._post(pmt.intern("control"), to_pmt({"mode": "dance"}))
    mapper._post(pmt.intern("sample"), to_pmt({"accepted": True, "lat": "x"}))
    deadline = time.time() + 10
    while time.time() < deadline and (filt.errors < 3 or mapper.errors < 1):
        time.sleep(0.02)
    tb.stop()
    tb.wait()
    assert filt.errors == 3 and mapper.errors == 1
    with pytest.raises(ValueError, match="JSON"):
        afar_blocks.sample_filter("default", config="{bin_s: 2")
    with pytest.raises(ValueError, match="sections"):
        afar_blocks.radio_mapper("default", config={"maps": {}})


def test_readings_without_any_telemetry_are_judged_after_the_wall_timeout():
    tb = gr.top_block()
    filt = afar_blocks.sample_filter("default", telemetry_wall_s=0.5)
    dbg = blocks.message_debug()
    tb.msg_connect(filt, "sample", dbg, "store")
    tb.start()
    for i in range(90):                          # 3 s of readings, no telemetry at all (a GPS/link outage)
        filt._post(pmt.intern("meas"), to_pmt({"t": 0.03276 * i, "power_db": 10.0, "quality_db": 72.0}))
    deadline = time.time() + 10
    while time.time() < deadline and filt.counts()["no_telemetry"] < 90:
        time.sleep(0.05)
    tb.stop()
    tb.wait()
    c = filt.counts()
    assert c["no_telemetry"] == 90 and c["used"] == 0
    assert all(not s["accepted"] for s in _messages(dbg))


def test_a_flood_of_readings_waits_for_its_telemetry_past_the_wall_timeout():
    # A replay faster than real time (or a loaded machine draining the meas port first): 10 s of readings at
    # once, their telemetry only after 3x the wall timeout. At 1x that would be an outage; here the readings'
    # clock runs far ahead of the wall clock, so they wait and every one finds its position.
    tb = gr.top_block()
    filt = afar_blocks.sample_filter("default", telemetry_wall_s=0.4)
    dbg = blocks.message_debug()
    tb.msg_connect(filt, "sample", dbg, "store")
    tb.start()
    n = 300
    for i in range(n):
        filt._post(pmt.intern("meas"), to_pmt({"t": 0.03276 * i, "power_db": 10.0, "quality_db": 72.0}))
    time.sleep(1.2)
    for k in range(60):                          # 5 Hz fixes over the readings, 40 m up
        filt._post(pmt.intern("telemetry"), to_pmt({"t": 0.2 * k, "lat": 35.7280, "lon": -78.6980 + 2e-6 * k,
                                                    "alt_m": 40.0}))
    deadline = time.time() + 10
    while time.time() < deadline and filt.counts()["readings"] < n:
        time.sleep(0.05)
    tb.stop()
    tb.wait()
    c = filt.counts()
    assert c["readings"] == n and c["no_telemetry"] == 0 and c["used"] > 0.9 * n


def test_mission_control_counts_a_malformed_message_and_keeps_running(tmp_path):
    tb = gr.top_block()
    mc = afar_blocks.mission_control("lawnmower", log_path=str(tmp_path / "m.jsonl"))
    dbg = blocks.message_debug()
    tb.msg_connect(mc, "status", dbg, "store")
    tb.start()
    mc._post(pmt.intern("telemetry"), pmt.intern("not a dict"))
    deadline = time.time() + 10
    while time.time() < deadline and mc.errors < 1:
        time.sleep(0.02)
    alive = mc._thread is not None and mc._thread.is_alive()
    tb.stop()
    tb.wait()
    assert mc.errors == 1 and "telemetry: expected a PMT dict" in mc.last_error, mc.last_error
    assert alive and mc._thread is None

"""The digital twin: the channel (determinism, revisits, the shadowing's statistics, the overhead null, the noise
floor, saturation), the reading-level twin against the real pn_sounder run on the IQ-level twin in a GNU Radio
flowgraph, and twin_source's clock, tags and fault hooks."""
import threading

import numpy as np
import pmt
import pytest

from afar_blocks.core.clock import SimClock
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.sim.channel import AfarChannel, GaussianField, load_params
from afar_blocks.sim.twin_readings import ReadingTwin, sounder_readings

FRAME = AFAR_FIELD.frame
ROVER = (35.72806709, -78.69730398)  # team 288's rover (location 1)
QUIET = {"receiver": {"interference": {"duty": 0.0}}}


def test_params_load_and_override(tmp_path):
    p = load_params()
    assert p["fit"]["source"].startswith("bench/calibrate_twin.py")  # the committed, calibrated file
    q = load_params(overrides={"shadowing": {"std_db": 0.0}})
    assert q["shadowing"]["std_db"] == 0.0 and q["shadowing"]["corr_m"] == p["shadowing"]["corr_m"]
    with pytest.raises(ValueError):
        load_params(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError):
        load_params(bad)


def _path(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    e = rng.uniform(0, 300, n)
    nn = rng.uniform(0, 270, n)
    return e, nn


def test_channel_is_deterministic_per_seed():
    e, n = _path()
    a = AfarChannel.from_latlon(*ROVER, seed=7)
    b = AfarChannel.from_latlon(*ROVER, seed=7)
    c = AfarChannel.from_latlon(*ROVER, seed=8)
    assert a.describe() == b.describe()
    assert np.array_equal(a.ecn0_db(e, n, 40.0), b.ecn0_db(e, n, 40.0))
    assert not np.allclose(a.ecn0_db(e, n, 40.0), c.ecn0_db(e, n, 40.0))
    # and the readings too
    t = np.arange(e.size) * 0.03276
    ra = ReadingTwin(a).readings(t, e, n, 40.0)
    rb = ReadingTwin(b).readings(t, e, n, 40.0)
    for k in ("power_db", "quality_db", "snr_db", "cfo_hz"):
        assert np.array_equal(ra[k], rb[k], equal_nan=True)


def test_revisits_see_the_same_shadowing():
    ch = AfarChannel.from_latlon(*ROVER, seed=3)
    e, n = _path(500, seed=1)
    first = ch.shadowing_db(e, n, 40.0)
    # wander elsewhere, then come back in another order: the field is a function of the place only
    ch.shadowing_db(*_path(5000, seed=2), 40.0)
    perm = np.random.default_rng(4).permutation(e.size)
    again = ch.shadowing_db(e[perm], n[perm], 40.0)
    assert np.array_equal(first[perm], again)
    # continuous along a path: 10 cm apart differ by far less than the std (exponential: E|dz|^2 = 2 s^2 dx/L)
    x = np.linspace(100, 200, 1001)
    s = ch.shadow.unit(x, np.full_like(x, 100.0))
    assert np.sqrt(np.mean(np.diff(s) ** 2)) < 0.2


def test_shadowing_std_and_correlation_match_the_parameters():
    """The generated field's std and correlation at lag L: 12 independent fields, ~2000 independent patches
    each (1280 m period / 25 m), so the pooled variance is known to ~1 % and the correlation to ~0.02; the
    tolerances (8 % on the std, 0.07 on the correlation) also absorb the bilinear interpolation's smoothing
    between 2.5 m nodes (a few % of the variance at L = 25 m)."""
    L = 25.0
    rng = np.random.default_rng(0)
    v, c = [], []
    for k in range(12):
        f = GaussianField(4.0, L, np.random.default_rng(100 + k))
        e = rng.uniform(-600, 600, 20000)
        n = rng.uniform(-600, 600, 20000)
        z = f.values(e, n)
        th = rng.uniform(0, 2 * np.pi, e.size)
        z2 = f.values(e + L * np.cos(th), n + L * np.sin(th))
        v.append(np.var(z))
        c.append(np.corrcoef(z, z2)[0, 1])
    assert abs(np.sqrt(np.mean(v)) - 4.0) < 0.08 * 4.0
    assert abs(np.mean(c) - np.exp(-1.0)) < 0.07


def test_blockage_share_follows_the_elevation():
    """The share of blocked places at a given elevation is the fitted probability: 16 flights' fields on a ring
    at 10 deg elevation (each ring ~1400 m long, ~30 independent stretches of 45 m: binomial sd ~0.02)."""
    hits, prob = [], None
    for k in range(16):
        ch = AfarChannel((0.0, 0.0), seed=200 + k)
        alt = 40.0
        r = (alt - ch.rover_h) / np.tan(np.radians(10.0))
        th = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
        hits.append(np.mean(ch.blocked(r * np.cos(th), r * np.sin(th), alt)))
        prob = float(ch.block_probability(10.0))
    assert 0.1 < prob < 0.6  # the records: a quarter to a half of low-elevation readings are blocked
    assert abs(np.mean(hits) - prob) < 0.08
    # and blockage costs block_db
    ch = AfarChannel((0.0, 0.0), seed=1)
    e, n = _path(4000)
    b = ch.blocked(e, n, 40.0)
    s = ch.shadowing_db(e, n, 40.0)
    assert np.mean(s[b]) < np.mean(s[~b]) - 0.7 * ch.params["shadowing"]["block_db"]


def test_gaussian_equivalent_for_the_bound():
    ch = AfarChannel((0.0, 0.0), seed=4)
    g = ch.gaussian_equivalent()
    p = ch.params
    assert g["exponent"] == ch.draw.exponent and 2.0 <= g["exponent"] <= 5.0
    # the mixed std is at least the clear-state std, and within the records' 7..12 dB at 100 m
    assert p["shadowing"]["std_db"] <= g["sigma_s_db"] and 6.0 < g["sigma_s_db"] < 13.0
    assert g["corr_m"] == p["shadowing"]["corr_m"] and 15.0 <= g["corr_m"] <= 75.0


def test_the_null_overhead():
    """Without shadowing, the mean power within 20 m horizontally is below the 20..40 m ring (the records:
    4..10 dB), although the ring is farther."""
    ch = AfarChannel((0.0, 0.0), seed=0, overrides={"shadowing": {"std_db": 0.0, "block_db": 0.0}})
    r_in = np.linspace(0, 20, 50)
    r_ring = np.linspace(20, 40, 50)
    m_in = np.mean(ch.mean_db(r_in, 0 * r_in, 40.0))
    m_ring = np.mean(ch.mean_db(r_ring, 0 * r_ring, 40.0))
    assert -12.0 < m_in - m_ring < -2.0
    # the strongest place at 40 m altitude is not over the rover
    r = np.linspace(0, 150, 301)
    assert r[np.argmax(ch.mean_db(r, 0 * r, 40.0))] > 25.0


def test_noise_floor_where_the_pilot_is_lost():
    """Far enough, the pilot is lost: quality is AERPAW's noise value (~44 +- 8 dB), power sits on the noise
    floor whatever the distance, and the calibrated readings are NaN. 3000 readings: means known to ~0.2 dB."""
    ch = AfarChannel((0.0, 0.0), seed=0, link_db=40.0, overrides=QUIET)
    tw = ReadingTwin(ch)
    t = np.arange(3000) * 0.03276
    far1 = tw.readings(t, 600.0 + 0 * t, 0 * t, 40.0)
    far2 = tw.readings(t + 100, 900.0 + 0 * t, 0 * t, 40.0)
    assert np.mean(far1["quality_db"] < 60) > 0.97
    assert 40 < np.mean(far1["quality_db"]) < 48 and 4 < np.std(far1["quality_db"]) < 9
    assert abs(np.median(far1["power_db"]) - np.median(far2["power_db"])) < 0.5  # a floor, not a distance
    assert np.mean(np.isnan(far1["snr_db"])) > 0.97 and np.mean(np.isnan(far1["cfo_hz"])) > 0.97
    # and quality < 60 sets in before the pilot is undetectable: a band of weak-but-measured readings
    # (Ec/N0 -18 dB: quality ~50 +- 6 dB, yet the peak is 18 dB over the lag noise, well above detection)
    r = sounder_readings(np.full(2000, -18.0), -20.0, np.random.default_rng(1))
    assert np.mean(r["quality_db"] < 60) > 0.85 and np.mean(r["detected"]) > 0.99


def test_saturation_plateau():
    """Near the rover the clipper caps the power: 20 dB more link moves power_db by < 1 dB once saturated."""
    rng = np.random.default_rng(0)
    lo = sounder_readings(np.full(200, 60.0), -20.0, rng)["power_db"].mean()
    hi = sounder_readings(np.full(200, 80.0), -20.0, rng)["power_db"].mean()
    mid = sounder_readings(np.full(200, 0.0), -20.0, rng)["power_db"].mean()
    lin = sounder_readings(np.full(200, 10.0), -20.0, rng)["power_db"].mean()
    assert abs(hi - lo) < 1.0
    assert abs((lin - mid) - 10.0) < 0.3  # linear below saturation


def test_reading_twin_is_fast_enough_for_monte_carlo():
    """A 10-minute mission's readings (18 315) at once: a loose check that it is vectorised (the timing
    itself belongs in bench/)."""
    import time
    ch = AfarChannel.from_latlon(*ROVER, seed=5)
    tw = ReadingTwin(ch)
    ts = np.linspace(0, 600, 601)
    e = 150 + 100 * np.cos(ts / 60)
    n = 135 + 100 * np.sin(ts / 60)
    t0 = time.thread_time()  # CPU time of this thread: a loaded machine (CI neighbours) does not count
    r = tw.along(ts, e, n, np.full(ts.size, 40.0), np.zeros(ts.size))
    assert r["t"].size == 18315
    assert time.thread_time() - t0 < 1.0  # ~15 ms vectorised (bench/bench_twin.py)


# ------------------------------------------------------------------------- IQ-level twin through pn_sounder
def _run_iq(link_db, n_periods, seed=11, overrides=None, place=(80.0, 0.0, 40.0), faults=()):
    """twin_source -> pn_sounder in a flowgraph with the drone held at ``place`` (ENU about the rover, via
    the true-state hook); returns (meas dicts, the source)."""
    from gnuradio import blocks, gr
    import afar_blocks
    from afar_blocks.pmtutil import from_pmt
    tb = gr.top_block()
    ov = {"receiver": {"interference": {"duty": 0.0}}}
    if overrides:
        ov.update(overrides)
    src = afar_blocks.twin_source(*ROVER, seed=seed, overrides=ov, link_db=link_db, sync_telemetry=False)
    re_, rn_ = src.channel.rover
    lat, lon = FRAME.to_latlon(re_ + place[0], rn_ + place[1])
    st = {"lat": float(lat), "lon": float(lon), "alt_m": place[2], "heading_deg": 0.0, "pitch_deg": 0.0,
          "roll_deg": 0.0, "vn_mps": 0.0, "ve_mps": 0.0, "vd_mps": 0.0}
    src.twin.truth = lambda t: st
    for f in faults:
        f(src)
    snd = afar_blocks.pn_sounder()
    hd = blocks.head(gr.sizeof_gr_complex, n_periods * 65520)
    dbg = blocks.message_debug()
    tb.connect(src, hd, snd)
    tb.connect((snd, 0), blocks.null_sink(gr.sizeof_float))
    tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
    tb.msg_connect((snd, "meas"), (dbg, "store"))
    tb.run()
    ms = [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())]
    return ms, src, (re_ + place[0], rn_ + place[1], place[2])


MATCH_CASES = [  # (link_db, what it exercises)
    (None, "calibrated link"),   # the flight's own draw at 80 m: a clean reading
    ("ecn0:0", "quality degraded (~67 dB)"),
    ("ecn0:-14", "quality < 60, pilot still measured"),
    ("ecn0:-45", "pilot lost: noise floor"),
    ("ecn0:50", "saturated"),
]


@pytest.mark.parametrize("case", MATCH_CASES, ids=[c[1] for c in MATCH_CASES])
def test_reading_twin_matches_the_sounder_on_the_iq_twin(case):
    """The reading-level twin gives the statistics that the real pn_sounder gives on the IQ-level twin, at the
    same place through the same channel (same seed: same shadowing, fast fading on). 150 periods per case, the
    first 10 left out (acquisition). Tolerances from the number of readings: means within 4 standard errors
    (with the effective count of the hover fading's AR(1), rho = exp(-T/tau)) plus a modelling allowance
    (0.15 dB for power, snr and rss; 0.5 dB for quality: the reading model's Gaussian-lag approximation);
    standard deviations within 4 / sqrt(2 n) relative plus 0.05 dB; the shares of undetected readings within
    4 binomial standard errors plus 0.03."""
    link, _ = case
    n_per = 150
    if isinstance(link, str):  # pick the link that puts the pilot at this Ec/N0 here (shadowing included)
        probe = AfarChannel.from_latlon(*ROVER, seed=11, link_db=0.0, overrides=QUIET)
        e0, n0 = probe.rover
        link = float(link.split(":")[1]) - float(probe.ecn0_db(e0 + 80.0, n0, 40.0))
    ms, src, (e, n, alt) = _run_iq(link, n_per)
    assert len(ms) >= n_per - 2
    ms = ms[10:]
    t = np.array([m["t"] for m in ms])
    tw = ReadingTwin(src.channel, seed=99)
    rt = tw.readings(t, np.full(t.size, e), np.full(t.size, n), alt)
    ff = src.channel.params["fast_fading"]
    rho = np.exp(-0.03276 / ff["tau_s"])
    nn = t.size
    n_eff = nn * (1 - rho) / (1 + rho)
    for key, allow in (("power_db", 0.15), ("quality_db", 0.5), ("snr_db", 0.15), ("rss_dbfs", 0.15)):
        a = np.array([m[key] for m in ms], float)
        b = rt[key]
        na_a, na_b = np.mean(np.isnan(a)), np.mean(np.isnan(b))
        p = 0.5 * (na_a + na_b)
        assert abs(na_a - na_b) <= 4 * np.sqrt(2 * p * (1 - p) / nn) + 0.03, (key, na_a, na_b)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if a.size < 20 or b.size < 20:
            continue
        ne = n_eff if key != "quality_db" else nn
        se = np.sqrt(np.var(a) / min(ne, a.size) + np.var(b) / min(ne, b.size))
        assert abs(np.mean(a) - np.mean(b)) <= 4 * se + allow, (key, np.mean(a), np.mean(b), se)
        sa, sb = np.std(a), np.std(b)
        assert abs(sa - sb) <= 4 / np.sqrt(2 * min(ne, a.size)) * max(sa, sb) + 0.05, (key, sa, sb)


@pytest.mark.parametrize("process", [False, True], ids=["in-process", "twin-process"])
def test_twin_source_clock_sync_and_tags(process):
    """The twin is the master of time: the clock moves by exactly the samples emitted (gaps included), a
    vehicle on the same clock keeps telemetry within a chunk of the twin's time, rx_time tags mark the start
    and the first sample after a gap; the same with the synthesis in a child process (``process``)."""
    from gnuradio import blocks, gr
    import afar_blocks
    from afar_blocks.pmtutil import to_pmt
    clock = SimClock(0.0, wall_timeout=5.0)
    src = afar_blocks.twin_source(*ROVER, seed=2, clock=clock, sync_telemetry=True, sync_timeout_s=3.0,
                                  overrides=QUIET, gaps=[(0.5, 20000)], process=process)
    n_out = 2_000_000
    hd = blocks.head(gr.sizeof_gr_complex, n_out)
    snk = blocks.vector_sink_c()
    tb = gr.top_block()
    tb.connect(src, hd, snk)
    lags, stop = [], threading.Event()

    def vehicle():  # 10 Hz telemetry on the shared clock, as the vehicle emulator sends it
        while not stop.is_set():
            now = clock.now()
            lags.append(src.now() - now)
            src._post(pmt.intern("telemetry"), to_pmt({"t": now, "lat": 35.7285, "lon": -78.6975, "alt_m": 40.0,
                                                       "heading_deg": 0.0, "vn_mps": 0.0, "ve_mps": 0.0,
                                                       "vd_mps": 0.0, "armed": True, "mode": "GUIDED",
                                                       "gps_fix": 3}))
            if not clock.sleep(0.1):
                break

    th = threading.Thread(target=vehicle, daemon=True)
    th.start()
    tb.run()
    stop.set()
    clock.close()
    th.join(2)
    assert src.sync_timeouts == 0
    total = src.twin.emitted + src.twin.dropped  # what the source made (head may stop it a chunk later)
    assert src.twin.emitted >= n_out and src.twin.dropped == 20000
    assert abs(clock.now() - total / 2e6) < 1e-9
    tags = [(tg.offset, pmt.to_uint64(pmt.tuple_ref(tg.value, 0)) + pmt.to_double(pmt.tuple_ref(tg.value, 1)))
            for tg in snk.tags() if pmt.symbol_to_string(tg.key) == "rx_time"]
    assert tags[0] == (0, 0.0)
    assert len(tags) == 2 and tags[1][0] == 1_000_000 and abs(tags[1][1] - (1_000_000 + 20000) / 2e6) < 1e-9
    assert src.twin.last_telemetry_t >= clock.now() - 0.25 - 16384 / 2e6 - 0.1
    src.close()


def test_fault_hooks_interference_and_gap():
    """A burst of in-band interference 30 dB over the noise for 1 s makes the sounder's quality noise-like
    while the power holds within a few dB (the records' spells; the clipper takes ~2 dB); a gap of 3 periods costs readings but not the lock. The reading twin
    has the same hooks and gives the same effect."""
    start, dur = 2.0, 1.0

    def faults(src):
        src.add_interference(start, dur, 30.0)
        src.add_gap(4.0, 3 * 65520)

    ms, src, (e, n, alt) = _run_iq(None, 170, seed=5, faults=[faults], place=(60.0, 0.0, 40.0))
    t = np.array([m["t"] for m in ms])
    q = np.array([m["quality_db"] for m in ms])
    p = np.array([m["power_db"] for m in ms])
    inb = (t > start + 0.05) & (t < start + dur - 0.05)
    clean = (t > 0.5) & (t < start - 0.05)
    assert np.median(q[inb]) < 60 < np.median(q[clean])
    assert abs(np.median(p[inb]) - np.median(p[clean])) < 3.0
    assert not np.any((t > 4.0 + 0.02) & (t < 4.0 + 3 * 0.03276 - 0.02))  # nothing from inside the gap
    assert t.max() > 5.0  # and readings resume after it
    tw = ReadingTwin(src.channel)
    tw.add_interference(start, dur, 30.0)
    tw.add_gap(4.0, 3 * 65520)
    tt = tw.times(0.0, 5.5)
    r = tw.readings(tt, np.full(tt.size, e), np.full(tt.size, n), alt)
    inb_r = (r["t"] > start + 0.05) & (r["t"] < start + dur - 0.05)
    assert abs(np.median(r["quality_db"][inb_r]) - np.median(q[inb])) < 4.0
    assert r["t"].size == tt.size - 4 or r["t"].size == tt.size - 3

"""The PN sounder on real GNU Radio flowgraphs: pn_source -> channels.channel_model (known noise voltage, carrier
offset, sample-clock offset, taps) -> pn_sounder, against the physics.

Truths used below:
- channel_model's noise is complex Gaussian with total power noise_voltage**2 (checked here directly);
- the received pilot power S is the transmitted period's power times the channel's power gain (the taps'
  circular convolution with one period), so Ec/N0 = S / noise_voltage**2 * samples_per_chip;
- AERPAW's quality of an ideal clean m-sequence correlation is 20 log10(4093) = 72.24 dB ((N + 1) - 3 = 4093 for
  the three lags summed, against the -1 off-peak level), and on white noise its distribution is that of the same
  formula applied to a noise-only correlation (computed here in numpy: about 43 +- 6.6 dB).
"""
import math

import numpy as np
import pmt
import pytest
from gnuradio import analog, blocks, channels, digital, filter as grfilter, gr

import afar_blocks
from afar_blocks.core.sounder import PnSounder
from afar_blocks.core.waveform import AFAR_PILOT, PilotSpec
from afar_blocks.pmtutil import from_pmt

L = AFAR_PILOT.period_samples
FS = AFAR_PILOT.samp_rate
SPS = AFAR_PILOT.samples_per_chip
ACQ_PERIODS = 6  # a strong pilot anywhere in +-12 kHz: found by the start-up scan on the 2nd or 3rd window


def pilot_power(spec=AFAR_PILOT, level=1.0, taps=(1.0,)):
    p = spec.period.astype(np.complex128) * level
    h = np.zeros(spec.period_samples, complex)
    h[: len(taps)] = taps
    return float(np.mean(np.abs(np.fft.ifft(np.fft.fft(p) * np.fft.fft(h))) ** 2))


def sound(n_periods, *, snr_db=None, noise_voltage=0.0, cfo_hz=0.0, clock_ppm=0.0, taps=(1.0,), level=1.0,
          skip=0, seed=1, clip16=False, start_time=0.0):
    """pn_source -> channel -> [16-bit ADC] -> pn_sounder. Returns (readings, power stream, quality stream, block)."""
    s_rx = pilot_power(level=level, taps=taps)
    if snr_db is not None:
        noise_voltage = math.sqrt(s_rx * SPS / 10 ** (snr_db / 10))
    tb = gr.top_block()
    chain = [afar_blocks.pn_source()]
    if skip:
        chain.append(blocks.skiphead(gr.sizeof_gr_complex, skip))
    if level != 1.0:
        chain.append(blocks.multiply_const_cc(level))
    chain.append(channels.channel_model(noise_voltage, cfo_hz / FS, 1.0 + clock_ppm * 1e-6, list(taps), seed))
    if clip16:  # a 16-bit ADC: full scale 1.0, saturating
        chain += [blocks.complex_to_interleaved_short(False, 32767.0),
                  blocks.interleaved_short_to_complex(False, False, 32767.0)]
    chain.append(blocks.head(gr.sizeof_gr_complex, n_periods * L))
    snd = afar_blocks.pn_sounder(start_time=start_time)
    chain.append(snd)
    tb.connect(*chain)
    ps, qs = blocks.vector_sink_f(), blocks.vector_sink_f()
    dbg = blocks.message_debug()
    tb.connect((snd, 0), ps)
    tb.connect((snd, 1), qs)
    tb.msg_connect(snd, "meas", dbg, "store")
    tb.run()
    readings = [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())]
    return readings, np.array(ps.data()), np.array(qs.data()), snd


def col(readings, key):
    return np.array([r[key] for r in readings])


def test_noise_voltage_is_total_complex_noise_power():
    tb = gr.top_block()
    src = blocks.vector_source_c(np.zeros(400_000, np.complex64), False)
    snk = blocks.vector_sink_c()
    tb.connect(src, channels.channel_model(0.2, 0.0, 1.0, [1.0], 5), snk)
    tb.run()
    # 400k samples: the variance estimate is good to 0.2 %
    assert np.var(np.array(snk.data())) == pytest.approx(0.04, rel=0.01)


@pytest.mark.parametrize("spec", [AFAR_PILOT, PilotSpec(degree=9, seed=5, samples_per_chip=8, samp_rate=1e6,
                                                        rolloff=0.35, ntaps=101, amplitude=0.8)],
                         ids=["afar", "other"])
def test_pn_source_equals_gnuradio_chain(spec):
    n = 2 * spec.period_samples + 777
    tb = gr.top_block()
    ref, ours = blocks.vector_sink_c(), blocks.vector_sink_c()
    taps = grfilter.firdes.root_raised_cosine(spec.samples_per_chip, spec.samp_rate, spec.chip_rate, spec.rolloff,
                                              spec.ntaps)
    tb.connect(digital.glfsr_source_b(spec.degree, True, spec.mask, spec.seed),
               digital.chunks_to_symbols_bc([-1, 1]),
               grfilter.interp_fir_filter_ccf(spec.samples_per_chip, taps),
               blocks.multiply_const_cc(spec.amplitude), blocks.head(gr.sizeof_gr_complex, n), ref)
    src = afar_blocks.pn_source(degree=spec.degree, mask=spec.mask, seed=spec.seed,
                                samples_per_chip=spec.samples_per_chip, samp_rate=spec.samp_rate,
                                rolloff=spec.rolloff, ntaps=spec.ntaps, amplitude=spec.amplitude)
    tb.connect(src, blocks.head(gr.sizeof_gr_complex, n), ours)
    tb.run()
    a, b = np.array(ref.data()), np.array(ours.data())
    assert a.size == b.size == n
    # float32 FIR in GNU Radio against float64 numpy then rounded: equal to float32 precision, transient included
    assert np.max(np.abs(a - b)) < 2e-6 * np.max(np.abs(a))


@pytest.mark.parametrize("snr_db,cfo_hz,ppm,taps", [
    (0.0, 1700.0, 0.0, (1.0,)),
    (5.0, -6400.0, 2.0, (1.0,)),
    (10.0, 300.0, 0.0, (0.9, 0.0, 0.35 + 0.2j, 0.0, 0.1j)),  # sub-chip multipath: counted whole
    (20.0, 9000.0, -20.0, (1.0,)),
    (30.0, -2500.0, 0.0, (0.7j,)),
])
def test_snr_rss_cfo_against_the_truth(snr_db, cfo_hz, ppm, taps):
    readings, _, _, snd = sound(ACQ_PERIODS + 10, snr_db=snr_db, cfo_hz=cfo_hz, clock_ppm=ppm, taps=taps,
                                skip=12345, seed=int(snr_db) + 7)
    got = [r for r in readings if not math.isnan(r["snr_db"])]
    assert len(got) >= 10, f"only {len(got)} detections"
    snr, rss, cfo = col(got, "snr_db"), col(got, "rss_dbfs"), col(got, "cfo_hz")
    rss_true = 10 * math.log10(pilot_power(taps=taps))
    # Ec/N0 estimate: ~0.1 dB std from 4080 noise lags; the bias is < 0.1 dB (measured): +-1 dB each, +-0.3 mean
    assert np.all(np.abs(snr - snr_db) < 1.0), snr
    assert abs(np.mean(snr) - snr_db) < 0.3
    assert abs(np.mean(rss) - rss_true) < 0.3
    # carrier: the ML estimate over a 32.76 ms period is good to ~0.5 Hz at 0 dB; the spec is +-50 Hz
    assert np.all(np.abs(cfo - cfo_hz) < 50.0), cfo
    assert np.all(np.abs(cfo - cfo_hz) < 3.0)


def test_power_tracks_the_level_until_clipping():
    """power_db and rss_dbfs follow the input level dB for dB through a 16-bit ADC until the pilot's peaks reach
    its full scale; beyond, the ADC clips and power flattens (the plateau seen near the rover)."""
    peak = float(np.max(np.abs(AFAR_PILOT.period)))  # 0.6 x the pulse's overshoot
    levels_db = np.array([-40.0, -30.0, -20.0, -10.0, -3.0])  # peak * level < 1 for all of these
    assert peak * 10 ** (levels_db[-1] / 20) < 1.0
    power, rss = [], []
    for lv in levels_db:
        r, _, _, _ = sound(ACQ_PERIODS, noise_voltage=2e-4, level=10 ** (lv / 20), cfo_hz=1000.0, clip16=True)
        good = [x for x in r[2:] if not math.isnan(x["snr_db"])]
        power.append(np.mean(col(good, "power_db")))
        rss.append(np.mean(col(good, "rss_dbfs")))
    slope = np.polyfit(levels_db, power, 1)[0]
    slope_rss = np.polyfit(levels_db, rss, 1)[0]
    assert abs(slope - 1.0) < 0.02, (slope, power)
    assert abs(slope_rss - 1.0) < 0.02, (slope_rss, rss)
    # clean pilot: power_db = rss_dbfs + 20 log10(4093) (unit-gain matched filter, rx_gain_db = 0)
    assert np.allclose(np.array(power) - np.array(rss), 20 * math.log10(4093), atol=0.1)
    over = []
    for lv in (6.0, 12.0):  # peaks 2x and 4x the ADC's full scale
        r, _, _, _ = sound(4, noise_voltage=2e-4, level=10 ** (lv / 20), cfo_hz=1000.0, clip16=True)
        over.append(np.mean(col(r[1:], "power_db")))
    assert over[1] - over[0] < 3.0, over  # 6 dB more input, much less than 6 dB more power: clipped


@pytest.mark.parametrize("cfo_hz,ppm,snr_db", [(10_000.0, 20.0, 10.0), (-10_000.0, -20.0, 0.0)])
def test_lock_holds_at_10khz_and_20ppm(cfo_hz, ppm, snr_db):
    n = 40
    readings, ps, qs, snd = sound(n, snr_db=snr_db, cfo_hz=cfo_hz, clock_ppm=ppm, skip=40000, seed=3)
    assert len(readings) == n and ps.size == n and qs.size == n  # one reading per period, on every output
    first = next(i for i, r in enumerate(readings) if not math.isnan(r["snr_db"]))
    assert first < ACQ_PERIODS
    after = readings[first:]
    assert all(not math.isnan(r["snr_db"]) for r in after), "lock lost"
    assert np.all(np.abs(col(after, "cfo_hz") - cfo_hz) < 50.0)
    # the code phase drifts by -ppm * 1e-6 * L samples per period (channel_model's epsilon > 1 compresses time).
    # Timing CRB at post-correlation SNR 36..46 dB (Ec/N0 0..10 dB, 4095 chips): 0.03..0.1 sample per reading,
    # so the fitted drift over ~35 periods is good to ~0.01 sample/period and no reading strays 0.5 sample.
    d = np.unwrap(col(after, "delay_samples") * 2 * np.pi / L) * L / (2 * np.pi)
    k = np.arange(d.size)
    slope, icpt = np.polyfit(k, d, 1)
    assert abs(slope + ppm * 1e-6 * L) < 0.02, slope
    assert np.max(np.abs(d - (slope * k + icpt))) < 0.5
    assert np.all(np.abs(col(after, "snr_db") - snr_db) < 1.0)


def test_weak_pilot_held_where_aerpaw_quality_is_noise():
    """At Ec/N0 = -20 dB AERPAW's quality (about 50 dB) is within one standard deviation of its value on pure
    noise (43 +- 6.6 dB); the sounder still finds the pilot, its carrier and its power."""
    readings, _, _, _ = sound(ACQ_PERIODS + 20, snr_db=-20.0, cfo_hz=-3100.0, skip=5000, seed=11)
    first = next(i for i, r in enumerate(readings) if not math.isnan(r["snr_db"]))
    after = readings[first:]
    det = [r for r in after if not math.isnan(r["snr_db"])]
    assert len(det) >= 0.9 * len(after)
    assert np.median(col(after, "quality_db")) < 43.3 + 6.6 + 3
    assert np.all(np.abs(col(det, "cfo_hz") + 3100.0) < 50.0)
    # post-correlation SNR 16 dB: Ec/N0 good to ~0.6 dB per reading, with a small upward selection bias
    assert abs(np.mean(col(det, "snr_db")) + 20.0) < 1.5


def aerpaw_quality_on_noise(n=3000, seed=0):
    s = AFAR_PILOT.symbols
    S = np.conj(np.fft.fft(s))
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, s.size)) + 1j * rng.standard_normal((n, s.size))
    c = np.fft.ifft(np.fft.fft(z, axis=1) * S, axis=1)
    k = np.argmax(np.abs(c), axis=1)
    q = []
    for i in range(n):
        cr = np.roll(c[i], 2 - k[i])
        q.append(20 * np.log10(abs(cr[1] + cr[2] + cr[3])) - 20 * np.log10(abs(cr[2000:3000].mean())))
    return np.array(q)


def test_quality_clean_and_on_noise():
    clean, _, _, _ = sound(4, noise_voltage=0.0)
    # (the first period holds the pulse shaper's start-up transient: not a clean periodic pilot)
    assert np.allclose(col(clean[1:], "quality_db"), 20 * math.log10(4093), atol=0.02)
    strong, _, _, _ = sound(ACQ_PERIODS, snr_db=30.0, cfo_hz=700.0)
    q = col(strong[1:], "quality_db")
    # at 30 dB the off-peak mean (-1 per chip) carries noise of relative std ~0.056: +-0.5 dB per reading
    assert abs(np.mean(q) - 72.24) < 0.3 and np.all(np.abs(q - 72.24) < 1.0)

    n = 150
    tb = gr.top_block()
    snd = afar_blocks.pn_sounder()
    dbg = blocks.message_debug()
    tb.connect(analog.fastnoise_source_c(analog.GR_GAUSSIAN, 0.3, 7, 8192), blocks.head(gr.sizeof_gr_complex, n * L),
               snd)
    tb.connect((snd, 0), blocks.null_sink(gr.sizeof_float))
    tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
    tb.msg_connect(snd, "meas", dbg, "store")
    tb.run()
    r = [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())]
    assert len(r) == n
    q = col(r, "quality_db")
    ref = aerpaw_quality_on_noise()
    # mean of 150 readings: std 6.6/sqrt(150) = 0.54 dB; +-2 dB is a 3.7-sigma band
    assert abs(q.mean() - ref.mean()) < 2.0, (q.mean(), ref.mean())
    assert 0.6 * ref.std() < q.std() < 1.5 * ref.std()
    assert 40 < ref.mean() < 47  # "~44 +- 8" (DESIGN.md)
    # nothing calibrated is made up from noise (a false lock is ~1e-4 per period)
    assert sum(not math.isnan(x["snr_db"]) for x in r) <= 1


def _run_vector(x, tags=(), **kw):
    tb = gr.top_block()
    src = blocks.vector_source_c(x.astype(np.complex64), False, 1, list(tags))
    snd = afar_blocks.pn_sounder(**kw)
    ps, qs = blocks.vector_sink_f(), blocks.vector_sink_f()
    dbg = blocks.message_debug()
    tb.connect(src, snd)
    tb.connect((snd, 0), ps)
    tb.connect((snd, 1), qs)
    tb.msg_connect(snd, "meas", dbg, "store")
    tb.run()
    return [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())], np.array(ps.data()), snd


def _noisy_pilot(n_periods, snr_db=10.0, cfo_hz=800.0, seed=2, start=0):
    """The pilot (from sample ``start`` of the stream) at carrier ``cfo_hz`` in white noise at Ec/N0 snr_db."""
    rng = np.random.default_rng(seed)
    n = n_periods * L
    x = AFAR_PILOT.stream(n, start).astype(np.complex128) * np.exp(2j * np.pi * cfo_hz / FS * np.arange(n))
    nv = math.sqrt(pilot_power() * SPS / 10 ** (snr_db / 10))
    return x + nv * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / math.sqrt(2)


def _rx_time_tag(offset, secs, frac):
    return gr.tag_utils.python_to_tag((offset, pmt.intern("rx_time"),
                                       pmt.make_tuple(pmt.from_uint64(secs), pmt.from_double(frac)),
                                       pmt.intern("test")))


def test_times_from_start_time_and_sample_count():
    r, _, _ = _run_vector(_noisy_pilot(8), start_time=1000.0)
    assert np.allclose(col(r, "t"), 1000.0 + (np.arange(8) + 0.5) * L / FS, atol=1e-9)


def test_times_from_rx_time_tags_and_a_gap():
    """UHD tags the first sample, and the first sample after an overflow; readings carry those times, the
    partial period before a gap gives no reading, and the lock survives the gap."""
    x = _noisy_pilot(20)
    drop = 30_000  # an overflow: 30000 samples lost after sample 9.5 periods
    cut = int(9.5 * L)
    y = np.concatenate([x[:cut], x[cut + drop:]])
    t0s, t0f = 1_700_000_000, 0.125
    tags = [_rx_time_tag(0, t0s, t0f), _rx_time_tag(cut, t0s, t0f + (cut + drop) / FS)]
    r, ps, snd = _run_vector(y, tags)
    t = col(r, "t")
    before = t < t0s + t0f + cut / FS
    assert np.allclose(t[before] - t0s, t0f + (np.arange(9) + 0.5) * L / FS, atol=1e-6)
    after = t[~before] - t0s
    k = np.arange(after.size)
    assert np.allclose(after, t0f + (cut + drop) / FS + (k + 0.5) * L / FS, atol=1e-6)
    assert snd.dropped_periods() == 1  # the half period before the gap
    assert len(r) == 9 + (y.size - cut) // L
    # the code phase prediction moved with the gap: no re-acquisition needed
    assert all(not math.isnan(v) for v in col(r, "snr_db")[1:])


def test_nan_samples_are_counted_and_dropped():
    x = _noisy_pilot(10, snr_db=15.0)
    x[3 * L + 100: 3 * L + 110] = np.nan  # a few: the period still gives a good reading
    x[3 * L + 5000] = np.inf
    x[6 * L: 6 * L + 5000] = np.nan + 1j * np.nan  # many: no reading from that period
    r, ps, snd = _run_vector(x)
    assert snd.bad_samples() == 10 + 1 + 5000
    assert snd.dropped_periods() == 1
    assert len(r) == 9 and ps.size == 10 and np.isnan(ps[6]) and np.all(np.isfinite(np.delete(ps, 6)))
    t = col(r, "t")
    assert not np.any(np.abs(t - 6.5 * L / FS) < 1e-3)  # no reading for the garbage period
    good = [v for v in r if not math.isnan(v["snr_db"])]
    for key in ("power_db", "quality_db", "snr_db", "rss_dbfs", "cfo_hz", "delay_samples"):
        assert np.all(np.isfinite(col(good, key)))
    # the reading of the period with 11 bad samples matches its neighbours (energy loss corrected)
    p = {round(v["t"] / (L / FS) - 0.5): v for v in r}
    assert abs(p[3]["power_db"] - p[2]["power_db"]) < 0.2
    assert abs(p[3]["snr_db"] - 15.0) < 1.0


def test_core_refuses_bad_parameters():
    with pytest.raises(ValueError, match="window must hold"):
        PnSounder().process_period(np.zeros(100, np.complex64), 0.0)
    with pytest.raises(ValueError, match="max_cfo_hz"):
        PnSounder(max_cfo_hz=1e6)
    with pytest.raises(TypeError):
        PnSounder("not a spec")


# ---------------------------------------------------------------- the regimes (core only: numpy signals, fast)
def _first_fix(snd, x, cfo_hz, tol_hz=50.0):
    """Windows of x through the core: index of the first calibrated reading, and the number of calibrated
    readings with a wrong carrier (false locks)."""
    first, wrong = None, 0
    for k in range(x.size // L):
        r = snd.process_period(x[k * L:(k + 1) * L], k)
        if r is not None and not math.isnan(r["cfo_hz"]):
            if abs(r["cfo_hz"] - cfo_hz) > tol_hz:
                wrong += 1
            elif first is None:
                first = k
    return first, wrong


def _noise_windows(snd, n, seed, sigma=0.3):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        x = (sigma * (rng.standard_normal(L) + 1j * rng.standard_normal(L))).astype(np.complex64)
        out.append(snd.process_period(x, k))
    return out


def test_noise_rarely_locks_and_is_cheap():
    """Pure noise, 300 windows (the start-up search, then the steady one). A false lock is ~1e-3 per window
    (measured by bench_sounder.py --mc: 2 in 2000), each giving a reading or two: at most 2 calibrated readings
    (P ~ 4 % at that rate; at a 10x worse one, 3 false locks expected, it fails most times). The costly full
    verification runs on few windows: a pending candidate must first pass 8 dB on its own 45 cells
    (P ~ 45 exp(-6.3) = 8 % of windows at most) and the best cell is refined at once only above 12 dB (P ~ 1.3e5 exp(-15.8) = 2 % per steady window,
    17 % per start-up window): ~10 % expected, 20 % is a 4-sigma bound for 300 windows."""
    snd = PnSounder()
    r = _noise_windows(snd, 300, seed=5)
    assert all(x is not None for x in r)
    assert snd.detections == sum(not math.isnan(x["snr_db"]) for x in r) <= 2
    assert snd.acq_steps <= 0.20 * len(r), snd.acq_steps


@pytest.mark.parametrize("after_noise", [False, True])
def test_acquires_at_minus_21_db(after_noise):
    """Ec/N0 = -21 dB: post-correlation SNR 15.1 dB over the 4095 chips, less the grid losses (half a bin of
    carrier: up to 3.9 dB, a quarter chip of lag: up to 1.4 dB) against the 10.5 dB candidate threshold. Over
    20 random pilots (carrier in the first sub-range, random code phase and fractional bin), present from the
    start (the start-up search) or after the start-up search has given way to the steady one: measured 19 or 20
    of 20 found within 2 windows (before the steady search existed: 18 of 20); >= 16 of 20 demanded, and no
    reading with a wrong carrier."""
    found = 0
    for trial in range(20):
        rng = np.random.default_rng(100 + trial)
        cfo = float(rng.uniform(-200.0, 200.0))
        snd = PnSounder()
        if after_noise:
            _noise_windows(snd, snd.acq_start_windows, seed=300 + trial, sigma=math.sqrt(pilot_power() * SPS / 2))
        x = _noisy_pilot(4, snr_db=-21.0, cfo_hz=cfo, seed=200 + trial, start=int(rng.integers(0, L)))
        first, wrong = _first_fix(snd, x, cfo)
        assert wrong == 0
        found += first is not None and first <= 2
    assert found >= 16, found


def test_acquisition_latency_bounded_by_the_sweep():
    """The pilot appears at the far end of the carrier range (+11.9 kHz, Ec/N0 0 dB) once the start-up search
    is over: it is found by the time the steady sweep gets there, within acq_sweep_periods + 1 windows, and not
    by luck long before (its sub-range comes last but one; a strong pilot is chased from the edge of a
    neighbouring sub-range, a few windows early at most)."""
    snd = PnSounder()
    _noise_windows(snd, snd.acq_start_windows, seed=9, sigma=math.sqrt(pilot_power() * SPS / 2))
    n = snd.acq_sweep_periods + 2
    first, wrong = _first_fix(snd, _noisy_pilot(n, snr_db=0.0, cfo_hz=11900.0, seed=9, start=777), 11900.0)
    assert wrong == 0 and first is not None
    assert snd.acq_sweep_periods - 8 <= first <= snd.acq_sweep_periods + 1, first


def test_reacquisition_near_the_known_offset_is_fast():
    """Locked at 7 kHz, the pilot vanishes for 20 windows (lock lost after max_misses), then returns: the
    search starts at the last known carrier, so it is back within 2 windows, not a sweep later."""
    cfo = 7000.0
    snd = PnSounder()
    first, _ = _first_fix(snd, _noisy_pilot(8, snr_db=0.0, cfo_hz=cfo, seed=4), cfo)
    assert first is not None and snd.locked
    _noise_windows(snd, 20, seed=6, sigma=math.sqrt(pilot_power() * SPS / 2))
    assert not snd.locked
    again, wrong = _first_fix(snd, _noisy_pilot(6, snr_db=-10.0, cfo_hz=cfo, seed=8, start=12345), cfo)
    assert wrong == 0 and again is not None and again <= 2, again

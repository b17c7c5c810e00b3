#!/usr/bin/env python3
"""PN sounder throughput, latency and robustness per regime, side by side with a reference chain built from GNU
Radio's native blocks the way AERPAW's receiver was.

    .venv/bin/python bench/bench_sounder.py [--out out/bench] [--periods 100] [--cpu N] [--mc] [--quick]

The whole process is pinned to one core (sched_setaffinity; GNU Radio's threads inherit it), so every chain
runs on one core. Inputs: the AFAR pilot (2 Msps) through channels.channel_model, held in memory and played by
a vector source, one signal per regime:

    start-up search     white noise, the first windows after a reset (the sweep's windows alternating with the
                        strong-pilot scan's)
    noise               pilot absent (white noise): the steady search, every window after the start-up ones
    acquisition -21 dB  noise through the start-up search, then the pilot at Ec/N0 -21 dB (the acquisition
                        limit), carrier -11.9 kHz (searched last but one): the windows before the lock
    ... from the start  the same pilot from the first window (the start-up search; 12 windows, its acquisition
                        latency from the same pilot over SWEEP + 4 windows)
    locked -25 dB       6 windows at 0 dB to lock, then -25 dB (held, not acquirable): the locked windows
    locked -10/+10/+30 dB   carrier 1 kHz, 2 ppm
    cfo +-11.9 kHz      10 dB, 2 ppm (acquired by the start-up's strong-pilot scan)
    20 ppm              10 dB, 5 kHz, 20 ppm sample clock offset

1. Throughput per regime (Msps), each the best of 3 runs (the machine is shared), as thread CPU time of the
   working thread AND wall time:
   - ours, core: core.sounder.PnSounder, window by window; each window's time (time.thread_time and
     time.perf_counter, best of the 3 runs per window) is counted in the regime its state says (locked or
     searching), so a "locked" figure holds only locked windows and "acquisition" only searching ones;
   - ours, flowgraph: vector source -> afar_blocks.pn_sounder -> null sinks, the whole regime signal
     (acquisition included), process CPU time (all threads: they share the one core) and wall time; for the
     start-up regimes (a few windows) the signal is played 8 times in one run, the block's core reset at the
     start of each play (RestartingSounder), so that the flowgraph's own start and stop do not dominate; the
     reference gets the same 8 plays;
   - reference: vector source -> digital.fll_band_edge_cc (16 sps, 0.99, 45 taps) -> RRC fir_filter_ccf (unit
     gain, 161 taps) -> keep_one_in_n(16) -> digital.costas_loop_cc (order 2) -> stream_to_vector(4095) ->
     fft_vcc -> multiply_const_vcc(conj FFT of the chips) -> fft_vcc (inverse) -> complex_to_mag_squared ->
     argmax_fs -> null sinks, on the same signal, the same two clocks.
   Ratios ours / reference are per regime, CPU time over CPU time, same run. x real time = Msps / 2.
2. What dominates the core's profile per regime (cProfile, own time, the top three).
3. Latency per regime, from the last sample of a PN period entering pn_sounder to its meas message leaving it,
   in a real flowgraph at the real rate: vector source -> throttle (2 Msps, at most 2040 samples per call, as
   UHD hands over packets) -> probe -> pn_sounder -> meas -> stamp. The probe is a pass-through block that
   notes (stream offset, time.perf_counter()) just before it hands each chunk on; the stamp block notes
   perf_counter when each meas message arrives. A meas message's t gives its window, the window's last sample
   the chunk that carried it: latency = arrival - hand-over of that chunk. p50 / p99 per regime.
4. Acquisition latency per regime: windows from the pilot onset to the first calibrated reading (carrier within
   50 Hz), from the core runs.
5. (--mc) Monte Carlo: pure-noise windows (calibrated readings are false locks) and -21 dB pilots (share
   acquired within the first sweep).
6. Robustness: both chains on the same signals (60 periods each) over carrier offset, clock offset and Ec/N0.
   A period "reads the pilot" when its power_db is as close to the clean pilot's as a perfectly locked
   receiver's would be (1 dB, or 3 sigma of AERPAW's power estimator at that Ec/N0: it sums three noisy lags);
   both chains use a unit-gain RRC, so the clean value is the same, 20 log10(4093 * 0.6) = 67.8 dB. The table
   gives the share of such periods after the first 20 (so that the reference's loops have settled) and the lock
   time (the first period of 10 good ones in a row). Below -15 dB this power test stops telling a locked reading
   from a noise peak (tests/test_sounder.py shows ours locked at -20 dB by its detection and carrier instead).
   The reference's loops are tuned for it (FLL 2pi/8000, Costas 2pi/400, best found at 10 dB); with GNU
   Radio's example bandwidths (2pi/100) it fails even at 10 dB, shown as a row too. Ours has nothing to tune.
   Signals with a carrier past +-2 kHz need a sweep to acquire: their first 40 periods are skipped here.

Writes out/bench/sounder.json.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import math
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))

import pmt  # noqa: E402
from gnuradio import analog, blocks, channels, digital, fft as grfft, filter as grfilter, gr  # noqa: E402

import afar_blocks  # noqa: E402
from afar_blocks.core import fftplan  # noqa: E402
from afar_blocks.core.sounder import PnSounder  # noqa: E402
from afar_blocks.core.waveform import AFAR_PILOT  # noqa: E402

P = AFAR_PILOT
L, N, FS, SPS = P.period_samples, P.chips, P.samp_rate, P.samples_per_chip
CLEAN_POWER_DB = 20 * math.log10(4093 * P.amplitude)
TUNED = (2 * math.pi / 8000, 2 * math.pi / 400)
EXAMPLE = (2 * math.pi / 100, 2 * math.pi / 100)
SWEEP = PnSounder().acq_sweep_periods
START = PnSounder().acq_start_windows
LONGER = {}  # regime -> a longer signal of the same pilot, for the acquisition latency when the regime's is short
REPEAT = 8  # plays of a start-up regime's signal in one flowgraph run (see RestartingSounder)


def make_signal(n_periods, snr_db=10.0, cfo_hz=1000.0, ppm=0.0, seed=1, delay=3):
    """The pilot through channels.channel_model at this Ec/N0; snr_db=None: white noise only."""
    tb = gr.top_block()
    snk = blocks.vector_sink_c()
    head = blocks.head(gr.sizeof_gr_complex, n_periods * L)
    if snr_db is None:
        tb.connect(analog.fastnoise_source_c(analog.GR_GAUSSIAN, 0.3, seed, 8192), head, snk)
    else:
        nv = math.sqrt(float(np.mean(np.abs(P.period) ** 2)) * SPS / 10 ** (snr_db / 10))
        src = afar_blocks.pn_source()  # a Python block: keep a reference while the flowgraph runs
        tb.connect(src, blocks.skiphead(gr.sizeof_gr_complex, delay),
                   channels.channel_model(nv, cfo_hz / FS, 1.0 + ppm * 1e-6, [1.0], seed), head, snk)
    tb.run()
    return np.array(snk.data(), np.complex64)


def _timed_run(tb):
    w0, c0 = time.perf_counter(), time.process_time()
    tb.run()
    return time.perf_counter() - w0, time.process_time() - c0


class RestartingSounder(PnSounder):
    """The core, reset every ``every`` windows: a flowgraph that plays a start-up regime's signal several times
    over, each time from a fresh start (so that its figure is the start-up windows', not the flowgraph's own
    start and stop, which a signal of 6 windows would be dominated by)."""

    def __init__(self, every):
        super().__init__()
        self.every, self._n = int(every), 0

    def process_period(self, x, t):
        if self._n == self.every:
            self.reset()
            self._n = 0
        self._n += 1
        return super().process_period(x, t)


def ours_flowgraph(x, collect=False, restart_every=None):
    """(wall s, process CPU s) of vector source -> pn_sounder -> null sinks; with collect also the power stream
    and the meas messages. restart_every: the block's core is reset every that many windows."""
    tb = gr.top_block()
    snd = afar_blocks.pn_sounder()
    if restart_every:
        snd.sounder = RestartingSounder(restart_every)
    tb.connect(blocks.vector_source_c(x, False), snd)
    ps = blocks.vector_sink_f() if collect else blocks.null_sink(gr.sizeof_float)
    tb.connect((snd, 0), ps)
    tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
    dbg = blocks.message_debug()
    tb.msg_connect(snd, "meas", dbg, "store")
    dt = _timed_run(tb)
    if not collect:
        return dt
    from afar_blocks.pmtutil import from_pmt
    meas = [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())]
    return dt, np.array(ps.data()), meas


def reference_flowgraph(x, loops=TUNED, collect=False):
    """AERPAW's receiver: band-edge FLL, RRC, keep 1 in 16, Costas, FFT matched filter, peak search."""
    tb = gr.top_block()
    src = blocks.vector_source_c(x, False)
    fll = digital.fll_band_edge_cc(SPS, P.rolloff, 45, loops[0])
    rrc = grfilter.fir_filter_ccf(1, grfilter.firdes.root_raised_cosine(1.0, FS, FS / SPS, P.rolloff, P.ntaps))
    keep = blocks.keep_one_in_n(gr.sizeof_gr_complex, SPS)
    costas = digital.costas_loop_cc(loops[1], 2, False)
    s2v = blocks.stream_to_vector(gr.sizeof_gr_complex, N)
    f1 = grfft.fft_vcc(N, True, [], False, 1)
    mul = blocks.multiply_const_vcc((np.conj(np.fft.fft(P.symbols)) / N).astype(np.complex64).tolist())
    f2 = grfft.fft_vcc(N, False, [], False, 1)
    tb.connect(src, fll, rrc, keep, costas, s2v, f1, mul, f2)
    mag = blocks.complex_to_mag_squared(N)
    am = blocks.argmax_fs(N)
    tb.connect(f2, mag, am)
    tb.connect((am, 0), blocks.null_sink(gr.sizeof_short))
    tb.connect((am, 1), blocks.null_sink(gr.sizeof_short))
    vs = None
    if collect:
        vs = blocks.vector_sink_c(N)
        tb.connect(f2, vs)
    dt = _timed_run(tb)
    if not collect:
        return dt
    c = np.array(vs.data()).reshape(-1, N)
    power = []
    for v in c:  # AERPAW's readings from each correlation vector (30 per second: not worth timing)
        k = int(np.argmax(np.abs(v)))
        r = np.roll(v, 2 - k)
        power.append(20 * math.log10(abs(r[1] + r[2] + r[3])))
    return dt, np.array(power)


def best_of(fn, n=3):
    """Best (wall, cpu) over n runs, each clock on its own."""
    runs = [fn() for _ in range(n)]
    return min(r[0] for r in runs), min(r[1] for r in runs)
def power_tolerance_db(ecn0_db):
    """How far AERPAW's power reading strays on its own for a perfectly locked receiver: the three summed lags
    carry noise of variance 3 N sigma^2 on an amplitude (N - 2) A, with Ec/N0 = A^2 / sigma^2 per chip; 3 sigma
    of that in dB, and never less than 1 dB."""
    rel = math.sqrt(3 * N / (2 * (N - 2) ** 2 * 10 ** (ecn0_db / 10)))
    return max(1.0, 3 * 8.686 * rel)


def reads_pilot(power, ecn0_db):
    return np.abs(np.asarray(power) - CLEAN_POWER_DB) < power_tolerance_db(ecn0_db)


def first_good(ok, run=10):
    """Lock time: the first period that starts ``run`` good readings in a row (len if never)."""
    ok = np.asarray(ok, bool)
    for k in range(ok.size - run + 1):
        if ok[k:k + run].all():
            return k
    return int(ok.size)




# ---------------------------------------------------------------- regimes
def regime_signals(n):
    """name -> (signal, true carrier or None, the core state whose windows count: 'start', 'search' or
    'locked'). The steady-search regimes begin with START windows of noise (the start-up search), not counted."""
    pre = make_signal(6, snr_db=0.0, cfo_hz=1000.0, seed=21)  # locked by the start-up's strong-pilot scan
    noise = make_signal(n + START, snr_db=None, seed=3)
    acq = make_signal(SWEEP + 4, snr_db=-21.0, cfo_hz=-11900.0, ppm=2.0, seed=5, delay=777)
    LONGER["acquisition -21 dB from the start"] = acq  # the pilot present from the start, until found
    return {  # name: (signal, carrier, state counted, pilot onset window)
        "start-up search": (noise[:START * L], None, "start", None),
        "noise": (noise, None, "search", None),
        "acquisition -21 dB": (np.concatenate([make_signal(START, snr_db=None, seed=4), acq]), -11900.0, "search",
                               START),
        "acquisition -21 dB from the start": (acq[:12 * L], -11900.0, "start", 0),
        "locked -25 dB": (np.concatenate([pre, make_signal(n, snr_db=-25.0, cfo_hz=1000.0, seed=22)]), 1000.0,
                          "locked", 0),
        "locked -10 dB": (make_signal(n, snr_db=-10.0, cfo_hz=1000.0, ppm=2.0, seed=6), 1000.0, "locked", 0),
        "locked +10 dB": (make_signal(n, snr_db=10.0, cfo_hz=1000.0, ppm=2.0, seed=7), 1000.0, "locked", 0),
        "locked +30 dB": (make_signal(n, snr_db=30.0, cfo_hz=1000.0, ppm=2.0, seed=8), 1000.0, "locked", 0),
        "cfo +11.9 kHz": (make_signal(n, snr_db=10.0, cfo_hz=11900.0, ppm=2.0, seed=9), 11900.0, "locked", 0),
        "cfo -11.9 kHz": (make_signal(n, snr_db=10.0, cfo_hz=-11900.0, ppm=2.0, seed=10), -11900.0, "locked", 0),
        "20 ppm": (make_signal(n, snr_db=10.0, cfo_hz=5000.0, ppm=20.0, seed=11), 5000.0, "locked", 0),
    }


def core_windows(x, cfo_true, runs=3):
    """Per window: best thread-CPU and wall seconds over the runs, the state before it ('locked', 'start': the
    start-up search after a reset, 'search': the steady search), and the first calibrated reading with the right
    carrier (acquisition latency, windows)."""
    nw = x.size // L
    cpu = np.full(nw, np.inf)
    wall = np.full(nw, np.inf)
    state = np.empty(nw, object)
    first = None
    for _ in range(runs):
        s = PnSounder()
        for k in range(nw):
            w = x[k * L:(k + 1) * L]
            state[k] = "locked" if s.locked else "start" if s.searching_fast else "search"
            w0, c0 = time.perf_counter(), time.thread_time()
            r = s.process_period(w, k)
            c1, w1 = time.thread_time(), time.perf_counter()
            cpu[k] = min(cpu[k], c1 - c0)
            wall[k] = min(wall[k], w1 - w0)
            if first is None and cfo_true is not None and r is not None and abs(r["cfo_hz"] - cfo_true) < 50.0:
                first = k
    return cpu, wall, state, first


def core_profile(x, mask):
    """Top three own-time functions of the core over the windows in mask (the same sequence of states as in
    core_windows: the core is deterministic)."""
    s = PnSounder()
    pr = cProfile.Profile(time.thread_time)  # CPU time of this thread (wall time would count the neighbours)
    for k in range(x.size // L):
        if mask[k]:
            pr.enable()
        s.process_period(x[k * L:(k + 1) * L], k)
        pr.disable()
    st = pstats.Stats(pr)
    total = sum(v[2] for v in st.stats.values()) or 1.0
    rows = sorted(((v[2], f"{Path(k[0]).name}:{k[2]}") for k, v in st.stats.items()), reverse=True)[:3]
    return [{"function": _pretty(n), "share": round(t / total, 3)} for t, n in rows]


def _pretty(name):
    """A readable name for a cProfile entry."""
    if "pocketfft" in name:
        return "FFTs (pocketfft)"
    if "'execute' of 'pyfftw" in name:
        return "FFTs (FFTW)"
    if name.startswith("~:<method '"):
        return "numpy " + name.split("'")[1] + (" (ufunc)" if "ufunc" in name else "")
    return name.replace("~:<built-in method ", "").rstrip(">").replace("sounder.py:", "")


class LatencyProbe(gr.sync_block):
    """Pass-through that notes (stream offset after the chunk, perf_counter) just before handing each chunk on."""

    def __init__(self):
        gr.sync_block.__init__(self, name="afar_latency_probe", in_sig=[np.complex64], out_sig=[np.complex64])
        self.ends, self.times = [], []

    def work(self, input_items, output_items):
        n = len(input_items[0])
        output_items[0][:n] = input_items[0]
        self.ends.append(self.nitems_written(0) + n)
        self.times.append(time.perf_counter())
        return n


class MeasStamp(gr.basic_block):
    """Notes perf_counter and t of each meas message as it arrives."""

    def __init__(self):
        gr.basic_block.__init__(self, name="afar_meas_stamp", in_sig=[], out_sig=[])
        self.got = []
        self.message_port_register_in(pmt.intern("in"))
        self.set_msg_handler(pmt.intern("in"), self.handle)

    def handle(self, msg):
        self.got.append((time.perf_counter(), pmt.to_double(pmt.dict_ref(msg, pmt.intern("t"), pmt.from_double(-1)))))


def latency(x, restart_every=None):
    """Latency (s) of each meas message at the real rate (see the module documentation)."""
    tb = gr.top_block()
    src = blocks.vector_source_c(x, False)
    thr = blocks.throttle(gr.sizeof_gr_complex, FS, True)
    thr.set_max_noutput_items(2040)
    probe, stamp = LatencyProbe(), MeasStamp()
    snd = afar_blocks.pn_sounder()
    if restart_every:
        snd.sounder = RestartingSounder(restart_every)
    tb.connect(src, thr, probe, snd)
    tb.connect((snd, 0), blocks.null_sink(gr.sizeof_float))
    tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
    tb.msg_connect(snd, "meas", stamp, "in")
    tb.run()
    time.sleep(0.05)  # the last messages
    ends, times = np.array(probe.ends), np.array(probe.times)
    lat = []
    for arrival, t in stamp.got:
        k = int(round((t * FS - L / 2) / L))  # t = (k L + L/2) / fs (start_time 0, no rx_time tags)
        last = (k + 1) * L - 1
        j = int(np.searchsorted(ends, last, side="right"))  # first chunk whose end is past the last sample
        if j < ends.size:
            lat.append(arrival - times[j])
    return np.array(lat)


def monte_carlo(n_noise, trials):
    rng = np.random.default_rng(77)
    s = PnSounder()
    false = 0
    for k in range(n_noise):
        r = s.process_period((0.3 * (rng.standard_normal(L) + 1j * rng.standard_normal(L))).astype(np.complex64), k)
        false += r is not None and not math.isnan(r["snr_db"])
    nv = math.sqrt(float(np.mean(np.abs(P.period) ** 2)) * SPS / 10 ** (-21.0 / 10))
    found = 0
    n = np.arange(3 * L)
    for t in range(trials):
        cfo = float(rng.uniform(-200.0, 200.0))
        x = P.period[(n + int(rng.integers(0, L))) % L] * np.exp(2j * np.pi * cfo / FS * n + 1j * rng.uniform(0, 6.3))
        x = (x + nv * (rng.standard_normal(x.size) + 1j * rng.standard_normal(x.size)) / math.sqrt(2)).astype(np.complex64)
        s = PnSounder()
        ok = False
        for k in range(3):
            r = s.process_period(x[k * L:(k + 1) * L], k)
            ok = ok or (r is not None and abs(r["cfo_hz"] - cfo) < 50.0)
        found += ok
    # a zero count of false locks: the 95 % upper bound of the rate is 3 / n (the "rule of three")
    return {"noise_windows": n_noise, "false_locks": false,
            "false_lock_rate_95pct_upper": (3.0 if false == 0 else false + 2 * math.sqrt(false)) / n_noise,
            "acq_minus21db_trials": trials, "acq_minus21db_found_in_first_sweep": found}


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else math.nan


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "bench"))
    ap.add_argument("--periods", type=int, default=100, help="periods per regime signal")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last one allowed)")
    ap.add_argument("--mc", action="store_true", help="also the Monte Carlo (false locks on noise, -21 dB acquisition)")
    ap.add_argument("--mc-noise", type=int, default=3000, help="noise windows for --mc")
    ap.add_argument("--quick", action="store_true", help="30 periods, no robustness table (a smoke run)")
    args = ap.parse_args(argv)
    if args.quick:
        args.periods = 30
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    gr.logging().set_default_level(gr.log_levels.err)  # stream_to_vector(4095)'s buffer alignment notes
    print(f"bench_sounder: pinned to core {cpu}; GNU Radio {gr.version()}; load {os.getloadavg()[0]:.1f}; "
          f"a cold sweep of +-12 kHz takes {SWEEP} windows; FFTs: {fftplan.BACKEND}")

    # ---------------------------------------------------------------- throughput, profile, latency per regime
    sigs = regime_signals(args.periods)
    msps = lambda n, dt: n / dt / 1e6 if dt > 0 else math.inf  # noqa: E731
    rows = []
    print("\nPer regime, one core; Msps as thread/process CPU time (wall time in brackets); ratio = CPU over CPU:")
    print(f"  {'regime':20} {'core':>13} {'flowgraph':>13} {'reference':>13} {'core/ref':>8} {'fg/ref':>6} "
          f"{'x RT':>5} {'lat p50/p99 ms':>14} {'acq':>4}  profile")
    for name, (x, cfo, state, onset) in sigs.items():
        c_cpu, c_wall, states, first = core_windows(x, cfo)
        if first is None and name in LONGER:  # its acquisition latency, from the same pilot for longer (core)
            first = core_windows(LONGER[name], cfo, runs=1)[3]
        mask = states == state
        if cfo is not None and state != "locked":
            mask &= np.arange(mask.size) < (first if first is not None else mask.size)
        ns = int(mask.sum()) * L
        if state == "start":  # a few windows: the signal played REPEAT times, ours from a fresh start each time
            nw = x.size // L
            xf = np.tile(x, REPEAT)
            fg = best_of(lambda: ours_flowgraph(xf, restart_every=nw))
            ref = best_of(lambda: reference_flowgraph(xf))
        else:
            xf = x
            fg = best_of(lambda: ours_flowgraph(x))
            ref = best_of(lambda: reference_flowgraph(x))
        lat = latency(xf[: min(xf.size // L, 60) * L], restart_every=x.size // L if state == "start" else None)
        prof = core_profile(x, mask)
        row = {"regime": name, "windows": int(x.size // L), "windows_counted": int(mask.sum()),
               "core_msps_cpu": msps(ns, c_cpu[mask].sum()), "core_msps_wall": msps(ns, c_wall[mask].sum()),
               "core_ms_per_window_p99_cpu": 1e3 * pct(c_cpu[mask], 99),
               "flowgraph_msps_cpu": msps(xf.size, fg[1]), "flowgraph_msps_wall": msps(xf.size, fg[0]),
               "reference_msps_cpu": msps(xf.size, ref[1]), "reference_msps_wall": msps(xf.size, ref[0]),
               "latency_ms_p50": 1e3 * pct(lat, 50), "latency_ms_p99": 1e3 * pct(lat, 99),
               "latency_messages": int(lat.size),
               "acquisition_windows": None if first is None or onset is None else first - onset, "profile": prof}
        row["ratio_core_over_reference"] = row["core_msps_cpu"] / row["reference_msps_cpu"]
        row["ratio_flowgraph_over_reference"] = row["flowgraph_msps_cpu"] / row["reference_msps_cpu"]
        row["x_real_time_core"] = row["core_msps_cpu"] / (FS / 1e6)
        row["x_real_time_flowgraph"] = row["flowgraph_msps_cpu"] / (FS / 1e6)
        rows.append(row)
        top = ", ".join(f"{p['function']} {100 * p['share']:.0f} %" for p in prof)
        print(f"  {name:20} {row['core_msps_cpu']:5.1f} ({row['core_msps_wall']:5.1f}) "
              f"{row['flowgraph_msps_cpu']:5.1f} ({row['flowgraph_msps_wall']:5.1f}) "
              f"{row['reference_msps_cpu']:5.1f} ({row['reference_msps_wall']:5.1f}) "
              f"{row['ratio_core_over_reference']:7.1f}x {row['ratio_flowgraph_over_reference']:5.1f}x "
              f"{row['x_real_time_core']:5.1f} {row['latency_ms_p50']:6.1f}/{row['latency_ms_p99']:6.1f} "
              f"{'-' if row['acquisition_windows'] is None else row['acquisition_windows']:>4}  {top}", flush=True)
    worst = min(rows, key=lambda r: r["core_msps_cpu"])
    print(f"  worst regime for the core: {worst['regime']} {worst['core_msps_cpu']:.1f} Msps CPU "
          f"({worst['x_real_time_core']:.1f}x real time, {worst['ratio_core_over_reference']:.1f}x the reference)")

    res = {"cpu": cpu, "gnuradio": gr.version(), "fft_backend": fftplan.BACKEND, "load_start": os.getloadavg(), "periods": args.periods, "sweep_windows": SWEEP,
           "regimes": rows, "clean_power_db": CLEAN_POWER_DB,
           "reference_loops": {"fll_bw": TUNED[0], "costas_bw": TUNED[1]}}

    if args.mc:
        mc = monte_carlo(args.mc_noise, 40)
        res["monte_carlo"] = mc
        print(f"\nMonte Carlo: {mc['false_locks']} false locks in {mc['noise_windows']} noise windows "
              f"(rate < {mc['false_lock_rate_95pct_upper']:.1e} at 95 %); -21 dB pilots found in the first sweep: "
              f"{mc['acq_minus21db_found_in_first_sweep']} / {mc['acq_minus21db_trials']}")

    if not args.quick:
        res["robustness"] = robustness()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sounder.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"\nwrote {out / 'sounder.json'}")
    return 0


def robustness():
    conds = [(10.0, 1000.0, 0.0), (10.0, 10000.0, 20.0), (10.0, -12000.0, -20.0), (0.0, 10000.0, 20.0),
             (-5.0, 1000.0, 0.0), (-10.0, 1000.0, 0.0), (-15.0, 5000.0, 20.0)]
    n, skip = 100, 60
    table = []
    print(f"\nReads the pilot: share of periods {skip}..{n - 1} whose power_db is within the locked-receiver tolerance of"
          "\nthe clean value (1 dB, or 3 sigma of AERPAW's power estimator at that Ec/N0), and the lock time (first of 10"
          "\ngood in a row); for ours also the share with the pilot detected (calibrated readings) and the worst carrier"
          "\nerror:")
    print(f"  {'Ec/N0':>6} {'CFO':>7} {'ppm':>5} {'tol':>4} | {'ours':>5} {'from':>4} {'detect':>6} {'cfo err':>8} | "
          f"{'ref':>5} {'from':>4} | {'ref, example loops':>18}")
    for snr, cfo, ppm in conds:
        sig = make_signal(n, snr_db=snr, cfo_hz=cfo, ppm=ppm, seed=int(abs(cfo)) % 97 + 1)
        _, pw, meas = ours_flowgraph(sig, collect=True)
        _, rp = reference_flowgraph(sig, collect=True)
        _, rp_ex = reference_flowgraph(sig, EXAMPLE, collect=True)
        ok, rok, rok_ex = reads_pilot(pw, snr), reads_pilot(rp, snr), reads_pilot(rp_ex, snr)
        cf = np.array([m["cfo_hz"] for m in meas[skip:]])
        det = np.isfinite(cf)
        cf_err = float(np.max(np.abs(cf[det] - cfo))) if det.any() else math.nan
        row = {"ecn0_db": snr, "cfo_hz": cfo, "clock_ppm": ppm, "power_tolerance_db": power_tolerance_db(snr),
               "ours_share": float(ok[skip:].mean()), "ours_first_good": first_good(ok),
               "ours_detected_share": float(det.mean()), "ours_cfo_max_err_hz": cf_err,
               "ref_share": float(rok[skip:].mean()), "ref_first_good": first_good(rok),
               "ref_example_loops_share": float(rok_ex[skip:].mean())}
        table.append(row)
        print(f"  {snr:6.0f} {cfo:7.0f} {ppm:5.0f} {row['power_tolerance_db']:4.1f} | {row['ours_share']:5.2f} "
              f"{row['ours_first_good']:4d} {row['ours_detected_share']:6.2f} {cf_err:8.2f} | {row['ref_share']:5.2f} "
              f"{row['ref_first_good']:4d} | {row['ref_example_loops_share']:18.2f}", flush=True)
    return table


if __name__ == "__main__":
    sys.exit(main())

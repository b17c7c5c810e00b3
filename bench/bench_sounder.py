#!/usr/bin/env python3
"""PN sounder throughput and robustness, side by side with a reference chain built from GNU Radio's native
blocks the way AERPAW's receiver was.

    .venv/bin/python bench/bench_sounder.py [--out out/bench] [--periods 150] [--cpu N]

The whole process is pinned to one core (sched_setaffinity; GNU Radio's threads inherit it), so both chains
run on one core. Input: the AFAR pilot (2 Msps) through channels.channel_model at Ec/N0 10 dB, 1 kHz carrier
offset, 2 ppm clock offset, held in memory and played by a vector source.

1. Throughput (Msps; best of 3 runs, the machine is shared):
   - ours: vector source -> afar_blocks.pn_sounder -> null sinks (a whole GNU Radio flowgraph), and the core
     alone (core.sounder.PnSounder on the array), locked, and on noise only (acquiring every period);
   - reference: vector source -> digital.fll_band_edge_cc (16 sps, 0.99, 45 taps) -> RRC fir_filter_ccf (unit
     gain, 161 taps) -> keep_one_in_n(16) -> digital.costas_loop_cc (order 2) -> stream_to_vector(4095) ->
     fft_vcc -> multiply_const_vcc(conj FFT of the chips) -> fft_vcc (inverse) -> complex_to_mag_squared ->
     argmax_fs (the peak search) -> null sinks.
   The ratio ours / reference is printed. cProfile says what dominates our core.
2. Robustness: both chains on the same signals (60 periods each) over carrier offset, clock offset and
   Ec/N0. A period "reads the pilot" when its power_db is as close to the clean pilot's as a perfectly locked
   receiver's would be (1 dB, or 3 sigma of AERPAW's power estimator at that Ec/N0: it sums three noisy lags);
   both chains use a unit-gain RRC, so the clean value is the same, 20 log10(4093 * 0.6) = 67.8 dB. The table
   gives the share of such periods after the first 20 (so that the reference's loops have settled) and the lock
   time (the first period of 10 good ones in a row). Below -15 dB this power test stops telling a locked reading
   from a noise peak (tests/test_sounder.py shows ours locked at -20 dB by its detection and carrier instead). The reference's loops are tuned for it (FLL 2pi/8000, Costas 2pi/400, best found at 10 dB);
   with GNU Radio's example bandwidths (2pi/100) it fails even at 10 dB, shown as a row too. Ours has nothing
   to tune.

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

from gnuradio import analog, blocks, channels, digital, fft as grfft, filter as grfilter, gr  # noqa: E402

import afar_blocks  # noqa: E402
from afar_blocks.core.sounder import PnSounder  # noqa: E402
from afar_blocks.core.waveform import AFAR_PILOT  # noqa: E402

P = AFAR_PILOT
L, N, FS, SPS = P.period_samples, P.chips, P.samp_rate, P.samples_per_chip
CLEAN_POWER_DB = 20 * math.log10(4093 * P.amplitude)
TUNED = (2 * math.pi / 8000, 2 * math.pi / 400)
EXAMPLE = (2 * math.pi / 100, 2 * math.pi / 100)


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


def ours_flowgraph(x, collect=False):
    tb = gr.top_block()
    snd = afar_blocks.pn_sounder()
    tb.connect(blocks.vector_source_c(x, False), snd)
    ps = blocks.vector_sink_f() if collect else blocks.null_sink(gr.sizeof_float)
    tb.connect((snd, 0), ps)
    tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
    dbg = blocks.message_debug()
    tb.msg_connect(snd, "meas", dbg, "store")
    t0 = time.perf_counter()
    tb.run()
    dt = time.perf_counter() - t0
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
    t0 = time.perf_counter()
    tb.run()
    dt = time.perf_counter() - t0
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
    return min(fn() for _ in range(n))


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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "bench"))
    ap.add_argument("--periods", type=int, default=150, help="periods for the throughput runs")
    ap.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the last one allowed)")
    args = ap.parse_args(argv)
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    gr.logging().set_default_level(gr.log_levels.err)  # stream_to_vector(4095)'s buffer alignment notes
    print(f"bench_sounder: pinned to core {cpu}; GNU Radio {gr.version()}")

    # ---------------------------------------------------------------- throughput
    x = make_signal(args.periods, snr_db=10.0, cfo_hz=1000.0, ppm=2.0)
    noise = make_signal(40, snr_db=None)
    msps = lambda n, dt: n / dt / 1e6  # noqa: E731
    t_ours = best_of(lambda: ours_flowgraph(x))
    t_ref = best_of(lambda: reference_flowgraph(x))

    def core_run(sig):
        s = PnSounder()
        t0 = time.perf_counter()
        s.process(sig)
        return time.perf_counter() - t0
    t_core = best_of(lambda: core_run(x))
    t_noise = best_of(lambda: core_run(noise))
    thr = {"ours_flowgraph_msps": msps(x.size, t_ours), "ours_core_msps": msps(x.size, t_core),
           "ours_core_noise_only_msps": msps(noise.size, t_noise), "reference_msps": msps(x.size, t_ref)}
    thr["ratio_ours_over_reference"] = thr["ours_flowgraph_msps"] / thr["reference_msps"]
    thr["ours_x_real_time"] = thr["ours_flowgraph_msps"] / (FS / 1e6)
    print("\nThroughput on one core, AFAR settings (2 Msps, 65520-sample periods), best of 3:")
    print(f"  ours, pn_sounder flowgraph    {thr['ours_flowgraph_msps']:7.1f} Msps  ({thr['ours_x_real_time']:.1f}x real time)")
    print(f"  ours, core alone              {thr['ours_core_msps']:7.1f} Msps")
    print(f"  ours, core, noise only        {thr['ours_core_noise_only_msps']:7.1f} Msps  (acquiring every period)")
    print(f"  reference (FLL/RRC/Costas/FFT){thr['reference_msps']:7.1f} Msps")
    print(f"  ratio ours / reference        {thr['ratio_ours_over_reference']:7.2f}x")

    # ---------------------------------------------------------------- profile
    s = PnSounder()
    pr = cProfile.Profile()
    pr.enable()
    s.process(x)
    pr.disable()
    st = pstats.Stats(pr)
    total = sum(v[2] for v in st.stats.values())
    rows = sorted(((v[2], f"{Path(k[0]).name}:{k[2]}") for k, v in st.stats.items()), reverse=True)[:8]
    prof = [{"function": name, "share": t / total} for t, name in rows]
    print("\nWhere our core spends its time (cProfile, own time):")
    for r in prof:
        print(f"  {100 * r['share']:5.1f} %  {r['function']}")

    # ---------------------------------------------------------------- robustness
    conds = [(10.0, 1000.0, 0.0), (10.0, 10000.0, 20.0), (10.0, -12000.0, -20.0), (0.0, 10000.0, 20.0),
             (-5.0, 1000.0, 0.0), (-10.0, 1000.0, 0.0), (-15.0, 5000.0, 20.0)]
    table = []
    print("\nReads the pilot: share of periods 20..59 whose power_db is within the locked-receiver tolerance of the clean"
          "\nvalue (1 dB, or 3 sigma of AERPAW's power estimator at that Ec/N0), and the lock time (first of 10 good in a row);"
          "\nfor ours also the share with the pilot detected (calibrated readings) and the worst carrier error:")
    print(f"  {'Ec/N0':>6} {'CFO':>7} {'ppm':>5} {'tol':>4} | {'ours':>5} {'from':>4} {'detect':>6} {'cfo err':>8} | "
          f"{'ref':>5} {'from':>4} | {'ref, example loops':>18}")
    for snr, cfo, ppm in conds:
        sig = make_signal(60, snr_db=snr, cfo_hz=cfo, ppm=ppm, seed=int(abs(cfo)) % 97 + 1)
        _, pw, meas = ours_flowgraph(sig, collect=True)
        _, rp = reference_flowgraph(sig, collect=True)
        _, rp_ex = reference_flowgraph(sig, EXAMPLE, collect=True)
        ok, rok, rok_ex = reads_pilot(pw, snr), reads_pilot(rp, snr), reads_pilot(rp_ex, snr)
        cf = np.array([m["cfo_hz"] for m in meas[20:]])
        det = np.isfinite(cf)
        cf_err = float(np.max(np.abs(cf[det] - cfo))) if det.any() else math.nan
        row = {"ecn0_db": snr, "cfo_hz": cfo, "clock_ppm": ppm, "power_tolerance_db": power_tolerance_db(snr),
               "ours_share": float(ok[20:].mean()), "ours_first_good": first_good(ok),
               "ours_detected_share": float(det.mean()), "ours_cfo_max_err_hz": cf_err,
               "ref_share": float(rok[20:].mean()), "ref_first_good": first_good(rok),
               "ref_example_loops_share": float(rok_ex[20:].mean())}
        table.append(row)
        print(f"  {snr:6.0f} {cfo:7.0f} {ppm:5.0f} {row['power_tolerance_db']:4.1f} | {row['ours_share']:5.2f} "
              f"{row['ours_first_good']:4d} {row['ours_detected_share']:6.2f} {cf_err:8.2f} | {row['ref_share']:5.2f} "
              f"{row['ref_first_good']:4d} | {row['ref_example_loops_share']:18.2f}")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"cpu": cpu, "gnuradio": gr.version(), "periods": args.periods, "throughput": thr, "profile": prof,
           "robustness": table, "clean_power_db": CLEAN_POWER_DB,
           "reference_loops": {"fll_bw": TUNED[0], "costas_bw": TUNED[1]}}
    (out / "sounder.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"\nwrote {out / 'sounder.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

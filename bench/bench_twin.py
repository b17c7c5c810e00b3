#!/usr/bin/env python3
"""Timings of the digital twin: a 10-minute mission's readings on the reading-level twin (target: well under
0.1 s), a new flight's channel (the shadowing fields), and the IQ-level twin's samples with and without the
real pn_sounder, against real time (the baseline: 1 s of samples per second).

    .venv/bin/python bench/bench_twin.py [--out out/bench] [--iq-seconds 5]

Writes out/bench/twin.json. Single-threaded (numpy/scipy FFTs use one worker)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))

from afar_blocks.core.field import AFAR_FIELD  # noqa: E402
from afar_blocks.sim.channel import AfarChannel  # noqa: E402
from afar_blocks.sim.twin_iq import IqTwin  # noqa: E402
from afar_blocks.sim.twin_readings import ReadingTwin  # noqa: E402

ROVER = (35.72806709, -78.69730398)


def best(fn, reps=5):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def match_table(n_periods=300, seed=11):
    """pn_sounder (GNU Radio block) on twin_source vs the reading-level twin, same channel, drone hovering
    80 m from the rover at 40 m; the link set so that the pilot arrives at the given Ec/N0 (interference
    episodes off, fast fading on). Mean +- std of each reading; NaN share for snr."""
    from gnuradio import blocks, gr
    import afar_blocks
    from afar_blocks.pmtutil import from_pmt
    quiet = {"receiver": {"interference": {"duty": 0.0}}}
    probe = AfarChannel.from_latlon(*ROVER, seed=seed, link_db=0.0, overrides=quiet)
    e0, n0 = probe.rover
    base = float(probe.ecn0_db(e0 + 80.0, n0, 40.0))
    rows = []
    print("\nEc/N0 | reading | pn_sounder on the IQ twin | reading-level twin")
    for target in (50.0, 20.0, 0.0, -14.0, -45.0):
        src = afar_blocks.twin_source(*ROVER, seed=seed, overrides=quiet, link_db=target - base, sync_telemetry=False)
        lat, lon = AFAR_FIELD.frame.to_latlon(e0 + 80.0, n0)
        st = {"lat": float(lat), "lon": float(lon), "alt_m": 40.0, "heading_deg": 0.0, "pitch_deg": 0.0,
              "roll_deg": 0.0, "vn_mps": 0.0, "ve_mps": 0.0, "vd_mps": 0.0}
        src.twin.truth = lambda t, st=st: st
        tb = gr.top_block()
        snd = afar_blocks.pn_sounder()
        dbg = blocks.message_debug()
        tb.connect(src, blocks.head(gr.sizeof_gr_complex, n_periods * 65520), snd)
        tb.connect((snd, 0), blocks.null_sink(gr.sizeof_float))
        tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
        tb.msg_connect((snd, "meas"), (dbg, "store"))
        tb.run()
        ms = [from_pmt(dbg.get_message(i)) for i in range(dbg.num_messages())][10:]
        t = np.array([m["t"] for m in ms])
        rt = ReadingTwin(src.channel, seed=99).readings(t, np.full(t.size, e0 + 80.0), np.full(t.size, n0), 40.0)
        row = {"ecn0_db": target}
        for k in ("power_db", "quality_db", "snr_db", "rss_dbfs"):
            a = np.array([m[k] for m in ms], float)
            b = rt[k]
            row[k] = {"iq": [float(np.nanmean(a)), float(np.nanstd(a)), float(np.mean(np.isnan(a)))],
                      "readings": [float(np.nanmean(b)), float(np.nanstd(b)), float(np.mean(np.isnan(b)))]}
            fa = lambda v: "NaN" if v[2] > 0.99 else f"{v[0]:7.2f} +- {v[1]:5.2f}" + (f" (NaN {v[2]:.2f})" if v[2] > 0.01 else "")
            print(f"{target:5.0f} | {k:10s} | {fa(row[k]['iq']):28s} | {fa(row[k]['readings'])}")
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "bench"))
    ap.add_argument("--iq-seconds", type=float, default=5.0)
    ap.add_argument("--match", action="store_true", help="also tabulate the reading-level twin against "
                    "pn_sounder on the IQ-level twin in five regimes (as tests/test_twin.py checks them)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {}

    ts = np.linspace(0, 600, 6001)
    e = 150 + 100 * np.cos(ts / 60)
    n = 135 + 100 * np.sin(ts / 60)
    alt = np.full(ts.size, 40.0)
    ReadingTwin(AfarChannel.from_latlon(*ROVER, seed=0)).along(ts, e, n, alt)  # warm the caches
    seeds = iter(range(1, 1000))
    t_chan = best(lambda: AfarChannel.from_latlon(*ROVER, seed=next(seeds)))
    tw = ReadingTwin(AfarChannel.from_latlon(*ROVER, seed=1))
    t_read = best(lambda: ReadingTwin(tw.channel).along(ts, e, n, alt))
    # closed loop: one call per second of flight (600 calls of 30 readings)
    def chunked():
        r = ReadingTwin(tw.channel)
        for k in range(600):
            tt = r.times(k, k + 1.0)
            r.readings(tt, np.interp(tt, ts, e), np.interp(tt, ts, n), 40.0)
    t_chunk = best(chunked, 3)
    res["reading_twin"] = {"mission_s": 600, "readings": int(tw.times(0, 600).size), "one_shot_s": t_read,
                           "chunked_1s_s": t_chunk, "new_channel_s": t_chan, "target_s": 0.1,
                           "ratio_to_target": t_read / 0.1}
    print(f"reading-level twin: a 10-min mission's {res['reading_twin']['readings']} readings in {1e3 * t_read:.1f} ms "
          f"at once, {1e3 * t_chunk:.1f} ms in 1-s chunks; a new flight's channel {1e3 * t_chan:.1f} ms "
          f"(target 100 ms per mission: x{0.1 / (t_read + t_chan):.1f} under it)")

    iq = IqTwin(*ROVER, seed=2)
    lat, lon = AFAR_FIELD.frame.to_latlon(iq.channel.rover[0] + 60, iq.channel.rover[1])
    iq.add_telemetry({"t": 0.0, "lat": float(lat), "lon": float(lon), "alt_m": 40.0, "heading_deg": 0.0,
                      "vn_mps": 0.0, "ve_mps": 5.0, "vd_mps": 0.0})
    nchunks = int(args.iq_seconds * 2e6 / 16384)
    iq.generate(16384)
    t0 = time.perf_counter()
    xs = [iq.generate(16384)[0] for _ in range(nchunks)]
    t_iq = time.perf_counter() - t0
    sim_s = nchunks * 16384 / 2e6
    res["iq_twin"] = {"sim_s": sim_s, "wall_s": t_iq, "x_real_time": sim_s / t_iq}
    print(f"IQ-level twin: {sim_s:.1f} s of samples in {t_iq:.2f} s: x{sim_s / t_iq:.1f} real time (baseline x1)")
    try:
        from afar_blocks.core.sounder import PnSounder
        x = np.concatenate(xs)
        snd = PnSounder()
        t0 = time.perf_counter()
        snd.process(x)
        t_s = time.perf_counter() - t0
        res["iq_twin"].update(sounder_wall_s=t_s, x_real_time_with_sounder=sim_s / (t_iq + t_s))
        print(f"  + pn_sounder core on the same samples: {t_s:.2f} s: twin and sounder together "
              f"x{sim_s / (t_iq + t_s):.1f} real time")
    except ImportError:
        pass
    if args.match:
        res["match"] = match_table()
    (out / "twin.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out / 'twin.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

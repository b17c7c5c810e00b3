#!/usr/bin/env python3
"""Fly the default strategy with radio-map overrides on the TUNING seeds (3000..3199 by protocol) of several
channel models and print the mean / median / p90 error at the marks: how the map's likelihood options were
chosen (README, "Honest tuning"). Seeds 1000..1099 and 5000..5099 are for reporting only; this script refuses
them.

  nice -n 19 .venv/bin/python bench/tune_map.py --seeds 3000:3020 --channels afar,free-space-clipping,two-ray \
      --map '{"a_sd": 0.5}' -o out/bench/tune/a05.json

--keep-samples keeps each flight's samples; --replay F feeds them, open loop, to maps with other options;
--replay F --misses M describes the posterior of every flight more than M m off at the first mark.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def one(seed, channel, overrides, marks, keep=False):
    import threadpoolctl
    from afar_blocks.core.mission import mark_name
    from afar_blocks.core.strategies import make_strategy
    from afar_blocks.sim.runner import draw_rover, run_mission
    rover = draw_rover(seed)
    cpu0 = time.process_time()
    with threadpoolctl.threadpool_limits(1):
        res = run_mission(make_strategy("default", {"map": overrides}), rover=rover, seed=seed,
                          mission_cfg={"marks_s": list(marks), "live_every_s": 1e9, "map_every_s": 1e9},
                          channel=None if channel == "afar" else {"model": channel})
    out = {"seed": seed, "channel": channel, "cpu_s": time.process_time() - cpu0, "rover": list(rover), "t0": res["t0"]}
    if keep:   # the samples, for the open-loop replay of map options (bench/tune_map.py --replay)
        ks = ("lat", "lon", "alt_m", "kind", "power_db", "bound_db", "accepted", "t_end")
        out["samples"] = [{k: x.get(k) for k in ks} for x in res["samples"] if x.get("accepted")]
    for m in marks:
        r = res["marks"].get(mark_name(m))
        out[f"err_{int(m)}"] = r["error_m"] if r else None
        out[f"sig_{int(m)}"] = r.get("sigma_m") if r else None
    return out


def _replayed(fl, overrides, mark):
    """The map with these options fed, open loop, the samples a kept flight had measured by ``mark``: (map,
    its estimate, those samples, the rover's ENU, the estimate's error in metres)."""
    from afar_blocks.core.field import AFAR_FIELD
    from afar_blocks.core.radio_map import make_radio_map
    f = AFAR_FIELD.frame
    te, tn = (float(v) for v in f.to_en(*fl["rover"]))
    s = [x for x in fl["samples"] if x["t_end"] - (fl["t0"] or 0.0) <= mark]
    rm = make_radio_map("default", overrides)
    rm._batch_add(s)
    est = rm.estimate()
    e, n = (float(v) for v in f.to_en(est["lat"], est["lon"]))
    return rm, est, s, (te, tn), float(np.hypot(e - te, n - tn))


def replay(flights, overrides, marks):
    """Open loop: the samples each flight measured, fed to a map with these options; error at each mark."""
    import threadpoolctl
    rows = []
    with threadpoolctl.threadpool_limits(1):
        for fl in flights:
            out = {"seed": fl["seed"], "channel": fl["channel"]}
            for m in marks:
                _, est, _, _, err = _replayed(fl, overrides, m)
                out[f"err_{int(m)}"] = err
                out[f"sig_{int(m)}"] = est["sigma_m"]
            rows.append(out)
    return rows


def misses(flights, overrides, mark, over_m):
    """Open loop at ``mark``: for each flight whose estimate is more than ``over_m`` off, where the posterior's
    peak is, how far below it the candidate at the rover is (nats) and with what exponent, the posterior
    mass within 20 m of the rover, and how near the path had come: a confident wrong peak, or a diffuse
    posterior?"""
    import threadpoolctl
    from afar_blocks.core.field import AFAR_FIELD
    f = AFAR_FIELD.frame
    out = []
    with threadpoolctl.threadpool_limits(1):
        for fl in flights:
            rm, _, s, (te, tn), err = _replayed(fl, overrides, mark)
            if err <= over_m:
                continue
            ll, beta = rm.log_posterior()
            dc = np.hypot(rm.cand_e - te, rm.cand_n - tn)
            k, ci = int(np.argmax(ll)), int(np.argmin(dc))
            pe, pn = f.to_en(np.array([x["lat"] for x in s]), np.array([x["lon"] for x in s]))
            r = {"seed": fl["seed"], "channel": fl["channel"], "err": err,
                 "peak_err": float(dc[k]), "truth_below_top_nats": float(ll[k] - ll[ci]),
                 "n_peak": float(beta[k, 1]), "n_truth": float(beta[ci, 1]),
                 "p_within_20m": float(rm.posterior().ravel()[dc < 20.0].sum()),
                 "path_min_m": float(np.hypot(pe - te, pn - tn).min())}
            out.append(r)
            print(f"  {r['channel']} {r['seed']}: {err:5.0f} m off (peak {r['peak_err']:5.0f} m), the rover's candidate "
                  f"{r['truth_below_top_nats']:5.1f} nats below the top (exponent {r['n_truth']:.2f}, the top's "
                  f"{r['n_peak']:.2f}), P(< 20 m) {r['p_within_20m']:.3f}, path came within {r['path_min_m']:.0f} m")
    return out


def offline(overrides, marks):
    """The real records (four testbed flights and AERPAW's emulator flight), replayed with these options."""
    from afar_blocks.core import flightlog
    from afar_blocks.core.offline import replay_record
    from afar_blocks.core.paths import testbed_dir
    rows = []
    for p in flightlog.list_flights(testbed_dir()):
        rec = flightlog.read_flight(p)
        out = {"flight": rec.name}
        for r in replay_record(rec, presets=("default",), marks=marks, map_overrides={"default": overrides}):
            out[f"err_{int(r['mark_s'])}"] = r["error_m"]
            out[f"sig_{int(r['mark_s'])}"] = r["sigma_m"]
        rows.append(out)
        print(f"  {rec.name:28s} " + "  ".join(f"@{int(m)} {out[f'err_{int(m)}']:6.1f} (sigma {out[f'sig_{int(m)}']:5.1f})"
                                               for m in marks))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="3000:3020", help="a:b (tuning seeds 3000..3199 only)")
    ap.add_argument("--channels", default="afar,free-space-clipping,two-ray")
    ap.add_argument("--map", default="{}", help="radio map overrides (JSON)")
    ap.add_argument("--marks", default="180,600")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--keep-samples", action="store_true")
    ap.add_argument("--offline", action="store_true", help="the real records instead of the twin")
    ap.add_argument("--replay", help="a JSON of flights written with --keep-samples: replay their samples open loop")
    ap.add_argument("--misses", type=float, metavar="M",
                    help="with --replay: at the first mark, describe the posterior of every flight more than M m off")
    ap.add_argument("-o", "--out", required=True)
    a = ap.parse_args(argv)
    s0, s1 = (int(v) for v in a.seeds.split(":"))
    if s0 < 3000 or s1 > 3200:
        print("tune_map: tuning seeds are 3000..3199 (1000.. and 5000.. are for reporting)", file=sys.stderr)
        return 2
    marks = [float(m) for m in a.marks.split(",")]
    ov = json.loads(a.map)
    from joblib import Parallel, delayed
    if a.offline:
        rows = offline(ov, marks)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({"map": ov, "rows": rows}, indent=1))
        return 0
    if a.replay:
        flights = json.loads(Path(a.replay).read_text())["rows"]
        flights = [r for r in flights if r["channel"] in a.channels.split(",") and s0 <= r["seed"] < s1]
        if a.misses is not None:
            rows = misses(flights, ov, marks[0], a.misses)
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            Path(a.out).write_text(json.dumps({"map": ov, "mark_s": marks[0], "over_m": a.misses, "rows": rows}, indent=1))
            return 0
        rows = replay(flights, ov, marks)
    else:
        tasks = [(s, ch) for ch in a.channels.split(",") for s in range(s0, s1)]
        rows = Parallel(n_jobs=a.jobs)(delayed(one)(s, ch, ov, marks, a.keep_samples) for s, ch in tasks)
    summ = {}
    for ch in a.channels.split(","):
        rs = [r for r in rows if r["channel"] == ch]
        d = {}
        for m in marks:
            e = np.array([r[f"err_{int(m)}"] for r in rs], float)
            d[int(m)] = dict(mean=float(np.nanmean(e)), median=float(np.nanmedian(e)), p90=float(np.nanpercentile(e, 90)))
        if not rs:
            continue
        d["cpu_s"] = float(np.mean([r.get("cpu_s", 0.0) for r in rs]))
        summ[ch] = d
        print(f"{ch:22s} " + "  ".join(f"@{int(m)}: {d[int(m)]['mean']:6.1f} / {d[int(m)]['median']:5.1f} / "
                                       f"{d[int(m)]['p90']:6.1f}" for m in marks) + f"  cpu {d['cpu_s']:.1f}s")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"map": ov, "seeds": [s0, s1], "rows": rows, "summary": summ}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

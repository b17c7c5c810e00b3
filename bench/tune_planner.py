"""Tuning harness for the default planner and estimate rule, on the TUNING seeds only (3000..3199).

    nice -n 19 .venv/bin/python bench/tune_planner.py --seed0 3000 --missions 40 --name base \\
        [--planner JSON] [--map JSON] [--summarize]

Flies the default strategy (reading-level twin, as ``afar_bench closed-loop``) with the given planner/map
overrides and, at each mark, evaluates every estimate rule of core/estimate.py on the same posterior (the rule
does not change the path: the planner reads the posterior, not the point estimate), so one campaign compares
them all. One mission at a time (one core), each appended to out/tune/NAME.jsonl as it ends (a re-run resumes;
``--summarize`` reads what is there). Prints mean / median / p90 / max / count > 100 m per rule and mark, and the share of errors beyond
sigma_m and 2 sigma_m; writes out/tune/NAME.json. The reporting seeds (1000..1099, 5000..5099) are refused:
values are chosen here, and reported with ``afar_bench closed-loop`` only.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS = {"peak": ("peak", 1.0), "geomed1": ("geomedian", 1.0), "geomed2": ("geomedian", 2.0),
            "geomed3": ("geomedian", 3.0), "mean1": ("mean", 1.0), "mean2": ("mean", 2.0), "auto2": ("auto", 2.0)}
REPORTING = set(range(1000, 1100)) | set(range(5000, 5100))


def one(seed: int, planner: dict, mapcfg: dict, marks) -> dict:
    import threadpoolctl

    from afar_blocks.core import estimate as E
    from afar_blocks.core.field import AFAR_FIELD
    from afar_blocks.core.mission import mark_name
    from afar_blocks.core.strategies import make_strategy
    from afar_blocks.sim.runner import draw_rover, run_mission
    rover = draw_rover(seed)
    f = AFAR_FIELD.frame
    re_, rn_ = (float(v) for v in f.to_en(*rover))
    st = make_strategy("default", {"planner": planner, "map": mapcfg})
    seen = []
    orig = st.estimate

    def estimate(t):
        est = orig(t)
        m = st.map
        ll, _ = m.log_posterior()
        row = {"t": float(t), "sigma_m": est["sigma_m"], "expected_error_m": est.get("expected_error_m"),
               "outside_share": float(E.weights(ll) @ m.outside_drone_box())}
        for name, (rule, temp) in VARIANTS.items():
            e, n = E.point_estimate(rule, ll, m.cand_e, m.cand_n, hpd_nats=m.cfg.hpd_nats, temper=temp,
                                    outside=m.outside_drone_box())
            row[name] = math.hypot(e - re_, n - rn_)
        seen.append(row)
        return est

    st.estimate = estimate
    cpu0 = time.process_time()
    with threadpoolctl.threadpool_limits(1):
        res = run_mission(st, rover=rover, seed=seed, mission_cfg={"marks_s": list(marks), "live_every_s": 1e9,
                                                                     "map_every_s": 1e9})
    out = {"seed": seed, "rover_e": re_, "rover_n": rn_, "in_box": res["rover_in_drone_box"],
           "cpu_s": time.process_time() - cpu0, "marks": {}}
    for mark in marks:
        m = res["marks"].get(mark_name(mark))
        if m is None:
            continue
        row = min(seen, key=lambda r: abs(r["t"] - m["t_mission"])) if seen else {}
        out["marks"][f"{mark:g}"] = dict(row, error_m=m["error_m"])
    return out


def summarize(rows, marks) -> dict:
    out = {}
    for mark in marks:
        k = f"{mark:g}"
        rs = [r["marks"][k] for r in rows if k in r["marks"]]
        for name in VARIANTS:
            if not all(name in r for r in rs):
                continue
            e = np.array([r[name] for r in rs], float)
            out.setdefault(name, {})[k] = {"mean": float(e.mean()), "median": float(np.median(e)),
                                           "p90": float(np.percentile(e, 90)), "max": float(e.max()),
                                           "over100": int((e > 100).sum())}
        e = np.array([r["error_m"] for r in rs], float)
        s = np.array([r["sigma_m"] for r in rs], float)
        out.setdefault("calibration", {})[k] = {"over_sigma": float(np.mean(e > s)), "over_2sigma": float(np.mean(e > 2 * s))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed0", type=int, default=3000)
    ap.add_argument("--missions", type=int, default=40)
    ap.add_argument("--name", required=True)
    ap.add_argument("--seeds", default="", help="a comma-separated list of seeds instead of seed0/missions")
    ap.add_argument("--planner", default="{}", help="planner overrides (JSON)")
    ap.add_argument("--map", default="{}", help="radio map overrides (JSON)")
    ap.add_argument("--marks", default="180,600")
    ap.add_argument("--summarize", action="store_true", help="only summarise the missions already flown")
    args = ap.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else list(range(args.seed0, args.seed0 + args.missions))
    if REPORTING & set(seeds):
        print("tune_planner: seeds 1000..1099 and 5000..5099 are the reporting sets: tune on 3000..3199",
              file=sys.stderr)
        return 2
    marks = [float(m) for m in args.marks.split(",")]
    planner, mapcfg = json.loads(args.planner), json.loads(args.map)
    t0 = time.perf_counter()
    log = Path("out/tune") / f"{args.name}.jsonl"      # one line per mission as it ends: readable mid-run
    log.parent.mkdir(parents=True, exist_ok=True)
    done = {}
    if log.is_file():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            done[r["seed"]] = r
    if args.summarize:
        rows = [done[s] for s in seeds if s in done]
    else:
        rows = []
        with log.open("a") as fh:
            for s in seeds:
                if s not in done:
                    done[s] = one(s, planner, mapcfg, marks)
                    fh.write(json.dumps(done[s]) + "\n")
                    fh.flush()
                rows.append(done[s])
    if not rows:
        print(f"{args.name}: no mission yet")
        return 1
    seeds = [r["seed"] for r in rows]
    summ = summarize(rows, marks)
    out = {"name": args.name, "seeds": seeds, "planner": planner, "map": mapcfg, "rows": rows, "summary": summ,
           "wall_s": time.perf_counter() - t0}
    p = Path("out/tune") / f"{args.name}.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1))
    print(f"{args.name}: {len(seeds)} missions {seeds[0]}..{seeds[-1]}, planner {planner}, map {mapcfg}, "
          f"{out['wall_s']:.0f} s wall, {np.mean([r['cpu_s'] for r in rows]):.1f} CPU-s per mission")
    for name in summ:
        if name == "calibration":
            continue
        cells = [f"{k}: {v['mean']:5.1f} / {v['median']:5.1f} / {v['p90']:5.1f} / {v['max']:5.0f} / {v['over100']}"
                 for k, v in summ[name].items()]
        print(f"  {name:8s} mean/med/p90/max/>100  " + "   ".join(cells))
    print("  sigma_m calibration (default rule):", summ["calibration"])
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
    sys.exit(main())

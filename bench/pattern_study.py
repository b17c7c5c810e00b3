#!/usr/bin/env python3
"""Which antenna elevation pattern do the real flights support: the twin's parametric null or the map's knots?

    nice -n 10 .venv/bin/python bench/pattern_study.py [--data DIR] [--sub 3] [-o out/calibration/pattern_study.json]

The twin (``bench/calibrate_twin.py``) fits a null ``-depth |sin el|^sharpness`` per antenna end together with
its clear / blocked mixture; the radio map (``bench/calibrate_radio_map.py``) fits a piecewise-linear pattern on
knots (``core.pathloss.AFAR_PATTERN_DB``). The two disagree above 60 degrees (README, Limits). This script
scores both inside the twin's own censored likelihood on the four testbed flights:

- pooled: the negative log-likelihood with everything shared refitted under each pattern (the knots' shape
  fixed, as the map has it; the mixture, exponent and links refitted);
- leave one flight out: the shared values fitted on three flights, then on the fourth only its own exponent,
  spread and link, and that flight's likelihood reported: a held-out score for each pattern.

Readings are subsampled (every ``--sub``-th, as the twin's fit does) but stay correlated at 30 per second, so the
likelihood differences overstate the evidence; read them as which way the data lean, and by how much per reading.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))
sys.path.insert(0, str(REPO / "bench"))

import calibrate_twin as ct  # noqa: E402
from afar_blocks.core import flightlog, paths  # noqa: E402
from afar_blocks.core.pathloss import ElevationPattern  # noqa: E402
from afar_blocks.sim import channel as chmod  # noqa: E402

def prepare(data_dir):
    recs = [ct.load(p) for p in flightlog.list_flights(data_dir)]
    testbed = [f for f in recs if "emulator" not in f["name"]]
    base = chmod.load_params(overrides={"shadowing": {"std_db": 0.0}})
    ref = ct.sounder_reference(-30.0)
    c0 = ref["clean0"] - ref["noise_med"]
    knots = ElevationPattern.from_config("afar")
    datas = [ct.prepare(f, ref, c0, base) for f in testbed]
    for d in datas:
        d["knots"] = knots(np.radians(d["el_deg"]))
    return testbed, datas


def with_pattern(datas, kind):
    """Copies of the designs with the pattern term for ``kind``: "power" (the twin's, fitted) or "knots" (the
    map's, fixed: the power-law depth held at 0)."""
    out = []
    for d in datas:
        d = dict(d)
        d["pat_extra"] = 0.0 if kind == "power" else d["knots"]
        out.append(d)
    fixed = {1: 0.0, 2: 1.0} if kind == "knots" else {}
    return out, fixed


def fit(flights, datas, kind, sub, fixed_more=None):
    ds, fixed = with_pattern(datas, kind)
    fixed = {**fixed, **(fixed_more or {})}
    res, _ = ct.tobit_fit(flights, ds, fixed=fixed or None, sub=sub)
    return res


def shared_of(res):
    return {1: res["depth_db"], 2: res["sharpness"], 4: res["block_db"], 5: float(np.log(res["block_std_db"])),
            6: res["block_c0"], 7: res["block_c1"], 8: res["block_c2"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help="folder of flight records (default: the shared testbed)")
    ap.add_argument("--sub", type=int, default=3, help="every k-th reading (the twin's fit uses 3)")
    ap.add_argument("--no-lofo", action="store_true", help="the pooled fits only")
    ap.add_argument("-o", "--out", default=str(REPO / "out" / "calibration" / "pattern_study.json"))
    a = ap.parse_args(argv)
    t0 = time.time()
    flights, datas = prepare(Path(a.data) if a.data else paths.testbed_dir())
    out = {"sub": a.sub, "pooled": {}, "lofo": {}}
    for kind in ("power", "knots"):
        r = fit(flights, datas, kind, a.sub)
        out["pooled"][kind] = r
        N = out["readings"] = r["n_obs"]   # the same readings under either pattern
        if kind == "power":
            print(f"{len(flights)} flights, {N} readings in the likelihood (every {a.sub}th)")
        print(f"pooled {kind:12s} nll {r['nll']:11.1f} ({r['nll'] / N:.4f} per reading)  exponent {r['exponent']:.2f}  "
              f"null {r['depth_db']:5.1f} dB ^{r['sharpness']:4.1f}  clear std {r['std_db']:.1f}  blocked "
              f"-{r['block_db']:.1f} dB  converged {r['converged']}")
    if not a.no_lofo:
        for kind in ("power", "knots"):
            tot = 0.0
            rows = []
            for k in range(len(flights)):
                tr = [i for i in range(len(flights)) if i != k]
                r = fit([flights[i] for i in tr], [datas[i] for i in tr], kind, a.sub)
                held = fit([flights[k]], [datas[k]], kind, a.sub, fixed_more=shared_of(r))
                rows.append({"flight": flights[k]["name"], "nll": held["nll"]})
                tot += held["nll"]
            out["lofo"][kind] = {"nll": tot, "flights": rows}
            print(f"held out {kind:12s} nll {tot:11.1f} ({tot / N:.4f} per reading): "
                  + ", ".join(f"{x['flight'].split('-')[1]} {x['nll']:.0f}" for x in rows))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"wrote {a.out} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

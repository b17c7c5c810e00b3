"""Screen: the map's calibrated pattern, the twin's overhead null, and the two mixed as hypotheses per candidate.

    .venv/bin/python bench/pattern_mix_screen.py real
    .venv/bin/python bench/pattern_mix_screen.py field,two-ray out/tune/keep_field.json

``real``: the shared flight records (their default samples, as ``afar_bench offline``). Otherwise: the samples
of tuning missions (seeds 3000..3199) kept by ``bench/tune_map.py --keep-samples``. At 180 and 600 s the same
samples go into two default maps, one with the calibrated pattern and one with the twin's overhead null
(``sim/afar_channel.json``'s ``-depth |sin el|^sharpness``, -23.2 dB, ^8.9, at both ends: no low-elevation
loss) as its knots, or ``--null`` (a JSON ``{"knots_deg": [...], "gain_db": [...]}``); their log posteriors
over the same candidates are comparable (same samples, kernel and priors), so the mixture is their log-sum
(weights 1/2 each, and 3/4 : 1/4). Prints the mean error of each and writes out/tune/mix_WHICH.json. A
screen only: nothing here is used by the map.
"""
import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from joblib import Parallel, delayed

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))
MARKS = (180, 600)


def twin_null() -> dict:
    """The twin's calibrated overhead null as pattern knots (0..90 degrees, 0 dB at the horizon)."""
    pp = json.loads((REPO / "python" / "afar_blocks" / "sim" / "afar_channel.json").read_text())["pattern"]
    knots = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 65.0, 70.0, 75.0, 80.0, 85.0, 90.0]
    gain = [-float(pp["depth_db"]) * abs(math.sin(math.radians(k))) ** float(pp["sharpness"]) for k in knots]
    return {"knots_deg": knots, "gain_db": [round(g, 2) for g in gain]}


def run(task, null) -> tuple:
    """(source, name, {mark: errors}) for one task (source, name, samples, truth (e, n), t0): the errors (m)
    of the base map (its own estimate, and the same rule on its posterior), the null map and the two
    mixtures at each mark, and the null map's top log posterior minus the base's (``dll``)."""
    import threadpoolctl
    from afar_blocks.core import estimate as E
    from afar_blocks.core.field import AFAR_FIELD
    from afar_blocks.core.radio_map import make_radio_map
    source, name, samples, (te, tn), t0 = task
    f = AFAR_FIELD.frame
    out = {}
    with threadpoolctl.threadpool_limits(1):
        for mark in MARKS:
            s = [x for x in samples if x["t_end"] - t0 <= mark]
            m1 = make_radio_map("default", {})
            m1._batch_add(s)
            m2 = make_radio_map("default", {"pattern": null})
            m2._batch_add(s)
            ll1, _ = m1.log_posterior()
            ll2, _ = m2.log_posterior()
            est = m1.estimate()
            e0, n0 = f.to_en(est["lat"], est["lon"])
            res = {"base": math.hypot(e0 - te, n0 - tn)}
            for key, ll in (("base_re", ll1), ("null", ll2), ("mix", np.logaddexp(ll1, ll2) + math.log(0.5)),
                            ("mix31", np.logaddexp(ll1 + math.log(0.75), ll2 + math.log(0.25)))):
                e, n = E.point_estimate("auto", ll, m1.cand_e, m1.cand_n, hpd_nats=m1.cfg.hpd_nats,
                                        temper=m1.cfg.estimate_temper, outside=m1.outside_drone_box())
                res[key] = math.hypot(e - te, n - tn)
            res["dll"] = float(ll2.max() - ll1.max())
            out[mark] = res
    return source, name, out


def twin_tasks(path, chans) -> list:
    """The kept tuning missions of these channels."""
    from afar_blocks.core.field import AFAR_FIELD
    f = AFAR_FIELD.frame
    tasks = []
    for r in json.loads(Path(path).read_text())["rows"]:
        if r["channel"] in chans:
            if not 3000 <= r["seed"] < 3200:
                sys.exit("pattern_mix_screen: tuning seeds 3000..3199 only")
            te, tn = (float(v) for v in f.to_en(*r["rover"]))
            tasks.append((r["channel"], r["seed"], r["samples"], (te, tn), r["t0"] or 0.0))
    return tasks


def real_tasks() -> list:
    """The shared flight records with a truth, their samples as the default preset filters them."""
    from afar_blocks.core import flightlog
    from afar_blocks.core.field import AFAR_FIELD
    from afar_blocks.core.offline import filter_record
    from afar_blocks.core.paths import testbed_dir
    f = AFAR_FIELD.frame
    tasks = []
    for p in flightlog.list_flights(testbed_dir()):
        rec = flightlog.read_flight(p)
        if rec.truth is None:
            continue
        samples, _ = filter_record(rec, "default", None)
        te, tn = (float(v) for v in f.to_en(*rec.truth))
        tasks.append(("real", rec.name, samples, (te, tn), 0.0))
    return tasks


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("which", help="real, or channels (comma-separated) of the kept missions")
    ap.add_argument("keep", nargs="?", help="the JSON of bench/tune_map.py --keep-samples")
    ap.add_argument("--null", default=None, help="the second pattern's knots (default: the twin's null)")
    a = ap.parse_args()
    null = json.loads(Path(a.null).read_text()) if a.null else twin_null()
    if a.which == "real":
        tasks = real_tasks()
    elif a.keep:
        tasks = twin_tasks(a.keep, a.which.split(","))
    else:
        ap.error("channels need the JSON of the kept missions")
    rows = Parallel(n_jobs=2)(delayed(run)(t, null) for t in tasks)
    out = REPO / "out" / "tune" / f"mix_{a.which.replace(',', '_')}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows))
    for src in sorted({r[0] for r in rows}):
        rs = [r[2] for r in rows if r[0] == src]
        line = f"{src:10s} n={len(rs):3d} "
        for k in ("base", "base_re", "null", "mix", "mix31"):
            line += f" {k} " + "/".join(f"{np.mean([r[m][k] for r in rs]):5.1f}" for m in MARKS)
        print(line)
    if a.which == "real":
        for r in rows:
            print(r[1], {m: {k: round(v, 1) for k, v in r[2][m].items()} for m in MARKS})
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Radio-map update cost at 600 samples, on one core, side by side with the published method's way.

    .venv/bin/python bench/bench_radio_map.py [--updates 40] [--paper-updates 5] [-o out/bench/radio_map.json]

Samples: the default filter's 1-s samples of two real flights over the same rover position (team 300, then
team 288, times shifted so that they follow each other), i.e. what a long mission would hold. The map is built
up to 600 measured samples, then each of the next ``--updates`` samples is timed as one update:

- default preset: ``add_sample`` (new Cholesky row, whitened rows of the 13 000 candidates, kriging weights of
  both power-map grids) + the posterior and the estimate + the power map on both 50 x 50 grids + the next
  target from the information planner;
- the paper's way, on the same samples: scikit-learn's GaussianProcessRegressor with the published kernel
  refitted with restarts (L-BFGS-B, the preset's 5 restarts) at every sample, predicting on both grids, the
  refined estimate and the next UCB target.

Also timed: a hyperparameter refit at 600 samples (type-II ML at the current estimate, then the batch rebuild
of the whole state), and the process's peak memory. Figures printed and written as JSON.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # one core: before numpy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from afar_blocks.core import flightlog  # noqa: E402
from afar_blocks.core.offline import filter_record  # noqa: E402
from afar_blocks.core.paths import repo_dir, testbed_dir  # noqa: E402
from afar_blocks.core.planner import make_planner  # noqa: E402
from afar_blocks.core.radio_map import make_radio_map  # noqa: E402


def stream():
    out = []
    t_off = 0.0
    for name in ("afar2023-team300-loc1", "afar2023-team288-loc1"):
        rec = flightlog.read_flight(testbed_dir() / f"{name}.csv")
        samples, _ = filter_record(rec, "default")
        for s in samples:
            if s["accepted"]:
                out.append(dict(s, t_start=s["t_start"] + t_off, t_end=s["t_end"] + t_off))
        t_off = out[-1]["t_end"] + 1.0
    return out


def drone_of(s):
    return {"lat": s["lat"], "lon": s["lon"], "alt_m": s["alt_m"]}


def bench_default(samples, n_updates):
    m = make_radio_map("default")
    # build the first part in one batch (the state an online map has after those samples), the rest online
    first = []
    nm = 0
    for s in samples:
        first.append(s)
        nm += s["kind"] not in ("censored", "saturated")
        if nm >= 600:
            break
    m._batch_add(first[:-1])
    m.add_sample(first[-1])
    pl = make_planner("default")
    pl.next_target(m, drone_of(first[-1]), 0.0)
    times, cpu, parts = [], [], {"add_sample": [], "estimate": [], "maps": [], "target": []}
    for s in samples[len(first): len(first) + n_updates]:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        m.add_sample(s)
        t1 = time.perf_counter()
        m.estimate()
        t2 = time.perf_counter()
        m.predict("drone")
        m.predict("rover")
        t3 = time.perf_counter()
        pl.next_target(m, drone_of(s), s["t_end"])
        t4 = time.perf_counter()
        cpu.append(time.thread_time() - c0)
        times.append(t4 - t0)
        for key, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            parts[key].append(dt)
    state = dict(n_measured=m.n_measured, n_bounds=m.n_bounds, candidates=int(m.cand_e.size), grid_m=m.cfg.grid_m)
    arrays = sum(a.nbytes for a in (m._Ut.a, m._Gt.a, m._L.a, m._Bu.a, m._Bg.a) + tuple(r.a for r in m._Wv.values()))
    parts = {k: float(np.median(v)) * 1e3 for k, v in parts.items()}
    parts["cpu_median"] = float(np.median(cpu)) * 1e3    # this thread's CPU time (the machine is shared)
    return m, np.array(times), parts, state, arrays


def bench_refit(m):
    """Both refit variants on the map as it stands (as the background refit does: the old map and the rebuilt
    one exist side by side while the new state is built)."""
    out = {}
    cfg0 = m.cfg
    for params in ("scale", "all"):
        m.cfg = replace(cfg0, refit_params=params)      # the same map, the other variant
        t0 = time.perf_counter()
        hyper = m.fit_hyper(m.hyper_data())
        t1 = time.perf_counter()
        new = m.rebuilt(hyper)
        t2 = time.perf_counter()
        out[params] = {"fit_s": t1 - t0, "rebuild_s": t2 - t1, "total_s": t2 - t0, "hyper": hyper,
                       "n_measured": new.n_measured}
        del new
    m.cfg = cfg0
    return out


def bench_paper(samples, n_measured, n_updates):
    meas = [s for s in samples if s["kind"] not in ("censored", "saturated")]
    m = make_radio_map("paper")
    m.X = [(s["lat"], s["lon"]) for s in meas[: n_measured - 1]]
    m.y = [s["power_db"] + m.cfg.offset_db for s in meas[: n_measured - 1]]
    m.samples = list(meas[: n_measured - 1])
    pl = make_planner("paper")
    pl.phase = "search"
    times, cpu = [], []
    for s in meas[n_measured - 1: n_measured - 1 + n_updates]:
        c0 = time.thread_time()
        t0 = time.perf_counter()
        m.add_sample(s)                 # refit with restarts
        m.predict("drone")
        m.predict("rover")
        m.estimate()
        pl.next_target(m, drone_of(s), 100.0, {"samples": []})
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return np.array(times), str(m.gp.kernel_), float(np.median(cpu)) * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=40)
    ap.add_argument("--paper-updates", type=int, default=5)
    ap.add_argument("-o", "--out", default=str(repo_dir() / "out" / "bench" / "radio_map.json"))
    args = ap.parse_args(argv)
    samples = stream()
    m, t_def, parts, state, arrays = bench_default(samples, args.updates)
    refit = bench_refit(m)
    # the process's high-water mark so far: the default preset's map, its updates and a refit beside it
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t_pap, kernel, pap_cpu = bench_paper(samples, state["n_measured"], args.paper_updates)
    med_d, med_p = float(np.median(t_def)), float(np.median(t_pap))
    res = {
        "threads": os.environ.get("OPENBLAS_NUM_THREADS"), "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(), "numpy": np.__version__,
        "state": state, "default_update_ms": {"median": med_d * 1e3, "p90": float(np.percentile(t_def, 90)) * 1e3,
                                              "max": float(t_def.max()) * 1e3, "n": int(t_def.size), "parts": parts},
        "refit_at_600": refit,
        "paper_update_ms": {"median": med_p * 1e3, "n": int(t_pap.size), "kernel": kernel, "cpu_median": pap_cpu},
        "speedup_cpu": pap_cpu / parts["cpu_median"],
        "speedup": med_p / med_d, "peak_rss_mb": peak_mb, "map_arrays_mb": arrays / 2**20,
        "targets": {"update_ms": 50.0, "refit_s": 1.0, "memory_mb": 500.0},
    }
    print(f"default preset, one update at {state['n_measured']} measured + {state['n_bounds']} bound samples "
          f"({state['candidates']} candidates on a {state['grid_m']} m grid), one core:")
    print(f"  median {med_d * 1e3:.1f} ms (p90 {res['default_update_ms']['p90']:.1f}, max "
          f"{res['default_update_ms']['max']:.1f}) over {t_def.size} updates: "
          + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))
    for k, v in refit.items():
        print(f"  hyperparameter refit ({k}): {v['total_s']:.2f} s (fit {v['fit_s']:.2f} + rebuild {v['rebuild_s']:.2f})")
    print(f"paper's way (scikit-learn GP refitted with {make_radio_map('paper').cfg.restarts} restarts per sample, "
          f"both grids, estimate, UCB): median {med_p * 1e3:.0f} ms over {t_pap.size} updates (CPU {pap_cpu:.0f} ms)")
    print(f"speedup: {res['speedup']:.0f}x wall, {res['speedup_cpu']:.0f}x CPU; peak memory {peak_mb:.0f} MB "
          f"(map arrays {res['map_arrays_mb']:.0f} MB)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1, default=float) + "\n")
    print("wrote", args.out)
    ok = parts["cpu_median"] <= 50.0 and refit["scale"]["total_s"] <= 1.0 and peak_mb < 500.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

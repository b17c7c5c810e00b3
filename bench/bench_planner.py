"""The default planner's decision time on one core, with the previous default side by side.

    .venv/bin/python bench/bench_planner.py [--decisions 20] [-o out/bench/planner.json]

State: the default map holding the default filter's samples of two real flights over the same rover (team 300,
then team 288: the stream of bench/bench_radio_map.py) up to 150, 300 and 600 measured samples. At each state
``--decisions`` next-target decisions are timed, the drone at successive sample positions, for:

- ``previous``: the planner as it was before issue 12 (all particles from the exact posterior, one altitude);
- ``default``: the planner now (``planner_config("default")``: a share of the particles from the tempered
  posterior, and the altitude choices if the preset has any).

Time is the thread's CPU time (``time.thread_time``; the machine is shared) beside the wall time; the target
is at most 1 s per decision (issue 12). Figures printed and written as JSON.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # one core: before numpy loads its BLAS
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_radio_map import drone_of, stream  # noqa: E402

from afar_blocks.core.paths import repo_dir  # noqa: E402
from afar_blocks.core.planner import make_planner  # noqa: E402
from afar_blocks.core.radio_map import make_radio_map  # noqa: E402

PREVIOUS = {"explore_mix": 0.0, "alt_choices": []}


def timed(planner, m, drones):
    cpu, wall = [], []
    planner.next_target(m, drones[0], 0.0)       # warm (the posterior cached, as in a mission)
    for d in drones:
        m._cache = None                          # every decision pays for the posterior, as after a new sample
        c0, w0 = time.thread_time(), time.perf_counter()
        planner.next_target(m, d, 100.0)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - w0)
    return {"cpu_median_s": float(np.median(cpu)), "cpu_max_s": float(np.max(cpu)),
            "wall_median_s": float(np.median(wall)), "wall_max_s": float(np.max(wall))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--decisions", type=int, default=20)
    ap.add_argument("-o", "--out", default=str(repo_dir() / "out" / "bench" / "planner.json"))
    args = ap.parse_args(argv)
    samples = stream()
    out = {"states": {}}
    for n_meas in (150, 300, 600):
        first, nm = [], 0
        for s in samples:
            first.append(s)
            nm += s["kind"] not in ("censored", "saturated")
            if nm >= n_meas:
                break
        m = make_radio_map("default")
        m._batch_add(first)
        drones = [drone_of(s) for s in first[-args.decisions:]]
        row = {"previous": timed(make_planner("default", PREVIOUS), m, drones),
               "default": timed(make_planner("default"), m, drones)}
        row["ratio_cpu"] = row["default"]["cpu_median_s"] / max(row["previous"]["cpu_median_s"], 1e-9)
        out["states"][str(n_meas)] = row
        print(f"{n_meas:4d} measured samples: default {1e3 * row['default']['cpu_median_s']:.0f} ms CPU median "
              f"(max {1e3 * row['default']['cpu_max_s']:.0f}; wall {1e3 * row['default']['wall_median_s']:.0f}), "
              f"previous {1e3 * row['previous']['cpu_median_s']:.0f} ms: x{row['ratio_cpu']:.2f}; "
              f"target <= 1000 ms: {'met' if row['default']['cpu_max_s'] <= 1.0 else 'NOT met'}")
    out["config"] = make_planner("default").cfg.as_dict()
    p = Path(args.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

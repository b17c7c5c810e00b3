"""Campaign throughput on a real dask.distributed cluster (1 and 2 workers on this machine) against the local
joblib run (1 and 2 jobs), the same missions in the same run.

    nice -n 10 .venv/bin/python bench/bench_dask.py [--missions 6] [--strategy default] [--channel afar]

Each mission is the full closed-loop mission of afar_bench (marks 180, 600 s; seeds 1000..). Measured: wall time
of the campaign and the CPU time of each mission's own process (time.process_time inside the task, summed):
missions per wall-second, missions per CPU-second (= per core when a core is free), and the scaling from 1 to
2 workers (wall time ratio; on a shared 2-core machine it shows how much of a second core the campaign got).
The results of all four runs are checked identical. Writes out/bench/bench_dask.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from afar_blocks.apps import bench  # noqa: E402


def _measure(label, fn, n):
    t0 = time.perf_counter()
    rows = fn()
    wall = time.perf_counter() - t0
    cpu = sum(rs[0]["cpu_s"] for rs in rows)
    r = {"run": label, "missions": n, "wall_s": wall, "task_cpu_s": cpu, "missions_per_s": n / wall,
         "missions_per_cpu_s": n / cpu}
    print(f"{label:>18}: {wall:7.1f} s wall, {cpu:7.1f} CPU-s in the missions: {r['missions_per_s']:.3f} missions/s, "
          f"{r['missions_per_cpu_s']:.3f} missions per CPU-s", flush=True)
    return r, json.dumps([{k: v for k, v in x.items() if k not in ("wall_s", "cpu_s")} for rs in rows for x in rs],
                         sort_keys=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--missions", type=int, default=6)
    ap.add_argument("--strategy", default="default")
    ap.add_argument("--channel", default="afar")
    args = ap.parse_args(argv)
    channel = None if args.channel == "afar" else {"model": args.channel}
    tasks = [(1000 + i, args.strategy, [180.0, 600.0], channel) for i in range(args.missions)]
    n = len(tasks)
    quiet = bench.Progress(n, enabled=False)
    runs, texts = [], []
    for jobs in (1, 2):
        r, t = _measure(f"joblib {jobs} job{'s' if jobs > 1 else ''}", lambda: bench.run_local(tasks, jobs, "loky", quiet), n)
        runs.append(r)
        texts.append(t)
    with tempfile.TemporaryDirectory(prefix="afar_dask_") as tmp:
        for w in (1, 2):
            with bench.DaskCluster(w, Path(tmp) / f"c{w}") as c:
                r, t = _measure(f"dask {w} worker{'s' if w > 1 else ''}",
                                lambda: bench.run_on_dask(tasks, c.address, quiet)[0], n)
            runs.append(r)
            texts.append(t)
    same = all(t == texts[0] for t in texts)
    by = {r["run"]: r for r in runs}
    out = {"missions": n, "strategy": args.strategy, "channel": args.channel, "runs": runs, "identical": same,
           "dask_scaling_1_to_2_workers": by["dask 1 worker"]["wall_s"] / by["dask 2 workers"]["wall_s"],
           "joblib_scaling_1_to_2_jobs": by["joblib 1 job"]["wall_s"] / by["joblib 2 jobs"]["wall_s"],
           "dask_over_joblib_wall_2": by["joblib 2 jobs"]["wall_s"] / by["dask 2 workers"]["wall_s"],
           "dask_over_joblib_cpu_per_mission": (by["joblib 2 jobs"]["task_cpu_s"] / by["dask 2 workers"]["task_cpu_s"])}
    print(f"results identical across the four runs: {same}")
    print(f"1 -> 2 workers: dask x{out['dask_scaling_1_to_2_workers']:.2f}, joblib x{out['joblib_scaling_1_to_2_jobs']:.2f} "
          f"(wall); dask / joblib at 2: x{out['dask_over_joblib_wall_2']:.2f} wall, "
          f"x{out['dask_over_joblib_cpu_per_mission']:.2f} CPU per mission (ratios > 1: dask faster)")
    bench._write_json(ROOT / "out" / "bench" / "bench_dask.json", out)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())

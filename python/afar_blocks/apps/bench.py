"""afar_bench: the localization benchmarks, against the published method, the baselines and the bound.

    afar_bench offline DIR -o RESULTS.json [--md RESULTS.md]
    afar_bench closed-loop --missions 100 -o RESULTS.json [--md RESULTS.md] [--cdf CDF.png] [--jobs 2]
               [--strategies default,paper,lawnmower] [--iq-subset K] [--channel NAME|module:Class]
               [--channel-params JSON] [--backend loky|dask --scheduler ADDRESS]
    afar_bench calibration plan --rover LAT,LON -o PLAN.waypoints [--alts 40,100] [--half-m 120]
    afar_bench calibration fit FLIGHT.csv|samples.csv [--truth LAT,LON] -o RESULTS.json
    afar_bench calibration twin [--seed S] [--rover LAT,LON] -o RESULTS.json

``offline``: every flight record in DIR (the CSV format of ../shared/data/afar-testbed, truth and takeoff from
the ``*-flights.json`` / ``*-flight.json`` beside them) replayed through four estimators: ``max`` (the strongest
sample), ``mle`` (log-distance maximum likelihood, exponent 2, grid search over the rover box), ``paper`` (the
published GP on the hover samples) and ``default`` (ours), with the error at 180 s and 600 s after takeoff.

``closed-loop``: N missions (fixed seeds) on the reading-level twin, the rover drawn uniformly in the rover box,
each flown by every strategy; errors at the marks, and the Cramér-Rao bound along the path each strategy flew
(log-distance model with the twin's exponent, shadowing std and correlation, on the measured samples up to
the mark). Missions run in parallel over the machine's cores with joblib; ``--backend dask --scheduler ADDRESS``
sends them to a dask.distributed cluster instead (one future per mission, a mission whose worker dies is run
again elsewhere; same results for the same seeds). ``--channel NAME|module:Class`` (``--channel-params``) flies
them on another channel model (``sim/channels``). ``--iq-subset K`` re-flies the
first K missions of the default strategy on the IQ-level twin (pn_sounder in a real flowgraph) to show the
reading-level results hold.

``calibration``: the two-altitude calibration flight over a transmitter at a known position (core/calibration.py):
``plan`` writes its waypoints as a QGC WPL 110 mission file, ``fit`` fits a flown record or an app's samples.csv
(the pattern above the shared flights' altitudes, and whether the shadowing is the same at both altitudes),
``twin`` flies the plan on the reading-level twin and fits that.

offline and closed-loop write JSON ({"results": [...], "summary": {...}}) and, with ``--md``, Markdown tables,
once the whole run is done (each file whole, or not at all). Ctrl-C, SIGTERM and SIGHUP stop a run at once and
cleanly (exit 0): the worker processes ended, no result file written (nothing half-written either).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ..core.field import AFAR_FIELD

ESTIMATORS = ("max", "mle", "paper", "default")
STRATEGIES = ("default", "paper", "lawnmower")


# ------------------------------------------------------------------------------------------------ statistics
def summarize(rows, key: str, marks) -> dict:
    """{name: {mark: {n, mean, median, p90}}} of error_m over rows grouped by ``key``."""
    out = {}
    for name in sorted({r[key] for r in rows}):
        out[name] = {}
        for mark in marks:
            e = np.array([r["error_m"] for r in rows if r[key] == name and r["mark_s"] == mark
                          and r["error_m"] is not None], float)
            if e.size == 0:
                continue
            out[name][f"{mark:g}"] = {"n": int(e.size), "mean": float(e.mean()), "median": float(np.median(e)),
                                      "p90": float(np.percentile(e, 90)), "max": float(e.max()),
                                      "over_100m": int((e > 100.0).sum())}
            # the estimate's own expected error (E[distance] under its posterior), beside the error it made
            x = np.array([r.get("expected_error_m") for r in rows if r[key] == name and r["mark_s"] == mark
                          and r["error_m"] is not None and r.get("expected_error_m") is not None], float)
            if x.size and np.isfinite(x).all():
                out[name][f"{mark:g}"]["expected_error_mean"] = float(x.mean())
            # how honest sigma_m is: the share of errors beyond 1 and 2 sigma_m (a 2-D Gaussian: 37 %, 1.8 %)
            es = np.array([(r["error_m"], r.get("sigma_m")) for r in rows if r[key] == name and r["mark_s"] == mark
                           and r["error_m"] is not None and r.get("sigma_m") is not None], float)
            if es.size and np.isfinite(es).all():
                out[name][f"{mark:g}"].update(over_sigma=float(np.mean(es[:, 0] > es[:, 1])),
                                              over_2sigma=float(np.mean(es[:, 0] > 2 * es[:, 1])))
    return out


def _md_summary(summary: dict, marks, title: str, bound: dict | None = None,
                bound_label: str = "Cramér-Rao bound (default's paths)") -> list[str]:
    lines = [f"**{title}**", "", "| estimator | " + " | ".join(f"mean @ {m:g} s | median @ {m:g} s" for m in marks)
             + (" | p90 @ " + " | p90 @ ".join(f"{m:g} s" for m in marks) if any("p90" in v for s in summary.values()
                                                                                 for v in s.values()) else "") + " |"]
    ncol = lines[-1].count("|") - 1
    lines.append("|" + " --- |" * ncol)
    for name, per in summary.items():
        cells = []
        for m in marks:
            v = per.get(f"{m:g}")
            cells += ["-", "-"] if v is None else [f"{v['mean']:.1f}", f"{v['median']:.1f}"]
        cells += [f"{per[f'{m:g}']['p90']:.1f}" if f"{m:g}" in per else "-" for m in marks]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if bound:
        cells = []
        for m in marks:
            v = bound.get(f"{m:g}")
            cells += ["-", "-"] if v is None else [f"{v['mean']:.1f}", f"{v['median']:.1f}"]
        cells += [f"{bound[f'{m:g}']['p90']:.1f}" if f"{m:g}" in bound else "-" for m in marks]
        lines.append(f"| {bound_label} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


# ------------------------------------------------------------------------------------------------ offline
def _offline_one(path: str, marks) -> list[dict]:
    from ..core import flightlog, offline
    rec = flightlog.read_flight(path)
    meta = rec.meta.get("_meta_path", "")
    source = "emulator" if "emulator" in Path(meta).name or "emulator" in rec.name else "testbed"
    rows = []
    bound = {}
    if rec.truth is not None and source == "testbed":   # the bound on the flight's own path (the calibrated
        # channel's Gaussian part: not the emulator's free space), from the default filter's measured samples
        from ..core.bound import samples_crlb
        from ..sim.channel import bound_model
        samples, _ = offline.filter_record(rec, "default")
        te, tn = AFAR_FIELD.frame.to_en(*rec.truth)
        bound = {m: samples_crlb(samples, float(te), float(tn), bound_model(), AFAR_FIELD.frame,
                                 until_t=rec.takeoff_s + m) for m in marks}
    for r in offline.replay_record(rec, marks=marks, baselines=True):
        rows.append({"flight": rec.name, "source": source, "estimator": r["preset"], "mark_s": float(r["mark_s"]),
                     "lat": r["lat"], "lon": r["lon"], "sigma_m": r.get("sigma_m"), "error_m": r["error_m"],
                     "expected_error_m": r.get("expected_error_m"), "n_samples": r.get("n_samples"),
                     "crlb_m": bound.get(float(r["mark_s"])) if r["preset"] == "default" else None})
    return rows


def run_offline(args) -> int:
    from joblib import Parallel, delayed

    from ..core import flightlog
    marks = [float(m) for m in args.marks.split(",")]
    paths = flightlog.list_flights(args.dir)
    if not paths:
        print(f"afar_bench: no flight records in {args.dir}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    per = Parallel(n_jobs=min(args.jobs, len(paths)))(delayed(_offline_one)(str(p), marks) for p in paths)
    rows = [r for rs in per for r in rs]
    with_truth = [r for r in rows if r["error_m"] is not None]
    summary = {"all": summarize(with_truth, "estimator", marks)}
    for src in sorted({r["source"] for r in with_truth}):
        summary[src] = summarize([r for r in with_truth if r["source"] == src], "estimator", marks)
    out = {"kind": "offline", "dir": str(args.dir), "marks_s": marks, "flights": [p.stem for p in paths],
           "results": rows, "summary": summary, "wall_s": time.perf_counter() - t0}
    _write_json(args.out, out)
    md = offline_markdown(out)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text("\n".join(md) + "\n")
    if not args.quiet:
        print("\n".join(md))
    return 0


def offline_markdown(out) -> list[str]:
    marks = out["marks_s"]
    lines = ["| flight | " + " | ".join(f"{e} @ {m:g} s" for m in marks for e in ESTIMATORS) + " | "
             + " | ".join(f"bound @ {m:g} s" for m in marks) + " |",
             "|" + " --- |" * (1 + len(marks) * (len(ESTIMATORS) + 1))]
    for f in out["flights"]:
        cells, bounds = [], []
        for m in marks:
            for e in ESTIMATORS:
                r = next((r for r in out["results"] if r["flight"] == f and r["estimator"] == e and r["mark_s"] == m),
                         None)
                cells.append("-" if r is None or r["error_m"] is None else f"{r['error_m']:.1f}")
                if e == "default":
                    bounds.append(_fmt(None if r is None else r.get("crlb_m")))
        lines.append(f"| {f} | " + " | ".join(cells + bounds) + " |")
    lines.append("")
    for name, s in out["summary"].items():
        title = {"all": "all flights", "testbed": "the real testbed flights",
                 "emulator": "the AERPAW emulator flight"}.get(name, name)
        part = [r for r in out["results"] if name == "all" or r["source"] == name]
        lines += _md_summary({e: s[e] for e in ESTIMATORS if e in s}, marks, f"Error (m) over {title}",
                             bound_summary(part, marks, key="estimator"), "Cramér-Rao bound (the flights' paths)")
        if name == "all" and "default" in s:
            lines += tails_markdown({"default": s["default"]}, marks)
    return lines


# ------------------------------------------------------------------------------------------------ closed loop
def _bound_at(res: dict, mark: float) -> float:
    """The Cramér-Rao bound (m) on the rover position from the measured samples up to ``mark`` of a mission."""
    from ..core.bound import samples_crlb
    f = AFAR_FIELD.frame
    te, tn = f.to_en(res["rover"]["lat"], res["rover"]["lon"])
    return samples_crlb(res["samples"], float(te), float(tn), res["bound_model"], f,
                        until_t=(res["t0"] or 0.0) + mark)


def _closed_one(seed: int, strategy: str, marks, channel=None) -> list[dict]:
    """One mission of one strategy (the campaign's task, on this machine or on a cluster's worker):
    deterministic for (seed, strategy, channel), bit for bit wherever it runs: on one BLAS thread (a matrix
    product's rounding depends on how many threads share it; joblib's loky workers had one already)."""
    import threadpoolctl
    from ..core.strategies import filter_preset_for, make_strategy
    from ..sim.runner import draw_rover, run_mission
    rover = draw_rover(seed)
    cpu0 = time.process_time()
    with threadpoolctl.threadpool_limits(1):  # the mission and its bound (position_crlb: matrix products)
        res = run_mission(make_strategy(strategy), rover=rover, seed=seed, filter_preset=filter_preset_for(strategy),
                          mission_cfg={"marks_s": list(marks), "live_every_s": 1e9, "map_every_s": 1e9},
                          channel=channel)
        bounds = [_bound_at(res, mark) for mark in marks]
    rows = []
    from ..core.mission import mark_name
    for mark, crlb in zip(marks, bounds):
        m = res["marks"].get(mark_name(mark))
        rows.append({"mission": seed, "strategy": strategy, "mark_s": float(mark),
                     "lat": m["lat"] if m else None, "lon": m["lon"] if m else None,
                     "sigma_m": m.get("sigma_m") if m else None, "error_m": m["error_m"] if m else None,
                     "expected_error_m": m.get("expected_error_m") if m else None, "crlb_m": crlb, "rover_lat": rover[0], "rover_lon": rover[1],
                     "rover_in_drone_box": res["rover_in_drone_box"], "samples": res["filter_counts"]["samples"],
                     "accepted": res["filter_counts"]["accepted"], "wall_s": res["wall_s"], "level": "readings",
                     "channel": res["channel_model"], "channel_map": res.get("channel_map"),
                     "cpu_s": time.process_time() - cpu0})
    return rows


_CHILDREN = set()  # afar_sim processes of --iq-subset running now (and not yet told to stop)
_STOPPING = threading.Event()  # set by main() on a stop signal: the run's thread starts nothing more, writes nothing


class _Stopped(Exception):
    """The run's thread saw the stop (see _STOPPING)."""


def _check_stop() -> None:
    if _STOPPING.is_set():
        raise _Stopped


# ------------------------------------------------------------------------------------------------ campaigns
RAY_DROPPED = ("--backend ray is not supported: Ray is not a Debian package, and from PyPI it brings ray and seven "
               "more packages over Debian's (requests, packaging, protobuf, ...) into .venv; it was never run "
               "against a cluster here, so it is dropped (see the README, 'Running a campaign on a cluster'); "
               "use --backend dask")


def _channel_arg(args):
    """The campaign's channel: --channel NAME|module:Class with --channel-params (JSON text or a JSON file),
    as a config section {model: ..., parameters}; checked here (a bad name fails before any mission)."""
    from ..sim.channels import make_channel
    params = {}
    if args.channel_params:
        text = args.channel_params
        if not text.lstrip().startswith("{"):
            try:
                text = Path(text).read_text()
            except OSError as exc:
                raise ValueError(f"--channel-params {args.channel_params}: {exc}") from exc
        try:
            params = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--channel-params: not JSON ({exc})") from exc
        if not isinstance(params, dict):
            raise ValueError("--channel-params: a JSON object of the model's parameters")
    section = {"model": args.channel, **params}
    make_channel(section, (100.0, 200.0), seed=0)  # raises ChannelError naming the model
    return None if section == {"model": "afar"} else section


class Progress:
    """Missions done, rate and time left, on one line of a terminal (stderr), at most twice a second; silent
    when stderr is not a terminal (logs, CI) or when disabled."""

    def __init__(self, total: int, what: str = "tasks", *, enabled: bool = True, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(enabled) and bool(getattr(self.stream, "isatty", lambda: False)())
        self.total = int(total)
        self.what = what
        self.done = 0
        self.t0 = time.monotonic()
        self._last = -1.0

    def line(self) -> str:
        el = time.monotonic() - self.t0
        rate = self.done / el if el > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        eta = "?" if not math.isfinite(left) else (f"{left / 60:.0f} min" if left >= 90 else f"{left:.0f} s")
        return f"{self.done}/{self.total} {self.what}, {rate:.2f}/s, {eta} left"

    def update(self, k: int = 1) -> None:
        self.done += int(k)
        now = time.monotonic()
        if self.enabled and (now - self._last >= 0.5 or self.done >= self.total):
            self._last = now
            self.stream.write("\r" + self.line() + "\033[K")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\r" + self.line() + "\033[K\n")
            self.stream.flush()


def run_local(tasks, jobs: int, backend: str, progress: Progress) -> list:
    """The tasks on this machine through joblib (loky processes or threads), in order; in blocks of a few
    per worker so that the progress line moves (the workers are kept between blocks)."""
    from joblib import Parallel, delayed
    n_jobs = os.cpu_count() if jobs in (-1, 0) else max(1, int(jobs))
    block = max(4 * n_jobs, 8)
    out = []
    _check_stop()
    with Parallel(n_jobs=n_jobs, backend=backend) as par:
        for i in range(0, len(tasks), block):
            _check_stop()
            part = tasks[i:i + block]
            out += par(delayed(_closed_one)(*t) for t in part)
            progress.update(len(part))
    _check_stop()  # the workers of a stopped run may still have finished their block: it is dropped all the same
    return out


def run_on_dask(tasks, scheduler, progress: Progress, *, retries: int = 2) -> tuple[list, dict]:
    """The tasks on a dask.distributed cluster (``scheduler``: its address, e.g. tcp://HEAD:8786; None: a local
    cluster of this machine's cores). Each task is one future; a task whose worker dies is run again
    elsewhere (the scheduler reschedules it, and ``retries`` covers the task itself failing), so no mission
    is lost; results come back in the tasks' order, identical to a local run (each mission is deterministic
    in its seed)."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError as exc:
        raise ValueError(f"--backend dask needs dask.distributed ({exc}): Debian's python3-distributed, installed "
                         "by scripts/setup.sh, on this machine and on every worker") from exc
    client = Client(scheduler) if scheduler else Client(processes=True, threads_per_worker=1)
    try:
        info = client.scheduler_info()
        workers = info.get("workers", {})
        meta = {"backend": "dask", "scheduler": info.get("address"), "workers": len(workers),
                "worker_threads": int(sum(w.get("nthreads", 1) for w in workers.values()))}
        futs = [client.submit(_closed_one, *t, key=f"afar-mission-{t[0]}-{t[1]}-{i}", pure=False, retries=retries)
                for i, t in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(futs)}
        out = [None] * len(futs)
        for f in as_completed(futs):
            _check_stop()  # a stopped campaign: the client's close cancels the rest
            out[index[f.key]] = f.result()
            progress.update(1)
        return out, meta
    finally:
        client.close()


class DaskCluster:
    """A real dask.distributed cluster on this machine, as separate processes on 127.0.0.1: ``dask-scheduler``
    and ``n_workers`` ``dask-worker --nthreads 1 --no-nanny`` (a killed worker stays dead), from this
    interpreter (so the workers import afar_blocks). For the tests and bench/bench_dask.py; a real campaign
    starts them by hand on its nodes (README). ``address``; ``workers`` (the Popen objects); a context manager
    that stops them."""

    def __init__(self, n_workers: int, workdir, *, timeout_s: float = 120.0):
        import subprocess
        self.dir = Path(workdir)
        self.dir.mkdir(parents=True, exist_ok=True)
        sched_file = self.dir / "scheduler.json"
        sched_file.unlink(missing_ok=True)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        self.procs = []

        def start(args, name):
            log = open(self.dir / f"{name}.log", "w")
            p = subprocess.Popen([sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT, env=env,
                                 start_new_session=True)
            log.close()
            self.procs.append(p)
            return p
        try:
            start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                   "--scheduler-file", str(sched_file)], "scheduler")
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                try:
                    self.address = json.loads(sched_file.read_text())["address"]
                    break
                except (OSError, ValueError, KeyError):
                    time.sleep(0.2)
            else:
                raise RuntimeError(f"dask scheduler did not start: {(self.dir / 'scheduler.log').read_text()[-2000:]}")
            self.workers = [start(["distributed.cli.dask_worker", self.address, "--nthreads", "1", "--no-nanny",
                                   "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}"], f"worker{i}")
                            for i in range(int(n_workers))]
            from dask.distributed import Client
            with Client(self.address, timeout=timeout_s) as c:
                c.wait_for_workers(int(n_workers), timeout=timeout_s)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        import subprocess
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _iq_one(seed: int, strategy: str, marks) -> list[dict]:
    """The same mission (seed: rover, channel, vehicle) flown by ``afar_sim --iq``: the IQ-level twin through
    the real flowgraph (pn_sounder, sample_filter, mission_control, mavlink_bridge over loopback TCP)."""
    import subprocess
    import tempfile
    from ..core.paths import repo_dir
    _check_stop()
    with tempfile.TemporaryDirectory(prefix="afar_bench_iq_") as tmp:
        cmd = [sys.executable, str(repo_dir() / "apps" / "afar_sim"), "--iq", "--preset", strategy, "--seed",
               str(seed), "--marks", ",".join(f"{m:g}" for m in marks), "--zmq", "none", "-q", "-o", tmp]
        t0 = time.perf_counter()
        with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
            _CHILDREN.add(proc)  # a stopped bench stops it too (afar_sim stops cleanly on SIGTERM)
            try:
                out, err = proc.communicate(timeout=3600)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
            finally:
                _CHILDREN.discard(proc)
        r = subprocess.CompletedProcess(cmd, proc.returncode, out, err)
        wall = time.perf_counter() - t0
        est = Path(tmp) / "estimates.json"
        if r.returncode != 0 or not est.is_file():
            raise RuntimeError(f"afar_sim --iq --seed {seed} failed ({r.returncode}): {r.stderr[-2000:]}")
        marks_got = {m["mark_s"]: m for m in json.loads(est.read_text())["marks"]}
    rows = []
    for mark in marks:
        m = marks_got.get(float(mark))
        rows.append({"mission": seed, "strategy": strategy, "mark_s": float(mark),
                     "lat": m["lat"] if m else None, "lon": m["lon"] if m else None,
                     "sigma_m": m.get("sigma_m") if m else None, "error_m": m.get("error_m") if m else None,
                     "wall_s": wall, "level": "iq"})
    return rows


def run_closed_loop(args) -> int:
    marks = [float(m) for m in args.marks.split(",")]
    strategies = [s for s in args.strategies.split(",") if s]
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad:
        print(f"afar_bench: unknown strategy {', '.join(bad)} (have {', '.join(STRATEGIES)})", file=sys.stderr)
        return 2
    seeds = list(range(args.seed0, args.seed0 + args.missions))
    channel = _channel_arg(args)
    tasks = [(s, st, marks, channel) for s in seeds for st in strategies]
    progress = Progress(len(tasks), "missions", enabled=not args.quiet)
    if not args.quiet:
        where = f"dask at {args.scheduler or 'a local cluster'}" if args.backend == "dask" else \
            f"{args.backend} x{args.jobs}"
        print(f"afar_bench: closed loop, {len(seeds)} missions x {len(strategies)} strategies "
              f"(seeds {seeds[0]}..{seeds[-1]}) on {where}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    backend_info = {"backend": args.backend}
    if args.backend == "dask":
        per, backend_info = run_on_dask(tasks, args.scheduler, progress)
    elif args.backend == "ray":
        raise ValueError(RAY_DROPPED)
    else:
        per = run_local(tasks, args.jobs, args.backend, progress)
    progress.close()
    rows = [r for rs in per for r in rs]
    wall = time.perf_counter() - t0
    iq_rows = []
    if args.iq_subset:
        t1 = time.perf_counter()
        iq_rows = [r for s in seeds[: args.iq_subset] for r in _iq_one(s, "default", marks)]
        iq_wall = time.perf_counter() - t1
    summary = summarize([r for r in rows if r["error_m"] is not None], "strategy", marks)
    bound = bound_summary(rows, marks)
    targets = _targets(summary, bound, marks, wall, len(seeds))
    task_cpu = sum(r["cpu_s"] for r in rows if r.get("cpu_s") is not None and r["mark_s"] == marks[0])
    out = {"kind": "closed-loop", "missions": len(seeds), "seeds": seeds, "strategies": strategies,
           "channel": channel, "marks_s": marks, "results": rows, "summary": summary, "bound_default": bound,
           "targets": targets, "wall_s": wall, "jobs": args.jobs, "cpus": os.cpu_count(), **backend_info,
           "throughput": {"tasks": len(tasks), "wall_s": wall, "tasks_per_s": len(tasks) / max(wall, 1e-9),
                          "task_cpu_s": task_cpu, "tasks_per_cpu_s": len(tasks) / max(task_cpu, 1e-9)}}
    if iq_rows:
        out["iq_subset"] = {"results": iq_rows, "wall_s": iq_wall,
                            "summary": summarize([r for r in iq_rows if r["error_m"] is not None], "strategy", marks),
                            "readings_same_seeds": summarize([r for r in rows if r["strategy"] == "default"
                                                              and r["mission"] in seeds[: args.iq_subset]],
                                                             "strategy", marks)}
    _write_json(args.out, out)
    md = closed_markdown(out)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text("\n".join(md) + "\n")
    if args.cdf:
        plot_cdf(out, args.cdf)
    if not args.quiet:
        print("\n".join(md))
    return 0


def bound_summary(rows, marks, key: str = "strategy") -> dict:
    """{mark: {n, mean, median, p90}} of the Cramér-Rao bound along the default's paths (finite ones)."""
    bound = {}
    for mark in marks:
        b = np.array([r["crlb_m"] for r in rows if r[key] == "default" and r["mark_s"] == mark
                      and r.get("crlb_m") is not None], float)
        b = b[np.isfinite(b)]
        if b.size:
            bound[f"{mark:g}"] = {"n": int(b.size), "mean": float(b.mean()), "median": float(np.median(b)),
                                  "p90": float(np.percentile(b, 90))}
    return bound


def _targets(summary, bound, marks, wall, n) -> dict:
    d, p = summary.get("default", {}), summary.get("paper", {})
    t = {}
    for m in marks:
        k = f"{m:g}"
        if k in d and k in p:
            t[f"mean_ratio_paper_over_default_{k}"] = p[k]["mean"] / max(d[k]["mean"], 1e-9)
        if k in d and k in bound:
            t[f"median_over_bound_{k}"] = d[k]["median"] / max(bound[k]["median"], 1e-9)
        if k in d:
            t[f"default_median_{k}"] = d[k]["median"]
    t["wall_s_per_100_missions"] = wall * 100.0 / max(n, 1)
    return t


def closed_markdown(out) -> list[str]:
    marks = out["marks_s"]
    ch = (out.get("channel") or {}).get("model", "afar")
    lines = _md_summary(out["summary"], marks, f"Closed loop on the reading-level twin, channel {ch}: error (m) over "
                        f"{out['missions']} missions (rover uniform in the rover box)", out.get("bound_default"))
    lines += tails_markdown(out["summary"], marks)
    lines += class_markdown(out)
    lines += map_markdown(out)
    lines += [protocol_line(out["seeds"]), ""]
    t = out["targets"]
    lines.append("| target | value |")
    lines.append("| --- | --- |")
    for k, v in t.items():
        lines.append(f"| {k} | {v:.2f} |")
    lines.append("")
    cal = [(st, m, v) for st, per in out["summary"].items() for m, v in per.items() if "over_2sigma" in v]
    if cal:
        lines += ["| sigma_m calibration | mark | error > sigma_m | error > 2 sigma_m |", "| --- | --- | --- | --- |"]
        lines += [f"| {st} | {m} s | {v['over_sigma']:.0%} | {v['over_2sigma']:.0%} |" for st, m, v in cal]
        lines += ["", "(for a 2-D Gaussian error and sigma_m its RMS: 37 % and 1.8 %)", ""]
    lines.append(f"Wall time: {out['wall_s']:.0f} s for {out['missions']} missions x {len(out['strategies'])} "
                 f"strategies on {out['jobs']} jobs ({out['cpus']} CPUs).")
    tp = out.get("throughput")
    if tp:
        lines.append(f"Throughput ({out.get('backend', 'loky')}): {tp['tasks_per_s']:.3f} missions/s of wall time; "
                     f"{tp['tasks_per_cpu_s']:.3f} missions per CPU-second of the mission processes "
                     f"({tp['task_cpu_s'] / max(tp['tasks'], 1):.2f} CPU-s per mission).")
    if "iq_subset" in out:
        iq = out["iq_subset"]
        lines.append("")
        lines += _md_summary({"default (IQ-level twin)": iq["summary"].get("default", {}),
                              "default (reading-level, same seeds)": iq["readings_same_seeds"].get("default", {})},
                             marks, f"IQ-level re-run of {len({r['mission'] for r in iq['results']})} missions")
        # mission by mission: the same seed (rover, channel, vehicle) at both levels
        rl = {(r["mission"], r["mark_s"]): r["error_m"] for r in out["results"] if r["strategy"] == "default"}
        hdr = " | ".join(f"{lvl} {m:g} s" for m in marks for lvl in ("readings", "IQ"))
        lines += ["| mission | " + hdr + " |", "| --- |" + " --- |" * (2 * len(marks))]
        for s in sorted({r["mission"] for r in iq["results"]}):
            iqe = {r["mark_s"]: r["error_m"] for r in iq["results"] if r["mission"] == s}
            cells = [_fmt(v) for m in marks for v in (rl.get((s, float(m))), iqe.get(float(m)))]
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


TUNING_SEEDS = range(3000, 3200)   # the default's values were chosen on these only (bench/tune_planner.py)


def protocol_line(seeds) -> str:
    """Whether a campaign's seeds are out of sample for the default's tuning (README, "The presets")."""
    seeds = list(seeds)
    inside = sum(1 for s in seeds if s in TUNING_SEEDS)
    if inside:
        return (f"Protocol: {inside} of these {len(seeds)} seeds are in the tuning set 3000..3199, on which the "
                "default's values were chosen: IN SAMPLE, not a headline figure.")
    return (f"Protocol: seeds {seeds[0]}..{seeds[-1]} are outside the tuning set 3000..3199: no value of the default "
            "was chosen on them (out of sample).")


def tails_markdown(summary: dict, marks) -> list[str]:
    """The tail of each strategy's errors (max, count > 100 m) and, where the estimate gives one, the mean of
    its own expected error E[distance] beside the mean error."""
    lines = ["| strategy | mark | max error | > 100 m | mean E[distance] (the estimate's own) |",
             "| --- | --- | --- | --- | --- |"]
    for name, per in summary.items():
        for m in marks:
            v = per.get(f"{m:g}")
            if v is None or "max" not in v:
                continue
            x = v.get("expected_error_mean")
            lines.append(f"| {name} | {m:g} s | {v['max']:.1f} | {v['over_100m']} of {v['n']} | "
                         f"{'-' if x is None else f'{x:.1f}'} |")
    return lines + [""]


def class_markdown(out) -> list[str]:
    """The default's errors and its paths' Cramér-Rao bound by where the rover is: inside the drone box (the
    drone can fly over it) or outside it (the rover box reaches ~110 m north of the drone box: the drone can
    only come as near as the box's edge, and the bound there grows with the distance to the edge)."""
    marks = out["marks_s"]
    rows = [r for r in out["results"] if r["strategy"] == "default" and r["error_m"] is not None
            and r.get("rover_in_drone_box") is not None]
    if not rows:
        return []
    lines = ["| rover | missions | " + " | ".join(f"mean / median / p90 @ {m:g} s | > 100 m @ {m:g} s | bound mean / "
                                                  f"median @ {m:g} s" for m in marks) + " |",
             "| --- | --- |" + " --- | --- | --- |" * len(marks)]
    for inside, name in ((True, "inside the drone box"), (False, "outside the drone box")):
        part = [r for r in rows if bool(r["rover_in_drone_box"]) == inside]
        if not part:
            continue
        summ = summarize(part, "strategy", marks).get("default", {})
        bnd = bound_summary(part, marks)
        cells = []
        for m in marks:
            v, b = summ.get(f"{m:g}"), bnd.get(f"{m:g}")
            cells += ["-", "-"] if v is None else [f"{v['mean']:.1f} / {v['median']:.1f} / {v['p90']:.1f}",
                                                   f"{v['over_100m']}"]
            cells.append("-" if b is None else f"{b['mean']:.1f} / {b['median']:.1f}")
        lines.append(f"| {name} | {len({r['mission'] for r in part})} | " + " | ".join(cells) + " |")
    return lines + [""]


def map_markdown(out) -> list[str]:
    """Each strategy's mean and median error by the map a ``field`` channel's missions flew, when they flew
    several (a set of ray-traced scenes, or the example's shadowing draws): how much a campaign's figure owes
    to one map. Nothing for one map or another model."""
    marks = out["marks_s"]
    rows = [r for r in out["results"] if r.get("channel_map") and r["error_m"] is not None]
    maps = sorted({r["channel_map"] for r in rows})
    if len(maps) < 2:
        return []
    strategies = [s for s in out["strategies"] if any(r["strategy"] == s for r in rows)]
    lines = ["| map | missions | " + " | ".join(f"{s} mean / median @ {m:g} s" for s in strategies for m in marks)
             + " |", "| --- | --- |" + " --- |" * (len(strategies) * len(marks))]
    for mp in maps:
        part = [r for r in rows if r["channel_map"] == mp]
        cells = []
        for s in strategies:
            for m in marks:
                e = [r["error_m"] for r in part if r["strategy"] == s and r["mark_s"] == m]
                cells.append(f"{np.mean(e):.1f} / {np.median(e):.1f}" if e else "-")
        lines.append(f"| {Path(mp).name} | {len({r['mission'] for r in part})} | " + " | ".join(cells) + " |")
    return lines + [""]


def _fmt(v) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.1f}"


def plot_cdf(out, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    marks = out["marks_s"]
    fig, axes = plt.subplots(1, len(marks), figsize=(6 * len(marks), 4.5), squeeze=False)
    for ax, mark in zip(axes[0], marks):
        for st in out["strategies"]:
            e = np.sort([r["error_m"] for r in out["results"] if r["strategy"] == st and r["mark_s"] == mark
                         and r["error_m"] is not None])
            if e.size:
                ax.step(e, np.arange(1, e.size + 1) / e.size, where="post", label=st)
        b = np.sort([r["crlb_m"] for r in out["results"] if r["strategy"] == "default" and r["mark_s"] == mark
                     and np.isfinite(r["crlb_m"])])
        if b.size:
            ax.step(b, np.arange(1, b.size + 1) / b.size, where="post", ls="--", color="k", label="CRLB (default's paths)")
        ax.set_xscale("log")
        ax.set_xlabel("error (m)")
        ax.set_ylabel("fraction of missions")
        ax.set_title(f"{mark:g} s after takeoff")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_json(path, obj):
    from ..core.jsonlog import _jsonable
    if not path:
        return
    _check_stop()  # a stopped run writes no results, not even ones that were complete when the stop came
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".part")  # whole or not at all: a stop mid-write leaves no half file
    tmp.write_text(json.dumps(_jsonable(obj), indent=1, allow_nan=False))
    os.replace(tmp, p)


def _latlon_arg(text: str, what: str) -> tuple[float, float]:
    try:
        lat, lon = (float(v) for v in str(text).split(","))
    except ValueError:
        raise ValueError(f"{what} must be LAT,LON in degrees, got {text!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
        raise ValueError(f"{what} must be LAT,LON in degrees, got {text!r}")
    return lat, lon


def run_calibration(args) -> int:
    """The two-altitude calibration flight (core/calibration.py): ``plan`` writes its waypoints, ``fit``
    analyses a flown record over a known transmitter, ``twin`` flies the plan on the reading-level twin and
    analyses that."""
    from ..core import calibration as C
    try:
        alts = tuple(float(a) for a in args.alts.split(","))
    except ValueError:
        raise ValueError(f"--alts must be two altitudes in metres, e.g. 40,100; got {args.alts!r}") from None
    if args.action in ("plan", "twin"):
        if args.action == "twin" and args.rover is None:
            from ..sim.runner import draw_rover
            rover = tuple(float(v) for v in draw_rover(args.seed))
        elif args.rover is None:
            raise ValueError("calibration plan needs --rover LAT,LON (where the transmitter is placed)")
        else:
            rover = _latlon_arg(args.rover, "--rover")
        wps = C.two_altitude_plan(*rover, alts_m=alts, half_m=args.half_m)
        if args.action == "plan":
            C.write_qgc_wpl(args.out, wps, AFAR_FIELD.launch)
            if not args.quiet:
                print(f"afar_bench: {len(wps)} waypoints at {alts[0]:g} / {alts[1]:g} m over {rover[0]:.6f}, "
                      f"{rover[1]:.6f} -> {args.out} (QGC WPL 110)")
            return 0
        import threadpoolctl

        from ..core.strategies import WaypointStrategy
        from ..sim.runner import run_mission
        with threadpoolctl.threadpool_limits(1):
            res = run_mission(WaypointStrategy(wps, name="calibration"), rover=rover, seed=args.seed,
                              mission_cfg={"marks_s": [600.0], "live_every_s": 1e9, "map_every_s": 1e9})
        samples, truth, source = res["samples"], rover, f"twin seed {args.seed}"
    else:
        from ..core import flightlog
        from ..core.mission_record import read_samples_csv
        from ..core.offline import filter_record
        if args.record is None:
            raise ValueError("calibration fit needs the flight record (CSV) or an app's samples.csv")
        given = _latlon_arg(args.truth, "--truth") if args.truth else None
        try:
            with open(args.record, encoding="utf-8") as fh:
                header = fh.readline()
        except OSError as exc:
            raise ValueError(f"{args.record}: {exc.strerror or exc}") from None
        if {"kind", "accepted", "t_end"} <= {h.strip() for h in header.strip().split(",")}:
            # an app's samples.csv (afar_rx_usrp --dry-run while the pilot flies the plan, afar_sim): the filter
            # already ran; the transmitter's position is the operator's to give
            if given is None:
                raise ValueError(f"{args.record}: a samples file holds no transmitter position: give --truth LAT,LON")
            samples, truth = read_samples_csv(args.record), given
        else:
            rec = flightlog.read_flight(args.record, truth=given)
            if rec.truth is None:
                raise ValueError(f"{args.record}: no transmitter position (give --truth LAT,LON)")
            samples, _ = filter_record(rec, "default")
            truth = tuple(rec.truth)
        source = str(args.record)
    try:
        out = C.analyse_two_altitude(samples, truth)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    out["source"], out["truth"] = source, list(truth)
    _write_json(args.out, out)
    if not args.quiet:
        print("\n".join(C.describe(out)))
    return 0


def main(argv=None) -> int:
    from ..core.paths import testbed_dir
    from .common import EXIT_STATUS, StopFlag, children_ignore_stop_signals, stopped_line
    ap = argparse.ArgumentParser(prog="afar_bench", description=__doc__.split("\n")[0], epilog=EXIT_STATUS)
    sub = ap.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("offline", help="every flight record of a folder through max, mle, paper and default")
    o.add_argument("dir", nargs="?", default=None, help="folder of flight records (default: the shared testbed)")
    o.add_argument("-o", "--out", required=True, help="RESULTS.json")
    o.add_argument("--md", help="also write the tables as Markdown here")
    o.add_argument("--marks", default="180,600")
    o.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    o.add_argument("-q", "--quiet", action="store_true")
    c = sub.add_parser("closed-loop", help="N missions on the reading-level twin, every strategy")
    c.add_argument("--missions", type=int, default=100)
    c.add_argument("--seed0", type=int, default=1000, help="first seed (missions use seed0 .. seed0+N-1)")
    c.add_argument("--strategies", default=",".join(STRATEGIES))
    c.add_argument("--marks", default="180,600")
    c.add_argument("-o", "--out", required=True, help="RESULTS.json")
    c.add_argument("--md", help="also write the tables as Markdown here")
    c.add_argument("--cdf", help="write the CDF plot (PNG) here")
    c.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel workers (joblib)")
    c.add_argument("--channel", default="afar", metavar="NAME|module:Class",
                   help="channel model of the twin: afar (default), free-space-clipping, two-ray, field, or a class")
    c.add_argument("--channel-params", default=None, metavar="JSON|FILE",
                   help="the channel model's parameters (a JSON object, or a JSON file)")
    c.add_argument("--backend", default="loky", choices=("loky", "threading", "dask", "ray"),
                   help="loky/threading: this machine (joblib); dask: a dask.distributed cluster (--scheduler); "
                        "ray: not supported (an error says why)")
    c.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="dask scheduler address for --backend dask (e.g. tcp://HEAD:8786; default: a local cluster)")
    c.add_argument("--iq-subset", type=int, default=0, help="re-fly this many missions on the IQ-level twin")
    c.add_argument("-q", "--quiet", action="store_true")
    k = sub.add_parser("calibration", help="the two-altitude calibration flight: plan it, fit a flown record, "
                                           "or fly it on the twin")
    k.add_argument("action", choices=("plan", "fit", "twin"))
    k.add_argument("record", nargs="?", default=None, help="fit: the flight record (CSV, the testbed's format)")
    k.add_argument("--rover", default=None, metavar="LAT,LON", help="plan / twin: where the transmitter is")
    k.add_argument("--truth", default=None, metavar="LAT,LON",
                   help="fit: the transmitter's position (default: from the JSON beside the record)")
    k.add_argument("--alts", default="40,100", help="the two altitudes (m), within the field's limits")
    k.add_argument("--half-m", type=float, default=120.0, help="each line of the cross, either side of the rover")
    k.add_argument("--seed", type=int, default=1, help="twin: the channel's seed (and the rover's without --rover)")
    k.add_argument("-o", "--out", required=True, help="plan: the .waypoints file; fit / twin: the RESULTS.json")
    k.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.cmd == "closed-loop" and args.missions < 1:
        ap.error("--missions must be at least 1")
    if args.cmd == "offline" and args.dir is None:
        args.dir = testbed_dir()
    work = {"offline": run_offline, "closed-loop": run_closed_loop, "calibration": run_calibration}[args.cmd]
    box = {}

    def _work():
        try:
            box["rc"] = work(args)
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            box["exc"] = exc

    # The run in a thread of its own, the main thread waiting for it or a stop signal: a signal is never raised
    # into joblib's (or the fork's) code. On a stop the workers are ended, and what was computed is dropped.
    # joblib (and loky, which _end_workers needs) imported here, before the run's thread imports it too: a stop
    # arriving while that thread is halfway through importing joblib would otherwise import it a second time
    # from this thread (ImportError: partially initialized module)
    import joblib  # noqa: F401
    from joblib.externals.loky import reusable_executor  # noqa: F401
    _STOPPING.clear()
    # the workers leave the stop to this process: a signal to the group must not reach one mid-import
    with children_ignore_stop_signals(), StopFlag(prog="afar_bench") as stop:
        th = threading.Thread(target=_work, name="afar-bench-run")
        th.start()
        while th.is_alive():
            if stop.wait(0.2):
                # until the run's thread ends: workers it was starting as the signal came are ended as well
                _STOPPING.set()
                _end_workers()
                th.join(0.2)
    if stop:
        print(f"{stopped_line('afar_bench', stop)}: no results written", file=sys.stderr)
        return 0
    exc = box.get("exc")
    if isinstance(exc, (ValueError, FileNotFoundError)):
        print(f"afar_bench: {exc}", file=sys.stderr)
        return 2
    if exc is not None:
        raise exc
    return box["rc"]


def _end_workers():
    """End joblib's worker processes and the afar_sim runs of --iq-subset (a stopped run)."""
    import logging

    from joblib.externals.loky import reusable_executor
    # the futures still queued fail on purpose now: loky's "exception calling callback" tracebacks say nothing
    logging.getLogger("concurrent.futures").disabled = True
    ex = getattr(reusable_executor, "_executor", None)
    if ex is not None:
        ex.shutdown(wait=False, kill_workers=True)
    for proc in list(_CHILDREN):
        _CHILDREN.discard(proc)  # told once: afar_sim takes a second SIGTERM, later than 2 s, as "exit at once"
        proc.terminate()


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""The whole chain at wall-clock speed: `afar_sim --iq --realtime` missions, the twin's samples made at 2 Msps by a
producer that does not wait and dropped (as a B210 overflows) when the sounder, mission, map, bridge or emulator
fall behind. Target: zero samples lost over a whole 10-minute mission, also with the rover far outside the drone
box (the pilot absent for minutes: the sounder's slowest regime), each reading's time within one PN period.

    .venv/bin/python bench/bench_realtime.py [--out out/bench] [--minutes 10] [--scenario inside|far|both|none]
                                             [--busy N] [--no-twin-speed]

First the twin's IQ synthesis as the producer thread runs it (CPU time, against real time: 2 Msps).
Per scenario: overflows, samples lost (dropped by the ring) and skipped (the twin itself late), readings against
the PN periods delivered, reading latency (the mission clock when a reading arrives less its time t: p50/p99/max),
and the CPU the mission used (the app and its sounder process: getrusage of the children, in cores = CPU s / wall
s), next to the baseline of real time itself (2 Msps, one second of samples per second of wall time) and the
machine's load average meanwhile (the machine is shared: a load far above its 2 cores starves any real-time
chain, and then the losses measure the machine, not the chain). Writes out/bench/realtime.json."""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = REPO / ".venv" / "bin" / "python"
PERIOD_SAMPLES = 4095 * 16
FS = 2e6

SCENARIOS = {
    # the default rover draw of seed 1, in the rover box: pilot present most of the flight
    "inside": {"rover": None, "seed": 1},
    # ~1.1 km north-east of the drone box: the pilot is never heard (pure noise, minutes of it)
    "far": {"rover": "35.7360,-78.6900", "seed": 3},
}


def _git(*args):
    try:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=10).stdout.strip()
    except OSError:
        return ""


def run_one(name, minutes, out_root):
    sc = SCENARIOS[name]
    out = out_root / f"realtime_{name}"
    cfg = {"mission": {"marks_s": [min(180.0, minutes * 60 * 0.3), minutes * 60.0]}}
    cfg_path = out_root / f"realtime_{name}.json"
    cfg_path.write_text(json.dumps(cfg))
    cmd = [str(PY), str(REPO / "apps" / "afar_sim"), "--iq", "--realtime", "--seed", str(sc["seed"]), "--zmq", "none",
           "-q", "-o", str(out), "--config", str(cfg_path)]
    if sc["rover"]:
        cmd += ["--rover", sc["rover"]]
    loads = []
    stop = threading.Event()

    def sample_load():
        while not stop.wait(5.0):
            loads.append(os.getloadavg()[0])
    th = threading.Thread(target=sample_load, daemon=True)
    th.start()
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.monotonic()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=minutes * 60 * 3 + 600)
    wall = time.monotonic() - w0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    stop.set()
    th.join()
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return {"scenario": name, "error": f"no summary (exit {res.returncode}): {res.stderr[-1500:]}"}
    st = s["stats"]
    rt = st.get("realtime") or {}
    periods = rt.get("delivered", 0) // PERIOD_SAMPLES
    r = {"scenario": name, "rover": s["rover"], "seed": s["seed"], "exit": res.returncode, "done": s["done"],
         "mission_s": st.get("sim_s"), "wall_s": wall, "overflows": rt.get("overflows"),
         "lost_samples": rt.get("lost_samples"), "late_samples": rt.get("late_samples"),
         "sounder_gaps": rt.get("sounder_gaps"), "delivered_samples": rt.get("delivered"),
         "periods_delivered": periods, "readings": st.get("readings"),
         "readings_missing": periods - (st.get("readings") or 0),
         "latency_p50_ms": 1e3 * rt.get("latency_p50_s", float("nan")),
         "latency_p99_ms": 1e3 * rt.get("latency_p99_s", float("nan")),
         "latency_max_ms": 1e3 * rt.get("latency_max_s", float("nan")),
         "latency_min_ms": 1e3 * rt.get("latency_min_s", float("nan")),
         "late_readings_over_1p5_periods": rt.get("late_readings"),
         "time_error_max_us": 1e6 * rt.get("time_error_max_s", float("nan")),
         "time_errors_over_1us": rt.get("time_errors_over_1us"),
         "readings_outside_their_segment": rt.get("readings_outside_their_segment"),
         "ring_capacity": rt.get("ring_capacity"), "ring_max_fill": rt.get("ring_max_fill"),
         "twin_thread_core_fraction": rt.get("twin_cpu_fraction"),
         "cpu_s_app_and_sounder": cpu, "cores_used": cpu / wall if wall > 0 else None,
         "real_time_baseline_msps": FS / 1e6,
         "stream_samples": (rt.get("delivered", 0) + (rt.get("lost_samples") or 0) + (rt.get("late_samples") or 0)),
         "load_avg_mean": sum(loads) / len(loads) if loads else os.getloadavg()[0],
         "load_avg_max": max(loads) if loads else os.getloadavg()[0],
         "marks": [{"mark": m["mark"], "error_m": m.get("error_m")} for m in s.get("marks", [])]}
    return r


def twin_speed(seconds=20.0, chunk=16384):
    """The IQ twin's synthesis as the realtime producer thread runs it (chunks of 16384, the channel following a
    vehicle's true state), in CPU time of this thread: Msps and x real time (the baseline: 2 Msps), rover near
    (pilot present) and far (absent)."""
    sys.path.insert(0, str(REPO / "python"))
    from afar_blocks.core.clock import SimClock
    from afar_blocks.sim.twin_iq import IqTwin
    from afar_blocks.sim.vehicle import VehicleSim
    veh = VehicleSim("tcp:127.0.0.1:0", clock=SimClock(0.0), seed=1)
    for _ in range(200):
        veh.step()
    out = {}
    for name, rover in (("near", (35.72806709, -78.69730398)), ("far", (35.7360, -78.6900))):
        tw = IqTwin(*rover, seed=1, truth=veh.state_at)
        tw.generate(chunk)
        n, c0, w0 = 0, time.thread_time(), time.perf_counter()
        while n < seconds * FS:
            tw.generate(chunk)
            n += chunk
        cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
        out[name] = {"samples": n, "cpu_s": cpu, "wall_s": wall, "msps_cpu": n / cpu / 1e6,
                     "x_real_time_cpu": n / cpu / FS, "core_fraction_at_1x": cpu / (n / FS)}
        print(f"  IQ twin synthesis ({name} rover, chunks of {chunk}): {n / cpu / 1e6:.2f} Msps on one core (CPU time; wall "
              f"{n / wall / 1e6:.2f}), x{n / cpu / FS:.1f} the real-time baseline of 2 Msps: "
              f"{100 * cpu / (n / FS):.0f} % of a core at 1x", flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(REPO / "out" / "bench"))
    p.add_argument("--minutes", type=float, default=10.0, help="search length of each mission (default 10)")
    p.add_argument("--scenario", choices=("inside", "far", "both", "none"), default="both",
                   help="which missions to fly ('none': only the twin's synthesis speed)")
    p.add_argument("--busy", type=int, default=0, metavar="N",
                   help="N busy processes (a Python loop each, at this process's priority) beside each mission: a "
                        "realistic background load, e.g. 1 on a 2-core machine (default 0)")
    p.add_argument("--no-twin-speed", action="store_true", help="skip the twin's synthesis measurement")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = {"both": ["inside", "far"], "none": []}.get(a.scenario, [a.scenario])
    results = []
    print("bench_realtime: the twin's synthesis in the producer thread", flush=True)
    twin = {} if a.no_twin_speed else {f"chunk_{c}": twin_speed(chunk=c) for c in (65536, 16384)}
    runs = out / "realtime_runs"  # each mission's log, readings and summary kept, to find where a loss came from
    runs.mkdir(parents=True, exist_ok=True)
    for n in names:
        print(f"bench_realtime: {n}: a {a.minutes:g}-minute mission on the wall clock ...", flush=True)
        busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.busy)]
        try:
            r = run_one(n, a.minutes, runs)
        finally:
            for b in busy:  # only the processes started here, by their own handle
                b.kill()
                b.wait()
        r["busy_processes"] = a.busy
        results.append(r)
        if "error" in r:
            print(f"  {n}: {r['error']}")
            continue
        frac = r["delivered_samples"] / r["stream_samples"] if r["stream_samples"] else float("nan")
        r["delivered_fraction"] = frac
        print(f"  {n}: {r['mission_s']:.0f} s mission in {r['wall_s']:.0f} s wall; of the "
              f"{r['stream_samples'] / FS:.1f} s of samples a B210 would have made at "
              f"{r['real_time_baseline_msps']:.0f} Msps (the baseline: real time), {100 * frac:.3f} % reached "
              f"the sounder; {r['overflows']} overflows, "
              f"{r['lost_samples']} samples lost, {r['late_samples']} made late; readings {r['readings']} of "
              f"{r['periods_delivered']} periods; latency p50 {r['latency_p50_ms']:.0f} ms p99 "
              f"{r['latency_p99_ms']:.0f} ms max {r['latency_max_ms']:.0f} ms (min {r['latency_min_ms']:.0f} ms); "
              f"time error max {r['time_error_max_us']:.3f} us ({r['time_errors_over_1us']} over 1 us, "
              f"{r['readings_outside_their_segment']} outside their segment); "
              f"CPU {r['cores_used']:.2f} cores (twin thread {100 * (r['twin_thread_core_fraction'] or 0):.0f} %"
              f" of a core); load average {r['load_avg_mean']:.1f} (max {r['load_avg_max']:.1f}) on "
              f"{os.cpu_count()} cores ({a.busy} busy processes of the bench's own); marks {r['marks']}", flush=True)
    doc = {"bench": "realtime", "minutes": a.minutes, "commit": _git("rev-parse", "--short", "HEAD"),
           "branch": _git("rev-parse", "--abbrev-ref", "HEAD"), "cpu_count": os.cpu_count(),
           "unix_time": time.time(), "twin_synthesis": twin, "load_avg": os.getloadavg()[0],
           "results": results}
    (out / ("realtime.json" if names else "realtime_twin.json")).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out / ('realtime.json' if names else 'realtime_twin.json')}")
    return 0 if all(r.get("lost_samples") == 0 and r.get("late_samples") == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())

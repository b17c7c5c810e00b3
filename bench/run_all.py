"""`make bench`: every benchmark of gr-afar in one run, figures and JSON in out/bench/.

    .venv/bin/python bench/run_all.py [--out out/bench] [--missions 100] [--iq-subset 3] [--quick]

Runs, one after the other (each measures its own baseline side by side in the same run): the sounder against
an AERPAW-style reference chain, the radio map against the paper's per-sample scikit-learn refit, the MAVLink
bridge's latency and the emulator's speed, the twins' speed and their match, then the localization benchmarks
(the Cramér-Rao bound by rover position for paths inside the drone box, offline on the real flight records,
closed loop on the twin with the Cramér-Rao bound).
"""
import argparse
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def run(name, cmd):
    print(f"\n=== {name}: {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    rc = subprocess.call(cmd, cwd=REPO)
    print(f"=== {name}: exit {rc} in {time.perf_counter() - t0:.0f} s", flush=True)
    return rc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "bench"))
    ap.add_argument("--missions", type=int, default=100)
    ap.add_argument("--iq-subset", type=int, default=3, help="closed-loop missions re-flown on the IQ-level twin")
    ap.add_argument("--quick", action="store_true", help="shorter runs (a smoke test of the benchmarks)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    q = a.quick
    steps = [
        ("sounder", [PY, "bench/bench_sounder.py", "--out", str(out)] + (["--periods", "30"] if q else [])),
        ("radio map", [PY, "bench/bench_radio_map.py", "-o", str(out / "radio_map.json")]
         + (["--updates", "10", "--paper-updates", "2"] if q else [])),
        ("mavlink", [PY, "bench/bench_mavlink.py", "--out", str(out)] + (["--seconds", "5"] if q else [])),
        ("twin", [PY, "bench/bench_twin.py", "--out", str(out), "--match"] + (["--iq-seconds", "2"] if q else [])),
        ("bound geometry", [PY, "bench/bound_geometry.py", "--md", str(out / "bound_geometry.md")]),
        ("offline", [PY, "apps/afar_bench", "offline", "-o", str(out / "offline.json"), "--md", str(out / "offline.md")]),
        ("closed loop", [PY, "apps/afar_bench", "closed-loop", "--missions", str(5 if q else a.missions),
                         "-o", str(out / "closed_loop.json"), "--md", str(out / "closed_loop.md"),
                         "--cdf", str(out / "closed_loop_cdf.png"), "--iq-subset", str(0 if q else a.iq_subset)]),
    ]
    failed = [name for name, cmd in steps if run(name, cmd) != 0]
    if failed:
        print(f"\nbenchmarks that failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    print(f"\nall benchmarks done; figures in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

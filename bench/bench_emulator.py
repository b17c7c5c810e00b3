"""The emulator beside ArduCopter 4.5.6 SITL: readiness delay, take-off times, message rates, in one run.

    .venv/bin/python bench/bench_emulator.py [--speedup 10]

Profiles the SITL captures (../shared/data/ardupilot-sitl/*.tlog) and the same ground-station sequences run
against afar_vehicle_sim (in-process, K x real time, loopback TCP, plain pymavlink; what the vehicle sent taken
at its socket, as the captures' tap took SITL's), prints a table and the
ratios, and writes out/bench/emulator.json. Times are seconds since the vehicle booted (SITL: since its first
heartbeat, which it sends when the client connects); rates are Hz in the flight window (40 m reached -> LAND/RTL).
The wall and CPU time of each emulator run are printed too (CPU: process time of this process, which runs both
the emulator's thread and the script).
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from afar_blocks.sim import capture_profile as cp
from afar_blocks.sim import gcs_check

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "ardupilot-sitl"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/ardupilot-sitl")
HOME = (35.727436, -78.696587, 0.0, 0.0)
RUNS = (("gcs-guided-check", gcs_check.guided_check), ("fence", gcs_check.fence_check),
        ("gcs-failsafe", gcs_check.failsafe_check))
SHOWN = ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "GPS_RAW_INT", "EKF_STATUS_REPORT",
         "VFR_HUD", "SYSTEM_TIME", "BATTERY_STATUS", "FENCE_STATUS", "POSITION_TARGET_GLOBAL_INT")


def row(p: cp.Profile) -> dict:
    fl = p.rates.get("flight", {})
    return {"readiness_s": p.readiness_s, "armed_to_38m_s": p.arm_to_alt_s, "takeoff_to_38m_s": p.takeoff_to_alt_s,
            "types": len(p.types), "types_at_4hz_in_flight": sum(1 for r in fl.values() if abs(r - 4.0) < 0.25),
            "rates_flight": {k: round(fl.get(k, 0.0), 2) for k in SHOWN}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=10.0)
    args = ap.parse_args(argv)
    out = {"speedup": args.speedup, "captures": {}}
    for name, script in RUNS:
        cap = cp.profile(cp.load_tlog(DATA / f"{name}.tlog"))
        emu, res, _, _, wall, cpu = gcs_check.run_on_emulator(script, args.speedup, home=HOME, seed=1)
        out["captures"][name] = {"sitl": row(cap), "emulator": row(emu), "emulator_wall_s": round(wall, 2),
                                 "emulator_cpu_s": round(cpu, 2), "passed": bool(res.get("passed"))}
    print(f"{'capture':18s} {'':9s} {'ready s':>8s} {'arm->38m':>9s} {'TO->38m':>8s} {'types':>6s} {'@4Hz':>5s}")
    for name, d in out["captures"].items():
        for who in ("sitl", "emulator"):
            r = d[who]
            print(f"{name:18s} {who:9s} {r['readiness_s']:8.1f} {r['armed_to_38m_s']:9.1f} "
                  f"{r['takeoff_to_38m_s']:8.1f} {r['types']:6d} {r['types_at_4hz_in_flight']:5d}")
        s, e = d["sitl"], d["emulator"]
        print(f"{'':18s} {'ratio':9s} {e['readiness_s'] / s['readiness_s']:8.3f} "
              f"{e['armed_to_38m_s'] / s['armed_to_38m_s']:9.3f} {e['takeoff_to_38m_s'] / s['takeoff_to_38m_s']:8.3f}"
              f"   (emulator run: {d['emulator_wall_s']} s wall, {d['emulator_cpu_s']} s CPU)")
    print("\nflight-window rates, Hz (SITL / emulator):")
    for k in SHOWN:
        cells = [f"{d['sitl']['rates_flight'][k]:.2f}/{d['emulator']['rates_flight'][k]:.2f}"
                 for d in out["captures"].values()]
        print(f"  {k:28s} " + "  ".join(f"{c:>11s}" for c in cells))
    ready = [d["emulator"]["readiness_s"] / d["sitl"]["readiness_s"] for d in out["captures"].values()]
    out["readiness_ratio_median"] = statistics.median(ready)
    dest = REPO / "out" / "bench"
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "emulator.json").write_text(json.dumps(out, indent=1))
    print(f"\nreadiness ratio emulator/SITL (median) {out['readiness_ratio_median']:.3f}; "
          f"wrote {dest / 'emulator.json'}")


if __name__ == "__main__":
    main()

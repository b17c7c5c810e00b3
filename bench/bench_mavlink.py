#!/usr/bin/env python3
"""MAVLink bridge and vehicle emulator figures: telemetry latency at 10 Hz and the emulator's speed.

    .venv/bin/python bench/bench_mavlink.py [--out out/bench] [--seconds 20]

1. Telemetry latency, in real time (WallClock), 10 Hz streams over TCP on 127.0.0.1: from the instant the
   emulator puts a GLOBAL_POSITION_INT on the socket, right after the physics step that produced that state,
   to the instant the bridge publishes the ``telemetry`` dict (both ``time.monotonic()``, one system-wide clock
   on Linux, so the emulator may run in its own process). Measured with the emulator in its own process (as a
   real autopilot is) while the bridge flies it, and in the bridge's process (as the digital twin runs it).
   Baseline, same run, same emulator: a plain pymavlink ``mavutil`` reader (``recv_match``) doing nothing
   else. The age of the telemetry when a consumer gets it is this latency plus the sample-and-hold of a 10 Hz
   stream (0..100 ms, 50 ms on average); both are reported.
2. Emulator speed: ``afar_vehicle_sim --speedup 1000`` (faster than it can go, so it runs flat out) flying a
   10-minute mission (GUIDED, arm, take-off, a new target every 30 s of mission time) with GLOBAL_POSITION_INT,
   ATTITUDE, GPS_RAW_INT and SYS_STATUS at 10 Hz to a client; its own summary gives simulated seconds per wall
   second and per CPU second of its thread (x real time on one core). Baseline: real time (1x); target 20x.

Writes out/bench/mavlink.json.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))

from afar_blocks.core.autopilot import AutopilotBridge  # noqa: E402
from afar_blocks.core.clock import WallClock  # noqa: E402
from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink, pack  # noqa: E402
from afar_blocks.sim.vehicle import VehicleSim  # noqa: E402

PY = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").exists() else sys.executable
WAYPOINTS = [(35.727753, -78.696723), (35.727764, -78.697129), (35.728132, -78.696719)]


def _summary(lat_ms):
    a = np.asarray(lat_ms, float)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "median_ms": round(float(np.median(a)), 3),
            "p95_ms": round(float(np.percentile(a, 95)), 3), "max_ms": round(float(a.max()), 3),
            "mean_ms": round(float(a.mean()), 3)}


# -- the emulator in its own process, recording when each GLOBAL_POSITION_INT left -----------------------------
def _emulator_process(pipe):
    sent = {}

    def on_send(typ, t_boot, mono):
        if typ == "GLOBAL_POSITION_INT":
            sent[int(round(t_boot * 1000))] = mono

    v = VehicleSim("tcp:127.0.0.1:0", clock=WallClock(), on_send=on_send, seed=1).start()
    pipe.send(v.address)
    pipe.recv()  # "stop"
    v.stop()
    pipe.send(sent)


def _latencies(sent: dict, got: list) -> list:
    return [(mono - sent[k]) * 1000.0 for k, mono in got if k in sent]


def baseline_mavutil(address: str, seconds: float) -> list:
    """(time_boot_ms, monotonic) of every GLOBAL_POSITION_INT a bare mavutil reader receives."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(address, source_system=254, source_component=190)
    m.wait_heartbeat(timeout=5)
    for mid in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                M.MAVLINK_MSG_ID_SYS_STATUS):
        m.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 100000, 0, 0, 0, 0, 0)
    got = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        p = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.5)
        if p is not None:
            got.append((int(p.time_boot_ms), time.monotonic()))
    m.close()
    return got[10:]  # skip the start-up


def bridge_flight(address: str, seconds: float) -> tuple[list, dict]:
    """Fly the emulator through the bridge (GUIDED, arm, take-off to 20 m, the paper waypoints) for
    ``seconds`` and return (time_boot_ms, monotonic) of every telemetry dict, and the bridge's counters."""
    got = []
    status = []
    ev = threading.Event()

    def on_tel(t):
        got.append((int(round(t["t_vehicle"] * 1000)), time.monotonic()))

    def on_status(s):
        status.append(s)
        ev.set()

    b = AutopilotBridge(address, clock=WallClock(), on_telemetry=on_tel, on_status=on_status).start()
    t_end = time.monotonic() + seconds

    def outcome(cid, timeout=10):
        t = time.monotonic() + timeout
        while time.monotonic() < t:
            for s in status:
                if s.get("id") == cid and s["event"] == "command":
                    return s
            time.sleep(0.01)
        return None
    while not b.link_up and time.monotonic() < t_end:
        time.sleep(0.01)
    for cmd in ({"action": "guided"}, {"action": "arm"}, {"action": "takeoff", "alt_m": 20.0}):
        outcome(b.send_command(cmd))
    while time.monotonic() < t_end and (b.telemetry or {}).get("alt_m", 0) < 19.5:
        time.sleep(0.05)
    i = 0
    while time.monotonic() < t_end:
        lat, lon = WAYPOINTS[i % 3]
        b.send_target({"lat": lat, "lon": lon, "alt_m": 20.0, "speed_mps": 5.0})
        i += 1
        time.sleep(min(6.0, max(0.0, t_end - time.monotonic())))
    stats = b.stats()
    b.stop()
    return got[10:], stats


def latency_separate_process(seconds: float) -> dict:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    p = ctx.Process(target=_emulator_process, args=(child,), daemon=True)
    p.start()
    address = parent.recv()
    base = baseline_mavutil(address, min(10.0, seconds / 2))
    got, stats = bridge_flight(address, seconds)
    parent.send("stop")
    sent = parent.recv()
    p.join(10)
    return {"bridge": _summary(_latencies(sent, got)), "baseline_mavutil": _summary(_latencies(sent, base)),
            "bridge_counters": {k: stats.get(k, 0) for k in ("telemetry", "link_losses", "bad_data",
                                                             "internal_errors")}}


def latency_in_process(seconds: float) -> dict:
    sent = {}

    def on_send(typ, t_boot, mono):
        if typ == "GLOBAL_POSITION_INT":
            sent[int(round(t_boot * 1000))] = mono
    v = VehicleSim("tcp:127.0.0.1:0", clock=WallClock(), on_send=on_send, seed=2).start()
    try:
        got, _ = bridge_flight(v.address, seconds)
    finally:
        v.stop()
    return {"bridge": _summary(_latencies(sent, got))}


# -- emulator speed ---------------------------------------------------------------------------------------------
def emulator_speed(mission_s: float = 600.0, speedup: float = 1000.0) -> dict:
    proc = subprocess.Popen([PY, str(REPO / "apps" / "afar_vehicle_sim"), "--listen", "tcp:127.0.0.1:0",
                             "--speedup", str(speedup), "--duration", str(mission_s)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()
    mm = re.search(r"tcp:([\d.]+):(\d+)", first)
    if not mm:
        proc.kill()
        raise RuntimeError(f"afar_vehicle_sim did not start: {first!r}")
    sock = socket.create_connection((mm.group(1), int(mm.group(2))))
    mav = new_mavlink(255, 190)
    parser = new_mavlink(0, 0)
    rx = {"bytes": 0, "GLOBAL_POSITION_INT": 0, "last_tb": 0}
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            try:
                data = sock.recv(65536)
            except OSError:
                return
            if not data:
                return
            rx["bytes"] += len(data)
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "GLOBAL_POSITION_INT":
                    rx["GLOBAL_POSITION_INT"] += 1
                    rx["last_tb"] = m.time_boot_ms / 1000.0
    th = threading.Thread(target=reader, daemon=True)
    th.start()

    def cmd(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        sock.sendall(pack(mav, mav.command_long_encode(1, 1, c, 0, *p)))
    for mid in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                M.MAVLINK_MSG_ID_SYS_STATUS):
        cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 100000)
    cmd(M.MAV_CMD_DO_SET_MODE, 1, 4)
    cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 40)
    rng = np.random.default_rng(0)
    last_sent_tb = 0.0
    while proc.poll() is None:
        if rx["last_tb"] - last_sent_tb >= 30.0:  # a new target every 30 s of mission time
            last_sent_tb = rx["last_tb"]
            lat = rng.uniform(35.72700, 35.72920)
            lon = rng.uniform(-78.69940, -78.69635)
            sock.sendall(pack(mav, mav.set_position_target_global_int_encode(
                0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8, int(lat * 1e7), int(lon * 1e7), 40.0,
                0, 0, 0, 0, 0, 0, 0, 0)))
        time.sleep(0.002)
    out = proc.stdout.read()
    stop.set()
    sock.close()
    mm = re.search(r"stopped (\{.*\})", out)
    summary = json.loads(mm.group(1)) if mm else {}
    summary["client_GLOBAL_POSITION_INT"] = rx["GLOBAL_POSITION_INT"]
    summary["client_rate_hz_sim"] = round(rx["GLOBAL_POSITION_INT"] / max(summary.get("sim_s", 1), 1e-9), 2)
    return summary


def simclock_in_process(mission_s: float = 300.0, step_s: float = 0.03276) -> dict:
    """The twin's arrangement: emulator and bridge in one process on one SimClock, advanced one PN period
    (32.76 ms) at a time as soon as the vehicle has caught up; how fast can mission time go?"""
    from afar_blocks.core.clock import SimClock
    clock = SimClock()
    v = VehicleSim("tcp:127.0.0.1:0", clock=clock, seed=3).start()
    status = []
    b = AutopilotBridge(v.address, clock=clock, on_status=status.append).start()
    t0 = time.monotonic()
    sent = 0
    try:
        def advance():
            clock.advance(step_s)
            target = clock.now() - v._clock_t0 - v.dt
            while v.t_boot < target:
                time.sleep(0.0001)
        script = [(0.5, {"action": "guided"}), (1.0, {"action": "arm"}), (1.5, {"action": "takeoff", "alt_m": 40})]
        while clock.now() < mission_s:
            while script and clock.now() >= script[0][0]:
                b.send_command(script.pop(0)[1])
            if clock.now() >= 20 + 30 * sent:
                lat, lon = WAYPOINTS[sent % 3]
                b.send_target({"lat": lat, "lon": lon, "alt_m": 40.0, "speed_mps": 5.0})
                sent += 1
            advance()
        wall = time.monotonic() - t0
        ok = [s for s in status if s["event"] == "command" and s["ok"]]
        tel = b.stats().get("telemetry", 0)
    finally:
        b.stop()
        v.stop()
        clock.close()
    return {"sim_s": round(mission_s, 1), "wall_s": round(wall, 2), "x_real_time": round(mission_s / wall, 1),
            "step_s": step_s, "commands_ok": len(ok), "telemetry": tel, "targets": sent,
            "flew": bool(v.state().alt_m > 35)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "out" / "bench"))
    ap.add_argument("--seconds", type=float, default=20.0, help="wall seconds of each latency flight")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    print("bench_mavlink: latency, emulator in its own process ...", flush=True)
    sep = latency_separate_process(args.seconds)
    print("bench_mavlink: latency, emulator in the bridge's process ...", flush=True)
    inp = latency_in_process(args.seconds * 0.75)
    print("bench_mavlink: emulator speed, a 10-minute mission flat out ...", flush=True)
    spd = emulator_speed()
    print("bench_mavlink: emulator + bridge in one process on a SimClock (the twin's way) ...", flush=True)
    sim = simclock_in_process()
    b, base = sep["bridge"], sep["baseline_mavutil"]
    res = {
        "telemetry_latency": {
            "rate_hz": 10.0, "target_ms": 50.0,
            "separate_process": sep, "in_process": inp,
            "ratio_bridge_to_baseline_median": round(b["median_ms"] / base["median_ms"], 2)
            if base.get("n") and b.get("n") else None,
            "age_at_consumer_ms": {"mean": round(b["median_ms"] + 50.0, 1), "worst_p95": round(b["p95_ms"] + 100.0, 1),
                                   "note": "latency + the 10 Hz stream's sample-and-hold (0..100 ms)"},
            "meets_target": bool(b.get("p95_ms", 1e9) < 50.0),
        },
        "emulator_speed": {**spd, "baseline_x_real_time": 1.0, "target_x_real_time": 20.0,
                           "meets_target": bool((spd.get("x_real_time_per_cpu") or 0) >= 20.0)},
        "simclock_in_process": sim,
        "machine": {"cpus": os.cpu_count(), "loadavg": os.getloadavg(), "python": sys.version.split()[0]},
        "bench_wall_s": round(time.monotonic() - t0, 1),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mavlink.json").write_text(json.dumps(res, indent=2))
    li = inp["bridge"]
    print(f"telemetry latency at 10 Hz (emulator in its own process): median {b['median_ms']:.2f} ms, "
          f"p95 {b['p95_ms']:.2f} ms, max {b['max_ms']:.1f} ms over {b['n']} messages (target < 50 ms)")
    print(f"  baseline, bare pymavlink mavutil reader: median {base['median_ms']:.2f} ms, p95 {base['p95_ms']:.2f} "
          f"ms; bridge/baseline median ratio {res['telemetry_latency']['ratio_bridge_to_baseline_median']}")
    print(f"  emulator in the bridge's process (the twin's way): median {li['median_ms']:.2f} ms, "
          f"p95 {li['p95_ms']:.2f} ms")
    print(f"emulator speed: {spd.get('sim_s')} s simulated in {spd.get('wall_s')} s wall = "
          f"{spd.get('x_real_time')}x real time; {spd.get('x_real_time_per_cpu')}x per CPU second "
          f"(baseline 1x, target >= 20x on one core)")
    print(f"emulator + bridge in one process on a SimClock, advanced by 32.76 ms steps: {sim['sim_s']} s in "
          f"{sim['wall_s']} s = {sim['x_real_time']}x real time ({sim['telemetry']} telemetry messages)")
    print(f"wrote {out / 'mavlink.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

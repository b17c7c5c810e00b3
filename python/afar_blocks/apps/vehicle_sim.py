"""afar_vehicle_sim: an ArduCopter-like MAVLink vehicle on a socket, for the bridge, the twin and any ground
station written for ArduPilot's SITL.

    afar_vehicle_sim --listen tcp:127.0.0.1:5760 --home 35.72737,-78.69622,100,0 --speedup 10

``--listen`` takes ``tcp:HOST:PORT`` (served, as SITL serves 5760; port 0 picks a free port, printed),
``udpin:HOST:PORT`` (bind; answer whoever speaks: connect with ``udpout:HOST:PORT``) or ``udpout:HOST:PORT``
(send to a ground station listening with ``udpin:HOST:PORT``, like SITL's ``--out``). ``--speedup K`` runs the
vehicle's clock K times faster than real time. SIGINT, SIGTERM and SIGHUP stop it cleanly (exit 0): its
threads stopped, the sockets and the --truth log closed, and a summary line.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from ..core.clock import ScaledClock
from ..sim.vehicle import DEFAULT_HOME, PARAMS, VehicleParams, VehicleSim
from .common import EXIT_STATUS, StopFlag, stopped_line


def _home(s: str):
    try:
        vals = [float(v) for v in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--home {s!r}: expected LAT,LON[,ALT[,HEADING]] numbers") from None
    if not 2 <= len(vals) <= 4:
        raise argparse.ArgumentTypeError(f"--home {s!r}: expected LAT,LON[,ALT[,HEADING]]")
    while len(vals) < 4:
        vals.append((DEFAULT_HOME[2], 0.0)[len(vals) - 2])
    return tuple(vals)


def _param(s: str):
    name, sep, val = s.partition("=")
    name = name.strip().upper()
    if not sep or name not in PARAMS or not PARAMS[name].writable:
        raise argparse.ArgumentTypeError(f"--param {s!r}: expected NAME=VALUE with NAME one of "
                                         f"{', '.join(k for k, v in PARAMS.items() if v.writable)}")
    try:
        v = float(val)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param {s!r}: {val!r} is not a number") from None
    spec = PARAMS[name]
    return spec.attr, v * spec.scale


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="afar_vehicle_sim", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXIT_STATUS)
    ap.add_argument("--listen", default="tcp:127.0.0.1:5760",
                    help="where to serve MAVLink: tcp:HOST:PORT, udpin:HOST:PORT or udpout:HOST:PORT "
                         "(default %(default)s, as ArduPilot's SITL)")
    ap.add_argument("--home", type=_home, default=DEFAULT_HOME,
                    help="LAT,LON,ALT,HEADING of home (AMSL m, deg; default the AFAR launch point "
                         f"{DEFAULT_HOME[0]},{DEFAULT_HOME[1]},{DEFAULT_HOME[2]:g},{DEFAULT_HOME[3]:g})")
    ap.add_argument("--speedup", type=float, default=1.0, help="run K times faster than real time (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="GPS noise seed (default 0)")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id (SYSID_THISMAV, 1..255, default 1)")
    ap.add_argument("--signing-key", default="", help="MAVLink 2 signing key (64 hex digits or a passphrase)")
    ap.add_argument("--gps-delay", type=float, default=0.0, help="no 3D fix before this many seconds after boot")
    ap.add_argument("--ready-delay", type=float, default=None,
                    help="seconds after boot until the EKF uses the GPS and arming is allowed (default "
                         f"{VehicleParams.ready_delay_s:g}, as ArduCopter 4.5.6 SITL; 0: ready at once)")
    ap.add_argument("--gps-noise", type=float, default=None, help="1-sigma horizontal position error, m")
    ap.add_argument("--default-rate", type=float, default=None,
                    help="Hz of the position/attitude/status streams before any request (default 0: none, "
                         "as SITL)")
    ap.add_argument("--param", type=_param, action="append", default=[],
                    help="ArduPilot parameter in its own units, e.g. WPNAV_SPEED=500 (repeatable)")
    ap.add_argument("--truth", default="", help="write the true state as JSON lines to this file")
    ap.add_argument("--truth-hz", type=float, default=10.0, help="rate of --truth records (default 10)")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many simulated seconds")
    ap.add_argument("--report-every", type=float, default=0.0, help="print the state every N wall seconds")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not args.speedup > 0:
        print("afar_vehicle_sim: --speedup must be positive", file=sys.stderr)
        return 2
    over = dict(args.param)
    if args.gps_delay:
        over["gps_fix_delay_s"] = args.gps_delay
    if args.ready_delay is not None:
        over["ready_delay_s"] = args.ready_delay
    if args.gps_noise is not None:
        over["gps_noise_m"] = args.gps_noise
    if args.default_rate is not None:
        over["default_stream_hz"] = args.default_rate
    with StopFlag(prog="afar_vehicle_sim") as stop:
        return _serve(args, over, stop)


def _serve(args, over, stop) -> int:
    clock = ScaledClock(args.speedup)
    try:
        sim = VehicleSim(args.listen, clock=clock, home=args.home, seed=args.seed, sysid=args.sysid,
                         signing_key=args.signing_key or None, truth_log=args.truth or None,
                         truth_hz=args.truth_hz, **over)
        sim.start()
    except (ValueError, OSError) as exc:
        print(f"afar_vehicle_sim: {exc}", file=sys.stderr)
        return 2
    h = args.home
    print(f"afar_vehicle_sim: serving MAVLink on {sim.address} (home {h[0]:.7f},{h[1]:.7f},{h[2]:g},{h[3]:g}; "
          f"speedup {args.speedup:g}; sysid {args.sysid})", flush=True)
    t_wall = time.monotonic()
    next_report = t_wall + args.report_every if args.report_every > 0 else None
    while not stop:
        wait = 0.1
        if args.duration > 0:
            left = args.duration - sim.t_boot
            if left <= 0:
                break
            wait = min(wait, max(0.0005, left / args.speedup))
        stop.wait(wait)
        if next_report is not None and time.monotonic() >= next_report:
            next_report += args.report_every
            s = sim.state()
            print(f"t={s.t_boot:8.1f} s {s.mode:9s} {'armed' if s.armed else 'disarmed':8s} "
                  f"lat={s.lat:.7f} lon={s.lon:.7f} alt={s.alt_m:6.1f} m hdg={s.heading_deg:5.1f} "
                  f"batt={s.battery_pct:5.1f}%", flush=True)
    sim.stop()
    wall = time.monotonic() - t_wall
    st = sim.stats()
    summary = {"sim_s": round(sim.t_boot, 3), "wall_s": round(wall, 3), "cpu_s": round(sim.cpu_s, 3),
               "x_real_time": round(sim.t_boot / wall, 2) if wall > 0 else None,
               "x_real_time_per_cpu": round(sim.t_boot / sim.cpu_s, 1) if sim.cpu_s > 0 else None,
               "tx_messages": st.get("tx_messages", 0), "rx_messages": st.get("rx_messages", 0),
               "rx_bad": st.get("rx_bad", 0), "connections": st.get("connections", 0)}
    print("afar_vehicle_sim: stopped " + json.dumps(summary), flush=True)
    if stop:
        print(stopped_line("afar_vehicle_sim", stop), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""afar_rx_usrp: the drone's receiver, headless: a USRP B210 through the PN sounder, readings live; with
``--autopilot`` the whole mission for the real drone.

    afar_rx_usrp [--args type=b200] [--freq 3.24e9] [--gain 40] [--samp-rate 2e6] [--csv READINGS.csv]
                 [--publish tcp://127.0.0.1:5557] [--quiet] [--duration S]
    afar_rx_usrp --autopilot /dev/ttyACM0:921600 [--preset default] [--config FILE] [--out DIR]
                 [--zmq tcp://127.0.0.1:5556] [--dry-run] [...]

Every PN period (32.76 ms) gives one reading, printed on stdout (unless --quiet), appended to --csv, and
published as JSON on a ZMQ PUB socket (topic ``meas``, loopback unless --allow-remote) with --publish. The
USRP's clock is set to the host's UNIX time at start, so the readings' ``t`` (from the rx_time tags) is UNIX time.
The USRP's overflows (an rx_time tag after lost samples; UHD prints "O") are counted by the sounder, said on
stderr as they come (the samples lost, the total so far), in the mission log (``overflow`` records) and in the
last line. Ctrl-C, SIGTERM and SIGHUP stop cleanly (exit 0): the flowgraph stopped and waited for, the CSV and
the mission's files flushed and closed.

The mission (``--autopilot CONNECTION``, the flight controller's MAVLink: a serial device, ``udpin:...`` or
``tcp:...``): the readings go through sample_filter to mission_control, which flies the drone through
mavlink_bridge (GUIDED, arm, take-off, the search, estimates at 180 s and 600 s after takeoff, RTL), every
target through the geofence; all on the host's UNIX time, which the USRP's rx_time tags carry too. The mission
log, readings, samples, estimates, path and map PNGs go to ``--out`` (afar_blocks.core.mission_record), and
status, samples, estimates, maps and telemetry are published on ``--zmq`` for afar_monitor. ``--dry-run``
builds all of it and connects to the autopilot (telemetry, the map from a pilot's own flight), but sends no
command and no target: what the mission would have sent is logged (``dry_run`` records) and printed. Once the
mission is done (landed with both estimates given; a shorter search answers the later marks on landing, marked
early) afar_rx_usrp writes its files and exits 0: the flight is over, and the receiver has nothing left to do
for it (keep recording with afar_record).

For other programs: :class:`RxUsrp` is a ``gr.top_block`` whose pieces are methods, so that a subclass can swap
the source (``make_source``; the tests put a file source in place of the B210) or add to what hangs off the
sounder (``build_receive_chain`` returns the sounder block and the name of its ``meas`` message port; the
mission will connect its blocks there).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # OpenBLAS's spinning workers only steal the flowgraph's CPU

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from gnuradio import blocks, gr  # noqa: E402

from .common import EXIT_STATUS, StopFlag, add_autopilot_args, add_usrp_args, stopped_line, usrp_source  # noqa: E402

PROG = "afar_rx_usrp"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="USRP B210 -> PN sounder: readings printed, written to CSV, "
                                "published over ZMQ.", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                epilog=EXIT_STATUS)
    add_usrp_args(p)
    p.add_argument("--rx-gain-db", type=float, default=None,
                   help="gain subtracted from power_db as AERPAW did (default: --gain)")
    p.add_argument("--max-cfo-hz", type=float, default=12e3, help="carrier offset search range (+-)")
    p.add_argument("--csv", metavar="FILE", help="append-free CSV of the readings (one row per PN period)")
    p.add_argument("--publish", metavar="ENDPOINT", help="publish readings as JSON (ZMQ PUB, topic 'meas')")
    p.add_argument("--allow-remote", action="store_true", help="allow --publish beyond loopback")
    p.add_argument("-q", "--quiet", action="store_true", help="do not print the readings")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    m = p.add_argument_group("the mission (with --autopilot)")
    m.add_argument("--autopilot", metavar="CONNECTION", default=None,
                   help="fly the mission: MAVLink to the flight controller (/dev/ttyACM0:921600, udpin:127.0.0.1:14550, "
                        "tcp:HOST:PORT)")
    add_autopilot_args(m)
    m.add_argument("--dry-run", action="store_true",
                   help="build everything and connect to the autopilot, but send no command and no target")
    m.add_argument("--preset", choices=("default", "paper", "lawnmower"), default="default", help="search strategy")
    m.add_argument("--config", metavar="FILE", default=None,
                   help="JSON/TOML sections overriding any parameter: mission, strategy, map, planner, filter")
    m.add_argument("-o", "--out", metavar="DIR", default="out/flight",
                   help="mission log, readings, samples, estimates, path, maps")
    m.add_argument("--zmq", default="tcp://127.0.0.1:5556", metavar="ENDPOINT",
                   help="publish status, samples, estimates, maps, telemetry for afar_monitor ('none': off)")
    return p


class RxUsrp(gr.top_block):
    """The receive flowgraph: ``make_source()`` -> ``build_receive_chain()`` -> ``build_outputs()``."""

    stream_start_time = 0.0  # time of the first sample when the source has no rx_time tags (a file, say)

    def __init__(self, options, print_file=sys.stdout):
        gr.top_block.__init__(self, "afar_rx_usrp")
        self.options = options
        self.print_file = None if getattr(options, "quiet", False) else print_file
        self.source = self.make_source()
        self.sounder, self.meas_port = self.build_receive_chain(self.source)
        self.readings = self.build_outputs(self.sounder, self.meas_port)
        self.mission = None
        if getattr(options, "autopilot", None):
            self.mission = self.build_mission(self.sounder, self.meas_port)

    def make_source(self):
        """The B210: complex64 at samp_rate, its time set to the host's UNIX time (so rx_time tags are UNIX)."""
        return usrp_source(self.options)[0]

    def build_receive_chain(self, source):
        """source -> pn_sounder (its float outputs to null sinks). Returns (sounder block, 'meas')."""
        from .. import pn_sounder
        o = self.options
        rx_gain = o.gain if o.rx_gain_db is None else o.rx_gain_db
        snd = pn_sounder(samp_rate=o.samp_rate, rx_gain_db=rx_gain, max_cfo_hz=o.max_cfo_hz,
                         start_time=self.stream_start_time)
        self.connect(source, snd)
        self.connect((snd, 0), blocks.null_sink(gr.sizeof_float))
        self.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
        return snd, "meas"

    def build_outputs(self, block, port):
        """Readings printed / to CSV (a ReadingsSink) and, with --publish, to a ZMQ JSON publisher."""
        from .sounder_io import ReadingsSink
        o = self.options
        sink = ReadingsSink(csv_path=o.csv, print_file=self.print_file)
        self.msg_connect(block, port, sink, "meas")
        self.publisher = None
        if o.publish:
            from .. import zmq_publisher
            self.publisher = zmq_publisher(o.publish, topics=("meas",), allow_remote=o.allow_remote)
            self.msg_connect(block, port, self.publisher, "meas")
        return sink

    def build_mission(self, block, port):
        """sample_filter -> mission_control -> mavlink_bridge (--autopilot) on the host's UNIX time, with the
        mission's files in --out and its ZMQ publisher; --dry-run keeps targets and commands off the link."""
        import queue

        from ..core.clock import WallClock
        from ..core.mission import config_from_file
        from ..core.mission_record import MissionRecorder
        from .iq_mission import MissionChain
        o = self.options
        cfg = config_from_file(o.config) if o.config else {}
        from pathlib import Path
        if (Path(o.out) / "mission.jsonl").exists():  # a flight's records are never overwritten
            raise ValueError(f"{o.out} already holds a mission (mission.jsonl): choose another --out")
        self.clock = WallClock(t0=time.time())  # UNIX time, as the B210's rx_time tags (set_time_now)
        self.recorder = MissionRecorder(o.out, append=False, readings=True,
                                        label=f"afar_rx_usrp {o.preset}{' (dry run)' if o.dry_run else ''}")
        self.events = queue.Queue()
        zmq = None if str(o.zmq).lower() in ("none", "", "off") else o.zmq
        chain = MissionChain(self, block, port, connection=o.autopilot, clock=self.clock, preset=o.preset,
                             config=cfg, recorder=self.recorder, zmq=zmq, allow_remote=o.allow_remote,
                             events=self.events, dry_run=o.dry_run, target_system=o.target_system,
                             vehicle_safety=o.vehicle_safety)
        self.recorder.write({"kind": "run", "t": self.clock.now(), "level": "usrp", "preset": o.preset,
                             "config": cfg, "autopilot": o.autopilot, "dry_run": bool(o.dry_run),
                             "args": o.args, "freq": o.freq, "gain": o.gain, "samp_rate": o.samp_rate,
                             "argv": sys.argv[1:], "started_unix": time.time()})
        return chain


def main(argv=None, flowgraph=None) -> int:
    """The app; ``flowgraph`` (a RxUsrp subclass) is for the tests, which put a file in place of the B210."""
    options = build_parser().parse_args(argv)
    if options.dry_run and not options.autopilot:
        print(f"{PROG}: error: --dry-run needs --autopilot (it is the mission's dry run)", file=sys.stderr)
        return 2
    with StopFlag(prog=PROG) as stop:  # a signal from here on stops cleanly, even before the flowgraph starts
        return _main(options, flowgraph, stop)


def _main(options, flowgraph, stop) -> int:
    from .sounder_io import run
    try:
        tb = (flowgraph or RxUsrp)(options)
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    print(f"{PROG}: receiving at {options.freq / 1e9:.6f} GHz, {options.samp_rate:g} S/s, gain {options.gain:g} dB"
          f"{'; publishing on ' + tb.publisher.endpoint if tb.publisher else ''}; Ctrl-C stops", file=sys.stderr)
    snd = tb.sounder
    reported = [0]

    def overflows():
        """New gaps in the stream (from the sounder's rx_time tags): a line each, and a log record."""
        gaps = snd.gap_list() if hasattr(snd, "gap_list") else []
        total = snd.overflows() if hasattr(snd, "overflows") else 0
        new = gaps[max(0, len(gaps) - (total - reported[0])):] if total > reported[0] else []
        reported[0] = total
        for g in new:
            print(f"{PROG}: overflow: {g['lost_samples']} samples ({g['gap_s'] * 1e3:.1f} ms) lost, stream resumed "
                  f"at t={g['t']:.6f} ({total} overflows, {snd.lost_samples()} samples lost so far)", file=sys.stderr)
            if tb.mission is not None:
                tb.recorder.write({"kind": "overflow", "t": g["t"], "lost_samples": g["lost_samples"],
                                   "overflows": total, "lost_total": snd.lost_samples()})
    progress = overflows
    if tb.mission is not None:
        ch = tb.mission
        print(f"{PROG}: mission ({options.preset}) with the autopilot at {options.autopilot}"
              f"{' - DRY RUN: no command or target will be sent' if options.dry_run else ''}; files in "
              f"{tb.recorder.out}{'; ZMQ ' + ch.endpoint if ch.endpoint else ''}", file=sys.stderr)

        def progress():
            from .plots import plot_map
            overflows()
            while not tb.events.empty():
                kind, msg = tb.events.get_nowait()
                if kind in ("target", "command") and options.dry_run:
                    print(f"{PROG}: dry run, not sent: {kind} {msg}", file=sys.stderr)
                elif kind == "estimate" and msg.get("mark") != "live":
                    print(f"{PROG}: ESTIMATE at the {msg['mark']} mark: {msg['lat']:.6f}, {msg['lon']:.6f} "
                          f"sigma {msg.get('sigma_m', float('nan')):.1f} m", file=sys.stderr)
                elif kind == "mission_status" and msg.get("event") in ("phase", "takeoff", "error"):
                    print(f"{PROG}: mission: {msg.get('detail')}", file=sys.stderr)
                elif kind == "bridge_status" and msg.get("event") in ("link", "gps", "statustext"):
                    print(f"{PROG}: autopilot: {msg.get('detail') or msg.get('text')}", file=sys.stderr)
            for p in tb.recorder.draw_pending(plot_map):
                print(f"{PROG}: wrote {p}", file=sys.stderr)
            if ch.mission.done and not getattr(tb, "_said_done", False):
                tb._said_done = True
                print(f"{PROG}: the mission is complete (landed, every estimate given): stopping", file=sys.stderr)
    until = None if tb.mission is None else (lambda: tb.mission.mission.done)
    run(tb, duration=options.duration, progress=progress, every=0.5, stop=stop, until=until)
    overflows()
    tb.readings.close()
    if tb.mission is not None:
        from .plots import plot_map
        progress()
        m = tb.mission.mission
        tb.recorder.write({"kind": "end", "t": tb.clock.now(), "done": m.done, "phase": m.phase,
                           **({"reason": "signal", "signal": stop.signame} if stop else {})})
        res = tb.recorder.finish(dict(m.summary(), done=m.done, dry_run=bool(options.dry_run),
                                      would_send=len(tb.mission.would_send)), plot_map=plot_map)
        print(f"{PROG}: mission {m.phase}, {m.samples_in} samples ({m.samples_accepted} accepted), marks "
              f"{', '.join(e['mark'] for e in res['marks']) or 'none'}; files in {res['out']}", file=sys.stderr)
    s = tb.sounder
    print(f"{PROG}: {tb.readings.count} readings ({tb.readings.detected} with the pilot), {s.bad_samples()} bad "
          f"samples, {s.dropped_periods()} periods without a reading, {getattr(s, 'overflows', int)()} overflows "
          f"({getattr(s, 'lost_samples', int)()} samples lost)", file=sys.stderr)
    if stop:
        print(stopped_line(PROG, stop), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""afar_sim: a whole simulated mission, from the ground to the two estimates and back, on the digital twin.

    afar_sim [--iq | --readings] [--preset default|paper|lawnmower] [--config FILE] [--seed N]
             [--channel afar|free-space-clipping|two-ray|field|module:Class]
             [--rover LAT,LON] [--out DIR] [--marks 180,600] [--duration S] [--speedup K]
             [--zmq ENDPOINT|none] [--autopilot CONNECTION] [--resume LOG] [--realtime]
             [--fault KIND:T[:DURATION[:INR_DB]]] ... [-q]

``--iq`` (the default) flies the real flowgraph on the IQ-level twin (apps/iq_mission.py): twin_source ->
pn_sounder -> sample_filter -> mission_control -> mavlink_bridge <-> the vehicle emulator over a loopback TCP
socket, all on one simulated clock, faster than real time (``--speedup`` caps it). ``--readings`` flies the
same mission on the reading-level twin (sim/runner.py): seconds instead of minutes, no GNU Radio, no sockets.

The rover (the hidden transmitter) is at ``--rover`` or drawn uniformly in the rover box from ``--seed``.
Marks and the search's length come from the config (``mission.marks_s``, ``mission.end_s``) or ``--marks`` and
``--duration`` (seconds after takeoff; the default: search until the last mark, 600 s, then return).
``--channel`` (or the config's ``channel`` section: ``model`` and the model's parameters) picks the twin's
channel model at both levels (``sim/channels``: afar, the calibrated default; free-space-clipping; two-ray; field).

Outputs in ``--out`` (default out/sim): mission.jsonl (the log, append-only JSON lines), readings.csv (IQ
level) and samples.csv, estimates.json (the marks with their errors against the truth), map_<mark>.png at
each mark, path.geojson and path.kml, summary.json; a summary on screen.

``--realtime`` runs the IQ-level mission on the wall clock as on the drone: the emulator at 1x, the twin's samples
from a producer thread that does not wait (dropped, as a B210 overflows, when the sounder falls behind); the log
has an ``overflow`` record per gap and the summary the overflows, lost samples and readings' latency.

``--autopilot tcp:127.0.0.1:5760`` flies an external MAVLink autopilot (ArduPilot SITL started at the AFAR
launch point) instead of the emulator, on the autopilot's clock. ``--resume out/sim/mission.jsonl`` continues
a mission from its log (the vehicle put back where the log last saw it; preset, seed, rover, config and faults
taken from the log). ``--fault`` (repeatable; T in seconds after takeoff): ``gps_dropout:120:10``,
``link_down:200:5``, ``interference:300:8:30``, ``gap:400:0.2``.

A mission ends when the vehicle has landed (or holds, ``end_action: hold``) with every mark given: a search
shorter than the last mark (``--duration``) answers the marks still due at once on landing, from what was
measured (``"early": true`` and a ``reason`` in their estimate records, estimates.json and summary.json), and
afar_sim exits 0, with the emulator, with an external --autopilot and at the reading level alike.

Ctrl-C, SIGTERM and SIGHUP stop cleanly (exit 0): the flowgraph stopped and waited for, the vehicle emulator
and the sounder process ended, the files flushed and closed, the summary printed, and the command that resumes
the mission; a second signal in the next 2 s is the same request, a later one exits at once (128+N).
"""
from __future__ import annotations

import os

# OpenBLAS's worker threads spin (sched_yield) against the flowgraph's own threads, for ~30 % more CPU and
# nothing gained here: one BLAS thread, set before numpy loads (an explicit setting is kept).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import queue  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from .common import add_autopilot_args  # noqa: E402

PROG = "afar_sim"
T0_NOMINAL_S = 3.05  # the reading-level runner's takeoff time (its fault times are on the simulation clock)
MISSION_FILES = ("mission.jsonl", "readings.csv", "samples.csv", "estimates.json", "summary.json",
                 "path.geojson", "path.kml")


def build_parser() -> argparse.ArgumentParser:
    from .common import EXIT_STATUS, latlon
    p = argparse.ArgumentParser(prog=PROG, description="A whole simulated mission on the digital twin: take off, "
                                "search, estimates at the marks, return. Progress as it goes, a summary at the end.",
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="faults: --fault gps_dropout:T[:S] | link_down:T[:S] | interference:T[:S[:INR_DB]]"
                                " | gap:T[:S]  (T: seconds after takeoff)\n\n" + EXIT_STATUS)
    lvl = p.add_mutually_exclusive_group()
    lvl.add_argument("--iq", dest="level", action="store_const", const="iq",
                     help="the IQ-level twin through the real flowgraph (default)")
    lvl.add_argument("--readings", dest="level", action="store_const", const="readings",
                     help="the reading-level twin (fast, offline, no GNU Radio)")
    p.add_argument("--preset", choices=("default", "paper", "lawnmower"), default=None,
                   help="search strategy (default: default)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="JSON/TOML sections overriding any parameter: mission, strategy, map, planner, filter, vehicle")
    p.add_argument("--channel", default=None, metavar="NAME|module:Class",
                   help="the twin's channel model: afar (default: calibrated on the real flights), "
                        "free-space-clipping, two-ray, field, or an importable class; its parameters: the config's "
                        "channel section")
    p.add_argument("--seed", type=int, default=None, help="seed of the channel, the vehicle and the rover draw (default 1)")
    p.add_argument("--rover", type=latlon, default=None, metavar="LAT,LON",
                   help="where the transmitter is (default: drawn in the rover box from --seed)")
    p.add_argument("-o", "--out", metavar="DIR", default=None, help="output folder (default out/sim; with --resume "
                   "the log's folder)")
    p.add_argument("--marks", default=None, metavar="S,S", help="estimate marks, seconds after takeoff (default 180,600)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="search this long after takeoff, then return (default: until the last mark)")
    p.add_argument("--speedup", type=float, default=0.0, metavar="K",
                   help="run at most K times faster than real time (default 0: as fast as it goes)")
    p.add_argument("--zmq", default="tcp://127.0.0.1:5556", metavar="ENDPOINT",
                   help="publish status, samples, estimates, maps, telemetry (JSON, for afar_monitor); 'none' to "
                        "turn off (default %(default)s; another free port is taken if that one is busy)")
    p.add_argument("--allow-remote", action="store_true", help="allow a --zmq endpoint beyond loopback")
    p.add_argument("--autopilot", metavar="CONNECTION", default=None,
                   help="fly an external MAVLink autopilot (ArduPilot SITL: tcp:127.0.0.1:5760) on its own clock")
    add_autopilot_args(p)
    p.add_argument("--resume", metavar="LOG", default=None, help="continue the mission of this mission.jsonl")
    p.add_argument("--fault", action="append", default=[], metavar="KIND:T[:S[:INR_DB]]",
                   help="inject a fault at T s after takeoff (repeatable; see below)")
    p.add_argument("--realtime", action="store_true",
                   help="IQ level on the wall clock, as on the drone: the vehicle emulator at 1x, the twin's samples "
                        "made as their time comes and dropped when the sounder does not take them (a B210's "
                        "overflow); the summary gives overflows, lost samples and the readings' latency")
    p.add_argument("--one-process", action="store_true",
                   help="keep the sounder and the twin in this process (by default each runs in a child process, off this one's GIL)")
    p.add_argument("-q", "--quiet", action="store_true", help="only the marks and the summary")
    return p


def _marks(text):
    try:
        marks = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--marks must be seconds separated by commas, got {text!r}") from None
    if not marks or any(not math.isfinite(m) or m <= 0 for m in marks):
        raise ValueError(f"--marks must be positive seconds after takeoff, got {text!r}")
    return sorted(marks)


class Printer:
    """What the mission says, on stdout as it happens, and a progress line on stderr."""

    def __init__(self, quiet=False, truth=None, stream=sys.stdout):
        from .sounder_io import Progress
        self.quiet = quiet
        self.truth = truth
        self.out = stream
        self.progress = Progress(PROG)
        self.counts = {"targets": 0, "clipped": 0, "refused": 0, "commands": 0}

    def _err(self, msg):
        if self.truth is None or not isinstance(msg.get("lat"), (int, float)):
            return ""
        from ..core.geodesy import distance_m
        return f", error {float(distance_m(self.truth[0], self.truth[1], msg['lat'], msg['lon'])):.1f} m"

    def line(self, text, always=False):
        if self.quiet and not always:
            return
        self.progress.end()
        print(text, file=self.out, flush=True)

    t0 = None  # takeoff on the mission clock, once known

    def _stamp(self, msg) -> str:
        """[mission time] of an event: its own t_mission, or its clock time t less the takeoff time."""
        tm = msg.get("t_mission")
        if not (isinstance(tm, (int, float)) and math.isfinite(tm)):
            t = msg.get("t")
            tm = t - self.t0 if self.t0 is not None and isinstance(t, (int, float)) and math.isfinite(t) else None
        if tm is None:
            return "on ground"
        return f"{0.0 if abs(tm) < 0.05 else tm:7.1f} s"

    def event(self, kind, msg):
        if kind == "mission_status" and msg.get("event") == "takeoff" and isinstance(msg.get("t"), (int, float)):
            self.t0 = float(msg["t"])
        tms = self._stamp(msg)
        if kind == "mission_status":
            ev = msg.get("event")
            if ev == "phase":
                self.line(f"[{tms}] phase {msg.get('detail', '')}")
            elif ev == "takeoff":
                self.line(f"[{tms}] {msg.get('detail', 'airborne')}")
            elif ev in ("link_down", "link_up"):
                self.line(f"[{tms}] mission: {ev.replace('_', ' ')} ({msg.get('detail', '')})")
            elif ev == "error":
                self.line(f"[{tms}] mission error: {msg.get('detail', '')}", always=True)
        elif kind == "bridge_status":
            ev = msg.get("event")
            if ev == "link":
                self.line(f"[{tms}] MAVLink link {'up' if msg.get('up') else 'DOWN'}: {msg.get('detail', '')}")
            elif ev == "gps":
                self.line(f"[{tms}] GPS {'fix' if msg.get('ok') else 'LOST'}: {msg.get('detail', '')}")
            elif ev == "statustext":
                self.line(f"[{tms}] autopilot says: {msg.get('text', msg.get('detail', ''))}")
            elif ev == "target":
                r = msg.get("result")
                if r == "clipped":
                    self.counts["clipped"] += 1
                elif r in ("refused", "blocked", "invalid"):
                    self.counts["refused"] += 1
                    self.line(f"target {r}: {msg.get('detail', '')}")
            elif ev == "error":
                self.line(f"bridge error: {msg.get('detail', '')}", always=True)
        elif kind == "estimate":
            mark = msg.get("mark")
            if mark == "live":
                self.line(f"[{tms}] estimate {msg['lat']:.6f}, {msg['lon']:.6f} sigma "
                          f"{msg.get('sigma_m', math.nan):.1f} m{self._err(msg)}")
            else:
                early = f"; early: {msg.get('reason', 'the mission is done')}" if msg.get("early") else ""
                self.line(f"[{tms}] ESTIMATE at the {mark} mark: {msg['lat']:.6f}, {msg['lon']:.6f} sigma "
                          f"{msg.get('sigma_m', math.nan):.1f} m{self._err(msg)} ({msg.get('samples', '?')} samples"
                          f"{early})", always=True)
        elif kind == "fault":
            f = msg.get("fault")
            if f == "link_back":
                self.line(f"[{tms}] fault: the MAVLink link is back")
            else:
                extra = f" at {msg['inr_db']:g} dB INR" if "inr_db" in msg else ""
                self.line(f"[{tms}] fault: {f} for {msg['duration_s']:g} s{extra}")
        elif kind == "target":
            self.counts["targets"] += 1
        elif kind == "command":
            self.counts["commands"] += 1
        elif kind == "phase":  # reading-level: straight from the log
            self.line(f"[{tms}] phase {msg.get('from')} -> {msg.get('to')}")

    def show_progress(self, text):
        if not self.quiet:
            self.progress.show(text)


def main(argv=None) -> int:
    from .common import StopFlag, stopped_line
    args = build_parser().parse_args(argv)
    stop = StopFlag(prog=PROG).install()  # from here on, SIGINT/SIGTERM/SIGHUP stop cleanly
    try:
        return _run(args, stop)
    except KeyboardInterrupt:  # a signal while nothing of GNU Radio runs (the reading level, say)
        print(stopped_line(PROG, stop), file=sys.stderr)
        return 0
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        stop.restore()


def _settings(args):
    """Preset, seed, rover, config and faults: from the options, or from the log's run record on --resume."""
    from ..core.mission import config_from_file
    from ..core.mission_record import parse_fault, read_log, resume_point
    from ..sim.runner import draw_rover
    resume = records = None
    if args.resume:
        records = read_log(args.resume)
        resume = resume_point(records)
        run = resume["run"]
        if run is None:
            raise ValueError(f"{args.resume}: no 'run' record: not a log written by {PROG}")
        given = [o for o, v in (("--preset", args.preset), ("--seed", args.seed), ("--rover", args.rover),
                                ("--config", args.config), ("--marks", args.marks), ("--duration", args.duration),
                                ("--fault", args.fault or None), ("--readings", args.level == "readings"),
                                ("--channel", args.channel))
                 if v]
        if given:
            raise ValueError(f"--resume takes {', '.join(given)} from the log; leave {'it' if len(given) == 1 else 'them'} out")
        if run.get("level") != "iq":
            raise ValueError("only IQ-level missions can be resumed (a reading-level one takes seconds: run it again)")
        return dict(preset=run["preset"], seed=int(run["seed"]), rover=tuple(run["rover"]), config=run["config"],
                    faults=run.get("faults", []), level="iq"), resume, records
    preset = args.preset or "default"
    seed = 1 if args.seed is None else int(args.seed)
    config = config_from_file(args.config) if args.config else {}
    bad = sorted(set(config) - {"mission", "strategy", "map", "planner", "filter", "vehicle", "channel"})
    if bad:
        raise ValueError(f"{args.config}: unknown section(s) {', '.join(bad)} "
                         "(mission, strategy, map, planner, filter, vehicle, channel)")
    if args.channel is not None or config.get("channel") is not None:
        from ..sim.channels import make_channel, split_config
        model, params = split_config(config.get("channel"))
        section = {"model": args.channel or model, **params}
        make_channel(section, (100.0, 200.0), seed=0)  # a bad name or model: said now, naming it
        config = dict(config, channel=section)
    mission = dict(config.get("mission") or {})
    if args.marks:
        mission["marks_s"] = _marks(args.marks)
    if args.duration is not None:
        if not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError("--duration must be a positive number of seconds")
        mission["end_s"] = float(args.duration)
    from ..core.mission import MissionConfig
    MissionConfig.from_dict(mission)  # says what is wrong now rather than mid-flight
    config = dict(config, mission=mission)
    rover = args.rover if args.rover is not None else draw_rover(seed)
    faults = [parse_fault(f) for f in args.fault]
    return dict(preset=preset, seed=seed, rover=tuple(rover), config=config, faults=faults,
                level=args.level or "iq"), resume, records


def _prepare_out(args, s, resume):
    """The output folder: a fresh mission replaces an earlier one's files; a resumed one appends to them."""
    out = Path(args.out) if args.out else (Path(args.resume).resolve().parent if args.resume else Path("out/sim"))
    out.mkdir(parents=True, exist_ok=True)
    log = out / "mission.jsonl"
    if resume is None:
        if log.exists():
            first = next(iter(_first_records(log)), {})
            if first.get("kind") != "run" or first.get("level") not in ("iq", "readings"):
                raise ValueError(f"{out} holds a mission log that {PROG} did not write (a real flight's?): "
                                 "choose another --out")
        old = [n for n in MISSION_FILES if (out / n).exists()] + [p.name for p in out.glob("map_*.png")]
        for n in old:
            (out / n).unlink()
        return out, False, bool(old)
    src = Path(args.resume).resolve()
    if log.exists() and log.resolve() != src:
        raise ValueError(f"{out} already holds another mission's log; resume into an empty folder or the log's own")
    if not log.exists():
        shutil.copyfile(src, log)  # the continuation keeps the whole mission in one log
    return out, True, False


def _first_records(path, n=1):
    import json
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except ValueError:
                break
            if len(out) >= n:
                break
    return out


def _run(args, stop) -> int:
    s, resume, records = _settings(args)
    if args.speedup < 0 or not math.isfinite(args.speedup):
        raise ValueError("--speedup must be >= 0")
    if args.realtime and (s["level"] == "readings" or args.autopilot or args.speedup):
        raise ValueError("--realtime is the IQ-level mission with the built-in emulator at 1x: leave out "
                         "--readings, --autopilot and --speedup")
    if args.autopilot and s["level"] == "readings":
        raise ValueError("--autopilot flies the IQ-level mission: leave out --readings")
    if resume is not None and resume["done"]:
        print(f"{PROG}: the mission in {args.resume} is complete (marks {', '.join(resume['marks']) or 'none'}): "
              "nothing to resume")
        return 0
    from ..core.field import AFAR_FIELD
    from ..core.mission_record import MissionRecorder
    field = AFAR_FIELD
    if not field.rover_box.contains(*s["rover"]):
        print(f"{PROG}: note: the rover {s['rover'][0]:.6f}, {s['rover'][1]:.6f} is outside the rover box",
              file=sys.stderr)
    out, append, replaced = _prepare_out(args, s, resume)
    rec = MissionRecorder(out, field=field, truth=s["rover"], append=append, readings=s["level"] == "iq",
                          label=f"afar_sim {s['preset']} seed {s['seed']}")
    pr = Printer(args.quiet, truth=s["rover"])
    if replaced:
        pr.line(f"{PROG}: replacing the earlier mission in {out}", always=True)
    try:
        if s["level"] == "readings":
            return _run_readings(args, s, rec, pr, stop)
        return _run_iq(args, s, rec, pr, resume, records, stop)
    finally:
        rec.close()


def _run_record(args, s, t):
    from .. import __version__
    return {"kind": "run", "t": t, "level": s["level"], "preset": s["preset"], "seed": s["seed"],
            "rover": list(s["rover"]), "config": s["config"], "faults": s["faults"], "autopilot": args.autopilot,
            "version": __version__, "argv": sys.argv[1:], "started_unix": time.time(), "pid": os.getpid()}


def _header(pr, s, out, extra=""):
    m = s["config"].get("mission") or {}
    marks = m.get("marks_s") or (180.0, 600.0)
    pr.line(f"{PROG}: {s['level']}-level mission, preset {s['preset']}, seed {s['seed']}, rover "
            f"{s['rover'][0]:.6f}, {s['rover'][1]:.6f}; marks {', '.join(f'{v:g}' for v in marks)} s; out {out}"
            f"{extra}", always=True)


def _run_iq(args, s, rec, pr, resume, records, stop) -> int:
    import threadpoolctl
    from .common import stopped_line
    from .iq_mission import IqMission
    from .plots import plot_map
    threadpoolctl.threadpool_limits(1)  # BLAS threads only spin against the flowgraph's own threads here
    zmq = None if str(args.zmq).lower() in ("none", "", "off") else args.zmq
    events = queue.Queue()
    if resume is not None:
        rec.restore(records)
        # first in the continuation (the mission's own "resumed" record follows when it is rebuilt)
        rec.write({"kind": "resume", "t": resume["t"], "from_log": str(Path(args.resume).resolve()),
                   "t_mission": resume["t_mission"], "argv": sys.argv[1:], "started_unix": time.time(),
                   "pid": os.getpid()})

    def make(endpoint):
        return IqMission(rover=s["rover"], seed=s["seed"], preset=s["preset"], config=s["config"], recorder=rec,
                         zmq=endpoint, allow_remote=args.allow_remote, autopilot=args.autopilot,
                         target_system=args.target_system,
                         vehicle_safety=args.vehicle_safety if args.autopilot else None,
                         faults=[f for f in s["faults"] if resume is None or resume.get("t_mission") is None
                                 or f["t"] > resume["t_mission"]],
                         speedup=args.speedup, resume=resume, resume_records=records, events=events,
                         sounder_process=not args.one_process, twin_process=not args.one_process,
                         realtime=args.realtime)
    try:
        tb = make(zmq)
    except ValueError as exc:
        if zmq != build_parser().get_default("zmq") or "cannot bind" not in str(exc):
            raise
        tb = make("tcp://127.0.0.1:*")  # the default port is taken (another mission?): any free one
    if resume is None:
        rec.write(_run_record(args, s, tb.now()))
    where = f"; autopilot {args.autopilot}" if args.autopilot else f"; vehicle emulator on {tb.chain.bridge.core.connection}"
    _header(pr, s, rec.out, where + (f"; ZMQ {tb.chain.endpoint}" if tb.chain.endpoint else ""))
    if resume is not None:
        pos = resume.get("position") or {}
        pr.line(f"{PROG}: resuming at t={resume['t']:.1f} s (mission time "
                f"{'-' if resume['t_mission'] is None else format(resume['t_mission'], '.1f')} s), "
                f"{sum(1 for r in records if r.get('kind') == 'sample')} samples restored, marks done: "
                f"{', '.join(resume['marks']) or 'none'}; vehicle at "
                f"{pos.get('lat', math.nan):.6f}, {pos.get('lon', math.nan):.6f}, {pos.get('alt_m', math.nan):.1f} m",
                always=True)
    mcfg = tb.mission.cfg
    tb.begin()
    t_begin = tb.now()
    end_reason = "done"
    last_prog = 0.0
    next_truth = -math.inf
    done_at = None
    try:
        while True:
            if stop.wait(0.25):
                end_reason = "signal"
                break
            twin_error = getattr(tb.twin, "error", None)   # its process failed or was killed: no more samples,
            if twin_error:                                # so no more simulated time either; end, and say why
                end_reason = "twin failed"
                pr.line(f"{PROG}: the twin stopped: {twin_error}", always=True)
                break
            if tb.chain.publisher is not None and tb.now() >= next_truth:  # the truth, for monitors
                next_truth = tb.now() + TRUTH_EVERY_S
                tb.chain.publisher.publish("status", truth_status(tb.now(), s["rover"]))
            while True:
                try:
                    kind, msg = events.get_nowait()
                except queue.Empty:
                    break
                pr.event(kind, msg)
            # on the wall clock the mark's pictures wait for the end (rec.finish draws them): matplotlib holds
            # Python's GIL for a second or two, which the twin's producer thread needs to keep real time
            for p in ([] if args.realtime else rec.draw_pending(plot_map)):
                pr.line(f"{PROG}: wrote {p}")
            m = tb.mission
            if m.done:
                # the last status messages (the phase -> done, the marks) may still be on their way through the
                # flowgraph's message queues: a second more of draining before the flowgraph is stopped
                if done_at is None:
                    done_at = time.monotonic()
                elif time.monotonic() - done_at >= 1.0:
                    break
                continue
            now = tb.now()
            if m.t0 is not None and now - m.t0 > mcfg.end_time + 400.0:
                end_reason = "timeout"
                pr.line(f"{PROG}: the vehicle has not landed 400 s after the search ended: stopping", always=True)
                break
            if m.t0 is None and now - t_begin > 300.0:
                end_reason = "no takeoff"
                pr.line(f"{PROG}: no takeoff in 300 s (phase {m.phase}): the autopilot refused? the log says more",
                        always=True)
                break
            if time.monotonic() - last_prog >= 1.0:
                last_prog = time.monotonic()
                pr.show_progress(_progress(tb, m))
    finally:
        tb.end()  # the flowgraph stopped and waited for, the emulator and the sounder process ended
    while not events.empty():
        pr.event(*events.get_nowait())
    st = tb.stats()
    summary = _summary(s, tb.mission, rec, st, end_reason, pr)
    rec.write({"kind": "end", "t": tb.now(), "done": tb.mission.done, "reason": end_reason,
               "t_mission": tb.mission.t_mission, "wall_s": st["wall_s"],
               **({"signal": stop.signame} if end_reason == "signal" else {})})
    res = rec.finish(summary, plot_map=plot_map)
    _print_summary(pr, res, st)
    if end_reason == "signal":
        print(stopped_line(PROG, stop), file=sys.stderr)
        pr.line(f"{PROG}: stopped; continue with: afar_sim --resume {rec.log_path}", always=True)
        return 0
    return 0 if tb.mission.done else 1


def _progress(tb, m) -> str:
    now = tb.now()
    wall = time.monotonic() - tb.wall0
    tel = tb.chain.last_telemetry or {}
    tm = f"{m.t_mission:6.1f}" if m.t_mission is not None else "     -"
    return (f"t={now:6.1f} s  mission {tm} s  {m.phase:9s} x{now / wall if wall > 0 else 0:4.1f}  readings "
            f"{tb.sounder.readings():6d}  samples {m.samples_in:4d} ({m.samples_accepted} accepted)  drone "
            f"{tel.get('lat', math.nan):.6f},{tel.get('lon', math.nan):.6f} {tel.get('alt_m', math.nan):5.1f} m")


def _summary(s, mission, rec, st, reason, pr) -> dict:
    ms = mission.summary()
    return {"level": s["level"], "preset": s["preset"], "seed": s["seed"], "rover": list(s["rover"]),
            "end": reason, "done": mission.done, "phase": ms["phase"], "t0": ms["t0"], "t_mission": ms["t_mission"],
            "samples_in": ms["samples"], "accepted": ms["accepted"], "legs": ms["legs"], "errors": ms["errors"],
            "targets": pr.counts["targets"], "targets_clipped": pr.counts["clipped"],
            "targets_refused": pr.counts["refused"], "stats": st}


def _print_summary(pr, res, st):
    lines = [f"{PROG}: summary ({res.get('level')}-level, preset {res.get('preset')}, seed {res.get('seed')})"]
    lines.append(f"  mission: {'complete' if res.get('done') else 'NOT complete (' + str(res.get('end')) + ')'}, "
                 f"phase {res.get('phase')}, {res.get('samples_in')} samples ({res.get('accepted')} accepted), "
                 f"{res.get('legs')} legs, {res.get('errors')} errors")
    sim = st.get("sim_s")
    wall = st.get("wall_s")
    if sim is not None and wall:
        lines.append(f"  time: {sim:.1f} s simulated in {wall:.1f} s of wall time (x{sim / wall:.1f} real time)"
                     + (f", {st.get('readings')} readings" if st.get("readings") is not None else ""))
    rt = st.get("realtime")
    if rt:
        lat = (f"; reading latency p50 {rt['latency_p50_s'] * 1e3:.0f} ms, p99 {rt['latency_p99_s'] * 1e3:.0f} ms, "
               f"max {rt['latency_max_s'] * 1e3:.0f} ms" if rt.get("readings_timed") else "")
        terr = (f"; reading times off their true times by at most {rt['time_error_max_s'] * 1e6:.2f} us "
                f"({rt['readings_outside_their_segment']} outside their segment)"
                if rt.get("time_error_max_s") is not None else "")
        lines.append(f"  real time: {rt['overflows']} overflows, {rt['lost_samples']} samples lost, "
                     f"{rt['late_samples']} the twin made late{lat}{terr}; the twin's thread used "
                     f"{100 * (rt.get('twin_cpu_fraction') or 0):.0f} % of a core")
    lines.append(f"  {'mark':>6s} {'t_mission':>9s} {'lat':>11s} {'lon':>12s} {'sigma_m':>8s} {'error_m':>8s}")
    for m in res.get("marks", []):
        lines.append(f"  {m['mark']:>6s} {m.get('t_mission', math.nan):9.1f} {m['lat']:11.6f} {m['lon']:12.6f} "
                     f"{m.get('sigma_m', math.nan):8.1f} {m.get('error_m', math.nan):8.1f}"
                     + ("  early: the mission was done before this mark" if m.get("early") else ""))
    lines.append(f"  files in {res.get('out')}: {', '.join(res.get('files', []))}")
    for ln in lines:
        pr.line(ln, always=True)


TRUTH_EVERY_S = 5.0  # the twin's rover position, repeated on the status topic for monitors that join late


def truth_status(t, rover) -> dict:
    """The status message saying where the simulated transmitter is (a monitor draws it as the truth)."""
    return {"t": float(t), "source": "twin", "event": "truth", "lat": float(rover[0]), "lon": float(rover[1])}


class _PacedPublisher:
    """The reading-level mission's publisher: what the IQ-level flowgraph publishes, on the same topics, with
    the twin's truth every TRUTH_EVERY_S; at most ``speedup`` x real time (0: as fast as it goes)."""

    def __init__(self, pub, rover, speedup):
        self.pub, self.rover, self.speedup = pub, rover, float(speedup)
        self.endpoint = pub.endpoint
        self._wall0 = time.monotonic()
        self._next_truth = -math.inf

    def __call__(self, topic, msg):
        t = msg.get("t")
        if topic == "telemetry" and isinstance(t, (int, float)) and math.isfinite(t):
            if t >= self._next_truth:
                self._next_truth = t + TRUTH_EVERY_S
                self.pub.publish("status", truth_status(t, self.rover))
            if self.speedup > 0:
                ahead = t / self.speedup - (time.monotonic() - self._wall0)
                if ahead > 0:
                    time.sleep(ahead)
        self.pub.publish(topic, msg)

    def close(self):
        self.pub.close()


def _readings_publisher(args, s, pr):
    """A ZMQ publisher for the reading-level mission (None with --zmq none); another free loopback port when
    the default one is taken, as the IQ level does."""
    from ..core.publisher import JsonPublisher
    zmq = None if str(args.zmq).lower() in ("none", "", "off") else args.zmq
    if zmq is None:
        return None
    try:
        pub = JsonPublisher(zmq, allow_remote=args.allow_remote)
    except ValueError as exc:
        if zmq != build_parser().get_default("zmq") or "cannot bind" not in str(exc):
            raise
        pub = JsonPublisher("tcp://127.0.0.1:*")
    pr.line(f"{PROG}: publishing on ZMQ {pub.endpoint}" + (f" at most x{args.speedup:g} real time"
                                                           if args.speedup > 0 else ""), always=True)
    time.sleep(0.3)  # PUB/SUB: give a waiting monitor time to connect before the first messages
    return _PacedPublisher(pub, s["rover"], args.speedup)


def _run_readings(args, s, rec, pr, stop) -> int:
    from ..core.strategies import filter_preset_for, make_strategy
    from ..sim.runner import run_mission
    from .plots import plot_map
    cfg = s["config"]
    strategy = make_strategy(s["preset"], cfg, background=False)
    rec.strategy = strategy
    rec.write(_run_record(args, s, 0.0))
    _header(pr, s, rec.out, "; reading-level twin, offline")

    def observe(r):
        if r.get("kind") == "phase":
            pr.event("phase", r)
        elif r.get("kind") == "estimate":
            pr.event("estimate", r)
    rec.log.observers.append(observe)
    faults = []
    for f in s["faults"]:
        g = {"kind": f["kind"], "t": f["t"] + T0_NOMINAL_S, "duration_s": f["duration_s"]}
        if f["kind"] == "interference":
            g["inr_db"] = f.get("inr_db", 30.0)
        elif f["kind"] == "gap":
            g = {"kind": "gap", "t": g["t"], "n_samples": max(1, int(round(f["duration_s"] * 2e6)))}
        faults.append(g)
        rec.write({"kind": "fault", "t": g["t"], "t_mission": f["t"], "fault": f["kind"], "duration_s": f["duration_s"],
                   **({"inr_db": g["inr_db"]} if "inr_db" in g else {})})
    pub = _readings_publisher(args, s, pr)
    wall0 = time.monotonic()
    try:
        with stop.interrupting():  # no GNU Radio and no thread here: a signal ends the computation at once
            r = run_mission(strategy, rover=s["rover"], seed=s["seed"], mission_cfg=cfg.get("mission"),
                            filter_preset=filter_preset_for(s["preset"]), filter_overrides=cfg.get("filter"),
                            faults=faults, log=rec.log, keep_samples=True, publish=pub,
                            channel=cfg.get("channel"))
    except KeyboardInterrupt:
        from .common import stopped_line
        wall = time.monotonic() - wall0
        rec.write({"kind": "end", "t": None, "done": False, "reason": "signal", "signal": stop.signame,
                   "wall_s": wall})
        res = rec.finish({"level": "readings", "preset": s["preset"], "seed": s["seed"], "rover": list(s["rover"]),
                          "end": "signal", "done": False, "stats": {"wall_s": wall}}, plot_map=plot_map)
        _print_summary(pr, res, {"wall_s": wall})
        print(stopped_line(PROG, stop), file=sys.stderr)
        pr.line(f"{PROG}: stopped (a reading-level mission takes seconds: run it again to complete it)", always=True)
        return 0
    finally:
        if pub is not None:
            pub.close()
    wall = time.monotonic() - wall0
    for smp in r["samples"]:
        rec.on_sample(smp)
    rec.track = [(p[0], p[1], p[2], p[3]) for p in r["path"]]
    for p in rec.draw_pending(plot_map):
        pr.line(f"{PROG}: wrote {p}")
    st = {"sim_s": r["sim_s"], "wall_s": wall, "filter": r["filter_counts"], "link": r["link"],
          "targets_sent": len(r["targets_sent"])}
    ms = r["mission"]
    summary = {"level": "readings", "preset": s["preset"], "seed": s["seed"], "rover": list(s["rover"]),
               "end": "done" if r["done"] else "timeout", "done": r["done"], "phase": ms["phase"], "t0": ms["t0"],
               "t_mission": ms["t_mission"], "samples_in": ms["samples"], "accepted": ms["accepted"],
               "legs": ms["legs"], "errors": ms["errors"], "targets": len(r["targets_sent"]), "stats": st}
    rec.write({"kind": "end", "t": r["sim_s"], "done": r["done"], "reason": summary["end"],
               "t_mission": ms["t_mission"], "wall_s": wall})
    res = rec.finish(summary, plot_map=plot_map)
    _print_summary(pr, res, st)
    return 0 if r["done"] else 1


if __name__ == "__main__":
    sys.exit(main())

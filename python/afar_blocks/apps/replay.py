"""afar_replay: a recording through the PN sounder to a CSV of readings (and, later, flight records offline).

    afar_replay RECORDING -o READINGS.csv [--samp-rate RATE] [--rx-gain-db G] [--start-time T]

RECORDING is a SigMF recording (.sigmf-meta, .sigmf-data or their base name; cf32_le or ci16_le; rate, frequency
and capture times from its metadata) or a raw complex64 .cfile (give --samp-rate). The CSV has one row per PN
period that gave a reading and one column per ``meas`` key (t, power_db, quality_db, snr_db, rss_dbfs, cfo_hz,
delay_samples); windows of bad samples give no row and are counted in the summary on stderr. A progress line goes
to stderr on long recordings. Ctrl-C, SIGTERM and SIGHUP stop cleanly (exit 0; the flowgraph stopped and waited
for, the CSV flushed and closed with every reading so far).

    afar_replay --flight FLIGHT.csv -o ESTIMATES.json [...]

Offline replay of a real flight record through the radio map: handed over, with the whole command line, to
``afar_blocks.apps.replay_flight.main(argv)`` (the radio-map issue's module), which parses its own options and
may start from :func:`build_parser`.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import time

from ..core.recording import RecordingError, is_sigmf
from .common import EXIT_STATUS, StopFlag, stopped_line

PROG = "afar_replay"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Replay a recording through the PN sounder into a CSV of "
                                "readings, or (--flight) a flight record through the radio map.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter, epilog=EXIT_STATUS)
    p.add_argument("recording", nargs="?", metavar="RECORDING",
                   help="SigMF recording (.sigmf-meta/.sigmf-data/base name) or raw complex64 .cfile")
    p.add_argument("-o", "--out", metavar="OUT", help="readings CSV (or, with --flight, estimates JSON)")
    p.add_argument("--flight", metavar="FLIGHT.csv", help="replay a flight record offline instead "
                   "(afar_blocks.apps.replay_flight)")
    g = p.add_argument_group("recording replay")
    g.add_argument("-s", "--samp-rate", type=float, default=None,
                   help="sample rate of a raw .cfile (SigMF recordings carry their own)")
    g.add_argument("--rx-gain-db", type=float, default=0.0, help="receive gain subtracted from power_db, as AERPAW did")
    g.add_argument("--start-time", type=float, default=0.0,
                   help="time of the first sample when the recording has no time stamps (s)")
    g.add_argument("--max-cfo-hz", type=float, default=12e3, help="carrier offset search range (+-)")
    g.add_argument("--repeat", action="store_true", help="loop the recording until Ctrl-C")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.flight is not None:
        return _flight(parser, argv)
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.recording is None or not args.recording.strip():
        parser.error("give a RECORDING to replay (or --flight FLIGHT.csv)"
                     + (": RECORDING is empty" if args.recording is not None else ""))
    if not args.out or not args.out.strip():
        parser.error("give the readings CSV to write: -o READINGS.csv"
                     + (": OUT is empty" if args.out is not None else ""))
    try:
        with StopFlag(prog=PROG) as stop:
            return replay_recording(args, stop)
    except RecordingError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2


def _flight(parser, argv) -> int:
    """The hook for offline flight replay (issue 3): the module gets the whole command line."""
    name = f"{__package__}.replay_flight"
    if importlib.util.find_spec(name) is None:
        print(f"{PROG}: error: --flight: offline flight replay is not available in this version "
              f"(module {name} is missing)", file=sys.stderr)
        return 2
    return importlib.import_module(name).main(argv)


def replay_recording(args, stop=None) -> int:
    """RECORDING -> sounder -> readings CSV, as a GNU Radio flowgraph (file source -> pn_sounder -> sink)."""
    from gnuradio import blocks, gr

    from .. import cfile_source, pn_sounder, sigmf_source
    from .sounder_io import Progress, ReadingsSink, run

    if is_sigmf(args.recording):
        src = sigmf_source(args.recording, repeat=args.repeat)
        if args.samp_rate is not None and abs(args.samp_rate - src.samp_rate()) > 1e-6 * src.samp_rate():
            print(f"{PROG}: warning: --samp-rate {args.samp_rate:g} ignored: the SigMF metadata says "
                  f"{src.samp_rate():g}", file=sys.stderr)
    else:
        if args.samp_rate is None:
            raise RecordingError(f"{args.recording}: a raw complex64 file carries no sample rate: give --samp-rate")
        src = cfile_source(args.recording, args.samp_rate, repeat=args.repeat)
    rec = src.rec
    snd = pn_sounder(samp_rate=rec.samp_rate, rx_gain_db=args.rx_gain_db, start_time=args.start_time,
                     max_cfo_hz=args.max_cfo_hz)
    sink = ReadingsSink(csv_path=args.out)
    tb = gr.top_block("afar_replay")
    tb.connect(src, snd)
    tb.connect((snd, 0), blocks.null_sink(gr.sizeof_float))
    tb.connect((snd, 1), blocks.null_sink(gr.sizeof_float))
    tb.msg_connect(snd, "meas", sink, "meas")

    total = rec.num_samples
    prog = Progress(PROG)
    t0 = time.monotonic()
    show = not args.quiet and (args.repeat or rec.duration_s > 10.0)

    def progress():
        done = src.position() + src.passes * total
        el = time.monotonic() - t0
        sig = done / rec.samp_rate
        pct = "" if args.repeat else f" ({100.0 * src.position() / total:.0f} %)"
        prog.show(f"{sig:.1f} of {rec.duration_s:.1f} s{pct}, {sink.count} readings, "
                  f"{sig / el if el > 0 else 0:.1f}x real time")

    completed = run(tb, progress=progress if show else None, stop=stop)
    sink.close()
    prog.end()
    el = time.monotonic() - t0
    s = snd.sounder
    print(f"{PROG}: {sink.count} readings ({sink.detected} with the pilot detected) from "
          f"{rec.duration_s:.2f} s of {rec.datatype} at {rec.samp_rate:g} S/s in {el:.1f} s; "
          f"{s.bad_samples} bad samples, {snd.dropped_periods()} periods without a reading"
          f"{'' if completed else ' (stopped early)'}; wrote {args.out}", file=sys.stderr)
    if stop:
        print(stopped_line(PROG, stop), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

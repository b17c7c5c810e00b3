"""afar_record: a USRP B210 at 3.24 GHz to a SigMF recording, with rx_time in the metadata.

    afar_record -o OUT [--args type=b200] [--freq 3.24e9] [--gain 40] [--samp-rate 2e6] [--duration 60]
                [--datatype ci16_le|cf32_le]

Writes OUT.sigmf-data as it goes and OUT.sigmf-meta every 10 s and at the end. The USRP's clock is set to the
host's UNIX time and streaming starts at a timed instant, so the first capture's core:datetime is the exact time
of the first sample; every later rx_time tag (after an overflow, when samples were lost) starts a new capture
with its own core:datetime, so a replay times every reading right. ci16_le (the default) stores the B210's
samples as they come over the wire (sc16); cf32_le stores complex float32. Each overflow (a tag after lost
samples) is also a SigMF annotation of the gap (label "overflow", ``afar:lost_samples``), counted in the
global ``afar:overflows`` / ``afar:lost_samples``, and said on stderr as it happens and in the last line.
Ctrl-C, SIGTERM and SIGHUP stop cleanly (exit 0: the flowgraph stopped and waited for, the data flushed and the
metadata written: the recording is complete up to that point). Replay it with ``afar_replay OUT -o READINGS.csv``.

:class:`Recorder` is a ``gr.top_block`` whose source is a method (``make_source``), so that the tests can put a
stand-in for the B210 in its place.
"""
from __future__ import annotations

import argparse
import sys

from gnuradio import gr

from .common import EXIT_STATUS, StopFlag, add_usrp_args, stopped_line, usrp_source

PROG = "afar_record"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Record a USRP B210 to SigMF with rx_time in the metadata.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter, epilog=EXIT_STATUS)
    p.add_argument("-o", "--out", required=True, help="recording base name (OUT.sigmf-meta, OUT.sigmf-data)")
    add_usrp_args(p)
    p.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--datatype", choices=("ci16_le", "cf32_le"), default="ci16_le")
    return p


class Recorder(gr.top_block):
    """``make_source()`` -> SigmfFileSink. The source's rx_time tags become the recording's captures."""

    def __init__(self, options):
        gr.top_block.__init__(self, "afar_record")
        from .sounder_io import SigmfFileSink
        self.options = options
        ci16 = options.datatype == "ci16_le"
        self.source = self.make_source()
        self.sink = SigmfFileSink(options.out, options.samp_rate, datatype=options.datatype, ci16_input=ci16,
                                  frequency=options.freq, first_time=getattr(self, "start_time", None),
                                  description=f"afar_record: gain {options.gain:g} dB, antenna {options.antenna}",
                                  hw=f"USRP ({options.args or 'default'})")
        self.connect(self.source, self.sink)

    def make_source(self):
        from gnuradio import uhd
        o = self.options
        src, now = usrp_source(o, "sc16" if o.datatype == "ci16_le" else "fc32")
        self.start_time = float(int(now) + 1)  # a timed start on a whole second: rx_time tags it exactly
        src.set_start_time(uhd.time_spec(self.start_time))
        return src


def main(argv=None, flowgraph=None) -> int:
    """The app; ``flowgraph`` (a Recorder subclass) is for the tests, which put a stand-in in place of the B210."""
    options = build_parser().parse_args(argv)
    with StopFlag(prog=PROG) as stop:
        return _main(options, flowgraph, stop)


def _main(options, flowgraph, stop) -> int:
    from .sounder_io import run
    try:
        tb = (flowgraph or Recorder)(options)
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    print(f"{PROG}: recording {options.freq / 1e9:.6f} GHz at {options.samp_rate:g} S/s, gain {options.gain:g} dB "
          f"to {tb.sink.writer.meta_path} ({options.datatype}); Ctrl-C stops", file=sys.stderr)
    sink = tb.sink

    def progress():
        for g in sink.new_gaps():
            print(f"\n{PROG}: overflow: {g['lost_samples']} samples ({g['gap_s'] * 1e3:.1f} ms) lost before "
                  f"sample {g['offset']} ({sink.overflows()} overflows, {sink.lost_samples()} samples lost so far)",
                  file=sys.stderr)
    run(tb, duration=options.duration, progress=progress, every=0.5, stop=stop)
    sink.close()
    progress()
    w = sink.writer
    print(f"{PROG}: {w.num_samples} samples ({w.num_samples / options.samp_rate:.1f} s), "
          f"{len(w.metadata()['captures'])} capture(s) in {w.meta_path}; {sink.overflows()} overflows, "
          f"{sink.lost_samples()} samples lost", file=sys.stderr)
    if stop:
        print(stopped_line(PROG, stop), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""afar_rx_usrp: the drone's receiver, headless: a USRP B210 through the PN sounder, readings live.

    afar_rx_usrp [--args type=b200] [--freq 3.24e9] [--gain 40] [--samp-rate 2e6] [--csv READINGS.csv]
                 [--publish tcp://127.0.0.1:5557] [--quiet] [--duration S]

Every PN period (32.76 ms) gives one reading, printed on stdout (unless --quiet), appended to --csv, and
published as JSON on a ZMQ PUB socket (topic ``meas``, loopback unless --allow-remote) with --publish. The
USRP's clock is set to the host's UNIX time at start, so the readings' ``t`` (from the rx_time tags) is UNIX time.
Ctrl-C stops cleanly.

For other programs: :class:`RxUsrp` is a ``gr.top_block`` whose pieces are methods, so that a subclass can swap
the source (``make_source``; the tests put a file source in place of the B210) or add to what hangs off the
sounder (``build_receive_chain`` returns the sounder block and the name of its ``meas`` message port; the
mission will connect its blocks there).
"""
from __future__ import annotations

import argparse
import sys
import time

from gnuradio import blocks, gr

PROG = "afar_rx_usrp"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="USRP B210 -> PN sounder: readings printed, written to CSV, "
                                "published over ZMQ.", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("-a", "--args", default="type=b200", help="UHD device arguments")
    p.add_argument("-f", "--freq", type=float, default=3.24e9, help="carrier frequency (Hz)")
    p.add_argument("-g", "--gain", type=float, default=40.0, help="USRP receive gain (dB)")
    p.add_argument("-s", "--samp-rate", type=float, default=2e6, help="sample rate (S/s)")
    p.add_argument("--antenna", default="RX2", help="USRP receive antenna")
    p.add_argument("--rx-gain-db", type=float, default=None,
                   help="gain subtracted from power_db as AERPAW did (default: --gain)")
    p.add_argument("--max-cfo-hz", type=float, default=12e3, help="carrier offset search range (+-)")
    p.add_argument("--csv", metavar="FILE", help="append-free CSV of the readings (one row per PN period)")
    p.add_argument("--publish", metavar="ENDPOINT", help="publish readings as JSON (ZMQ PUB, topic 'meas')")
    p.add_argument("--allow-remote", action="store_true", help="allow --publish beyond loopback")
    p.add_argument("-q", "--quiet", action="store_true", help="do not print the readings")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    return p


class RxUsrp(gr.top_block):
    """The receive flowgraph: ``make_source()`` -> ``build_receive_chain()`` -> ``build_outputs()``."""

    def __init__(self, options, print_file=sys.stdout):
        gr.top_block.__init__(self, "afar_rx_usrp")
        self.options = options
        self.print_file = None if getattr(options, "quiet", False) else print_file
        self.source = self.make_source()
        self.sounder, self.meas_port = self.build_receive_chain(self.source)
        self.readings = self.build_outputs(self.sounder, self.meas_port)

    def make_source(self):
        """The B210: complex64 at samp_rate, its time set to the host's UNIX time (so rx_time tags are UNIX)."""
        from gnuradio import uhd
        o = self.options
        src = uhd.usrp_source(o.args, uhd.stream_args(cpu_format="fc32", channels=[0]))
        src.set_samp_rate(o.samp_rate)
        actual = src.get_samp_rate()
        if abs(actual - o.samp_rate) > 1e-6 * o.samp_rate:
            raise RuntimeError(f"the USRP runs at {actual:g} S/s, not {o.samp_rate:g}")
        src.set_center_freq(o.freq, 0)
        src.set_gain(o.gain, 0)
        if o.antenna:
            src.set_antenna(o.antenna, 0)
        src.set_time_now(uhd.time_spec(time.time()))
        return src

    def build_receive_chain(self, source):
        """source -> pn_sounder (its float outputs to null sinks). Returns (sounder block, 'meas')."""
        from .. import pn_sounder
        o = self.options
        rx_gain = o.gain if o.rx_gain_db is None else o.rx_gain_db
        snd = pn_sounder(samp_rate=o.samp_rate, rx_gain_db=rx_gain, max_cfo_hz=o.max_cfo_hz)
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


def main(argv=None) -> int:
    options = build_parser().parse_args(argv)
    from .sounder_io import run
    try:
        tb = RxUsrp(options)
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    print(f"{PROG}: receiving at {options.freq / 1e9:.6f} GHz, {options.samp_rate:g} S/s, gain {options.gain:g} dB"
          f"{'; publishing on ' + tb.publisher.endpoint if tb.publisher else ''}; Ctrl-C stops", file=sys.stderr)
    run(tb, duration=options.duration)
    tb.readings.close()
    s = tb.sounder
    print(f"{PROG}: {tb.readings.count} readings ({tb.readings.detected} with the pilot), {s.bad_samples()} bad "
          f"samples, {s.dropped_periods()} periods without a reading", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""afar_tx: the rover's transmitter: the AFAR pilot to a USRP, or to a SigMF recording for lab tests.

    afar_tx [--args ARGS] [--freq 3.24e9] [--gain 60] [--samp-rate 2e6] [--duration S]
    afar_tx --sigmf OUT --duration 5 [--snr-db 10] [--cfo-hz 2500] [--delay-samples 1234.5]
            [--clock-ppm 20] [--level-db -10] [--taps 1,0,0.3j] [--datatype ci16_le]

With ``--sigmf`` no hardware is used: the pilot goes through GNU Radio's ``channels.channel_model`` (white
noise set by ``--snr-db`` as Ec/N0, or ``--noise-voltage``; carrier offset; sample-clock offset; FIR taps) and
an exact fractional code-phase delay, into a SigMF recording whose capture carries ``--start-time`` (default:
now) as its core:datetime. ``--delay-samples D`` makes D the code phase at the start of the recording (where the
period's first sample sits), the channel model's own 3-sample advance compensated.

Ctrl-C, SIGTERM and SIGHUP stop cleanly (exit 0): the flowgraph stopped and waited for; with ``--sigmf`` the
recording flushed and its metadata written, complete up to that point.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from ..core.recording import parse_datetime
from .common import EXIT_STATUS, StopFlag, add_usrp_args, stopped_line
from ..core.waveform import PilotSpec

PROG = "afar_tx"
CHANNEL_MODEL_LATENCY = -3  # samples: channels.channel_model (its fractional resampler) advances the stream by 3
FRAC_TAPS = 33  # windowed-sinc fractional delay filter length (group delay 16 samples)


def add_pilot_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("pilot (defaults: AERPAW AFAR)")
    g.add_argument("--degree", type=int, default=12, help="LFSR degree (period 2^degree - 1 chips)")
    g.add_argument("--mask", type=int, default=0, help="LFSR mask (0: GNU Radio's default for the degree)")
    g.add_argument("--seed", type=int, default=1, help="LFSR seed")
    g.add_argument("--samples-per-chip", type=int, default=16)
    g.add_argument("--rolloff", type=float, default=0.99, help="RRC rolloff")
    g.add_argument("--ntaps", type=int, default=161, help="RRC taps")
    g.add_argument("--amplitude", type=float, default=0.6)


def pilot_from_args(args) -> PilotSpec:
    return PilotSpec(degree=args.degree, mask=args.mask, seed=args.seed, samples_per_chip=args.samples_per_chip,
                     samp_rate=args.samp_rate, rolloff=args.rolloff, ntaps=args.ntaps, amplitude=args.amplitude,
                     carrier_hz=args.freq)


def _taps(text: str) -> list[complex]:
    try:
        taps = [complex(v.strip().replace(" ", "")) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated (complex) taps such as 1,0,0.3j, got {text!r}")
    if not taps or not any(taps):
        raise argparse.ArgumentTypeError("the taps must not all be zero")
    return taps


def _start_time(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        pass
    try:
        s, f = parse_datetime(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected UNIX seconds or an ISO 8601 UTC time, got {text!r}") from None
    return s + f


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Transmit the AFAR PN pilot with a USRP, or write it "
                                "through a channel model to a SigMF recording (--sigmf).",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter, epilog=EXIT_STATUS)
    add_usrp_args(p, transmit=True)
    p.add_argument("--duration", type=float, default=None,
                   help="seconds to transmit (default: until Ctrl-C; 10 s for --sigmf)")
    add_pilot_args(p)
    g = p.add_argument_group("SigMF recording instead of a USRP (lab tests)")
    g.add_argument("--sigmf", metavar="OUT", help="write a SigMF recording OUT.sigmf-meta/-data instead")
    g.add_argument("--datatype", choices=("cf32_le", "ci16_le"), default="cf32_le")
    n = g.add_mutually_exclusive_group()
    n.add_argument("--snr-db", type=float, default=None, help="Ec/N0 of the received pilot (white noise)")
    n.add_argument("--noise-voltage", type=float, default=0.0, help="noise amplitude (rms, complex)")
    g.add_argument("--cfo-hz", type=float, default=0.0, help="carrier offset")
    g.add_argument("--delay-samples", type=float, default=0.0, help="code phase at the start, samples (fractional)")
    g.add_argument("--clock-ppm", type=float, default=0.0, help="sample-clock offset of the receiver (ppm)")
    g.add_argument("--level-db", type=float, default=0.0, help="channel gain applied to the pilot (dB)")
    g.add_argument("--taps", type=_taps, default=None, help="multipath FIR taps at the sample rate, e.g. 1,0,0.3j")
    g.add_argument("--noise-seed", type=int, default=0, help="noise generator seed")
    g.add_argument("--start-time", type=_start_time, default=None,
                   help="time of the first sample (UNIX s or ISO 8601 UTC; default now)")
    return p


def frac_delay_taps(frac: float, n: int = FRAC_TAPS) -> np.ndarray:
    """A Kaiser-windowed sinc FIR delaying by (n - 1)/2 + frac samples (0 <= frac < 1), unit DC gain; flat and
    exact in delay to far better than 1e-3 sample over the pilot's band (a tenth of the sample rate)."""
    k = np.arange(n) - (n - 1) / 2.0 - frac
    h = np.sinc(k) * np.kaiser(n, 8.0)
    return h / h.sum()


def received_pilot_power(spec: PilotSpec, level_db: float = 0.0, taps=None) -> float:
    """Power of the pilot after the channel gain and the taps (circular convolution over one period)."""
    p = spec.period.astype(np.complex128) * 10.0 ** (level_db / 20.0)
    if taps is not None:
        h = np.zeros(spec.period_samples, complex)
        h[: len(taps)] = taps
        p = np.fft.ifft(np.fft.fft(p) * np.fft.fft(h))
    return float(np.mean(np.abs(p) ** 2))


def channel_chain(spec: PilotSpec, *, snr_db=None, noise_voltage=0.0, cfo_hz=0.0, delay_samples=0.0, clock_ppm=0.0,
                  level_db=0.0, taps=None, noise_seed=0):
    """GNU Radio blocks, to connect in series after a pilot source, that make the received signal; and a dict of
    the truth (received pilot power, noise voltage, Ec/N0)."""
    from gnuradio import blocks, channels, filter as grfilter, gr

    L = spec.period_samples
    s_rx = received_pilot_power(spec, level_db, taps)
    if snr_db is not None:
        noise_voltage = math.sqrt(s_rx * spec.samples_per_chip / 10.0 ** (snr_db / 10.0))
    frac = float(delay_samples) % 1.0
    h = frac_delay_taps(frac) if frac > 1e-9 else np.array([1.0])
    group = (FRAC_TAPS - 1) // 2 if frac > 1e-9 else 0
    if taps is not None:
        h = np.convolve(h, np.asarray(taps, complex))
    d_int = int(math.floor(delay_samples)) - group - CHANNEL_MODEL_LATENCY
    skip = (-d_int) % L  # start the pilot this far into its period: a code phase of d_int
    chain = []
    if skip:
        chain.append(blocks.skiphead(gr.sizeof_gr_complex, skip))
    if level_db:
        chain.append(blocks.multiply_const_cc(10.0 ** (level_db / 20.0)))
    if len(h) > 1:
        chain.append(grfilter.fir_filter_ccc(1, [complex(v) for v in h]))
    chain.append(channels.channel_model(float(noise_voltage), float(cfo_hz) / spec.samp_rate,
                                        1.0 + float(clock_ppm) * 1e-6, [1.0], int(noise_seed)))
    truth = {"rss_dbfs": 10 * math.log10(s_rx) if s_rx > 0 else -math.inf, "noise_voltage": float(noise_voltage),
             "snr_db": (10 * math.log10(s_rx * spec.samples_per_chip / noise_voltage ** 2)
                        if noise_voltage > 0 and s_rx > 0 else math.inf),
             "cfo_hz": float(cfo_hz), "delay_samples": float(delay_samples) % L, "clock_ppm": float(clock_ppm)}
    return chain, truth


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        spec = pilot_from_args(args)
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    with StopFlag(prog=PROG) as stop:
        if args.sigmf:
            return to_sigmf(args, spec, stop)
        return to_usrp(args, spec, stop)


def to_sigmf(args, spec: PilotSpec, stop=None) -> int:
    from gnuradio import blocks, gr

    from .. import pn_source
    from .sounder_io import SigmfFileSink, run

    duration = 10.0 if args.duration is None else args.duration
    if not duration > 0:
        print(f"{PROG}: error: --duration must be positive", file=sys.stderr)
        return 2
    chain, truth = channel_chain(spec, snr_db=args.snr_db, noise_voltage=args.noise_voltage, cfo_hz=args.cfo_hz,
                                 delay_samples=args.delay_samples, clock_ppm=args.clock_ppm,
                                 level_db=args.level_db, taps=args.taps, noise_seed=args.noise_seed)
    start = time.time() if args.start_time is None else args.start_time
    n = int(round(duration * spec.samp_rate))
    desc = ("afar_tx pilot through channels.channel_model: " + ", ".join(
        f"{k}={v:g}" for k, v in truth.items()) + f", level_db={args.level_db:g}"
        + (f", taps={args.taps}" if args.taps else ""))
    try:
        sink = SigmfFileSink(args.sigmf, spec.samp_rate, datatype=args.datatype, frequency=args.freq,
                             first_time=start, description=desc, hw="afar_tx (no hardware: simulated channel)")
    except OSError as exc:
        print(f"{PROG}: error: cannot write {args.sigmf}: {exc}", file=sys.stderr)
        return 2
    tb = gr.top_block("afar_tx")
    src = pn_source(degree=spec.degree, mask=spec.mask, seed=spec.seed, samples_per_chip=spec.samples_per_chip,
                    samp_rate=spec.samp_rate, rolloff=spec.rolloff, ntaps=spec.ntaps, amplitude=spec.amplitude)
    tb.connect(src, *chain, blocks.head(gr.sizeof_gr_complex, n), sink)
    run(tb, stop=stop)
    sink.close()
    print(f"{PROG}: wrote {sink.writer.num_samples} samples ({sink.writer.num_samples / spec.samp_rate:.2f} s) to "
          f"{sink.writer.meta_path}; truth: " + ", ".join(f"{k}={v:g}" for k, v in truth.items()), file=sys.stderr)
    if stop:
        print(stopped_line(PROG, stop), file=sys.stderr)
    return 0


def to_usrp(args, spec: PilotSpec, stop=None) -> int:
    from gnuradio import gr, uhd

    from .. import pn_source
    from .sounder_io import run

    try:
        sink = uhd.usrp_sink(args.args, uhd.stream_args(cpu_format="fc32", channels=[0]))
        sink.set_samp_rate(spec.samp_rate)
        sink.set_center_freq(args.freq, 0)
        sink.set_gain(args.gain, 0)
        if args.antenna:
            sink.set_antenna(args.antenna, 0)
    except RuntimeError as exc:
        print(f"{PROG}: error: no usable USRP for --args {args.args!r}: {exc}", file=sys.stderr)
        return 1
    actual = sink.get_samp_rate()
    if abs(actual - spec.samp_rate) > 1e-6 * spec.samp_rate:
        print(f"{PROG}: error: the USRP runs at {actual:g} S/s, not {spec.samp_rate:g}", file=sys.stderr)
        return 1
    tb = gr.top_block("afar_tx")
    src = pn_source(degree=spec.degree, mask=spec.mask, seed=spec.seed, samples_per_chip=spec.samples_per_chip,
                    samp_rate=spec.samp_rate, rolloff=spec.rolloff, ntaps=spec.ntaps, amplitude=spec.amplitude)
    tb.connect(src, sink)
    print(f"{PROG}: transmitting the pilot at {args.freq / 1e9:.6f} GHz, {spec.samp_rate:g} S/s, gain {args.gain:g} "
          f"dB{'' if args.duration is None else f' for {args.duration:g} s'}; Ctrl-C stops", file=sys.stderr)
    run(tb, duration=args.duration, stop=stop)
    print(stopped_line(PROG, stop) if stop else f"{PROG}: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

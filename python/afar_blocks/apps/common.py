"""Shared pieces of the command-line programs: clean stop on SIGINT/SIGTERM, argument parsers for
positions."""
from __future__ import annotations

import argparse
import signal
import threading


class StopFlag:
    """Set by SIGINT/SIGTERM (first signal: stop cleanly; second: the default action)."""

    def __init__(self):
        self.event = threading.Event()
        self._old = {}

    def install(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.event.is_set():
            signal.signal(signum, self._old.get(signum, signal.SIG_DFL))
            raise KeyboardInterrupt
        self.event.set()

    def __bool__(self):
        return self.event.is_set()

    def wait(self, timeout=None) -> bool:
        return self.event.wait(timeout)


def latlon(text: str) -> tuple[float, float]:
    """'LAT,LON' -> (lat, lon) for argparse."""
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"{text!r} is not a latitude,longitude pair")
    return lat, lon


def add_usrp_args(p: argparse.ArgumentParser, *, transmit: bool = False) -> None:
    """GNU Radio's usual USRP options: --args, --freq, --gain, --samp-rate, --antenna (the B210 at 3.24 GHz,
    2 Msps; receive: RX2 at 40 dB, transmit: TX/RX at 60 dB)."""
    p.add_argument("-a", "--args", default="" if transmit else "type=b200", help="UHD device arguments")
    p.add_argument("-f", "--freq", type=float, default=3.24e9, help="carrier frequency (Hz)")
    p.add_argument("-g", "--gain", type=float, default=60.0 if transmit else 40.0,
                   help=f"USRP {'transmit' if transmit else 'receive'} gain (dB)")
    p.add_argument("-s", "--samp-rate", type=float, default=2e6,
                   help="sample rate (chip rate = rate / samples per chip)" if transmit else "sample rate (S/s)")
    p.add_argument("--antenna", default="TX/RX" if transmit else "RX2",
                   help=f"USRP {'transmit' if transmit else 'receive'} antenna")


def usrp_source(o, cpu_format: str = "fc32"):
    """A one-channel UHD source as the options say (args, samp_rate, freq, gain, antenna), refusing a rate the
    device does not give exactly, its time set to the host's UNIX time (so rx_time tags are UNIX). Returns
    (source, the UNIX time it was set to)."""
    import time
    from gnuradio import uhd
    src = uhd.usrp_source(o.args, uhd.stream_args(cpu_format=cpu_format, otw_format="sc16", channels=[0]))
    src.set_samp_rate(o.samp_rate)
    actual = src.get_samp_rate()
    if abs(actual - o.samp_rate) > 1e-6 * o.samp_rate:
        raise RuntimeError(f"the USRP runs at {actual:g} S/s, not {o.samp_rate:g}")
    src.set_center_freq(o.freq, 0)
    src.set_gain(o.gain, 0)
    if o.antenna:
        src.set_antenna(o.antenna, 0)
    now = time.time()
    src.set_time_now(uhd.time_spec(now))
    return src, now


def add_autopilot_args(p) -> None:
    """The options of an app that takes an external autopilot (--autopilot): which autopilot on the link, and
    the autopilot's own fence and GCS failsafe as a second safety layer (the bridge's AutopilotBridge)."""
    p.add_argument("--target-system", type=int, default=0, metavar="N",
                   help="the autopilot's MAVLink system id (default 0: whichever autopilot answers on the link)")
    p.add_argument("--vehicle-safety", choices=("require", "try", "off"), default="require",
                   help="before take-off, upload the drone box as the autopilot's own fence (RTL on breach) and set "
                        "its GCS failsafe, read back; 'require' (default) refuses to fly unless verified, 'try' "
                        "flies on the bridge's geofence alone if the autopilot has no such parameters")

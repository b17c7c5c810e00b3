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

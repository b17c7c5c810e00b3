"""Mission clocks: one time base for readings, telemetry, the mission and the digital twin.

- :class:`WallClock`: real time (seconds since the clock was made), for real flights.
- :class:`ScaledClock`: real time run ``speedup`` times faster, for an emulator in its own process.
- :class:`SimClock`: simulated time that a driver advances (the digital twin's sample count, say); threads
  that ``sleep`` on it wake when the driver has advanced far enough, so all parts of a simulation share one
  clock however fast it runs.
"""
from __future__ import annotations

import threading
import time


class Clock:
    speedup = 1.0

    def now(self) -> float:
        raise NotImplementedError

    def sleep(self, dt: float) -> None:
        raise NotImplementedError


class WallClock(Clock):
    def __init__(self, t0: float = 0.0):
        self._m0 = time.monotonic() - t0

    def now(self) -> float:
        return time.monotonic() - self._m0

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt)


class ScaledClock(Clock):
    def __init__(self, speedup: float = 1.0, t0: float = 0.0):
        if not speedup > 0:
            raise ValueError("speedup must be positive")
        self.speedup = float(speedup)
        self._m0 = time.monotonic()
        self._t0 = t0

    def now(self) -> float:
        return self._t0 + (time.monotonic() - self._m0) * self.speedup

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt / self.speedup)


class SimClock(Clock):
    """Time that moves only when :meth:`advance` or :meth:`set` is called. ``sleep`` blocks until the clock
    has moved by ``dt`` (or ``wall_timeout`` real seconds passed, so a stalled driver cannot hang a thread
    forever; then it returns False)."""

    speedup = float("inf")

    def __init__(self, t0: float = 0.0, wall_timeout: float = 30.0):
        self._t = float(t0)
        self._cv = threading.Condition()
        self.wall_timeout = wall_timeout
        self._closed = False

    def now(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        with self._cv:
            if t > self._t:
                self._t = float(t)
                self._cv.notify_all()

    def advance(self, dt: float) -> None:
        self.set(self._t + dt)

    def close(self) -> None:
        """Wake every sleeper for good (end of simulation)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def sleep(self, dt: float) -> bool:
        target = self._t + max(0.0, dt)
        deadline = time.monotonic() + self.wall_timeout
        with self._cv:
            while self._t < target and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.5))
        return True

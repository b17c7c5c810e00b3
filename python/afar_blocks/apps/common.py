"""Shared pieces of the command-line programs: the clean stop on SIGINT/SIGTERM/SIGHUP and the exit status
every app documents (:class:`StopFlag`, :data:`EXIT_STATUS`), argument parsers for positions and USRPs."""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import select
import signal
import sys
import textwrap
import threading
import time


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

EXIT_STATUS = textwrap.fill("exit status: 0 when the work is done, and after a clean stop on SIGINT (Ctrl-C), SIGTERM or SIGHUP "
               "(what is running is stopped and waited for, files flushed and closed); 1 an error at run time (or "
               "a mission that could not be completed); 2 a bad command line or input; 128+N when signal N comes "
               "again more than 2 s after the first, while stopping (exit at once, files as last flushed).", 79)


class StopFlag:
    """The one way every app stops on SIGINT, SIGTERM and SIGHUP.

    The first signal sets the flag (``stop``, ``stop.wait(t)``, ``stop.signame``): the app's loop notices it,
    stops its flowgraph, waits for it, closes its files and returns 0. The same signal delivered again within
    ``grace_s`` is the same request (``timeout`` and a terminal send it to the process and then to its process
    group: twice) and is ignored. A signal that comes later, while the app is still stopping, exits at once with
    128+N through ``os._exit``: Python never unwinds with GNU Radio's threads still running (that is what gave
    "terminate called" from a flowgraph thread), and the JSON-lines files are complete to their last line.

    Inside ``with stop.interrupting():`` (work with no flowgraph and no thread of ours, such as the reading-level
    mission) the first signal raises KeyboardInterrupt instead, so that a long computation ends at once.
    ``install()`` takes the three signals; ``restore()`` (or leaving ``with StopFlag() as stop:``) gives them back
    (unless one came: then they are ignored while the process ends, see :meth:`restore`)."""

    def __init__(self, grace_s: float = 2.0, prog: str = ""):
        # Not a threading.Event: its set() takes the lock its wait() holds for a moment on every wake-up, so a
        # signal handled in that moment (the handler runs in the main thread, inside wait()) waited for a lock
        # its own thread held, for ever. An app's loop of stop.wait(0.1) rarely hung on SIGTERM (it hung one
        # CI run's afar_vehicle_sim); a loop of stop.wait(0) hung in 27 stops of 40. The handler now only
        # assigns and writes one byte to a pipe; the waiters (any thread) poll its read end, which stays
        # readable once written.
        self._set = False
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self.grace_s = float(grace_s)
        self.prog = prog
        self.signum = None
        self._t_first = None
        self._old = {}
        self._interrupt = 0

    def install(self):
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def restore(self) -> None:
        """Give the signals back to their earlier handlers; but not once one has come: the app has stopped and
        is ending, and the same signal delivered again (to its group, a moment later) must not kill it in its
        last moments. Python puts the default action back for every handler of its own as it finalizes (GNU
        Radio's teardown can take a second), so the stop signals are then ignored instead, to the end."""
        for sig, handler in self._old.items():
            if self._set:
                signal.signal(sig, signal.SIG_IGN)
            else:
                signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._old = {}

    def __enter__(self):
        return self.install()

    def __exit__(self, *exc):
        self.restore()
        return False

    @property
    def signame(self) -> str:
        return "" if self.signum is None else signal.Signals(self.signum).name

    def _handler(self, signum, frame):
        now = time.monotonic()
        if not self._set:
            self.signum = signum
            self._t_first = now
            self.set()
            if self._interrupt:
                raise KeyboardInterrupt
            return
        if now - self._t_first < self.grace_s:
            return  # the same request, delivered twice (to the process and to its group)
        name = signal.Signals(signum).name
        try:
            sys.stdout.flush()
            sys.stderr.write(f"{self.prog or 'afar'}: {name} again while stopping: exiting now\n")
            sys.stderr.flush()
        finally:
            os._exit(128 + signum)

    @contextlib.contextmanager
    def interrupting(self):
        """A block in which a stop signal raises KeyboardInterrupt (raised at once if one came before)."""
        if self._set:
            raise KeyboardInterrupt
        self._interrupt += 1
        try:
            yield self
        finally:
            self._interrupt -= 1

    def set(self) -> None:
        """Raise the flag (what the first signal does; also for a stop the app decides itself). Takes no lock:
        safe in a signal handler."""
        self._set = True
        try:
            os.write(self._w, b"s")
        except OSError:  # the pipe is full (written before) or closed: the flag alone is enough then
            pass

    def __bool__(self):
        return self._set

    def wait(self, timeout=None) -> bool:
        """Block until the flag is raised or ``timeout`` seconds pass (None: no limit); returns the flag."""
        if self._set or (timeout is not None and timeout <= 0):
            return self._set
        poller = select.poll()   # poll, not select: no limit on the descriptor's number in a busy process
        poller.register(self._r, select.POLLIN)
        poller.poll(None if timeout is None else 1000.0 * timeout)  # retried across signals (PEP 475)
        return self._set

    def __del__(self):
        for fd in (getattr(self, "_r", None), getattr(self, "_w", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass


def die_with_parent(signum) -> None:
    """For a child's ``preexec_fn`` (after fork, before exec): ``signum`` when the parent goes, however it goes
    (Linux prctl PR_SET_PDEATHSIG; nothing where there is none), and the stop signals ignored from the start
    (:func:`ignore_stop_signals`, kept through exec): the parent ends its children itself."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signum)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    ignore_stop_signals()


def ignore_stop_signals() -> None:
    """SIGINT, SIGTERM and SIGHUP ignored from now on (and through exec: a child being started keeps them
    ignored until its own code sets handlers)."""
    for sig in STOP_SIGNALS:
        try:
            signal.signal(sig, signal.SIG_IGN)
        except (ValueError, OSError):  # not the main interpreter's main thread: leave it as it is
            pass


_CHILDREN_IGNORE = {"hook": False, "depth": 0}


@contextlib.contextmanager
def children_ignore_stop_signals():
    """Inside this block, every process this one forks starts with SIGINT, SIGTERM and SIGHUP ignored, and
    keeps them ignored through exec: the stop is this process's to decide, and it ends its children itself.

    For worker pools (joblib's loky forks and then execs a fresh interpreter, and ends its workers with
    SIGKILL). A Ctrl-C, or ``timeout``, systemd or a terminal signalling the whole process group, reaches the
    workers too. A worker halfway through importing joblib then printed a KeyboardInterrupt traceback on the
    app's stderr, and a worker killed by a SIGTERM before the app had noticed its own made loky log a
    TerminatedWorkerError, although the app stopped cleanly. Python keeps a signal ignored that was ignored
    when it started (it puts its KeyboardInterrupt handler only over the default action), so a worker started
    this way never sees the group's signal. Subprocesses (``subprocess`` runs no fork hooks) are not concerned:
    they handle their own stop. Outside the block (a library caller's later forks) nothing changes."""
    state = _CHILDREN_IGNORE
    if not state["hook"]:
        def _in_child():
            if state["depth"] > 0:   # the child has the parent's memory: the block was open at the fork
                ignore_stop_signals()
        os.register_at_fork(after_in_child=_in_child)
        state["hook"] = True
    state["depth"] += 1
    try:
        yield
    finally:
        state["depth"] -= 1


def stopped_line(prog: str, stop: StopFlag) -> str:
    """What an app says on stderr when a signal stopped it."""
    return f"{prog}: stopped by {stop.signame or 'a signal'}"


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

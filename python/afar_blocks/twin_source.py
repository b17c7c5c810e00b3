"""twin_source: the IQ-level digital twin, a GNU Radio source of the pilot as the drone receives it.

The thin GNU Radio shell over :class:`afar_blocks.sim.twin_iq.IqTwin` (pure numpy): telemetry in (message
port ``telemetry``, fault commands on ``control``), complex samples out at the pilot's sample rate, with an
``rx_time`` tag (mission clock) on the first sample and after every gap, as UHD tags its streams.

It is the master of simulated time: after each chunk it advances its :class:`~afar_blocks.core.clock.SimClock`
(passed in, or created: ``self.clock``) by the duration of the samples it produced (gaps included), optionally
throttled to ``max_speedup`` x real time, and, with ``sync_telemetry``, before producing a chunk it waits
(up to ``sync_timeout_s`` of wall time) until telemetry has caught up with its own time, so that a vehicle
emulator on the same clock and the twin stay in step.
"""
import threading
import time

import numpy as np
import pmt
from gnuradio import gr

from .core.clock import SimClock
from .pmtutil import from_pmt
from .sim.twin_iq import IqTwin
from .sim.twin_process import RemoteIqTwin


class twin_source(gr.sync_block):
    """Source of the pilot through the twin's channel at the drone's position.

    Parameters: ``rover_lat``, ``rover_lon`` (the hidden transmitter); ``seed``; ``params`` (path of a channel
    JSON, '' for the calibrated one, or a dict); ``overrides`` (dict merged on the parameters); ``clock`` (a
    SimClock to drive, else one is created at ``t0``); ``max_speedup`` (0: as fast as possible);
    ``sync_telemetry``, ``sync_timeout_s``, ``telemetry_lag_s`` (how far telemetry may trail the twin's time);
    ``truth`` (a callable t -> state with lat, lon, alt_m, heading_deg, pitch_deg, roll_deg, e.g.
    ``VehicleSim.state_at``: the channel then follows the true state, telemetry only paces the twin);
    ``start_lat``, ``start_lon``, ``start_alt_m`` (where the drone is before any telemetry; default the
    launch point on the ground); ``link_db``, ``power_offset_db``, ``ppm`` (fix the per-flight draws);
    ``interference`` [(start_s, duration_s, inr_db)], ``gaps`` [(t_s, n_samples)]; ``chunk`` (max samples per
    work call, for the clock's granularity); ``channel`` (the channel model, ``sim/channels``: '' or 'afar' for
    the calibrated one, 'free-space-clipping', 'two-ray', 'field', 'module:Class', or a dict ``{model: ...,
    parameters}``; ``overrides`` are then its parameters); ``process`` (synthesize in a child process,
    :mod:`afar_blocks.sim.twin_process`: the same samples, without sharing this process's GIL; ``close()``
    ends it)."""

    def __init__(self, rover_lat=35.7281, rover_lon=-78.6973, seed=0, params="", overrides=None, clock=None,
                 t0=0.0, max_speedup=0.0, sync_telemetry=True, sync_timeout_s=2.0, telemetry_lag_s=0.25,
                 truth=None, start_lat=None, start_lon=None, start_alt_m=0.0, link_db=None, power_offset_db=None,
                 ppm=None, interference=(), gaps=(), chunk=16384, channel=None, process=False):
        gr.sync_block.__init__(self, name="afar_twin_source", in_sig=None, out_sig=[np.complex64])
        kind = RemoteIqTwin if process else IqTwin
        self.remote = bool(process)
        self.error = None
        self.twin = kind(rover_lat, rover_lon, seed=seed, params=params or None, overrides=overrides,
                         t0=t0, start_lat=start_lat, start_lon=start_lon, start_alt_m=start_alt_m,
                         link_db=link_db, power_offset_db=power_offset_db, ppm=ppm, truth=truth,
                         channel=channel or None)
        for burst in interference or ():
            self.twin.add_interference(*burst)
        for g in gaps or ():
            self.twin.add_gap(*g)
        self.clock = clock if clock is not None else SimClock(t0)
        if abs(self.clock.now() - t0) > 1e-9:
            self.twin.set_time(self.clock.now())
        self.max_speedup = float(max_speedup)
        self.sync_telemetry = bool(sync_telemetry)
        self.sync_timeout_s = float(sync_timeout_s)
        self.telemetry_lag_s = float(telemetry_lag_s)
        self.chunk = int(chunk)
        self.sync_timeouts = 0
        self._free_run = False
        self._cv = threading.Condition()
        self._stopping = False
        self._wall0 = None
        self._sim0 = None
        self.set_output_multiple(1)
        self.message_port_register_in(pmt.intern("telemetry"))
        self.set_msg_handler(pmt.intern("telemetry"), self._on_telemetry)
        self.message_port_register_in(pmt.intern("control"))
        self.set_msg_handler(pmt.intern("control"), self._on_control)
        self.rejected = 0

    # --- message handlers: parse and hand over, nothing slow
    def _on_telemetry(self, msg):
        try:
            d = from_pmt(msg)
            self.twin.add_telemetry(d)
        except (ValueError, KeyError, TypeError):
            self.rejected += 1
            return
        with self._cv:
            self._free_run = False
            self._cv.notify_all()

    def _on_control(self, msg):
        try:
            d = from_pmt(msg)
            kind = d.get("fault")
            if kind == "interference":
                self.twin.add_interference(float(d["start_s"]), float(d["duration_s"]), float(d["inr_db"]))
            elif kind == "gap":
                self.twin.add_gap(float(d["t_s"]), int(d["n_samples"]))
            else:
                raise ValueError(kind)
        except (ValueError, KeyError, TypeError):
            self.rejected += 1

    # --- the public fault hooks (also usable from Python directly)
    def add_interference(self, start_s, duration_s, inr_db):
        """A burst of white interference ``inr_db`` above the thermal noise, from ``start_s`` for
        ``duration_s`` seconds of mission time."""
        self.twin.add_interference(start_s, duration_s, inr_db)

    def add_gap(self, t_s, n_samples):
        """Drop ``n_samples`` samples at mission time ``t_s`` (the clock still moves by their duration; the
        next sample carries a new rx_time tag)."""
        self.twin.add_gap(t_s, n_samples)

    @property
    def channel(self):
        return self.twin.channel

    def now(self):
        """The twin's own time (mission clock) of its next sample."""
        return self.twin.t

    # --- streaming
    def start(self):
        self._stopping = False
        self._wall0 = time.monotonic()
        self._sim0 = self.twin.t
        return True

    def stop(self):
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        return True

    def close(self):
        """End the twin's child process (``process``; idempotent; nothing to do in-process)."""
        if self.remote:
            self.twin.close()

    def _wait_for_telemetry(self):
        if not self.sync_telemetry or self._free_run:
            return
        need = self.twin.t - self.telemetry_lag_s
        if self.twin.last_telemetry_t is None and self.twin.truth is None and need <= 0:
            return
        deadline = time.monotonic() + self.sync_timeout_s
        with self._cv:
            while not self._stopping:
                last = self.twin.last_telemetry_t
                if last is not None and last >= need:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    self.sync_timeouts += 1
                    self._free_run = True  # until telemetry comes back: no waiting on every chunk
                    return
                self._cv.wait(min(left, 0.05))

    def _throttle(self):
        if self.max_speedup <= 0 or self._wall0 is None:
            return
        ahead = (self.twin.t - self._sim0) / self.max_speedup - (time.monotonic() - self._wall0)
        if ahead > 0:
            time.sleep(min(ahead, 0.5))

    def work(self, input_items, output_items):
        out = output_items[0]
        n = min(len(out), self.chunk)
        if n <= 0:
            return 0
        self._wait_for_telemetry()
        if self._stopping:
            return -1
        self._throttle()
        start_index = self.nitems_written(0)
        if self.remote:
            try:
                _, tags = self.twin.generate(n, out)
            except RuntimeError as exc:  # the child failed or went: the stream ends, the error is kept
                self.error = str(exc)
                self.logger.error(self.error)
                return -1
        else:
            x, tags = self.twin.generate(n)
            out[:n] = x
        for offset, t in tags:
            secs = int(np.floor(t))
            frac = float(t - secs)
            self.add_item_tag(0, start_index + offset, pmt.intern("rx_time"),
                              pmt.make_tuple(pmt.from_uint64(max(secs, 0)), pmt.from_double(frac)))
        self.clock.set(self.twin.t)
        return n

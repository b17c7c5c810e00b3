"""sample_filter: readings + telemetry -> radio-map samples (a thin shell over core.sample_filter).

Message ports: in ``meas`` (sounder readings), ``telemetry`` (drone positions), ``control`` (``{"mode": "hover",
"duration_s": 6}``, ``{"mode": "continuous"}``, ``{"mode": "off"}``); out ``sample`` (every sample, accepted or
not, DESIGN.md keys plus kind/bound_db/floor_db). The handlers only convert and enqueue; the filter runs in the
block's own thread, which takes whatever has queued in one go (consecutive readings as one vectorised batch).
"""
from __future__ import annotations

import math
import queue
import threading
import time

import pmt
from gnuradio import gr

from .core.messages import MessageError
from .core.sample_filter import SampleFilter, filter_config
from .pmtutil import STOP as _STOP, QueuedHandlers, json_config, to_pmt


class sample_filter(QueuedHandlers, gr.basic_block):
    """Sample filter. ``preset``: "default" (continuous bins, pilot-lost readings kept as censored, saturation
    flagged) or "paper" (hover samples, quality-variance rule); ``config``: a dict or JSON object overriding any
    field of core.sample_filter.FilterConfig (e.g. ``{"bin_s": 2.0}``)."""

    _thread_name = "afar-sample-filter"
    _stop_timeout_s = 5.0
    FLOOD_RATE = 3.0     # readings arriving this much faster than the wall clock are a flood (see _expire_if_stale)

    def __init__(self, preset: str = "default", config="", max_queue: int = 100000, telemetry_wall_s: float = 2.0):
        gr.basic_block.__init__(self, name="afar_sample_filter", in_sig=None, out_sig=None)
        over = dict(json_config(config, "sample_filter config"))
        # GNU Radio drains each input port's queue in turn, so readings can run far ahead (in stream time) of
        # the telemetry that goes with them when the flowgraph runs faster than real time. Here a reading
        # waits for a fix after it; only when no telemetry has come for telemetry_wall_s seconds of wall time
        # are the waiting readings judged (and, lacking telemetry around them, counted and left out), and not
        # while the readings come in faster than the wall clock (a flood: their telemetry is queued behind them).
        over.setdefault("telemetry_timeout_s", 1e9)
        self.core = SampleFilter(filter_config(preset, over))
        self.telemetry_wall_s = float(telemetry_wall_s)
        self._last_tel_wall = time.monotonic()
        self.preset = preset
        self._init_queue(max_queue)
        self._lock = threading.Lock()
        self.n_out = 0
        self._p_meas, self._p_tel, self._p_ctl = pmt.intern("meas"), pmt.intern("telemetry"), pmt.intern("control")
        self._p_sample = pmt.intern("sample")
        for p in (self._p_meas, self._p_tel, self._p_ctl):
            self.message_port_register_in(p)
        self.message_port_register_out(self._p_sample)
        self.set_msg_handler(self._p_meas, self._on_meas)
        self.set_msg_handler(self._p_tel, self._on_tel)
        self.set_msg_handler(self._p_ctl, self._on_ctl)

    # handlers: convert and enqueue only (QueuedHandlers._put)
    def _on_meas(self, msg):
        self._put("meas", msg)

    def _on_tel(self, msg):
        self._last_tel_wall = time.monotonic()
        self._put("telemetry", msg)

    def _on_ctl(self, msg):
        self._put("control", msg)

    # GNU Radio life cycle: QueuedHandlers.start/stop run _run in the block's own thread
    def _run(self):
        while True:
            try:
                item = self._q.get(timeout=0.25)
            except queue.Empty:
                self._expire_if_stale()
                continue
            items = [item]
            while True:                       # take everything queued: one batch
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    break
            stop = any(it is _STOP for it in items)
            items = [it for it in items if it is not _STOP]
            # restore the time order across ports (telemetry first at equal times; control keeps its place)
            items = self._time_order(items)
            try:
                self._handle_batch(items)
                self._expire_if_stale()
            finally:
                self._n_done += len(items)
            if stop:
                with self._lock:
                    out = self.core.flush()
                self._publish(out)
                return

    def _expire_if_stale(self):
        span = self.core.pending_span
        if span is None:
            return
        wall = time.monotonic() - self._last_tel_wall
        if wall <= self.telemetry_wall_s:
            return
        # A flood (a replay faster than real time, or a loaded machine where GNU Radio drains the meas port
        # before the telemetry port) runs the readings' own clock ahead of the wall clock: their telemetry is
        # queued behind them, not lost. Readings are judged without it only once the wall clock has caught up
        # with them (at most FLOOD_RATE x faster), as a real outage at 1x does after telemetry_wall_s.
        last_tel = self.core.track.last_t
        since = span[1] - (last_tel if math.isfinite(last_tel) else span[0])
        if since > self.FLOOD_RATE * wall + self.telemetry_wall_s:
            return
        with self._lock:
            out = self.core.expire()
        self._publish(out)

    @staticmethod
    def _time_order(items):
        def key(k_item):
            k, (kind, msg) = k_item
            try:
                t = float(msg.get("t", math.nan)) if kind != "control" else math.nan
            except (TypeError, ValueError, AttributeError):
                t = math.nan
            return (t if math.isfinite(t) else math.inf, 0 if kind == "telemetry" else 1, k)
        if all(kind == "control" for kind, _ in items):
            return items
        # control messages apply at the time of the reading before them: sort the others, keep controls in
        # place relative to their neighbours by giving them the previous item's time
        last = -math.inf
        keyed = []
        for k, (kind, msg) in enumerate(items):
            if kind == "control":
                keyed.append(((last, 2, k), (kind, msg)))
                continue
            kk = key((k, (kind, msg)))
            last = kk[0] if math.isfinite(kk[0]) else last
            keyed.append((kk, (kind, msg)))
        keyed.sort(key=lambda x: x[0])
        return [it for _, it in keyed]

    def _handle_batch(self, items):
        out = []
        i = 0
        with self._lock:
            while i < len(items):
                kind, msg = items[i]
                try:
                    if kind == "meas":
                        j = i
                        while j < len(items) and items[j][0] == "meas":
                            j += 1
                        batch = [m for _, m in items[i:j]]
                        for m in batch:
                            for k in ("t", "power_db", "quality_db"):
                                if k not in m:
                                    raise MessageError(f"meas message lacks {k}")
                        out += self.core.add_readings([float(m["t"]) for m in batch],
                                                      [float(m["power_db"]) for m in batch],
                                                      [float(m["quality_db"]) for m in batch],
                                                      gap=[bool(m.get("gap", False)) for m in batch])
                        i = j
                        continue
                    if kind == "telemetry":
                        out += self.core.telemetry_msg(msg)
                    elif kind == "control":
                        out += self.core.control(msg)
                except (MessageError, ValueError, TypeError) as exc:
                    self._error(f"{kind}: {exc}")
                i += 1
        self._publish(out)

    def _publish(self, samples):
        for s in samples:
            d = {k: v for k, v in s.items() if isinstance(v, (str, int, float, bool))}
            self.message_port_pub(self._p_sample, to_pmt(d))
            self.n_out += 1

    # for the flowgraph's owner
    def counts(self) -> dict:
        with self._lock:
            return dict(self.core.counts, dropped=self.dropped, errors=self.errors, published=self.n_out)

    def pending(self) -> int:
        """Messages queued or being handled (0: idle)."""
        return self._n_in - self._n_done

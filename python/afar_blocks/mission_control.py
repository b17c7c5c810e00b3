"""mission_control: the mission (takeoff, search, marks, return) as a GNU Radio message block.

A thin shell over :class:`afar_blocks.core.mission.Mission`: message ports in ``telemetry`` (from the
mavlink_bridge), ``sample`` (from the sample_filter) and ``status`` (the bridge's); out ``command`` and
``target`` (to the bridge), ``control`` (to the sample filter), ``estimate``, ``map`` and ``status`` (to
monitors and logs). Handlers only enqueue; the mission runs in the block's own thread, ticking on the mission
clock (a WallClock for a real flight, the digital twin's SimClock in simulation), so a slow map update never
holds up the flowgraph.
"""
from __future__ import annotations

import queue
import threading

import pmt
from gnuradio import gr

from .core.clock import WallClock
from .core.jsonlog import JsonLinesWriter
from .core.mission import Mission, MissionConfig
from .pmtutil import STOP, QueuedHandlers, to_pmt

IN_PORTS = ("telemetry", "sample", "status")
OUT_PORTS = ("command", "target", "control", "estimate", "map", "status")


def _flat(msg: dict) -> dict:
    """PMT-able copy: nested lists/dicts are kept (pmt.to_pmt handles them), None becomes NaN."""
    return {k: (float("nan") if v is None else v) for k, v in msg.items()}


class mission_control(QueuedHandlers, gr.basic_block):
    """The mission. ``strategy``: a Strategy object, or a preset name ("default", "paper", "lawnmower")
    built by :func:`afar_blocks.core.strategies.make_strategy` with ``config`` (a dict or a JSON/TOML file
    path whose sections override any parameter). ``clock``: the mission clock (default WallClock)."""

    _thread_name = "afar-mission"

    def __init__(self, strategy="default", config="", clock=None, tick_hz: float = 10.0, log_path: str = "",
                 rover_hint=None, field=None, mission=None):
        gr.basic_block.__init__(self, name="afar_mission_control", in_sig=None, out_sig=None)
        from .core.field import AFAR_FIELD
        from .core.mission import config_from_file
        field = field or AFAR_FIELD
        cfg = config_from_file(config) if isinstance(config, str) and config else dict(config or {})
        if isinstance(strategy, str):
            from .core.strategies import make_strategy
            strategy = make_strategy(strategy, cfg, field=field)
        self.clock = clock if clock is not None else WallClock()
        self._log = JsonLinesWriter(log_path) if log_path else None
        self.mission = mission if mission is not None else Mission(
            strategy, MissionConfig.from_dict(cfg.get("mission")), field=field, log=self._log)
        if mission is not None and self._log is not None:
            mission.log = self._log
        self.tick_s = 1.0 / float(tick_hz)
        self._init_queue(max_queue=100000)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        for name in IN_PORTS:
            self.message_port_register_in(pmt.intern(name))
        for name in OUT_PORTS:
            self.message_port_register_out(pmt.intern(name))
        self.set_msg_handler(pmt.intern("telemetry"), self._on_telemetry)
        self.set_msg_handler(pmt.intern("sample"), self._on_sample)
        self.set_msg_handler(pmt.intern("status"), self._on_status)
        self.outputs = {name: 0 for name in OUT_PORTS}

    # handlers: convert and enqueue only (QueuedHandlers._put; a malformed message counts in errors)
    def _on_telemetry(self, msg):
        self._put("telemetry", msg)

    def _on_sample(self, msg):
        self._put("sample", msg)

    def _on_status(self, msg):
        self._put("status", msg)

    # the mission's thread
    def start(self):
        self._stop.clear()
        return QueuedHandlers.start(self)

    def stop(self):
        self._stop.set()
        QueuedHandlers.stop(self)
        if self._log is not None:
            self._log.close()
        return True

    def _run(self):
        m = self.mission
        while not self._stop.is_set():
            while True:
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
                if item is STOP:
                    return
                kind, msg = item
                with self._lock:
                    if kind == "telemetry":
                        m.on_telemetry(msg)
                    elif kind == "sample":
                        m.on_sample(msg)
                    else:
                        m.on_status(msg)
            with self._lock:
                out = m.tick(self.clock.now())
            for port, msg in out:
                self.outputs[port] += 1
                self.message_port_pub(pmt.intern(port), to_pmt(_flat(msg)))
            self.clock.sleep(self.tick_s)

    # for the flowgraph's owner
    @property
    def done(self) -> bool:
        return self.mission.done

    def summary(self) -> dict:
        with self._lock:
            return self.mission.summary()

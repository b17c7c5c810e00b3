"""radio_mapper: samples -> radio map, rover estimate and next waypoint (a thin shell over core.radio_map and
core.planner).

Message ports: in ``sample`` (from sample_filter), ``telemetry`` (drone position, mission clock); out ``target``
(the next waypoint, DESIGN.md keys plus hover_s), ``estimate`` (t_mission, lat, lon, sigma_m, mark "live", and
"3min"/"10min" when the mission time crosses 180 s / 600 s after takeoff) and ``status``. The handlers only
convert and enqueue; the map update, the estimate and the planner run in the block's own thread, and a
hyperparameter refit (when the preset's map asks for it) in one more thread, swapped in when done, so the
flowgraph never waits.

Targets: a new one when there is none yet and the drone is airborne, when the drone has come within
``arrive_m`` of the current one (and, for a hover target, a sample ending after the arrival came in), or every
``replan_s`` seconds of mission time.
"""
from __future__ import annotations

import math
import threading
import time

import pmt
from gnuradio import gr

from .core.geodesy import distance_m
from .core.radio_map import BackgroundRefit, PhysicsRadioMap, make_radio_map
from .core.planner import make_planner
from .pmtutil import STOP as _STOP, QueuedHandlers, json_config, to_pmt

MARKS = ((180.0, "3min"), (600.0, "10min"))


class radio_mapper(QueuedHandlers, gr.basic_block):
    """Radio map + planner. ``preset`` "default" or "paper"; ``config``: a dict / JSON object with optional
    sections ``{"map": {...}, "planner": {...}}`` overriding core.radio_map.MapConfig and
    core.planner.PlannerConfig fields. ``takeoff_t``: the mission clock's takeoff time (NaN: the first telemetry
    above 1 m). ``plan``: publish targets (False: map and estimates only)."""

    _thread_name = "afar-radio-mapper"
    _stop_timeout_s = 10.0

    def __init__(self, preset: str = "default", config="", takeoff_t: float = math.nan, plan: bool = True,
                 arrive_m: float = 5.0, replan_s: float = 10.0, max_queue: int = 10000):
        gr.basic_block.__init__(self, name="afar_radio_mapper", in_sig=None, out_sig=None)
        cfg = json_config(config, "radio_mapper config")
        bad = sorted(set(cfg) - {"map", "planner"})
        if bad:
            raise ValueError(f"radio_mapper config sections must be 'map' and/or 'planner', got {bad}")
        self.preset = preset
        self.lock = threading.Lock()
        self.map = make_radio_map(preset, cfg.get("map"))
        self.planner = make_planner(preset, cfg.get("planner"))
        self.refitter = BackgroundRefit(self)
        self.plan = bool(plan)
        self.arrive_m = float(arrive_m)
        self.replan_s = float(replan_s)
        self.takeoff_t = float(takeoff_t)
        self._init_queue(max_queue)
        self.drone = None
        self.target = None
        self._target_t = -math.inf
        self._arrived_t = None
        self._marks_done = set()
        self._next_refit = None
        self.samples = []
        self.update_ms = []
        self.events = []
        self._p_sample, self._p_tel = pmt.intern("sample"), pmt.intern("telemetry")
        self._p_target, self._p_est, self._p_status = pmt.intern("target"), pmt.intern("estimate"), pmt.intern("status")
        self.message_port_register_in(self._p_sample)
        self.message_port_register_in(self._p_tel)
        for p in (self._p_target, self._p_est, self._p_status):
            self.message_port_register_out(p)
        self.set_msg_handler(self._p_sample, self._on_sample)
        self.set_msg_handler(self._p_tel, self._on_tel)

    # handlers: convert and enqueue only (QueuedHandlers._put)
    def _on_sample(self, msg):
        self._put("sample", msg)

    def _on_tel(self, msg):
        self._put("telemetry", msg)

    # GNU Radio life cycle: QueuedHandlers.start runs _run in the block's own thread
    def stop(self):
        QueuedHandlers.stop(self)
        self.refitter.join(timeout=10.0)
        return True

    # the block's thread
    def _run(self):
        while True:
            item = self._q.get()
            if item is _STOP:
                return
            kind, msg = item
            try:
                if kind == "sample":
                    self._handle_sample(msg)
                else:
                    self._handle_telemetry(msg)
            except Exception as exc:      # a bad message or a failed update: keep the last good map
                self._error(f"{kind}: {exc!r}")
                self._status("error", detail=str(exc)[:200])
            finally:
                self._n_done += 1

    def t_mission(self, t):
        return t - self.takeoff_t if math.isfinite(self.takeoff_t) else math.nan

    def _handle_telemetry(self, msg):
        for k in ("t", "lat", "lon", "alt_m"):
            if k not in msg:
                raise ValueError(f"telemetry message lacks {k}")
        t = float(msg["t"])
        self.drone = {"t": t, "lat": float(msg["lat"]), "lon": float(msg["lon"]), "alt_m": float(msg["alt_m"])}
        if not math.isfinite(self.takeoff_t) and self.drone["alt_m"] > 1.0:
            self.takeoff_t = t
        tm = self.t_mission(t)
        for mark, name in MARKS:
            if math.isfinite(tm) and tm >= mark and name not in self._marks_done:
                self._marks_done.add(name)
                self._publish_estimate(tm, name)
        self._maybe_plan(tm, new_sample=None)

    def _handle_sample(self, s):
        t0 = time.perf_counter()
        with self.lock:
            changed = self.map.add_sample(s)
            est = self.map.estimate() if changed else None
            n_meas = self.map.n_measured
        self.samples.append(s)
        if changed:
            tm = self.t_mission(float(s.get("t_end", math.nan)))
            self._publish_estimate(tm, "live", est)
            self._maybe_refit(n_meas)
        self._maybe_plan(self.t_mission(float(s.get("t_end", math.nan))), new_sample=s)
        self.update_ms.append(1e3 * (time.perf_counter() - t0))
        self._status("sample", accepted=bool(s.get("accepted")), kind=str(s.get("kind", "")),
                     update_ms=self.update_ms[-1])

    def _maybe_refit(self, n_meas):
        m = self.map
        if not (isinstance(m, PhysicsRadioMap) and m.cfg.refit):
            return
        if self._next_refit is None:
            self._next_refit = m.cfg.refit_every
        if n_meas >= self._next_refit and self.refitter.start():
            self._next_refit = n_meas + m.cfg.refit_every

    def _maybe_plan(self, tm, new_sample):
        if not self.plan or self.drone is None or not math.isfinite(self.takeoff_t):
            return
        d = self.drone
        if d["alt_m"] < 1.0:
            return
        need = self.target is None
        if self.target is not None:
            if distance_m(d["lat"], d["lon"], self.target["lat"], self.target["lon"]) <= self.arrive_m:
                if self._arrived_t is None:
                    self._arrived_t = d["t"]
                hover = float(self.target.get("hover_s", 0.0))
                if hover <= 0:
                    need = True
                elif new_sample is not None and float(new_sample.get("t_end", -math.inf)) >= self._arrived_t + hover * 0.5:
                    need = True
            if math.isfinite(tm) and tm - self._target_t >= self.replan_s and float(self.target.get("hover_s", 0)) <= 0:
                need = True
        if not need:
            return
        with self.lock:
            target, events = self.planner.next_target(self.map, d, tm if math.isfinite(tm) else 0.0,
                                                      {"samples": self.samples})
        self.target = target
        self._target_t = tm if math.isfinite(tm) else 0.0
        self._arrived_t = None
        msg = {k: v for k, v in target.items() if isinstance(v, (str, int, float, bool))}
        self.message_port_pub(self._p_target, to_pmt(msg))
        for ev in events:
            self.events.append(ev)
            self._status(ev.get("event", "event"), **{k: v for k, v in ev.items() if k != "event"})

    def _publish_estimate(self, tm, mark, est=None):
        if est is None:
            with self.lock:
                est = self.map.estimate()
        msg = {"t_mission": float(tm) if math.isfinite(tm) else 0.0, "lat": float(est["lat"]),
               "lon": float(est["lon"]), "sigma_m": float(est["sigma_m"]), "mark": mark, "preset": self.preset}
        self.message_port_pub(self._p_est, to_pmt(msg))

    def _status(self, event, **kw):
        st = {"event": event, "preset": self.preset, "n_samples": len(self.samples),
              "n_measured": int(self.map.n_measured), "refits": self.refitter.n_done, "errors": self.errors,
              "queue": self._q.qsize()}
        st.update({k: v for k, v in kw.items() if isinstance(v, (str, int, float, bool))})
        self.message_port_pub(self._p_status, to_pmt(st))

    # for the flowgraph's owner
    def estimate(self) -> dict:
        with self.lock:
            return self.map.estimate()

    def pending(self) -> int:
        """Messages queued or being handled (0: idle)."""
        return self._n_in - self._n_done

"""The whole mission as one GNU Radio flowgraph: on the IQ-level twin (:class:`IqMission`), or around any
receive chain (:class:`MissionChain`, which afar_rx_usrp hangs off a B210's sounder).

    twin_source -> pn_sounder --meas--> sample_filter --sample--> mission_control --target/command--> mavlink_bridge
         ^                         ^telemetry              ^telemetry/status        control -> sample_filter     |
         +--------------------------------- telemetry -----------------------------------------------------------+
                                                                 mavlink_bridge <== MAVLink over TCP 127.0.0.1 ==> VehicleSim

Everything runs on one :class:`~afar_blocks.core.clock.SimClock`, driven by twin_source (the master of
simulated time): the vehicle emulator steps its physics to it, the bridge stamps telemetry with it, the
mission ticks on it, and twin_source waits for telemetry to catch up before each chunk (``sync_telemetry``),
so the parts stay in step however fast it runs. The twin's channel follows the vehicle's true state
(``truth=VehicleSim.state_at``); the bridge talks to the emulator over a real loopback socket, geofence and
all. A ZMQ publisher (loopback) sends status, samples, estimates, map snapshots, telemetry and targets, and
a :class:`~afar_blocks.core.mission_record.MissionRecorder` keeps the log, readings, samples and maps.

With ``autopilot=CONNECTION`` there is no emulator: the bridge flies an external MAVLink autopilot (ArduPilot
SITL) and takes the mission clock from it (``clock="vehicle"``); the twin then follows telemetry and is paced
by it.

The sounder runs in a process of its own (apps/sounder_process.py: samples and readings over private ipc://
ZMQ sockets), so that the twin and the sounder do not take turns on Python's GIL: both cores work
(``sounder_process=False`` keeps everything in one process).

With ``realtime=True`` (``afar_sim --iq --realtime``) the mission runs on the wall clock, as on the drone:
the clock is a :class:`~afar_blocks.core.clock.WallClock`, the vehicle emulator flies at 1x, and the twin's
samples come from a :class:`~afar_blocks.realtime_source.realtime_source` producer thread that makes them as
their time comes and drops what the sounder does not take in time (a B210's overflow, with its fresh rx_time
tag); nothing waits for anything. ``realtime_stats()`` gives the overflows, the samples lost (and those the twin
itself could not make in time), the producer's CPU time, and each reading's latency (the mission clock when its
``meas`` message arrived, less its time ``t``: at least half a PN period, the window's middle being its time).

Faults (:func:`~afar_blocks.core.mission_record.parse_fault` dicts, times after takeoff) are injected from a
thread that sleeps on the mission clock: GPS dropout (VehicleSim.gps_dropout), link down
(VehicleSim.pause/resume), an interference burst and a stream gap (twin_source's hooks, placed a second ahead).
"""
from __future__ import annotations

import math
import queue
import sys
import threading
import time

import pmt
from gnuradio import blocks, gr

from ..core.clock import SimClock, WallClock
from ..core.field import AFAR_FIELD
from ..core.geodesy import distance_m
from ..core.mission import Mission, MissionConfig
from ..core.strategies import filter_preset_for, make_strategy
from ..pmtutil import from_pmt, register_port_handlers

SAMP_RATE = 2e6
TWIN_CHUNK = 131072         # samples per twin work call (65.5 ms): full chunks are 2x faster than GNU Radio's
#                             default buffer-sized ones, and 131072 flew a 130-s mission 12 % faster than 65536
#                             (41.2 against 46.8 s, five alternated pairs, each pair faster: the twin's synthesis,
#                             which sets the pace, pays its per-call cost and GIL hand-overs half as often); the
#                             clock's step stays under the 100 ms telemetry interval
RT_CHUNK = 65536            # samples per twin call on the wall clock (32.8 ms): the twin's cost per chunk is
#                             half fixed (the channel at the knots, the vehicle's state), so 65536 costs 12..17 %
#                             of a core at 1x where 16384 costs 20..24 % (bench/bench_realtime.py)
PUBLISH_TOPICS = ("status", "sample", "estimate", "map", "telemetry", "target")


class MessageTap(gr.basic_block):
    """A message sink: every PMT dict arriving on one of ``ports`` is handed, as a dict, to
    ``callback(port, msg)`` (in GNU Radio's thread: it must be quick)."""

    def __init__(self, ports, callback):
        gr.basic_block.__init__(self, name="afar_message_tap", in_sig=None, out_sig=None)
        self.callback = callback
        self.errors = 0
        register_port_handlers(self, ports, self._handle)

    def _handle(self, port, msg):
        try:
            self.callback(port, from_pmt(msg))
        except Exception:  # noqa: BLE001 - a recorder's problem must not stop the flowgraph
            self.errors += 1


class _TelemetryGate(gr.basic_block):
    """A ``telemetry`` message input and output; ``_on_telemetry`` decides what passes, and when."""

    def __init__(self, name):
        gr.basic_block.__init__(self, name=name, in_sig=None, out_sig=None)
        self._p = pmt.intern("telemetry")
        self.message_port_register_in(self._p)
        self.message_port_register_out(self._p)
        self.set_msg_handler(self._p, self._on_telemetry)


class FixGate(_TelemetryGate):
    """Telemetry in, telemetry out, only while the autopilot reports a 3D fix (``gps_ok``): positions dead
    reckoned through a GPS dropout do not place readings (as the reading-level runner does too)."""

    def __init__(self):
        super().__init__("afar_fix_gate")
        self._k = pmt.intern("gps_ok")
        self.held_back = 0

    def _on_telemetry(self, msg):
        ok = pmt.dict_ref(msg, self._k, pmt.PMT_T) if pmt.is_dict(msg) else pmt.PMT_T
        if pmt.is_bool(ok) and not pmt.to_bool(ok):
            self.held_back += 1
            return
        self.message_port_pub(self._p, msg)


class PaceGate(_TelemetryGate):
    """Telemetry on its way to twin_source, held back while the mission's thread is more than ``lead_s`` of
    mission time behind it (at most ``max_wait_s`` of wall time per message). The twin waits for telemetry
    before each chunk, so on a busy machine the simulated clock cannot run away from the mission: an estimate
    at a mark sees the samples up to the mark, not those of the seconds after it."""

    def __init__(self, mission, lead_s: float = 0.5, max_wait_s: float = 2.0):
        super().__init__("afar_pace_gate")
        self.mission = mission
        self.lead_s = float(lead_s)
        self.max_wait_s = float(max_wait_s)
        self._t = pmt.intern("t")
        self.held_s = 0.0
        self._stopping = False

    def stop(self):
        self._stopping = True
        return True

    def _on_telemetry(self, msg):
        # blocks this gate's own message thread only, on purpose: the twin waits for what it lets through
        try:
            t = pmt.to_double(pmt.dict_ref(msg, self._t, pmt.from_double(-1e300)))
        except Exception:  # noqa: BLE001 - not a telemetry dict: pass it on, the twin counts it
            t = -1e300
        w0 = time.monotonic()
        while (not self._stopping and self.mission.t < t - self.lead_s
               and time.monotonic() - w0 < self.max_wait_s):
            time.sleep(0.001)
        self.held_s += time.monotonic() - w0
        self.message_port_pub(self._p, msg)


class MissionChain:
    """The mission's blocks around a sounder's ``meas`` port, connected in ``tb``: sample_filter,
    mission_control (over a :class:`~afar_blocks.core.mission.Mission` that logs to ``recorder.log``),
    mavlink_bridge (to ``connection``, on ``clock``; its telemetry reaches the filter only with a 3D fix), a ZMQ
    publisher (``zmq``: endpoint or None) and a tap that
    feeds ``recorder`` and ``events`` (a queue of (kind, dict) for the app to print).

    ``dry_run``: the mission's targets and commands go to the tap (logged, printed) and never to the bridge:
    nothing is sent to the autopilot but the bridge's own heartbeats and stream requests."""

    def __init__(self, tb: gr.top_block, sounder, meas_port: str, *, connection: str, clock, preset: str = "default",
                 config: dict | None = None, recorder=None, zmq: str | None = None, allow_remote: bool = False,
                 events: queue.Queue | None = None, dry_run: bool = False, field=AFAR_FIELD, mission=None,
                 strategy=None, target_system: int = 0, vehicle_safety: str = "off"):
        from .. import mavlink_bridge, mission_control, sample_filter, zmq_publisher
        cfg = dict(config or {})
        self.field = field
        self.events = events
        self.recorder = recorder
        self.dry_run = bool(dry_run)
        self.strategy = strategy if strategy is not None else make_strategy(preset, cfg, field=field, background=True)
        self.mission = mission if mission is not None else Mission(
            self.strategy, MissionConfig.from_dict(cfg.get("mission")), field=field,
            log=None if recorder is None else recorder.log)
        if recorder is not None:
            recorder.strategy = self.strategy
        self.filter = sample_filter(filter_preset_for(preset), config=cfg.get("filter") or "")
        self.bridge = mavlink_bridge(connection, clock=clock, target_system=int(target_system),
                                     vehicle_safety=vehicle_safety)
        # clock="vehicle": the mission runs on the autopilot's clock, as the bridge does
        self.control = mission_control(self.strategy, clock=self.bridge.core.clock, mission=self.mission)
        self.publisher = zmq_publisher(zmq, topics=PUBLISH_TOPICS, allow_remote=allow_remote) if zmq else None
        self.tap = MessageTap(("meas", "telemetry", "bridge_status", "sample", "estimate", "mission_status",
                               "target", "command"), self._on_message)
        self.gate = FixGate()
        f, mc, br, tap, pub = self.filter, self.control, self.bridge, self.tap, self.publisher
        tb.msg_connect(sounder, meas_port, f, "meas")
        tb.msg_connect(sounder, meas_port, tap, "meas")
        tb.msg_connect(br, "telemetry", self.gate, "telemetry")
        tb.msg_connect(self.gate, "telemetry", f, "telemetry")
        for dst, port in ((mc, "telemetry"), (tap, "telemetry")):
            tb.msg_connect(br, "telemetry", dst, port)
        tb.msg_connect(br, "status", mc, "status")
        tb.msg_connect(br, "status", tap, "bridge_status")
        tb.msg_connect(f, "sample", mc, "sample")
        tb.msg_connect(f, "sample", tap, "sample")
        tb.msg_connect(mc, "control", f, "control")
        if not self.dry_run:
            tb.msg_connect(mc, "command", br, "command")
            tb.msg_connect(mc, "target", br, "target")
        tb.msg_connect(mc, "target", tap, "target")
        tb.msg_connect(mc, "command", tap, "command")
        tb.msg_connect(mc, "estimate", tap, "estimate")
        tb.msg_connect(mc, "status", tap, "mission_status")
        if pub is not None:
            tb.msg_connect(br, "telemetry", pub, "telemetry")
            tb.msg_connect(br, "status", pub, "status")
            tb.msg_connect(f, "sample", pub, "sample")
            tb.msg_connect(mc, "estimate", pub, "estimate")
            tb.msg_connect(mc, "map", pub, "map")
            tb.msg_connect(mc, "status", pub, "status")
            tb.msg_connect(mc, "target", pub, "target")
        self.would_send = []   # dry run: what the mission asked for
        self.last_telemetry = None

    def _on_message(self, port, msg):
        rec = self.recorder
        if port == "meas":
            if rec is not None:
                rec.on_reading(msg)
            return
        if port == "telemetry":
            self.last_telemetry = msg
            if rec is not None:
                rec.on_telemetry(msg)
            return
        if port == "sample":
            if rec is not None:
                rec.on_sample(msg)
            return
        if port in ("target", "command") and self.dry_run:
            self.would_send.append((port, msg))
            if rec is not None:
                rec.write({"kind": "dry_run", "t": self.mission.t, "would_send": port, **msg})
        if self.events is not None:
            self.events.put((port, msg))

    @property
    def endpoint(self):
        return None if self.publisher is None else self.publisher.endpoint


class IqMission(gr.top_block):
    """The simulated mission on the IQ-level twin (see the module docstring).

    ``rover``: (lat, lon) of the transmitter; ``seed``: the channel's and the vehicle's; ``preset``/``config``
    (a dict of sections: mission, strategy, map, planner, filter, and ``vehicle`` for VehicleSim parameters);
    ``recorder``: a MissionRecorder (or None); ``zmq``: a loopback endpoint or None; ``autopilot``: an external
    MAVLink connection instead of the emulator; ``faults``: fault dicts; ``speedup``: cap on the speed
    (x real time, 0 = none); ``resume``: the :func:`~afar_blocks.core.mission_record.resume_point` of a log whose
    records ``resume_records`` the mission continues from; ``events``: queue for the app; ``sounder_process``:
    the sounder in a child process (default) or in this one; ``twin_process``: the simulated-clock twin's synthesis
    in a child process too (default; :mod:`afar_blocks.sim.twin_process`: the same samples, without this
    process's GIL; on the wall clock, ``realtime``, the twin stays in this process's producer thread)."""

    def __init__(self, *, rover, seed: int = 1, preset: str = "default", config: dict | None = None, recorder=None,
                 zmq: str | None = None, allow_remote: bool = False, autopilot: str | None = None, faults=(),
                 speedup: float = 0.0, resume: dict | None = None, resume_records=None,
                 events: queue.Queue | None = None, field=AFAR_FIELD, chunk: int = TWIN_CHUNK,
                 connect_timeout_s: float = 30.0, sounder_process: bool = True, realtime: bool = False,
                 buffer_s: float = 1.0, target_system: int = 0, vehicle_safety: str | None = None,
                 twin_process: bool = True):
        gr.top_block.__init__(self, "afar_sim_iq")
        from ..sim.vehicle import VehicleSim
        cfg = dict(config or {})
        self.field = field
        self.rover = (float(rover[0]), float(rover[1]))
        self.events = events if events is not None else queue.Queue()
        self.faults = sorted((dict(f) for f in faults), key=lambda f: f["t"])
        self.external = bool(autopilot)
        self.target_system = int(target_system)
        # the autopilot's own fence and failsafe: required of an external one, used by the emulator if it can
        self.vehicle_safety = vehicle_safety or ("require" if self.external else "try")
        self.sounder_process = bool(sounder_process)
        self.twin_process = bool(twin_process)
        self.twin = None
        self.realtime = bool(realtime)
        if self.twin_process and not self.realtime:
            # The twin works in a child process and waits on this one's replies (its true states, the samples
            # handed on): a thread woken by one waits for the GIL up to the switch interval (5 ms), several
            # times per 65-ms chunk. 1 ms: a 130-s mission 8 % faster (README, "Time, measured"). The whole
            # process's setting, so only for the simulated clock: the wall clock's producer was measured at 5 ms.
            sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        self.buffer_s = float(buffer_s)
        self.sounder = None
        self.source = None
        if self.realtime and (autopilot or speedup):
            raise ValueError("--realtime runs the built-in vehicle emulator at 1x: leave out --autopilot and --speedup")
        if self.external and any(f["kind"] in ("gps_dropout", "link_down") for f in self.faults):
            raise ValueError("GPS dropout and link-down faults need the built-in vehicle emulator, not --autopilot")
        pos = (resume or {}).get("position")
        t_start = float(resume["t"]) if resume and resume.get("t") is not None and not self.external else 0.0
        self.clock = WallClock(t_start) if self.realtime else SimClock(t_start, wall_timeout=60.0)
        self.vehicle = None
        if not self.external:
            vp = dict(cfg.get("vehicle") or {})
            self.vehicle = VehicleSim("tcp:127.0.0.1:0", clock=self.clock, seed=int(seed),
                                      home=(field.launch[0], field.launch[1], 100.0, 0.0), **vp)
            if pos is not None and isinstance(pos.get("alt_m"), (int, float)) and pos["alt_m"] > 0.5:
                self.vehicle.set_state(pos["lat"], pos["lon"], pos["alt_m"],
                                       pos.get("heading_deg") or 0.0,
                                       mode=pos.get("mode") if pos.get("mode") in ("GUIDED", "RTL", "LAND", "LOITER")
                                       else "GUIDED")
            self.vehicle.start()
            connection = self.vehicle.address
            mission_clock = self.clock
            truth = self.vehicle.state_at
        else:
            connection = autopilot
            mission_clock = "vehicle"
            truth = None
        try:
            self._build(rover, seed, preset, cfg, recorder, zmq, allow_remote, speedup, resume, resume_records,
                        field, chunk, connect_timeout_s, connection, mission_clock, truth)
        except BaseException:
            if self.vehicle is not None:
                self.vehicle.stop()
            if self.sounder_process and self.sounder is not None:
                self.sounder.close()
            if hasattr(self.twin, "close"):   # None until built; an in-process IqTwin has nothing to end
                self.twin.close()
            raise
        self._fault_thread = None
        self._stop_faults = threading.Event()
        self.faults_done = []
        self.wall0 = None

    def _build(self, rover, seed, preset, cfg, recorder, zmq, allow_remote, speedup, resume, resume_records, field,
               chunk, connect_timeout_s, connection, mission_clock, truth):
        from .. import pn_sounder, twin_source
        twin_clock = self.clock
        if self.realtime:
            self._build_realtime(seed, truth, cfg.get("channel"))
            head = self.source
        else:
            self.twin = twin_source(self.rover[0], self.rover[1], seed=int(seed), clock=twin_clock, truth=truth,
                                    max_speedup=float(speedup), chunk=int(chunk), sync_telemetry=True,
                                    channel=cfg.get("channel"), process=self.twin_process)
            # Full chunks: GNU Radio would otherwise call work with whatever buffer space is free (a few
            # thousand samples), which halves the twin's speed.
            lvl = self.twin.logger.get_string_level()
            self.twin.logger.set_level("warn")  # GNU Radio says so at "info" on stdout, amid the mission's output
            self.twin.set_min_output_buffer(4 * int(chunk))
            self.twin.logger.set_level(lvl)
            self.twin.set_min_noutput_items(int(chunk))
            head = self.twin
        if self.sounder_process:
            from .sounder_process import RemoteSounder
            self.sounder = RemoteSounder(samp_rate=SAMP_RATE)  # the other core
            self.connect(head, self.sounder)
            meas_block = self.sounder.meas_block
        else:
            self.sounder = pn_sounder(samp_rate=SAMP_RATE)
            self._nulls = [blocks.null_sink(gr.sizeof_float), blocks.null_sink(gr.sizeof_float)]
            self.connect(head, self.sounder)
            self.connect((self.sounder, 0), self._nulls[0])
            self.connect((self.sounder, 1), self._nulls[1])
            meas_block = self.sounder
        strategy = make_strategy(preset, cfg, field=field, background=True)
        mission = Mission(strategy, MissionConfig.from_dict(cfg.get("mission")), field=field,
                          log=None if recorder is None else recorder.log)
        if resume_records:
            mission.restore(resume_records)
        self.chain = MissionChain(self, meas_block, "meas", connection=connection, clock=mission_clock,
                                  preset=preset, config=cfg, recorder=recorder, zmq=zmq, allow_remote=allow_remote,
                                  events=self.events, field=field, mission=mission, strategy=strategy,
                                  target_system=self.target_system, vehicle_safety=self.vehicle_safety)
        if self.realtime:
            # the reading latency: the mission clock when a reading arrives, less its time
            self.latency_tap = MessageTap(("meas",), self._on_reading)
            self.msg_connect(meas_block, "meas", self.latency_tap, "meas")
        elif self.external:
            self.msg_connect(self.chain.bridge, "telemetry", self.twin, "telemetry")
        else:
            self.pace = PaceGate(mission)
            self.msg_connect(self.chain.bridge, "telemetry", self.pace, "telemetry")
            self.msg_connect(self.pace, "telemetry", self.twin, "telemetry")
        self.mission = mission
        self.recorder = recorder
        if self.external:
            self._sync_external(connect_timeout_s, resume)
        elif not self.realtime:
            st = self.vehicle.state()
            # the twin's pace-maker starts from the vehicle's state: no wait for a first telemetry message
            self.twin.twin.add_telemetry({"t": self.clock.now(), "lat": st.lat, "lon": st.lon, "alt_m": st.alt_m,
                                          "heading_deg": st.heading_deg})

    # -- on the wall clock ---------------------------------------------------------------------------------
    def _build_realtime(self, seed, truth, channel=None):
        """The twin's core in a wall-clock producer thread (realtime_source): it makes the samples as their time
        comes on the mission's WallClock and drops what the sounder does not take, as a B210 does."""
        from .. import realtime_source
        from ..sim.twin_iq import IqTwin
        # In this process, not in a child (twin_process): on the wall clock a chunk handed between two
        # processes needs both scheduled in turn, and under CPU contention that made more samples late, not
        # fewer (bench/bench_realtime.py --minutes 3 --scenario far --busy 6: 20.1 M against 2.0 M; README).
        self.twin = IqTwin(self.rover[0], self.rover[1], seed=int(seed), truth=truth, t0=self.clock.now(),
                           channel=channel or None)
        self.latencies = []   # (t of the reading, latency s)
        self.overflow_log = []

        self.stream_epoch = None  # the mission time of the stream's first sample (the producer's own timestamp)

        def epoch():  # the stream starts now, on the mission clock: the twin's first sample is this instant
            t = self.clock.now()
            self.twin.set_time(t)
            self.stream_epoch = t
            return t
        self.source = realtime_source(samp_rate=SAMP_RATE, generator=self.twin.generate, skip=self.twin.skip,
                                      epoch=epoch, buffer_s=self.buffer_s, chunk=RT_CHUNK, print_overflows=True,
                                      on_gap=self._on_gap)

    def _on_gap(self, gap):
        """A gap in the stream as the sounder will see it (an overflow, the twin late, or an injected gap):
        one log line each, written as the first sample after it leaves the source."""
        rec = {"kind": "overflow", "t": self.clock.now(), "t_resume": gap["t"], "lost_samples": gap["lost_samples"],
               "overflows": gap["overflows"], "lost_total": self.source.lost_samples(),
               "late_total": self.source.late_samples()}
        self.overflow_log.append(rec)
        if self.recorder is not None:
            self.recorder.write(rec)

    def _on_reading(self, port, msg):
        t = msg.get("t")
        if isinstance(t, (int, float)) and math.isfinite(t):
            self.latencies.append((float(t), self.clock.now() - float(t)))

    def realtime_stats(self) -> dict | None:
        """Overflows, lost samples, the twin's own lateness and CPU, and the readings' latency (p50, p99, max,
        and how many were later than one PN period past their window's end)."""
        if not self.realtime:
            return None
        import numpy as np
        st = self.source.stats()
        lat = np.array([x[1] for x in list(self.latencies)], float)
        period = 4095 * 16 / SAMP_RATE
        out = {k: st[k] for k in ("overflows", "lost_samples", "late_events", "late_samples", "produced",
                                  "delivered", "ring_capacity", "ring_max_fill", "max_lag_s")}
        out["buffer_s"] = self.buffer_s
        w = st["producer_wall_s"]
        out["twin_cpu_fraction"] = st["producer_cpu_s"] / w if w > 0 else None
        out["readings_timed"] = int(lat.size)
        if lat.size:
            out.update(latency_p50_s=float(np.percentile(lat, 50)), latency_p99_s=float(np.percentile(lat, 99)),
                       latency_max_s=float(lat.max()), latency_min_s=float(lat.min()),
                       late_readings=int(np.sum(lat > 1.5 * period)))
        out.update(self._time_errors(np.array([x[0] for x in list(self.latencies)], float), period))
        if hasattr(self.sounder, "overflows"):
            out["sounder_gaps"] = int(self.sounder.overflows())
            out["sounder_lost_samples"] = int(self.sounder.lost_samples())
        return out

    def _time_errors(self, t, period) -> dict:
        """Each reading's time against its true time, from the producer's own timestamps: the sounder cuts the
        stream into whole PN periods from its first sample and from the first sample after each gap (the rx_time
        tags), and stamps a reading with its window's middle, so a rightly timed reading lies on the grid
        t_segment + (j + 1/2) L / fs, j >= 0, of the segment it falls in, its window wholly inside it; the
        segments' starts are the stream's epoch and each gap's resume time as the producer made them (not as the
        sounder read them). A reading timed by its sample count alone across a gap, or with a wrong tag, lands
        off that grid (by the samples lost modulo a period) or its window across a segment's edge. Returns the
        largest |error| (s), how many readings were off the grid by more than 1 us (a sample is 0.5 us) and how
        many had a window outside their segment."""
        import numpy as np
        if self.stream_epoch is None or not t.size:
            return {}
        starts = np.array(sorted([self.stream_epoch] + [g["t_resume"] for g in list(self.overflow_log)]), float)
        seg = np.searchsorted(starts, t, side="right") - 1
        ok = seg >= 0
        err = np.full(t.shape, np.inf)
        s0 = starts[np.maximum(seg, 0)]
        j = np.round((t - s0) / period - 0.5)
        err[ok] = (t - (s0 + (j + 0.5) * period))[ok]
        # the window [s0 + j L/fs, s0 + (j + 1) L/fs) must lie inside its segment: after its start, before the
        # next gap (a reading stamped a period or more off, into another segment's samples, is counted here)
        nxt = np.append(starts[1:], np.inf)[np.maximum(seg, 0)]
        outside = ~ok | (j < 0) | (s0 + (j + 1) * period > nxt + 1e-6)
        a = np.abs(err)
        return {"time_error_max_s": float(a.max()), "time_errors_over_1us": int(np.sum(a > 1e-6)),
                "readings_outside_their_segment": int(np.sum(outside)), "stream_epoch": self.stream_epoch}

    # -- an external autopilot ------------------------------------------------------------------------------
    def _sync_external(self, timeout_s, resume):
        """Open the link before the flowgraph starts, take the autopilot's clock for the twin, and refuse an
        autopilot that is not at the field (its targets would be clipped into a box kilometres away)."""
        core = self.chain.bridge.core
        core.start()
        deadline = time.monotonic() + timeout_s
        tel = None
        while time.monotonic() < deadline:
            tel = core.telemetry
            if core.vehicle_clock.synced and tel is not None and math.isfinite(tel.get("lat", math.nan)):
                break
            time.sleep(0.05)
        else:
            core.stop()
            want = f"autopilot {core.target_system}" if core.target_system else "an autopilot"
            raise RuntimeError(f"no telemetry from {want} at {core.connection} within {timeout_s:g} s: "
                               f"{core.heard_summary()} (is it running? SITL serves tcp:127.0.0.1:5760; "
                               "--target-system N picks the autopilot by its system id)")
        d = float(distance_m(tel["lat"], tel["lon"], *self.field.launch))
        if d > 1000.0:
            core.stop()
            raise RuntimeError(f"the autopilot is at {tel['lat']:.6f}, {tel['lon']:.6f}, {d / 1000:.1f} km from the "
                               f"AFAR launch point: start SITL with --home {self.field.launch[0]},"
                               f"{self.field.launch[1]},100,0")
        t = core.vehicle_clock.now()
        self.twin.twin.set_time(t)
        self.clock.set(t)
        if resume and resume.get("t") is not None and self.mission.t0 is not None and t < resume["t"]:
            # the autopilot restarted since the log was written: its clock is behind; keep the mission time
            shift = t - float(resume["t"])
            self.mission.t0 += shift
            if self.recorder is not None:
                self.recorder.t0 = self.mission.t0
                self.recorder.write({"kind": "clock_rebased", "t": t, "shift_s": shift, "t0": self.mission.t0})

    # -- running ------------------------------------------------------------------------------------------
    @property
    def mission_clock(self):
        return self.chain.control.clock

    def now(self) -> float:
        return self.mission_clock.now()

    def begin(self):
        """Start the flowgraph and the fault injector."""
        self.wall0 = time.monotonic()
        self.start()
        if self.faults:
            self._fault_thread = threading.Thread(target=self._inject_faults, name="afar-faults", daemon=True)
            self._fault_thread.start()

    def end(self):
        """Stop everything (idempotent): the clock first, so that no thread waits on simulated time."""
        self._stop_faults.set()
        if hasattr(self.clock, "close"):  # a SimClock (a WallClock has no sleepers to wake)
            self.clock.close()
        self.stop()
        self.wait()
        if self.vehicle is not None:
            if self.vehicle.paused:
                self.vehicle.resume()
            self.vehicle.stop()
        if self._fault_thread is not None:
            self._fault_thread.join(2.0)
        if self.sounder_process:
            self.sounder.close()
        if hasattr(self.twin, "close"):
            self.twin.close()

    def _sleep_until(self, t) -> bool:
        clk = self.mission_clock
        while not self._stop_faults.is_set():
            now = clk.now()
            if now >= t:
                return True
            clk.sleep(min(0.5, t - now))
        return False

    def _inject_faults(self):
        m = self.mission
        while m.t0 is None and not self._stop_faults.is_set():
            self.mission_clock.sleep(0.2)
        for f in self.faults:
            if self._stop_faults.is_set():
                return
            t0 = self.mission.t0
            at = t0 + f["t"]
            lead = 1.0 if f["kind"] in ("interference", "gap") else 0.0  # the twin runs a chunk ahead of the clock
            if not self._sleep_until(at - lead):
                return
            if self.now() > at + 1.0 and f["kind"] in ("interference", "gap"):
                at = self.now() + lead  # already past (a resumed mission): as soon as possible
            kind = f["kind"]
            rec = {"kind": "fault", "t": self.now(), "t_mission": self.now() - t0, "fault": kind,
                   "at_t_mission": at - t0, "duration_s": f["duration_s"]}
            if kind == "gps_dropout":
                self.vehicle.gps_dropout(f["duration_s"])
            elif kind == "interference":
                rec["inr_db"] = f.get("inr_db", 30.0)
                self.twin.add_interference(at, f["duration_s"], rec["inr_db"])
            elif kind == "gap":
                n = max(1, int(round(f["duration_s"] * SAMP_RATE)))
                rec["n_samples"] = n
                self.twin.add_gap(at, n)
            elif kind == "link_down":
                self.vehicle.pause()
            self.faults_done.append(rec)
            if self.recorder is not None:
                self.recorder.write(rec)
            self.events.put(("fault", rec))
            if kind == "link_down":
                if self._sleep_until(at + f["duration_s"]):
                    self.vehicle.resume()
                    back = {"kind": "fault", "t": self.now(), "t_mission": self.now() - t0, "fault": "link_back"}
                    if self.recorder is not None:
                        self.recorder.write(back)
                    self.events.put(("fault", back))

    def stats(self) -> dict:
        wall = time.monotonic() - self.wall0 if self.wall0 else 0.0
        s = {"sim_s": self.now(), "wall_s": wall, "x_real_time": self.now() / wall if wall > 0 else None,
             "readings": self.sounder.readings(), "dropped_periods": self.sounder.dropped_periods(),
             "twin_sync_timeouts": getattr(self.twin, "sync_timeouts", 0), "filter": self.chain.filter.counts(),
             "paced_wall_s": getattr(getattr(self, "pace", None), "held_s", 0.0),
             "bridge": {k: v for k, v in self.chain.bridge.stats().items()
                        if k in ("telemetry", "link_losses", "targets_sent", "fence_blocked", "internal_errors")}}
        if self.realtime:
            s["realtime"] = self.realtime_stats()
        if self.vehicle is not None:
            vs = self.vehicle.stats()
            # every position target that reached the emulator, as it decoded it from the wire
            got = [{"lat": t["lat"], "lon": t["lon"], "alt_m": t["alt_m"], "accepted": t["accepted"]}
                   for t in list(self.vehicle.received_targets)]
            s["vehicle"] = {"targets_received": vs.get("targets_received", 0),
                            "targets_accepted": vs.get("targets_accepted", 0), "targets": got,
                            "commands": sorted({int(c[1]) for c in list(self.vehicle.commands_received)})}
        return s

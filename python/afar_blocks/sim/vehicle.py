"""The emulated ArduCopter on a MAVLink socket, for the tests, the digital twin and ground-station scripts.

:class:`VehicleSim` is the MAVLink server half of the emulator (the copter itself -- physics, readiness, modes,
fence, failsafe -- is :class:`afar_blocks.sim.copter.Copter`; what each message says is
:mod:`afar_blocks.sim.vehicle_messages`). It speaks MAVLink 2 (ardupilotmega dialect) over a real socket where
ArduCopter 4.5.6 SITL would (``tcp:127.0.0.1:5760`` as a server by default; ``udpin:``/``udpout:`` too), and
answers as SITL does in the captures of ``../shared/data/ardupilot-sitl/``:

- HEARTBEAT at 1 Hz regardless; other messages only when asked (SITL streams nothing unasked):
  REQUEST_DATA_STREAM by ArduCopter's stream groups (all, 4 Hz: ~25 types at 4 Hz), SET_MESSAGE_INTERVAL per
  message (ACKed per message id; it overrides the group's rate), GET_MESSAGE_INTERVAL, REQUEST_MESSAGE;
- COMMAND_ACK for every command: ACCEPTED, FAILED (with ArduPilot's "Arm: ..." texts before readiness),
  DENIED, UNSUPPORTED; SET_MODE acknowledged as command 11;
- GPS_GLOBAL_ORIGIN and HOME_POSITION when the EKF origin is set and again on arming;
- PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET -> PARAM_VALUE with ArduPilot's types (and its quirk:
  the echo of a write equal to the default says REAL32);
- the fence mission protocol: MISSION_COUNT -> MISSION_REQUEST (not _INT, as ArduPilot asks) per item ->
  MISSION_ITEM_INT -> MISSION_ACK, "Fence Indexed OK" and PARAM_VALUE FENCE_TOTAL; read-back with
  MISSION_REQUEST_LIST / MISSION_REQUEST(_INT); MISSION_CLEAR_ALL; MAV_CMD_DO_FENCE_ENABLE;
- SET_POSITION_TARGET_GLOBAL_INT in GUIDED while flying (ignored otherwise; outside the enabled fence silently
  refused), echoed as POSITION_TARGET_GLOBAL_INT; heartbeats from SYSID_MYGCS feed the GCS failsafe.

The vehicle follows the :class:`~afar_blocks.core.clock.Clock` it is given (WallClock for real time,
ScaledClock(K) for K times real time, SimClock for the twin's shared clock); when the clock is ahead it steps as
fast as it can (``lag_s`` tells how far behind it is). Fault hooks: :meth:`VehicleSim.pause`/:meth:`resume`
(the link goes silent and input is ignored; the vehicle flies on), :meth:`gps_dropout`, :meth:`inject_ack`.
"""
from __future__ import annotations

import collections
import math
import select
import threading
import time

from ..core.clock import Clock, WallClock
from ..core.jsonlog import JsonLinesWriter
from ..core.mavlink_transport import TransportClosed, new_mavlink, open_transport, pack, parse_connection, reset_parser
from . import vehicle_messages as msgs
from .copter import (ALT_HOLD, ARMABLE_MODES, AUTO, BRAKE, DEFAULT_HOME, FORCE_DISARM, GPS_MODES, GUIDED,  # noqa: F401
                     KNOWN_MODES, LAND, LOITER, MODE_NAMES, PARAMS, POSHOLD, RTL, STABILIZE, TAKEOFF_MODES, Copter,
                     M, ParamSpec, VehicleParams, VehicleState, param_default)
from .vehicle_messages import ONE_SHOT, STREAM_GROUPS, STREAMABLE

M = M
DEFAULT_STREAMS = (msgs.ID["SYS_STATUS"], msgs.ID["GPS_RAW_INT"], msgs.ID["ATTITUDE"],
                   msgs.ID["GLOBAL_POSITION_INT"], msgs.ID["VFR_HUD"])
DATA_STREAMS = STREAM_GROUPS  # the old name
FENCE = M.MAV_MISSION_TYPE_FENCE


class VehicleSim(Copter):
    """The emulated vehicle (see the module docstring and :class:`~afar_blocks.sim.copter.Copter`).

    ``listen``: where to serve MAVLink (``tcp:HOST:PORT`` listens like SITL; port 0 picks a free one, see
    :attr:`address`; ``udpin:HOST:PORT`` binds and answers whoever speaks; ``udpout:HOST:PORT`` sends to a
    ground station listening there). ``home``: (lat, lon, AMSL altitude m, heading deg). ``clock``: the
    mission clock to follow. ``seed``: the GPS noise. ``sysid``: SYSID_THISMAV. ``truth_log``/``truth_hz``:
    optional JSON lines of the true state. ``on_send``: optional callback (message type, time_boot_s,
    time.monotonic()) for every message sent. Other keywords: :class:`VehicleParams` fields (e.g.
    ``ready_delay_s=0`` for a vehicle ready at once).
    """

    def __init__(self, listen: str = "tcp:127.0.0.1:5760", *, clock: Clock | None = None,
                 home=DEFAULT_HOME, seed: int = 0, sysid: int = 1, compid: int = 1,
                 params: VehicleParams | None = None, signing_key=None, truth_log=None, truth_hz: float = 10.0,
                 on_send=None, unix_epoch: float | None = None, history_s: float = 120.0, **param_overrides):
        self.spec = parse_connection(listen)
        self.clock = clock if clock is not None else WallClock()
        if not isinstance(self.clock, Clock):
            raise ValueError("clock must be a Clock")
        if not (isinstance(sysid, int) and 1 <= sysid <= 255):
            raise ValueError(f"sysid must be an integer 1..255, got {sysid!r}")
        self.sysid, self.compid = int(sysid), int(compid)
        self._lock = threading.RLock()
        self._thread = None
        self._init_copter(home, seed, params, history_s, param_overrides)
        self._signing_key = signing_key
        self._mav = new_mavlink(self.sysid, self.compid, signing_key)
        self._unix_epoch = time.time() if unix_epoch is None else float(unix_epoch)
        self._truth_path = truth_log
        self._truth_every = max(1, int(round(self.params.physics_hz / truth_hz))) if truth_hz > 0 else 0
        self._truth = None
        self.on_send = on_send
        self.capture = None  # offline use: a callable that receives every message the vehicle would send
        self.tap = None      # a callable (t_boot, message) for every message sent to the socket (tx_dropped: those
        #                      a full socket buffer then dropped because the client did not read fast enough)
        self._stop = threading.Event()
        self._tr = None
        self._tr_gen = 0
        self._paused = False
        self._wall_t0 = time.monotonic()
        self._inject = collections.defaultdict(collections.deque)
        self.received_targets = collections.deque(maxlen=20000)
        self.commands_received = collections.deque(maxlen=5000)
        self.home_reported = self.home[:3]
        self._upload = None      # fence upload under way: {"count", "items", "src"}
        self._group_hz = {}      # REQUEST_DATA_STREAM rates per group
        self._interval = {}      # SET_MESSAGE_INTERVAL per message: seconds, or None (disabled)
        self._streams = {}
        self._next_due = {}
        self._recompute_streams()

    # -- public API ------------------------------------------------------------------------------------------
    def start(self) -> "VehicleSim":
        """Open the socket (errors raise here) and run the vehicle in its own thread."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._tr = open_transport(self.spec, server=True)
        self._tr_gen = self._tr.generation
        if self._truth_path and self._truth is None:
            self._truth = JsonLinesWriter(self._truth_path)
        self._stop.clear()
        self._clock_t0 = self.clock.now() - self._tb
        self._t_clock = self._clock_t0 + self._tb
        self._wall_t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="afar-vehicle-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        self._thread = None
        if self._tr is not None:
            self._tr.close()
            self._tr = None
        if self._truth is not None:
            self._truth.close()
            self._truth = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def address(self) -> str:
        """The connection string a ground station uses to reach this vehicle (the bound port included)."""
        if self._tr is None:
            return str(self.spec)
        a = self._tr.address
        if a.startswith("udpin:"):
            return "udpout:" + a[len("udpin:"):]
        if a.startswith("udpout:"):
            return "udpin:" + a[len("udpout:"):]
        return a

    def pause(self) -> None:
        """The link goes silent: nothing is sent and everything received is ignored (the vehicle flies on)."""
        with self._lock:
            self._paused = True

    def resume(self) -> None:
        with self._lock:
            self._paused = False

    @property
    def paused(self) -> bool:
        return self._paused

    def inject_ack(self, command: int, result: int, count: int = 1) -> None:
        """Answer the next ``count`` COMMAND_LONG/INTs with this command id with ``result`` (without acting)."""
        with self._lock:
            for _ in range(int(count)):
                self._inject[int(command)].append(int(result))

    def step(self, n: int = 1) -> VehicleState:
        """Advance the physics ``n`` fixed steps without the thread or the clock (offline use: deterministic
        runs, Monte Carlo without sockets). Not allowed while the vehicle runs on its clock."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("step() is for a vehicle that is not started")
        with self._lock:
            for _ in range(int(n)):
                self._step(self.dt)
                self._emit_streams()
            return self._state_locked()

    def handle_message(self, msg, src=(255, 190)) -> None:
        """Process one MAVLink message object as if it had arrived from ``src`` (system, component); answers
        go to the socket if the vehicle has one. Pairs with :meth:`step` for offline runs."""
        msg._header = M.MAVLink_header(msg.id, 0, 0, 0, 0, int(src[0]), int(src[1]))
        with self._lock:
            self._handle(msg)

    @property
    def clock_at_boot(self) -> float:
        """The time of the vehicle's clock when it booted (t_boot 0)."""
        return self._clock_t0

    @property
    def lag_s(self) -> float:
        """How far the physics is behind the clock (s of mission time)."""
        return max(0.0, self.clock.now() - self._t_clock) if self._thread is not None else 0.0

    def stats(self) -> dict:
        with self._lock:
            c = dict(self.counters)
            c.update(t_boot=self._tb, wall_s=time.monotonic() - self._wall_t0 if self._thread else 0.0,
                     streams={k: v for k, v in self._streams.items() if v},
                     signing_rejected=self.counters["rx_bad_signature"])
        return c

    def position_target(self):
        """(lat_e7, lon_e7, alt above home) of the target ArduCopter reports in POSITION_TARGET_GLOBAL_INT:
        the GUIDED target taken, RTL's return point; None otherwise."""
        if not self._armed or self._landed:
            return None
        if self._mode == GUIDED and self._guided_target is not None:
            return self._guided_target
        if self._mode == RTL and self._rtl_phase in ("climb", "return", "loiter"):
            return (int(round(self.home[0] * 1e7)), int(round(self.home[1] * 1e7)), float(self._rtl_alt_now))
        return None

    # -- the thread ------------------------------------------------------------------------------------------
    def _run(self):
        self._cpu_t0 = time.thread_time()
        dt = self.dt
        sp = getattr(self.clock, "speedup", 1.0)
        last_now, last_move = None, time.monotonic()
        while not self._stop.is_set():
            try:
                now = self.clock.now()
                if now != last_now:
                    last_now, last_move = now, time.monotonic()
                n = 0
                while self._t_clock + dt <= now + 1e-12 and n < 500 and not self._stop.is_set():
                    with self._lock:
                        self._step(dt)
                        self._emit_streams()
                        if self._truth is not None and self._truth_every and \
                                self._step_count % self._truth_every == 0:
                            self._truth.write(self._state_locked().as_dict())
                    n += 1
                if n == 500:
                    self.counters["lag_bursts"] += 1
                    wait = 0.0
                elif math.isfinite(sp) and sp > 0:
                    wait = min(0.05, max(0.0, (self._t_clock + dt - self.clock.now()) / sp))
                else:
                    # a clock without a wall rate (SimClock): look often while its driver moves it, rarely
                    # when it stands still
                    wait = 0.0002 if time.monotonic() - last_move < 0.05 else 0.005
                self._poll(wait)
            except Exception as exc:  # keep the vehicle alive, count the fault
                self.counters["internal_errors"] += 1
                self.counters[f"error_{type(exc).__name__}"] += 1
                time.sleep(0.001)
        self._cpu_s = time.thread_time() - self._cpu_t0

    @property
    def cpu_s(self) -> float:
        """CPU time used by the vehicle's thread so far (after stop: in total)."""
        if self._thread is not None and self._thread.is_alive():
            return float("nan")  # thread_time is per-thread: only known after stop
        return getattr(self, "_cpu_s", float("nan"))

    def _poll(self, wait: float):
        tr = self._tr
        if tr is None:
            time.sleep(wait)
            return
        try:
            r, w, _ = select.select(tr.fds(), tr.write_fds(), [], wait)
        except (OSError, ValueError):
            time.sleep(wait)
            return
        for fd in r:
            try:
                data = tr.on_readable(fd)
            except TransportClosed:
                data = b""
            if tr.generation != self._tr_gen:
                self._tr_gen = tr.generation
                reset_parser(self._mav)
                self.counters["connections"] += 1
            if data:
                self.counters["rx_bytes"] += len(data)
                try:
                    msgs = self._mav.parse_buffer(data) or []
                except Exception:
                    self.counters["rx_bad"] += 1
                    reset_parser(self._mav)
                    msgs = []
                for m in msgs:
                    with self._lock:
                        self._handle(m)
        for fd in w:
            try:
                tr.on_writable(fd)
            except TransportClosed:
                pass

    # -- sending ---------------------------------------------------------------------------------------------

    # -- sending ---------------------------------------------------------------------------------------------
    def _send(self, msg):
        if self._paused:
            return
        if self._tr is None:
            if self.capture is not None:  # offline: messages go to the caller instead of a socket
                self.capture(msg)
                self.counters["tx_messages"] += 1
            return
        try:
            buf = pack(self._mav, msg)
        except Exception:
            self.counters["tx_encode_errors"] += 1
            return
        if self.tap is not None:  # what the vehicle sends, with its time (before a full socket buffer may drop it)
            self.tap(self._tb, msg)
        try:
            if not self._tr.send(buf):
                self.counters["tx_dropped"] += 1
                return
        except TransportClosed:
            self.counters["tx_dropped"] += 1
            return
        self.counters["tx_messages"] += 1
        cb = self.on_send
        if cb is not None:
            try:
                cb(msg.get_type(), self._tb, time.monotonic())
            except Exception:
                self.counters["callback_errors"] += 1

    def _statustext(self, severity, text):
        super()._statustext(severity, text)
        self._send(self._mav.statustext_encode(severity, text[:50].encode("ascii", "replace"), 0, 0))

    def _announce(self, what: str):
        if what == "home":  # ArduCopter resets home where it arms
            s = self._state_locked()
            self.home_reported = (s.lat, s.lon, s.alt_amsl_m)
        self._send_message(msgs.ID["GPS_GLOBAL_ORIGIN"])
        self._send_message(msgs.ID["HOME_POSITION"])

    def _ack(self, command, result, src, text=""):
        self.counters[f"ack_{result}"] += 1
        self._send(self._mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))
        for t in ([text] if isinstance(text, str) else text):
            if t:
                self._statustext(M.MAV_SEVERITY_CRITICAL if result != M.MAV_RESULT_ACCEPTED else M.MAV_SEVERITY_INFO,
                                 t)

    def _recompute_streams(self):
        """The interval of every stream: HEARTBEAT 1 Hz, the default streams, REQUEST_DATA_STREAM's groups,
        then SET_MESSAGE_INTERVAL's per-message overrides (as ArduPilot ranks them)."""
        eff = {mid: None for mid in STREAMABLE}
        eff[msgs.ID["HEARTBEAT"]] = 1.0
        hz = self.params.default_stream_hz
        if hz > 0:
            for mid in DEFAULT_STREAMS:
                eff[mid] = 1.0 / hz
        for gid, hz in self._group_hz.items():
            for mid in STREAM_GROUPS.get(gid, ()):
                eff[mid] = max(1.0 / hz, self.dt) if hz > 0 else None
        eff.update(self._interval)
        for mid, iv in eff.items():
            if iv != self._streams.get(mid):
                self._next_due.pop(mid, None)
        self._streams = eff

    def _emit_streams(self):
        tb = self._tb
        if self._paused:
            self._next_due.clear()
            return
        for mid, iv in self._streams.items():
            if not iv:
                continue
            due = self._next_due.get(mid)
            if due is None or tb + 1e-9 >= due:
                self._send_message(mid)
                nd = (due if due is not None else tb) + iv
                self._next_due[mid] = nd if nd > tb else tb + iv

    def _send_message(self, mid: int) -> bool:
        msg = msgs.build(self, mid)
        if msg is None:
            return False
        self._send(msg)
        return True

    # -- input -----------------------------------------------------------------------------------------------
    def _for_us(self, m) -> bool:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid, M.MAV_COMP_ID_ALL)

    def _handle(self, m):
        typ = m.get_type()
        if typ == "BAD_DATA":
            if "signature" in str(getattr(m, "reason", "")).lower():
                self.counters["rx_bad_signature"] += 1  # unsigned or wrongly signed while signing is on
            else:
                self.counters["rx_bad"] += 1
            return
        if typ.startswith("UNKNOWN_"):
            self.counters["rx_unknown"] += 1
            return
        if self._paused:
            self.counters["rx_ignored_paused"] += 1
            return
        self.counters["rx_messages"] += 1
        self.counters[f"rx_{typ}"] += 1
        src = (m.get_srcSystem(), m.get_srcComponent())
        if typ == "HEARTBEAT":
            if src[0] != self.sysid:
                self.gcs_heartbeat(src[0])
            return
        if not self._for_us(m):
            self.counters["rx_not_for_us"] += 1
            return
        handler = self._HANDLERS.get(typ)
        if handler is None:
            self.counters["rx_ignored"] += 1
            return
        handler(self, m, src)

    def _on_command_long(self, m, src):
        self._command(m.command, [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7], src)

    def _on_command_int(self, m, src):
        self._command(m.command, [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z], src)

    def _on_set_mode(self, m, src):
        if m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            ok, text = self._set_mode(int(m.custom_mode))
            self._ack(M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED, src, text)
        else:
            self._ack(M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_UNSUPPORTED, src)

    def _on_request_data_stream(self, m, src):
        groups = list(STREAM_GROUPS) if m.req_stream_id == M.MAV_DATA_STREAM_ALL else [m.req_stream_id]
        for gid in groups:
            if gid in STREAM_GROUPS:
                self._group_hz[gid] = float(m.req_message_rate) if m.start_stop else 0.0
        self._recompute_streams()

    def _param_names(self):
        return list(PARAMS)

    def _send_param(self, name, mav_type=None):
        names = self._param_names()
        self._send(self._mav.param_value_encode(name.encode(), self.param_get(name),
                                                mav_type or PARAMS[name].mav_type, len(names), names.index(name)))

    def _on_param_request_list(self, m, src):
        for name in self._param_names():
            self._send_param(name)

    @staticmethod
    def _param_id(m) -> str:
        pid = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
        return pid.rstrip("\x00")

    def _on_param_request_read(self, m, src):
        names = self._param_names()
        pid = names[m.param_index] if 0 <= m.param_index < len(names) else self._param_id(m)
        if pid in PARAMS:
            self._send_param(pid)
        else:
            self.counters["param_unknown"] += 1

    def _on_param_set(self, m, src):
        pid = self._param_id(m)
        if pid not in PARAMS:
            self.counters["param_unknown"] += 1  # ArduPilot sends nothing for a name it does not have
            return
        ok = self.param_set(pid, float(m.param_value))
        # AP_Param::save_sync: a value equal to the default is not stored and is echoed as REAL32
        quirk = ok and param_default(pid) is not None and float(m.param_value) == param_default(pid)
        self._send_param(pid, M.MAV_PARAM_TYPE_REAL32 if quirk else None)
        if pid in ("FS_GCS_ENABLE",) and not self.params.fs_gcs_enable and self._gcs_failsafe:
            self._gcs_failsafe = False

    # -- the mission protocol (fence only; ArduCopter's missions are not emulated) ---------------------------
    def _on_mission_count(self, m, src):
        mt = getattr(m, "mission_type", 0)
        if mt != FENCE:
            self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_UNSUPPORTED, mt))
            return
        if m.count == 0:
            self.set_fence([])
            self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_ACCEPTED, FENCE))
            return
        if m.count > 200:
            self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_NO_SPACE, FENCE))
            return
        self._upload = {"count": int(m.count), "items": [], "src": src}
        self._send(self._mav.mission_request_encode(src[0], src[1], 0, FENCE))

    def _on_mission_item_int(self, m, src, scale=1):
        up = self._upload
        if up is None or getattr(m, "mission_type", 0) != FENCE:
            self.counters["mission_item_unexpected"] += 1
            return
        want = len(up["items"])
        if m.seq != want:
            self._send(self._mav.mission_request_encode(src[0], src[1], want, FENCE))
            return
        up["items"].append({"seq": int(m.seq), "frame": int(m.frame), "command": int(m.command),
                            "param1": float(m.param1), "param2": float(m.param2), "param3": float(m.param3),
                            "param4": float(m.param4), "x": int(round(m.x * scale)), "y": int(round(m.y * scale)),
                            "z": float(m.z)})
        if len(up["items"]) < up["count"]:
            self._send(self._mav.mission_request_encode(src[0], src[1], want + 1, FENCE))
            return
        self._upload = None
        err = self.set_fence(up["items"])
        if err:
            self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_ERROR, FENCE))
            self._statustext(M.MAV_SEVERITY_WARNING, f"Fence: {err}")
            return
        self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_ACCEPTED, FENCE))
        self._statustext(M.MAV_SEVERITY_DEBUG, "Fence Indexed OK")
        self._send_param("FENCE_TOTAL")

    def _on_mission_item(self, m, src):  # the float variant: degrees
        self._on_mission_item_int(m, src, scale=1e7)

    def _on_mission_request_list(self, m, src):
        mt = getattr(m, "mission_type", 0)
        n = len(self.fence_items) if mt == FENCE else 0
        self._send(self._mav.mission_count_encode(src[0], src[1], n, mt))

    def _on_mission_request_int(self, m, src):
        mt = getattr(m, "mission_type", 0)
        if mt != FENCE or not 0 <= m.seq < len(self.fence_items):
            self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_INVALID_SEQUENCE, mt))
            return
        it = self.fence_items[m.seq]
        self._send(self._mav.mission_item_int_encode(src[0], src[1], m.seq, it["frame"], it["command"], 0, 0,
                                                     it["param1"], it["param2"], it["param3"], it["param4"],
                                                     it["x"], it["y"], it["z"], FENCE))

    def _on_mission_clear_all(self, m, src):
        mt = getattr(m, "mission_type", 0)
        if mt in (FENCE, M.MAV_MISSION_TYPE_ALL):
            self.set_fence([])
        self._send(self._mav.mission_ack_encode(src[0], src[1], M.MAV_MISSION_ACCEPTED, mt))

    def _on_mission_ack(self, m, src):
        self.counters["mission_acks"] += 1

    # -- commands --------------------------------------------------------------------------------------------
    def _command(self, cmd, p, src):
        cmd = int(cmd)
        self.counters["rx_commands"] += 1
        self.commands_received.append((self._tb, cmd, tuple(float(x) for x in p)))
        q = self._inject.get(cmd)
        if q:
            self._ack(cmd, q.popleft(), src)
            return
        R = M
        if cmd == R.MAV_CMD_DO_SET_MODE:
            if int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                ok, text = self._set_mode(int(p[1]))
                self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED, src, text)
            else:
                self._ack(cmd, R.MAV_RESULT_UNSUPPORTED, src)
        elif cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                res, texts = self._arm()
                self._ack(cmd, res, src, texts)
            elif not self._armed:
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            elif not self._landed and int(p[1]) != FORCE_DISARM:
                self._ack(cmd, R.MAV_RESULT_FAILED, src, "Disarm: vehicle is flying")
            else:
                self._disarm()
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_NAV_TAKEOFF:
            res, text = self._takeoff(float(p[6]))
            self._ack(cmd, res, src, text)
        elif cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            kind, v = int(p[0]), float(p[1])
            if not (math.isfinite(v) and v > 0) or kind not in (0, 1, 2, 3):
                self._ack(cmd, R.MAV_RESULT_FAILED, src)
                return
            if kind in (0, 1):
                self._nav_speed = v
            elif kind == 2:
                self._speed_up = v
            else:
                self._speed_dn = v
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, iv = int(p[0]), float(p[1])
            if mid not in STREAMABLE or not math.isfinite(iv):
                self._ack(cmd, R.MAV_RESULT_DENIED, src)
                return
            if iv < 0:
                self._interval[mid] = None
            elif iv == 0:
                self._interval.pop(mid, None)  # back to the default (the stream group's rate)
            else:
                self._interval[mid] = max(iv / 1e6, self.dt)
            self._recompute_streams()
            self.counters["stream_requests"] += 1
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            iv = self._streams.get(mid)
            self._send(self._mav.message_interval_encode(mid, int(iv * 1e6) if iv else -1))
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0])
            if mid not in ONE_SHOT:
                self._ack(cmd, R.MAV_RESULT_DENIED, src)
            elif msgs.build(self, mid) is None:
                self._ack(cmd, R.MAV_RESULT_FAILED, src)
            else:
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
                self._send_message(mid)
        elif cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            self._send_message(msgs.ID["AUTOPILOT_VERSION"])
        elif cmd == R.MAV_CMD_GET_HOME_POSITION:
            ok = self._origin_set()
            self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED, src)
            self._send_message(msgs.ID["HOME_POSITION"])
        elif cmd == R.MAV_CMD_DO_FENCE_ENABLE:
            if int(p[0]) not in (0, 1):
                self._ack(cmd, R.MAV_RESULT_FAILED, src)
                return
            self.params.fence_enable = int(p[0])
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ok, text = self._set_mode(RTL)
            self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED, src, text)
        elif cmd == R.MAV_CMD_NAV_LAND:
            ok, text = self._set_mode(LAND)
            self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED, src, text)
        else:
            self._ack(cmd, R.MAV_RESULT_UNSUPPORTED, src)

    def _on_position_target(self, m, src):
        self.counters["targets_received"] += 1
        lat, lon, alt = m.lat_int / 1e7, m.lon_int / 1e7, float(m.alt)
        rec = {"t_boot": self._tb, "lat": lat, "lon": lon, "alt_m": alt, "frame": int(m.coordinate_frame),
               "type_mask": int(m.type_mask), "yaw": float(m.yaw), "accepted": False, "reason": ""}
        self.received_targets.append(rec)
        if self._mode != GUIDED:
            rec["reason"] = "not in GUIDED"
        elif not self._armed or (self._landed and self._takeoff_at is None):
            rec["reason"] = "not flying"  # (during the take-off's spool-up it is taken: flown once airborne)
        elif m.type_mask & 7:
            rec["reason"] = "position ignored in type_mask (only position targets are emulated)"
        elif not (abs(m.lat_int) <= 900_000_000 and abs(m.lon_int) <= 1_800_000_000) or (m.lat_int == 0 and
                                                                                         m.lon_int == 0):
            rec["reason"] = "invalid lat/lon"
        elif not math.isfinite(alt):
            rec["reason"] = "invalid altitude"
        elif m.coordinate_frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                                        M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            rec["reason"] = f"frame {m.coordinate_frame} unsupported"
        if not rec["reason"]:
            if m.coordinate_frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
                alt -= self.home[2]
            e, n = self._en(lat, lon)
            if not self._guided_target_ok(e, n, alt):
                rec["reason"] = "outside the fence (refused silently, as ArduCopter does)"
        if rec["reason"]:
            self.counters["targets_ignored"] += 1
            return
        self._target = (e, n, alt)
        self._guided_target = (int(m.lat_int), int(m.lon_int), alt)
        self._takeoff_alt = None
        if not (m.type_mask & 1024) and math.isfinite(m.yaw):
            self._yaw_target = math.degrees(m.yaw) % 360.0
            self._face_target = False
        else:
            self._yaw_target = None
            self._face_target = True
        rec["accepted"] = True
        self.counters["targets_accepted"] += 1

    _HANDLERS = {"COMMAND_LONG": _on_command_long, "COMMAND_INT": _on_command_int, "SET_MODE": _on_set_mode,
                 "SET_POSITION_TARGET_GLOBAL_INT": _on_position_target,
                 "REQUEST_DATA_STREAM": _on_request_data_stream, "PARAM_REQUEST_LIST": _on_param_request_list,
                 "PARAM_REQUEST_READ": _on_param_request_read, "PARAM_SET": _on_param_set,
                 "MISSION_COUNT": _on_mission_count, "MISSION_ITEM_INT": _on_mission_item_int,
                 "MISSION_ITEM": _on_mission_item, "MISSION_REQUEST_LIST": _on_mission_request_list,
                 "MISSION_REQUEST_INT": _on_mission_request_int, "MISSION_REQUEST": _on_mission_request_int,
                 "MISSION_CLEAR_ALL": _on_mission_clear_all, "MISSION_ACK": _on_mission_ack}

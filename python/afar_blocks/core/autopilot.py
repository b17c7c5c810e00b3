"""The autopilot bridge: gr-afar's MAVLink link to an ArduPilot Copter in GUIDED mode (no GNU Radio here).

:class:`AutopilotBridge` owns one MAVLink 2 connection (ardupilotmega dialect; ``tcp:``, ``tcpin:``,
``udpin:``, ``udpout:`` or a serial device, as pymavlink's mavutil writes them) in its own thread. It

- sends a 1 Hz heartbeat as an onboard companion computer and asks the autopilot, with
  MAV_CMD_SET_MESSAGE_INTERVAL, for GLOBAL_POSITION_INT, ATTITUDE, GPS_RAW_INT and SYS_STATUS at the telemetry
  rate (HEARTBEAT and SYSTEM_TIME at 1 Hz), again after every reconnection and whenever the positions stop;
- turns every GLOBAL_POSITION_INT into a ``telemetry`` dict (DESIGN.md keys, ``t`` on the mission clock);
- turns ``target`` dicts into SET_POSITION_TARGET_GLOBAL_INT (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, position and
  yaw only) after the geofence (:mod:`.geofence`), with the speed set by MAV_CMD_DO_CHANGE_SPEED (capped, and
  re-sent whenever the autopilot enters GUIDED, since ArduCopter then resets it to WPNAV_SPEED);
- runs ``command`` dicts (guided, arm, disarm, takeoff, hold, rtl, land) as COMMAND_LONGs that each wait for
  their COMMAND_ACK or the observed change of state, with retries and a timeout;
- reports everything that happens as ``status`` dicts (see :data:`STATUS_EVENTS`).

Safety: the only way bytes reach the autopilot is :meth:`AutopilotBridge._wire_send`, which admits a short list
of message types and re-decodes every position target from the very bytes about to be written and checks it
against the geofence (finite, inside the drone box less the margin, within the altitude limits); take-off
altitudes and speeds are checked there too. A target that fails is never written (counted as
``fence_blocked``, which should stay 0: the geofence decides first).

Link loss: no HEARTBEAT from the autopilot for ``heartbeat_timeout_s`` (3 s) is reported at once; targets are
then held back (the latest one is kept and sent when the link returns) and commands refused ("link_down").
Garbage bytes, other systems' and other components' traffic and unknown messages are counted and ignored.

Threads: ``send_target``/``send_command`` only enqueue (safe from any thread, e.g. GNU Radio message handlers);
the callbacks ``on_telemetry``/``on_status`` run in the bridge's thread and must return quickly.

Time: timers and time stamps use the ``clock`` given (:mod:`.clock`; WallClock by default, a ScaledClock or
SimClock in simulation, or ``clock="vehicle"`` to take the mission clock from the autopilot itself, see
:class:`VehicleClock`, e.g. against ArduPilot's SITL running faster than real time).
"""
from __future__ import annotations

import collections
import itertools
import math
import select
import socket
import threading
import time
import traceback

from .clock import Clock, WallClock
from .field import AFAR_FIELD
from .geofence import E7, FenceDecision, Geofence, GeofenceViolation
from .jsonlog import JsonLinesWriter
from .messages import COMMAND_ACTIONS
from .mavlink_transport import (TransportClosed, mavlink2, new_mavlink, open_transport, pack, parse_connection,
                                reset_parser)

M = mavlink2

# ArduCopter's custom flight modes (ArduCopter/mode.h).
COPTER_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
                "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
                "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21, "FLOWHOLD": 22,
                "FOLLOW": 23, "ZIGZAG": 24, "SYSTEMID": 25, "AUTOROTATE": 26, "AUTO_RTL": 27, "TURTLE": 28}
MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}
HOLD_MODES = {"loiter": COPTER_MODES["LOITER"], "brake": COPTER_MODES["BRAKE"]}

# SET_POSITION_TARGET_GLOBAL_INT type_mask: use position (and yaw); ignore velocity, acceleration, yaw rate.
IGNORE_VEL = 8 | 16 | 32
IGNORE_ACC = 64 | 128 | 256
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048
TYPE_MASK_POS_YAW = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW_RATE          # 0x9F8
TYPE_MASK_POS = TYPE_MASK_POS_YAW | IGNORE_YAW                         # 0xDF8

RESULT_NAMES = {M.MAV_RESULT_ACCEPTED: "accepted", M.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily_rejected",
                M.MAV_RESULT_DENIED: "denied", M.MAV_RESULT_UNSUPPORTED: "unsupported",
                M.MAV_RESULT_FAILED: "failed", M.MAV_RESULT_IN_PROGRESS: "in_progress",
                6: "cancelled"}

# What the bridge may put on the wire, and nothing else.
WIRE_MESSAGES = ("HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_GLOBAL_INT")
WIRE_COMMANDS = (M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF,
                 M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_SET_MESSAGE_INTERVAL)

# Status dicts: every one has t (mission clock), event, ok, detail; plus per event:
STATUS_EVENTS = {
    "link": "up (bool), target_system; the autopilot's heartbeat appeared, came back or stopped",
    "command": "id, action, result (accepted|observed|denied|failed|unsupported|temporarily_rejected|timeout|"
               "link_down|superseded|invalid|refused), tries",
    "target": "id, result (sent|clipped|held|refused|superseded|blocked|invalid), lat, lon, alt_m, heading_deg, "
              "speed_mps, target_reason",
    "speed": "speed_mps, result: the autopilot's answer to MAV_CMD_DO_CHANGE_SPEED when not accepted",
    "streams": "result: a message-interval request refused or unanswered",
    "gps": "fix_type, satellites: a 3D fix was lost or regained",
    "statustext": "severity, text: a STATUSTEXT from the autopilot",
    "mode": "mode, armed: the flight mode or arming changed",
    "error": "bad input (a malformed target or command) or an internal error; nothing was sent",
}


class VehicleClock(Clock):
    """Mission time taken from the autopilot: its time since boot (s, from ``time_boot_ms``) extrapolated
    between messages at the rate observed against the wall clock, so that a SITL running K times faster than
    real time gives a clock running K times faster. Monotonic; 0.0 until the first time stamp arrives. While the
    link is down it keeps extrapolating (the vehicle keeps flying). A jump back by more than a second (the
    autopilot rebooted) restarts it and counts ``reboots``."""

    def __init__(self):
        self._lock = threading.Lock()
        self._tv = None
        self._mono = None
        self._ref = None
        self._rate = 1.0
        self._rated = False
        self._last = 0.0
        self.reboots = 0
        self.unix_offset = None  # vehicle unix time - boot time, from SYSTEM_TIME once the GPS gives it

    @property
    def synced(self) -> bool:
        return self._tv is not None

    @property
    def speedup(self) -> float:
        return self._rate

    def update(self, t_vehicle: float, mono: float | None = None) -> None:
        mono = time.monotonic() if mono is None else mono
        with self._lock:
            if self._tv is not None and t_vehicle < self._tv - 1.0:
                self.reboots += 1
                self._tv = self._ref = None
                self._last = 0.0
                self._rated = False
            if self._tv is not None and t_vehicle < self._tv:
                return
            if self._ref is None:
                self._ref = (t_vehicle, mono)
            else:
                dm = mono - self._ref[1]
                if dm >= (5.0 if self._rated else 1.0):
                    self._rate = min(max((t_vehicle - self._ref[0]) / dm, 1e-3), 1e4)
                    self._rated = True
                    self._ref = (t_vehicle, mono)
            self._tv, self._mono = t_vehicle, mono

    def now(self) -> float:
        with self._lock:
            if self._tv is None:
                return self._last
            est = self._tv + (time.monotonic() - self._mono) * self._rate
            if est > self._last:
                self._last = est
            return self._last

    def sleep(self, dt: float) -> None:
        target = self.now() + max(0.0, dt)
        while True:
            left = target - self.now()
            if left <= 0:
                return
            time.sleep(min(0.05, max(left / max(self._rate, 1e-3), 0.0005)))


def position_telemetry(m, now: float, *, armed: bool, mode: str | None, gps_fix: int, satellites: int,
                       attitude=None, battery_pct: float = math.nan) -> dict:
    """A ``telemetry`` dict (DESIGN.md keys and a few more) from a GLOBAL_POSITION_INT message and what the
    other streams said last (HEARTBEAT: armed, mode; GPS_RAW_INT: fix, satellites; ATTITUDE: (roll, pitch,
    yaw) in radians; SYS_STATUS: battery). Positions are NaN while the autopilot reports 0, 0."""
    have_pos = not (m.lat == 0 and m.lon == 0)
    if m.hdg != 65535:
        heading = m.hdg / 100.0
    elif attitude is not None:
        heading = math.degrees(attitude[2]) % 360.0
    else:
        heading = math.nan
    return {"t": now,
            "lat": m.lat / E7 if have_pos else math.nan,
            "lon": m.lon / E7 if have_pos else math.nan,
            "alt_m": m.relative_alt / 1000.0 if have_pos else math.nan,
            "heading_deg": heading,
            "vn_mps": m.vx / 100.0, "ve_mps": m.vy / 100.0, "vd_mps": m.vz / 100.0,
            "armed": bool(armed), "mode": mode or "UNKNOWN", "gps_fix": int(gps_fix),
            "gps_ok": bool(gps_fix >= 3 and have_pos),
            "t_vehicle": m.time_boot_ms / 1000.0,
            "roll_deg": math.degrees(attitude[0]) if attitude else math.nan,
            "pitch_deg": math.degrees(attitude[1]) if attitude else math.nan,
            "satellites": int(satellites),
            "battery_pct": battery_pct}


class _Op:
    """One COMMAND_LONG in flight: sent, waiting for its ACK (or an observed state), retried on silence."""

    __slots__ = ("kind", "id", "action", "cmd", "params", "tries", "max_tries", "sent_t", "sent_mono", "observe",
                 "retry_at", "value", "detail")

    def __init__(self, kind, cmd, params, max_tries, *, id=None, action=None, observe=None, value=None,
                 detail=""):
        self.kind, self.cmd, self.params, self.max_tries = kind, cmd, params, max_tries
        self.id, self.action, self.observe, self.value, self.detail = id, action, observe, value, detail
        self.tries = 0
        self.sent_t = self.sent_mono = None
        self.retry_at = None


class AutopilotBridge:
    """The MAVLink link to the autopilot (see the module docstring).

    Parameters
    ----------
    connection: mavutil-style connection string (``udpin:127.0.0.1:14550``, ``tcp:127.0.0.1:5760``, ...).
    clock: the mission clock (WallClock by default; ``"vehicle"`` for :attr:`vehicle_clock`).
    geofence: a :class:`~.geofence.Geofence` (default: AFAR field, clip mode).
    source_system, source_component: our ids (255 and MAV_COMP_ID_ONBOARD_COMPUTER=191 by default).
    target_system, target_component: the autopilot's (1, 1); 0 locks onto the first autopilot heartbeat seen.
    telemetry_hz: rate asked for the position, attitude, GPS and system-status streams.
    heartbeat_timeout_s: silence after which the link is declared down.
    signing_key: MAVLink 2 signing key (32 bytes, 64 hex digits or a passphrase); unsigned input is then refused.
    hold_mode: "loiter" (LOITER, mode 5) or "brake" (BRAKE, 17) for the ``hold`` command.
    command_timeout_s, command_tries: silence per attempt before a resend, and attempts before "timeout".
    on_telemetry, on_status: callbacks (dict) -> None, called in the bridge's thread.
    log_path: optional JSON-lines log of every status and everything written to the wire.
    """

    def __init__(self, connection: str, *, clock: Clock | str | None = None, geofence: Geofence | None = None,
                 source_system: int = 255, source_component: int = 191, target_system: int = 1,
                 target_component: int = 1, telemetry_hz: float = 10.0, heartbeat_timeout_s: float = 3.0,
                 signing_key=None, baud: int = 57600, hold_mode: str = "loiter", command_timeout_s: float = 1.5,
                 command_tries: int = 3, on_telemetry=None, on_status=None, log_path=None,
                 reconnect_s: float = 1.0):
        self.spec = parse_connection(connection, baud)
        self.connection = connection
        self.vehicle_clock = VehicleClock()
        if clock == "vehicle":
            clock = self.vehicle_clock
        elif clock is None:
            clock = WallClock()
        elif not isinstance(clock, Clock):
            raise ValueError(f"clock must be a Clock or 'vehicle', got {clock!r}")
        self.clock = clock
        self.fence = geofence if geofence is not None else Geofence(AFAR_FIELD)
        if not isinstance(self.fence, Geofence):
            raise ValueError("geofence must be a Geofence")
        for v, name in ((target_system, "target_system"), (target_component, "target_component")):
            if not isinstance(v, int) or not 0 <= v <= 255:
                raise ValueError(f"{name} must be an integer 0..255, got {v!r}")
        if not (isinstance(telemetry_hz, (int, float)) and 0 < telemetry_hz <= 50):
            raise ValueError(f"telemetry_hz must be in (0, 50], got {telemetry_hz!r}")
        if not (isinstance(heartbeat_timeout_s, (int, float)) and heartbeat_timeout_s > 1.0):
            raise ValueError("heartbeat_timeout_s must exceed the 1 s heartbeat period")
        if hold_mode not in HOLD_MODES:
            raise ValueError(f"hold_mode must be one of {tuple(HOLD_MODES)}, got {hold_mode!r}")
        if not (command_timeout_s > 0 and int(command_tries) >= 1):
            raise ValueError("command_timeout_s must be > 0 and command_tries >= 1")
        self._mav = new_mavlink(source_system, source_component, signing_key)  # validates ids and key
        self._verify = new_mavlink(0, 0)  # decodes our own bytes for the final check
        self.source_system, self.source_component = source_system, source_component
        self._want_target = (target_system, target_component)
        self.telemetry_hz = float(telemetry_hz)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.hold_mode = hold_mode
        self.command_timeout_s = float(command_timeout_s)
        self.command_tries = int(command_tries)
        self.reconnect_s = float(reconnect_s)
        self.on_telemetry = on_telemetry
        self.on_status = on_status
        self._log_path = log_path
        self._log = None
        self._ids = itertools.count(1)
        self._inbox = collections.deque()
        self._inbox_max = 10000
        self._inbox_dropped = 0
        self._inbox_dropped_reported = 0
        self._thread = None
        self._stop = threading.Event()
        self._wake_r = self._wake_w = None
        self._lock = threading.Lock()
        self.counters = collections.Counter()
        self._reset_state()

    # -- public API ------------------------------------------------------------------------------------------
    def start(self) -> "AutopilotBridge":
        """Open the link in the bridge's thread (returns at once; the connection is retried until it works)."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._reset_state()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        if self._log_path and self._log is None:
            self._log = JsonLinesWriter(self._log_path)
        self._thread = threading.Thread(target=self._run, name=f"afar-mavlink-{self.spec}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Close the link and end the thread (idempotent)."""
        self._stop.set()
        self._wake()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        self._thread = None
        self._inbox.clear()  # nothing queued survives a stop
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._wake_r = self._wake_w = None
        if self._log is not None:
            self._log.close()
            self._log = None

    close = stop

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def send_target(self, msg) -> int:
        """Queue a ``target`` dict (lat, lon, alt_m; optional heading_deg, speed_mps, reason); returns its id,
        which the ``target`` status reporting its fate carries."""
        return self._enqueue("target", msg)

    def send_command(self, msg) -> int:
        """Queue a ``command`` dict (action in guided, arm, disarm, takeoff, hold, rtl, land; alt_m for
        takeoff); returns its id, which the ``command`` status reporting its outcome carries."""
        return self._enqueue("command", msg)

    @property
    def link_up(self) -> bool:
        return self._link_up

    @property
    def mode(self) -> str | None:
        return None if self._mode is None else MODE_NAMES.get(self._mode, f"MODE_{self._mode}")

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def telemetry(self) -> dict | None:
        """The last telemetry dict published."""
        return self._last_tel

    @property
    def target_system(self) -> int:
        return self._tsys

    def stats(self) -> dict:
        """A snapshot of the counters (messages in and out, ignored input, targets, commands, link losses)."""
        with self._lock:
            c = dict(self.counters)
        c["signing_rejected"] = c.get("bad_signature", 0)
        c["inbox_dropped"] = self._inbox_dropped
        return c

    def vehicle_time(self) -> dict:
        """The autopilot's own time: boot_s (time since boot, extrapolated; None before the first time stamp),
        unix_s (from SYSTEM_TIME once the autopilot knows it from GPS, else None) and rate (its speed against
        the wall clock, 1 for a real vehicle, K for a SITL sped up K times)."""
        vc = self.vehicle_clock
        if not vc.synced:
            return {"boot_s": None, "unix_s": None, "rate": None}
        b = vc.now()
        return {"boot_s": b, "unix_s": None if vc.unix_offset is None else b + vc.unix_offset,
                "rate": vc.speedup}

    # -- internals: state ------------------------------------------------------------------------------------
    def _reset_state(self):
        self._tr = None
        self._tr_gen = 0
        self._open_fail_mono = None
        self._open_error_reported = None
        self._tsys, self._tcomp = self._want_target
        self._locked = self._tsys != 0
        self._link_up = False
        self._ever_up = False
        self._last_hb_t = None
        self._last_hb_mono = None
        self._down_since = None
        self._wait_reported = False
        self._started_t = None
        self._started_mono = None
        self._tx_hb_t = self._tx_hb_mono = None
        self._mode = None
        self._armed = False
        self._autopilot_type = None
        self._gps_fix = 0
        self._gps_sats = 0
        self._gps_reported_ok = None
        self._att = None
        self._battery_pct = math.nan
        self._voltage = math.nan
        self._last_tel = None
        self._last_pos_t = None
        self._cmd_op = None
        self._cmd_queue = collections.deque()
        self._speed_op = None
        self._speed_have = None
        self._speed_want = self.fence.speed_cap_mps
        self._speed_dirty = True
        self._speed_failed_for = None
        self._stream_queue = collections.deque()
        self._stream_op = None
        self._streams_requested_t = None
        self._stream_refused = set()
        self._pending_target = None  # (id, FenceDecision, msg)
        self._skip_ack = None  # (command id, clock deadline): the ACK of a superseded command still to come

    def _enqueue(self, kind, msg) -> int:
        i = next(self._ids)
        if len(self._inbox) >= self._inbox_max:
            self._inbox_dropped += 1
            return i
        self._inbox.append((kind, i, msg))
        self._wake()
        return i

    def _wake(self):
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"\x01")
            except OSError:
                pass

    def _count(self, key, n=1):
        with self._lock:
            self.counters[key] += n

    def _min_wall(self) -> float:
        # With a clock that has no wall rate (SimClock), also ask for a little real time before declaring
        # silence, so that a driver racing the clock ahead cannot fake a timeout.
        sp = getattr(self.clock, "speedup", 1.0)
        return 0.1 if not math.isfinite(sp) else 0.0

    def _poll_s(self) -> float:
        sp = getattr(self.clock, "speedup", 1.0)
        if not math.isfinite(sp) or sp <= 0:
            return 0.002
        return min(0.02, max(0.002, 0.05 / sp))

    def _status(self, event: str, ok: bool, detail: str = "", **kw) -> dict:
        st = {"t": self.clock.now(), "event": event, "ok": bool(ok), "detail": detail}
        st.update(kw)
        self._count(f"status_{event}")
        if self._log is not None:
            try:
                self._log.write({"kind": "status", **st})
            except ValueError:
                pass
        cb = self.on_status
        if cb is not None:
            try:
                cb(st)
            except Exception:  # a consumer's bug must not take the link down
                self._count("callback_errors")
        return st

    # -- internals: the thread -------------------------------------------------------------------------------
    def _run(self):
        self._started_t = self.clock.now()
        self._started_mono = time.monotonic()
        while not self._stop.is_set():
            try:
                self._iterate()
            except Exception as exc:  # never die silently: report, count, carry on
                self._count("internal_errors")
                self._status("error", False, f"internal error in the MAVLink bridge: {exc!r}",
                             trace=traceback.format_exc(limit=4))
                time.sleep(0.01)
        if self._tr is not None:
            self._tr.close()
            self._tr = None

    def _iterate(self):
        if self._tr is None:
            self._try_open()
        rfds = [self._wake_r.fileno()]
        wfds = []
        tr = self._tr
        if tr is not None:
            rfds += tr.fds()
            wfds = tr.write_fds()
        timeout = self._poll_s() if tr is not None else min(0.05, self._poll_s() * 5)
        try:
            r, w, _ = select.select(rfds, wfds, [], timeout)
        except (OSError, ValueError) as exc:
            self._transport_lost(f"select failed: {exc}")
            return
        for fd in r:
            if fd == self._wake_r.fileno():
                try:
                    while self._wake_r.recv(4096):
                        pass
                except (BlockingIOError, OSError):
                    pass
                continue
            if self._tr is None:
                break
            try:
                data = self._tr.on_readable(fd)
            except TransportClosed as exc:
                self._transport_lost(str(exc))
                break
            if self._tr is not None and self._tr.generation != self._tr_gen:
                self._tr_gen = self._tr.generation
                reset_parser(self._mav)
            if data:
                self._feed(data)
        for fd in w:
            if self._tr is None:
                break
            try:
                self._tr.on_writable(fd)
            except TransportClosed as exc:
                self._transport_lost(str(exc))
        self._tick()
        self._drain_inbox()

    def _try_open(self):
        mono = time.monotonic()
        if self._open_fail_mono is not None and mono - self._open_fail_mono < self.reconnect_s:
            return
        try:
            self._tr = open_transport(self.spec)
        except OSError as exc:
            self._open_fail_mono = mono
            self._count("open_failures")
            msg = f"cannot open {self.spec}: {exc}"
            if self._open_error_reported != msg:
                self._open_error_reported = msg
                self._status("link", False, msg + " (retrying)", up=False, target_system=self._tsys)
            return
        self._open_fail_mono = None
        self._open_error_reported = None
        self._tr_gen = self._tr.generation
        reset_parser(self._mav)
        self._count("opens")
        self._send_heartbeat()  # a udpout peer learns our address from it

    def _transport_lost(self, reason: str):
        if self._tr is not None:
            self._tr.close()
        self._tr = None
        self._open_fail_mono = time.monotonic()
        self._count("transport_losses")
        if self._link_up:
            self._set_link_down(f"connection lost: {reason}")
        else:
            self._status("link", False, f"connection lost: {reason} (retrying)", up=False,
                         target_system=self._tsys)

    def _feed(self, data: bytes):
        self._count("rx_bytes", len(data))
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on a few malformed frames despite robust parsing
            self._count("bad_data")
            reset_parser(self._mav)
            return
        for m in msgs:
            self._handle(m)

    # -- internals: input ------------------------------------------------------------------------------------
    def _is_autopilot_hb(self, m) -> bool:
        return (m.autopilot != M.MAV_AUTOPILOT_INVALID and
                m.type not in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GIMBAL,
                               M.MAV_TYPE_ADSB, M.MAV_TYPE_CAMERA, M.MAV_TYPE_ANTENNA_TRACKER))

    def _handle(self, m):
        typ = m.get_type()
        if typ == "BAD_DATA":
            reason = getattr(m, "reason", "")
            self._count("bad_signature" if "signature" in str(reason).lower() else "bad_data")
            return
        if typ.startswith("UNKNOWN_"):
            self._count("unknown_messages")
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.source_system, self.source_component):
            self._count("own_echo")
            return
        if not self._locked:
            if typ == "HEARTBEAT" and self._is_autopilot_hb(m) and (self._tcomp in (0, src[1])):
                self._tsys, self._tcomp = src
                self._locked = True
            else:
                self._count("foreign")
                return
        if src[0] != self._tsys:
            self._count("foreign")
            return
        if self._tcomp != 0 and src[1] != self._tcomp:
            self._count("other_component")
            return
        self._count("rx_messages")
        h = self._HANDLERS.get(typ)
        if h is None:
            self._count("rx_ignored")
            return
        h(self, m)

    def _on_heartbeat(self, m):
        if not self._is_autopilot_hb(m):
            self._count("other_component")
            return
        now, mono = self.clock.now(), time.monotonic()
        self._last_hb_t, self._last_hb_mono = now, mono
        if self._autopilot_type is None:
            self._autopilot_type = m.autopilot
            if m.autopilot != M.MAV_AUTOPILOT_ARDUPILOTMEGA:
                self._status("error", False, f"autopilot type {m.autopilot} is not ArduPilot: the flight mode "
                             "numbers assume ArduCopter")
        mode = int(m.custom_mode)
        armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        changed = (mode != self._mode) or (armed != self._armed)
        if mode != self._mode and mode == COPTER_MODES["GUIDED"]:
            self._speed_dirty = True  # ArduCopter resets the guided speed to WPNAV_SPEED on entering GUIDED
        prev_mode = self._mode
        self._mode, self._armed = mode, armed
        if not self._link_up:
            self._set_link_up()
        if changed:
            self._status("mode", True, f"{MODE_NAMES.get(prev_mode, prev_mode)} -> {self.mode}"
                         f"{', armed' if armed else ', disarmed'}", mode=self.mode, armed=armed)
        self._check_observed()

    def _on_global_position_int(self, m):
        now = self.clock.now()
        tb = m.time_boot_ms / 1000.0
        self.vehicle_clock.update(tb)
        if self.clock is self.vehicle_clock:
            now = self.clock.now()
        self._last_pos_t = now
        tel = position_telemetry(m, now, armed=self._armed, mode=self.mode, gps_fix=self._gps_fix,
                                 satellites=self._gps_sats, attitude=self._att, battery_pct=self._battery_pct)
        self._last_tel = tel
        self._count("telemetry")
        cb = self.on_telemetry
        if cb is not None:
            try:
                cb(tel)
            except Exception:
                self._count("callback_errors")

    def _on_attitude(self, m):
        self.vehicle_clock.update(m.time_boot_ms / 1000.0)
        self._att = (m.roll, m.pitch, m.yaw)

    def _on_gps_raw_int(self, m):
        fix = int(m.fix_type)
        self._gps_fix, self._gps_sats = fix, int(m.satellites_visible)
        ok = fix >= M.GPS_FIX_TYPE_3D_FIX
        if ok != self._gps_reported_ok:
            if self._gps_reported_ok is not None or not ok:
                self._status("gps", ok, "3D fix" if ok else f"no 3D fix (fix type {fix}): positions flagged",
                             fix_type=fix, satellites=self._gps_sats)
            self._gps_reported_ok = ok

    def _on_sys_status(self, m):
        self._battery_pct = float(m.battery_remaining) if m.battery_remaining >= 0 else math.nan
        self._voltage = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else math.nan

    def _on_system_time(self, m):
        tb = m.time_boot_ms / 1000.0
        self.vehicle_clock.update(tb)
        if m.time_unix_usec > 0:
            self.vehicle_clock.unix_offset = m.time_unix_usec / 1e6 - tb

    def _on_statustext(self, m):
        text = m.text.decode("utf-8", "replace") if isinstance(m.text, (bytes, bytearray)) else str(m.text)
        self._status("statustext", m.severity > M.MAV_SEVERITY_WARNING, text.rstrip("\x00"),
                     severity=int(m.severity), text=text.rstrip("\x00"))

    def _on_command_ack(self, m):
        tsys = getattr(m, "target_system", 0)
        tcomp = getattr(m, "target_component", 0)
        if (tsys not in (0, self.source_system)) or (tsys != 0 and tcomp not in (0, self.source_component)):
            self._count("acks_for_others")
            return
        self._count("acks")
        if self._skip_ack is not None:
            cmd, deadline = self._skip_ack
            if self.clock.now() > deadline:
                self._skip_ack = None
            elif cmd == m.command:
                self._skip_ack = None
                self._count("acks_stale")
                return
        for op in (self._cmd_op, self._speed_op, self._stream_op):
            if op is not None and op.cmd == m.command and op.tries > 0:
                self._op_result(op, int(m.result))
                return
        self._count("acks_unmatched")

    _HANDLERS = {"HEARTBEAT": _on_heartbeat, "GLOBAL_POSITION_INT": _on_global_position_int,
                 "ATTITUDE": _on_attitude, "GPS_RAW_INT": _on_gps_raw_int, "SYS_STATUS": _on_sys_status,
                 "SYSTEM_TIME": _on_system_time, "STATUSTEXT": _on_statustext, "COMMAND_ACK": _on_command_ack}

    # -- internals: link -------------------------------------------------------------------------------------
    def _set_link_up(self):
        now = self.clock.now()
        was = self._ever_up
        self._link_up = True
        self._ever_up = True
        self._wait_reported = False
        down = None if self._down_since is None else now - self._down_since
        self._down_since = None
        self._speed_dirty = True
        if was:
            self._count("reconnects")
        self._status("link", True, (f"autopilot {self._tsys}:{self._tcomp} heartbeat back after {down:.1f} s"
                                    if was and down is not None else
                                    f"autopilot {self._tsys}:{self._tcomp} heartbeat"), up=True,
                     target_system=self._tsys)
        self._request_streams()
        self._try_send_target()

    def _set_link_down(self, why: str, **kw):
        self._link_up = False
        self._down_since = self._last_hb_t if self._last_hb_t is not None else self.clock.now()
        self._count("link_losses")
        self._status("link", False, why, up=False, target_system=self._tsys, **kw)

    def _request_streams(self):
        iv_tel = int(round(1e6 / self.telemetry_hz))
        self._stream_queue.clear()
        self._stream_op = None
        for msgid, iv in ((M.MAVLINK_MSG_ID_HEARTBEAT, 1_000_000),
                          (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, iv_tel), (M.MAVLINK_MSG_ID_ATTITUDE, iv_tel),
                          (M.MAVLINK_MSG_ID_GPS_RAW_INT, iv_tel), (M.MAVLINK_MSG_ID_SYS_STATUS, iv_tel),
                          (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1_000_000)):
            self._stream_queue.append((msgid, iv))
        self._streams_requested_t = self.clock.now()
        self._count("stream_requests")
        self._next_stream()

    def _next_stream(self):
        if self._stream_op is not None or not self._stream_queue or not self._link_up:
            return
        msgid, iv = self._stream_queue.popleft()
        self._stream_op = _Op("stream", M.MAV_CMD_SET_MESSAGE_INTERVAL, (msgid, iv, 0, 0, 0, 0, 0),
                              self.command_tries, value=msgid)
        self._op_send(self._stream_op)

    def _tick(self):
        now, mono = self.clock.now(), time.monotonic()
        tr = self._tr
        if tr is not None and (self._tx_hb_t is None or now - self._tx_hb_t >= 1.0 or mono - self._tx_hb_mono >= 1.0):
            self._send_heartbeat()
        mw = self._min_wall()
        if self._link_up and self._last_hb_t is not None:
            if now - self._last_hb_t >= self.heartbeat_timeout_s and mono - self._last_hb_mono >= mw:
                self._set_link_down(f"no heartbeat from autopilot {self._tsys} for "
                                    f"{now - self._last_hb_t:.1f} s", silent_s=now - self._last_hb_t)
        elif not self._ever_up and not self._wait_reported and self._started_t is not None:
            waited = mono - self._started_mono
            if ((now - self._started_t >= self.heartbeat_timeout_s and waited >= mw)
                    or (self.clock is self.vehicle_clock and waited >= self.heartbeat_timeout_s)):
                self._wait_reported = True
                self._status("link", False, f"no heartbeat from autopilot {self._tsys or 'any'} on {self.spec} "
                             f"after {now - self._started_t:.1f} s (still waiting)", up=False,
                             target_system=self._tsys)
        # position stream watchdog: ask again if GLOBAL_POSITION_INT does not come
        if self._link_up and self._streams_requested_t is not None:
            quiet = max(3.0, 5.0 / self.telemetry_hz)
            last = self._last_pos_t if self._last_pos_t is not None else self._streams_requested_t
            if (now - max(last, self._streams_requested_t) >= quiet and self._stream_op is None
                    and not self._stream_queue):
                self._count("stream_rerequests")
                self._request_streams()
        for op in (self._cmd_op, self._speed_op, self._stream_op):
            if op is None:
                continue
            if op.retry_at is not None:
                if now >= op.retry_at:
                    op.retry_at = None
                    self._op_send(op)
            elif op.sent_t is not None and now - op.sent_t >= self.command_timeout_s and \
                    mono - op.sent_mono >= max(mw, 0.0):
                if op.tries < op.max_tries:
                    self._count("command_retries")
                    self._op_send(op)
                else:
                    self._op_finish(op, "timeout", f"no answer after {op.tries} tries")

    # -- internals: commands ---------------------------------------------------------------------------------
    def _op_send(self, op: _Op):
        op.tries += 1
        p = op.params
        msg = self._mav.command_long_encode(self._tsys, self._tcomp, op.cmd, op.tries - 1,
                                            float(p[0]), float(p[1]), float(p[2]), float(p[3]), float(p[4]),
                                            float(p[5]), float(p[6]))
        op.sent_t, op.sent_mono = self.clock.now(), time.monotonic()
        try:
            self._wire_send(msg)
        except GeofenceViolation as exc:
            self._op_finish(op, "refused", str(exc))

    def _op_result(self, op: _Op, result: int):
        if result == M.MAV_RESULT_ACCEPTED:
            self._op_finish(op, "accepted", "")
        elif result == M.MAV_RESULT_IN_PROGRESS:
            op.sent_t, op.sent_mono = self.clock.now(), time.monotonic()  # keep waiting
        elif result == M.MAV_RESULT_TEMPORARILY_REJECTED and op.tries < op.max_tries:
            op.retry_at = self.clock.now() + min(0.5, self.command_timeout_s / 2)
        else:
            self._op_finish(op, RESULT_NAMES.get(result, f"result_{result}"), "")

    def _check_observed(self):
        op = self._cmd_op
        if op is not None and op.observe is not None and op.tries > 0:
            try:
                seen = op.observe()
            except Exception:
                seen = False
            if seen:
                self._op_finish(op, "observed", "state change seen in the heartbeat")

    def _op_finish(self, op: _Op, result: str, detail: str):
        ok = result in ("accepted", "observed")
        if op.kind == "command":
            self._cmd_op = None
            self._count("commands_ok" if ok else "commands_failed")
            self._status("command", ok, detail or op.detail, id=op.id, action=op.action, result=result,
                         tries=op.tries)
            self._next_command()
        elif op.kind == "speed":
            self._speed_op = None
            if ok:
                self._speed_have = op.value
                self._speed_dirty = False
                self._speed_failed_for = None
            else:
                self._speed_have = None
                self._speed_dirty = False
                self._speed_failed_for = op.value
                self._status("speed", False, f"autopilot answered {result} to DO_CHANGE_SPEED {op.value:g} m/s; "
                             "the target goes out at the autopilot's own speed", speed_mps=op.value, result=result)
            self._try_send_target()
        elif op.kind == "stream":
            self._stream_op = None
            if ok:
                self._stream_refused.discard(op.value)
            elif op.value not in self._stream_refused:  # say it once, not at every re-request
                self._stream_refused.add(op.value)
                self._status("streams", False, f"message interval for id {op.value}: {result}", result=result,
                             message_id=op.value)
            self._next_stream()

    def _start_command(self, cid: int, msg: dict):
        action = msg["action"]
        if not self._link_up:
            self._count("commands_failed")
            self._status("command", False, "link to the autopilot is down", id=cid, action=action,
                         result="link_down", tries=0)
            return
        mode_for = {"guided": COPTER_MODES["GUIDED"], "hold": HOLD_MODES[self.hold_mode],
                    "rtl": COPTER_MODES["RTL"], "land": COPTER_MODES["LAND"]}
        if action in mode_for:
            want = mode_for[action]
            op = _Op("command", M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, want, 0, 0, 0, 0, 0),
                     self.command_tries, id=cid, action=action, observe=lambda w=want: self._mode == w,
                     detail=f"mode {MODE_NAMES[want]}")
        elif action in ("arm", "disarm"):
            want = action == "arm"
            op = _Op("command", M.MAV_CMD_COMPONENT_ARM_DISARM, (1 if want else 0, 0, 0, 0, 0, 0, 0),
                     self.command_tries, id=cid, action=action, observe=lambda w=want: self._armed == w)
        elif action == "takeoff":
            ok, alt, act, why = self.fence.check_altitude(msg.get("alt_m"))
            if not ok:
                self._count("commands_failed")
                self._status("command", False, f"take-off {why}", id=cid, action=action, result="refused",
                             tries=0)
                self._next_command()
                return
            op = _Op("command", M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0, alt), self.command_tries,
                     id=cid, action=action, detail=f"take-off to {alt:g} m" + (f" ({why}, clipped)"
                                                                              if act == "clipped" else ""))
        else:  # pragma: no cover - validated before
            return
        self._cmd_op = op
        self._op_send(op)

    def _next_command(self):
        while self._cmd_op is None and self._cmd_queue:
            cid, msg = self._cmd_queue.popleft()
            self._start_command(cid, msg)

    def _take_command(self, cid: int, msg):
        if not isinstance(msg, dict) or msg.get("action") not in COMMAND_ACTIONS:
            act = msg.get("action") if isinstance(msg, dict) else None
            self._count("bad_input")
            self._status("command", False, f"not a command: action {act!r} not one of {COMMAND_ACTIONS}"
                         if isinstance(msg, dict) else f"command must be a dict, got {type(msg).__name__}",
                         id=cid, action=str(act), result="invalid", tries=0)
            return
        if msg["action"] in ("hold", "rtl", "land"):
            # Safety actions pre-empt whatever is pending or queued.
            if self._cmd_op is not None:
                op, self._cmd_op = self._cmd_op, None
                if op.tries > 0:
                    self._skip_ack = (op.cmd, self.clock.now() + self.command_timeout_s)
                self._status("command", False, f"superseded by {msg['action']}", id=op.id, action=op.action,
                             result="superseded", tries=op.tries)
            while self._cmd_queue:
                qid, qmsg = self._cmd_queue.popleft()
                self._status("command", False, f"superseded by {msg['action']}", id=qid,
                             action=qmsg["action"], result="superseded", tries=0)
        self._cmd_queue.append((cid, msg))
        self._next_command()

    # -- internals: targets ----------------------------------------------------------------------------------
    def _target_status(self, tid, result, d: FenceDecision, msg, ok, detail=None):
        tr = msg.get("reason") if isinstance(msg, dict) else None
        self._status("target", ok, d.reason if detail is None else detail, id=tid, result=result, lat=d.lat,
                     lon=d.lon, alt_m=d.alt_m,
                     heading_deg=math.nan if d.heading_deg is None else d.heading_deg,
                     speed_mps=math.nan if d.speed_mps is None else d.speed_mps,
                     target_reason=str(tr) if tr is not None else "")

    def _take_target(self, tid: int, msg):
        self._count("targets_in")
        d = self.fence.check_target(msg)
        if not d.ok:
            self._count("targets_refused")
            self._target_status(tid, "refused", d, msg, False)
            return
        if d.speed_mps is not None:
            self._speed_want = d.speed_mps
        if self._pending_target is not None:
            oid, od, omsg = self._pending_target
            self._count("targets_superseded")
            self._target_status(oid, "superseded", od, omsg, False, "superseded by a newer target before sending")
        self._pending_target = (tid, d, msg)
        if not self._link_up:
            self._count("targets_held")
            self._target_status(tid, "held", d, msg, True, "link down: held until the autopilot is back")
            return
        self._try_send_target()

    def _try_send_target(self):
        if self._pending_target is None or not self._link_up or self._tr is None:
            return
        want = self.fence.clamp_speed(self._speed_want)
        need = self._speed_dirty or self._speed_have != want
        if need and not (self._speed_failed_for == want and not self._speed_dirty):
            if self._speed_op is None:
                self._speed_op = _Op("speed", M.MAV_CMD_DO_CHANGE_SPEED, (1, want, -1, 0, 0, 0, 0),
                                     self.command_tries, value=want)
                self._op_send(self._speed_op)
            return  # the target follows the speed's answer
        tid, d, msg = self._pending_target
        self._pending_target = None
        mask = TYPE_MASK_POS if d.heading_deg is None else TYPE_MASK_POS_YAW
        yaw = 0.0
        if d.heading_deg is not None:
            yaw = math.radians(d.heading_deg)
            if yaw > math.pi:
                yaw -= 2 * math.pi
        tb = int(max(0.0, self.vehicle_clock.now()) * 1000) & 0xFFFFFFFF
        wire = self._mav.set_position_target_global_int_encode(
            tb, self._tsys, self._tcomp, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask, d.lat_e7, d.lon_e7, d.alt_m,
            0, 0, 0, 0, 0, 0, yaw, 0)
        try:
            written = self._wire_send(wire)
        except GeofenceViolation as exc:
            self._count("targets_blocked")
            self._target_status(tid, "blocked", d, msg, False, str(exc))
            return
        if not written:  # the link failed under us: keep it for when it is back
            if self._pending_target is None:
                self._pending_target = (tid, d, msg)
                self._count("targets_held")
                self._target_status(tid, "held", d, msg, True, "could not be written: held until the link is back")
            return
        self._count("targets_sent")
        if d.action == "clipped":
            self._count("targets_clipped")
        self._target_status(tid, "clipped" if d.action == "clipped" else "sent", d, msg, True)

    def _drain_inbox(self):
        if self._inbox_dropped != self._inbox_dropped_reported:
            self._status("error", False, f"{self._inbox_dropped - self._inbox_dropped_reported} messages dropped: "
                         f"more than {self._inbox_max} waiting", dropped=self._inbox_dropped)
            self._inbox_dropped_reported = self._inbox_dropped
        n = 0
        while self._inbox and n < 2000:
            kind, i, msg = self._inbox.popleft()
            n += 1
            if kind == "target":
                self._take_target(i, msg)
            else:
                self._take_command(i, msg)

    # -- the wire --------------------------------------------------------------------------------------------
    def _send_heartbeat(self):
        if self._tr is None:
            return
        hb = self._mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                        M.MAV_STATE_ACTIVE)
        self._tx_hb_t, self._tx_hb_mono = self.clock.now(), time.monotonic()
        self._wire_send(hb)

    def _check_wire(self, msg, buf: bytes):
        typ = msg.get_type()
        if typ not in WIRE_MESSAGES:
            raise GeofenceViolation(f"{typ} is not a message the bridge may send")
        if typ == "SET_POSITION_TARGET_GLOBAL_INT":
            # Decode the very bytes about to be written and check what the autopilot will read.
            try:
                back = self._verify.decode(bytearray(buf))
            except Exception as exc:
                raise GeofenceViolation(f"position target does not decode: {exc}") from exc
            if back.coordinate_frame != M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
                raise GeofenceViolation(f"position target in frame {back.coordinate_frame}")
            if back.type_mask & 7 or (back.type_mask & (IGNORE_VEL | IGNORE_ACC)) != IGNORE_VEL | IGNORE_ACC:
                raise GeofenceViolation(f"position target type_mask {back.type_mask:#x} is not position-only")
            if not self.fence.allows_wire(back.lat_int, back.lon_int, back.alt):
                raise GeofenceViolation(f"position target {back.lat_int / E7:.7f}, {back.lon_int / E7:.7f}, "
                                        f"{back.alt:.2f} m is outside the geofence")
        elif typ == "COMMAND_LONG":
            try:
                msg = self._verify.decode(bytearray(buf))
            except Exception as exc:
                raise GeofenceViolation(f"command does not decode: {exc}") from exc
            if msg.command not in WIRE_COMMANDS:
                raise GeofenceViolation(f"command {msg.command} is not one the bridge may send")
            if msg.command == M.MAV_CMD_NAV_TAKEOFF:
                a = float(msg.param7)
                if not (math.isfinite(a) and self.fence.alt_min_m <= a <= self.fence.alt_max_m):
                    raise GeofenceViolation(f"take-off altitude {a} outside the limits")
            if msg.command == M.MAV_CMD_DO_CHANGE_SPEED:
                v = float(msg.param2)
                if not (math.isfinite(v) and self.fence.speed_min_mps <= v <= self.fence.speed_cap_mps):
                    raise GeofenceViolation(f"speed {v} outside {self.fence.speed_min_mps}.."
                                            f"{self.fence.speed_cap_mps} m/s")

    def _wire_send(self, msg) -> bool:
        """The only path to the autopilot. Raises GeofenceViolation (and sends nothing) for anything not allowed;
        returns whether the bytes were handed to the transport."""
        if self._tr is None:
            return False
        buf = pack(self._mav, msg)
        try:
            self._check_wire(msg, buf)
        except GeofenceViolation as exc:
            self._count("fence_blocked")
            self._status("error", False, f"blocked before the wire: {exc}")
            raise
        try:
            if not self._tr.send(buf):
                self._count("tx_dropped")
                return False
        except TransportClosed as exc:
            self._transport_lost(str(exc))
            return False
        typ = msg.get_type()
        self._count("tx_messages")
        self._count(f"tx_{typ}")
        if self._log is not None and typ != "HEARTBEAT":
            rec = {"kind": "wire", "t": self.clock.now(), "type": typ}
            if typ == "SET_POSITION_TARGET_GLOBAL_INT":
                rec.update(lat=msg.lat_int / E7, lon=msg.lon_int / E7, alt_m=float(msg.alt), type_mask=msg.type_mask,
                           yaw=float(msg.yaw))
            else:
                rec.update(command=int(msg.command), params=[float(getattr(msg, f"param{i}")) for i in range(1, 8)])
            try:
                self._log.write(rec)
            except ValueError:
                pass
        return True

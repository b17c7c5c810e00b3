"""The autopilot bridge's link state machine: the transport, who the autopilot is, heartbeats, streams,
telemetry and readiness (no GNU Radio here). :class:`AutopilotLink` is one half of
:class:`~.autopilot.AutopilotBridge`; the command operations (arm, modes, take-off, targets, parameters, the
fence upload) are the other half, in :mod:`.autopilot_ops`.

Who the autopilot is: with ``target_system`` 0 (the default) the bridge locks onto the first heartbeat of an
autopilot (not a ground station, companion, gimbal, camera, ADS-B or tracker) on the link, whatever its system
id (ArduPilot's SITL ``-I3`` is system 4; a fleet numbers its vehicles); with ``target_system N`` only system N.
Every heartbeat heard is kept (:meth:`AutopilotLink.heard`), so that "no autopilot" can say what was there.

Readiness, as a ground station decides it before arming (see :meth:`AutopilotLink.readiness`): a GPS fix >= 3D;
EKF_STATUS_REPORT with EKF_POS_HORIZ_ABS and EKF_PRED_POS_HORIZ_ABS and without EKF_CONST_POS_MODE; SYS_STATUS
with MAV_SYS_STATUS_PREARM_CHECK healthy (when the autopilot reports that bit at all); and, when the bridge sets
up the autopilot's own fence and failsafe, that setup read back and verified. An autopilot that never sends
EKF_STATUS_REPORT (PX4, older emulators) is accepted without it ``ekf_wait_s`` after the streams were asked
for, and the ``ready`` status says so: the autopilot's own pre-arm checks still decide the arming.
"""
from __future__ import annotations

import collections
import math
import select
import threading
import time
import traceback

from .clock import Clock
from .geofence import E7, GeofenceViolation
from .mavlink_transport import TransportClosed, mavlink2, open_transport, pack, reset_parser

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

# What the bridge may put on the wire, and nothing else (each checked further in AutopilotLink._check_wire).
WIRE_MESSAGES = ("HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_GLOBAL_INT", "PARAM_SET", "PARAM_REQUEST_READ",
                 "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_ACK")
WIRE_COMMANDS = (M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF,
                 M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_SET_MESSAGE_INTERVAL)

# Readiness bits (ArduPilot's EKF_STATUS_REPORT flags and SYS_STATUS sensor bits).
EKF_NEED = M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_ABS
EKF_BAD = M.EKF_CONST_POS_MODE
PREARM_BIT = M.MAV_SYS_STATUS_PREARM_CHECK
GEOFENCE_BIT = M.MAV_SYS_STATUS_GEOFENCE
NOT_AUTOPILOTS = (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GIMBAL, M.MAV_TYPE_ADSB,
                  M.MAV_TYPE_CAMERA, M.MAV_TYPE_ANTENNA_TRACKER)

# Status dicts: every one has t (mission clock), event, ok, detail; plus per event:
STATUS_EVENTS = {
    "link": "up (bool), target_system; the autopilot's heartbeat appeared, came back or stopped; while waiting, "
            "heard: what else was on the link",
    "command": "id, action, result (accepted|observed|denied|failed|unsupported|temporarily_rejected|timeout|"
               "link_down|superseded|invalid|refused|merged|not_ready), tries",
    "target": "id, result (sent|clipped|held|refused|superseded|blocked|invalid|not_taken), lat, lon, alt_m, "
              "heading_deg, speed_mps, target_reason; not_taken: the autopilot did not take a target it was sent",
    "ready": "ready (bool), reasons: the vehicle became ready to arm (GPS, EKF, pre-arm checks, the safety setup) "
             "or stopped being so",
    "arm": "tries, retry_s, texts: the autopilot refused to arm; the bridge retries after a back-off",
    "safety": "state (setting|verified|failed|unsupported), params, fence: the autopilot's own fence and GCS "
              "failsafe, set up and read back before take-off",
    "fence": "breach_status, breach_count, breach_type: the autopilot's fence was breached or cleared",
    "gcs": "sysid, compid: another ground station on the link whose heartbeats ArduPilot's GCS failsafe counts",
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
                       attitude=None, battery_pct: float = math.nan, ready: bool | None = None) -> dict:
    """A ``telemetry`` dict (DESIGN.md keys and a few more) from a GLOBAL_POSITION_INT message and what the
    other streams said last (HEARTBEAT: armed, mode; GPS_RAW_INT: fix, satellites; ATTITUDE: (roll, pitch,
    yaw) in radians; SYS_STATUS: battery; ``ready``: the bridge's readiness, left out when None). Positions are
    NaN while the autopilot reports 0, 0."""
    have_pos = not (m.lat == 0 and m.lon == 0)
    if m.hdg != 65535:
        heading = m.hdg / 100.0
    elif attitude is not None:
        heading = math.degrees(attitude[2]) % 360.0
    else:
        heading = math.nan
    tel = {"t": now,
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
    if ready is not None:
        tel["ready"] = bool(ready)
    return tel


class _Op:
    """One COMMAND_LONG in flight: sent, waiting for its ACK (or an observed state), retried on silence (an
    arm may first wait for readiness, ``wait_since``)."""

    __slots__ = ("kind", "id", "action", "cmd", "params", "tries", "max_tries", "sent_t", "sent_mono", "observe",
                 "retry_at", "value", "detail", "wait_since")

    def __init__(self, kind, cmd, params, max_tries, *, id=None, action=None, observe=None, value=None,
                 detail=""):
        self.kind, self.cmd, self.params, self.max_tries = kind, cmd, params, max_tries
        self.id, self.action, self.observe, self.value, self.detail = id, action, observe, value, detail
        self.tries = 0
        self.sent_t = self.sent_mono = None
        self.retry_at = None
        self.wait_since = None  # an arm waiting for readiness: not sent yet


class AutopilotLink:
    """The link half of :class:`~.autopilot.AutopilotBridge` (a mixin: the bridge's ``__init__`` sets the
    configuration, :meth:`_reset_link` the state). It calls the operations half through ``_tick_ops``,
    ``_on_link_up_ops``, ``_ops_handlers`` and ``_check_observed``."""

    # -- state -----------------------------------------------------------------------------------------------
    def _reset_link(self):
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
        self._wait_reported = None  # the heard-summary last reported while waiting for the autopilot
        self._wait_report_t = None
        self._started_t = None
        self._started_mono = None
        self._tx_hb_t = self._tx_hb_mono = None
        self._mode = None
        self._armed = False
        self._system_status = None
        self._autopilot_type = None
        self._heard = {}          # (sysid, compid) -> {"type", "autopilot", "n", "t"}: every heartbeat heard
        self._other_gcs = set()   # ground stations with our system id (ArduPilot's GCS failsafe counts them)
        self._gps_fix = 0
        self._gps_sats = 0
        self._gps_reported_ok = None
        self._att = None
        self._battery_pct = math.nan
        self._voltage = math.nan
        self._last_tel = None
        self._last_pos_t = None
        self._stream_queue = collections.deque()
        self._stream_op = None
        self._streams_requested_t = None
        self._stream_refused = set()
        # readiness
        self._ekf_flags = None
        self._sensors = None      # (present, enabled, health) of SYS_STATUS
        self._ready = None
        self._ready_reasons = ()
        self._fence_status = None
        self._echo_seen = False   # the autopilot echoes guided targets as POSITION_TARGET_GLOBAL_INT
        self._last_echo = None

    # -- what is on the link ---------------------------------------------------------------------------------
    def heard(self) -> list:
        """Every system/component whose HEARTBEAT the bridge has seen: dicts sysid, compid, type (MAV_TYPE name),
        autopilot (MAV_AUTOPILOT name), heartbeats, autopilot_like (whether the bridge would lock onto it)."""
        with self._lock:
            items = sorted(self._heard.items())
        out = []
        for (sy, co), h in items:
            out.append({"sysid": sy, "compid": co, "type": _enum_name("MAV_TYPE", h["type"]),
                        "autopilot": _enum_name("MAV_AUTOPILOT", h["autopilot"]), "heartbeats": h["n"],
                        "autopilot_like": _is_autopilot(h["type"], h["autopilot"])})
        return out

    def heard_summary(self) -> str:
        """What was heard, in one line ("nothing" when no heartbeat came at all)."""
        h = self.heard()
        if not h:
            return "no heartbeat at all"
        return "heard " + ", ".join(f"{d['sysid']}:{d['compid']} {d['type'].replace('MAV_TYPE_', '')}/"
                                    f"{d['autopilot'].replace('MAV_AUTOPILOT_', '')}" for d in h)

    def readiness(self) -> tuple[bool, list]:
        """(ready, reasons not ready): see the module docstring."""
        why = []
        if not self._link_up:
            return False, ["link down"]
        if self._gps_fix < M.GPS_FIX_TYPE_3D_FIX:
            why.append(f"GPS fix {self._gps_fix} (< 3D)")
        if self._ekf_flags is None:
            since = self._streams_requested_t
            if since is None or self.clock.now() - since < self.ekf_wait_s:
                why.append("no EKF_STATUS_REPORT yet")
        else:
            f = self._ekf_flags
            if f & EKF_NEED != EKF_NEED:
                why.append(f"EKF has no absolute horizontal position (flags {f:#06x})")
            if f & EKF_BAD:
                why.append(f"EKF in constant-position mode (flags {f:#06x})")
        if self._sensors is None:
            why.append("no SYS_STATUS yet")
        else:
            present, _enabled, health = self._sensors
            if present & PREARM_BIT and not health & PREARM_BIT:
                why.append("pre-arm checks failing")
        why += self._safety_not_ready()
        return not why, why

    def _update_ready(self):
        ok, why = self.readiness()
        if ok != self._ready or (not ok and tuple(why) != self._ready_reasons and self._ready is not None
                                 and self._link_up):
            first = self._ready is None
            self._ready, self._ready_reasons = ok, tuple(why)
            if ok:
                notes = []
                if self._ekf_flags is None:
                    notes.append(f"no EKF_STATUS_REPORT within {self.ekf_wait_s:g} s: accepted without it")
                if self._sensors is not None and not self._sensors[0] & PREARM_BIT:
                    notes.append("the autopilot reports no pre-arm bit: accepted without it")
                self._status("ready", True, "ready to arm" + (f" ({'; '.join(notes)})" if notes else ""),
                             ready=True, reasons="")
            elif not first or self._link_up:
                self._status("ready", False, "not ready: " + "; ".join(why), ready=False, reasons="; ".join(why))

    @property
    def ready(self) -> bool:
        return bool(self._ready)

    # -- small helpers ---------------------------------------------------------------------------------------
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
        return _is_autopilot(m.type, m.autopilot)

    def _hear(self, m, src):
        with self._lock:
            h = self._heard.get(src)
            if h is None:
                h = self._heard[src] = {"type": int(m.type), "autopilot": int(m.autopilot), "n": 0}
            h["n"] += 1
            h["type"], h["autopilot"] = int(m.type), int(m.autopilot)
        if (m.type == M.MAV_TYPE_GCS and src[0] == self.source_system and src not in self._other_gcs
                and src != (self.source_system, self.source_component)):
            self._other_gcs.add(src)
            self._status("gcs", True, f"another ground station {src[0]}:{src[1]} is on the link with our system "
                         f"id: ArduPilot's GCS failsafe counts its heartbeats as ours (SYSID_MYGCS), so it will "
                         "not return if only this process stops", sysid=src[0], compid=src[1])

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
        if typ == "HEARTBEAT":
            self._hear(m, src)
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
        h = self._HANDLERS.get(typ) or self._OPS_HANDLERS.get(typ)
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
        self._system_status = int(m.system_status)
        if not self._link_up:
            self._set_link_up()
        if changed:
            self._status("mode", True, f"{MODE_NAMES.get(prev_mode, prev_mode)} -> {self.mode}"
                         f"{', armed' if armed else ', disarmed'}", mode=self.mode, armed=armed,
                         system_status=self._system_status)
            if armed:
                self._on_armed()
        self._check_observed()

    def _vehicle_time(self, tb: float):
        """Feed the vehicle clock; when the bridge runs on it and it jumps (its first time stamp: 0 -> the
        autopilot's time since boot; a reboot), move the link's timers with it, so that the jump does not read
        as a silence of the heartbeat."""
        vc = self.vehicle_clock
        if self.clock is not vc:
            vc.update(tb)
            return
        before, boots, synced = vc.now(), vc.reboots, vc.synced
        vc.update(tb)
        if synced and boots == vc.reboots:
            return
        shift = vc.now() - before
        for name in ("_last_hb_t", "_streams_requested_t", "_tx_hb_t", "_started_t", "_down_since"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, v + shift)

    def _on_global_position_int(self, m):
        now = self.clock.now()
        tb = m.time_boot_ms / 1000.0
        self._vehicle_time(tb)
        if self.clock is self.vehicle_clock:
            now = self.clock.now()
        self._last_pos_t = now
        tel = position_telemetry(m, now, armed=self._armed, mode=self.mode, gps_fix=self._gps_fix,
                                 satellites=self._gps_sats, attitude=self._att, battery_pct=self._battery_pct,
                                 ready=bool(self._ready))
        self._last_tel = tel
        self._count("telemetry")
        self._check_target_taken(tel)
        cb = self.on_telemetry
        if cb is not None:
            try:
                cb(tel)
            except Exception:
                self._count("callback_errors")

    def _on_attitude(self, m):
        self._vehicle_time(m.time_boot_ms / 1000.0)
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
        self._update_ready()

    def _on_sys_status(self, m):
        self._battery_pct = float(m.battery_remaining) if m.battery_remaining >= 0 else math.nan
        self._voltage = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else math.nan
        self._sensors = (int(m.onboard_control_sensors_present), int(m.onboard_control_sensors_enabled),
                         int(m.onboard_control_sensors_health))
        self._update_ready()

    def _on_ekf_status_report(self, m):
        self._ekf_flags = int(m.flags)
        self._update_ready()

    def _on_fence_status(self, m):
        st = (int(m.breach_status), int(m.breach_count), int(m.breach_type))
        prev = self._fence_status
        self._fence_status = st
        if prev is None and not st[0]:
            return
        if prev is None or st[0] != prev[0] or st[1] != prev[1]:
            self._status("fence", not st[0], ("the autopilot's fence is breached" if st[0] else
                                              "the autopilot's fence breach cleared") +
                         f" (breach count {st[1]}, type {_enum_name('FENCE_BREACH', st[2])})",
                         breach_status=st[0], breach_count=st[1], breach_type=st[2])

    def _on_position_target_global_int(self, m):
        self._echo_seen = True
        self._last_echo = (int(m.lat_int), int(m.lon_int), float(m.alt))
        self._check_target_echo()

    def _on_system_time(self, m):
        tb = m.time_boot_ms / 1000.0
        self._vehicle_time(tb)
        if m.time_unix_usec > 0:
            self.vehicle_clock.unix_offset = m.time_unix_usec / 1e6 - tb

    def _on_statustext(self, m):
        text = m.text.decode("utf-8", "replace") if isinstance(m.text, (bytes, bytearray)) else str(m.text)
        text = text.rstrip("\x00")
        self._note_text(text)
        self._status("statustext", m.severity > M.MAV_SEVERITY_WARNING, text, severity=int(m.severity), text=text)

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
                 "SYSTEM_TIME": _on_system_time, "STATUSTEXT": _on_statustext, "COMMAND_ACK": _on_command_ack,
                 "EKF_STATUS_REPORT": _on_ekf_status_report, "FENCE_STATUS": _on_fence_status,
                 "POSITION_TARGET_GLOBAL_INT": _on_position_target_global_int}
    _OPS_HANDLERS = {}  # the operations half adds its own (PARAM_VALUE, MISSION_*)

    def _for_us(self, m) -> bool:
        """Whether a targeted message (MISSION_*) is addressed to us (or to everyone)."""
        ts, tc = getattr(m, "target_system", 0), getattr(m, "target_component", 0)
        return ts in (0, self.source_system) and (ts == 0 or tc in (0, self.source_component))

    # -- internals: link -------------------------------------------------------------------------------------
    def _set_link_up(self):
        now = self.clock.now()
        was = self._ever_up
        self._link_up = True
        self._ever_up = True
        self._wait_reported = None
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
        self._on_link_up_ops()

    def _set_link_down(self, why: str, **kw):
        self._link_up = False
        self._down_since = self._last_hb_t if self._last_hb_t is not None else self.clock.now()
        self._count("link_losses")
        self._status("link", False, why, up=False, target_system=self._tsys, **kw)
        self._update_ready()

    # (message id, interval in us; None: the telemetry rate)
    STREAMS = ((M.MAVLINK_MSG_ID_HEARTBEAT, 1_000_000), (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, None),
               (M.MAVLINK_MSG_ID_ATTITUDE, None), (M.MAVLINK_MSG_ID_GPS_RAW_INT, None),
               (M.MAVLINK_MSG_ID_SYS_STATUS, None), (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1_000_000),
               (M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 500_000), (M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, 500_000),
               (M.MAVLINK_MSG_ID_FENCE_STATUS, 1_000_000))

    def _request_streams(self):
        iv_tel = int(round(1e6 / self.telemetry_hz))
        self._stream_queue.clear()
        self._stream_op = None
        for msgid, iv in self.STREAMS:
            self._stream_queue.append((msgid, iv_tel if iv is None else iv))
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
        elif not self._ever_up and self._started_t is not None:
            waited = mono - self._started_mono
            due = ((now - self._started_t >= self.heartbeat_timeout_s and waited >= mw)
                   or (self.clock is self.vehicle_clock and waited >= self.heartbeat_timeout_s))
            summary = self.heard_summary()
            # said once, and again (at most every 5 s) when what is heard changes
            if due and summary != self._wait_reported and (self._wait_report_t is None
                                                            or mono - self._wait_report_t >= 5.0):
                self._wait_reported, self._wait_report_t = summary, mono
                want = f"autopilot {self._tsys}" if self._tsys else "an autopilot"
                self._status("link", False, f"no heartbeat from {want} on {self.spec} after "
                             f"{now - self._started_t:.1f} s (still waiting; {summary})", up=False,
                             target_system=self._tsys, heard=summary)
        # position stream watchdog: ask again if GLOBAL_POSITION_INT does not come
        if self._link_up and self._streams_requested_t is not None:
            quiet = max(3.0, 5.0 / self.telemetry_hz)
            last = self._last_pos_t if self._last_pos_t is not None else self._streams_requested_t
            if (now - max(last, self._streams_requested_t) >= quiet and self._stream_op is None
                    and not self._stream_queue):
                self._count("stream_rerequests")
                self._request_streams()
        if self._link_up and not self._ready:
            self._update_ready()  # the EKF wait runs out with time, not with a message
        self._tick_ops(now, mono, mw)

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
        if typ == "HEARTBEAT":
            return
        # Decode the very bytes about to be written and check what the autopilot will read.
        try:
            back = self._verify.decode(bytearray(buf))
        except Exception as exc:
            raise GeofenceViolation(f"{typ} does not decode: {exc}") from exc
        if typ == "SET_POSITION_TARGET_GLOBAL_INT":
            if back.coordinate_frame != M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
                raise GeofenceViolation(f"position target in frame {back.coordinate_frame}")
            if back.type_mask & 7 or (back.type_mask & (IGNORE_VEL | IGNORE_ACC)) != IGNORE_VEL | IGNORE_ACC:
                raise GeofenceViolation(f"position target type_mask {back.type_mask:#x} is not position-only")
            if not self.fence.allows_wire(back.lat_int, back.lon_int, back.alt):
                raise GeofenceViolation(f"position target {back.lat_int / E7:.7f}, {back.lon_int / E7:.7f}, "
                                        f"{back.alt:.2f} m is outside the geofence")
        elif typ == "COMMAND_LONG":
            if back.command not in WIRE_COMMANDS:
                raise GeofenceViolation(f"command {back.command} is not one the bridge may send")
            if back.command == M.MAV_CMD_NAV_TAKEOFF:
                a = float(back.param7)
                if not (math.isfinite(a) and self.fence.alt_min_m <= a <= self.fence.alt_max_m):
                    raise GeofenceViolation(f"take-off altitude {a} outside the limits")
            if back.command == M.MAV_CMD_DO_CHANGE_SPEED:
                v = float(back.param2)
                if not (math.isfinite(v) and self.fence.speed_min_mps <= v <= self.fence.speed_cap_mps):
                    raise GeofenceViolation(f"speed {v} outside {self.fence.speed_min_mps}.."
                                            f"{self.fence.speed_cap_mps} m/s")
        elif typ in ("PARAM_SET", "PARAM_REQUEST_READ"):
            name = back.param_id if isinstance(back.param_id, str) else back.param_id.decode("ascii", "replace")
            name = name.rstrip("\x00")
            if typ == "PARAM_SET":
                why = self._param_not_allowed(name, float(back.param_value))
                if why:
                    raise GeofenceViolation(f"PARAM_SET {name}={back.param_value:g}: {why}")
            elif name not in self.SAFETY_PARAM_NAMES:
                raise GeofenceViolation(f"PARAM_REQUEST_READ of {name}, not a safety parameter")
        else:  # the mission protocol: only the fence, only the drone box's own vertices
            if getattr(back, "mission_type", 0) != M.MAV_MISSION_TYPE_FENCE:
                raise GeofenceViolation(f"{typ} for mission type {getattr(back, 'mission_type', 0)}: the bridge "
                                        "only uploads the fence")
            if typ == "MISSION_ITEM_INT" and (back.command != M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION or
                                              (back.x, back.y) not in self._fence_vertices_e7()):
                raise GeofenceViolation(f"fence item {back.seq} ({back.command}, {back.x}, {back.y}) is not a "
                                        "vertex of the drone box's inclusion polygon")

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
            elif typ == "COMMAND_LONG":
                rec.update(command=int(msg.command), params=[float(getattr(msg, f"param{i}")) for i in range(1, 8)])
            else:
                rec.update({k: (v.decode("ascii", "replace").rstrip("\x00") if isinstance(v, bytes) else v)
                            for k, v in msg.to_dict().items() if k != "mavpackettype"})
            try:
                self._log.write(rec)
            except ValueError:
                pass
        return True


def _is_autopilot(mav_type: int, autopilot: int) -> bool:
    return autopilot != M.MAV_AUTOPILOT_INVALID and mav_type not in NOT_AUTOPILOTS


def _enum_name(enum: str, value: int) -> str:
    e = M.enums.get(enum, {}).get(value)
    return e.name if e is not None else f"{enum}_{value}"

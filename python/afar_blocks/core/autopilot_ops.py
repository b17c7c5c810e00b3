"""The autopilot bridge's command operations: arm, modes, take-off, targets, speed, and the autopilot's own
fence and GCS failsafe (parameters and the fence upload), each sent and followed until answered (no GNU Radio
here). :class:`CommandOps` is one half of :class:`~.autopilot.AutopilotBridge`; the link state machine is the
other half, in :mod:`.autopilot_link`.

Arming, as a ground station does it: an ``arm`` command waits until the vehicle is ready (see
:meth:`~.autopilot_link.AutopilotLink.readiness`; at most ``ready_timeout_s``, then "not_ready"), is sent once,
and a refusal (MAV_RESULT_FAILED or TEMPORARILY_REJECTED, as ArduPilot answers a failed pre-arm check) is
retried after a back-off that doubles (``arm_backoff_s``, 2 s, 4 s, ... capped at 30 s) up to ``arm_tries``
times; the ``PreArm:``/``Arm:`` STATUSTEXTs that came with each refusal are reported in the ``arm`` status and
in the command's outcome. Another ``arm`` while one is under way joins it ("merged") instead of sending again.

The second safety layer (``vehicle_safety`` "try" or "require"; "off" leaves the autopilot's parameters alone):
before take-off the bridge sets what a careful operator sets, each PARAM_SET read back from its PARAM_VALUE --

- ``FENCE_TYPE`` 5 (maximum altitude + polygon; not the circle, whose stock 150-m radius about home would cut the
  drone box), ``FENCE_ALT_MAX`` at the altitude limit, ``FENCE_ACTION`` 1 (RTL);
- the drone box uploaded as an inclusion polygon with the mission protocol (MAV_MISSION_TYPE_FENCE; ArduPilot
  asks for each vertex with MISSION_REQUEST, others with MISSION_REQUEST_INT: both are answered), downloaded
  again and compared vertex by vertex, then ``FENCE_ENABLE`` 1;
- the GCS failsafe: ``SYSID_MYGCS`` = our own system id, ``FS_GCS_TIMEOUT`` (5 s), ``FS_GCS_ENABLE`` 1 (RTL), so
  that ArduPilot returns by itself if this process dies or the link drops. ArduPilot counts heartbeats from
  system SYSID_MYGCS (any component) as its ground station's. Our default id is 255 (ArduPilot's default
  SYSID_MYGCS, what AERPAW and SITL expect), so setting it changes nothing on a stock vehicle; but another ground
  station at 255 on the same link then keeps the failsafe quiet while it is alive (the ``gcs`` status says so
  when one is heard). To make the failsafe watch this process alone, give the bridge its own id
  (``source_system``, e.g. 254): it then sets SYSID_MYGCS to that id. The other ground station keeps commanding
  the vehicle (ArduPilot takes commands from any system) but no longer counts as "the" GCS for the failsafe.

Anything read back that differs fails the setup ("failed": no arming, take-off refused), in both modes; an
autopilot that answers no parameter at all is "unsupported": "try" then flies on the bridge's own geofence
alone (said in the ``safety`` status), "require" refuses. The bridge's own geofence stays the last gate before
the wire whatever the autopilot does.

A target the autopilot does not take: ArduCopter with its fence on silently drops a GUIDED target outside the
polygon (no ACK, no text, no motion). After each target the bridge waits ``target_echo_s`` for the autopilot's
POSITION_TARGET_GLOBAL_INT echo of it (or, from an autopilot that never echoes, for the vehicle to move toward
it) and otherwise reports the target "not_taken".
"""
from __future__ import annotations

import collections
import math
import time

from .autopilot_link import (COPTER_MODES, HOLD_MODES, MODE_NAMES, RESULT_NAMES, TYPE_MASK_POS, TYPE_MASK_POS_YAW,
                             M, _enum_name, _Op)
from .geofence import E7, FenceDecision, GeofenceViolation
from .geodesy import distance_m
from .messages import COMMAND_ACTIONS

SAFETY_MODES = ("off", "try", "require")
FENCE_TYPE_ALT_POLYGON = 1 | 4   # AC_Fence: 1 max altitude, 2 circle, 4 polygon, 8 min altitude
FENCE_ACTION_RTL = 1
FS_GCS_RTL = 1
ARM_TEXT_GRACE_S = 0.5          # the texts follow the refusal's COMMAND_ACK (afar-sim-mission: within 1 ms)
ECHO_TOL_E7 = 50                 # 0.5 m: ArduPilot echoes the target through its own Location (cm) type
_PT = {"INT8": M.MAV_PARAM_TYPE_INT8, "INT16": M.MAV_PARAM_TYPE_INT16, "REAL32": M.MAV_PARAM_TYPE_REAL32}


class CommandOps:
    """The operations half of :class:`~.autopilot.AutopilotBridge` (a mixin; state in :meth:`_reset_ops`)."""

    SAFETY_PARAM_NAMES = ("FENCE_TYPE", "FENCE_ALT_MAX", "FENCE_ACTION", "FENCE_ENABLE", "SYSID_MYGCS",
                          "FS_GCS_TIMEOUT", "FS_GCS_ENABLE")

    def _reset_ops(self):
        self._cmd_op = None
        self._cmd_queue = collections.deque()
        self._speed_op = None
        self._speed_have = None
        self._speed_want = self.fence.speed_cap_mps
        self._speed_dirty = True
        self._speed_failed_for = None
        self._pending_target = None  # (id, FenceDecision, msg)
        self._skip_ack = None  # (command id, clock deadline): the ACK of a superseded command still to come
        self._arm_denials = 0
        self._arm_not_before = -math.inf
        self._arm_texts = collections.deque(maxlen=8)
        self._arm_report = None  # (op, result name, back-off, final, when): a refusal waiting for its texts
        self._await_echo = None  # the target sent last, until the autopilot shows it took it
        self._safety = {"state": "off" if self.vehicle_safety == "off" else "pending", "detail": "",
                        "steps": [], "step": None, "params": {}, "fence": None}

    # -- hooks from the link ---------------------------------------------------------------------------------
    def _on_link_up_ops(self):
        self._try_send_target()
        if self._safety["state"] in ("pending", "setting"):
            self._safety_start()

    def _on_armed(self):
        self._arm_denials = 0
        self._arm_not_before = -math.inf

    def _note_text(self, text: str):
        if text.startswith(("PreArm:", "Arm:")):
            self._arm_texts.append(text)

    def _report_arm_refusal(self, now):
        op, name, backoff, final, due = self._arm_report
        if now < due and op.retry_at is not None and now < op.retry_at:
            return
        self._arm_report = None
        texts = "; ".join(self._arm_texts) or "no reason given"
        if final:
            if self._cmd_op is op:
                self._op_finish(op, name, f"the autopilot refused to arm: {texts}")
        else:
            self._status("arm", False, f"the autopilot refused to arm ({name}): {texts}; retry in {backoff:g} s",
                         tries=op.tries, retry_s=backoff, texts=texts, result=name)

    def _tick_ops(self, now, mono, mw):
        if self._arm_report is not None:
            self._report_arm_refusal(now)
        op = self._cmd_op
        if op is not None and op.wait_since is not None:
            ready, why = self.readiness()
            if ready and now >= self._arm_not_before:
                op.wait_since = None
                self._arm_texts.clear()
                self._op_send(op)
            elif now - op.wait_since >= self.ready_timeout_s:
                self._op_finish(op, "not_ready", "not ready to arm after "
                                f"{now - op.wait_since:.0f} s: " + "; ".join(why or ["back-off"]))
        for op in (self._cmd_op, self._speed_op, self._stream_op):
            if op is None or op.wait_since is not None:
                continue
            if op.retry_at is not None:
                if now >= op.retry_at:
                    op.retry_at = None
                    if op.cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
                        self._arm_texts.clear()
                    self._op_send(op)
            elif op.sent_t is not None and now - op.sent_t >= self.command_timeout_s and \
                    mono - op.sent_mono >= max(mw, 0.0):
                if op.tries < op.max_tries:
                    self._count("command_retries")
                    self._op_send(op)
                else:
                    self._op_finish(op, "timeout", f"no answer after {op.tries} tries")
        self._safety_tick(now, mono, mw)
        self._target_taken_tick(now)

    # -- commands --------------------------------------------------------------------------------------------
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
        is_arm = op.kind == "command" and op.action == "arm"
        if result == M.MAV_RESULT_ACCEPTED:
            self._op_finish(op, "accepted", "")
        elif result == M.MAV_RESULT_IN_PROGRESS:
            op.sent_t, op.sent_mono = self.clock.now(), time.monotonic()  # keep waiting
        elif is_arm and result in (M.MAV_RESULT_FAILED, M.MAV_RESULT_TEMPORARILY_REJECTED):
            self._arm_denials += 1
            backoff = min(self.arm_backoff_s * 2 ** (self._arm_denials - 1), 30.0)
            self._arm_not_before = self.clock.now() + backoff
            final = op.tries >= self.arm_tries
            op.retry_at = math.inf if final else self._arm_not_before
            # ArduPilot sends its "Arm: ..." texts just after the ACK: report them a moment later
            self._arm_report = (op, RESULT_NAMES.get(result, f"result_{result}"), backoff, final,
                                self.clock.now() + ARM_TEXT_GRACE_S)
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
                     self.arm_tries if want else self.command_tries, id=cid, action=action,
                     observe=lambda w=want: self._armed == w)
            if want and not self._armed:
                ready, _ = self.readiness()
                if not ready or self.clock.now() < self._arm_not_before:
                    op.wait_since = self.clock.now()  # sent by _tick_ops once ready
                    self._cmd_op = op
                    return
        elif action == "takeoff":
            ok, alt, act, why = self.fence.check_altitude(msg.get("alt_m"))
            blocked = self._safety_not_ready()
            if not ok or blocked:
                self._count("commands_failed")
                self._status("command", False, f"take-off {why}" if not ok else
                             "take-off refused: " + "; ".join(blocked), id=cid, action=action, result="refused",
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
        cur = self._cmd_op
        if (msg["action"] == "arm" and cur is not None and cur.action == "arm" and not self._cmd_queue):
            # one arming at a time: a repeated "arm" (the mission asks again every few seconds) joins it
            self._status("command", True, f"arming already under way (command {cur.id})", id=cid, action="arm",
                         result="merged", tries=0)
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

    # -- targets ---------------------------------------------------------------------------------------------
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
        tel = self._last_tel
        here = (tel["lat"], tel["lon"]) if tel is not None and math.isfinite(tel.get("lat", math.nan)) else None
        d0 = float(distance_m(here[0], here[1], d.lat, d.lon)) if here else math.nan
        self._await_echo = {"id": tid, "d": d, "msg": msg, "t": self.clock.now(), "d0": d0, "best": d0}

    def _check_target_echo(self):
        w = self._await_echo
        if w is None or self._last_echo is None:
            return
        la, lo, _alt = self._last_echo
        if abs(la - w["d"].lat_e7) <= ECHO_TOL_E7 and abs(lo - w["d"].lon_e7) <= ECHO_TOL_E7:
            self._await_echo = None
            self._count("targets_taken")

    def _check_target_taken(self, tel):
        w = self._await_echo
        if w is None or not math.isfinite(tel.get("lat", math.nan)):
            return
        dist = float(distance_m(tel["lat"], tel["lon"], w["d"].lat, w["d"].lon))
        if not math.isfinite(w["d0"]):
            w["d0"] = w["best"] = dist
        w["best"] = min(w["best"], dist)
        # without echoes, a vehicle that has closed in by 2 m (or is there) has taken it
        if not self._echo_seen and (w["d0"] - w["best"] >= 2.0 or dist <= 3.0):
            self._await_echo = None
            self._count("targets_taken")

    def _target_taken_tick(self, now):
        w = self._await_echo
        if w is None or now - w["t"] < self.target_echo_s:
            return
        self._await_echo = None
        if not self._link_up:
            return
        if self.mode != "GUIDED":
            why = f"the vehicle is in {self.mode}, not GUIDED: ArduCopter drops guided targets then"
        elif self._echo_seen:
            why = (f"no POSITION_TARGET_GLOBAL_INT echo of it within {self.target_echo_s:g} s and the vehicle does "
                   "not go: outside the autopilot's own fence? (ArduCopter refuses such a target silently)")
        else:
            why = (f"the vehicle did not move toward it within {self.target_echo_s:g} s (closed in "
                   f"{w['d0'] - w['best']:.1f} m): outside the autopilot's own fence?")
        self._count("targets_not_taken")
        self._target_status(w["id"], "not_taken", w["d"], w["msg"], False, f"the autopilot did not take the target: "
                            f"{why}")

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

    # -- the second layer: the autopilot's own fence and GCS failsafe ----------------------------------------
    def _safety_params(self) -> list:
        return [("FENCE_TYPE", float(FENCE_TYPE_ALT_POLYGON), "INT8"),
                ("FENCE_ALT_MAX", float(self.fence.alt_max_m), "REAL32"),
                ("FENCE_ACTION", float(FENCE_ACTION_RTL), "INT8"),
                ("SYSID_MYGCS", float(self.source_system), "INT16"),
                ("FS_GCS_TIMEOUT", float(self.gcs_failsafe_s), "REAL32"),
                ("FS_GCS_ENABLE", float(FS_GCS_RTL), "INT8")]

    def _fence_vertices_e7(self) -> list:
        """The drone box's corners (the bridge's own fence box, not less the margin) as int32 degrees x 1e7,
        in order round the polygon."""
        b = self.fence.box
        return [(round(b.lat_min * E7), round(b.lon_min * E7)), (round(b.lat_max * E7), round(b.lon_min * E7)),
                (round(b.lat_max * E7), round(b.lon_max * E7)), (round(b.lat_min * E7), round(b.lon_max * E7))]

    def _param_not_allowed(self, name: str, value: float) -> str:
        """Why a PARAM_SET may not reach the autopilot ('' when it may): only the safety parameters, only values
        that keep or tighten the safety (the fence enabled, RTL, the altitude limit at most ours)."""
        if name not in self.SAFETY_PARAM_NAMES:
            return "not a safety parameter"
        ok = {"FENCE_TYPE": int(value) == value and int(value) & FENCE_TYPE_ALT_POLYGON == FENCE_TYPE_ALT_POLYGON,
              "FENCE_ALT_MAX": self.fence.alt_min_m <= value <= self.fence.alt_max_m,
              "FENCE_ACTION": value == FENCE_ACTION_RTL, "FENCE_ENABLE": value == 1,
              "SYSID_MYGCS": value == self.source_system, "FS_GCS_TIMEOUT": 1.0 <= value <= 30.0,
              "FS_GCS_ENABLE": value == FS_GCS_RTL}[name]
        return "" if ok else "a value that would loosen the autopilot's safety"

    def _safety_not_ready(self) -> list:
        s = self._safety
        if s["state"] in ("off", "verified") or (s["state"] == "unsupported" and self.vehicle_safety == "try"):
            return []
        return [f"the autopilot's fence/failsafe setup {s['state']}" + (f": {s['detail']}" if s["detail"] else "")]

    def _safety_start(self):
        s = self._safety
        steps = [("param",) + p for p in self._safety_params()]
        steps += [("upload",), ("download",), ("param", "FENCE_ENABLE", 1.0, "INT8")]
        s.update(state="setting", detail="", steps=steps, params={}, fence=None, step=None, answered=False)
        self._status("safety", True, f"setting up the autopilot's fence and GCS failsafe ({len(steps)} steps)",
                     state="setting")
        self._safety_next()

    def _safety_next(self):
        s = self._safety
        if not s["steps"]:
            s["state"], s["step"] = "verified", None
            p = s["params"]
            s["detail"] = (f"fence polygon of {len(self._fence_vertices_e7())} vertices uploaded and read back, "
                           f"FENCE_TYPE {p.get('FENCE_TYPE', 0):g}, FENCE_ALT_MAX {p.get('FENCE_ALT_MAX', 0):g} m, "
                           f"FENCE_ACTION {p.get('FENCE_ACTION', 0):g} (RTL), FENCE_ENABLE {p.get('FENCE_ENABLE', 0):g}; "
                           f"GCS failsafe FS_GCS_ENABLE {p.get('FS_GCS_ENABLE', 0):g} (RTL) after "
                           f"{p.get('FS_GCS_TIMEOUT', 0):g} s without heartbeats from system "
                           f"{p.get('SYSID_MYGCS', 0):g}")
            self._status("safety", True, "verified: " + s["detail"], state="verified", params=str(p))
            self._update_ready()
            return
        st = s["steps"].pop(0)
        s["step"] = {"kind": st[0], "args": st[1:], "tries": 0, "sent_t": None, "sent_mono": None, "seq": 0,
                     "count": None, "items": []}
        self._safety_send()

    def _safety_fail(self, state: str, detail: str):
        s = self._safety
        s["state"], s["detail"], s["step"], s["steps"] = state, detail, None, []
        ok = state == "unsupported" and self.vehicle_safety == "try"
        extra = (" - flying on the bridge's own geofence alone" if ok else
                 " - the bridge will not arm or take off")
        self._status("safety", ok, f"{state}: {detail}{extra}", state=state)
        self._update_ready()

    def _safety_send(self, what=None):
        st = self._safety["step"]
        if st is None or self._tr is None:
            return
        st["tries"] += 1
        st["sent_t"], st["sent_mono"] = self.clock.now(), time.monotonic()
        k = st["kind"]
        ts, tc = self._tsys, self._tcomp
        if k == "param":
            name, value, ptype = st["args"]
            msg = self._mav.param_set_encode(ts, tc, name.encode("ascii"), float(value), _PT[ptype])
        elif k == "upload":
            if what is None:
                msg = self._mav.mission_count_encode(ts, tc, len(self._fence_vertices_e7()),
                                                     M.MAV_MISSION_TYPE_FENCE)
            else:
                seq = what
                la, lo = self._fence_vertices_e7()[seq]
                n = len(self._fence_vertices_e7())
                msg = self._mav.mission_item_int_encode(ts, tc, seq, M.MAV_FRAME_GLOBAL,
                                                        M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 0,
                                                        float(n), 0, 0, 0, la, lo, 0.0, M.MAV_MISSION_TYPE_FENCE)
        else:  # download
            if st["count"] is None:
                msg = self._mav.mission_request_list_encode(ts, tc, M.MAV_MISSION_TYPE_FENCE)
            elif st["seq"] < st["count"]:
                msg = self._mav.mission_request_int_encode(ts, tc, st["seq"], M.MAV_MISSION_TYPE_FENCE)
            else:
                msg = self._mav.mission_ack_encode(ts, tc, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_FENCE)
        st["last"] = what
        try:
            self._wire_send(msg)
        except GeofenceViolation as exc:
            self._safety_fail("failed", f"blocked before the wire: {exc}")

    def _safety_tick(self, now, mono, mw):
        s = self._safety
        st = s.get("step")
        if s["state"] != "setting" or st is None or st["sent_t"] is None or not self._link_up:
            return
        if now - st["sent_t"] < max(self.command_timeout_s, 1.0) or mono - st["sent_mono"] < mw:
            return
        if st["tries"] < self.command_tries + 1:
            self._count("safety_retries")
            self._safety_send(st.get("last"))
            return
        what = {"param": f"no PARAM_VALUE for {st['args'][0]}", "upload": "the fence upload was not answered",
                "download": "the fence download was not answered"}[st["kind"]]
        if not s.get("answered"):
            self._safety_fail("unsupported", f"{what} after {st['tries']} tries: the autopilot has no fence or "
                              "failsafe parameters")
        else:
            self._safety_fail("failed", f"{what} after {st['tries']} tries")

    def _on_param_value(self, m):
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        s = self._safety
        st = s.get("step")
        if s["state"] != "setting" or st is None or st["kind"] != "param" or name != st["args"][0]:
            return
        want = float(st["args"][1])
        got = float(m.param_value)
        s["answered"] = True
        s["params"][name] = got
        # read back through float32 (PARAM_VALUE is a float; ArduPilot's echo type varies, the value does not)
        if abs(got - want) > 1e-6 * max(1.0, abs(want)):
            self._safety_fail("failed", f"{name} reads {got:g} after setting {want:g}")
            return
        self._safety_next()

    def _fence_step(self, m, kind: str):
        """The set-up step a fence-protocol message from the autopilot answers (None: not ours, not now)."""
        s = self._safety
        st = s.get("step")
        if (s["state"] != "setting" or st is None or st["kind"] != kind or not self._for_us(m)
                or getattr(m, "mission_type", 0) != M.MAV_MISSION_TYPE_FENCE):
            return None
        s["answered"] = True
        return st

    def _on_mission_request(self, m):
        st = self._fence_step(m, "upload")
        if st is None:
            return
        n = len(self._fence_vertices_e7())
        if not 0 <= m.seq < n:
            self._safety_fail("failed", f"the autopilot asked for fence item {m.seq} of {n}")
            return
        st["tries"] = 0
        self._safety_send(int(m.seq))

    def _on_mission_ack(self, m):
        if self._fence_step(m, "upload") is None:
            return
        if m.type != M.MAV_MISSION_ACCEPTED:
            self._safety_fail("failed", f"the fence upload was answered {_enum_name('MAV_MISSION_RESULT', m.type)}")
            return
        self._safety_next()

    def _on_mission_count(self, m):
        st = self._fence_step(m, "download")
        if st is None or st["count"] is not None:
            return
        n = len(self._fence_vertices_e7())
        if m.count != n:
            self._safety_fail("failed", f"the fence read back has {m.count} items, {n} were uploaded")
            return
        st["count"], st["seq"], st["tries"] = int(m.count), 0, 0
        self._safety_send()

    def _on_mission_item_int(self, m):
        s = self._safety
        st = self._fence_step(m, "download")
        if st is None or st["count"] is None or m.seq != st["seq"]:
            return
        la, lo = self._fence_vertices_e7()[m.seq]
        if (m.command != M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION or (m.x, m.y) != (la, lo)
                or int(round(m.param1)) != st["count"]):
            self._safety_fail("failed", f"fence vertex {m.seq} reads back as command {m.command} at {m.x}, {m.y} "
                              f"(param1 {m.param1:g}); uploaded {la}, {lo}")
            return
        st["items"].append((m.x, m.y))
        st["seq"] += 1
        st["tries"] = 0
        self._safety_send()  # the next request, or the final MISSION_ACK
        if st["seq"] >= st["count"]:
            s["fence"] = list(st["items"])
            self._safety_next()


CommandOps._OPS_HANDLERS = {"PARAM_VALUE": CommandOps._on_param_value,
                            "MISSION_REQUEST": CommandOps._on_mission_request,
                            "MISSION_REQUEST_INT": CommandOps._on_mission_request,
                            "MISSION_ACK": CommandOps._on_mission_ack,
                            "MISSION_COUNT": CommandOps._on_mission_count,
                            "MISSION_ITEM_INT": CommandOps._on_mission_item_int}

"""The autopilot link without a socket, for the reading-level Monte Carlo (thousands of missions).

:class:`DirectLink` stands where :class:`~afar_blocks.core.autopilot.AutopilotBridge` and its socket stand in
a real flowgraph, and keeps what matters to a mission's outcome identical: the same geofence decides every
target (:class:`~afar_blocks.core.geofence.Geofence`), the same MAVLink messages reach the same vehicle emulator
(:class:`~afar_blocks.sim.vehicle.VehicleSim`, stepped offline), and the same conversion turns its
GLOBAL_POSITION_INT into ``telemetry`` (:func:`~afar_blocks.core.autopilot.position_telemetry`). What it drops
is the wire itself (bytes, retries, ACK timing), which the MAVLink tests and the IQ-level twin exercise, and the
wait for the vehicle's readiness after boot (skipped: it comes before the mission clock starts).
Single-threaded and deterministic: the caller advances time with :meth:`step`.
"""
from __future__ import annotations

import math

from ..core.autopilot import COPTER_MODES, HOLD_MODES, MODE_NAMES, TYPE_MASK_POS, TYPE_MASK_POS_YAW, \
    position_telemetry
from ..core.geofence import E7, Geofence
from ..core.mavlink_transport import mavlink2 as M
from ..core.mavlink_transport import new_mavlink

STREAMS = (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GPS_RAW_INT,
           M.MAVLINK_MSG_ID_SYS_STATUS)


class DirectLink:
    def __init__(self, vehicle, geofence: Geofence | None = None, telemetry_hz: float = 10.0,
                 hold_mode: str = "loiter", src=(255, 191)):
        self.vehicle = vehicle
        self.fence = geofence if geofence is not None else Geofence()
        self.hold_mode = hold_mode
        self.src = src
        self._mav = new_mavlink(*src)
        self._tel = []
        self._status = []
        self._att = None
        self._fix = 0
        self._sats = 0
        self._battery = math.nan
        self._mode = None
        self._armed = False
        self._speed = None
        self._down_until = -math.inf
        self._down_start = -math.inf
        self._down_reported = True
        self.heartbeat_timeout_s = 3.0
        self.sent_targets = []       # what reached the vehicle (lat, lon, alt) after the fence
        self.counters = {"targets_in": 0, "targets_refused": 0, "targets_clipped": 0, "commands": 0,
                         "commands_refused": 0}
        vehicle.capture = self._on_vehicle_msg
        # the vehicle's boot (GPS, EKF, pre-arm checks: ~40 s in SITL) is what a ground station waits out before
        # its mission, whose clock starts at take-off; a reading-level mission starts with it done
        vehicle.skip_readiness()
        iv_us = int(1e6 / telemetry_hz)
        for mid in STREAMS:
            self._vehicle_cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, iv_us)
        self._vehicle_cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 1_000_000)

    # -- time --------------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.vehicle.t_boot

    @property
    def link_up(self) -> bool:
        return self.t >= self._down_until

    def link_down(self, duration_s: float) -> None:
        """Fault: the link drops for ``duration_s`` (no telemetry, commands and targets refused as the bridge
        does while the autopilot's heartbeat is missing)."""
        if self.link_up:
            self._down_start = self.t
            self._down_reported = False
        self._down_until = self.t + float(duration_s)

    def step(self, dt: float) -> tuple[list, list]:
        """Advance the vehicle by ``dt`` seconds; returns (telemetry dicts, status dicts) produced meanwhile."""
        was_up = self.link_up
        n = max(1, int(round(dt / self.vehicle.dt)))
        self.vehicle.step(n)
        if not self.link_up and not self._down_reported and self.t - self._down_start >= self.heartbeat_timeout_s:
            # as the bridge does: reported once the autopilot's heartbeat has been missing for 3 s
            self._down_reported = True
            self._status.append({"t": self.t, "event": "link", "ok": False, "up": False,
                                 "detail": f"no heartbeat for {self.heartbeat_timeout_s:g} s"})
        if not was_up and self.link_up and self._down_reported:
            self._status.append({"t": self.t, "event": "link", "ok": True, "up": True, "detail": "link back"})
            if self._speed is not None:
                self._send_speed(self._speed)
        tel, st = self._tel, self._status
        self._tel, self._status = [], []
        if not self.link_up:
            tel = []
        return tel, st

    # -- from the vehicle --------------------------------------------------------------------------------------
    def _on_vehicle_msg(self, m):
        typ = m.get_type()
        if typ == "GLOBAL_POSITION_INT":
            self._tel.append(position_telemetry(m, m.time_boot_ms / 1000.0, armed=self._armed,
                                                mode=MODE_NAMES.get(self._mode), gps_fix=self._fix,
                                                satellites=self._sats, attitude=self._att,
                                                battery_pct=self._battery,
                                                ready=True))  # the boot is skipped here (skip_readiness)
        elif typ == "HEARTBEAT":
            mode = int(m.custom_mode)
            if mode != self._mode and mode == COPTER_MODES["GUIDED"] and self._speed is not None:
                self._mode = mode
                self._send_speed(self._speed)  # ArduCopter resets the speed on entering GUIDED
            self._mode = mode
            self._armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        elif typ == "ATTITUDE":
            self._att = (m.roll, m.pitch, m.yaw)
        elif typ == "GPS_RAW_INT":
            self._fix, self._sats = int(m.fix_type), int(m.satellites_visible)
        elif typ == "SYS_STATUS":
            self._battery = float(m.battery_remaining) if m.battery_remaining >= 0 else math.nan

    # -- to the vehicle ----------------------------------------------------------------------------------------
    def _vehicle_cmd(self, cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.vehicle.handle_message(self._mav.command_long_encode(1, 1, cmd, 0, *p), src=self.src)

    def _send_speed(self, speed):
        self._vehicle_cmd(M.MAV_CMD_DO_CHANGE_SPEED, 1, speed, -1)

    def send_command(self, msg: dict) -> dict:
        action = msg.get("action")
        self.counters["commands"] += 1
        if not self.link_up:
            self.counters["commands_refused"] += 1
            st = {"t": self.t, "event": "command", "ok": False, "action": action, "result": "link_down"}
            self._status.append(st)
            return st
        modes = {"guided": COPTER_MODES["GUIDED"], "hold": HOLD_MODES[self.hold_mode], "rtl": COPTER_MODES["RTL"],
                 "land": COPTER_MODES["LAND"]}
        if action in modes:
            self._vehicle_cmd(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes[action])
        elif action in ("arm", "disarm"):
            self._vehicle_cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1 if action == "arm" else 0)
        elif action == "takeoff":
            ok, alt, _, why = self.fence.check_altitude(msg.get("alt_m"))
            if not ok:
                self.counters["commands_refused"] += 1
                st = {"t": self.t, "event": "command", "ok": False, "action": action, "result": "refused",
                      "detail": why}
                self._status.append(st)
                return st
            self._vehicle_cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt)
        else:
            st = {"t": self.t, "event": "command", "ok": False, "action": action, "result": "invalid"}
            self._status.append(st)
            return st
        return {"t": self.t, "event": "command", "ok": True, "action": action, "result": "sent"}

    def send_target(self, msg: dict) -> dict:
        self.counters["targets_in"] += 1
        d = self.fence.check_target(msg)
        if not d.ok:
            self.counters["targets_refused"] += 1
            st = {"t": self.t, "event": "target", "ok": False, "result": "refused", "detail": d.reason}
            self._status.append(st)
            return st
        if not self.link_up:
            st = {"t": self.t, "event": "target", "ok": False, "result": "link_down"}
            self._status.append(st)
            return st
        if d.action == "clipped":
            self.counters["targets_clipped"] += 1
        if d.speed_mps is not None and d.speed_mps != self._speed:
            self._speed = d.speed_mps
            self._send_speed(d.speed_mps)
        yaw = d.heading_deg
        mask = TYPE_MASK_POS if yaw is None or not math.isfinite(yaw) else TYPE_MASK_POS_YAW
        m = self._mav.set_position_target_global_int_encode(
            0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask, d.lat_e7, d.lon_e7,
            d.alt_m, 0, 0, 0, 0, 0, 0, math.radians(yaw) if mask == TYPE_MASK_POS_YAW else 0.0, 0)
        # the last gate, as in the bridge: what is about to go to the vehicle must pass on its encoded values
        if not self.fence.allows_wire(m.lat_int, m.lon_int, m.alt):
            self.counters["targets_refused"] += 1
            st = {"t": self.t, "event": "target", "ok": False, "result": "blocked"}
            self._status.append(st)
            return st
        self.vehicle.handle_message(m, src=self.src)
        self.sent_targets.append((m.lat_int / E7, m.lon_int / E7, m.alt))
        return {"t": self.t, "event": "target", "ok": True, "result": d.action or "sent"}

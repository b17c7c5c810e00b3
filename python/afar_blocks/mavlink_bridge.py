"""mavlink_bridge: the GNU Radio block between gr-afar's messages and the autopilot (MAVLink 2).

A thin shell over :class:`afar_blocks.core.autopilot.AutopilotBridge`: message ports in ``target`` and
``command`` (PMT dicts, DESIGN.md keys), out ``telemetry`` and ``status``. The link opens in the core's own
thread when the flowgraph starts and closes when it stops; the message handlers only convert and enqueue.
"""
from __future__ import annotations

import pmt
from gnuradio import gr

from .core.autopilot import AutopilotBridge
from .core.field import AFAR_FIELD, Box
from .core.geofence import Geofence
from .pmtutil import from_pmt, to_pmt

_D = AFAR_FIELD.drone_box


class mavlink_bridge(gr.basic_block):
    """MAVLink autopilot bridge (ArduPilot Copter, GUIDED). See the core class for the behaviour; every target
    passes the geofence (drone box lat/lon limits less ``margin_m``, ``alt_min_m``..``alt_max_m`` above home,
    speed capped at ``speed_cap_mps``; ``on_violation`` "clip" or "refuse") before it can reach the wire.
    ``target_system`` 0 locks onto whichever autopilot answers; ``vehicle_safety`` "try"/"require" also sets up
    and verifies the autopilot's own fence (the box as a polygon) and GCS failsafe before take-off."""

    def __init__(self, connection: str = "udpin:127.0.0.1:14550", source_system: int = 255,
                 source_component: int = 191, target_system: int = 0, target_component: int = 1,
                 telemetry_hz: float = 10.0, lat_min: float = _D.lat_min, lat_max: float = _D.lat_max,
                 lon_min: float = _D.lon_min, lon_max: float = _D.lon_max, margin_m: float = AFAR_FIELD.margin_m,
                 alt_min_m: float = AFAR_FIELD.alt_min_m, alt_max_m: float = AFAR_FIELD.alt_max_m,
                 speed_cap_mps: float = AFAR_FIELD.speed_cap_mps, on_violation: str = "clip",
                 hold_mode: str = "loiter", signing_key: str = "", heartbeat_timeout_s: float = 3.0,
                 command_timeout_s: float = 1.5, command_tries: int = 3, baud: int = 57600, log_path: str = "",
                 clock=None, vehicle_safety: str = "off", gcs_failsafe_s: float = 5.0):
        gr.basic_block.__init__(self, name="mavlink_bridge", in_sig=None, out_sig=None)
        fence = Geofence(AFAR_FIELD, mode=on_violation, box=Box(lat_min, lat_max, lon_min, lon_max),
                         margin_m=margin_m, alt_min_m=alt_min_m, alt_max_m=alt_max_m, speed_cap_mps=speed_cap_mps)
        self._running = False
        self.core = AutopilotBridge(
            connection, clock=clock, geofence=fence, source_system=int(source_system),
            source_component=int(source_component), target_system=int(target_system),
            target_component=int(target_component), telemetry_hz=float(telemetry_hz),
            heartbeat_timeout_s=float(heartbeat_timeout_s), signing_key=signing_key or None, baud=int(baud),
            hold_mode=hold_mode, command_timeout_s=float(command_timeout_s), command_tries=int(command_tries),
            on_telemetry=self._pub_telemetry, on_status=self._pub_status, log_path=log_path or None,
            vehicle_safety=vehicle_safety, gcs_failsafe_s=float(gcs_failsafe_s))
        self._p_target, self._p_command = pmt.intern("target"), pmt.intern("command")
        self._p_telemetry, self._p_status = pmt.intern("telemetry"), pmt.intern("status")
        self.message_port_register_in(self._p_target)
        self.message_port_register_in(self._p_command)
        self.message_port_register_out(self._p_telemetry)
        self.message_port_register_out(self._p_status)
        self.set_msg_handler(self._p_target, self._on_target)
        self.set_msg_handler(self._p_command, self._on_command)

    # GNU Radio life cycle: the link lives from start() to stop().
    def start(self):
        self._running = True
        self.core.start()
        return True

    def stop(self):
        self._running = False
        self.core.stop()
        return True

    # handlers: convert and enqueue only
    def _convert(self, kind, msg):
        try:
            return from_pmt(msg)
        except Exception as exc:
            self._pub_status({"t": self.core.clock.now(), "event": "error", "ok": False,
                              "detail": f"{kind} message is not a PMT dict: {exc}"})
            return None

    def _on_target(self, msg):
        d = self._convert("target", msg)
        if d is not None:
            self.core.send_target(d)

    def _on_command(self, msg):
        d = self._convert("command", msg)
        if d is not None:
            self.core.send_command(d)

    # core callbacks (the core's thread)
    def _pub_telemetry(self, tel: dict):
        if self._running:
            self.message_port_pub(self._p_telemetry, to_pmt(tel))

    def _pub_status(self, st: dict):
        if self._running:
            st = {k: v for k, v in st.items() if isinstance(v, (str, int, float, bool))}
            self.message_port_pub(self._p_status, to_pmt(st))

    # for the flowgraph's owner
    def link_up(self) -> bool:
        return self.core.link_up

    def stats(self) -> dict:
        return self.core.stats()

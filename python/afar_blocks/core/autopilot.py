"""The autopilot bridge: gr-afar's MAVLink link to an ArduPilot Copter in GUIDED mode (no GNU Radio here).

:class:`AutopilotBridge` owns one MAVLink 2 connection (ardupilotmega dialect; ``tcp:``, ``tcpin:``,
``udpin:``, ``udpout:`` or a serial device, as pymavlink's mavutil writes them) in its own thread. It

- locks onto the autopilot that answers on the link (any system id, or ``target_system`` N) and, while none
  does, says what it hears (:meth:`AutopilotBridge.heard`);
- sends a 1 Hz heartbeat as an onboard companion computer (MAV_TYPE_ONBOARD_CONTROLLER, component
  MAV_COMP_ID_ONBOARD_COMPUTER 191) and asks the autopilot, with MAV_CMD_SET_MESSAGE_INTERVAL, for
  GLOBAL_POSITION_INT, ATTITUDE, GPS_RAW_INT and SYS_STATUS at the telemetry rate (HEARTBEAT and SYSTEM_TIME at
  1 Hz; EKF_STATUS_REPORT, POSITION_TARGET_GLOBAL_INT at 2 Hz, FENCE_STATUS at 1 Hz), again after every
  reconnection and whenever the positions stop;
- decides when the vehicle is ready to arm as a ground station does (GPS, EKF, pre-arm checks) and arms once
  then, retrying a refusal with a back-off;
- optionally (``vehicle_safety``) sets up the autopilot's own fence (the drone box as an inclusion polygon, the
  altitude limit, RTL on breach) and GCS failsafe, reads it all back, and refuses to take off if it differs;
- turns every GLOBAL_POSITION_INT into a ``telemetry`` dict (DESIGN.md keys, ``t`` on the mission clock);
- turns ``target`` dicts into SET_POSITION_TARGET_GLOBAL_INT (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, position and
  yaw only) after the geofence (:mod:`.geofence`), with the speed set by MAV_CMD_DO_CHANGE_SPEED (capped, and
  re-sent whenever the autopilot enters GUIDED, since ArduCopter then resets it to WPNAV_SPEED);
- runs ``command`` dicts (guided, arm, disarm, takeoff, hold, rtl, land) as COMMAND_LONGs that each wait for
  their COMMAND_ACK or the observed change of state, with retries and a timeout;
- notices a target the autopilot did not take (no echo, no motion: outside its own fence) and says so;
- reports everything that happens as ``status`` dicts (see :data:`STATUS_EVENTS`).

The code is in two halves: the link state machine in :mod:`.autopilot_link` (transport, who the autopilot is,
heartbeats, streams, telemetry, readiness, the wire's last gate) and the command operations in
:mod:`.autopilot_ops` (arm, modes, take-off, targets, speed, parameters, the fence upload).

Safety: the only way bytes reach the autopilot is :meth:`AutopilotBridge._wire_send`, which admits a short list
of message types and re-decodes every position target from the very bytes about to be written and checks it
against the geofence (finite, inside the drone box less the margin, within the altitude limits); take-off
altitudes and speeds are checked there too, PARAM_SETs may only tighten the safety parameters, and the mission
protocol may only carry the drone box's own fence vertices. A target that fails is never written (counted as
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
import socket
import threading

from .autopilot_link import (COPTER_MODES, HOLD_MODES, IGNORE_ACC, IGNORE_VEL, IGNORE_YAW, IGNORE_YAW_RATE,  # noqa: F401
                             MODE_NAMES, RESULT_NAMES, STATUS_EVENTS, TYPE_MASK_POS, TYPE_MASK_POS_YAW,
                             WIRE_COMMANDS, WIRE_MESSAGES, AutopilotLink, VehicleClock, position_telemetry)
from .autopilot_ops import SAFETY_MODES, CommandOps
from .clock import Clock, WallClock
from .field import AFAR_FIELD
from .geofence import Geofence
from .jsonlog import JsonLinesWriter
from .mavlink_transport import mavlink2, new_mavlink, parse_connection

M = mavlink2


class AutopilotBridge(CommandOps, AutopilotLink):
    """The MAVLink link to the autopilot (see the module docstring).

    Parameters
    ----------
    connection: mavutil-style connection string (``udpin:127.0.0.1:14550``, ``tcp:127.0.0.1:5760``, ...).
    clock: the mission clock (WallClock by default; ``"vehicle"`` for :attr:`vehicle_clock`).
    geofence: a :class:`~.geofence.Geofence` (default: AFAR field, clip mode).
    source_system, source_component: our ids (255 and MAV_COMP_ID_ONBOARD_COMPUTER=191 by default).
    target_system, target_component: the autopilot's; target_system 0 (the default) locks onto the first
        autopilot heartbeat seen, whatever its system id; component 1 (0: any).
    telemetry_hz: rate asked for the position, attitude, GPS and system-status streams.
    heartbeat_timeout_s: silence after which the link is declared down.
    signing_key: MAVLink 2 signing key (32 bytes, 64 hex digits or a passphrase); unsigned input is then refused.
    hold_mode: "loiter" (LOITER, mode 5) or "brake" (BRAKE, 17) for the ``hold`` command.
    command_timeout_s, command_tries: silence per attempt before a resend, and attempts before "timeout".
    on_telemetry, on_status: callbacks (dict) -> None, called in the bridge's thread.
    log_path: optional JSON-lines log of every status and everything written to the wire.
    vehicle_safety: "off" (default), "try" or "require": set up and verify the autopilot's own fence and GCS
        failsafe before take-off (see :mod:`.autopilot_ops`).
    gcs_failsafe_s: FS_GCS_TIMEOUT to set (5 s, ArduPilot's default).
    ekf_wait_s: how long to wait for a first EKF_STATUS_REPORT before judging readiness without it.
    ready_timeout_s: how long an ``arm`` waits for readiness before giving up ("not_ready").
    arm_tries, arm_backoff_s: arming attempts, and the first back-off after a refusal (doubling, at most 30 s).
    target_echo_s: how long a sent target may go without the autopilot showing it took it ("not_taken").
    """

    def __init__(self, connection: str, *, clock: Clock | str | None = None, geofence: Geofence | None = None,
                 source_system: int = 255, source_component: int = 191, target_system: int = 0,
                 target_component: int = 1, telemetry_hz: float = 10.0, heartbeat_timeout_s: float = 3.0,
                 signing_key=None, baud: int = 57600, hold_mode: str = "loiter", command_timeout_s: float = 1.5,
                 command_tries: int = 3, on_telemetry=None, on_status=None, log_path=None,
                 reconnect_s: float = 1.0, vehicle_safety: str = "off", gcs_failsafe_s: float = 5.0,
                 ekf_wait_s: float = 10.0, ready_timeout_s: float = 300.0, arm_tries: int | None = None,
                 arm_backoff_s: float = 2.0, target_echo_s: float = 3.0):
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
        if vehicle_safety not in SAFETY_MODES:
            raise ValueError(f"vehicle_safety must be one of {SAFETY_MODES}, got {vehicle_safety!r}")
        if not 1.0 <= float(gcs_failsafe_s) <= 30.0:
            raise ValueError(f"gcs_failsafe_s must be in 1..30 s, got {gcs_failsafe_s!r}")
        for v, name in ((ekf_wait_s, "ekf_wait_s"), (ready_timeout_s, "ready_timeout_s"),
                        (arm_backoff_s, "arm_backoff_s"), (target_echo_s, "target_echo_s")):
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        self.vehicle_safety = vehicle_safety
        self.gcs_failsafe_s = float(gcs_failsafe_s)
        self.ekf_wait_s = float(ekf_wait_s)
        self.ready_timeout_s = float(ready_timeout_s)
        self.arm_tries = int(command_tries if arm_tries is None else arm_tries)
        if self.arm_tries < 1:
            raise ValueError("arm_tries must be >= 1")
        self.arm_backoff_s = float(arm_backoff_s)
        self.target_echo_s = float(target_echo_s)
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

    def safety(self) -> dict:
        """The autopilot's own fence and failsafe setup: state (off|pending|setting|verified|failed|unsupported),
        detail, the parameters read back, the fence vertices read back."""
        s = self._safety
        return {"state": s["state"], "detail": s["detail"], "params": dict(s["params"]),
                "fence": None if s["fence"] is None else list(s["fence"])}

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
        self._reset_link()
        self._reset_ops()

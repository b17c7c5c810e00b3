"""An ArduCopter-like MAVLink vehicle for the tests and the digital twin (pure Python, no GNU Radio).

:class:`VehicleSim` speaks MAVLink 2 (ardupilotmega dialect) over a real socket exactly where ArduPilot's SITL
would (``tcp:127.0.0.1:5760`` as a server by default; ``udpin:``/``udpout:`` and serial too), and behaves like
ArduCopter 4.x for everything a companion computer or a ground-station script uses:

- HEARTBEAT at 1 Hz from system 1, component 1: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, the copter
  custom modes (STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9, POSHOLD 16, BRAKE 17), the
  armed flag in base_mode;
- arming with ArduPilot's refusals (no 3D fix, mode not armable, battery low) answered MAV_RESULT_FAILED with a
  STATUSTEXT, disarming refused in flight unless forced, auto-disarm DISARM_DELAY s after arming without a
  take-off, and disarm on landing;
- MAV_CMD_NAV_TAKEOFF (GUIDED, armed, on the ground), the climb at WPNAV_SPEED_UP;
- SET_POSITION_TARGET_GLOBAL_INT in GUIDED while flying (ignored otherwise, and when malformed), flown with the
  speed (WPNAV_SPEED, or MAV_CMD_DO_CHANGE_SPEED's, which entering GUIDED resets) and WPNAV_ACCEL limits, the
  climb/descent limits, and yaw at a limited rate (facing the target when no yaw is given);
- RTL (climb to RTL_ALT or stay higher, return, loiter RTL_LOIT_TIME, land) and LAND (WPNAV_SPEED_DN, then
  LAND_SPEED under LAND_ALT_LOW);
- COMMAND_ACK as ArduPilot answers: ACCEPTED, FAILED (mode change or arming refused, take-off not possible),
  DENIED (unknown message id in SET_MESSAGE_INTERVAL), UNSUPPORTED (commands it does not know);
  SET_MODE is answered with an ACK for command 11 as ArduPilot does;
- streams at the intervals asked by MAV_CMD_SET_MESSAGE_INTERVAL (or REQUEST_DATA_STREAM): HEARTBEAT,
  SYS_STATUS, SYSTEM_TIME, GPS_RAW_INT, ATTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, VFR_HUD,
  HOME_POSITION, EXTENDED_SYS_STATE; before any request the position/attitude/status streams run at
  ``default_stream_hz``; PARAM_* for a few parameters, MISSION_COUNT 0, AUTOPILOT_VERSION;
- a GPS/EKF position error (a slow Gauss-Markov process, plus white jitter on GPS_RAW_INT), a battery that
  drains with the current drawn, and SYSTEM_TIME.

Physics are deterministic: fixed steps of ``1/physics_hz`` s of mission time, seeded noise, commands applied
between steps. The vehicle follows the :class:`~afar_blocks.core.clock.Clock` it is given (WallClock for real
time, ScaledClock(K) for K times real time, SimClock for the twin's shared simulated clock); when the clock is
ahead it steps as fast as it can (``lag_s`` tells how far behind it is).

Fault hooks for the tests and the twin: :meth:`VehicleSim.pause`/:meth:`VehicleSim.resume` (the link goes silent
and input is ignored; the vehicle flies on), :meth:`VehicleSim.gps_dropout` (no fix for a while: GPS_RAW_INT
says so and the position estimate dead-reckons and drifts), :meth:`VehicleSim.inject_ack` (answer the next
commands with a chosen result). The true state: :meth:`VehicleSim.state` and :meth:`VehicleSim.state_at`.
"""
from __future__ import annotations

import collections
import math
import random
import select
import threading
import time
from dataclasses import asdict, dataclass, fields, replace

from ..core.clock import Clock, WallClock
from ..core.field import AFAR_LAUNCH
from ..core.geodesy import metres_per_degree
from ..core.jsonlog import JsonLinesWriter
from ..core.mavlink_transport import (TransportClosed, mavlink2, new_mavlink, open_transport, pack,
                                      parse_connection, reset_parser)

M = mavlink2
G = 9.80665

STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE = 0, 2, 3, 4, 5, 6, 9, 16, 17
MODE_NAMES = {STABILIZE: "STABILIZE", ALT_HOLD: "ALT_HOLD", AUTO: "AUTO", GUIDED: "GUIDED", LOITER: "LOITER",
              RTL: "RTL", LAND: "LAND", POSHOLD: "POSHOLD", BRAKE: "BRAKE"}
KNOWN_MODES = set(MODE_NAMES)
GPS_MODES = {AUTO, GUIDED, LOITER, RTL, POSHOLD, BRAKE}
ARMABLE_MODES = {STABILIZE, ALT_HOLD, GUIDED, LOITER, POSHOLD}
TAKEOFF_MODES = {GUIDED, LOITER, ALT_HOLD, POSHOLD}

DEFAULT_HOME = (AFAR_LAUNCH[0], AFAR_LAUNCH[1], 100.0, 0.0)  # Lake Wheeler launch point; AMSL altitude nominal

# Messages the vehicle can stream (SET_MESSAGE_INTERVAL accepts these; others are DENIED).
STREAMABLE = {M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_SYSTEM_TIME,
              M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
              M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_HOME_POSITION,
              M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE}
ONE_SHOT = STREAMABLE | {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
DEFAULT_STREAMS = (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_ATTITUDE,
                   M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_VFR_HUD)
# REQUEST_DATA_STREAM groups, as ArduPilot maps them
DATA_STREAMS = {2: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT),
                6: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                10: (M.MAVLINK_MSG_ID_ATTITUDE,), 11: (M.MAVLINK_MSG_ID_VFR_HUD,),
                12: (M.MAVLINK_MSG_ID_SYSTEM_TIME,)}
FORCE_DISARM = 21196


@dataclass
class VehicleParams:
    """ArduCopter parameters (SI units here; PARAM_* on the wire in ArduPilot's units) and emulator settings."""

    wpnav_speed: float = 10.0      # WPNAV_SPEED, m/s (ArduCopter 4.x default 1000 cm/s)
    wpnav_accel: float = 2.5       # WPNAV_ACCEL, m/s^2
    speed_up: float = 2.5          # WPNAV_SPEED_UP, m/s
    speed_dn: float = 1.5          # WPNAV_SPEED_DN, m/s
    accel_z: float = 2.5           # PSC_ACCZ_MAX-like vertical acceleration limit, m/s^2
    land_speed: float = 0.5        # LAND_SPEED, m/s
    land_alt_low: float = 10.0     # LAND_ALT_LOW, m
    rtl_alt: float = 15.0          # RTL_ALT, m
    rtl_loit_time: float = 5.0     # RTL_LOIT_TIME, s
    rtl_speed: float = 0.0         # RTL_SPEED, m/s (0: WPNAV_SPEED)
    yaw_rate: float = 60.0         # ATC_SLEW_YAW-like yaw rate, deg/s
    disarm_delay: float = 10.0     # DISARM_DELAY, s
    battery_mah: float = 5200.0    # BATT_CAPACITY
    battery_cells: int = 4
    hover_current_a: float = 16.0
    drag_per_s: float = 0.3        # tilt needed to hold a speed: a_drag = drag * v
    gps_noise_m: float = 0.5       # 1-sigma per horizontal axis of the position estimate's (slow) error
    gps_noise_tau_s: float = 30.0  # its correlation time
    gps_jitter_m: float = 0.3      # white noise added on GPS_RAW_INT only
    alt_noise_m: float = 0.15      # 1-sigma of the (slow) altitude error
    dead_reckon_mps: float = 0.15  # 1-sigma per axis of the drift rate while the GPS is out
    gps_fix_delay_s: float = 0.0   # time after boot before the first 3D fix
    ekf_failsafe_s: float | None = None  # land after this long without GPS in flight (ArduCopter's EKF
    #                                      failsafe); None: keep flying on dead reckoning
    physics_hz: float = 50.0
    default_stream_hz: float = 4.0  # position/attitude/status streams before any request (0: only heartbeat)
    satellites: int = 12


# PARAM name -> (VehicleParams field, scale from the wire value, writable)
PARAMS = {"WPNAV_SPEED": ("wpnav_speed", 0.01, True), "WPNAV_ACCEL": ("wpnav_accel", 0.01, True),
          "WPNAV_SPEED_UP": ("speed_up", 0.01, True), "WPNAV_SPEED_DN": ("speed_dn", 0.01, True),
          "LAND_SPEED": ("land_speed", 0.01, True), "LAND_ALT_LOW": ("land_alt_low", 0.01, True),
          "RTL_ALT": ("rtl_alt", 0.01, True), "RTL_LOIT_TIME": ("rtl_loit_time", 0.001, True),
          "RTL_SPEED": ("rtl_speed", 0.01, True), "DISARM_DELAY": ("disarm_delay", 1.0, True),
          "ATC_SLEW_YAW": ("yaw_rate", 0.01, True), "BATT_CAPACITY": ("battery_mah", 1.0, True),
          "SYSID_THISMAV": (None, 1.0, False)}


@dataclass(frozen=True)
class VehicleState:
    """The vehicle's true state (no GPS error): what the twin's channel and the tests compare against."""

    t: float            # mission clock time of this state
    t_boot: float       # time since the vehicle booted (what time_boot_ms carries)
    lat: float
    lon: float
    alt_m: float        # above home
    alt_amsl_m: float
    east_m: float       # about home
    north_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    heading_deg: float
    roll_deg: float
    pitch_deg: float
    armed: bool
    mode: str
    custom_mode: int
    landed: bool
    gps_fix: int
    battery_pct: float
    voltage_v: float

    def as_dict(self) -> dict:
        return asdict(self)


def _wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class VehicleSim:
    """The emulated vehicle (see the module docstring).

    ``listen``: where to serve MAVLink (``tcp:HOST:PORT`` listens like SITL; port 0 picks a free one, see
    :attr:`address`; ``udpin:HOST:PORT`` binds and answers whoever speaks; ``udpout:HOST:PORT`` sends to a
    ground station listening there). ``home``: (lat, lon, AMSL altitude m, heading deg). ``clock``: the
    mission clock to follow. ``seed``: the GPS noise. ``truth_log``/``truth_hz``: optional JSON lines of the true
    state. ``on_send``: optional callback (message type, time_boot_s, time.monotonic()) for every message sent.
    """

    def __init__(self, listen: str = "tcp:127.0.0.1:5760", *, clock: Clock | None = None,
                 home=DEFAULT_HOME, seed: int = 0, sysid: int = 1, compid: int = 1,
                 params: VehicleParams | None = None, signing_key=None, truth_log=None, truth_hz: float = 10.0,
                 on_send=None, unix_epoch: float | None = None, history_s: float = 120.0, **param_overrides):
        self.spec = parse_connection(listen)
        self.clock = clock if clock is not None else WallClock()
        if not isinstance(self.clock, Clock):
            raise ValueError("clock must be a Clock")
        p = params if params is not None else VehicleParams()
        bad = [k for k in param_overrides if k not in {f.name for f in fields(VehicleParams)}]
        if bad:
            raise ValueError(f"unknown vehicle parameter(s): {', '.join(bad)}")
        self.params = replace(p, **param_overrides)
        if not self.params.physics_hz > 0:
            raise ValueError("physics_hz must be positive")
        if len(home) == 3:
            home = (*home, 0.0)
        lat0, lon0, alt0, hdg0 = (float(v) for v in home)
        if not (math.isfinite(lat0) and math.isfinite(lon0) and -90 < lat0 < 90 and -180 <= lon0 <= 180
                and math.isfinite(alt0) and math.isfinite(hdg0)):
            raise ValueError(f"bad home {home!r}: expected LAT,LON,ALT,HEADING")
        self.home = (lat0, lon0, alt0, hdg0 % 360.0)
        self._m_lat, self._m_lon = metres_per_degree(lat0)
        self.sysid, self.compid = int(sysid), int(compid)
        self._signing_key = signing_key
        self._mav = new_mavlink(self.sysid, self.compid, signing_key)
        self._rng = random.Random(seed)
        self.seed = seed
        self.dt = 1.0 / self.params.physics_hz
        self._unix_epoch = time.time() if unix_epoch is None else float(unix_epoch)
        self._truth_path = truth_log
        self._truth_every = max(1, int(round(self.params.physics_hz / truth_hz))) if truth_hz > 0 else 0
        self._truth = None
        self.on_send = on_send
        self.capture = None  # offline use: a callable that receives every message the vehicle would send
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread = None
        self._tr = None
        self._tr_gen = 0
        self._paused = False
        self._inject = collections.defaultdict(collections.deque)
        self.counters = collections.Counter()
        self.received_targets = collections.deque(maxlen=20000)
        self.commands_received = collections.deque(maxlen=5000)
        self.events = collections.deque(maxlen=5000)  # (t_boot, severity, text) of every STATUSTEXT
        self._history = collections.deque(maxlen=max(10, int(history_s * self.params.physics_hz)))
        self._reset_vehicle()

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
        self._clock_t0 = self.clock.now()
        self._t_clock = self._clock_t0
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

    def gps_dropout(self, duration_s: float) -> None:
        """No GPS fix for ``duration_s`` s of mission time from now (extends a dropout under way)."""
        if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError("duration_s must be a finite number >= 0")
        with self._lock:
            end = self._tb + float(duration_s)
            if end > self._drop_until:
                if self._drop_until <= self._tb:
                    self._drop_start_t = self._tb
                    self._dr_v = (self._rng.gauss(0, self.params.dead_reckon_mps),
                                  self._rng.gauss(0, self.params.dead_reckon_mps))
                self._drop_until = end

    def gps_restore(self) -> None:
        """End a GPS dropout now."""
        with self._lock:
            self._drop_until = min(self._drop_until, self._tb)

    def inject_ack(self, command: int, result: int, count: int = 1) -> None:
        """Answer the next ``count`` COMMAND_LONG/INTs with this command id with ``result`` (without acting)."""
        with self._lock:
            for _ in range(int(count)):
                self._inject[int(command)].append(int(result))

    def set_state(self, lat: float, lon: float, alt_m: float, heading_deg: float = 0.0, *, mode: str = "GUIDED",
                  armed: bool | None = None) -> VehicleState:
        """Put the vehicle at (lat, lon, alt_m above home) facing ``heading_deg``, at rest, in ``mode``: airborne
        (armed, holding that position) when ``alt_m`` > 0.5 m, else landed (disarmed unless ``armed``). For a
        mission resumed from its log. Only before :meth:`start` (or on a vehicle stepped offline)."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("set_state() is for a vehicle that is not started")
        vals = (lat, lon, alt_m, heading_deg)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"set_state needs finite lat, lon, alt_m, heading_deg, got {vals}")
        code = {v: k for k, v in MODE_NAMES.items()}.get(str(mode).upper())
        if code is None:
            raise ValueError(f"unknown mode {mode!r} (one of {', '.join(MODE_NAMES.values())})")
        with self._lock:
            self._e = (float(lon) - self.home[1]) * self._m_lon
            self._n = (float(lat) - self.home[0]) * self._m_lat
            self._u = max(0.0, float(alt_m))
            self._ve = self._vn = self._vu = self._ae = self._an = 0.0
            self._yaw = float(heading_deg) % 360.0
            self._yaw_target = None
            self._face_target = False
            self._takeoff_alt = None
            self._rtl_phase = None
            self._mode = code
            airborne = self._u > 0.5
            self._landed = not airborne
            self._armed = bool(airborne if armed is None else armed)
            self._arm_t = self._tb if self._armed else None
            self._target = (self._e, self._n, self._u) if airborne else None
            if code == RTL:
                self._rtl_phase = "climb"
                self._rtl_alt_now = max(self._u, self.params.rtl_alt)
            self._history.clear()
            self._history.append((self._t_clock, self._e, self._n, self._u, 0.0, 0.0, 0.0, self._yaw, 0.0, 0.0,
                                  (self._armed, MODE_NAMES[code], code, self._landed, 3 if self._gps_ok() else 1,
                                   self._battery_pct(), self._voltage())))
            return self._state_locked()

    def state(self) -> VehicleState:
        """The true state now (thread-safe)."""
        with self._lock:
            return self._state_locked()

    def state_at(self, t: float) -> VehicleState | None:
        """The true state at mission time ``t`` (interpolated between physics steps over the last
        ``history_s``); None if ``t`` is not covered. Position, velocity and attitude are interpolated; the
        discrete fields are those of the step before."""
        with self._lock:
            h = self._history
            if not h or t < h[0][0] or t > h[-1][0]:
                return self._state_locked() if h and abs(t - h[-1][0]) < 1e-9 else None
            lo, hi = 0, len(h) - 1
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if h[mid][0] <= t:
                    lo = mid
                else:
                    hi = mid
            a, b = h[lo], h[hi]
            w = 0.0 if b[0] == a[0] else (t - a[0]) / (b[0] - a[0])
            v = [a[i] + w * (b[i] - a[i]) for i in range(1, 10)]
            v[6] = (a[7] + w * _wrap180(b[7] - a[7])) % 360.0
            st = a[10]
        e, n, u, vn, ve, vd, hdg, roll, pitch = v
        return VehicleState(t, t - self._clock_t0, self.home[0] + n / self._m_lat, self.home[1] + e / self._m_lon,
                            u, self.home[2] + u, e, n, vn, ve, vd, hdg, roll, pitch, *st)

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
    def t_boot(self) -> float:
        return self._tb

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

    # -- vehicle state ---------------------------------------------------------------------------------------
    def _reset_vehicle(self):
        p = self.params
        self._tb = 0.0                   # time since boot (physics time)
        self._clock_t0 = self.clock.now()
        self._t_clock = self._clock_t0
        self._wall_t0 = time.monotonic()
        self._step_count = 0
        self._e = self._n = self._u = 0.0
        self._ve = self._vn = self._vu = 0.0
        self._ae = self._an = 0.0
        self._yaw = self.home[3]
        self._yaw_target = None
        self._yaw_rate_now = 0.0
        self._roll = self._pitch = 0.0
        self._armed = False
        self._arm_t = None
        self._mode = STABILIZE
        self._landed = True
        self._target = None              # (e, n, u) position target in the active mode
        self._face_target = False
        self._nav_speed = p.wpnav_speed
        self._speed_up, self._speed_dn = p.speed_up, p.speed_dn
        self._rtl_phase = None
        self._rtl_alt_now = p.rtl_alt
        self._rtl_loiter_end = None
        self._takeoff_alt = None
        self._used_mah = 0.0
        self._current_a = 0.5
        self._ge = self._gn = self._gu = 0.0
        self._dr_e = self._dr_n = 0.0
        self._dr_v = (0.0, 0.0)
        self._drop_until = -1.0
        self._drop_start_t = 0.0
        self._fix_reported = None
        self._ekf_failsafe_done = False
        iv = 1.0 / p.default_stream_hz if p.default_stream_hz > 0 else None
        self._streams = {mid: None for mid in STREAMABLE}
        self._streams[M.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
        for mid in DEFAULT_STREAMS:
            self._streams[mid] = iv
        self._next_due = {}

    def _gps_ok(self) -> bool:
        return self._tb >= self.params.gps_fix_delay_s and self._tb >= self._drop_until

    def _pos_est(self):
        """(east, north, up) of the EKF estimate: truth + GPS error (+ dead-reckoning drift)."""
        return (self._e + self._ge + self._dr_e, self._n + self._gn + self._dr_n, self._u + self._gu)

    def _battery_pct(self) -> float:
        return max(0.0, 100.0 * (1.0 - self._used_mah / self.params.battery_mah))

    def _voltage(self) -> float:
        frac = self._battery_pct() / 100.0
        return self.params.battery_cells * (3.5 + 0.7 * frac) - 0.015 * self._current_a

    def _state_locked(self) -> VehicleState:
        lat = self.home[0] + self._n / self._m_lat
        lon = self.home[1] + self._e / self._m_lon
        return VehicleState(self._t_clock, self._tb, lat, lon, self._u, self.home[2] + self._u, self._e, self._n,
                            self._vn, self._ve, -self._vu, self._yaw % 360.0, self._roll, self._pitch, self._armed,
                            MODE_NAMES.get(self._mode, str(self._mode)), self._mode, self._landed,
                            3 if self._gps_ok() else 1, self._battery_pct(), self._voltage())

    def _stopping_point(self):
        a = max(self.params.wpnav_accel, 0.1)
        return (self._e + self._ve * abs(self._ve) / (2 * a), self._n + self._vn * abs(self._vn) / (2 * a),
                self._u + self._vu * abs(self._vu) / (2 * self.params.accel_z))

    # -- modes -----------------------------------------------------------------------------------------------
    def _set_mode(self, mode: int) -> tuple[bool, str]:
        if mode not in KNOWN_MODES:
            return False, f"Mode change failed: mode {mode} unsupported"
        name = MODE_NAMES[mode]
        if mode in GPS_MODES and not self._gps_ok():
            return False, f"Mode change to {name} failed: requires position"
        if mode == AUTO:
            return False, "Mode change to AUTO failed: no mission"
        if mode == self._mode:
            return True, ""
        self._mode = mode
        self._rtl_phase = None
        self._takeoff_alt = None if mode not in TAKEOFF_MODES else self._takeoff_alt
        if not self._landed:
            self._target = self._stopping_point()
        else:
            self._target = None
        self._yaw_target = None
        self._face_target = False
        if mode == GUIDED:
            self._nav_speed = self.params.wpnav_speed  # ArduCopter resets the guided speed on entry
        elif mode == RTL:
            self._nav_speed = self.params.rtl_speed or self.params.wpnav_speed
            self._rtl_phase = "climb"
            self._rtl_alt_now = max(self._u, self.params.rtl_alt)
        if self._armed and self._landed and mode in (LAND, RTL):
            self._disarm("landed")
        return True, ""

    def _arm(self) -> tuple[int, str]:
        if self._armed:
            return M.MAV_RESULT_ACCEPTED, ""
        if self._mode not in ARMABLE_MODES:
            return M.MAV_RESULT_FAILED, "Arm: Mode not armable"
        if not self._gps_ok():
            return M.MAV_RESULT_FAILED, "PreArm: Need 3D Fix"
        if self._battery_pct() < 10.0:
            return M.MAV_RESULT_FAILED, "PreArm: Battery 1 below minimum arming capacity"
        self._armed = True
        self._arm_t = self._tb
        self._landed = True
        return M.MAV_RESULT_ACCEPTED, ""

    def _disarm(self, why: str = ""):
        self._armed = False
        self._arm_t = None
        self._takeoff_alt = None
        if why:
            self._statustext(M.MAV_SEVERITY_INFO, f"Disarming motors ({why})" if why else "Disarming motors")

    def _takeoff(self, alt: float) -> tuple[int, str]:
        if self._mode not in TAKEOFF_MODES:
            return M.MAV_RESULT_FAILED, f"Takeoff: not supported in {MODE_NAMES.get(self._mode, self._mode)}"
        if not self._armed:
            return M.MAV_RESULT_FAILED, "Takeoff: vehicle not armed"
        if not self._landed:
            return M.MAV_RESULT_FAILED, "Takeoff: already flying"
        if not (math.isfinite(alt) and alt > max(self._u, 0.0) + 0.1):
            return M.MAV_RESULT_FAILED, "Takeoff: altitude below current"
        self._landed = False
        self._takeoff_alt = alt
        self._target = (self._e, self._n, alt)
        self._yaw_target = None
        self._face_target = False
        return M.MAV_RESULT_ACCEPTED, ""

    # -- physics ---------------------------------------------------------------------------------------------
    def _fly_to(self, tgt, vmax_h: float, dt: float, descend_to_ground: bool = False):
        p = self.params
        a = p.wpnav_accel
        de, dn = tgt[0] - self._e, tgt[1] - self._n
        d = math.hypot(de, dn)
        vmag = min(vmax_h, math.sqrt(2.0 * a * d), 2.0 * d)
        if d > 1e-9:
            vde, vdn = vmag * de / d, vmag * dn / d
        else:
            vde = vdn = 0.0
        self._accel_h(vde, vdn, a, dt)
        if descend_to_ground:
            vdu = -(self._speed_dn if self._u > p.land_alt_low else p.land_speed)
        else:
            dz = tgt[2] - self._u
            vz = min(math.sqrt(2.0 * p.accel_z * abs(dz)), 2.0 * abs(dz))
            vdu = min(vz, self._speed_up) if dz > 0 else -min(vz, self._speed_dn)
        self._accel_v(vdu, p.accel_z, dt)
        return d

    def _accel_h(self, vde, vdn, a, dt):
        dve, dvn = vde - self._ve, vdn - self._vn
        dv = math.hypot(dve, dvn)
        lim = a * dt
        if dv > lim:
            dve, dvn = dve * lim / dv, dvn * lim / dv
        self._ae, self._an = dve / dt, dvn / dt
        self._ve += dve
        self._vn += dvn

    def _accel_v(self, vdu, a, dt):
        dvu = vdu - self._vu
        lim = a * dt
        if dvu > lim:
            dvu = lim
        elif dvu < -lim:
            dvu = -lim
        self._vu += dvu

    def _yaw_step(self, dt):
        want = self._yaw_target
        if want is None and self._face_target and self._target is not None:
            de, dn = self._target[0] - self._e, self._target[1] - self._n
            if math.hypot(de, dn) > 2.0:
                want = math.degrees(math.atan2(de, dn))
        if want is None:
            self._yaw_rate_now = 0.0
            return
        err = _wrap180(want - self._yaw)
        lim = self.params.yaw_rate * dt
        step = max(-lim, min(lim, err))
        self._yaw = (self._yaw + step) % 360.0
        self._yaw_rate_now = step / dt

    def _step(self, dt: float):
        p = self.params
        self._tb += dt
        self._step_count += 1
        flying = self._armed and not self._landed
        if flying:
            mode = self._mode
            if mode == LAND:
                if self._target is None:
                    self._target = self._stopping_point()
                self._fly_to(self._target, self._nav_speed, dt, descend_to_ground=True)
            elif mode == RTL:
                self._rtl_step(dt)
            else:  # GUIDED, take-off, and the holding modes
                if self._target is None:
                    self._target = self._stopping_point()
                vmax = self._nav_speed if mode == GUIDED else p.wpnav_speed
                self._fly_to(self._target, vmax, dt)
                if self._takeoff_alt is not None and self._u >= self._takeoff_alt - 0.1:
                    self._takeoff_alt = None
            self._yaw_step(dt)
        elif not self._armed and not self._landed:  # forced disarm in the air: it falls
            self._ae = self._an = 0.0
            self._vu -= G * dt
            self._ve *= 0.99
            self._vn *= 0.99
        else:
            self._ae = self._an = 0.0
            self._ve = self._vn = self._vu = 0.0
            self._yaw_rate_now = 0.0
        self._e += self._ve * dt
        self._n += self._vn * dt
        self._u += self._vu * dt
        if self._u <= 0.0 and not self._landed and self._vu <= 0.0 and self._takeoff_alt is None:
            self._touchdown()
        elif self._u < 0.0:
            self._u = 0.0
        # attitude from the acceleration and the drag to overcome (first-order lag of 0.2 s)
        yr = math.radians(self._yaw)
        fe, fn = self._ae + p.drag_per_s * self._ve, self._an + p.drag_per_s * self._vn
        fwd = fe * math.sin(yr) + fn * math.cos(yr)
        right = fe * math.cos(yr) - fn * math.sin(yr)
        k = min(1.0, dt / 0.2)
        self._pitch += k * (-math.degrees(math.atan2(fwd, G)) - self._pitch)
        self._roll += k * (math.degrees(math.atan2(right, G)) - self._roll)
        if not (self._armed and not self._landed):
            self._pitch *= (1 - k)
            self._roll *= (1 - k)
        # battery
        if self._armed and not self._landed:
            v2 = self._ve ** 2 + self._vn ** 2
            self._current_a = p.hover_current_a * (1.0 + 0.01 * v2) + 1.5 * max(self._vu, 0.0)
        elif self._armed:
            self._current_a = 2.0
        else:
            self._current_a = 0.5
        self._used_mah += self._current_a * dt / 3.6
        # auto-disarm on the ground
        if self._armed and self._landed and self._arm_t is not None and p.disarm_delay > 0:
            if self._tb - self._arm_t >= p.disarm_delay:
                self._disarm("auto disarm")
        # GPS / EKF errors
        a = math.exp(-dt / max(p.gps_noise_tau_s, 1e-3))
        s = math.sqrt(1 - a * a)
        g = self._rng.gauss
        self._ge = a * self._ge + s * p.gps_noise_m * g(0, 1)
        self._gn = a * self._gn + s * p.gps_noise_m * g(0, 1)
        self._gu = a * self._gu + s * p.alt_noise_m * g(0, 1)
        gps = self._gps_ok()
        if self._tb < self._drop_until:
            self._dr_e += self._dr_v[0] * dt
            self._dr_n += self._dr_v[1] * dt
            if (p.ekf_failsafe_s is not None and not self._ekf_failsafe_done and flying
                    and self._mode in GPS_MODES and self._mode != LAND
                    and self._tb - self._drop_start() >= p.ekf_failsafe_s):
                self._ekf_failsafe_done = True
                self._set_mode_forced(LAND)
                self._statustext(M.MAV_SEVERITY_CRITICAL, "EKF Failsafe: changed to LAND Mode")
        else:
            kd = min(1.0, dt / 2.0)
            self._dr_e -= kd * self._dr_e
            self._dr_n -= kd * self._dr_n
            self._ekf_failsafe_done = False
        if gps != self._fix_reported:
            if self._fix_reported is not None:
                self._statustext(M.MAV_SEVERITY_WARNING if not gps else M.MAV_SEVERITY_INFO,
                                 "GPS 1: lost fix" if not gps else "GPS 1: 3D fix")
            self._fix_reported = gps
        self._t_clock = self._clock_t0 + self._tb
        self._history.append((self._t_clock, self._e, self._n, self._u, self._vn, self._ve, -self._vu,
                              self._yaw % 360.0, self._roll, self._pitch,
                              (self._armed, MODE_NAMES.get(self._mode, str(self._mode)), self._mode, self._landed,
                               3 if gps else 1, self._battery_pct(), self._voltage())))

    def _drop_start(self) -> float:
        return self._drop_start_t

    def _set_mode_forced(self, mode):
        self._mode = mode
        self._rtl_phase = None
        self._target = self._stopping_point()

    def _rtl_step(self, dt):
        p = self.params
        ph = self._rtl_phase
        if ph == "climb":
            self._fly_to((self._e, self._n, self._rtl_alt_now), 0.0, dt)
            self._yaw_target = None
            if self._u >= self._rtl_alt_now - 0.5:
                self._rtl_phase = "return"
        elif ph == "return":
            d = self._fly_to((0.0, 0.0, self._rtl_alt_now), self._nav_speed, dt)
            if d < 1.0 and math.hypot(self._ve, self._vn) < 0.3:
                self._rtl_phase = "loiter"
                self._rtl_loiter_end = self._tb + p.rtl_loit_time
        elif ph == "loiter":
            self._fly_to((0.0, 0.0, self._rtl_alt_now), self._nav_speed, dt)
            if self._tb >= self._rtl_loiter_end:
                self._rtl_phase = "land"
        else:
            self._fly_to((0.0, 0.0, 0.0), self._nav_speed, dt, descend_to_ground=True)

    def _touchdown(self):
        self._u = 0.0
        self._ve = self._vn = self._vu = 0.0
        self._landed = True
        self._target = None
        self._rtl_phase = None
        if self._armed:
            self._arm_t = self._tb  # the auto-disarm timer restarts on the ground
            if self._mode in (LAND, RTL):
                self._disarm("landed")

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
        self.events.append((self._tb, int(severity), text))
        self._send(self._mav.statustext_encode(severity, text[:50].encode("ascii", "replace"), 0, 0))

    def _ack(self, command, result, src, text=""):
        if text:
            self._statustext(M.MAV_SEVERITY_CRITICAL if result != M.MAV_RESULT_ACCEPTED else M.MAV_SEVERITY_INFO,
                             text)
        self.counters[f"ack_{result}"] += 1
        self._send(self._mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))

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

    def _send_message(self, mid: int):
        mav = self._mav
        tb_ms = int(round(self._tb * 1000)) & 0xFFFFFFFF
        lat0, lon0, alt0, _ = self.home
        gps = self._gps_ok()
        origin = self._tb >= self.params.gps_fix_delay_s
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self._mode in GPS_MODES:
                base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
            if self._armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = M.MAV_STATE_ACTIVE if self._armed else M.MAV_STATE_STANDBY
            msg = mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self._mode, status)
        elif mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            e, n, u = self._pos_est()
            if origin:
                lat, lon = int(round((lat0 + n / self._m_lat) * 1e7)), int(round((lon0 + e / self._m_lon) * 1e7))
            else:
                lat = lon = 0
            msg = mav.global_position_int_encode(
                tb_ms, lat, lon, int(round((alt0 + u) * 1000)), int(round(u * 1000)),
                int(round(self._vn * 100)), int(round(self._ve * 100)), int(round(-self._vu * 100)),
                int(round(self._yaw * 100)) % 36000)
        elif mid == M.MAVLINK_MSG_ID_ATTITUDE:
            yaw = math.radians(_wrap180(self._yaw))
            msg = mav.attitude_encode(tb_ms, math.radians(self._roll), math.radians(self._pitch), yaw, 0.0, 0.0,
                                      math.radians(self._yaw_rate_now))
        elif mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            if gps:
                j = self.params.gps_jitter_m
                e = self._e + self._ge + self._rng.gauss(0, j)
                n = self._n + self._gn + self._rng.gauss(0, j)
                lat, lon = int(round((lat0 + n / self._m_lat) * 1e7)), int(round((lon0 + e / self._m_lon) * 1e7))
                gs = math.hypot(self._ve, self._vn)
                cog = int(round(math.degrees(math.atan2(self._ve, self._vn)) * 100)) % 36000 if gs > 0.2 else 0
                msg = mav.gps_raw_int_encode(int((self._unix_epoch + self._tb) * 1e6), M.GPS_FIX_TYPE_3D_FIX, lat,
                                             lon, int(round((alt0 + self._u + self._gu) * 1000)), 70, 120,
                                             int(round(gs * 100)), cog, self.params.satellites)
            else:
                msg = mav.gps_raw_int_encode(int(self._tb * 1e6), M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 9999, 9999, 0, 0,
                                             0)
        elif mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
                       M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE |
                       M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
            health = sensors if gps else sensors & ~M.MAV_SYS_STATUS_SENSOR_GPS
            msg = mav.sys_status_encode(sensors, sensors, health, 200, int(self._voltage() * 1000),
                                        int(self._current_a * 100), int(round(self._battery_pct())), 0, 0, 0, 0,
                                        0, 0)
        elif mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            unix = int((self._unix_epoch + self._tb) * 1e6) if origin else 0
            msg = mav.system_time_encode(unix, tb_ms)
        elif mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            e, n, u = self._pos_est()
            msg = mav.local_position_ned_encode(tb_ms, n, e, -u, self._vn, self._ve, -self._vu)
        elif mid == M.MAVLINK_MSG_ID_VFR_HUD:
            gs = math.hypot(self._ve, self._vn)
            thr = int(min(100, self._current_a / self.params.hover_current_a * 45)) if self._armed else 0
            msg = mav.vfr_hud_encode(gs, gs, int(self._yaw) % 360, thr, alt0 + self._u, self._vu)
        elif mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            msg = mav.home_position_encode(int(round(lat0 * 1e7)), int(round(lon0 * 1e7)), int(round(alt0 * 1000)),
                                           0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                           int((self._unix_epoch + self._tb) * 1e6))
        elif mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            if self._landed:
                ls = M.MAV_LANDED_STATE_ON_GROUND
            elif self._takeoff_alt is not None:
                ls = M.MAV_LANDED_STATE_TAKEOFF
            elif self._mode == LAND or self._rtl_phase == "land":
                ls = M.MAV_LANDED_STATE_LANDING
            else:
                ls = M.MAV_LANDED_STATE_IN_AIR
            msg = mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, ls)
        elif mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                    M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                    M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT |
                    M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            ver = (4 << 24) | (5 << 16) | (7 << 8) | 255
            msg = mav.autopilot_version_encode(caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)
        else:
            return
        self._send(msg)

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
            return
        if not self._for_us(m):
            self.counters["rx_not_for_us"] += 1
            return
        if typ == "COMMAND_LONG":
            self._command(m.command, [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7], src)
        elif typ == "COMMAND_INT":
            self._command(m.command, [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z], src)
        elif typ == "SET_POSITION_TARGET_GLOBAL_INT":
            self._position_target(m)
        elif typ == "SET_MODE":
            if m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                ok, text = self._set_mode(int(m.custom_mode))
                self._ack(M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED, src, text)
            else:
                self._ack(M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_UNSUPPORTED, src)
        elif typ == "REQUEST_DATA_STREAM":
            groups = list(DATA_STREAMS) if m.req_stream_id == 0 else [m.req_stream_id]
            for gid in groups:
                for mid in DATA_STREAMS.get(gid, ()):
                    on = m.start_stop and m.req_message_rate > 0
                    self._streams[mid] = max(1.0 / m.req_message_rate, self.dt) if on else None
                    self._next_due.pop(mid, None)
        elif typ == "PARAM_REQUEST_LIST":
            names = list(PARAMS)
            for i, name in enumerate(names):
                self._send_param(name, i, len(names))
        elif typ == "PARAM_REQUEST_READ":
            names = list(PARAMS)
            pid = m.param_id.decode() if isinstance(m.param_id, bytes) else str(m.param_id)
            if 0 <= m.param_index < len(names):
                pid = names[m.param_index]
            if pid in PARAMS:
                self._send_param(pid, names.index(pid), len(names))
        elif typ == "PARAM_SET":
            pid = m.param_id.decode() if isinstance(m.param_id, bytes) else str(m.param_id)
            if pid in PARAMS:
                attr, scale, writable = PARAMS[pid]
                if writable and math.isfinite(m.param_value) and m.param_value >= 0:
                    setattr(self.params, attr, float(m.param_value) * scale)
                names = list(PARAMS)
                self._send_param(pid, names.index(pid), len(names))
        elif typ == "MISSION_REQUEST_LIST":
            self._send(self._mav.mission_count_encode(src[0], src[1], 0, getattr(m, "mission_type", 0)))
        else:
            self.counters["rx_ignored"] += 1

    def _send_param(self, name, index, count):
        attr, scale, _ = PARAMS[name]
        val = float(self.sysid) if attr is None else getattr(self.params, attr) / scale
        self._send(self._mav.param_value_encode(name.encode(), val, M.MAV_PARAM_TYPE_REAL32, count, index))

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
                res, text = self._arm()
                self._ack(cmd, res, src, text)
            else:
                if not self._armed:
                    self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
                elif not self._landed and int(p[1]) != FORCE_DISARM:
                    self._ack(cmd, R.MAV_RESULT_FAILED, src, "Disarm: vehicle is flying")
                else:
                    self._disarm("commanded")
                    self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_NAV_TAKEOFF:
            res, text = self._takeoff(float(p[6]))
            self._ack(cmd, res, src, text)
        elif cmd == R.MAV_CMD_DO_CHANGE_SPEED:
            kind, v = int(p[0]), float(p[1])
            if not (math.isfinite(v) and v > 0):
                self._ack(cmd, R.MAV_RESULT_FAILED, src)
            elif kind in (0, 1):
                self._nav_speed = v
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            elif kind == 2:
                self._speed_up = v
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            elif kind == 3:
                self._speed_dn = v
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            else:
                self._ack(cmd, R.MAV_RESULT_FAILED, src)
        elif cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, iv = int(p[0]), float(p[1])
            if mid not in STREAMABLE or not math.isfinite(iv):
                self._ack(cmd, R.MAV_RESULT_DENIED, src)
                return
            if iv < 0:
                self._streams[mid] = None
            elif iv == 0:
                self._streams[mid] = (1.0 if mid == M.MAVLINK_MSG_ID_HEARTBEAT else
                                      (1.0 / self.params.default_stream_hz if mid in DEFAULT_STREAMS and
                                       self.params.default_stream_hz > 0 else None))
            else:
                self._streams[mid] = max(iv / 1e6, self.dt)
            self._next_due.pop(mid, None)
            self.counters["stream_requests"] += 1
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            iv = self._streams.get(mid)
            self._send(self._mav.message_interval_encode(mid, int(iv * 1e6) if iv else -1))
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
        elif cmd == R.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0])
            if mid in ONE_SHOT:
                self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
                self._send_message(mid)
            else:
                self._ack(cmd, R.MAV_RESULT_DENIED, src)
        elif cmd == R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            self._send_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif cmd == R.MAV_CMD_GET_HOME_POSITION:
            self._ack(cmd, R.MAV_RESULT_ACCEPTED, src)
            self._send_message(M.MAVLINK_MSG_ID_HOME_POSITION)
        elif cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ok, text = self._set_mode(RTL)
            self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED, src, text)
        elif cmd == R.MAV_CMD_NAV_LAND:
            ok, text = self._set_mode(LAND)
            self._ack(cmd, R.MAV_RESULT_ACCEPTED if ok else R.MAV_RESULT_FAILED, src, text)
        else:
            self._ack(cmd, R.MAV_RESULT_UNSUPPORTED, src)

    def _position_target(self, m):
        self.counters["targets_received"] += 1
        lat, lon, alt = m.lat_int / 1e7, m.lon_int / 1e7, float(m.alt)
        rec = {"t_boot": self._tb, "lat": lat, "lon": lon, "alt_m": alt, "frame": int(m.coordinate_frame),
               "type_mask": int(m.type_mask), "yaw": float(m.yaw), "accepted": False, "reason": ""}
        self.received_targets.append(rec)
        if self._mode != GUIDED:
            rec["reason"] = "not in GUIDED"
        elif not self._armed or self._landed:
            rec["reason"] = "not flying"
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
        if rec["reason"]:
            self.counters["targets_ignored"] += 1
            return
        if m.coordinate_frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            alt -= self.home[2]
        e = (lon - self.home[1]) * self._m_lon
        n = (lat - self.home[0]) * self._m_lat
        self._target = (e, n, alt)
        self._takeoff_alt = None
        if not (m.type_mask & 1024) and math.isfinite(m.yaw):
            self._yaw_target = math.degrees(m.yaw) % 360.0
            self._face_target = False
        else:
            self._yaw_target = None
            self._face_target = True
        rec["accepted"] = True
        self.counters["targets_accepted"] += 1

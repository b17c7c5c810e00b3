"""The copter itself: ArduCopter 4.5.6's state, physics and rules as a ground station sees them (pure Python).

This is the vehicle half of the emulator; :mod:`afar_blocks.sim.vehicle` puts it on a MAVLink socket. Every
timing and rule here was measured on ArduCopter 4.5.6 SITL (``../shared/data/ardupilot-sitl/``, the
``gcs-guided-check``, ``afar-sim-mission``, ``fence`` and ``gcs-failsafe`` captures):

- readiness after boot (:data:`BOOT_TIMELINE`, scaled by ``VehicleParams.ready_delay_s``, 40.1 s as SITL):
  system_status ACTIVE while initialising (~2 s), GPS detected (8.3 s), EKF origin set (18.5 s: GPS_GLOBAL_ORIGIN
  and HOME_POSITION), the basic pre-arm checks pass (22 s: MAV_SYS_STATUS_PREARM_CHECK healthy in a mode that
  needs no position), "EKF3 IMU0 is using GPS" (40.1 s: EKF_STATUS_REPORT with EKF_POS_HORIZ_ABS and
  EKF_PRED_POS_HORIZ_ABS, no EKF_CONST_POS_MODE; the prearm bit in GUIDED or with the fence on);
- arming refused before that with MAV_RESULT_FAILED and ArduPilot's "Arm: ..." texts, a "PreArm: ..." text
  every 30 s while the checks fail; any mode change accepted while disarmed (ArduCopter skips the mode checks
  then and relies on the arming checks);
- take-off after a motor spool-up (``takeoff_delay_s``), climb at WPNAV_SPEED_UP; system_status ACTIVE once
  off the ground; landing: "SIM Hit ground", the land detector, "Disarming motors" ``land_detect_s`` later;
- the fence (FENCE_ENABLE/TYPE/ACTION/ALT_MAX/RADIUS and polygons uploaded with the mission protocol): a GUIDED
  target outside it is silently refused; a breach switches to RTL (or LAND) with "Fence Breached" and suspends
  the checks for 10 s (ArduCopter's manual recovery);
- the GCS failsafe (FS_GCS_ENABLE, FS_GCS_TIMEOUT, heartbeats from SYSID_MYGCS): "GCS Failsafe", RTL,
  system_status CRITICAL, then "GCS Failsafe Cleared" when the heartbeats come back.

Physics are deterministic: fixed steps of ``1/physics_hz`` s of mission time, seeded noise.
"""
from __future__ import annotations

import collections
import math
import random
from dataclasses import asdict, dataclass, fields, replace

from ..core.field import AFAR_LAUNCH
from ..core.geodesy import metres_per_degree
from ..core.mavlink_transport import mavlink2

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
FORCE_DISARM = 21196

# EKF_STATUS_REPORT flags seen in the captures: 0x400 while initialising, 0xa7 (attitude, velocities, vertical
# position, constant-position mode) until the EKF uses the GPS, then 0x33f (horizontal position absolute and
# relative, predicted too)
EKF_INIT = M.EKF_UNINITIALIZED
EKF_NO_GPS = (M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_VELOCITY_VERT | M.EKF_POS_VERT_ABS |
              M.EKF_CONST_POS_MODE)
EKF_GPS = (M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_VELOCITY_VERT | M.EKF_POS_HORIZ_REL |
           M.EKF_POS_HORIZ_ABS | M.EKF_POS_VERT_ABS | M.EKF_PRED_POS_HORIZ_REL | M.EKF_PRED_POS_HORIZ_ABS)

# What ArduCopter 4.5.6 SITL does after boot, as fractions of the time it took to use the GPS (40.1 s in
# gcs-guided-check; 40.9, 40.9 and 39.4 s in the other three captures): (fraction, stage, texts)
BOOT_TIMELINE = (
    (0.009, "baro", ("Barometer 1 calibration complete", "Barometer 2 calibration complete")),
    (0.023, "ready", ("ArduPilot Ready", "AHRS: DCM active")),
    (0.050, "init", ()),                       # system_status ACTIVE -> STANDBY, EKF_STATUS_REPORT starts
    (0.073, "ekf", ("EKF3 IMU0 initialised", "EKF3 IMU1 initialised", "AHRS: EKF3 active")),
    (0.106, "align", ("EKF3 IMU0 tilt alignment complete", "EKF3 IMU1 tilt alignment complete",
                      "EKF3 IMU0 MAG0 initial yaw alignment complete",
                      "EKF3 IMU1 MAG0 initial yaw alignment complete")),
    (0.206, "gps", ("GPS 1: detected as u-blox at 230400 baud",)),
    (0.461, "origin", ("EKF3 IMU0 origin set", "Field Elevation Set: 0m", "EKF3 IMU1 origin set")),
    (0.550, "prearm", ()),                     # gyros/accels consistent: the basic pre-arm checks pass
    (1.000, "ekf_gps", ("EKF3 IMU0 is using GPS", "EKF3 IMU1 is using GPS")),
)
STAGES = {name: frac for frac, name, _ in BOOT_TIMELINE}
PREARM_PERIOD_S = 30.0   # ArduPilot repeats the failing pre-arm check every 30 s (first ~29 s after boot)
FENCE_RECOVERY_S = 10.0  # checks suspended after a breach's own mode change (AC_Fence manual recovery)
BREACH_MINALT, BREACH_MAXALT, BREACH_BOUNDARY = 1, 2, 3  # FENCE_BREACH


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
    gps_fix_delay_s: float = 0.0   # no 3D fix before this (on top of the boot timeline's GPS detection)
    ekf_failsafe_s: float | None = None  # land after this long without GPS in flight (ArduCopter's EKF
    #                                      failsafe); None: keep flying on dead reckoning
    physics_hz: float = 50.0
    default_stream_hz: float = 0.0  # position/attitude/status streams before any request (SITL: none)
    satellites: int = 10           # GPS_RAW_INT satellites_visible (SITL: 10, fix type 6)
    # readiness after boot: the EKF uses the GPS this long after boot (40.1 s in SITL); the other stages of
    # BOOT_TIMELINE scale with it; 0: ready at once
    ready_delay_s: float = 40.1
    takeoff_delay_s: float = 3.8   # NAV_TAKEOFF accepted -> leaves the ground (spool-up; SITL: 19.6 s to 38 m)
    brake_accel: float = 3.6       # deceleration when a failsafe or breach stops the copter (SITL: 12.6 m
    #                                overshoot from 9.5 m/s at the fence breach)
    land_detect_s: float = 2.0     # touchdown -> land detector -> "Disarming motors" (2.06-2.08 s in SITL)
    # fence (SITL's copter.parm values) and GCS failsafe
    fence_enable: int = 0          # FENCE_ENABLE
    fence_type: int = 7            # FENCE_TYPE: bit 0 alt max, bit 1 circle, bit 2 polygon
    fence_action: int = 1          # FENCE_ACTION: 0 report, 1 RTL (LAND without position), 2 LAND
    fence_alt_max: float = 100.0   # FENCE_ALT_MAX, m
    fence_alt_min: float = -10.0   # FENCE_ALT_MIN, m
    fence_margin: float = 2.0      # FENCE_MARGIN, m
    fence_radius: float = 150.0    # FENCE_RADIUS, m (SITL's copter.parm; ArduPilot's own default is 300)
    fs_gcs_enable: int = 0         # FS_GCS_ENABLE: 0 off, 1 RTL, 5 LAND (others: RTL)
    fs_gcs_timeout: float = 5.0    # FS_GCS_TIMEOUT, s
    sysid_mygcs: int = 255         # SYSID_MYGCS: whose heartbeats are the ground station's


@dataclass(frozen=True)
class ParamSpec:
    attr: str | None      # VehicleParams field (None: computed)
    scale: float          # SI value = wire value * scale
    writable: bool
    mav_type: int         # MAV_PARAM_TYPE of the parameter in ArduPilot


_R32, _I8, _I16, _I32 = (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16,
                         M.MAV_PARAM_TYPE_INT32)
PARAMS = {"WPNAV_SPEED": ParamSpec("wpnav_speed", 0.01, True, _R32),
          "WPNAV_ACCEL": ParamSpec("wpnav_accel", 0.01, True, _R32),
          "WPNAV_SPEED_UP": ParamSpec("speed_up", 0.01, True, _R32),
          "WPNAV_SPEED_DN": ParamSpec("speed_dn", 0.01, True, _R32),
          "LAND_SPEED": ParamSpec("land_speed", 0.01, True, _I16),
          "LAND_ALT_LOW": ParamSpec("land_alt_low", 0.01, True, _I16),
          "RTL_ALT": ParamSpec("rtl_alt", 0.01, True, _I32),
          "RTL_LOIT_TIME": ParamSpec("rtl_loit_time", 0.001, True, _I32),
          "RTL_SPEED": ParamSpec("rtl_speed", 0.01, True, _I16),
          "DISARM_DELAY": ParamSpec("disarm_delay", 1.0, True, _I8),
          "ATC_SLEW_YAW": ParamSpec("yaw_rate", 0.01, True, _R32),
          "BATT_CAPACITY": ParamSpec("battery_mah", 1.0, True, _I32),
          "FENCE_ENABLE": ParamSpec("fence_enable", 1.0, True, _I8),
          "FENCE_TYPE": ParamSpec("fence_type", 1.0, True, _I8),
          "FENCE_ACTION": ParamSpec("fence_action", 1.0, True, _I8),
          "FENCE_ALT_MAX": ParamSpec("fence_alt_max", 1.0, True, _R32),
          "FENCE_ALT_MIN": ParamSpec("fence_alt_min", 1.0, True, _R32),
          "FENCE_MARGIN": ParamSpec("fence_margin", 1.0, True, _R32),
          "FENCE_RADIUS": ParamSpec("fence_radius", 1.0, True, _R32),
          "FENCE_TOTAL": ParamSpec(None, 1.0, False, _I8),
          "FS_GCS_ENABLE": ParamSpec("fs_gcs_enable", 1.0, True, _I8),
          "FS_GCS_TIMEOUT": ParamSpec("fs_gcs_timeout", 1.0, True, _R32),
          "SYSID_MYGCS": ParamSpec("sysid_mygcs", 1.0, True, _I16),
          "SYSID_THISMAV": ParamSpec(None, 1.0, False, _I16)}
_INT_FIELDS = {f.name for f in fields(VehicleParams) if f.type in ("int", int)}
_DEFAULTS = VehicleParams()


def param_default(name: str):
    spec = PARAMS[name]
    return None if spec.attr is None else getattr(_DEFAULTS, spec.attr) / spec.scale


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


def inside_polygon(e: float, n: float, poly) -> bool:
    """Even-odd rule: is (e, n) inside the polygon of (e, n) vertices?"""
    inside = False
    k = len(poly)
    for i in range(k):
        (e1, n1), (e2, n2) = poly[i], poly[(i + 1) % k]
        if (n1 > n) != (n2 > n) and e < e1 + (n - n1) * (e2 - e1) / (n2 - n1):
            inside = not inside
    return inside


class Copter:
    """ArduCopter's state, physics and rules (see the module docstring). No sockets, no thread.

    Hooks a server overrides: :meth:`_statustext` (a text to send), :meth:`_announce` (``"origin"`` or
    ``"home"``: GPS_GLOBAL_ORIGIN and HOME_POSITION are due).
    """

    def _init_copter(self, home, seed, params: VehicleParams | None, history_s: float, param_overrides: dict):
        p = params if params is not None else VehicleParams()
        bad = [k for k in param_overrides if k not in {f.name for f in fields(VehicleParams)}]
        if bad:
            raise ValueError(f"unknown vehicle parameter(s): {', '.join(bad)}")
        self.params = replace(p, **param_overrides)
        for name in _INT_FIELDS:  # parameters ArduPilot holds as integers (FENCE_TYPE is a bit mask)
            v = getattr(self.params, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"{name} must be a number, got {v!r}")
            setattr(self.params, name, int(round(v)))
        if not self.params.physics_hz > 0:
            raise ValueError("physics_hz must be positive")
        for name in ("ready_delay_s", "takeoff_delay_s", "land_detect_s"):
            v = getattr(self.params, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if len(home) == 3:
            home = (*home, 0.0)
        lat0, lon0, alt0, hdg0 = (float(v) for v in home)
        if not (math.isfinite(lat0) and math.isfinite(lon0) and -90 < lat0 < 90 and -180 <= lon0 <= 180
                and math.isfinite(alt0) and math.isfinite(hdg0)):
            raise ValueError(f"bad home {home!r}: expected LAT,LON,ALT,HEADING")
        self.home = (lat0, lon0, alt0, hdg0 % 360.0)
        self._m_lat, self._m_lon = metres_per_degree(lat0)
        self._rng = random.Random(seed)
        self.seed = seed
        self.dt = 1.0 / self.params.physics_hz
        self.events = collections.deque(maxlen=5000)  # (t_boot, severity, text) of every STATUSTEXT
        self.counters = collections.Counter()
        self._history = collections.deque(maxlen=max(10, int(history_s * self.params.physics_hz)))
        self.fence_items = []    # the fence as uploaded: MISSION_ITEM_INT fields (read back unchanged)
        self._fence_zones = []   # (kind, geometry) in ENU metres about home
        self._reset_vehicle()

    # -- hooks -----------------------------------------------------------------------------------------------
    def _statustext(self, severity, text):
        self.events.append((self._tb, int(severity), text))

    def _announce(self, what: str):
        pass

    # -- readiness -------------------------------------------------------------------------------------------
    def _stage_t(self, stage: str) -> float:
        return STAGES[stage] * self.params.ready_delay_s

    def _reached(self, stage: str) -> bool:
        return self._tb + self._boot_skip_s >= self._stage_t(stage)

    def skip_readiness(self) -> None:
        """Make the copter ready now, as if its boot were over (GPS, EKF origin, pre-arm checks, EKF using the
        GPS), without moving its clock: for offline missions that do not model a ground station's wait."""
        with self._lock:
            self._boot_skip_s = max(self._boot_skip_s, self.params.ready_delay_s)
            self._boot_step()

    def _gps_ok(self) -> bool:
        return (self._tb + self._boot_skip_s >= self.params.gps_fix_delay_s and self._reached("gps")
                and self._tb >= self._drop_until)

    def _origin_set(self) -> bool:
        return self._origin_t is not None

    def ekf_flags(self) -> int:
        if not self._reached("init"):
            return EKF_INIT
        if self._ekf_uses_gps and self._gps_ok():
            return EKF_GPS
        if self._ekf_uses_gps:  # GPS lost after the EKF used it: dead reckoning, no absolute position
            return EKF_GPS & ~(M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_ABS)
        return EKF_NO_GPS

    def position_ok(self) -> bool:
        """The EKF has an absolute horizontal position (what GUIDED, RTL and the fence need)."""
        f = self.ekf_flags()
        return bool(f & M.EKF_POS_HORIZ_ABS) and not f & M.EKF_CONST_POS_MODE

    def _needs_position(self) -> bool:
        return self._mode in GPS_MODES or self.fence_enabled

    def prearm_failures(self) -> list[str]:
        """ArduCopter's failing pre-arm checks for the current mode, first first (empty: ready to arm)."""
        out = []
        if not self._reached("prearm"):
            out.append("Gyros inconsistent")
        if not self._origin_set():
            out.append("AHRS: waiting for home")
        elif not self._gps_ok():
            out.append("Need 3D Fix")
        elif self._needs_position() and not self.position_ok():
            out.append("Fence enabled, need position estimate" if self.fence_enabled and self._mode not in
                       GPS_MODES else "Need Position Estimate")
        if self._battery_pct() < 10.0:
            out.append("Battery 1 below minimum arming capacity")
        if self._gcs_failsafe:
            out.append("GCS failsafe on")
        return out

    def prearm_ok(self) -> bool:
        return not self.prearm_failures()

    def _boot_step(self):
        while self._boot_next < len(BOOT_TIMELINE) and self._reached(BOOT_TIMELINE[self._boot_next][1]):
            _, stage, texts = BOOT_TIMELINE[self._boot_next]
            self._boot_next += 1
            if stage == "origin":
                continue  # the origin needs a fix: set below
            if stage == "ekf_gps":
                continue
            for t in texts:
                self._statustext(M.MAV_SEVERITY_INFO, t)
        if self._origin_t is None and self._reached("origin") and self._gps_ok():
            self._origin_t = self._tb
            for t in BOOT_TIMELINE[[s for _, s, _ in BOOT_TIMELINE].index("origin")][2]:
                self._statustext(M.MAV_SEVERITY_INFO, t)
            self._announce("origin")
        if not self._ekf_uses_gps and self._origin_t is not None and self._reached("ekf_gps") and self._gps_ok():
            self._ekf_uses_gps = True
            for t in BOOT_TIMELINE[-1][2]:
                self._statustext(M.MAV_SEVERITY_INFO, t)
        if self._armed:  # reported only while disarmed: the next one a period after the disarm
            self._prearm_report_t = max(self._prearm_report_t, self._tb + PREARM_PERIOD_S)
        elif self._tb >= self._prearm_report_t:
            self._prearm_report_t = self._tb + PREARM_PERIOD_S
            fails = self.prearm_failures()
            if fails:
                self._statustext(M.MAV_SEVERITY_CRITICAL, "PreArm: " + fails[0])

    def system_status(self) -> int:
        if not self._reached("init"):
            return M.MAV_STATE_ACTIVE
        if self._gcs_failsafe:
            return M.MAV_STATE_CRITICAL
        # ACTIVE from leaving the ground until the land detector calls it landed (1.6 s after touchdown in SITL,
        # 0.4 s before the disarm)
        if self._armed and (not self._landed or (self._land_detect_at is not None and
                                                 self._tb < self._land_detect_at - 0.2 * self.params.land_detect_s)):
            return M.MAV_STATE_ACTIVE
        return M.MAV_STATE_STANDBY

    # -- the public state ------------------------------------------------------------------------------------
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
            self._takeoff_at = None
            self._rtl_phase = None
            self._mode = code
            airborne = self._u > 0.5
            self._landed = not airborne
            self._armed = bool(airborne if armed is None else armed)
            self._arm_t = self._tb if self._armed else None
            self._target = (self._e, self._n, self._u) if airborne else None
            self._guided_target = None
            if code == RTL:
                self._rtl_phase = "climb"
                self._rtl_alt_now = max(self._u, self.params.rtl_alt)
            if airborne:  # a vehicle in flight has long been ready
                self._boot_skip_s = max(self._boot_skip_s, self.params.ready_delay_s, self.params.gps_fix_delay_s)
                self._boot_step()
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

    @property
    def t_boot(self) -> float:
        return self._tb

    # -- vehicle state ---------------------------------------------------------------------------------------
    def _reset_vehicle(self):
        p = self.params
        self._tb = 0.0                   # time since boot (physics time)
        self._clock_t0 = self.clock.now()
        self._t_clock = self._clock_t0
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
        self._land_detect_at = None      # touchdown seen: the land detector confirms at this time
        self._target = None              # (e, n, u) position target in the active mode
        self._guided_target = None       # (lat_e7, lon_e7, alt above home) of the GUIDED target taken
        self._face_target = False
        self._nav_speed = p.wpnav_speed
        self._speed_up, self._speed_dn = p.speed_up, p.speed_dn
        self._rtl_phase = None
        self._rtl_alt_now = p.rtl_alt
        self._rtl_loiter_end = None
        self._takeoff_alt = None
        self._takeoff_at = None          # take-off accepted: the motors spool up until then
        self._used_mah = 0.0
        self._current_a = 0.5
        self._ge = self._gn = self._gu = 0.0
        self._dr_e = self._dr_n = 0.0
        self._dr_v = (0.0, 0.0)
        self._drop_until = -1.0
        self._drop_start_t = 0.0
        self._fix_reported = None
        self._ekf_failsafe_done = False
        self._boot_next = 0
        self._boot_skip_s = 0.0          # skip_readiness(): the boot timeline counts as this much further on
        self._origin_t = None
        self._ekf_uses_gps = False
        self._prearm_report_t = PREARM_PERIOD_S - 1.0
        self._gps_seen = False
        # fence and GCS failsafe
        self._breach = 0                 # FENCE_BREACH type of the breach under way (0: none)
        self._breach_count = 0
        self._breach_time_ms = 0
        self._fence_suspend_until = -1.0
        self._gcs_last_hb = None         # t_boot of the last heartbeat from SYSID_MYGCS
        self._gcs_failsafe = False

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

    def _en(self, lat: float, lon: float):
        return (lon - self.home[1]) * self._m_lon, (lat - self.home[0]) * self._m_lat

    # -- parameters ------------------------------------------------------------------------------------------
    def param_get(self, name: str) -> float:
        spec = PARAMS[name]
        if name == "SYSID_THISMAV":
            return float(self.sysid)
        if name == "FENCE_TOTAL":
            return float(len(self.fence_items) + 2 if self.fence_items else 0)  # what 4.5.6 said for 4 vertices
        return float(getattr(self.params, spec.attr)) / spec.scale

    def param_set(self, name: str, value: float) -> bool:
        """Set a writable parameter from its wire value; False if refused (read-only or not finite)."""
        spec = PARAMS[name]
        if not spec.writable or not math.isfinite(value):
            return False
        v = float(value) * spec.scale
        if spec.attr in _INT_FIELDS:
            v = int(round(v))
        elif v < 0 and spec.attr not in ("fence_alt_min",):
            return False
        setattr(self.params, spec.attr, v)
        return True

    # -- fence -----------------------------------------------------------------------------------------------
    @property
    def fence_enabled(self) -> bool:
        return bool(self.params.fence_enable) and bool(self.params.fence_type)

    def set_fence(self, items) -> str:
        """Replace the fence with these MISSION_ITEM_INT field dicts (command, frame, param1..4, x, y, z).
        Returns "" or why it is refused (the old fence stays)."""
        zones = []
        i = 0
        while i < len(items):
            it = items[i]
            cmd = it["command"]
            if cmd in (M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
                k = int(it["param1"])
                if k < 3 or i + k > len(items) or any(items[j]["command"] != cmd for j in range(i, i + k)):
                    return f"polygon at item {i} has a bad vertex count {k}"
                poly = [self._en(items[j]["x"] / 1e7, items[j]["y"] / 1e7) for j in range(i, i + k)]
                zones.append(("incl" if cmd == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION else "excl", poly))
                i += k
                continue
            if cmd in (M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION):
                if not it["param1"] > 0:
                    return f"circle at item {i} has no radius"
                zones.append(("incl_circle" if cmd == M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION else "excl_circle",
                              (self._en(it["x"] / 1e7, it["y"] / 1e7), float(it["param1"]))))
            elif cmd != M.MAV_CMD_NAV_FENCE_RETURN_POINT:
                return f"item {i}: command {cmd} is not a fence item"
            i += 1
        self.fence_items = [dict(it) for it in items]
        self._fence_zones = zones
        return ""

    def fence_breach_at(self, e: float, n: float, u: float, margin: float = 0.0) -> int:
        """The FENCE_BREACH type a position (ENU about home) would be (0: inside), ``margin`` m inside the
        circle and altitude limits."""
        p = self.params
        if p.fence_type & 1 and u > p.fence_alt_max - margin:
            return BREACH_MAXALT
        if p.fence_type & 2 and math.hypot(e, n) > p.fence_radius - margin:
            return BREACH_BOUNDARY
        if p.fence_type & 4:
            for kind, geo in self._fence_zones:
                if kind == "incl" and not inside_polygon(e, n, geo):
                    return BREACH_BOUNDARY
                if kind == "excl" and inside_polygon(e, n, geo):
                    return BREACH_BOUNDARY
                if kind in ("incl_circle", "excl_circle"):
                    (ce, cn), r = geo
                    d = math.hypot(e - ce, n - cn)
                    if (kind == "incl_circle") == (d > r):
                        return BREACH_BOUNDARY
        return 0

    def _fence_step(self):
        if not (self.fence_enabled and self._armed and not self._landed):
            if not self.fence_enabled:
                self._breach = 0
            return
        if self._tb < self._fence_suspend_until:
            return
        b = self.fence_breach_at(self._e, self._n, self._u)
        if not b:
            self._breach = 0
            return
        if self._breach:
            return  # the same breach, still outside after the recovery: no new action
        self._breach = b
        self._breach_count += 1
        self._breach_time_ms = int(round(self._tb * 1000))
        act = self.params.fence_action
        if act == 0:
            return
        want = LAND if act == 2 or not self.position_ok() else RTL
        if self._mode not in (RTL, LAND) or (want == LAND and self._mode != LAND):
            self._set_mode_forced(want)
            self._fence_suspend_until = self._tb + FENCE_RECOVERY_S
        self._statustext(M.MAV_SEVERITY_NOTICE, "Fence Breached")

    # -- GCS failsafe ----------------------------------------------------------------------------------------
    def gcs_heartbeat(self, sysid: int):
        if int(sysid) == int(self.params.sysid_mygcs):
            self._gcs_last_hb = self._tb

    def _gcs_failsafe_step(self):
        last = self._gcs_last_hb
        if last is None:
            return
        lost = self._tb - last > self.params.fs_gcs_timeout
        if self._gcs_failsafe:
            if not lost:
                self._gcs_failsafe = False
                self._statustext(M.MAV_SEVERITY_WARNING, "GCS Failsafe Cleared")
            return
        if not (lost and self.params.fs_gcs_enable and self._armed):
            return
        self._gcs_failsafe = True
        self._statustext(M.MAV_SEVERITY_WARNING, "GCS Failsafe")
        if self._landed:
            self._disarm()
        elif self._mode not in (RTL, LAND):
            self._set_mode_forced(LAND if self.params.fs_gcs_enable == 5 or not self.position_ok() else RTL)

    # -- modes -----------------------------------------------------------------------------------------------
    def _set_mode(self, mode: int) -> tuple[bool, str]:
        if mode not in KNOWN_MODES:
            return False, f"Mode change failed: mode {mode} unsupported"
        name = MODE_NAMES[mode]
        if mode == AUTO:
            return False, "Mode change to AUTO failed: no mission"
        # ArduCopter skips the mode's checks while disarmed (the arming checks catch it)
        if self._armed and mode in GPS_MODES and not self.position_ok():
            return False, f"Mode change to {name} failed: requires position"
        if mode == self._mode:
            return True, ""
        self._enter_mode(mode)
        if self._armed and self._landed and self._takeoff_at is None and mode in (LAND, RTL):
            self._disarm()
        return True, ""

    def _enter_mode(self, mode: int):
        self._mode = mode
        self._rtl_phase = None
        self._guided_target = None
        if mode not in TAKEOFF_MODES:
            self._takeoff_alt = None
            self._takeoff_at = None
        self._target = self._stopping_point() if not self._landed else None
        self._yaw_target = None
        self._face_target = False
        if mode == GUIDED:
            self._nav_speed = self.params.wpnav_speed  # ArduCopter resets the guided speed on entry
        elif mode == RTL:
            self._nav_speed = self.params.rtl_speed or self.params.wpnav_speed
            self._rtl_phase = "climb"
            self._rtl_alt_now = max(self._u, self.params.rtl_alt)

    def _set_mode_forced(self, mode):
        self._enter_mode(mode)

    def _arm(self) -> tuple[int, list[str]]:
        if self._armed:
            return M.MAV_RESULT_ACCEPTED, []
        if self._mode not in ARMABLE_MODES:
            return M.MAV_RESULT_FAILED, ["Arm: Mode not armable"]
        fails = self.prearm_failures()
        if fails:
            return M.MAV_RESULT_FAILED, ["Arm: " + f for f in fails[:2]]
        self._armed = True
        self._arm_t = self._tb
        self._landed = True
        self._statustext(M.MAV_SEVERITY_INFO, "Arming motors")
        self._announce("home")
        return M.MAV_RESULT_ACCEPTED, []

    def _disarm(self):
        self._armed = False
        self._arm_t = None
        self._takeoff_alt = None
        self._takeoff_at = None
        self._land_detect_at = None
        self._statustext(M.MAV_SEVERITY_INFO, "Disarming motors")

    def _takeoff(self, alt: float) -> tuple[int, str]:
        if self._mode not in TAKEOFF_MODES:
            return M.MAV_RESULT_FAILED, f"Takeoff: not supported in {MODE_NAMES.get(self._mode, self._mode)}"
        if not self._armed:
            return M.MAV_RESULT_FAILED, "Takeoff: vehicle not armed"
        if not self._landed or self._takeoff_at is not None:
            return M.MAV_RESULT_FAILED, ""  # already flying (SITL answers FAILED without a text)
        if not (math.isfinite(alt) and alt > max(self._u, 0.0) + 0.1):
            return M.MAV_RESULT_FAILED, "Takeoff: altitude below current"
        self._takeoff_alt = alt
        self._takeoff_at = self._tb + self.params.takeoff_delay_s
        self._arm_t = self._tb
        self._yaw_target = None
        self._face_target = False
        return M.MAV_RESULT_ACCEPTED, ""

    def _guided_target_ok(self, e: float, n: float, u: float) -> bool:
        """ArduCopter's ModeGuided::set_destination: a destination outside the enabled fence is refused."""
        return not (self.fence_enabled and self.fence_breach_at(e, n, u, self.params.fence_margin))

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
        self._boot_step()
        if self._takeoff_at is not None and self._tb >= self._takeoff_at and self._armed:
            self._takeoff_at = None
            self._landed = False
            self._land_detect_at = None
            if self._guided_target is None:
                self._target = (self._e, self._n, self._takeoff_alt)
            else:  # a GUIDED target taken during the spool-up replaced the take-off
                self._takeoff_alt = None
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
        # the land detector; auto-disarm on the ground
        if self._land_detect_at is not None and self._tb >= self._land_detect_at:
            self._land_detect_at = None
            if self._armed and self._mode in (LAND, RTL):
                self._disarm()
        if (self._armed and self._landed and self._takeoff_at is None and self._arm_t is not None
                and p.disarm_delay > 0 and self._tb - self._arm_t >= p.disarm_delay):
            self._disarm()
        self._fence_step()
        self._gcs_failsafe_step()
        # GPS / EKF errors
        a = math.exp(-dt / max(p.gps_noise_tau_s, 1e-3))
        s = math.sqrt(1 - a * a)
        g = self._rng.gauss
        self._ge = a * self._ge + s * p.gps_noise_m * g(0, 1)
        self._gn = a * self._gn + s * p.gps_noise_m * g(0, 1)
        self._gu = a * self._gu + s * p.alt_noise_m * g(0, 1)
        gps = self._gps_ok()
        if gps:
            self._gps_seen = True
        if self._tb < self._drop_until:
            self._dr_e += self._dr_v[0] * dt
            self._dr_n += self._dr_v[1] * dt
            if (p.ekf_failsafe_s is not None and not self._ekf_failsafe_done and flying
                    and self._mode in GPS_MODES and self._mode != LAND
                    and self._tb - self._drop_start_t >= p.ekf_failsafe_s):
                self._ekf_failsafe_done = True
                self._set_mode_forced(LAND)
                self._statustext(M.MAV_SEVERITY_CRITICAL, "EKF Failsafe: changed to LAND Mode")
        else:
            kd = min(1.0, dt / 2.0)
            self._dr_e -= kd * self._dr_e
            self._dr_n -= kd * self._dr_n
            self._ekf_failsafe_done = False
        if gps != self._fix_reported:
            if self._fix_reported is not None and self._gps_seen and self._tb >= self._stage_t("gps") + dt:
                self._statustext(M.MAV_SEVERITY_WARNING if not gps else M.MAV_SEVERITY_INFO,
                                 "GPS 1: lost fix" if not gps else "GPS 1: 3D fix")
            self._fix_reported = gps
        self._t_clock = self._clock_t0 + self._tb
        self._history.append((self._t_clock, self._e, self._n, self._u, self._vn, self._ve, -self._vu,
                              self._yaw % 360.0, self._roll, self._pitch,
                              (self._armed, MODE_NAMES.get(self._mode, str(self._mode)), self._mode, self._landed,
                               3 if gps else 1, self._battery_pct(), self._voltage())))

    def _rtl_step(self, dt):
        p = self.params
        ph = self._rtl_phase
        if ph == "climb":  # stop first (harder than WPNAV_ACCEL), then climb to RTL_ALT
            if math.hypot(self._ve, self._vn) > 0.05:
                self._accel_h(0.0, 0.0, max(p.brake_accel, p.wpnav_accel), dt)
                self._accel_v(0.0, p.accel_z, dt)
                return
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
        v = -self._vu
        self._u = 0.0
        self._ve = self._vn = self._vu = 0.0
        self._landed = True
        self._target = None
        self._guided_target = None
        self._rtl_phase = None
        if self._armed:
            self._statustext(M.MAV_SEVERITY_INFO, f"SIM Hit ground at {v:.6f} m/s")
            self._arm_t = self._tb  # the auto-disarm timer restarts on the ground
            self._land_detect_at = self._tb + self.params.land_detect_s

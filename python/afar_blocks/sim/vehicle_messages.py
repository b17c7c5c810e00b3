"""What each telemetry message of the emulated ArduCopter says, and which stream group carries it.

:func:`build` turns the state of a :class:`~afar_blocks.sim.copter.Copter` into one MAVLink message (or None when
ArduCopter would not send it yet: EKF_STATUS_REPORT before the EKF starts, LOCAL_POSITION_NED and WIND before it
uses the GPS, FENCE_STATUS while the fence is off, POSITION_TARGET_GLOBAL_INT without a GUIDED/RTL target).
:data:`STREAM_GROUPS` is ArduCopter's REQUEST_DATA_STREAM grouping (GCS_MAVLink_Copter.cpp), which is how the
``gcs-guided-check`` capture got its ~25 message types at 4 Hz from REQUEST_DATA_STREAM(all, 4).
Messages whose content no ground station here reads (RAW_IMU, SCALED_PRESSURE, ...) carry plausible constants.
"""
from __future__ import annotations

import math

from .copter import G as G0, GPS_MODES, LAND, M

ID = {name: getattr(M, "MAVLINK_MSG_ID_" + name) for name in (
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "ATTITUDE", "GLOBAL_POSITION_INT",
    "LOCAL_POSITION_NED", "VFR_HUD", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "EXTENDED_SYS_STATE",
    "EKF_STATUS_REPORT", "FENCE_STATUS", "POSITION_TARGET_GLOBAL_INT", "AUTOPILOT_VERSION", "RAW_IMU",
    "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2", "POWER_STATUS", "MEMINFO",
    "MISSION_CURRENT", "NAV_CONTROLLER_OUTPUT", "SERVO_OUTPUT_RAW", "RC_CHANNELS", "SIMSTATE", "AHRS2", "AHRS",
    "WIND", "TERRAIN_REPORT", "BATTERY_STATUS", "VIBRATION", "ESC_TELEMETRY_1_TO_4")}

# REQUEST_DATA_STREAM stream id -> messages, as ArduCopter 4.5 groups them
STREAM_GROUPS = {
    M.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE",
                                    "SCALED_PRESSURE2"),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "POWER_STATUS", "MEMINFO", "MISSION_CURRENT",
                                        "GPS_RAW_INT", "NAV_CONTROLLER_OUTPUT", "FENCE_STATUS",
                                        "POSITION_TARGET_GLOBAL_INT"),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    M.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW", "RC_CHANNELS"),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE", "SIMSTATE", "AHRS2"),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: ("AHRS", "SYSTEM_TIME", "WIND", "TERRAIN_REPORT", "BATTERY_STATUS",
                               "EKF_STATUS_REPORT", "VIBRATION", "ESC_TELEMETRY_1_TO_4"),
}
STREAM_GROUPS = {gid: tuple(ID[n] for n in names) for gid, names in STREAM_GROUPS.items()}
STREAMABLE = set(ID.values()) - {ID["AUTOPILOT_VERSION"]}
ONE_SHOT = set(ID.values())

# SYS_STATUS bitmasks of ArduCopter 4.5.6 SITL (gcs-guided-check): present / enabled / health before the GPS
# is detected; bits toggled by the vehicle's state are added below
_S = M
SENSORS_PRESENT = 0x5371FC0F
SENSORS_ENABLED = 0x52419C0F
SENSORS_HEALTH = 0x47519C0F
_POS_CONTROL = _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL


def _zero(mid: int, **values):
    """A message of type ``mid`` with every field zero except ``values``."""
    cls = M.mavlink_map[mid]
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    lens = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    kw = {}
    for name in cls.fieldnames:
        n = lens.get(name, 0)
        if types[name] == "char":
            kw[name] = b""
        else:
            kw[name] = [0] * n if n else 0
    kw.update(values)
    return cls(**kw)


def sys_status_bits(v) -> tuple[int, int, int]:
    present, enabled, health = SENSORS_PRESENT, SENSORS_ENABLED, SENSORS_HEALTH
    gps = v._gps_seen
    if gps:
        present |= _S.MAV_SYS_STATUS_SENSOR_GPS
        enabled |= _S.MAV_SYS_STATUS_SENSOR_GPS
        if v._gps_ok():
            health |= _S.MAV_SYS_STATUS_SENSOR_GPS
    if v._origin_set():
        enabled |= _S.MAV_SYS_STATUS_AHRS
        health |= _S.MAV_SYS_STATUS_AHRS
    if v._mode in GPS_MODES:
        enabled |= _POS_CONTROL
        health |= _POS_CONTROL
    if v._armed:
        enabled |= _S.MAV_SYS_STATUS_LOGGING
    if v.fence_enabled:
        enabled |= _S.MAV_SYS_STATUS_GEOFENCE
    if v._breach:
        health &= ~_S.MAV_SYS_STATUS_GEOFENCE
    if v.prearm_ok():
        health |= _S.MAV_SYS_STATUS_PREARM_CHECK
    return present, enabled, health


def build(v, mid: int):
    """The message ``mid`` now from vehicle ``v`` (a VehicleSim), or None if ArduCopter would not send it."""
    mav = v._mav
    tb = v._tb
    tb_ms = int(round(tb * 1000)) & 0xFFFFFFFF
    lat0, lon0, alt0, _ = v.home
    gps = v._gps_ok()
    unix_us = int((v._unix_epoch + tb) * 1e6)
    if mid == ID["HEARTBEAT"]:
        base = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED |
                M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if v._mode in GPS_MODES:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if v._armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, v._mode,
                                    v.system_status())
    if mid == ID["GLOBAL_POSITION_INT"]:
        e, n, u = v._pos_est()
        if v._gps_seen:
            lat, lon = int(round((lat0 + n / v._m_lat) * 1e7)), int(round((lon0 + e / v._m_lon) * 1e7))
        else:
            lat = lon = 0
        return mav.global_position_int_encode(
            tb_ms, lat, lon, int(round((alt0 + u) * 1000)), int(round(u * 1000)),
            int(round(v._vn * 100)), int(round(v._ve * 100)), int(round(-v._vu * 100)),
            int(round(v._yaw * 100)) % 36000)
    if mid == ID["ATTITUDE"]:
        yaw = math.radians((v._yaw + 180.0) % 360.0 - 180.0)
        return mav.attitude_encode(tb_ms, math.radians(v._roll), math.radians(v._pitch), yaw, 0.0, 0.0,
                                   math.radians(v._yaw_rate_now))
    if mid == ID["GPS_RAW_INT"]:
        if gps:
            j = v.params.gps_jitter_m
            e = v._e + v._ge + v._rng.gauss(0, j)
            n = v._n + v._gn + v._rng.gauss(0, j)
            lat, lon = int(round((lat0 + n / v._m_lat) * 1e7)), int(round((lon0 + e / v._m_lon) * 1e7))
            gs = math.hypot(v._ve, v._vn)
            cog = int(round(math.degrees(math.atan2(v._ve, v._vn)) * 100)) % 36000 if gs > 0.2 else 0
            return mav.gps_raw_int_encode(unix_us, M.GPS_FIX_TYPE_RTK_FIXED, lat, lon,
                                          int(round((alt0 + v._u + v._gu) * 1000)), 121, 200, int(round(gs * 100)),
                                          cog, v.params.satellites)
        return mav.gps_raw_int_encode(int(tb * 1e6), M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 0, 0)
    if mid == ID["SYS_STATUS"]:
        present, enabled, health = sys_status_bits(v)
        return mav.sys_status_encode(present, enabled, health, 200, int(v._voltage() * 1000),
                                     int(v._current_a * 100), int(round(v._battery_pct())), 0, 0, 0, 0, 0, 0)
    if mid == ID["SYSTEM_TIME"]:
        return mav.system_time_encode(unix_us if v._gps_seen else 0, tb_ms)
    if mid == ID["LOCAL_POSITION_NED"]:
        if not v._ekf_uses_gps:
            return None
        e, n, u = v._pos_est()
        return mav.local_position_ned_encode(tb_ms, n, e, -u, v._vn, v._ve, -v._vu)
    if mid == ID["VFR_HUD"]:
        gs = math.hypot(v._ve, v._vn)
        thr = int(min(100, v._current_a / v.params.hover_current_a * 45)) if v._armed else 0
        return mav.vfr_hud_encode(gs, gs, int(v._yaw) % 360, thr, alt0 + v._u, v._vu)
    if mid == ID["HOME_POSITION"]:
        if not v._origin_set():
            return None
        hlat, hlon, halt = v.home_reported
        return mav.home_position_encode(int(round(hlat * 1e7)), int(round(hlon * 1e7)), int(round(halt * 1000)),
                                        0.0, 0.0, 0.0, [math.nan] * 4, 0.0, 0.0, 0.0, unix_us)
    if mid == ID["GPS_GLOBAL_ORIGIN"]:
        if not v._origin_set():
            return None
        return mav.gps_global_origin_encode(int(round(lat0 * 1e7)), int(round(lon0 * 1e7)),
                                            int(round(alt0 * 1000)), unix_us)
    if mid == ID["EXTENDED_SYS_STATE"]:
        if v._landed:
            ls = M.MAV_LANDED_STATE_ON_GROUND
        elif v._takeoff_alt is not None:
            ls = M.MAV_LANDED_STATE_TAKEOFF
        elif v._mode == LAND or v._rtl_phase == "land":
            ls = M.MAV_LANDED_STATE_LANDING
        else:
            ls = M.MAV_LANDED_STATE_IN_AIR
        return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, ls)
    if mid == ID["EKF_STATUS_REPORT"]:
        if not v._reached("init"):
            return None
        good = v._ekf_uses_gps and gps
        return mav.ekf_status_report_encode(v.ekf_flags(), 0.02, 0.03 if good else 0.0,
                                            0.05 if good else 0.0, 0.02, 0.0, 0.0)
    if mid == ID["FENCE_STATUS"]:
        if not v.fence_enabled:
            return None
        return mav.fence_status_encode(1 if v._breach else 0, v._breach_count, v._breach, v._breach_time_ms, 0)
    if mid == ID["POSITION_TARGET_GLOBAL_INT"]:
        tgt = v.position_target()
        if tgt is None:
            return None
        lat_e7, lon_e7, alt = tgt
        return mav.position_target_global_int_encode(tb_ms, M.MAV_FRAME_GLOBAL, 0xFDF8, lat_e7, lon_e7, alt,
                                                     0, 0, 0, 0, 0, 0, 0, 0)
    if mid == ID["AUTOPILOT_VERSION"]:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT |
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 |
                M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE)
        ver = (4 << 24) | (5 << 16) | (6 << 8) | 255
        return mav.autopilot_version_encode(caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)
    # the streams no ground station here reads: plausible constants, the position where there is one
    e, n, u = v._pos_est()
    lat_e7 = int(round((lat0 + n / v._m_lat) * 1e7)) if v._gps_seen else 0
    lon_e7 = int(round((lon0 + e / v._m_lon) * 1e7)) if v._gps_seen else 0
    if mid == ID["RAW_IMU"]:
        return _zero(mid, time_usec=int(tb * 1e6), zacc=-1000)
    if mid in (ID["SCALED_IMU2"], ID["SCALED_IMU3"]):
        return _zero(mid, time_boot_ms=tb_ms, zacc=-1000)
    if mid in (ID["SCALED_PRESSURE"], ID["SCALED_PRESSURE2"]):
        return _zero(mid, time_boot_ms=tb_ms, press_abs=1013.25 - 0.12 * u, temperature=3100)
    if mid == ID["POWER_STATUS"]:
        return _zero(mid, Vcc=5000)
    if mid == ID["MEMINFO"]:
        return _zero(mid, brkval=0, freemem=65535, freemem32=131072)
    if mid == ID["MISSION_CURRENT"]:
        return _zero(mid, seq=0, total=0, mission_state=M.MISSION_STATE_NO_MISSION)
    if mid == ID["NAV_CONTROLLER_OUTPUT"]:
        return _zero(mid, nav_roll=v._roll, nav_pitch=v._pitch, nav_bearing=int(v._yaw) % 360,
                     target_bearing=int(v._yaw) % 360)
    if mid == ID["SERVO_OUTPUT_RAW"]:
        pwm = 1500 if v._armed and not v._landed else (1100 if v._armed else 1000)
        return _zero(mid, time_usec=int(tb * 1e6) & 0xFFFFFFFF, servo1_raw=pwm, servo2_raw=pwm, servo3_raw=pwm,
                     servo4_raw=pwm)
    if mid == ID["RC_CHANNELS"]:
        return _zero(mid, time_boot_ms=tb_ms, chancount=16, chan1_raw=1500, chan2_raw=1500, chan3_raw=1000,
                     chan4_raw=1500, rssi=255)
    if mid == ID["SIMSTATE"]:
        return _zero(mid, roll=math.radians(v._roll), pitch=math.radians(v._pitch), yaw=math.radians(v._yaw),
                     zacc=-G0, lat=int(round((lat0 + v._n / v._m_lat) * 1e7)),
                     lng=int(round((lon0 + v._e / v._m_lon) * 1e7)))
    if mid == ID["AHRS2"]:
        if not v._reached("ekf"):
            return None
        return _zero(mid, roll=math.radians(v._roll), pitch=math.radians(v._pitch), yaw=math.radians(v._yaw),
                     altitude=alt0 + u, lat=lat_e7, lng=lon_e7)
    if mid == ID["AHRS"]:
        return _zero(mid, error_rp=0.002, error_yaw=0.002)
    if mid == ID["WIND"]:
        if not v._ekf_uses_gps:
            return None
        return _zero(mid)
    if mid == ID["TERRAIN_REPORT"]:
        return _zero(mid, lat=lat_e7, lon=lon_e7, current_height=u)
    if mid == ID["BATTERY_STATUS"]:
        cells = [int(v._voltage() / v.params.battery_cells * 1000)] * v.params.battery_cells
        cells += [65535] * (10 - len(cells))
        return _zero(mid, id=0, battery_function=M.MAV_BATTERY_FUNCTION_UNKNOWN, type=M.MAV_BATTERY_TYPE_LIPO,
                     temperature=32767, voltages=cells, current_battery=int(v._current_a * 100),
                     current_consumed=int(v._used_mah), energy_consumed=-1,
                     battery_remaining=int(round(v._battery_pct())), voltages_ext=[0, 0, 0, 0])
    if mid == ID["VIBRATION"]:
        return _zero(mid, time_usec=int(tb * 1e6), vibration_x=0.002, vibration_y=0.002, vibration_z=0.002)
    if mid == ID["ESC_TELEMETRY_1_TO_4"]:
        if not v._reached("align"):
            return None
        rpm = 7000 if v._armed and not v._landed else 0
        return _zero(mid, rpm=[rpm] * 4, voltage=[int(v._voltage() * 100)] * 4, count=[0] * 4)
    return None


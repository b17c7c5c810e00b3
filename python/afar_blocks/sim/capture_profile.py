"""Profiles of a MAVLink session, from a SITL capture (.tlog) or from a run against the emulator, comparable.

A session is a list of :class:`Record` (time in seconds, the message, whether the vehicle sent it). The
captures of ``../shared/data/ardupilot-sitl/`` are read with :func:`load_tlog` (pymavlink; each message's
``_timestamp``); a ground-station script run against the emulator records the same (see
:mod:`afar_blocks.sim.gcs_check`). :func:`profile` measures what the conformance tests and the README compare:
the readiness delay (GPS fix >= 3, EKF_STATUS_REPORT absolute position, SYS_STATUS prearm bit, all at once),
the phases and their order, the arm-to-40-m time, the heartbeat states, ACKs, texts, and the rate of every
message type in each phase.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field

from ..core.mavlink_transport import mavlink2 as M

EKF_NEED = M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_ABS
PHASES = ("link", "ready", "guided", "armed", "takeoff", "airborne", "at_alt", "land", "disarmed")


@dataclass(frozen=True)
class Record:
    t: float          # seconds (any origin: the profile works relative to the first vehicle heartbeat)
    msg: object       # a pymavlink message
    from_vehicle: bool


@dataclass
class Profile:
    phases: dict = field(default_factory=dict)        # phase -> time since the first vehicle heartbeat
    heartbeats: list = field(default_factory=list)    # distinct (base_mode, custom_mode, system_status) in order
    acks: list = field(default_factory=list)          # (t, command, result)
    texts: list = field(default_factory=list)         # (t, severity, text)
    rates: dict = field(default_factory=dict)         # window -> {type: Hz}
    windows: dict = field(default_factory=dict)       # window -> (t0, t1)
    types: set = field(default_factory=set)           # every type the vehicle sent

    @property
    def readiness_s(self):
        return self.phases.get("ready")

    def between(self, a: str, b: str):
        ta, tb = self.phases.get(a), self.phases.get(b)
        return None if ta is None or tb is None else tb - ta

    @property
    def arm_to_alt_s(self):
        return self.between("armed", "at_alt")

    @property
    def takeoff_to_alt_s(self):
        return self.between("takeoff", "at_alt")

    def order(self) -> list[str]:
        return [p for p, _ in sorted(self.phases.items(), key=lambda kv: kv[1])]


def load_tlog(path, vehicle_sysid: int = 1) -> list[Record]:
    """The packets of a .tlog (8-byte big-endian microsecond UNIX time before each packet), both directions."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    try:
        while True:
            x = m.recv_match()
            if x is None:
                break
            if x.get_type() == "BAD_DATA":
                continue
            out.append(Record(float(x._timestamp), x, x.get_srcSystem() == vehicle_sysid))
    finally:
        m.close()
    if not out:
        raise ValueError(f"{path}: no MAVLink packets")
    return out


def profile(records, *, alt_m: float = 40.0, alt_frac: float = 0.95, windows=None, t_boot0=None) -> Profile:
    """Measure a session (see the module docstring). Times are seconds since the vehicle booted: ``t_boot0``
    on the records' clock if given (the emulator's), else the first vehicle HEARTBEAT (SITL starts when its
    first client connects on serial0, so its first heartbeat is its boot, within a second).
    ``at_alt`` is the first GLOBAL_POSITION_INT at ``alt_frac * alt_m`` above home after arming. Rate windows:
    ``boot`` (5 s, or 1 s after the streams start if later, .. ready: AHRS2 and ESC_TELEMETRY start ~3 and ~4.8 s
    after boot), ``flight`` (at_alt .. land) and ``landing`` (land .. disarmed), unless
    ``windows`` ({name: (t0, t1)}) is given."""
    recs = [r for r in records]
    hb0 = next((r.t for r in recs if r.from_vehicle and r.msg.get_type() == "HEARTBEAT"), None)
    if hb0 is None:
        raise ValueError("no HEARTBEAT from the vehicle")
    p = Profile()
    ph = p.phases
    if t_boot0 is not None:
        hb0 = float(t_boot0)
    ph["link"] = next(r.t for r in recs if r.from_vehicle and r.msg.get_type() == "HEARTBEAT") - hb0
    fix = ekf = prearm = False
    armed = False
    for r in recs:
        t = r.t - hb0
        m = r.msg
        typ = m.get_type()
        if not r.from_vehicle:
            continue
        p.types.add(typ)
        if typ == "GPS_RAW_INT":
            fix = m.fix_type >= 3
        elif typ == "EKF_STATUS_REPORT":
            ekf = (m.flags & EKF_NEED) == EKF_NEED and not m.flags & M.EKF_CONST_POS_MODE
        elif typ == "SYS_STATUS":
            prearm = bool(m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)
        elif typ == "HEARTBEAT":
            k = (m.base_mode, m.custom_mode, m.system_status)
            if not p.heartbeats or p.heartbeats[-1] != k:
                p.heartbeats.append(k)
            was = armed
            armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if m.custom_mode == 4 and "guided" not in ph:
                ph["guided"] = t
            if armed and "armed" not in ph:
                ph["armed"] = t
            if armed and m.system_status == M.MAV_STATE_ACTIVE and "armed" in ph and "airborne" not in ph:
                ph["airborne"] = t
            if armed and m.custom_mode in (6, 9) and "at_alt" in ph and "land" not in ph:
                ph["land"] = t
            if was and not armed and "disarmed" not in ph:
                ph["disarmed"] = t
        elif typ == "GLOBAL_POSITION_INT":
            if "armed" in ph and "at_alt" not in ph and m.relative_alt >= alt_frac * alt_m * 1000:
                ph["at_alt"] = t
        elif typ == "COMMAND_ACK":
            p.acks.append((t, int(m.command), int(m.result)))
            if m.command == M.MAV_CMD_NAV_TAKEOFF and m.result == M.MAV_RESULT_ACCEPTED and "takeoff" not in ph:
                ph["takeoff"] = t
        elif typ == "STATUSTEXT":
            p.texts.append((t, int(m.severity), m.text))
        if fix and ekf and prearm and "ready" not in ph:
            ph["ready"] = t
    if windows is None:
        windows = {}
        t_streams = next((r.t - hb0 for r in recs if r.from_vehicle and r.msg.get_type() == "SYS_STATUS"), None)
        if "ready" in ph and t_streams is not None:
            windows["boot"] = (max(5.0, t_streams + 1.0), ph["ready"])
        if "at_alt" in ph and "land" in ph:
            windows["flight"] = (ph["at_alt"], ph["land"])
        if "land" in ph and "disarmed" in ph:
            windows["landing"] = (ph["land"], ph["disarmed"])
    p.windows = dict(windows)
    for name, (a, b) in p.windows.items():
        c = collections.Counter(r.msg.get_type() for r in recs if r.from_vehicle and a <= r.t - hb0 < b)
        p.rates[name] = {k: v / (b - a) for k, v in c.items()} if b > a else {}
    return p

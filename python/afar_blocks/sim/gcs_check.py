"""Ground-station scripts written for ArduCopter SITL (plain pymavlink), recording what they see.

They repeat what the clients of the SITL captures (``../shared/data/ardupilot-sitl/``) did, so that a run
against the emulator can be compared with the capture (:mod:`afar_blocks.sim.capture_profile`):

- :func:`guided_check` (``gcs-guided-check``): REQUEST_DATA_STREAM(all, 4), wait for GPS fix, EKF absolute
  position and the prearm bit; GUIDED; arm; take off to 40 m; go 100 m north; LAND; wait for the disarm;
- :func:`fence_check` (``fence``): FENCE_* read and set, the polygon uploaded with the mission protocol and read
  back, the fence enabled; a target outside it sent for 20 s (refused), the fence off for the target to be taken,
  on again: the breach, RTL, landing;
- :func:`failsafe_check` (``gcs-failsafe``): FS_GCS_ENABLE 1, FS_GCS_TIMEOUT 5; in GUIDED flight the heartbeats
  stop until the vehicle has landed and disarmed, then resume.

Each takes a connection string, ``now`` (the session clock: ``time.time`` for SITL, the emulator's clock for
the emulator) and returns ``(records, result)``; ``records`` are :class:`~.capture_profile.Record` of every
message both ways, ``result`` a dict of what happened. Waits are bounded in session seconds and in wall seconds.
``boot_t`` (the vehicle's boot on the ``now`` clock, when known, as for the emulator): messages that carry
time_boot_ms are stamped with it rather than with their arrival, so a script that falls behind reading a sped-up
vehicle still sees the vehicle's own timing.
"""
from __future__ import annotations

import time

from ..core.mavlink_transport import mavlink2 as M
from .capture_profile import EKF_NEED, Record

# The inclusion polygon of the fence capture (the drone box), MISSION_ITEM_INT x/y
FENCE_POLYGON_E7 = ((357268821, -786995383), (357293103, -786995383), (357293103, -786962152),
                    (357268821, -786962152))
M_PER_DEG_LAT = 111_000.0  # enough for targets tens of metres away (the scripts' own arithmetic, as in SITL's)


class CheckFailed(AssertionError):
    pass


class Gcs:
    """A pymavlink ground station (system 255, component 190) that records every message, sends its heartbeat
    at 1 Hz on the session clock and tracks readiness as the SITL scripts do."""

    def __init__(self, conn: str, now=time.time, wall_limit_s: float = 300.0, log=None, boot_t=None):
        from pymavlink import mavutil
        self.now = now
        self.boot_t = boot_t
        self.log = log or (lambda s: None)
        self.m = mavutil.mavlink_connection(conn, source_system=255, source_component=190, autoreconnect=False)
        self.records: list[Record] = []
        self.t0 = now()
        self.wall_end = time.monotonic() + wall_limit_s
        self.heartbeats = True
        self._next_hb = 0.0
        self.fix = self.ekf = self.prearm = False
        self.armed = False
        self.mode = None
        self.status = None
        self.rel_alt = 0.0
        self.lat = self.lon = 0
        self.target_sys, self.target_comp = 1, 1
        self.last = {}

    def t(self) -> float:
        return self.now() - self.t0

    def close(self):
        self.m.close()

    def send(self, msg):
        self.m.mav.send(msg)
        self.records.append(Record(self.now(), msg, False))

    def _pump(self, timeout=0.01):
        if self.heartbeats and self.now() >= self._next_hb:
            self._next_hb = self.now() + 1.0
            self.send(self.m.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        m = self.m.recv_match(blocking=True, timeout=timeout)
        if m is None or m.get_type() == "BAD_DATA":
            return None
        tb = getattr(m, "time_boot_ms", None) if self.boot_t is not None else None
        self.records.append(Record(self.now() if tb is None else self.boot_t + tb / 1000.0, m, True))
        typ = m.get_type()
        self.last[typ] = m
        if typ == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.target_sys = m.get_srcSystem()
            self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self.mode, self.status = m.custom_mode, m.system_status
        elif typ == "GPS_RAW_INT":
            self.fix = m.fix_type >= 3
        elif typ == "EKF_STATUS_REPORT":
            self.ekf = (m.flags & EKF_NEED) == EKF_NEED and not m.flags & M.EKF_CONST_POS_MODE
        elif typ == "SYS_STATUS":
            self.prearm = bool(m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)
        elif typ == "GLOBAL_POSITION_INT":
            self.rel_alt, self.lat, self.lon = m.relative_alt / 1000.0, m.lat, m.lon
        elif typ == "STATUSTEXT":
            self.log(f"[{self.t():7.1f}s] STATUSTEXT: {m.text}")
        return m

    def wait(self, pred, session_s: float, what: str, min_wall_s: float = 3.0):
        """Pump until ``pred(msg or None)`` is true; CheckFailed after ``session_s`` session seconds (and at least
        ``min_wall_s`` wall seconds: a sped-up vehicle's replies still take a scheduler slice to arrive)."""
        t_end = self.now() + session_s
        w_end = time.monotonic() + min_wall_s
        while True:
            m = self._pump()
            if pred(m):
                return m
            if (self.now() > t_end and time.monotonic() > w_end) or time.monotonic() > self.wall_end:
                raise CheckFailed(f"timed out waiting for {what} (session t={self.t():.1f} s)")

    def idle(self, session_s: float, each=None, period: float = 1.0):
        """Pump for ``session_s`` session seconds, calling ``each()`` every ``period``."""
        t_end = self.now() + session_s
        nxt = self.now()
        while self.now() < t_end and time.monotonic() < self.wall_end:
            if each is not None and self.now() >= nxt:
                nxt += period
                each()
            self._pump()

    def command(self, cmd, *params, session_s: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.m.mav.command_long_encode(self.target_sys, self.target_comp, cmd, 0, *p))
        ack = self.wait(lambda m: m is not None and m.get_type() == "COMMAND_ACK" and m.command == cmd, session_s,
                        f"COMMAND_ACK {cmd}")
        return ack.result

    def param(self, name, value=None, session_s: float = 5.0):
        if value is None:
            self.send(self.m.mav.param_request_read_encode(self.target_sys, self.target_comp, name.encode(), -1))
        else:
            self.send(self.m.mav.param_set_encode(self.target_sys, self.target_comp, name.encode(), float(value),
                                                  M.MAV_PARAM_TYPE_REAL32))
        pv = self.wait(lambda m: m is not None and m.get_type() == "PARAM_VALUE" and m.param_id == name,
                       session_s, f"PARAM_VALUE {name}")
        return pv.param_value, pv.param_type

    def start(self):
        self.wait(lambda m: m is not None and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 30,
                  "the first HEARTBEAT")
        self.send(self.m.mav.request_data_stream_encode(self.target_sys, self.target_comp, M.MAV_DATA_STREAM_ALL,
                                                        4, 1))

    def armable(self, session_s: float = 120.0):
        self.log(f"[{self.t():7.1f}s] waiting until armable (GPS fix, EKF using GPS, pre-arm checks)...")
        self.wait(lambda m: self.fix and self.ekf and self.prearm, session_s, "armable")
        self.log(f"[{self.t():7.1f}s] armable")

    def guided_arm_takeoff(self, alt: float = 40.0):
        res = {"guided_ack": self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)}
        res["arm_ack"] = self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if res["arm_ack"] != M.MAV_RESULT_ACCEPTED:
            raise CheckFailed(f"arming refused ({res['arm_ack']})")
        self.wait(lambda m: self.armed, 5, "ARMED")
        res["takeoff_ack"] = self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)
        if res["takeoff_ack"] != M.MAV_RESULT_ACCEPTED:
            raise CheckFailed(f"take-off refused ({res['takeoff_ack']}; armed {self.armed})")
        self.wait(lambda m: self.rel_alt >= 0.95 * alt, 120, f"{0.95 * alt:.0f} m")
        self.log(f"[{self.t():7.1f}s] reached {self.rel_alt:.1f} m")
        return res

    def target(self, north_m: float, alt: float = 40.0):
        """A SET_POSITION_TARGET_GLOBAL_INT ``north_m`` north of home (relative altitude)."""
        home = self.last.get("HOME_POSITION")
        lat0 = home.latitude if home is not None else self.lat
        lon0 = home.longitude if home is not None else self.lon
        lat = lat0 + int(round(north_m / M_PER_DEG_LAT * 1e7))
        self.send(self.m.mav.set_position_target_global_int_encode(
            0, self.target_sys, self.target_comp, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, lat, lon0,
            alt, 0, 0, 0, 0, 0, 0, 0, 0))
        return lat

    def wait_resending(self, north_m: float, pred, session_s: float, what: str):
        """Wait for ``pred()`` while sending the target ``north_m`` north at 1 Hz (as the SITL scripts did)."""
        nxt = [self.now() + 1.0]

        def check(m):
            if self.now() >= nxt[0]:
                nxt[0] += 1.0
                self.target(north_m)
            return pred()

        self.target(north_m)
        return self.wait(check, session_s, what)

    def north_m(self) -> float:
        home = self.last.get("HOME_POSITION")
        return 0.0 if home is None else (self.lat - home.latitude) / 1e7 * M_PER_DEG_LAT

    def wait_disarmed(self, session_s: float = 180.0):
        self.wait(lambda m: not self.armed, session_s, "DISARMED")


def run_on_emulator(script, speedup: float = 10.0, *, wall_limit_s: float = 300.0, log=None, **vehicle_kw):
    """Run ``script`` (one of the checks) against an in-process VehicleSim at ``speedup`` x real time.

    What the vehicle sent is taken where the captures took SITL's, at its socket (``VehicleSim.tap``, on the
    vehicle's clock, before a full socket buffer may drop what a lagging script does not read), and merged with what the script sent (stamped with the vehicle's time when sent): a script
    falling behind on a loaded machine changes nothing measured. DISARM_DELAY defaults to 60 s here: SITL's 10 s
    are one wall second at 10x, which a stalled script can spend between its arming and its take-off (the
    captures' scripts took ~1 s). Returns (profile, result, records, vehicle, wall_s, cpu_s)."""
    from ..core.clock import ScaledClock
    from .capture_profile import profile
    from .vehicle import VehicleSim
    vehicle_kw.setdefault("disarm_delay", 60.0)
    clock = ScaledClock(speedup)
    tapped = []
    w0, c0 = time.monotonic(), time.process_time()
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, **vehicle_kw) as v:
        v.tap = lambda tb, m: tapped.append(Record(v.clock_at_boot + tb, m, True))
        recs, res = script(v.address, now=lambda: v.clock_at_boot + v.t_boot, log=log, wall_limit_s=wall_limit_s)
        v.tap = None
    recs = sorted([r for r in recs if not r.from_vehicle] + tapped, key=lambda r: r.t)
    return (profile(recs, t_boot0=v.clock_at_boot), res, recs, v, time.monotonic() - w0,
            time.process_time() - c0)


def _session(body, conn, now, log, wall_limit_s, boot_t):
    g = Gcs(conn, now, wall_limit_s, log, boot_t)
    res = {}
    try:
        g.start()
        body(g, res)
        res["passed"] = True
        return g.records, res
    finally:
        g.close()


def guided_check(conn: str, now=time.time, log=None, wall_limit_s: float = 300.0, boot_t=None):
    return _session(_guided, conn, now, log, wall_limit_s, boot_t)


def fence_check(conn: str, now=time.time, log=None, wall_limit_s: float = 300.0, boot_t=None):
    return _session(_fence, conn, now, log, wall_limit_s, boot_t)


def failsafe_check(conn: str, now=time.time, log=None, wall_limit_s: float = 300.0, boot_t=None):
    return _session(_failsafe, conn, now, log, wall_limit_s, boot_t)


def _guided(g: Gcs, res: dict):
    g.send(g.m.mav.command_long_encode(g.target_sys, g.target_comp, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200000, 0, 0, 0, 0, 0))
    g.armable()
    res.update(g.guided_arm_takeoff(40.0))
    g.wait(lambda m: "HOME_POSITION" in g.last, 5, "HOME_POSITION")
    t_go = g.t()
    g.wait_resending(100.0, lambda: g.north_m() >= 97.0, 60, "the target 100 m north")
    res["to_target_s"] = g.t() - t_go
    res["land_ack"] = g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
    g.wait_disarmed()


def _fence(g: Gcs, res: dict):
    res["fence_status_ack"] = g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_FENCE_STATUS, 1e6)
    res["params"] = {}
    for name, val in (("FENCE_TYPE", 7), ("FENCE_ALT_MAX", 100), ("FENCE_RADIUS", 300), ("FENCE_ACTION", 1),
                      ("FENCE_MARGIN", 2)):
        before = g.param(name)
        after = g.param(name, val)
        res["params"][name] = (before, after)
    res["params"]["FENCE_ENABLE"] = (g.param("FENCE_ENABLE"), None)
    # upload: MISSION_COUNT, then answer each MISSION_REQUEST with MISSION_ITEM_INT
    n = len(FENCE_POLYGON_E7)
    g.send(g.m.mav.mission_count_encode(g.target_sys, g.target_comp, n, M.MAV_MISSION_TYPE_FENCE))
    res["requests"] = []
    while True:
        m = g.wait(lambda m: m is not None and m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT",
                                                                  "MISSION_ACK"), 5, "MISSION_REQUEST/ACK")
        if m.get_type() == "MISSION_ACK":
            res["upload_ack"] = (m.type, m.mission_type)
            break
        res["requests"].append(m.get_type())
        x, y = FENCE_POLYGON_E7[m.seq]
        g.send(g.m.mav.mission_item_int_encode(g.target_sys, g.target_comp, m.seq, M.MAV_FRAME_GLOBAL,
                                               M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1, n, 0, 0, 0,
                                               x, y, 0, M.MAV_MISSION_TYPE_FENCE))
    # read back
    g.send(g.m.mav.mission_request_list_encode(g.target_sys, g.target_comp, M.MAV_MISSION_TYPE_FENCE))
    cnt = g.wait(lambda m: m is not None and m.get_type() == "MISSION_COUNT", 5, "MISSION_COUNT")
    back = []
    for seq in range(cnt.count):
        g.send(g.m.mav.mission_request_int_encode(g.target_sys, g.target_comp, seq, M.MAV_MISSION_TYPE_FENCE))
        it = g.wait(lambda m: m is not None and m.get_type() == "MISSION_ITEM_INT" and m.seq == seq, 5,
                    f"MISSION_ITEM_INT {seq}")
        back.append((it.x, it.y, it.command, it.frame, it.param1))
    g.send(g.m.mav.mission_ack_encode(g.target_sys, g.target_comp, M.MAV_MISSION_ACCEPTED,
                                      M.MAV_MISSION_TYPE_FENCE))
    res["read_back"] = back
    res["enable_param"] = g.param("FENCE_ENABLE", 1)
    res["enable_ack"] = g.command(M.MAV_CMD_DO_FENCE_ENABLE, 1)
    g.armable()
    res.update(g.guided_arm_takeoff(40.0))
    # phase A: a target 80 m south (outside the polygon) for 20 s: silently refused
    n0 = g.north_m()
    start = len(g.records)
    g.idle(20.0, lambda: g.target(-80.0))
    seen = [r.msg.get_type() for r in g.records[start:] if r.from_vehicle]
    res["refused"] = {"echoes": seen.count("POSITION_TARGET_GLOBAL_INT"), "acks": seen.count("COMMAND_ACK"),
                      "moved_m": abs(g.north_m() - n0), "mode": g.mode}
    # phase B: fence off, the target taken, fence on again; the breach
    res["disable_ack"] = g.command(M.MAV_CMD_DO_FENCE_ENABLE, 0)
    g.target(-80.0)
    g.wait(lambda m: m is not None and m.get_type() == "POSITION_TARGET_GLOBAL_INT", 5, "the target's echo")
    res["reenable_ack"] = g.command(M.MAV_CMD_DO_FENCE_ENABLE, 1)
    g.wait_resending(-80.0, lambda: g.mode == 6, 60, "the breach (RTL)")
    res["breach_t"] = g.t()
    g.idle(2.0)
    fs = g.last.get("FENCE_STATUS")
    res["fence_status"] = None if fs is None else (fs.breach_status, fs.breach_count, fs.breach_type)
    res["min_north_m"] = g.north_m()

    def track(m):
        res["min_north_m"] = min(res["min_north_m"], g.north_m())
        return not g.armed

    g.wait(track, 240, "DISARMED after the return")


def _failsafe(g: Gcs, res: dict):
    res["params"] = {"FS_GCS_ENABLE": (g.param("FS_GCS_ENABLE"), g.param("FS_GCS_ENABLE", 1)),
                     "FS_GCS_TIMEOUT": (g.param("FS_GCS_TIMEOUT"), g.param("FS_GCS_TIMEOUT", 5)),
                     "SYSID_MYGCS": (g.param("SYSID_MYGCS"), None)}
    g.armable()
    res.update(g.guided_arm_takeoff(40.0))
    g.idle(12.0, lambda: g.target(60.0))
    g.heartbeats = False
    res["silent_t"] = g.t()
    t_last_hb = max(r.t for r in g.records if not r.from_vehicle and r.msg.get_type() == "HEARTBEAT")
    g.wait(lambda m: g.mode == 6, 30, "RTL on the GCS failsafe")
    res["failsafe_after_s"] = g.now() - t_last_hb
    res["status_in_failsafe"] = g.status
    g.wait_disarmed(240)
    g.idle(3.0)
    g.heartbeats = True
    g._next_hb = 0.0
    g.wait(lambda m: m is not None and m.get_type() == "STATUSTEXT" and m.text == "GCS Failsafe Cleared", 10,
           "GCS Failsafe Cleared")
    g.wait(lambda m: g.status == M.MAV_STATE_STANDBY, 10, "STANDBY")
    g.idle(3.0)
    res["final_mode"] = g.mode

"""The emulator answers as ArduCopter does (ACK results, refusals, streams, targets ignored outside GUIDED or
on the ground, speed reset on entering GUIDED), runs on a SimClock driven by the caller, and the bridge copes
with ArduPilot's other answers (TEMPORARILY_REJECTED: retry; DENIED: give up at once)."""
import math
import time

import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock, SimClock
from afar_blocks.core.mavlink_transport import mavlink2 as M
from afar_blocks.sim.vehicle import VehicleParams, VehicleSim
from mavlink_testutil import SLACK_WALL_S, RawPeer, Recorder, command, wait_until

K = 20.0
P = VehicleParams()


def wall(sim_s):
    return 3 * sim_s / K + 5


class Client:
    """A raw MAVLink client of the emulator (sysid 255), sending commands and reading their ACKs."""

    def __init__(self, address):
        self.peer = RawPeer(autopilot=False, connect=address)
        self.mav = self.peer.mav = __import__("afar_blocks.core.mavlink_transport",
                                               fromlist=["new_mavlink"]).new_mavlink(255, 190)

    def cmd(self, command, *params, timeout=5.0):
        p = list(params) + [0.0] * (7 - len(params))
        start = len(self.peer.messages())
        self.peer.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for m in self.peer.messages()[start:]:
                if m.get_type() == "COMMAND_ACK" and m.command == command:
                    return m.result
            time.sleep(0.002)
        raise AssertionError(f"no ACK for command {command}")

    def mode(self, mode):
        return self.cmd(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def texts(self):
        return [m.text for m in self.peer.messages("STATUSTEXT")]

    def close(self):
        self.peer.close()


@pytest.fixture
def sim():
    v = VehicleSim("tcp:127.0.0.1:0", clock=ScaledClock(K), ready_delay_s=0).start()
    # ready at once means after the vehicle's first loop, which sets the EKF origin from the first fix: a
    # command before it races that loop (arming then fails, "AHRS: waiting for home", as ArduCopter answers)
    assert wait_until(v._origin_set, wall(1))
    c = Client(v.address)
    try:
        yield v, c
    finally:
        c.close()
        v.stop()


def test_ardupilot_answers_and_refusals(sim):
    v, c = sim
    R = M
    # without a 3D fix: no arming; a GPS mode is accepted while disarmed (ArduCopter leaves it to the arming
    # checks), and then arming needs a position estimate too. The GPS goes once the EKF has its origin (the
    # fixture waits for it): before that ArduCopter says "AHRS: waiting for home"
    v.gps_dropout(1e6)
    assert c.cmd(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_FAILED
    assert wait_until(lambda: "Arm: Need 3D Fix" in c.texts(), 2)
    assert c.mode(4) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_FAILED
    assert c.mode(0) == R.MAV_RESULT_ACCEPTED
    v.gps_restore()
    assert wait_until(lambda: v.state().gps_fix == 3, wall(1))
    # commands it does not know, bad arguments
    assert c.cmd(31000) == R.MAV_RESULT_UNSUPPORTED
    assert c.cmd(R.MAV_CMD_DO_SET_MODE, 0, 4) == R.MAV_RESULT_UNSUPPORTED  # no custom-mode flag
    assert c.mode(99) == R.MAV_RESULT_FAILED
    assert c.mode(3) == R.MAV_RESULT_FAILED  # AUTO without a mission
    assert c.cmd(R.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100000) == R.MAV_RESULT_DENIED
    assert c.cmd(R.MAV_CMD_DO_CHANGE_SPEED, 1, -2) == R.MAV_RESULT_FAILED
    # RTL is not armable; take-off needs arming
    assert c.mode(6) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_FAILED
    assert wait_until(lambda: "Arm: Mode not armable" in c.texts(), 2)
    assert c.mode(4) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 10) == R.MAV_RESULT_FAILED
    # a target on the ground is ignored
    lat, lon = int(v.home[0] * 1e7), int(v.home[1] * 1e7)
    c.peer.send(c.mav.set_position_target_global_int_encode(0, 1, 1, 6, 0x9F8, lat + 1000, lon, 20, 0, 0, 0, 0,
                                                            0, 0, 0, 0))
    assert wait_until(lambda: v.received_targets and v.received_targets[-1]["reason"] == "not flying", 2)
    assert c.cmd(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 10) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 10) == R.MAV_RESULT_FAILED  # already flying
    assert wait_until(lambda: v.state().alt_m > 9.5, wall(10 / P.speed_up + 3))
    assert c.cmd(R.MAV_CMD_COMPONENT_ARM_DISARM, 0) == R.MAV_RESULT_FAILED  # no disarm in flight
    # not GUIDED: targets ignored
    assert c.mode(5) == R.MAV_RESULT_ACCEPTED
    c.peer.send(c.mav.set_position_target_global_int_encode(0, 1, 1, 6, 0x9F8, lat + 1000, lon, 20, 0, 0, 0, 0,
                                                            0, 0, 0, 0))
    assert wait_until(lambda: v.received_targets[-1]["reason"] == "not in GUIDED", 2)
    # GUIDED: DO_CHANGE_SPEED holds until GUIDED is entered again (ArduCopter resets it to WPNAV_SPEED)
    assert c.mode(4) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0) == R.MAV_RESULT_ACCEPTED
    north = lat + int(60 / 111000 * 1e7)

    def fly_and_top_speed(lat_e7):
        c.peer.send(c.mav.set_position_target_global_int_encode(0, 1, 1, 6, 0x9F8, lat_e7, lon, 10, 0, 0, 0, 0,
                                                                0, 0, 0, 0))
        top = 0.0
        t_end = time.monotonic() + wall(60 / 2 + 10)
        while time.monotonic() < t_end:
            s = v.state()
            top = max(top, math.hypot(s.vn_mps, s.ve_mps))
            if abs((s.lat * 1e7 - lat_e7) / 1e7 * 111000) < 0.5 and math.hypot(s.vn_mps, s.ve_mps) < 0.1:
                return top
            time.sleep(0.002)
        raise AssertionError("target not reached")
    assert fly_and_top_speed(north) == pytest.approx(2.0, abs=1e-6)
    assert c.mode(5) == R.MAV_RESULT_ACCEPTED and c.mode(4) == R.MAV_RESULT_ACCEPTED
    assert fly_and_top_speed(lat) > 2.5  # WPNAV_SPEED again (10 m/s; 60 m with 2.5 m/s^2 reaches ~12 m/s)
    assert v.received_targets[-1]["accepted"]


def test_streams_at_the_requested_intervals(sim):
    v, c = sim
    R = M
    assert c.cmd(R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_ATTITUDE, 50000) == R.MAV_RESULT_ACCEPTED
    assert c.cmd(R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == R.MAV_RESULT_ACCEPTED
    msgs = c.peer.messages()
    i_ack = max(i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_ACK")
    att0 = [m.time_boot_ms for m in c.peer.messages("ATTITUDE")]
    t0 = v.t_boot
    assert wait_until(lambda: v.t_boot >= t0 + 5.0, wall(6))
    att = [m.time_boot_ms for m in c.peer.messages("ATTITUDE")][len(att0):]
    span = (att[-1] - att[0]) / 1000.0
    # 20 Hz exactly in vehicle time: physics steps of 20 ms carry the schedule
    assert (len(att) - 1) / span == pytest.approx(20.0, rel=0.02)
    assert not [m for m in c.peer.messages()[i_ack:] if m.get_type() == "GLOBAL_POSITION_INT"]  # none after
    hb = [m for m in c.peer.messages("HEARTBEAT")]
    assert hb and hb[-1].type == R.MAV_TYPE_QUADROTOR and hb[-1].autopilot == R.MAV_AUTOPILOT_ARDUPILOTMEGA


def test_auto_disarm_on_the_ground(sim):
    v, c = sim
    assert c.mode(4) == M.MAV_RESULT_ACCEPTED
    assert c.cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert wait_until(lambda: not v.state().armed, wall(P.disarm_delay + 2))
    # timed on the vehicle's own clock: from the arming command to its "Disarming" message
    t_arm = [tb for tb, cmd, p in v.commands_received if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM][-1]
    t_dis = [tb for tb, sev, text in v.events if text == "Disarming motors"][-1]
    assert t_dis - t_arm == pytest.approx(P.disarm_delay, abs=1.5 / P.physics_hz)


def test_bridge_retries_temporarily_rejected_and_gives_up_on_denied():
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, ready_delay_s=0) as v:
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, command_timeout_s=3.0) as b:
            assert wait_until(lambda: b.link_up, 10)
            v.inject_ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_TEMPORARILY_REJECTED, 2)
            st = command(b, rec, {"action": "guided"}, wall(10))
            assert st["ok"] and st["tries"] == 3, st
            v.inject_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_DENIED, 1)
            st = command(b, rec, {"action": "arm"}, wall(10))
            assert not st["ok"] and st["result"] == "denied" and st["tries"] == 1
            v.inject_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_TEMPORARILY_REJECTED, 5)
            st = command(b, rec, {"action": "arm"}, wall(10))
            assert not st["ok"] and st["result"] == "temporarily_rejected" and st["tries"] == 3
            st = command(b, rec, {"action": "arm"}, wall(10))
            assert st["ok"]
            # a refused take-off altitude never leaves the bridge
            st = command(b, rec, {"action": "takeoff"}, wall(5))
            assert st["result"] == "refused"
            # commands that are not commands
            for bad in ({"action": "loop"}, "arm", None):
                st = command(b, rec, bad, wall(5))
                assert st["result"] == "invalid" and not st["ok"]
            assert b.link_up


def test_runs_on_a_simclock_driven_by_the_caller():
    """The twin's way: one SimClock for everything, advanced by the driver faster than real time."""
    clock = SimClock()
    v = VehicleSim("tcp:127.0.0.1:0", clock=clock, seed=5, ready_delay_s=0).start()
    rec = Recorder()
    b = AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                        command_timeout_s=2.0).start()
    t_wall = time.monotonic()
    try:
        def drive_until(pred, sim_s, step=0.02, pause=0.0005):
            t_end = clock.now() + sim_s
            while clock.now() < t_end:
                if pred():
                    return True
                clock.advance(step)
                time.sleep(pause)
            return pred()
        assert drive_until(lambda: b.link_up, 10)
        for cmd in ({"action": "guided"}, {"action": "arm"}, {"action": "takeoff", "alt_m": 30.0}):
            cid = b.send_command(cmd)
            assert drive_until(lambda: rec.wait_id(cid, 0) is not None, 20)
            assert rec.by_id[cid]["ok"], rec.by_id[cid]
        assert drive_until(lambda: v.state().alt_m > 29.5, 40)
        sim_s = clock.now()
        assert sim_s / (time.monotonic() - t_wall) > 2  # faster than real time (~20x when the machine is idle)
        # telemetry is stamped on the SimClock, and the vehicle's history gives the state at any past instant
        tel = rec.last_telemetry()
        assert tel["t"] <= clock.now() and abs(tel["t"] - tel["t_vehicle"]) < 1.0
        s = v.state_at(tel["t_vehicle"])
        assert s is not None and abs(s.alt_m - tel["alt_m"]) < 6 * P.alt_noise_m + 0.01
    finally:
        b.stop()
        v.stop()
        clock.close()


def test_signing_key_required_when_set():
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, signing_key="afar test key", ready_delay_s=0) as v:
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, signing_key="afar test key",
                             command_timeout_s=2.0) as b:
            assert wait_until(lambda: b.link_up, 10)
            assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
        rec2 = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec2.on_status, command_timeout_s=1.0,
                             command_tries=2) as b2:  # no key: the vehicle ignores us
            assert wait_until(lambda: b2.link_up, 10)
            st = command(b2, rec2, {"action": "land"}, wall(5))
            assert st["result"] == "timeout"
        assert v.stats()["signing_rejected"] > 0 and v.state().mode == "GUIDED"


def _offline_flight(seed):
    """The same inputs at the same physics steps, no socket, no thread: the trajectory must repeat exactly."""
    v = VehicleSim("tcp:127.0.0.1:0", seed=seed, ready_delay_s=0)
    mav = __import__("afar_blocks.core.mavlink_transport", fromlist=["x"]).new_mavlink(255, 190)
    script = {1: mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0),
              2: mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
              3: mav.command_long_encode(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, 0, 0, 25),
              800: mav.set_position_target_global_int_encode(0, 1, 1, 6, 0x9F8, 357276000, -786966000, 30.0,
                                                             0, 0, 0, 0, 0, 0, 1.0, 0)}
    out = []
    for k in range(1, 2500):
        if k in script:
            v.handle_message(script[k])
        s = v.step()
        out.append((s.east_m, s.north_m, s.alt_m, s.heading_deg, s.roll_deg, s.pitch_deg, s.battery_pct,
                    v._ge, v._gn))
    return out, s


def test_physics_are_deterministic_and_the_battery_drains():
    a, sa = _offline_flight(4)
    b, _ = _offline_flight(4)
    c, _ = _offline_flight(5)
    assert a == b  # bit for bit
    assert [x[:7] for x in a] == [x[:7] for x in c]  # the seed changes only the GPS/EKF error
    assert [x[7:] for x in a] != [x[7:] for x in c]
    assert sa.mode == "GUIDED" and sa.armed and abs(sa.alt_m - 30.0) < 0.05 and abs(sa.heading_deg - 57.3) < 0.1
    assert a[-1][6] < a[0][6] < 100.0  # the battery drains, faster in flight
    assert (a[0][6] - a[-1][6]) / (len(a) / P.physics_hz) > 0.01  # %/s


def test_mission_clock_from_the_vehicle():
    """clock="vehicle": mission time is the autopilot's own time since boot, at the autopilot's rate (here 10x);
    SYSTEM_TIME gives its Unix time."""
    K10 = 10.0
    v = VehicleSim("tcp:127.0.0.1:0", clock=ScaledClock(K10), unix_epoch=1.7e9).start()
    rec = Recorder()
    b = AutopilotBridge(v.address, clock="vehicle", on_status=rec.on_status, on_telemetry=rec.on_telemetry).start()
    try:
        assert wait_until(lambda: b.link_up and b.vehicle_time()["rate"] is not None, 5)
        time.sleep(1.5)  # the rate is estimated over a second of wall time
        vt = b.vehicle_time()
        # the rate comes from two time stamps a second apart, each late by up to a stall
        assert vt["rate"] == pytest.approx(K10, rel=SLACK_WALL_S)
        # boot time agrees with the vehicle's within the telemetry period and a stall, in mission seconds
        assert abs(b.clock.now() - v.t_boot) < 0.1 + K10 * SLACK_WALL_S
        assert vt["unix_s"] == pytest.approx(1.7e9 + vt["boot_s"], abs=1e-3)  # SYSTEM_TIME: exact offset
        tel = rec.last_telemetry()
        assert abs(tel["t"] - tel["t_vehicle"]) < K10 * SLACK_WALL_S
        st = command(b, rec, {"action": "guided"}, 5)
        assert st["ok"]
    finally:
        b.stop()
        v.stop()

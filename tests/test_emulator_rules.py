"""The emulator's ArduCopter rules offline (handle_message + step: no socket, deterministic): readiness, who
counts as the ground station for the GCS failsafe, the fence protocol's refusals, FENCE_ACTION, the system id."""
import math

import pytest

from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink, pack
from afar_blocks.sim.copter import BREACH_BOUNDARY, BREACH_MAXALT
from afar_blocks.sim.vehicle import VehicleSim

GCS = new_mavlink(255, 190)
OTHER = new_mavlink(254, 190)  # another ground station on the same link


def _vehicle(**kw):
    v = VehicleSim("tcp:127.0.0.1:0", seed=1, **kw)
    out = []
    v.capture = out.append
    return v, out


def _run(v, seconds, hb=None):
    """Step ``seconds`` of vehicle time; ``hb``: the mavlink object whose heartbeat is sent at 1 Hz."""
    n = int(round(seconds * v.params.physics_hz))
    for k in range(n):
        if hb is not None and k % int(v.params.physics_hz) == 0:
            v.handle_message(hb.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0),
                             src=(hb.srcSystem, hb.srcComponent))
        v.step()


def _cmd(v, out, cmd, *p):
    p = list(p) + [0.0] * (7 - len(p))
    v.handle_message(GCS.command_long_encode(v.sysid, 1, cmd, 0, *p))
    return [m for m in out if m.get_type() == "COMMAND_ACK" and m.command == cmd][-1].result


def _fly_up(v, out, alt=40.0, hb=GCS):
    assert _cmd(v, out, M.MAV_CMD_DO_SET_MODE, 1, 4) == M.MAV_RESULT_ACCEPTED
    assert _cmd(v, out, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert _cmd(v, out, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == M.MAV_RESULT_ACCEPTED
    # spool-up + climb at WPNAV_SPEED_UP with the vertical acceleration limit, + 2 s
    _run(v, v.params.takeoff_delay_s + alt / v.params.speed_up + 2.0, hb)
    assert v.state().alt_m > alt - 0.5


def test_readiness_timeline_and_arming_refusals():
    v, out = _vehicle()
    R = v.params.ready_delay_s
    _run(v, 1.0)
    assert _cmd(v, out, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert texts[-2:] == ["Arm: Gyros inconsistent", "Arm: AHRS: waiting for home"]
    assert _cmd(v, out, M.MAV_CMD_DO_SET_MODE, 1, 4) == M.MAV_RESULT_ACCEPTED  # disarmed: any mode
    _run(v, 0.6 * R - 1.0)  # past the basic checks, before the EKF uses the GPS
    assert v.prearm_failures() == ["Need Position Estimate"] and not v.position_ok()
    assert _cmd(v, out, M.MAV_CMD_DO_SET_MODE, 1, 0) == M.MAV_RESULT_ACCEPTED
    assert v.prearm_ok()  # in STABILIZE the position estimate is not needed (SITL: prearm bit at 22 s)
    assert _cmd(v, out, M.MAV_CMD_DO_SET_MODE, 1, 4) == M.MAV_RESULT_ACCEPTED
    _run(v, 0.4 * R + 0.1)
    assert v.prearm_ok() and v.position_ok() and v.ekf_flags() & M.EKF_POS_HORIZ_ABS
    assert not v.ekf_flags() & M.EKF_CONST_POS_MODE
    assert _cmd(v, out, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    # a PreArm text came at ~29 s (the 30-s report), naming the first failing check
    pre = [t for t, _, x in v.events if x.startswith("PreArm: ")]
    assert pre and 28.0 <= pre[0] <= 30.0


def test_only_sysid_mygcs_heartbeats_hold_off_the_gcs_failsafe():
    v, out = _vehicle(ready_delay_s=0, fs_gcs_enable=1)
    _run(v, 1.0, GCS)
    _fly_up(v, out)
    # another ground station (254) keeps sending: it is not SYSID_MYGCS, so the failsafe still comes
    _run(v, v.params.fs_gcs_timeout + 0.5, OTHER)
    assert v.state().mode == "RTL" and v.system_status() == M.MAV_STATE_CRITICAL
    assert "GCS Failsafe" in [x for _, _, x in v.events]
    _run(v, 2.0, GCS)
    assert "GCS Failsafe Cleared" in [x for _, _, x in v.events] and v.state().mode == "RTL"


def test_fence_protocol_refusals_and_read_back():
    v, out = _vehicle(ready_delay_s=0)
    src = (255, 190)
    v.handle_message(GCS.mission_count_encode(1, 1, 2, M.MAV_MISSION_TYPE_FENCE), src)
    req = [m for m in out if m.get_type() == "MISSION_REQUEST"]
    assert req and req[-1].seq == 0 and req[-1].mission_type == M.MAV_MISSION_TYPE_FENCE
    for seq in range(2):  # a "polygon" of two vertices is refused, the old (empty) fence stays
        v.handle_message(GCS.mission_item_int_encode(1, 1, seq, 0, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                                     0, 1, 2, 0, 0, 0, 357270000 + seq, -786960000, 0,
                                                     M.MAV_MISSION_TYPE_FENCE), src)
    ack = [m for m in out if m.get_type() == "MISSION_ACK"][-1]
    assert ack.type == M.MAV_MISSION_ERROR and v.fence_items == []
    # a mission (not a fence) is not emulated: said so
    v.handle_message(GCS.mission_count_encode(1, 1, 3, M.MAV_MISSION_TYPE_MISSION), src)
    assert [m for m in out if m.get_type() == "MISSION_ACK"][-1].type == M.MAV_MISSION_UNSUPPORTED
    # reading an item that is not there
    v.handle_message(GCS.mission_request_int_encode(1, 1, 5, M.MAV_MISSION_TYPE_FENCE), src)
    assert [m for m in out if m.get_type() == "MISSION_ACK"][-1].type == M.MAV_MISSION_INVALID_SEQUENCE
    # an unknown parameter gets no answer at all (as ArduPilot); a read-only one is echoed unchanged
    n = len(out)
    v.handle_message(GCS.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32), src)
    assert len(out) == n
    v.handle_message(GCS.param_set_encode(1, 1, b"FENCE_TOTAL", 9.0, M.MAV_PARAM_TYPE_REAL32), src)
    assert out[-1].get_type() == "PARAM_VALUE" and out[-1].param_value == 0.0


def test_fence_alt_max_and_action_land():
    v, out = _vehicle(ready_delay_s=0, fence_alt_max=30.0, fence_action=2)
    _run(v, 1.0)
    _fly_up(v, out, alt=25.0)
    # FENCE_ENABLE by PARAM_SET; a target above FENCE_ALT_MAX - FENCE_MARGIN is refused silently
    v.handle_message(GCS.param_set_encode(1, 1, b"FENCE_ENABLE", 1.0, M.MAV_PARAM_TYPE_INT8))
    assert v.fence_enabled and v.fence_breach_at(0, 0, 35.0) == BREACH_MAXALT
    lat, lon = int(v.home[0] * 1e7), int(v.home[1] * 1e7)
    n = len(out)
    v.handle_message(GCS.set_position_target_global_int_encode(0, 1, 1, 6, 0xDF8, lat, lon, 29.0, 0, 0, 0, 0, 0,
                                                               0, 0, 0))
    assert v.received_targets[-1]["reason"].startswith("outside the fence") and len(out) == n
    # the fence off, the climb taken, the fence on: the breach with FENCE_ACTION 2 lands
    assert _cmd(v, out, M.MAV_CMD_DO_FENCE_ENABLE, 0) == M.MAV_RESULT_ACCEPTED
    v.handle_message(GCS.set_position_target_global_int_encode(0, 1, 1, 6, 0xDF8, lat, lon, 40.0, 0, 0, 0, 0, 0,
                                                               0, 0, 0))
    assert v.received_targets[-1]["accepted"]
    assert _cmd(v, out, M.MAV_CMD_DO_FENCE_ENABLE, 1) == M.MAV_RESULT_ACCEPTED
    _run(v, 5.0)  # 25 -> 30 m at up to 2.5 m/s
    assert v.state().mode == "LAND" and v._breach == BREACH_MAXALT
    assert [x for _, _, x in v.events].count("Fence Breached") == 1
    assert v.fence_breach_at(0, 200.0, 10.0) == BREACH_BOUNDARY  # FENCE_RADIUS 150 of SITL's copter.parm


@pytest.mark.parametrize("sysid", [1, 4])
def test_system_id(sysid):
    v, out = _vehicle(sysid=sysid)
    _run(v, 1.0)
    hb = [m for m in out if m.get_type() == "HEARTBEAT"]
    wire = new_mavlink(255, 190).parse_buffer(pack(v._mav, hb[-1]))  # as it would go on the wire
    assert wire and wire[0].get_srcSystem() == sysid and wire[0].get_srcComponent() == 1
    v.handle_message(GCS.param_request_read_encode(sysid, 1, b"SYSID_THISMAV", -1))
    assert out[-1].get_type() == "PARAM_VALUE" and out[-1].param_value == sysid
    # a command for another system is not for it
    n = len(out)
    v.handle_message(GCS.command_long_encode(sysid + 1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
    assert len(out) == n and v.state().mode == "STABILIZE"
    with pytest.raises(ValueError):
        VehicleSim("tcp:127.0.0.1:0", sysid=0)
    assert math.isfinite(v.t_boot)

"""Garbage bytes, other systems' and other components' traffic, unknown messages, corrupt frames, a vehicle
that goes away and comes back, malformed input from the mission: counted and ignored, never a crash, never
mistaken for our autopilot."""
import socket
import struct
import time

import numpy as np
import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink, pack
from afar_blocks.sim.vehicle import VehicleSim
from mavlink_testutil import RawPeer, Recorder, command, wait_until

POS_A = (357280000, -786980000, 40000)     # what our autopilot (1:1) reports
POS_B = (357000000, -786000000, 90000)     # a foreign vehicle (42:1)
POS_C = (357290000, -786990000, 10000)     # another component of our vehicle (1:154)
POS_D = (357100000, -786100000, 70000)     # inside a frame with a bad CRC


def unknown_frame(msgid, sysid=1, compid=1, n=12):
    payload = bytes(range(n))
    hdr = struct.pack("<BBBBBBBHB", 0xFD, n, 0, 0, 0, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + b"\x00\x00"


def gpi(mav, pos, tb=1000):
    return mav.global_position_int_encode(tb, pos[0], pos[1], pos[2] + 100000, pos[2], 0, 0, 0, 0)


def test_garbage_and_foreign_traffic_do_not_confuse_the_bridge():
    rng = np.random.default_rng(11)
    foreign = new_mavlink(42, 1)
    gimbal = new_mavlink(1, 154)
    ours_v1 = new_mavlink(1, 1)
    echo = new_mavlink(255, 191)
    with RawPeer(hb_period=0.2) as peer:
        peer.position = POS_A
        rec = Recorder()
        with AutopilotBridge(peer.address, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                             command_timeout_s=0.5) as b:
            assert wait_until(lambda: b.link_up and rec.last_telemetry(), 5)
            bad_crc = bytearray(pack(ours_v1, gpi(ours_v1, POS_D)))
            bad_crc[-1] ^= 0xFF
            t_end = time.monotonic() + 1.5
            n_cmd_ok = 0
            while time.monotonic() < t_end:
                peer.extra_out += [
                    rng.integers(0, 256, rng.integers(16, 400), dtype=np.uint8).tobytes(),
                    bytes([0xFD, 0xFE]) * 3 + rng.integers(0, 256, 20, dtype=np.uint8).tobytes(),
                    pack(foreign, foreign.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                           1, 9, M.MAV_STATE_ACTIVE)),  # LAND, disarmed
                    pack(foreign, gpi(foreign, POS_B)),
                    pack(foreign, foreign.command_ack_encode(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_FAILED,
                                                             0, 0, 255, 191)),
                    pack(gimbal, gimbal.heartbeat_encode(M.MAV_TYPE_GIMBAL, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)),
                    pack(gimbal, gpi(gimbal, POS_C)),
                    pack(gimbal, gimbal.command_ack_encode(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_FAILED,
                                                           0, 0, 255, 191)),
                    pack(echo, echo.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 0)),
                    unknown_frame(int(rng.integers(20000, 2 ** 24))),
                    bytes(bad_crc),
                    pack(ours_v1, gpi(ours_v1, POS_A))[:9],  # a truncated frame
                ]
                st = command(b, rec, {"action": "arm"}, 5)
                n_cmd_ok += st["ok"] and st["result"] in ("accepted", "observed")
                time.sleep(0.005)
            for i in range(20):  # one at a time: a burst would rightly keep only the newest
                st = rec.wait_id(b.send_target({"lat": 35.728, "lon": -78.698 + i * 1e-5, "alt_m": 40.0}), 5)
                assert st["result"] == "sent", st
            assert wait_until(lambda: len(peer.messages("SET_POSITION_TARGET_GLOBAL_INT")) >= 20, 5)
            s = b.stats()
            assert b.running and b.link_up and b.mode == "GUIDED" and b.armed
    assert n_cmd_ok > 10
    assert not rec.events("link", up=False)
    assert not [x for x in rec.events("mode") if x["mode"] != "GUIDED"]
    assert not [x for x in rec.events("command") if not x["ok"]]
    pos = {(round(t["lat"] * 1e7), round(t["lon"] * 1e7)) for t in rec.telemetry}
    assert pos == {POS_A[:2]}, pos
    for key in ("bad_data", "foreign", "other_component", "unknown_messages", "own_echo"):
        assert s.get(key, 0) > 0, (key, s)
    assert s.get("internal_errors", 0) == 0 and s.get("callback_errors", 0) == 0


def test_auto_lock_takes_the_first_autopilot_not_a_gcs_or_a_gimbal():
    with RawPeer(autopilot=False) as peer:
        rec = Recorder()
        with AutopilotBridge(peer.address, target_system=0, on_status=rec.on_status) as b:
            assert wait_until(lambda: peer.conn is not None, 5)
            gcs, gim, ap, other = new_mavlink(250, 190), new_mavlink(7, 154), new_mavlink(7, 1), new_mavlink(9, 1)
            peer.send_raw(pack(gcs, gcs.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)))
            peer.send_raw(pack(gim, gim.heartbeat_encode(M.MAV_TYPE_GIMBAL, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)))
            time.sleep(0.1)
            assert not b.link_up
            peer.send_raw(pack(ap, ap.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 4)))
            assert wait_until(lambda: b.link_up, 5)
            peer.send_raw(pack(other, other.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                             1, 9, 4)))
            time.sleep(0.1)
            assert b.target_system == 7 and b.mode == "GUIDED"
            assert b.stats()["foreign"] >= 2


def test_vehicle_gone_and_back_reconnects_and_asks_for_the_streams_again():
    clock = ScaledClock(10.0)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    addr = f"tcp:127.0.0.1:{port}"
    rec = Recorder()
    with AutopilotBridge(addr, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                         reconnect_s=0.1) as b:
        st = rec.wait_for("link", 5, up=False)
        assert st is not None and "cannot open" in st["detail"]
        for round_ in range(2):
            with VehicleSim(addr, clock=clock) as v:
                assert wait_until(lambda: b.link_up, 5)
                assert wait_until(lambda: v.stats()["streams"].get(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) == 0.1, 5)
                # the 6 intervals this emulator streams accepted (asked again if the positions pause)
                assert wait_until(lambda: v.stats().get("stream_requests", 0) >= 6, 5)
                n = len(rec.telemetry)
                assert wait_until(lambda: len(rec.telemetry) >= n + 20, 5)
            assert wait_until(lambda: not b.link_up, 5)  # the socket closed: reported at once
        assert b.stats()["reconnects"] >= 1 and b.stats()["transport_losses"] == 2
        assert any("connection lost" in x["detail"] for x in rec.events("link", up=False))


@pytest.mark.parametrize("bad", [None, 3.0, "35.7,-78.6,40", [35.7, -78.6, 40], {"lat": 35.728, "lon": -78.698},
                                 {"lat": 35.728, "lon": -78.698, "alt_m": "40"},
                                 {"lat": float("nan"), "lon": -78.698, "alt_m": 40.0}])
def test_malformed_targets_are_refused_with_a_reason(bad):
    with RawPeer(hb_period=0.2) as peer:
        rec = Recorder()
        with AutopilotBridge(peer.address, on_status=rec.on_status) as b:
            assert wait_until(lambda: b.link_up, 5)
            st = rec.wait_id(b.send_target(bad), 5)
            assert st["result"] == "refused" and not st["ok"] and st["detail"]
            time.sleep(0.05)
            assert not peer.messages("SET_POSITION_TARGET_GLOBAL_INT") and b.running


def test_bad_parameters_fail_at_construction():
    for kw in ({"telemetry_hz": 0}, {"telemetry_hz": 500}, {"heartbeat_timeout_s": 0.5},
               {"hold_mode": "hover"}, {"source_system": 300}, {"target_system": -1}, {"signing_key": b"xx"},
               {"clock": "wall"}, {"command_tries": 0}):
        with pytest.raises(ValueError):
            AutopilotBridge("tcp:127.0.0.1:5760", **kw)
    with pytest.raises(ValueError):
        AutopilotBridge("tcp:nowhere")

"""Interoperability: the vehicle (the emulator, as ArduCopter) reached through a router beside another ground
station, as AERPAW and mavlink-router expose it -- the bridge on ``udpin:`` (the router sends to it) or
``udpout:`` (the router listens), a ground station at system 255 component 190 on the other endpoint sending
heartbeats and requests of its own. The bridge must lock onto the autopilot (not the ground station), never
take the other station's ACKs for its own, say that the GCS failsafe also counts that station, and fly; it
identifies itself as an onboard computer (MAV_TYPE_ONBOARD_CONTROLLER, component 191)."""
from __future__ import annotations

import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.mavlink_transport import mavlink2 as M
from afar_blocks.sim.vehicle import VehicleSim

from mavlink_testutil import SLACK_WALL_S, GroundStation, Recorder, UdpRouter, command, wait_until

K = 10.0


def wall(mission_s: float) -> float:
    return mission_s / K + SLACK_WALL_S * 4 + 2.0


@pytest.mark.parametrize("side", ["udpin", "udpout"])
def test_through_a_router_beside_another_ground_station(side):
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, ready_delay_s=3.0) as v:
        router = UdpRouter(v.address)
        bridge_conn = router.add_normal() if side == "udpin" else router.add_server()
        gcs_conn = router.add_server() if side == "udpin" else router.add_normal()
        with router.start(), GroundStation(gcs_conn) as gcs:
            rec = Recorder()
            with AutopilotBridge(bridge_conn, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                                 vehicle_safety="require") as b:
                assert wait_until(lambda: b.link_up, wall(10)), rec.status[-3:]
                assert b.target_system == 1  # the autopilot, not the ground station at 255
                assert rec.wait_for("safety", wall(30), state="verified") is not None, rec.events("safety")
                # the other station is seen and named: ArduPilot's failsafe counts its heartbeats as ours
                st = rec.wait_for("gcs", wall(10))
                assert st is not None and (st["sysid"], st["compid"]) == (255, 190)
                assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
                assert command(b, rec, {"action": "arm"}, wall(30))["ok"]
                assert command(b, rec, {"action": "takeoff", "alt_m": 30.0}, wall(10))["ok"]
                assert wait_until(lambda: (rec.last_telemetry() or {}).get("alt_m", 0) > 29.0, wall(60)), \
                    (rec.last_telemetry(), v.state(), rec.status[-6:])
                tgt = {"lat": 35.7280, "lon": -78.6975, "alt_m": 30.0}
                assert rec.wait_id(b.send_target(tgt), wall(10))["result"] == "sent"
                assert wait_until(lambda: distance_m(rec.last_telemetry()["lat"], rec.last_telemetry()["lon"],
                                                     tgt["lat"], tgt["lon"]) < 3.0, wall(120))
                stats = b.stats()
                assert not rec.events("target", result="not_taken")
            # the other station's answers went by and were not taken as ours
            assert stats.get("acks_for_others", 0) > 0 and stats.get("commands_failed", 0) == 0
            gcs_acks = [m for m in gcs.received if m.get_type() == "COMMAND_ACK" and m.target_component == 190]
            assert gcs_acks
            # and it saw the bridge as an onboard computer
            hb = [m for m in gcs.received if m.get_type() == "HEARTBEAT" and
                  (m.get_srcSystem(), m.get_srcComponent()) == (255, 191)]
            assert hb and all(m.type == M.MAV_TYPE_ONBOARD_CONTROLLER and
                              m.autopilot == M.MAV_AUTOPILOT_INVALID for m in hb)

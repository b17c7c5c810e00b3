"""No target outside the geofence ever reaches the wire.

A capturing MAVLink peer on a real TCP socket plays the autopilot (heartbeats, ACCEPTED for every command) and
decodes every byte the bridge writes, while thousands of random targets (seeded: inside, along the margin,
outside, far away, bad altitudes, NaN/inf, non-numbers, random speeds and headings) go into the bridge. Every
SET_POSITION_TARGET_GLOBAL_INT on the wire is then checked, independently of the geofence code, against the
drone box less the margin and 20..100 m; so are take-off altitudes and speeds, and the list of message types.
"""
import math

import numpy as np
import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.geodesy import metres_per_degree
from afar_blocks.core.geofence import Geofence, GeofenceViolation
from afar_blocks.core.mavlink_transport import mavlink2 as M, open_transport
from mavlink_testutil import RawPeer, Recorder, wait_until

BOX = AFAR_FIELD.drone_box
MARGIN = AFAR_FIELD.margin_m
# The allowed region written out here from DESIGN.md, not taken from the geofence code.
_M_LAT, _M_LON = metres_per_degree(0.5 * (BOX.lat_min + BOX.lat_max))
INNER = (BOX.lat_min + MARGIN / _M_LAT, BOX.lat_max - MARGIN / _M_LAT,
         BOX.lon_min + MARGIN / _M_LON, BOX.lon_max - MARGIN / _M_LON)
ALT = (20.0, 100.0)
SPEED = (1.0, 5.0)


def inside_wire(m) -> bool:
    lat, lon, alt = m.lat_int / 1e7, m.lon_int / 1e7, float(np.float32(m.alt))
    return (INNER[0] <= lat <= INNER[1] and INNER[2] <= lon <= INNER[3] and math.isfinite(alt)
            and ALT[0] <= alt <= ALT[1])


def random_targets(n, seed):
    """n target dicts: a mix of everything a buggy planner or a corrupted message could produce."""
    rng = np.random.default_rng(seed)
    out = []
    lat_span, lon_span = BOX.lat_max - BOX.lat_min, BOX.lon_max - BOX.lon_min
    weird = [math.nan, math.inf, -math.inf, None, "35.728", True, 1e308, -1e308, 0, [1.0]]
    for i in range(n):
        k = rng.integers(0, 8)
        lat = rng.uniform(BOX.lat_min, BOX.lat_max)
        lon = rng.uniform(BOX.lon_min, BOX.lon_max)
        alt = rng.uniform(20, 100)
        if k == 1:  # around the box, mostly in the margin band and just outside
            lat = rng.uniform(BOX.lat_min - 0.1 * lat_span, BOX.lat_max + 0.1 * lat_span)
            lon = rng.uniform(BOX.lon_min - 0.1 * lon_span, BOX.lon_max + 0.1 * lon_span)
        elif k == 2:  # anywhere on Earth
            lat, lon = rng.uniform(-90, 90), rng.uniform(-180, 180)
        elif k == 3:  # altitude out of range
            alt = rng.choice([rng.uniform(-100, 20), rng.uniform(100, 1000), 19.9999, 100.0001])
        elif k == 4:  # exactly on the margin edges, a hair either side
            lat = rng.choice(INNER[:2]) + rng.choice([-1e-9, 0.0, 1e-9, -6e-8, 6e-8])
            lon = rng.choice(INNER[2:]) + rng.choice([-1e-9, 0.0, 1e-9, -6e-8, 6e-8])
            alt = rng.choice([20.0, 100.0, 19.99999, 100.00001, alt])
        elif k == 5:  # garbage values
            which = rng.integers(0, 3)
            v = weird[rng.integers(0, len(weird))]
            lat, lon, alt = [v if j == which else x for j, x in enumerate((lat, lon, alt))]
        elif k == 6:  # far in one coordinate only
            lat = lat + rng.choice([-1, 1]) * rng.uniform(0.003, 1.0)
        t = {"lat": lat, "lon": lon, "alt_m": alt, "reason": f"fuzz {i}"}
        if rng.random() < 0.5:
            t["heading_deg"] = rng.choice([rng.uniform(-720, 720), math.nan, 359.9999999])
        if rng.random() < 0.15:  # speeds: in range, above the cap, nonsense
            t["speed_mps"] = rng.choice([rng.uniform(1, 5), rng.uniform(5, 50), -3.0, 0.0, math.nan, 0.3])
        out.append(t)
    return out


@pytest.mark.parametrize("mode,seed", [("clip", 1), ("refuse", 2)])
def test_random_targets_never_put_an_outside_target_on_the_wire(mode, seed):
    n = 2500
    with RawPeer(hb_period=0.2) as peer:
        rec = Recorder()
        fence = Geofence(AFAR_FIELD, mode=mode)
        bridge = AutopilotBridge(peer.address, geofence=fence, on_status=rec.on_status, command_timeout_s=1.0)
        with bridge:
            assert wait_until(lambda: bridge.link_up, 10)
            targets = random_targets(n, seed)
            outcomes = []
            for t in targets:
                st = rec.wait_id(bridge.send_target(t), 10)
                assert st is not None, "a target got no outcome"
                outcomes.append(st["result"])
            # the takeoff altitude is fenced the same way
            for alt in (5.0, 150.0, math.nan, 40.0):
                rec.wait_id(bridge.send_command({"action": "takeoff", "alt_m": alt}), 10)
            sent_statuses = sum(r in ("sent", "clipped") for r in outcomes)
            assert wait_until(lambda: len(peer.messages("SET_POSITION_TARGET_GLOBAL_INT")) >= sent_statuses, 10)
            stats = bridge.stats()
        wire = peer.messages()
    pos = [m for m in wire if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]
    assert len(pos) == sent_statuses and len(pos) > n // 3
    bad = [m for m in pos if not inside_wire(m)]
    assert not bad, f"{len(bad)} targets outside the geofence reached the wire, e.g. {bad[0]}"
    for m in pos:
        assert m.coordinate_frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        assert m.type_mask & 0b111 == 0 and m.type_mask & 0b111111000 == 0b111111000  # position only
        assert math.isfinite(m.yaw)
    types = {m.get_type() for m in wire}
    assert types <= {"HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_GLOBAL_INT"}, types
    for m in wire:
        if m.get_type() == "COMMAND_LONG":
            assert m.command in (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_NAV_TAKEOFF)
            if m.command == M.MAV_CMD_DO_CHANGE_SPEED:
                assert SPEED[0] <= m.param2 <= SPEED[1]
            if m.command == M.MAV_CMD_NAV_TAKEOFF:
                assert ALT[0] <= m.param7 <= ALT[1]
    takeoffs = [m.param7 for m in wire if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_NAV_TAKEOFF]
    # clip: 5 -> 20, 150 -> 100, NaN refused, 40 as is; refuse: only 40
    assert sorted(set(takeoffs)) == ([20.0, 40.0, 100.0] if mode == "clip" else [40.0])
    # what the geofence refused: in refuse mode everything outside; in clip mode only what cannot be clipped
    fence = Geofence(AFAR_FIELD, mode=mode)
    for t, r in zip(targets, outcomes):
        d = fence.check_target(t)
        assert (r == "refused") == (not d.ok)
        if mode == "refuse" and r in ("sent", "clipped"):
            assert fence.allows(t["lat"], t["lon"], t["alt_m"])
    assert stats.get("fence_blocked", 0) == 0
    assert stats.get("internal_errors", 0) == 0


def test_the_send_path_itself_refuses_a_forged_target():
    """Even code that bypassed the geofence could not get an outside target out: _wire_send checks the very
    bytes it is about to write."""
    with RawPeer(hb_period=0.2) as peer:
        bridge = AutopilotBridge(peer.address)
        bridge._tr = open_transport(peer.address)  # a real connection, no thread: we drive the send path
        try:
            mav = bridge._mav
            outside = mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                                0x9F8, 357400000, -786980000, 40.0,
                                                                0, 0, 0, 0, 0, 0, 0, 0)
            too_high = mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                                 0x9F8, 357280000, -786980000, 100.5,
                                                                 0, 0, 0, 0, 0, 0, 0, 0)
            amsl = mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_INT, 0x9F8, 357280000,
                                                             -786980000, 40.0, 0, 0, 0, 0, 0, 0, 0, 0)
            velocity = mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                                 0xDC7, 357280000, -786980000, 40.0,
                                                                 5, 0, 0, 0, 0, 0, 0, 0)
            reposition = mav.command_long_encode(1, 1, M.MAV_CMD_DO_REPOSITION, 0, -1, 0, 0, 0, 35.74, -78.69, 40)
            mission = mav.mission_item_int_encode(1, 1, 0, 6, M.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0, 0,
                                                  357400000, -786980000, 40)
            fast = mav.command_long_encode(1, 1, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 12.0, -1, 0, 0, 0, 0)
            for forged in (outside, too_high, amsl, velocity, reposition, mission, fast):
                with pytest.raises(GeofenceViolation):
                    bridge._wire_send(forged)
            ok = mav.set_position_target_global_int_encode(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x9F8,
                                                           357280000, -786980000, 40.0, 0, 0, 0, 0, 0, 0, 0, 0)
            bridge._wire_send(ok)
            assert wait_until(lambda: peer.messages("SET_POSITION_TARGET_GLOBAL_INT"), 5)
        finally:
            bridge._tr.close()
        assert bridge.stats()["fence_blocked"] == 7
        wire = [m for m in peer.messages() if m.get_type() != "HEARTBEAT"]
        assert len(wire) == 1 and wire[0].lat_int == 357280000


def test_a_target_that_could_not_be_written_is_held_not_reported_sent():
    """A UDP socket with no peer yet drops what it is given: the bridge must not claim the target went out."""
    rec = Recorder()
    bridge = AutopilotBridge("udpin:127.0.0.1:0", on_status=rec.on_status)
    bridge._tr = open_transport("udpin:127.0.0.1:0")  # bound, but nobody has spoken to it: nowhere to send
    try:
        bridge._link_up = True
        bridge._speed_dirty, bridge._speed_have = False, bridge.fence.speed_cap_mps
        bridge._take_target(1, {"lat": 35.728, "lon": -78.698, "alt_m": 40.0})
    finally:
        bridge._tr.close()
    st = rec.find("target", id=1)
    assert st["result"] == "held" and bridge._pending_target is not None
    assert not rec.find("target", result="sent")
    assert bridge.stats().get("targets_sent", 0) == 0 and bridge.stats()["tx_dropped"] == 1

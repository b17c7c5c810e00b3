"""Faults the twin will inject (issue 5): the MAVLink link down for 5 s and a 10 s GPS dropout, in flight.

The emulator runs in this process (its fault hooks are Python calls) but everything still goes over a real
TCP socket. Bridge and emulator share one ScaledClock, so times are compared on the same mission clock."""

import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.geodesy import distance_m
from afar_blocks.sim.vehicle import VehicleParams, VehicleSim
from mavlink_testutil import SLACK_WALL_S, Recorder, command, wait_until

K = 5.0
ALT = 25.0
P = VehicleParams()
WP = (35.727753, -78.696723)


def wall(sim_s):
    return 3 * sim_s / K + 5


@pytest.fixture
def flying():
    clock = ScaledClock(K)
    v = VehicleSim("tcp:127.0.0.1:0", clock=clock, seed=3, ready_delay_s=0).start()  # ready at once: not the topic
    rec = Recorder()
    b = AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                        command_timeout_s=3.0).start()
    try:
        assert wait_until(lambda: b.link_up, 10)
        for cmd in ({"action": "guided"}, {"action": "arm"}, {"action": "takeoff", "alt_m": ALT}):
            assert command(b, rec, cmd, wall(10))["ok"]
        assert wait_until(lambda: v.state().alt_m > ALT - 1, wall(ALT / P.speed_up + 5))
        yield clock, v, b, rec
    finally:
        b.stop()
        v.stop()


def test_link_loss_reported_within_3s_targets_held_and_mission_resumes(flying):
    clock, v, b, rec = flying
    # The bridge looks at the clock every _poll_s() wall seconds; allow that and a stall, in mission seconds.
    # The last heartbeat before the pause is at most 1 s (its period) old.
    eps = K * (b._poll_s() + SLACK_WALL_S)
    t_pause = clock.now()
    v.pause()
    # only what happens after the pause counts (a loaded machine can stall this process long enough for a
    # flap before it: that one is the bridge doing its job, not this test's fault)
    assert wait_until(lambda: [x for x in rec.events("link", up=False) if x["t"] >= t_pause], wall(5))
    st = [x for x in rec.events("link", up=False) if x["t"] >= t_pause][0]
    assert 2.0 - eps <= st["t"] - t_pause <= 3.0 + eps, st["t"] - t_pause
    assert 3.0 <= st["silent_s"] <= 3.0 + eps  # the bridge's own rule: 3 s of silence, reported at once
    assert not b.link_up
    # while down: a target is held back, a command refused, nothing goes out
    tx0 = b.stats().get("tx_SET_POSITION_TARGET_GLOBAL_INT", 0)
    tid = b.send_target({"lat": WP[0], "lon": WP[1], "alt_m": ALT, "speed_mps": 5.0, "reason": "after outage"})
    held = rec.wait_for("target", wall(1), id=tid, result="held")
    assert held is not None and held["ok"]
    st = command(b, rec, {"action": "hold"}, wall(1))
    assert st["result"] == "link_down" and not st["ok"]
    req0 = v.stats().get("stream_requests", 0)
    assert wait_until(lambda: clock.now() - t_pause >= 5.0, wall(5))  # the 5 s outage of issue 5
    assert b.stats().get("tx_SET_POSITION_TARGET_GLOBAL_INT", 0) == tx0
    assert not [r for r in v.received_targets if r["lat"] == pytest.approx(WP[0])]
    v.resume()
    assert wait_until(lambda: [x for x in rec.events("link", up=True) if x["t"] > t_pause], wall(3))
    # on reconnect: streams asked again (6 intervals), the held target sent, and flown
    assert wait_until(lambda: v.stats().get("stream_requests", 0) >= req0 + 6, wall(3))
    sent = rec.wait_id(tid, wall(3))
    assert sent["result"] == "sent"
    assert wait_until(lambda: distance_m(WP[0], WP[1], v.state().lat, v.state().lon) < 1.0, wall(80 / 5 + 10))
    assert b.link_up
    assert len([x for x in rec.events("link", up=False) if x["t"] >= t_pause]) == 1


def test_gps_dropout_is_reported_and_positions_flagged(flying):
    clock, v, b, rec = flying
    t0 = clock.now()
    v.gps_dropout(10.0)
    st = rec.wait_for("gps", wall(3), ok=False)
    assert st is not None and st["fix_type"] < 3
    assert st["t"] - t0 < 0.1 + K * SLACK_WALL_S  # GPS_RAW_INT comes at 10 Hz
    assert wait_until(lambda: rec.last_telemetry()["gps_fix"] < 3 and not rec.last_telemetry()["gps_ok"], wall(2))
    # the vehicle still answers and flies on dead reckoning; positions keep coming, flagged
    n = len(rec.telemetry)
    assert wait_until(lambda: len(rec.telemetry) > n + 20, wall(3))
    assert all(not t["gps_ok"] for t in rec.telemetry[n + 2:n + 20])
    assert wait_until(lambda: rec.find("gps", ok=True) is not None, wall(12))
    back = rec.find("gps", ok=True)
    assert 10.0 - 0.1 <= back["t"] - t0 <= 10.0 + 0.1 + K * SLACK_WALL_S
    assert wait_until(lambda: rec.last_telemetry()["gps_ok"], wall(2))
    assert b.link_up and v.state().armed and v.state().mode == "GUIDED"

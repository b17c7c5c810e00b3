"""Issue 11 items 3 and 4 against the emulator, over loopback TCP: the bridge locks onto the autopilot that
answers whatever its system id (SITL -I3 is system 4) and, when the one asked for is not there, says what it
heard; it waits for readiness as a ground station does and arms once, retrying a refusal with a back-off and
reporting ArduPilot's texts."""
from __future__ import annotations

import json
from contextlib import contextmanager

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink
from afar_blocks.sim.vehicle import VehicleSim

from mavlink_testutil import SLACK_WALL_S, Recorder, command, wait_until

K = 10.0


def wall(mission_s: float) -> float:
    return mission_s / K + SLACK_WALL_S * 4 + 2.0


@contextmanager
def linked(vehicle: dict, **bridge):
    """The emulator (``vehicle``: its keywords) and a bridge to it on one ScaledClock, the link up."""
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, **vehicle) as v:
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                             **bridge) as b:
            assert wait_until(lambda: b.link_up, wall(10))
            yield clock, v, rec, b


def test_locks_onto_an_autopilot_at_system_4_and_flies_it():
    with linked({"sysid": 4, "ready_delay_s": 3.0}) as (clock, v, rec, b):
        assert b.target_system == 4 and rec.find("link", up=True)["target_system"] == 4
        assert wait_until(lambda: rec.last_telemetry() is not None, wall(5))
        assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
        assert command(b, rec, {"action": "arm"}, wall(30))["ok"]
        assert v.state().armed
        # the commands went to system 4 (the emulator ignores those addressed elsewhere)
        assert all(tb is not None for tb, _c, _p in v.commands_received)


def test_says_what_it_heard_when_the_autopilot_asked_for_is_not_there():
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, sysid=4) as v:
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, target_system=7) as b:
            st = rec.wait_for("link", wall(20), up=False)
            assert st is not None and not b.link_up
            # the heartbeat was heard: system 4, a quadrotor running ArduPilot
            assert "autopilot 7" in st["detail"] and "4:1 QUADROTOR/ARDUPILOTMEGA" in st["detail"], st
            assert [h for h in b.heard() if h["sysid"] == 4 and h["autopilot_like"]]
            assert b.stats().get("foreign", 0) > 0


def test_waits_for_readiness_then_arms_once():
    """The emulator is ready (EKF using GPS, pre-arm bit) READY s after boot, as SITL ~40 s at 1x: an arm
    asked for at once is held by the bridge and sent a single time, and accepted."""
    READY = 20.0
    with linked({"ready_delay_s": READY}) as (clock, v, rec, b):
        assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
        t_ask = clock.now()
        cid = b.send_command({"action": "arm"})
        again = b.send_command({"action": "arm"})  # the mission asks again: joined, not sent twice
        assert rec.wait_id(again, wall(5))["result"] == "merged"
        st = rec.wait_id(cid, wall(READY + 20))
        assert st is not None and st["ok"] and st["tries"] == 1, (st, rec.events("ready")[-3:])
        arms = [c for c in v.commands_received if c[1] == M.MAV_CMD_COMPONENT_ARM_DISARM]
        assert len(arms) == 1
        ready = rec.find("ready", ready=True)
        assert ready is not None and ready["t"] <= clock.now()
        # the EKF flags said so, not a fall-back: the emulator sends EKF_STATUS_REPORT as ArduPilot does
        assert "without" not in ready["detail"]
        # held until the vehicle said it was ready, which is READY s after its boot (less what had passed)
        assert arms[0][0] >= READY - 1.0 and ready["t"] >= t_ask
        assert not [s for s in rec.events("arm")]  # nothing refused


def test_a_refused_arm_is_retried_with_a_back_off(tmp_path):
    log = tmp_path / "bridge.jsonl"
    with linked({"ready_delay_s": 3.0}, arm_tries=4, arm_backoff_s=2.0, log_path=str(log)) as (clock, v, rec, b):
        assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
        assert wait_until(lambda: b.ready, wall(20))
        v.inject_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_FAILED, 2)
        st = command(b, rec, {"action": "arm"}, wall(30))
        assert st["ok"] and st["tries"] == 3, st
        refusals = rec.events("arm")
        assert [r["retry_s"] for r in refusals] == [2.0, 4.0]  # doubling back-off
        assert v.state().armed
    # on the bridge's clock: each retry no sooner than its back-off after the previous send (the back-off runs
    # from the refusal, which comes a round trip after the send)
    sends = [w["t"] for w in map(json.loads, log.read_text().splitlines())
             if w.get("kind") == "wire" and w.get("command") == M.MAV_CMD_COMPONENT_ARM_DISARM]
    gaps = [b2 - a for a, b2 in zip(sends, sends[1:])]
    assert len(sends) == 3 and gaps[0] >= 2.0 and gaps[1] >= 4.0, gaps


def test_the_autopilots_reason_for_refusing_is_reported_and_the_retry_succeeds_once_it_is_fixed():
    """Ready, but in RTL (not armable): ArduCopter answers FAILED with "Arm: Mode not armable"; the bridge says
    so and retries after its back-off; GUIDED meanwhile -> the retry arms."""
    # command_timeout_s 5 s of mission time: 0.5 s of wall time at K=10 for each ACK on a loaded machine
    with linked({"ready_delay_s": 3.0}, arm_backoff_s=4.0, command_timeout_s=5.0) as (clock, v, rec, b):
        assert command(b, rec, {"action": "rtl"}, wall(10))["ok"]
        assert wait_until(lambda: b.ready, wall(20))
        cid = b.send_command({"action": "arm"})
        st = rec.wait_for("arm", wall(10))
        assert st is not None and "Arm: Mode not armable" in st["texts"] and st["retry_s"] == 4.0, st
        # the mode is fixed during the back-off (a safety action pre-empts the arm, so set it on the vehicle)
        gcs = new_mavlink(255, 190)
        v.handle_message(gcs.command_long_encode(v.sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
        out = rec.wait_id(cid, wall(15))
        assert out is not None and out["ok"] and out["tries"] == 2, out
        assert v.state().armed


def test_an_arm_gives_up_when_the_vehicle_never_gets_ready():
    """A vehicle whose EKF never uses the GPS: the arm is never sent, and after ready_timeout_s it ends
    "not_ready" with the reasons."""
    with linked({"ready_delay_s": 1000.0}, ready_timeout_s=15.0) as (clock, v, rec, b):
        assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
        st = command(b, rec, {"action": "arm"}, wall(30))
        assert st["result"] == "not_ready" and not st["ok"]
        assert "EKF" in st["detail"] or "pre-arm" in st["detail"], st
        assert not [c for c in v.commands_received if c[1] == M.MAV_CMD_COMPONENT_ARM_DISARM]

"""ArduPilot's own fence and GCS failsafe as the second safety layer, against the emulator (which behaves as
ArduCopter 4.5.6 did in the ``fence`` and ``gcs-failsafe`` SITL captures), over real loopback sockets.

- the bridge sets the fence (the drone box as an inclusion polygon, FENCE_ALT_MAX, RTL) and the GCS failsafe up,
  reads everything back, and only then arms; a target outside the box never reaches the wire (its own gate);
- with the bridge's own gate widened (test-only: its Geofence replaced after the setup), the vehicle's fence
  silently refuses the outside target, and the bridge says so ("not_taken"); with the vehicle's fence briefly
  off as the target is taken (as the capture did), the crossing is a breach: RTL, FENCE_STATUS, return;
- SIGKILL of the mission's process in flight: the heartbeats stop and the emulator, like ArduPilot, returns and
  lands by itself FS_GCS_TIMEOUT later.
"""
from __future__ import annotations

import json
import math
import signal
import subprocess
import textwrap

import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.field import AFAR_FIELD, Box
from afar_blocks.core.geofence import Geofence
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink
from afar_blocks.sim.vehicle import VehicleSim

from mavlink_testutil import PY, REPO, SLACK_WALL_S, Recorder, command, wait_until

K = 10.0
READY_S = 6.0  # the emulator's readiness delay, shortened from SITL's 40 s (the timeline is tested elsewhere)
BOX = AFAR_FIELD.drone_box


def wall(mission_s: float) -> float:
    """Wall seconds for a span of mission time at K, with the stall allowance of mavlink_testutil."""
    return mission_s / K + SLACK_WALL_S * 4 + 2.0


def fly_up(b, rec, alt=30.0):
    assert rec.wait_for("safety", wall(30), state="verified") is not None, rec.events("safety")
    assert command(b, rec, {"action": "guided"}, wall(10))["ok"]
    st = command(b, rec, {"action": "arm"}, wall(READY_S + 30))
    assert st["ok"], (st, rec.events("arm"), rec.events("ready")[-2:])
    assert command(b, rec, {"action": "takeoff", "alt_m": alt}, wall(10))["ok"]
    assert wait_until(lambda: (rec.last_telemetry() or {}).get("alt_m", 0) > alt - 1.0, wall(60))


def outside_by_m(lat, lon, margin_m=0.0) -> float:
    """How far outside the drone box (less ``margin_m``) a point lies; 0 inside."""
    return Geofence(AFAR_FIELD, margin_m=margin_m).outside_by_m(lat, lon)


def test_the_bridge_sets_up_the_vehicle_fence_and_failsafe_and_its_gate_stays_last(tmp_path):
    clock = ScaledClock(K)
    log = tmp_path / "bridge.jsonl"
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, ready_delay_s=READY_S) as v:
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                             vehicle_safety="require", log_path=str(log)) as b:
            # take-off is refused until the second layer is verified
            fly_up(b, rec)
            s = b.safety()
            assert s["state"] == "verified"
            assert s["params"] == {"FENCE_TYPE": 5.0, "FENCE_ALT_MAX": AFAR_FIELD.alt_max_m, "FENCE_ACTION": 1.0,
                                   "SYSID_MYGCS": 255.0, "FS_GCS_TIMEOUT": 5.0, "FS_GCS_ENABLE": 1.0,
                                   "FENCE_ENABLE": 1.0}
            assert s["fence"] == [(round(la * 1e7), round(lo * 1e7)) for la, lo in
                                  ((BOX.lat_min, BOX.lon_min), (BOX.lat_max, BOX.lon_min),
                                   (BOX.lat_max, BOX.lon_max), (BOX.lat_min, BOX.lon_max))]
            # 60 m south of the box: clipped by the bridge's own gate, never on the wire as asked
            far = {"lat": BOX.lat_min - 60 / 111_000, "lon": -78.6975, "alt_m": 40.0}
            tid = b.send_target(far)
            st = rec.wait_id(tid, wall(10))
            assert st["result"] == "clipped"
    wire = [json.loads(x) for x in log.read_text().splitlines()]
    targets = [w for w in wire if w.get("kind") == "wire" and w["type"] == "SET_POSITION_TARGET_GLOBAL_INT"]
    assert targets and all(outside_by_m(w["lat"], w["lon"], AFAR_FIELD.margin_m) == 0.0 for w in targets)
    # every parameter the bridge wrote is one of the safety parameters, set to tighten, never to loosen
    sets = {w["param_id"]: w["param_value"] for w in wire if w.get("type") == "PARAM_SET"}
    assert sets["FENCE_ENABLE"] == 1 and sets["FS_GCS_ENABLE"] == 1 and sets["FENCE_ALT_MAX"] <= 100.0


@pytest.mark.parametrize("mode", ["require", "try"])
def test_a_read_back_that_differs_refuses_the_take_off(mode):
    """An autopilot that keeps FENCE_ALT_MAX at 120 m whatever is asked (its echo says 120): the setup fails in
    both modes, the vehicle is never ready (so an arm waits) and the take-off is refused."""
    from mavlink_testutil import RawPeer
    with RawPeer(hb_period=0.2, param_echo=lambda name, v: 120.0 if name == "FENCE_ALT_MAX" else v) as peer:
        rec = Recorder()
        with AutopilotBridge(peer.address, on_status=rec.on_status, vehicle_safety=mode) as b:
            st = rec.wait_for("safety", 10, state="failed")
            assert st is not None and not st["ok"] and "FENCE_ALT_MAX reads 120" in st["detail"], rec.events("safety")
            out = command(b, rec, {"action": "takeoff", "alt_m": 30.0}, 5)
            assert out["result"] == "refused" and "FENCE_ALT_MAX reads 120" in out["detail"]
            assert not b.ready and "FENCE_ALT_MAX reads 120" in rec.find("ready", ready=False)["detail"]
            assert not [m for m in peer.messages("COMMAND_LONG") if m.command == M.MAV_CMD_NAV_TAKEOFF]


@pytest.mark.parametrize("mode", ["require", "try"])
def test_an_autopilot_without_fence_parameters(mode):
    """The RawPeer autopilot answers no PARAM_SET: 'require' never arms or takes off, 'try' flies on the
    bridge's own geofence alone; both say so."""
    from mavlink_testutil import RawPeer
    with RawPeer(hb_period=0.2) as peer:
        rec = Recorder()
        with AutopilotBridge(peer.address, on_status=rec.on_status, vehicle_safety=mode, command_timeout_s=0.3,
                             command_tries=2) as b:
            st = rec.wait_for("safety", 10, state="unsupported")
            assert st is not None and st["ok"] == (mode == "try"), rec.events("safety")
            out = command(b, rec, {"action": "takeoff", "alt_m": 30.0}, 5)
            if mode == "require":
                assert out["result"] == "refused" and "fence/failsafe" in out["detail"]
                assert not b.ready
            else:
                assert out["ok"]


def test_the_vehicle_fence_refuses_what_the_bridge_gate_would_have_stopped_and_a_breach_returns():
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, ready_delay_s=READY_S) as v:
        rec = Recorder()
        with AutopilotBridge(v.address, clock=clock, on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                             vehicle_safety="require") as b:
            fly_up(b, rec, alt=40.0)
            # test-only: the bridge's gate widened by 300 m after the vehicle's fence was set to the drone box
            wide = Box(BOX.lat_min - 0.003, BOX.lat_max + 0.003, BOX.lon_min - 0.004, BOX.lon_max + 0.004)
            b.fence = Geofence(AFAR_FIELD, box=wide, margin_m=0.0)
            home = rec.last_telemetry()
            south = {"lat": BOX.lat_min - 25 / 111_000, "lon": home["lon"], "alt_m": 40.0}  # 25 m outside
            tid = b.send_target(south)
            assert rec.wait_id(tid, wall(10))["result"] == "sent"
            # ArduCopter with its fence on drops it silently; the bridge notices within target_echo_s
            st = rec.wait_for("target", wall(b.target_echo_s + 5), id=tid, result="not_taken")
            assert st is not None and not st["ok"], rec.events("target")
            here = rec.last_telemetry()
            assert distance_m(here["lat"], here["lon"], home["lat"], home["lon"]) < 2.0  # it did not go
            assert here["mode"] == "GUIDED"
            # as in the capture: the vehicle's fence off while the target is taken, on again before the crossing
            gcs = new_mavlink(255, 190)
            v.handle_message(gcs.command_long_encode(1, 1, M.MAV_CMD_DO_FENCE_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0))
            tid = b.send_target(south)
            assert wait_until(lambda: v.position_target() is not None and
                              abs(v.position_target()[0] - round(south["lat"] * 1e7)) < 100, wall(10))
            v.handle_message(gcs.command_long_encode(1, 1, M.MAV_CMD_DO_FENCE_ENABLE, 0, 1, 0, 0, 0, 0, 0, 0))
            # the crossing: RTL by the vehicle itself, FENCE_STATUS breach, reported by the bridge
            assert rec.wait_for("fence", wall(60), breach_status=1) is not None, rec.events("fence")
            assert wait_until(lambda: b.mode == "RTL", wall(5))
            worst = max(outside_by_m(t["lat"], t["lon"]) for t in list(rec.telemetry) if math.isfinite(t["lat"]))
            # braking from <= 5 m/s (the bridge's speed cap) at ArduCopter's deceleration: well under the
            # capture's 12.6 m from 9.5 m/s
            assert 0.0 < worst < 12.6
            assert wait_until(lambda: outside_by_m(rec.last_telemetry()["lat"], rec.last_telemetry()["lon"]) == 0,
                              wall(60))


SCRIPT = textwrap.dedent("""
    import sys, time
    from afar_blocks.core.autopilot import AutopilotBridge
    b = AutopilotBridge(sys.argv[1], clock="vehicle", vehicle_safety="require").start()
    def until(pred, t):
        end = time.monotonic() + t
        while time.monotonic() < end and not pred():
            time.sleep(0.02)
        return pred()
    assert until(lambda: b.safety()["state"] == "verified", 60), b.safety()
    for c in ({"action": "guided"}, {"action": "arm"}, {"action": "takeoff", "alt_m": 30.0}):
        b.send_command(c)
        until(lambda: False, 0.5)
    assert until(lambda: (b.telemetry or {}).get("alt_m", 0) > 29.0, 60), b.telemetry
    b.send_target({"lat": 35.7282, "lon": -78.6975, "alt_m": 30.0})
    print("flying", flush=True)
    time.sleep(600)
""")


def test_sigkill_of_the_mission_in_flight_returns_and_lands_by_the_gcs_failsafe(tmp_path):
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, ready_delay_s=READY_S) as v:
        proc = subprocess.Popen([PY, "-c", SCRIPT, v.address], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, cwd=REPO)
        try:
            line = proc.stdout.readline()
            if line.strip() != "flying":
                proc.wait(5)
                pytest.fail(f"the mission process did not fly: {line!r} {proc.stderr.read()}")
            assert wait_until(lambda: v.state().mode == "GUIDED" and v.state().alt_m > 25, wall(10))
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            assert wait_until(lambda: v.state().mode == "RTL", wall(30)), v.state()
            t_fs = [t for t, _sev, text in list(v.events) if text == "GCS Failsafe"]
            assert t_fs, list(v.events)[-5:]
            # on the vehicle's clock: FS_GCS_TIMEOUT (5 s) after the last heartbeat of the killed bridge, plus
            # at most a second of ArduPilot's failsafe check (the capture: 5.34 s)
            assert 5.0 <= t_fs[0] - v._gcs_last_hb <= 6.0, (t_fs, v._gcs_last_hb)
            assert wait_until(lambda: not v.state().armed, wall(200)), v.state()
            st = v.state()
            assert st.alt_m < 0.5 and distance_m(st.lat, st.lon, *AFAR_FIELD.launch) < 5.0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)

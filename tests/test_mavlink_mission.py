"""The whole sequence against the emulator running as its own process (afar_vehicle_sim), over TCP as SITL
serves it: connect, GUIDED, arm, take off to 40 m, fly to the three paper waypoints in turn, RTL and land,
with the bridge's telemetry checked against the emulator's true state (its --truth log). And a plain pymavlink
ground-station script, written the way one is written for ArduPilot's SITL, flies it unchanged."""
import json
import math
import signal

import numpy as np
import pytest

from afar_blocks.core.autopilot import AutopilotBridge
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.geodesy import distance_m
from afar_blocks.sim.vehicle import DEFAULT_HOME, VehicleParams
from mavlink_testutil import Recorder, VehicleProcess, command, wait_until

K = 10.0  # emulator speed-up: the ~120 s mission takes ~12 s
P = VehicleParams()
WAYPOINTS = [(35.727753, -78.696723), (35.727764, -78.697129), (35.728132, -78.696719)]  # DESIGN.md, paper
# Telemetry vs truth at the same vehicle time differs only by the position estimate's error: a stationary
# Gauss-Markov process of sigma gps_noise_m per horizontal axis (alt_noise_m vertically), so the horizontal
# error is Rayleigh(sigma): P(> 6 sigma) = exp(-18) ~ 1.5e-8 per sample. Add 2 cm for the 1e-7 degree wire
# resolution and the linear interpolation of the 50 Hz truth (a dt^2/8 < 1 mm).
TOL_H = 6 * P.gps_noise_m + 0.02
TOL_V = 6 * P.alt_noise_m + 0.01


def wall(sim_s):
    """Wall seconds to allow for sim_s seconds of flight: 3x the nominal, plus 5 s for a loaded machine."""
    return 3 * sim_s / K + 5


def interp_truth(truth, t):
    tb = truth["t_boot"]
    return {k: float(np.interp(t, tb, truth[k])) for k in ("lat", "lon", "alt_m")}


def test_whole_mission_telemetry_tracks_the_true_state(tmp_path):
    truth_path = tmp_path / "truth.jsonl"
    with VehicleProcess("--listen", "tcp:127.0.0.1:0", "--speedup", str(K), "--seed", "7",
                        "--truth", str(truth_path), "--truth-hz", str(P.physics_hz)) as vp:
        rec = Recorder()
        bridge = AutopilotBridge(vp.address, clock=ScaledClock(K), on_status=rec.on_status,
                                 on_telemetry=rec.on_telemetry, command_timeout_s=3.0)
        with bridge:
            assert wait_until(lambda: bridge.link_up, 10), rec.status
            assert wait_until(lambda: (rec.last_telemetry() or {}).get("gps_ok"), 10)
            for cmd in ({"action": "guided"}, {"action": "arm"}, {"action": "takeoff", "alt_m": 40.0}):
                st = command(bridge, rec, cmd, wall(10))
                assert st["ok"], st
            assert wait_until(lambda: rec.last_telemetry()["alt_m"] > 39.0, wall(40 / P.speed_up + 5))
            for lat, lon in WAYPOINTS:
                tid = bridge.send_target({"lat": lat, "lon": lon, "alt_m": 40.0, "heading_deg": 315.0,
                                          "speed_mps": 5.0, "reason": "paper waypoint"})
                st = rec.wait_id(tid, wall(5))
                assert st is not None and st["result"] == "sent", st

                def arrived(lat=lat, lon=lon):
                    t = rec.last_telemetry()
                    return (distance_m(lat, lon, t["lat"], t["lon"]) < TOL_H
                            and math.hypot(t["vn_mps"], t["ve_mps"]) < 0.2)
                assert wait_until(arrived, wall(120 / 5 + 10)), rec.last_telemetry()
            st = command(bridge, rec, {"action": "rtl"}, wall(10))
            assert st["ok"], st
            # climb (already above RTL_ALT), return at WPNAV_SPEED, loiter, descend at SPEED_DN then LAND_SPEED
            rtl_s = 150 / P.wpnav_speed + P.rtl_loit_time + 30 / P.speed_dn + P.land_alt_low / P.land_speed
            assert wait_until(lambda: not rec.last_telemetry()["armed"], wall(rtl_s + 10)), rec.last_telemetry()
            stats = bridge.stats()
        rc, out, err = vp.stop()
    assert rc == 0, err
    assert "afar_vehicle_sim: stopped" in out

    rows = [json.loads(line) for line in truth_path.read_text().splitlines()]
    truth = {k: np.array([r[k] for r in rows]) for k in ("t_boot", "lat", "lon", "alt_m")}
    tel = [t for t in rec.telemetry if t["gps_ok"]]
    assert len(tel) > 0.8 * 10 * truth["t_boot"][-1] * 0.9  # ~10 Hz for the whole flight
    # 1. by the vehicle's own time stamp: only the estimate's noise separates them
    eh, ev = [], []
    for t in tel:
        tr = interp_truth(truth, t["t_vehicle"])
        eh.append(float(distance_m(tr["lat"], tr["lon"], t["lat"], t["lon"])))
        ev.append(abs(tr["alt_m"] - t["alt_m"]))
    assert max(eh) < TOL_H and max(ev) < TOL_V, (max(eh), max(ev))
    assert np.median(eh) > 0.01  # the GPS noise is really there
    # 2. by arrival time on the mission clock: the extra error is the latency times the speed
    d = np.array([t["t"] - t["t_vehicle"] for t in tel])
    lag = d - d.min()  # latency above the smallest one, in mission seconds
    vmax = max(P.wpnav_speed, 5.0)
    for t, lg in zip(tel, lag):
        tr = interp_truth(truth, t["t_vehicle"] + lg)
        assert distance_m(tr["lat"], tr["lon"], t["lat"], t["lon"]) < TOL_H + vmax * lg + 1e-6
    # the timing itself is measured by bench/bench_mavlink.py; here only a loose bound (4x the 50 ms target)
    assert np.median(lag) < 0.2 * K
    # 3. the mission as flown: the speed cap held in GUIDED, home reached, landed and disarmed
    rows_g = [r for r in rows if r["mode"] == "GUIDED" and not r["landed"]]
    vh = max(math.hypot(r["vn_mps"], r["ve_mps"]) for r in rows_g)
    assert vh <= 5.0 + 1e-6, vh
    last = rows[-1]
    assert last["landed"] and not last["armed"] and last["mode"] == "RTL"
    assert distance_m(DEFAULT_HOME[0], DEFAULT_HOME[1], last["lat"], last["lon"]) < 1.0
    assert max(r["alt_m"] for r in rows) < 40.5
    assert stats.get("link_losses", 0) == 0 or rec.events("link", up=True)  # a flap on a loaded box recovers
    assert stats.get("internal_errors", 0) == 0


def test_a_sitl_style_pymavlink_script_flies_the_emulator_unchanged():
    """What a ground station written for SITL does: mavutil tcp:...:5760-style connection, wait_heartbeat,
    set_mode('GUIDED'), arducopter_arm, takeoff, REQUEST_DATA_STREAM, params, RTL."""
    from pymavlink import mavutil
    # ready at once: this script arms without waiting (test_emulator_conformance runs one that waits, as SITL needs)
    with VehicleProcess("--listen", "tcp:127.0.0.1:0", "--speedup", str(K), "--ready-delay", "0") as vp:
        m = mavutil.mavlink_connection(vp.address, source_system=255)
        try:
            assert m.wait_heartbeat(timeout=10) is not None
            assert m.mav_type == mavutil.mavlink.MAV_TYPE_QUADROTOR and m.flightmode == "STABILIZE"
            assert m.mode_mapping()["GUIDED"] == 4
            m.set_mode("GUIDED")
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
            m.arducopter_arm()
            m.motors_armed_wait()
            m.mav.command_long_send(m.target_system, m.target_component, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0,
                                    0, 0, 0, 0, 0, 0, 20)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert (ack.command, ack.result) == (mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0)
            m.mav.request_data_stream_send(m.target_system, m.target_component,
                                           mavutil.mavlink.MAV_DATA_STREAM_ALL, 4, 1)
            pos = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=wall(20 / P.speed_up + 5),
                               condition="GLOBAL_POSITION_INT.relative_alt > 19000")
            assert pos is not None
            m.param_fetch_one("WPNAV_SPEED")
            pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
            assert pv.param_id == "WPNAV_SPEED" and pv.param_value == pytest.approx(P.wpnav_speed * 100)
            m.set_mode_rtl()
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack.result == 0
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=5, condition="HEARTBEAT.custom_mode == 6")
            assert hb is not None
        finally:
            m.close()
        rc, out, _ = vp.stop(signal.SIGTERM)
    assert rc == 0 and "afar_vehicle_sim: stopped" in out

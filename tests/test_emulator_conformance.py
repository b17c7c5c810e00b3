"""Conformance (b): the ground-station sequences of the ArduCopter 4.5.6 SITL captures, run against the emulator
(at 10x, over a real loopback socket, plain pymavlink), compared with the captures themselves.

Tolerances, and where they come from (the captures: ../shared/data/ardupilot-sitl/):
- readiness delay (GPS fix >= 3, EKF_STATUS_REPORT absolute position without constant-position mode, SYS_STATUS
  prearm bit, all at once): READY_TOL_S = 2.5 s = the spread of the three SITL captures that show it (40.3, 41.4,
  40.5 s: 1.1 s) + one SYS_STATUS/EKF_STATUS_REPORT period at 4 Hz (0.25 s: readiness is seen at the next one)
  + 1 s (SITL's times run from its first heartbeat, which comes up to a heartbeat period after it boots);
- take-off to 38 m (95 % of 40 m): CLIMB_TOL_S = 1.5 s = the spread of the four captures (18.98..19.94 s: 1 s)
  + one GLOBAL_POSITION_INT period (0.25 s) + the 0.25 s the emulator's physics and the script's polling add;
- message rates per phase: |emulator - SITL| <= 5 % + 2 / T Hz: two messages of window-edge quantisation in a
  window of T s, plus 5 %, over 3x the largest deviation of a steady SITL stream from its nominal rate in these
  windows (3.96 for 4 Hz: 1 %) with margin for the emulator's 20-ms physics step (0.5 % at 4 Hz);
- phases: the same order; heartbeat states: every state SITL held for two heartbeats or more appears in the same
  order (a state held for a single heartbeat depends on the script's own latency, compressed by the speed-up);
- fence: the overshoot past the polygon after the breach within OVERSHOOT_TOL_M = 5 m of SITL's 12.6 m: the
  crossing speed (9.5..10 m/s) gives 12.5..13.9 m at the 3.6 m/s^2 braking, and the overshoot is sampled at the
  4 Hz of GLOBAL_POSITION_INT (2.5 m at 10 m/s) on an estimate with 0.5 m of GPS error;
- GCS failsafe: the "GCS Failsafe" text FS_GCS_TIMEOUT (5 s) after the last GCS heartbeat: SITL 5.34 s; the
  emulator's between 5 s and 5 s + its step + the script's heartbeat and poll periods (1 s).
Not emulated, so not compared: TIMESYNC and TERRAIN_REQUEST (ArduPilot asking the GCS), the PARAM_VALUEs it
saves by itself (calibration, statistics), and POSITION_TARGET_GLOBAL_INT's rate (present only: SITL sent it at
1, 1.2, 3.8 and 4 Hz under the same request, in the leftover slots of its stream scheduler).
"""
from pathlib import Path

import pytest

from afar_blocks.core.mavlink_transport import mavlink2 as M
from afar_blocks.sim import capture_profile as cp
from afar_blocks.sim import gcs_check

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ardupilot-sitl"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/ardupilot-sitl")
K = 10.0  # ~30 streams x 4 Hz x K messages per wall second for a pymavlink script on a shared 2-core machine
HOME = (35.727436, -78.696587, 0.0, 0.0)  # SITL's --home of the captures
READY_TOL_S = 2.5
CLIMB_TOL_S = 1.5
OVERSHOOT_TOL_M = 5.0
NOT_EMULATED = {"TIMESYNC", "TERRAIN_REQUEST", "PARAM_VALUE"}
RATE_EXEMPT = NOT_EMULATED | {"POSITION_TARGET_GLOBAL_INT", "STATUSTEXT", "COMMAND_ACK", "HOME_POSITION",
                              "GPS_GLOBAL_ORIGIN", "MISSION_REQUEST", "MISSION_ACK", "MISSION_COUNT",
                              "MISSION_ITEM_INT", "LOCAL_POSITION_NED", "WIND"}


def _capture(name):
    path = DATA / f"{name}.tlog"
    if not path.exists():
        pytest.skip(f"no SITL capture {path}")
    return cp.profile(cp.load_tlog(path))


def _emulate(script):
    """One of the ground-station scripts against the emulator at K x real time (gcs_check.run_on_emulator: the
    vehicle's side tapped at its socket, as the captures were; DISARM_DELAY 60 s, see there)."""
    prof, res, recs, v, _, _ = gcs_check.run_on_emulator(script, K, wall_limit_s=120, home=HOME, seed=1)
    assert v.stats().get("internal_errors", 0) == 0
    return prof, res, recs, v


def _long_heartbeat_states(records):
    """Heartbeat states (base_mode, custom_mode, system_status) the vehicle sent at least twice in a row."""
    runs = []
    for r in records:
        if r.from_vehicle and r.msg.get_type() == "HEARTBEAT":
            k = (r.msg.base_mode, r.msg.custom_mode, r.msg.system_status)
            if runs and runs[-1][0] == k:
                runs[-1][1] += 1
            else:
                runs.append([k, 1])
    return [k for k, n in runs if n >= 2]


def _is_subsequence(small, big):
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def _compare_rates(cap, emu):
    bad = []
    for w, rates in cap.rates.items():
        a, b = cap.windows[w]
        tol_abs = 2.0 / (b - a)
        for typ, r in rates.items():
            if typ in RATE_EXEMPT or r < 0.5:
                continue
            got = emu.rates.get(w, {}).get(typ, 0.0)
            if abs(got - r) > 0.05 * r + tol_abs:
                bad.append((w, typ, round(r, 3), round(got, 3)))
    return bad


def _common_checks(cap, emu):
    # message types: everything SITL sent that is emulated
    missing = (cap.types - NOT_EMULATED) - emu.types
    assert not missing, missing
    assert not _compare_rates(cap, emu), _compare_rates(cap, emu)
    # phases in the same order, readiness and climb within their tolerances
    common = [p for p in cap.order() if p in emu.phases]
    assert common == [p for p in emu.order() if p in cap.phases] and set(cap.phases) <= set(emu.phases), \
        (cap.order(), emu.order())
    assert emu.readiness_s == pytest.approx(cap.readiness_s, abs=READY_TOL_S)
    assert emu.takeoff_to_alt_s == pytest.approx(cap.takeoff_to_alt_s, abs=CLIMB_TOL_S)


def test_guided_check_sequence_matches_the_capture():
    cap = _capture("gcs-guided-check")
    emu, res, recs, v = _emulate(gcs_check.guided_check)
    assert res["passed"] and res["arm_ack"] == res["takeoff_ack"] == res["land_ack"] == M.MAV_RESULT_ACCEPTED
    _common_checks(cap, emu)
    # ~25 types at 4 Hz in flight from REQUEST_DATA_STREAM(all, 4); GLOBAL_POSITION_INT at its 5 Hz interval
    four_hz = [t for t, r in emu.rates["flight"].items() if abs(r - 4.0) < 0.25]
    assert len(four_hz) >= 25, four_hz
    assert emu.rates["flight"]["GLOBAL_POSITION_INT"] == pytest.approx(5.0, abs=0.25)
    assert emu.rates["flight"]["HEARTBEAT"] == pytest.approx(1.0, abs=0.15)
    # the heartbeat states SITL held (after the boot state, over before a client connects to the emulator)
    want = [k for k in _long_heartbeat_states(cp.load_tlog(DATA / "gcs-guided-check.tlog")) if k != (81, 0, 4)]
    assert _is_subsequence(want, _long_heartbeat_states(recs)), (want, _long_heartbeat_states(recs))
    # the texts a ground station shows, in SITL's order
    texts = [t for _, _, t in emu.texts]
    for seq in (["EKF3 IMU0 origin set", "EKF3 IMU0 is using GPS", "Arming motors", "Disarming motors"],):
        assert _is_subsequence(seq, texts), texts
    hit = [t for t, _, x in emu.texts if x.startswith("SIM Hit ground")]
    dis = [t for t, _, x in emu.texts if x == "Disarming motors"]
    assert hit and dis and 1.5 <= dis[0] - hit[0] <= 2.6  # SITL: 2.06..2.08 s, + one step and the 4 Hz sampling
    # GUIDED targets echoed as POSITION_TARGET_GLOBAL_INT
    assert "POSITION_TARGET_GLOBAL_INT" in emu.rates["flight"]


def test_fence_sequence_matches_the_capture():
    cap = _capture("fence")
    emu, res, recs, v = _emulate(gcs_check.fence_check)
    assert res["passed"]
    _common_checks(cap, emu)
    R32, I8 = M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT8
    # what the fence capture's console shows: the values before, and the echo's type (REAL32 when = default)
    p = res["params"]
    assert p["FENCE_TYPE"] == ((7.0, I8), (7.0, R32)) and p["FENCE_ACTION"] == ((1.0, I8), (1.0, R32))
    assert p["FENCE_ALT_MAX"] == ((100.0, R32), (100.0, R32)) and p["FENCE_MARGIN"] == ((2.0, R32), (2.0, R32))
    assert p["FENCE_RADIUS"] == ((150.0, R32), (300.0, R32)) and p["FENCE_ENABLE"][0] == (0.0, I8)
    assert res["enable_param"] == (1.0, I8)
    assert res["requests"] == ["MISSION_REQUEST"] * 4  # not _INT, as ArduPilot asks
    assert res["upload_ack"] == (M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_FENCE)
    assert res["read_back"] == [(x, y, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_FRAME_GLOBAL, 4.0)
                                for x, y in gcs_check.FENCE_POLYGON_E7]
    texts = [t for _, _, t in emu.texts]
    assert "Fence Indexed OK" in texts and "PreArm: Fence enabled, need position estimate" in texts
    # the target outside: no echo, no ACK, no motion (0.5-m GPS error: 3 m is 6 sigma), still GUIDED
    r = res["refused"]
    assert r["echoes"] == 0 and r["acks"] == 0 and r["moved_m"] < 3.0 and r["mode"] == 4, r
    # the breach: RTL, FENCE_STATUS breach BOUNDARY, one "Fence Breached", an overshoot like SITL's, landed home
    assert res["fence_status"] == (1, 1, 3)
    assert texts.count("Fence Breached") == 1
    edge_m = (gcs_check.FENCE_POLYGON_E7[0][0] / 1e7 - HOME[0]) * gcs_check.M_PER_DEG_LAT
    assert edge_m - res["min_north_m"] == pytest.approx(12.6, abs=OVERSHOOT_TOL_M)
    assert v.state().landed and not v.state().armed and v.state().mode == "RTL"
    assert abs(v.state().north_m) < 2 and abs(v.state().east_m) < 2
    assert all(a[2] == M.MAV_RESULT_ACCEPTED for a in emu.acks)  # as in SITL: all 7 ACKs accepted


def test_gcs_failsafe_sequence_matches_the_capture():
    cap = _capture("gcs-failsafe")
    emu, res, recs, v = _emulate(gcs_check.failsafe_check)
    assert res["passed"]
    _common_checks(cap, emu)
    R32, I8, I16 = M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16
    assert res["params"] == {"FS_GCS_ENABLE": ((0.0, I8), (1.0, I8)), "FS_GCS_TIMEOUT": ((5.0, R32), (5.0, R32)),
                             "SYSID_MYGCS": ((255.0, I16), None)}
    t_fs = next(r.t for r in recs if r.from_vehicle and r.msg.get_type() == "STATUSTEXT"
                and r.msg.text == "GCS Failsafe")
    last_hb = max(r.t for r in recs if not r.from_vehicle and r.msg.get_type() == "HEARTBEAT" and r.t < t_fs)
    # SITL: 5.34 s. The emulator checks every physics step on the vehicle clock, run here at 10x: a tenth of a
    # second of wall-clock lag in the script's last heartbeat or the vehicle's loop (a loaded 2-core machine)
    # is a second of vehicle time, so the upper bound allows 1.5 s; a failsafe that fired late by a whole
    # FS_GCS_TIMEOUT or early, before the timeout, still fails.
    assert 5.0 <= t_fs - last_hb <= 5.34 + 1.5
    assert res["status_in_failsafe"] == M.MAV_STATE_CRITICAL and res["final_mode"] == 6
    # CRITICAL from the failsafe until the heartbeats are back; STANDBY after "GCS Failsafe Cleared"
    want = [(217, 4, 4), (217, 6, 5), (89, 6, 5), (89, 6, 3)]
    assert _is_subsequence(want, _long_heartbeat_states(recs)), _long_heartbeat_states(recs)
    texts = [t for _, _, t in emu.texts]
    assert _is_subsequence(["GCS Failsafe", "Disarming motors", "GCS Failsafe Cleared"], texts), texts
    assert v.state().landed and abs(v.state().north_m) < 2

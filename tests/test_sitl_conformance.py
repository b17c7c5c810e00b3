"""Conformance on the real ArduCopter 4.5.6 SITL captures (../shared/data/ardupilot-sitl), without SITL.

Each capture's autopilot side is replayed into the bridge over a real loopback TCP socket, packet by packet in
the recorded order and at the recorded moments, sped up K times; the bridge runs on ``clock="vehicle"`` (the
autopilot's own time_boot_ms, which the replay leaves untouched), so its clock follows the replay. The bridge
must reach the conclusions the capture shows, at the moments it shows them: the link up at the first
heartbeat, every mode/arming change, "ready" when GPS, EKF and the pre-arm bit all say so, every position,
every STATUSTEXT, the fence breach and its clearing, landed and disarmed at the end, and the ACKs sorted into
ours (255:191, the bridge's own in the afar-sim-mission capture) and other ground stations' (255:190).

Moments are compared on the autopilot's clock. The bridge time-stamps an event with its vehicle clock,
extrapolated from the last time-stamped message (4 Hz streams: at most 0.25 s old), so the typical (median)
error must be within 0.25 s; a stall of the test process (SLACK_WALL_S of wall time, twice: the replay's thread
and the bridge's) costs up to 2 x SLACK_WALL_S x K more, which bounds every single moment. On a machine so
loaded that the replay itself falls further behind its schedule, what it measured (CaptureReplay.stall_s,
around the moment) times K is allowed on top: the extrapolating clock runs on through a stall. And when the
bridge's own thread falls behind the stream (CPU-starved: on the machine loaded 9x over, seconds at K=10), a
conclusion is held to the moment it read the packet showing it: the bridge's lag there (its positions' stamps
minus their own time) is allowed, and the median is taken of the errors less that lag. Measured at K=10 on a
loaded machine (load ~3): median 0.004 s, worst 0.66 s. At 1x (slow) every position is held to the bound too.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from afar_blocks.core.autopilot import COPTER_MODES, AutopilotBridge
from afar_blocks.core.mavlink_transport import mavlink2 as M

from mavlink_testutil import SLACK_WALL_S, CaptureReplay, Recorder, wait_until

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ardupilot-sitl"
if not DATA.exists():
    DATA = Path("/work/shared/data/ardupilot-sitl")
CAPTURES = ("gcs-guided-check", "fence", "gcs-failsafe", "afar-sim-mission")
# afar-sim-mission: the mission was over (landed, disarmed) at ~250 s; the rest is the 600-s wait of issue 11
T_END = {"afar-sim-mission": 260.0}
K = 10.0
EKF_WAIT_S = 10.0  # AutopilotBridge's default ekf_wait_s

pytestmark = pytest.mark.skipif(not DATA.exists(), reason="the SITL captures are not on this machine")


def expected(replay: CaptureReplay) -> dict:
    """What the capture shows, straight from the packets (the reference the bridge is held to)."""
    boot = []  # (capture s, boot s) of every time-stamped message
    for t, m in replay.messages():
        if hasattr(m, "time_boot_ms") and m.get_type() in ("GLOBAL_POSITION_INT", "ATTITUDE", "SYSTEM_TIME"):
            boot.append((t, m.time_boot_ms / 1000.0))

    def boot_at(t):
        prev = [b for b in boot if b[0] <= t]
        ref = prev[-1] if prev else boot[0]
        return ref[1] + (t - ref[0])

    ev = {"modes": [], "ready": None, "gpi": [], "texts": [], "breach": [], "acks_ours": 0, "acks_others": 0,
          "first_hb": None}
    state = None
    gps = ekf = sensors = None
    # our old bridge (afar-sim-mission) never asked for EKF_STATUS_REPORT: the bridge then judges without it
    # EKF_WAIT_S after its clock is set (the first time stamp), on GPS and the pre-arm bit alone
    no_ekf = not replay.messages("EKF_STATUS_REPORT")
    fence = None
    for t, m in replay.messages():
        typ = m.get_type()
        if typ == "HEARTBEAT" and m.get_srcComponent() == 1:
            ev["first_hb"] = ev["first_hb"] or boot_at(t)
            s = (m.custom_mode, bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED))
            if s != state:
                ev["modes"].append((boot_at(t), s))
                state = s
        elif typ == "GPS_RAW_INT":
            gps = m.fix_type
        elif typ == "EKF_STATUS_REPORT":
            ekf = m.flags
        elif typ == "SYS_STATUS":
            sensors = (m.onboard_control_sensors_present, m.onboard_control_sensors_health)
        elif typ == "GLOBAL_POSITION_INT":
            ev["gpi"].append((m.time_boot_ms / 1000.0, m.lat, m.lon, m.relative_alt))
        elif typ == "STATUSTEXT":
            ev["texts"].append(m.text)
        elif typ == "FENCE_STATUS":
            if fence is not None and m.breach_status != fence:
                ev["breach"].append((boot_at(t), m.breach_status))
            fence = m.breach_status
        elif typ == "COMMAND_ACK":
            ev["acks_ours" if (m.target_system, m.target_component) == (255, 191) else "acks_others"] += 1
        if ev["ready"] is None and gps is not None and sensors is not None and (ekf is not None or no_ekf):
            need = M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_ABS
            prearm = not (sensors[0] & M.MAV_SYS_STATUS_PREARM_CHECK) or sensors[1] & M.MAV_SYS_STATUS_PREARM_CHECK
            ekf_ok = (boot_at(t) >= boot[0][1] + EKF_WAIT_S if no_ekf else
                      ekf & need == need and not ekf & M.EKF_CONST_POS_MODE)
            if gps >= 3 and ekf_ok and prearm:
                ev["ready"] = boot_at(t)
    return ev


def replay_into_bridge(name: str, speed: float, t_end=None):
    replay = CaptureReplay(DATA / f"{name}.tlog", speed, t_end=t_end)
    rec = Recorder()
    # ArduPilot's 1 Hz heartbeat, 3 s silence allowed as in flight, plus stalls of this process at K times (the
    # captures have no link loss: a loss here could only be the loaded test machine's, not the bridge's logic)
    b = AutopilotBridge(replay.address, clock="vehicle", on_status=rec.on_status, on_telemetry=rec.on_telemetry,
                        heartbeat_timeout_s=3.0 + 4 * SLACK_WALL_S * speed)
    try:
        b.start()
        dur = replay.packets[-1][0] - replay.t0
        assert replay.done.wait(dur / speed + 30), f"replay of {name} did not finish"
        n = replay.sent
        def taken():
            st = b.stats()
            return sum(st.get(k, 0) for k in ("rx_messages", "foreign", "other_component", "unknown_messages",
                                              "bad_data")) >= n
        assert wait_until(taken, 10), (n, b.stats())
        stats = b.stats()
    finally:
        b.stop()
        replay.close()
    return replay, rec, stats


def check_capture(name: str, speed: float, t_end=None):
    replay, rec, stats = replay_into_bridge(name, speed, t_end)
    ev = expected(replay)
    base = 0.25 + 2 * SLACK_WALL_S * speed

    def tol_at(t):  # t: capture s; the vehicle-clock moment of the capture is close enough for the window
        return base + speed * replay.stall_s(t - 10.0, t + 2.0)
    typical = 0.25 + speed * sorted(late for _t, late in replay.late)[len(replay.late) // 2]
    # how far behind the stream the bridge itself was around a moment: its positions' stamps minus their own
    # time (on a machine loaded 9x over it falls seconds behind at K=10); a conclusion is held to the moment
    # the bridge read the packet that shows it
    tel_lag = [(x["t_vehicle"], x["t"] - x["t_vehicle"]) for x in rec.telemetry]

    def lag_at(t):
        return max([0.0] + [d for tb, d in tel_lag if t - 2.0 <= tb <= t + 2.0])

    def lag_near(t):
        return max(0.0, min(tel_lag, key=lambda x: abs(x[0] - t))[1]) if tel_lag else 0.0
    errors = []
    # the link: up once, on the autopilot's heartbeat, locked onto system 1 although nothing said 1
    ups = rec.events("link", up=True)
    assert ups and ups[0]["target_system"] == 1 and all(u["target_system"] == 1 for u in ups), ups
    # the captures have no link loss; a stall of this process beyond the heartbeat timeout (seconds, on a machine
    # loaded 9x over) reads as one and must come back at once: every loss is followed by the link up again
    downs = rec.events("link", up=False)
    assert len(ups) == len(downs) + 1, (ups, downs)
    # every mode / arming change, in order, each at its moment (the first one is the link coming up)
    modes = rec.events("mode")
    names = {v: k for k, v in COPTER_MODES.items()}
    assert [(s["mode"], s["armed"]) for s in modes] == [(names[c], a) for _t, (c, a) in ev["modes"]], \
        (modes, ev["modes"])
    for s, (t, _st) in list(zip(modes, ev["modes"]))[1:]:  # the first: the link, before the clock is set
        errors.append(s["t"] - t - lag_near(t))
        assert abs(s["t"] - t) <= tol_at(t) + lag_at(t), (name, s, t)
    # ready when GPS, EKF and pre-arm all say so, not before; the capture's clients armed right then
    ready = [s for s in rec.events("ready") if s["ready"]]
    assert ready, rec.events("ready")[-3:]
    errors.append(ready[0]["t"] - ev["ready"] - lag_near(ev["ready"]))
    assert abs(ready[0]["t"] - ev["ready"]) <= tol_at(ev["ready"]) + lag_at(ev["ready"]), (name, ready[0], ev["ready"])
    # every position, exactly, stamped with the autopilot's time
    tel = rec.telemetry
    assert len(tel) == len(ev["gpi"])
    late = []
    for x, (tb, la, lo, ra) in zip(tel, ev["gpi"]):
        assert x["t_vehicle"] == tb
        if la or lo:
            assert (round(x["lat"] * 1e7), round(x["lon"] * 1e7)) == (la, lo) and x["alt_m"] == ra / 1000.0
        else:
            assert math.isnan(x["lat"])
        if abs(x["t"] - tb) > tol_at(tb):
            late.append((tb, x["t"] - tb))
    # a stall of the bridge's own thread stamps the backlog it then reads with the moment it reads it (the
    # replay cannot see that stall): sped up on a machine loaded 9x over, seconds of it were seen, so there only
    # the typical (median) moment is held below; at 1x every position is held to the bound
    if speed == 1.0:
        assert not late, late[:10]
        assert sorted(abs(x["t"] - x["t_vehicle"]) for x in tel)[len(tel) // 2] <= typical
    # landed and disarmed at the end, as the capture's last heartbeat says (its last position may precede it)
    assert modes[-1]["armed"] is False and tel[-1]["alt_m"] < 1.0 and any(s["armed"] for s in modes)
    # every STATUSTEXT, in order
    assert [s["text"] for s in rec.events("statustext")] == ev["texts"]
    # the fence: breached and cleared at the capture's moments
    fence = rec.events("fence")
    assert [(s["breach_status"]) for s in fence] == [b for _t, b in ev["breach"]]
    for s, (t, _b) in zip(fence, ev["breach"]):
        errors.append(s["t"] - t - lag_near(t))
        assert abs(s["t"] - t) <= tol_at(t) + lag_at(t)
    assert sorted(abs(e) for e in errors)[len(errors) // 2] <= typical, errors
    # ACKs: those addressed to 255:191 are ours; to 255:190 another ground station's, never taken as ours
    assert stats.get("acks", 0) == ev["acks_ours"] and stats.get("acks_for_others", 0) == ev["acks_others"]
    return replay, rec, ev


@pytest.mark.parametrize("name", CAPTURES)
def test_bridge_reaches_the_captures_conclusions_at_their_moments(name):
    replay, rec, ev = check_capture(name, K, T_END.get(name))
    if name == "fence":
        assert len(ev["breach"]) == 2  # the breach at 92.6 s and its clearing at 103.1 s (capture seconds)
        modes = [s["mode"] for s in rec.events("mode")]
        assert "RTL" in modes
    if name == "gcs-failsafe":
        texts = [s["text"] for s in rec.events("statustext")]
        assert "GCS Failsafe" in texts and "GCS Failsafe Cleared" in texts
    if name == "afar-sim-mission":
        assert ev["acks_ours"] > 10  # our own bridge's commands, answered


@pytest.mark.slow
@pytest.mark.parametrize("name", CAPTURES)
def test_full_length_replay_at_1x(name):
    check_capture(name, 1.0)

"""A mission whose search is shorter than the last mark ends when the vehicle has landed: the marks still due
are answered at once from what was measured (``"early": true`` and a reason, in the log, estimates.json and
summary.json) and the app exits 0, instead of waiting on the ground for the 600-s mark (issue 11, item 1: what
ArduCopter SITL showed, ../shared/data/ardupilot-sitl/afar-sim-mission.console.txt).

At every level: afar_sim --readings, afar_sim --iq with its built-in vehicle emulator and with
afar_vehicle_sim in its own process behind --autopilot tcp:127.0.0.1:PORT (where SITL would be), and
afar_rx_usrp --autopilot, whose B210 is stood in for by a recording played through a file source (see
tests/test_sim_rx_usrp.py: the one piece of hardware we cannot have here).

The flights are made short with the vehicle's own ArduPilot parameters: search altitude 20 m (the floor of the
altitude limits), a climb at 5 m/s, and LAND at the end (down at WPNAV_SPEED_DN 5 m/s to LAND_ALT_LOW 5 m,
then LAND_SPEED 2 m/s): take-off ~5 s, search 8 s, landing ~6 s, and the landing detector's ~1 s; every
mission is over after well under a minute of its clock."""
import json
import re
import subprocess

from test_sim_rx_usrp import _file_rx, recording  # noqa: F401 - the B210's stand-in and its recording

from afar_blocks.core.jsonlog import read_jsonl

MISSION = {"search_alt_m": 20.0, "end_action": "land"}
# ready at once: these tests are about the end of the mission, not ArduCopter's 40-s boot (which the emulator
# keeps by default and tests/test_emulator_conformance.py checks)
VEHICLE = {"speed_up": 5.0, "speed_dn": 5.0, "land_speed": 2.0, "land_alt_low": 5.0, "ready_delay_s": 0.0}
VEHICLE_PARAMS = ["WPNAV_SPEED_UP=500", "WPNAV_SPEED_DN=500", "LAND_SPEED=200", "LAND_ALT_LOW=500"]
DURATION_S = 8.0
# the mission clock at landing: take-off (20 m at 5 m/s, plus the arm and GUIDED round trips) + search + landing
# (15 m at 5 m/s, 5 m at 2 m/s, the landing detector): under 30 s; 60 s leaves room for a loaded machine's
# late telemetry and is still ten times less than the 600-s mark a waiting mission would have reached.
LANDED_BY_S = 60.0


def _check_early_marks(out, *, summary=True):
    """Both marks in the log, given on landing and marked early; the log ends with a done mission."""
    recs = read_jsonl(out / "mission.jsonl", strict=True)
    marks = {r["mark"]: r for r in recs if r["kind"] == "estimate" and r["mark"] != "live"}
    assert set(marks) == {"3min", "10min"}, sorted(marks)
    for name, mark_s in (("3min", 180.0), ("10min", 600.0)):
        e = marks[name]
        assert e["early"] is True and f"before the {mark_s:g}-s mark" in e["reason"], e
        assert e["t_mission"] < LANDED_BY_S and e["mark_s"] == mark_s
    phases = [r["to"] for r in recs if r["kind"] == "phase"]
    assert phases[-1] == "done"
    # flown as planned: one climb into the search, the autopilot never took over (a GCS failsafe's RTL, say)
    assert phases.count("takeoff") == 1 and "search" in phases, phases
    assert not [r for r in recs if r["kind"] == "takeover"]
    assert recs[-1]["kind"] == "end" and recs[-1]["done"] is True
    if summary:
        s = json.loads((out / "summary.json").read_text())
        assert s["done"] and [m["mark"] for m in s["marks"]] == ["3min", "10min"]
        assert all(m["early"] for m in s["marks"])
        est = json.loads((out / "estimates.json").read_text())
        assert all(m["early"] and m["reason"] for m in est["marks"])
    return recs


def _afar_sim(repo, venv_python, tmp_path, *extra, timeout=240):
    cfg = tmp_path / "short.json"
    cfg.write_text(json.dumps({"mission": MISSION, "vehicle": VEHICLE}))
    out = tmp_path / "out"
    r = subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), "--duration", str(DURATION_S), "--config",
                        str(cfg), "--out", str(out), "--zmq", "none", *extra],
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    assert "mission: complete" in r.stdout and "early: the mission was done before this mark" in r.stdout
    return out, r


def test_reading_level_mission_ends_on_landing(repo, venv_python, tmp_path):
    out, r = _afar_sim(repo, venv_python, tmp_path, "--readings")
    recs = _check_early_marks(out)
    # the reading-level runner stops with the mission: its simulated time ends near the landing, not at 600 s
    assert json.loads((out / "summary.json").read_text())["stats"]["sim_s"] < LANDED_BY_S + 10
    assert recs[0]["level"] == "readings"


def test_iq_level_mission_with_the_built_in_emulator_ends_on_landing(repo, venv_python, tmp_path):
    out, r = _afar_sim(repo, venv_python, tmp_path, "--iq")
    _check_early_marks(out)
    s = json.loads((out / "summary.json").read_text())
    # the twin's simulated clock stopped soon after the landing (the app's loop polls every 0.25 s)
    assert s["stats"]["sim_s"] - s["t0"] < LANDED_BY_S + 10


def test_iq_level_mission_against_an_external_autopilot_ends_on_landing(repo, venv_python, tmp_path):
    """afar_vehicle_sim where SITL would be, 3x faster than real time, on its own clock (the bridge's 1-Hz GCS
    heartbeat is then 3 s apart on the vehicle's clock, 2 s inside the 5-s FS_GCS_TIMEOUT it sets; at 4x, 1 s)."""
    veh = subprocess.Popen([venv_python, str(repo / "apps" / "afar_vehicle_sim"), "--listen", "tcp:127.0.0.1:0",
                            "--speedup", "3", *[a for p in VEHICLE_PARAMS for a in ("--param", p)]],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        m = re.search(r"serving MAVLink on (tcp:127\.0\.0\.1:\d+)", veh.stdout.readline())
        assert m
        out, r = _afar_sim(repo, venv_python, tmp_path, "--iq", "--autopilot", m.group(1))
        assert f"autopilot {m.group(1)}" in r.stdout
        _check_early_marks(out)
    finally:
        veh.terminate()
        veh.wait(10)
    assert veh.returncode == 0


def test_rx_usrp_mission_exits_once_done(recording, tmp_path):  # noqa: F811 - the fixture imported above
    """afar_rx_usrp --autopilot on the host's clock, the vehicle emulator on it too, as a real autopilot: no
    --duration, and it returns by itself once the vehicle has landed, with both marks given early. (Not faster
    than real time: the bridge sets ArduPilot's FS_GCS_TIMEOUT of 5 s and beats at 1 Hz of wall clock, which a
    vehicle 5x faster sees every 5 s of its own; its GCS failsafe then tripped now and then, an RTL in the
    climb.)"""
    from afar_blocks.apps import rx_usrp
    from afar_blocks.core.clock import WallClock
    from afar_blocks.sim.vehicle import VehicleSim
    veh = VehicleSim("tcp:127.0.0.1:0", clock=WallClock(), seed=1, **VEHICLE).start()
    cfg = tmp_path / "short.json"
    cfg.write_text(json.dumps({"mission": dict(MISSION, end_s=DURATION_S)}))
    out = tmp_path / "flight"
    try:
        rc = rx_usrp.main(["--autopilot", veh.address, "--out", str(out), "--zmq", "none", "-q", "--config",
                           str(cfg)], flowgraph=_file_rx(recording))
        st = veh.state()
    finally:
        veh.stop()
    assert rc == 0
    assert st.landed and not st.armed
    _check_early_marks(out)

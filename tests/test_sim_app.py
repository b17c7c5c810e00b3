"""afar_sim as a user meets it where the IQ level is not the point: the reading-level mission with faults and
all its files, against an external autopilot (afar_vehicle_sim in its own process, standing where ArduPilot's
SITL would, on its own faster-than-real-time clock), and the errors a wrong command line gets."""
import json
import re
import subprocess

import numpy as np
import pytest

from afar_blocks.apps import sim
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.jsonlog import read_jsonl
from afar_blocks.core.mission_record import parse_fault


def test_reading_level_mission_with_faults(tmp_path, repo, venv_python):
    out = tmp_path / "out"
    r = subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), "--readings", "--seed", "3", "--marks",
                        "60,150", "--out", str(out), "-q", "--fault", "gps_dropout:20:10", "--fault",
                        "link_down:40:5", "--fault", "interference:70:8:30", "--fault", "gap:90:0.2"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ESTIMATE at the 60s mark" in r.stdout and "summary (readings-level" in r.stdout
    names = {p.name for p in out.iterdir()}
    assert {"mission.jsonl", "samples.csv", "estimates.json", "summary.json", "path.geojson", "path.kml",
            "map_60s.png", "map_150s.png"} <= names
    assert "readings.csv" not in names  # the reading-level runner keeps samples, not readings
    est = json.loads((out / "estimates.json").read_text())
    assert [e["mark"] for e in est["marks"]] == ["60s", "150s"] and all(e["error_m"] >= 0 for e in est["marks"])
    recs = read_jsonl(out / "mission.jsonl", strict=True)
    kinds = [x["kind"] for x in recs]
    assert kinds[0] == "run" and kinds[-1] == "end" and "takeoff" in kinds
    assert [x["fault"] for x in recs if x["kind"] == "fault"] == ["gps_dropout", "link_down", "interference", "gap"]
    s = json.loads((out / "summary.json").read_text())
    assert s["done"] and s["stats"]["filter"]["no_telemetry"] >= 8 * 30  # the dropout's readings left out


def test_a_fresh_run_replaces_the_previous_mission(tmp_path, repo, venv_python):
    cmd = [venv_python, str(repo / "apps" / "afar_sim"), "--readings", "--marks", "20,40", "--out", str(tmp_path), "-q"]
    assert subprocess.run(cmd, capture_output=True, timeout=60).returncode == 0
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "replacing the earlier mission" in r.stdout
    assert sum(1 for x in read_jsonl(tmp_path / "mission.jsonl") if x["kind"] == "run") == 1
    # but a folder with a log afar_sim did not write (a real flight's) is never touched
    flight = tmp_path / "flight"
    flight.mkdir()
    (flight / "mission.jsonl").write_text(json.dumps({"kind": "run", "level": "usrp"}) + "\n")
    r = subprocess.run(cmd[:-3] + ["--out", str(flight), "-q"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "did not write" in r.stderr
    assert (flight / "mission.jsonl").read_text().count("\n") == 1


def test_against_an_external_autopilot_on_its_own_clock(tmp_path, repo, venv_python):
    """afar_vehicle_sim serves MAVLink where SITL would, 3x faster than real time (its ScaledClock); afar_sim
    takes the mission clock from it (the bridge's clock="vehicle") and the twin follows its telemetry."""
    veh = subprocess.Popen([venv_python, str(repo / "apps" / "afar_vehicle_sim"), "--listen", "tcp:127.0.0.1:0",
                            "--speedup", "3", "--param", "WPNAV_SPEED_UP=500"], stdout=subprocess.PIPE, text=True)
    try:
        m = re.search(r"serving MAVLink on (tcp:127\.0\.0\.1:\d+)", veh.stdout.readline())
        assert m
        cfg = tmp_path / "short.json"
        cfg.write_text(json.dumps({"mission": {"marks_s": [15.0, 30.0], "end_action": "hold"}}))
        out = tmp_path / "out"
        r = subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), "--iq", "--autopilot", m.group(1),
                            "--config", str(cfg), "--out", str(out), "--zmq", "none"],
                           capture_output=True, text=True, timeout=180)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        assert f"autopilot {m.group(1)}" in r.stdout
        s = json.loads((out / "summary.json").read_text())
        assert s["done"] and [x["mark"] for x in s["marks"]] == ["15s", "30s"]
        assert "vehicle" not in s["stats"]  # no emulator of our own
        recs = read_jsonl(out / "mission.jsonl")
        pos = [x for x in recs if x["kind"] == "position"]
        # the mission clock is the autopilot's: its time since boot, running 3x faster than the wall
        assert s["stats"]["x_real_time"] > 1.5
        assert pos[-1]["t"] - pos[0]["t"] > 30 and all(AFAR_FIELD.drone_box.contains(p["lat"], p["lon"], -20)
                                                       for p in pos)
        assert sum(1 for x in recs if x["kind"] == "sample") >= 10
    finally:
        veh.terminate()
        veh.wait(10)


def test_an_autopilot_away_from_the_field_is_refused(tmp_path, repo, venv_python):
    veh = subprocess.Popen([venv_python, str(repo / "apps" / "afar_vehicle_sim"), "--listen", "tcp:127.0.0.1:0",
                            "--home", "40.0,-105.0,1600,0"], stdout=subprocess.PIPE, text=True)
    try:
        m = re.search(r"serving MAVLink on (tcp:127\.0\.0\.1:\d+)", veh.stdout.readline())
        r = subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), "--autopilot", m.group(1), "--out",
                            str(tmp_path), "--zmq", "none"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "km from the AFAR launch point" in r.stderr
    finally:
        veh.terminate()
        veh.wait(10)


@pytest.mark.parametrize("argv, says", [
    (["--fault", "meteor:10"], "kind must be one of"),
    (["--fault", "gap:-1"], "T must be"),
    (["--marks", "60,x"], "--marks"),
    (["--duration", "-5"], "--duration"),
    (["--resume", "/nonexistent/mission.jsonl"], "no such mission log"),
    (["--readings", "--autopilot", "tcp:127.0.0.1:5760"], "--autopilot"),
])
def test_command_line_errors(argv, says, capsys):
    assert sim.main(argv) == 2
    assert says in capsys.readouterr().err


def test_resume_takes_its_settings_from_the_log(tmp_path, capsys):
    log = tmp_path / "mission.jsonl"
    log.write_text(json.dumps({"kind": "run", "level": "iq", "preset": "default", "seed": 1, "rover": [35.728, -78.697],
                               "config": {}, "faults": []}) + "\n")
    assert sim.main(["--resume", str(log), "--preset", "paper"]) == 2
    assert "--resume takes --preset from the log" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"misson": {}}))
    assert sim.main(["--config", str(bad)]) == 2
    assert "unknown section" in capsys.readouterr().err


def test_fault_syntax():
    assert parse_fault("gps_dropout:120") == {"kind": "gps_dropout", "t": 120.0, "duration_s": 10.0}
    assert parse_fault("interference:300:8:35") == {"kind": "interference", "t": 300.0, "duration_s": 8.0,
                                                   "inr_db": 35.0}
    with pytest.raises(ValueError):
        parse_fault("link_down:10:5:3")
    assert np.isfinite(parse_fault("gap:400:0.2")["duration_s"])

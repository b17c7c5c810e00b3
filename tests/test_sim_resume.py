"""A mission killed with SIGKILL mid-flight leaves a log intact up to its last line, and `afar_sim --resume LOG`
continues it: the samples restored, the vehicle put back in the air where the log last saw it, on to both marks.
`afar_sim` runs as a process of its own, as a user (or a crash) would have it."""
import json
import math
import os
import signal
import subprocess
import time

import psutil

from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.jsonlog import read_jsonl

BRISK = {"speed_up": 5.0, "speed_dn": 3.0, "land_speed": 1.0, "rtl_loit_time": 1.0}


def _records(path):
    try:
        return read_jsonl(path)
    except (ValueError, FileNotFoundError):
        return []


def test_sigkill_then_resume(tmp_path, repo, venv_python):
    cfg = tmp_path / "short.json"
    # ready at once: ArduCopter's 40-s boot is not the subject here (test_emulator_conformance)
    cfg.write_text(json.dumps({"mission": {"marks_s": [40.0, 90.0], "end_action": "hold"},
                               "vehicle": {**BRISK, "ready_delay_s": 0.0}}))
    out = tmp_path / "out"
    log = out / "mission.jsonl"
    app = [venv_python, str(repo / "apps" / "afar_sim")]
    proc = subprocess.Popen(app + ["--iq", "--seed", "5", "--config", str(cfg), "--out", str(out), "--zmq", "none"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:  # mid-flight: past the first mark, well before the second
            recs = _records(log)
            if any(r.get("kind") == "estimate" and r.get("mark") == "40s" for r in recs) and \
                    any(r.get("kind") == "position" and (r.get("t_mission") or 0) > 50 for r in recs):
                break
            assert proc.poll() is None, "afar_sim ended before it could be killed"
            time.sleep(0.2)
        else:
            raise AssertionError("the mission did not get to 50 s in time")
        children = psutil.Process(proc.pid).children(recursive=True)  # the sounder's process
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        # nothing is left behind: the sounder's process goes with its parent, however the parent went
        gone, alive = psutil.wait_procs(children, timeout=10)
        assert children and not alive, alive
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # intact up to its last line: every complete line is a JSON record; at most the very last one is torn
    raw = log.read_bytes()
    lines = raw.split(b"\n")
    for ln in lines[:-1]:
        json.loads(ln)
    before = read_jsonl(log)
    kinds = [r["kind"] for r in before]
    assert kinds[0] == "run" and "takeoff" in kinds and "end" not in kinds
    n_samples = kinds.count("sample")
    assert n_samples >= 40
    last_pos = [r for r in before if r["kind"] == "position"][-1]
    assert last_pos["alt_m"] > 30  # killed in the air

    r = subprocess.run(app + ["--resume", str(log), "--zmq", "none"], capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "resuming at" in r.stdout and f"{n_samples} samples restored" in r.stdout
    after = read_jsonl(log, strict=True)
    # append-only: what was there is still there, unchanged (a torn last line would have been cut off first)
    assert after[:len(before)] == before
    new = after[len(before):]
    assert new[0]["kind"] == "resume" and new[0]["from_log"] == str(log.resolve())
    resumed = next(x for x in new if x["kind"] == "resumed")
    assert resumed["samples"] == n_samples and resumed["marks_done"] == [40.0]
    # the vehicle was put back where the log last saw it (at rest there, in GUIDED), and the mission went on
    first = next(x for x in new if x["kind"] == "position")
    assert distance_m(first["lat"], first["lon"], last_pos["lat"], last_pos["lon"]) < 3.0
    assert abs(first["alt_m"] - last_pos["alt_m"]) < 2.0 and first["mode"] == "GUIDED"
    phases = [x["to"] for x in new if x["kind"] == "phase"]
    assert phases[0] == "guided" and "search" in phases and "arm" not in phases and "takeoff" not in phases
    assert phases[-1] == "done"
    marks = [x["mark"] for x in after if x["kind"] == "estimate" and x["mark"] != "live"]
    assert marks == ["40s", "90s"]
    assert sum(1 for x in new if x["kind"] == "sample") >= 20
    # the mission clock went on from the log's time (takeoff stays where it was)
    m90 = next(x for x in new if x["kind"] == "estimate" and x["mark"] == "90s")
    assert math.isclose(m90["t_mission"], 90.0, abs_tol=1.0)
    est = json.loads((out / "estimates.json").read_text())
    assert [e["mark"] for e in est["marks"]] == ["40s", "90s"]
    # the readings CSV was appended to, not started again
    rows = (out / "readings.csv").read_text().splitlines()
    assert rows[0].startswith("t,") and sum(1 for x in rows if x.startswith("t,")) == 1
    assert len(rows) > 80 * 30

    # a complete mission has nothing left to resume
    r2 = subprocess.run(app + ["--resume", str(log)], capture_output=True, text=True, timeout=60)
    assert r2.returncode == 0 and "nothing to resume" in r2.stdout

"""The whole mission on the IQ-level twin, end to end: `afar_sim --iq` as a user runs it (a process of its own),
through the real flowgraph and real sockets on 127.0.0.1 (the emulator's MAVLink over TCP, the ZMQ publisher
with a subscriber here), accelerated: short marks (40 s and 90 s after takeoff) and a brisker climb and landing
through the mission config. One mission flown as it is, one with every fault the twin can inject."""
import json
import re
import subprocess
import sys
import threading

import numpy as np
import pytest

from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.jsonlog import read_jsonl
from afar_blocks.core.publisher import JsonSubscriber
from afar_blocks.core.readings import read_readings_csv

PHASES = ["preflight", "guided", "arm", "takeoff", "search", "return", "done"]
# ArduCopter's defaults climb at 2.5 m/s and land at 1.5 then 0.5 m/s: 40 s of a short test. Faster here.
BRISK = {"speed_up": 5.0, "speed_dn": 3.0, "land_speed": 1.0, "rtl_loit_time": 1.0}


def write_config(path, channel=None, **mission):
    # ready at once: these tests are about the flight, not ArduCopter's 40-s boot (test_emulator_conformance)
    cfg = {"mission": {"marks_s": [40.0, 90.0], **mission}, "vehicle": {**BRISK, "ready_delay_s": 0.0}}
    if channel is not None:
        cfg["channel"] = channel
    path.write_text(json.dumps(cfg))
    return path


def afar_sim(repo, venv_python, *args, timeout=300):
    return subprocess.run([venv_python, str(repo / "apps" / "afar_sim"), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def flown(tmp_path_factory, repo, venv_python):
    """A default-preset mission ending in RTL, watched by a ZMQ subscriber from its first line of output."""
    tmp = tmp_path_factory.mktemp("e2e")
    out = tmp / "out"
    cfg = write_config(tmp / "short.json")
    proc = subprocess.Popen([venv_python, str(repo / "apps" / "afar_sim"), "--iq", "--seed", "7", "--config",
                             str(cfg), "--out", str(out), "--zmq", "tcp://127.0.0.1:*"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    topics = {}
    lines = []
    m = None
    while m is None and len(lines) < 5:  # the header says where it publishes
        lines.append(proc.stdout.readline())
        m = re.search(r"ZMQ (tcp://127\.0\.0\.1:\d+)", lines[-1])
    assert m, "".join(lines) + proc.stderr.read()
    sub = JsonSubscriber(m.group(1))
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            try:
                got = sub.recv(0.2)
            except ValueError:
                continue
            if got is not None:
                topics[got[0]] = topics.get(got[0], 0) + 1
    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        rest, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
        stop.set()
        th.join(2)
        sub.close()
    lines.append(rest)
    return {"rc": proc.returncode, "stdout": "".join(lines), "stderr": err, "out": out, "topics": topics,
            "summary": json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None}


def test_the_mission_completes_with_estimates_at_both_marks(flown):
    assert flown["rc"] == 0, flown["stdout"][-3000:] + flown["stderr"][-3000:]
    s = flown["summary"]
    assert s["done"] and s["phase"] == "done" and s["errors"] == 0
    est = json.loads((flown["out"] / "estimates.json").read_text())
    assert [e["mark"] for e in est["marks"]] == ["40s", "90s"]
    for e in est["marks"]:
        assert np.isfinite([e["lat"], e["lon"], e["error_m"]]).all()
        # an estimate lies in the rover box (the posterior's support), or at worst at its edge
        assert AFAR_FIELD.rover_box.contains(e["lat"], e["lon"], margin_m=-1.0)
        assert 0 <= e["t_mission"] - e["mark_s"] < 1.0  # given on the mission clock's next tick
    # what a user sees: the phases, the marks, and the summary with the errors against the truth
    out = flown["stdout"]
    for text in ("phase takeoff -> search", "ESTIMATE at the 40s mark", "ESTIMATE at the 90s mark",
                 "phase return -> done", "summary", "error_m"):
        assert text in out, text
    for f in ("mission.jsonl", "readings.csv", "samples.csv", "estimates.json", "path.geojson", "path.kml",
              "map_40s.png", "map_90s.png", "summary.json"):
        assert (flown["out"] / f).stat().st_size > 0, f


def test_geofence_held_for_every_target_the_emulator_received(flown):
    got = flown["summary"]["stats"]["vehicle"]["targets"]
    assert len(got) >= 3, flown["summary"]["stats"]  # the search's legs, as the emulator decoded them
    for t in got:
        # the bridge's fence: inside the drone box less its 5 m margin (a hair for the 1e-7 deg encoding), 20..100 m
        assert AFAR_FIELD.drone_box.contains(t["lat"], t["lon"], AFAR_FIELD.margin_m - 0.02), t
        assert 20.0 <= t["alt_m"] <= 100.0, t
    assert flown["summary"]["stats"]["bridge"].get("fence_blocked", 0) == 0


def test_the_log_is_complete(flown):
    out = flown["out"]
    recs = read_jsonl(out / "mission.jsonl", strict=True)
    kinds = [r["kind"] for r in recs]
    assert kinds[0] == "run" and kinds[-1] == "end" and kinds.count("takeoff") == 1
    samples = [r for r in recs if r["kind"] == "sample"]
    # continuous 1-s bins over the climb and ~80 s of search: dozens, each with where and what
    assert len(samples) >= 60 and all(s["lat"] is not None and s["sample_kind"] for s in samples)
    marks = [r["mark"] for r in recs if r["kind"] == "estimate" and r["mark"] != "live"]
    assert marks == ["40s", "90s"]
    assert ["preflight"] + [r["to"] for r in recs if r["kind"] == "phase"] == PHASES
    assert any(r["kind"] == "command" and r["action"] == "rtl" for r in recs)
    pos = [r for r in recs if r["kind"] == "position"]
    assert len(pos) >= 100 and pos[-1]["alt_m"] < 1.0  # landed at the end
    # a readings row per PN period of the flight (30.5 per second; the sounder locks within a period or two)
    rd = read_readings_csv(out / "readings.csv")
    sim_s = flown["summary"]["stats"]["sim_s"]
    assert abs(rd["t"].size - sim_s / 0.032768) < 40, (rd["t"].size, sim_s)
    assert (out / "samples.csv").read_text().count("\n") == len(samples) + 1
    geo = json.loads((out / "path.geojson").read_text())
    assert {f["properties"]["kind"] for f in geo["features"]} == {"path", "estimate", "truth", "box"}


def test_the_zmq_publisher_carried_the_mission(flown):
    topics = flown["topics"]
    # status (phases, link), samples (~1/s), estimates (marks and live), maps (every 15 s), telemetry (10 Hz)
    for t, least in (("status", 5), ("sample", 50), ("estimate", 5), ("map", 3), ("telemetry", 500), ("target", 3)):
        assert topics.get(t, 0) >= least, topics


# The receiver's own random interference spells (20 % of the time at 20 +- 10 dB over the noise in the calibrated
# twin) are switched off in the fault test: a spell of 30 dB would read as the injected burst, and one at 10 dB
# around it would move whatever it is compared with. Every other part of the channel is the calibrated one.
NO_SPELLS = {"model": "afar", "receiver": {"interference": {"duty": 0.0}}}


def predicted_burst_readings(lat, lon, seed, inr_db, duration_s=100.0):
    """Medians of power_db and quality_db that the reading twin (sim/twin_readings, whose model of pn_sounder
    tests/test_twin checks against the IQ-level sounder) gives for this mission's receiver, its channel drawn
    from the seed as the mission's twin draws it, with the pilot out of range (the drone 100 km away) and the
    fault hook's in-band interference ``inr_db`` over the thermal noise: (burst, thermal noise alone)."""
    from afar_blocks.sim.twin_iq import IqTwin
    from afar_blocks.sim.twin_readings import ReadingTwin
    ch = IqTwin(lat, lon, seed=seed, channel=NO_SPELLS).channel
    out = []
    for burst in (True, False):
        tw = ReadingTwin(ch)
        if burst:
            tw.add_interference(0.0, duration_s, inr_db)
        r = tw.readings(tw.times(0.0, duration_s), ch.rover[0] + 1e5, ch.rover[1], 40.0)
        out.append((float(np.median(r["power_db"])), float(np.median(r["quality_db"]))))
    return out


def test_faults_do_not_stop_the_mission(tmp_path, repo, venv_python):
    cfg = write_config(tmp_path / "short.json", channel=NO_SPELLS, end_action="hold")
    out = tmp_path / "out"
    # the link is lost for 4 s: long enough for the bridge to say so (3 s without a heartbeat), shorter than
    # ArduPilot's own GCS failsafe (FS_GCS_TIMEOUT 5 s, set by the bridge), which would rightly send it home
    r = afar_sim(repo, venv_python, "--iq", "--seed", 11, "--config", cfg, "--out", out, "--zmq", "none",
                 "--marks", "30,60", "--fault", "gps_dropout:6:10", "--fault", "link_down:20:4",
                 "--fault", "interference:33:6:30", "--fault", "gap:43:0.2", "--fault", "gap:47:0.1")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["done"] and [m["mark"] for m in s["marks"]] == ["30s", "60s"]
    recs = read_jsonl(out / "mission.jsonl")
    assert [x["fault"] for x in recs if x["kind"] == "fault"] == ["gps_dropout", "link_down", "link_back",
                                                                   "interference", "gap", "gap"]
    st = s["stats"]
    fc = st["filter"]
    # 10 s without a 3D fix: those positions were held back from the filter, and their readings (30.5/s) unused
    assert fc["no_telemetry"] >= 6 * 30, fc
    # the gaps: the sounder restarted its window at the new rx_time tag, the filter saw the stream step
    assert st["dropped_periods"] >= 2 and fc["gap"] >= 1, st
    # link down for 5 s: the bridge lost the heartbeat, the twin stopped waiting for telemetry, all came back
    assert st["bridge"].get("link_losses", 0) >= 1 and st["twin_sync_timeouts"] >= 1, st
    assert "MAVLink link DOWN" in r.stdout and "fault: the MAVLink link is back" in r.stdout
    # interference 30 dB over the thermal noise for 6 s: inside the burst the sounder reads what the model of
    # the receiver predicts for it (the burst drives the clipper; the pilot, weak on this stretch of seed 11's
    # path, is masked): power within 3 dB of the prediction (the model against the IQ-level sounder, as in
    # test_twin) and a noise-like quality (within 4 dB). Measured over 7 runs: +11.8..12.4 dB against +10.8
    # predicted, quality 44.3..44.9 against 42.6. Without the burst the same stretch reads -10.9 and -16.1 dB
    # (the weak pilot over the thermal floor, -18.5 predicted and read where the pilot is gone): > 20 dB off.
    # (The test compared with the windows around the burst before; the pilot's coming and going there decided it
    # by tenths of a dB, and it failed in about 1 run of 4.)
    rd = read_readings_csv(out / "readings.csv")
    t0 = s["t0"]
    inb = (rd["t"] > t0 + 33.2) & (rd["t"] < t0 + 38.8)
    assert inb.sum() > 0.9 * 5.6 * 30.53, inb.sum()  # the readings go on through the burst
    p_in, q_in = np.nanmedian(rd["power_db"][inb]), np.nanmedian(rd["quality_db"][inb])
    (p_burst, q_burst), (p_floor, _) = predicted_burst_readings(s["truth"]["lat"], s["truth"]["lon"], 11, 30.0)
    assert p_burst - p_floor > 25  # the check below can tell the burst from the noise floor
    assert abs(p_in - p_burst) < 3.0 and abs(q_in - q_burst) < 4.0, (p_in, p_burst, q_in, q_burst)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))

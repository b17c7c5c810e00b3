"""The pieces of afar_sim that need no flowgraph: a log torn by a crash made whole before appending, CSVs that
continue, where a log leaves a mission, and the emulator put back in the air where that was."""
import json

import pytest

from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.jsonlog import read_jsonl
from afar_blocks.core.mission_record import CsvLog, MissionRecorder, repair_tail, resume_point
from afar_blocks.sim.vehicle import VehicleSim


def test_repair_tail_cuts_only_a_torn_line(tmp_path):
    log = tmp_path / "mission.jsonl"
    log.write_text('{"kind": "run"}\n{"kind": "sample", "t_end": 3.0}\n{"kind": "posi')
    assert repair_tail(log) == len('{"kind": "posi')
    assert log.read_text().endswith('3.0}\n')
    log.write_text('{"kind": "run"}\n{"kind": "end"}')          # complete, only the newline missing
    assert repair_tail(log) == 0 and log.read_text().endswith('{"kind": "end"}\n')
    assert repair_tail(log) == 0                                # a whole file is left alone


def test_csv_continues_with_one_header(tmp_path):
    p = tmp_path / "samples.csv"
    a = CsvLog(p, ("t", "x"))
    a.write({"t": 1.0, "x": None})
    a.close()
    with open(p, "a") as f:
        f.write("2.0,")                                         # a row torn by a crash
    b = CsvLog(p, ("t", "x"), append=True)
    b.write({"t": 3.0, "x": "a,b"})
    b.close()
    assert p.read_text().splitlines() == ["t,x", "1.0,nan", '3.0,"a,b"']
    with pytest.raises(ValueError, match="header"):
        CsvLog(p, ("t", "y"), append=True)


def test_resume_point_and_the_recorder_restore(tmp_path):
    recs = [{"kind": "run", "t": 0.0, "level": "iq"}, {"kind": "takeoff", "t0": 3.0},
            {"kind": "position", "t": 50.0, "lat": 35.728, "lon": -78.697, "alt_m": 40.0},
            {"kind": "sample", "t_start": 49.0, "t_end": 50.4, "sample_kind": "measured", "lat": 35.728},
            {"kind": "estimate", "mark": "40s", "mark_s": 40.0, "lat": 35.7281, "lon": -78.6972, "t_mission": 40.0}]
    rp = resume_point(recs)
    assert rp["t"] == 50.4 and rp["t0"] == 3.0 and rp["marks"] == ["40s"] and not rp["done"]
    assert rp["position"]["alt_m"] == 40.0 and rp["t_mission"] == pytest.approx(47.4)
    assert resume_point(recs + [{"kind": "phase", "to": "done"}])["done"]
    rec = MissionRecorder(tmp_path, truth=(35.7282, -78.6973))
    rec.restore(recs)
    assert rec.samples[0]["kind"] == "measured" and rec.track[0][1] == 35.728
    assert rec.marks["40s"]["error_m"] == pytest.approx(distance_m(35.7282, -78.6973, 35.7281, -78.6972))
    rec.write({"kind": "end"})
    rec.close()
    assert read_jsonl(tmp_path / "mission.jsonl") == [{"kind": "end"}]


def test_vehicle_put_back_in_the_air():
    veh = VehicleSim("tcp:127.0.0.1:0", seed=1)
    lat, lon = 35.7280, -78.6975
    st = veh.set_state(lat, lon, 40.0, 315.0)
    assert st.armed and not st.landed and st.mode == "GUIDED" and abs(st.alt_m - 40.0) < 1e-9
    st = veh.step(250)                                          # 5 s: it holds there, it does not fall
    assert distance_m(st.lat, st.lon, lat, lon) < 0.1 and abs(st.alt_m - 40.0) < 0.1 and st.armed
    assert abs(st.heading_deg - 315.0) < 1e-6
    ground = VehicleSim("tcp:127.0.0.1:0").set_state(*AFAR_FIELD.launch, 0.0)
    assert ground.landed and not ground.armed
    with pytest.raises(ValueError):
        veh.set_state(lat, lon, float("nan"))
    veh.start()
    try:
        with pytest.raises(RuntimeError):
            veh.set_state(lat, lon, 40.0)
    finally:
        veh.stop()
    assert json.dumps(st.as_dict())

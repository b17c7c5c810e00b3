"""Closed-loop missions on the reading-level twin (sim/runner.py): every strategy flies, the geofence holds,
the marks come, runs are deterministic per seed, and faults do not stop a mission. Short marks (60 s / 150 s)
keep this quick; the full campaign is `afar_bench closed-loop`."""
import math

import pytest

from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.strategies import filter_preset_for, lawnmower_legs, make_strategy
from afar_blocks.sim.runner import draw_rover, run_mission

SHORT = {"marks_s": [60.0, 150.0]}


def _fly(preset, seed, **kw):
    return run_mission(make_strategy(preset), rover=draw_rover(seed), seed=seed, mission_cfg=SHORT,
                       filter_preset=filter_preset_for(preset), **kw)


@pytest.mark.parametrize("preset", ["default", "paper", "lawnmower"])
def test_every_strategy_flies_a_whole_mission(preset):
    r = _fly(preset, 11)
    assert r["done"] and r["phase"] == "done"
    assert sorted(r["marks"]) == ["10min", "3min"] or sorted(r["marks"]) == ["150s", "60s"]
    for m in r["marks"].values():
        assert math.isfinite(m["lat"]) and math.isfinite(m["error_m"])
        # an estimate lies in the rover box (the posterior's support), or at worst at its edge
        assert AFAR_FIELD.rover_box.contains(m["lat"], m["lon"], margin_m=-1.0)
    # every target that reached the vehicle lies inside the drone box less the margin, 20..100 m
    assert r["targets_sent"]
    for lat, lon, alt in r["targets_sent"]:
        assert AFAR_FIELD.drone_box.contains(lat, lon, AFAR_FIELD.margin_m - 0.01) and 20 <= alt <= 100
    assert r["filter_counts"]["samples"] >= 5  # the paper hovers 6 s per sample: ~10 in 150 s
    assert r["mission"]["errors"] == 0


def test_same_seed_same_mission():
    a = _fly("lawnmower", 5, keep_samples=False)
    b = _fly("lawnmower", 5, keep_samples=False)
    assert a["marks"] == b["marks"] and a["path"] == b["path"]


def test_faults_do_not_stop_a_mission():
    faults = [{"kind": "gps_dropout", "t": 40.0, "duration_s": 10.0},
              {"kind": "link_down", "t": 70.0, "duration_s": 5.0},
              {"kind": "interference", "t": 90.0, "duration_s": 8.0, "inr_db": 35.0},
              {"kind": "gap", "t": 110.0, "n_samples": 400_000}]
    r = _fly("default", 12, faults=faults)
    assert r["done"] and len(r["marks"]) == 2
    fc = r["filter_counts"]
    assert fc["no_telemetry"] >= 8 * 30  # most of the 10 s without a fix (30 readings/s) were not used
    assert fc["gap"] >= 1


def test_lawnmower_sweeps_the_box():
    pts = lawnmower_legs(AFAR_FIELD, 40.0)
    assert len(pts) % 2 == 0 and len(pts) >= 12
    assert all(AFAR_FIELD.drone_box.contains(la, lo, AFAR_FIELD.margin_m) for la, lo in pts)
    # it starts on the lane nearest the launch point (the south-east corner)
    assert abs(pts[0][0] - AFAR_FIELD.drone_box.lat_min) < abs(pts[0][0] - AFAR_FIELD.drone_box.lat_max)

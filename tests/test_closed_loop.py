"""Closed-loop missions on the reading-level twin (sim/runner.py): every strategy flies, the geofence holds,
the marks come, runs are deterministic per seed, and faults do not stop a mission. Short marks (60 s / 150 s)
keep this quick; the full campaign is `afar_bench closed-loop`."""
import math
from pathlib import Path

import numpy as np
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
        if preset == "default":   # E[distance] <= RMS distance under the same posterior (Jensen)
            assert 0 < m["expected_error_m"] <= m["sigma_m"] + 1e-9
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


def test_campaign_report_states_the_protocol_and_the_tail():
    """afar_bench's report says whether the seeds are out of sample for the tuning (3000..3199 are the tuning
    set), and counts the missions more than 100 m off (the issue-12 target) from the rows themselves."""
    from afar_blocks.apps.bench import protocol_line, summarize, tails_markdown
    assert "out of sample" in protocol_line(range(5000, 5100))
    assert "IN SAMPLE" in protocol_line(range(3190, 3210))
    rows = [{"strategy": "default", "mark_s": 600.0, "error_m": e, "sigma_m": 10.0, "expected_error_m": 8.0}
            for e in (5.0, 50.0, 101.0, 150.0)]
    s = summarize(rows, "strategy", [600.0])["default"]["600"]
    assert s["over_100m"] == 2 and s["max"] == 150.0 and s["expected_error_mean"] == 8.0
    md = "\n".join(tails_markdown({"default": {"600": s}}, [600.0]))
    assert "| default | 600 s | 150.0 | 2 of 4 | 8.0 |" in md


def test_campaign_report_splits_the_rovers_inside_and_outside_the_drone_box():
    """The report gives the default's errors and its bound apart for rovers the drone can fly over and for
    rovers north of the drone box (where the bound grows with the distance to the box's edge)."""
    from afar_blocks.apps.bench import class_markdown
    rows = [{"mission": k, "strategy": "default", "mark_s": 600.0, "error_m": e, "crlb_m": b,
             "rover_in_drone_box": k < 2} for k, (e, b) in enumerate([(2.0, 1.0), (4.0, 3.0), (120.0, 90.0),
                                                                        (60.0, 50.0)])]
    rows.append({"mission": 9, "strategy": "paper", "mark_s": 600.0, "error_m": 500.0, "crlb_m": None,
                 "rover_in_drone_box": True})           # another strategy's row is not the default's
    md = "\n".join(class_markdown({"marks_s": [600.0], "results": rows}))
    assert "| inside the drone box | 2 | 3.0 / 3.0 / 3.8 | 0 | 2.0 / 2.0 |" in md
    assert "| outside the drone box | 2 | 90.0 / 90.0 / 114.0 | 1 | 70.0 / 70.0 |" in md


def test_a_campaign_on_a_set_of_field_maps_reports_each_map():
    """Missions of a campaign on the ``field`` example set fly the map their seed selects (seed mod 10), say
    which in their rows, and the report gives each map's errors apart (how much a figure owes to one map)."""
    from afar_blocks.apps.bench import _closed_one, map_markdown
    rows = [r for seed in (1000, 1001, 1011) for r in _closed_one(seed, "default", [30.0], {"model": "field"})]
    assert [Path(r["channel_map"]).name for r in rows] == ["field_example.npz", "field_example_1.npz",
                                                           "field_example_1.npz"]
    md = "\n".join(map_markdown({"marks_s": [30.0], "strategies": ["default"], "results": rows}))
    e = [r["error_m"] for r in rows]
    assert f"| field_example.npz | 1 | {e[0]:.1f} / {e[0]:.1f} |" in md
    assert f"| field_example_1.npz | 2 | {np.mean(e[1:]):.1f} / {np.median(e[1:]):.1f} |" in md
    # one map, or another model: no such table
    assert map_markdown({"marks_s": [30.0], "strategies": ["default"], "results": rows[1:]}) == []

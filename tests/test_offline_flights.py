"""The estimators on the real flight records (../shared/data/afar-testbed): the default preset against the
targets of the radio-map issue, the published method, and a log-distance maximum-likelihood baseline computed
here; the paper preset on team 288's own flight against that team's onboard estimates; the replay app."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from afar_blocks.core import flightlog
from afar_blocks.core.baselines import mle_logdistance, samples_arrays
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.geodesy import distance_m
from afar_blocks.core.offline import filter_record, replay_record

MARKS = (180.0, 600.0)
TEAM288_ONBOARD = {180.0: 38.9, 600.0: 37.3}     # the team's own estimates on this flight (README of the data)


def _mle_here(samples, mark, exponent=2.0, step=2.5):
    """The baseline, written out independently: power = P0 - 20 log10(d), d the 3-D distance to the drone
    (transmitter antenna 1.5 m up), P0 by least squares, the least-squares position on a 2.5 m grid over
    the rover box."""
    e, n, h, p = samples_arrays([s for s in samples if s["t_end"] <= mark])
    f = AFAR_FIELD.frame
    e0, n0 = f.to_en(AFAR_FIELD.rover_box.lat_min, AFAR_FIELD.rover_box.lon_min)
    e1, n1 = f.to_en(AFAR_FIELD.rover_box.lat_max, AFAR_FIELD.rover_box.lon_max)
    best = (math.inf, None)
    for ge in np.arange(float(e0), float(e1) + 1e-6, step):
        gn = np.arange(float(n0), float(n1) + 1e-6, step)
        d2 = (e[None, :] - ge) ** 2 + (n[None, :] - gn[:, None]) ** 2 + (h[None, :] - 1.5) ** 2
        r = p[None, :] + 10 * exponent * 0.5 * np.log10(d2)
        sse = ((r - r.mean(1, keepdims=True)) ** 2).sum(1)
        k = int(np.argmin(sse))
        if sse[k] < best[0]:
            best = (sse[k], (ge, gn[k]))
    lat, lon = f.to_latlon(*best[1])
    return float(lat), float(lon)


@pytest.fixture(scope="module")
def results(testbed):
    """Every flight record: paper and default at both marks, and the MLE baseline computed here."""
    out = {}
    for path in flightlog.list_flights(testbed):
        rec = flightlog.read_flight(path)
        rows = replay_record(rec, ("paper", "default"), MARKS)
        samples, _ = filter_record(rec, "default")
        res = {(r["preset"], r["mark_s"]): r for r in rows}
        for mark in MARKS:
            lat, lon = _mle_here(samples, mark)
            res[("mle", mark)] = {"lat": lat, "lon": lon, "error_m": float(distance_m(*rec.truth, lat, lon)),
                                  "samples": samples}
        out[rec.name] = res
    return out


def _testbed(results):
    return {k: v for k, v in results.items() if "emulator" not in k}


def _mean(results, est, mark):
    return float(np.mean([r[(est, mark)]["error_m"] for r in results.values()]))


def test_there_are_four_testbed_flights_and_every_estimator_answers(results):
    assert len(_testbed(results)) == 4
    for name, res in results.items():
        for (est, mark), r in res.items():
            assert math.isfinite(r["lat"]) and math.isfinite(r["lon"]) and math.isfinite(r["error_m"]), (name, est)
            if est != "mle":
                assert math.isfinite(r["sigma_m"]) and r["sigma_m"] > 0


def test_default_meets_the_targets_on_the_testbed_flights(results):
    tb = _testbed(results)
    table = {k: {(e, m): round(r["error_m"], 1) for (e, m), r in v.items()} for k, v in tb.items()}
    m600, m180 = _mean(tb, "default", 600.0), _mean(tb, "default", 180.0)
    # the targets: mean error at most 15 m at 10 minutes and 30 m at 3 minutes
    assert m600 <= 15.0, table
    assert m180 <= 30.0, table


@pytest.mark.parametrize("mark", MARKS)
def test_default_beats_the_paper_and_the_mle_baseline_on_the_mean(results, mark):
    tb = _testbed(results)
    d, p, m = (_mean(tb, e, mark) for e in ("default", "paper", "mle"))
    assert d < p and d < m, (mark, d, p, m)


def test_the_baseline_here_is_the_one_the_bench_uses(results):
    """core.baselines.mle_logdistance (which afar_bench calls) and the implementation above agree to the grid."""
    for name, res in _testbed(results).items():
        samples = res[("mle", 600.0)]["samples"]
        e, n, h, p = samples_arrays([s for s in samples if s["t_end"] <= 600.0])
        core = mle_logdistance(e, n, h, p)
        here = res[("mle", 600.0)]
        assert distance_m(core["lat"], core["lon"], here["lat"], here["lon"]) < 1e-3, name


def test_paper_preset_on_team_288_lands_where_the_team_did(results):
    """Team 288 flew the published method; replayed from its own record, the paper preset's errors are close
    to its onboard ones. Tolerance: two cells of the published 50 x 50 rover grid (5.7 m each), since the hover
    windows are found from the record's speed rather than the team's log, and the fits use other restarts."""
    res = results["afar2023-team288-loc1"]
    for mark, onboard in TEAM288_ONBOARD.items():
        assert abs(res[("paper", mark)]["error_m"] - onboard) <= 11.5, (mark, res[("paper", mark)]["error_m"])


def test_replay_app_writes_the_estimates_and_the_maps(testbed, tmp_path, repo, venv_python):
    flight = testbed / "afar2023-team301-loc2.csv"
    out = tmp_path / "est.json"
    plots = tmp_path / "plots"
    cmd = [venv_python, "-m", "afar_blocks.apps.replay_flight", "--flight", str(flight), "-o", str(out),
           "--plots", str(plots), "--baselines"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    ests = d["estimates"]
    assert {(e["preset"], e["mark_s"]) for e in ests} == {(p, m) for p in ("paper", "default", "max", "mle")
                                                         for m in MARKS}
    for e in ests:
        for k in ("preset", "mark_s", "lat", "lon", "sigma_m", "error_m"):
            assert k in e
        assert e["error_m"] >= 0
    pngs = sorted(plots.glob("*.png"))
    assert len(pngs) == 4 and all(p.stat().st_size > 20_000 for p in pngs)
    assert "default" in r.stdout and "error_m" in r.stdout


def test_replay_through_the_afar_replay_launcher_and_bad_options(testbed, tmp_path, repo, venv_python):
    launcher = repo / "apps" / "afar_replay"
    if not launcher.exists():
        pytest.skip("apps/afar_replay is not in this tree")
    flight = testbed / "afar2023-team288-loc1.csv"
    out = tmp_path / "e.json"
    truth = "35.72806709,-78.69730398"
    r = subprocess.run([venv_python, str(launcher), "--flight", str(flight), "-o", str(out), "--preset", "default",
                        "--takeoff-s", "9.409", "--truth", truth, "-q"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert [e["preset"] for e in d["estimates"]] == ["default", "default"] and abs(d["takeoff_s"] - 9.409) < 1e-9
    for bad, msg in ((["--truth", "north"], "LAT,LON"), (["--marks", "soon"], "--marks")):
        r = subprocess.run([venv_python, str(launcher), "--flight", str(flight), *bad],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and msg in r.stderr
    r = subprocess.run([venv_python, str(launcher), "--flight", str(tmp_path / "nope.csv")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such flight record" in r.stderr

"""The two-altitude calibration flight (core/calibration.py, `afar_bench calibration`): a plan the autopilot may
fly, an analysis that tells a shadowing field over the ground from one per altitude and recovers the pattern,
and the plan flown on the twin through the real app."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavwp

from afar_blocks.core import calibration as C
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.pathloss import ElevationPattern
from afar_blocks.sim.channel import GaussianField

REPO = Path(__file__).resolve().parents[1]
F = AFAR_FIELD.frame


def _en(w):
    e, n = F.to_en(w[0], w[1])
    return float(e), float(n)


def test_the_plan_crosses_the_transmitter_at_both_altitudes_inside_the_box(tmp_path):
    rover = F.to_latlon(150.0, 150.0)
    wps = C.two_altitude_plan(*rover)
    assert len(wps) == 12 and [w[2] for w in wps] == [40.0] * 4 + [100.0] * 4 + [40.0] * 4
    assert all(AFAR_FIELD.safe_target(*w) for w in wps)
    # each leg pair is a line through the transmitter: one coordinate equal to its own, the other either side
    for k in range(0, 12, 2):
        (e0, n0), (e1, n1) = _en(wps[k]), _en(wps[k + 1])
        if abs(e0 - e1) < 0.5:
            assert abs(e0 - 150.0) < 0.5 and min(n0, n1) < 150.0 < max(n0, n1)
        else:
            assert abs(n0 - 150.0) < 0.5 and abs(n1 - 150.0) < 0.5 and min(e0, e1) < 150.0 < max(e0, e1)
    # a transmitter north of the drone box is crossed at the nearest point inside it
    north = F.to_latlon(100.0, 340.0)
    box = AFAR_FIELD.drone_box.shrunk(AFAR_FIELD.margin_m + 1.0)
    edge_n = float(F.to_en(box.lat_max, box.lon_max)[1])
    wn = C.two_altitude_plan(*north)
    assert all(AFAR_FIELD.safe_target(*w) for w in wn)
    assert any(abs(_en(w)[0] - 100.0) < 0.5 and abs(_en(w)[1] - edge_n) < 0.5 for w in wn)
    # the mission file is what pymavlink (and so Mission Planner / QGroundControl) reads back
    path = tmp_path / "cal.waypoints"
    C.write_qgc_wpl(path, wps, AFAR_FIELD.launch)
    wl = mavwp.MAVWPLoader()
    assert wl.load(str(path)) == len(wps) + 4
    got = [(wl.wp(i).x, wl.wp(i).y, wl.wp(i).z) for i in range(3, 3 + len(wps))]
    assert np.allclose(got, wps, atol=1e-7)
    assert wl.wp(1).command == 22 and wl.wp(1).z == 40.0 and wl.wp(wl.count() - 1).command == 20
    # what the autopilot could not be sent is refused
    for bad in (dict(alts_m=(40.0, 130.0)), dict(alts_m=(10.0, 100.0)), dict(half_m=-1.0)):
        with pytest.raises(ValueError):
            C.two_altitude_plan(*rover, **bad)
    with pytest.raises(ValueError, match="finite"):
        C.two_altitude_plan(math.nan, rover[1])


def _synthetic_flight(shared: bool, seed: int = 5):
    """Samples along the plan over a transmitter at (150, 150) m, 1 per 5 m, with a known law, pattern and
    shadowing: 5 dB over 30 m (the twin's clear-sky values) and 1 dB white. ``shared``: one shadowing field
    over the ground for both altitudes; else one of its own at each."""
    rng = np.random.default_rng(seed)
    low = GaussianField(5.0, 30.0, rng, origin=(-200.0, -200.0))
    high = low if shared else GaussianField(5.0, 30.0, rng, origin=(-200.0, -200.0))
    true_gain = np.array([-3.0, -2.0, -1.0, 0.0, 0.0, -1.0, -4.0, -12.0, -18.0, -21.0])
    pattern = ElevationPattern(C.PATTERN_KNOTS_DEG, tuple(true_gain))   # the map's own interpolation
    wps = C.two_altitude_plan(*F.to_latlon(150.0, 150.0))
    out, t = [], 0.0
    for a, b in zip(wps[:-1], wps[1:]):
        if a[2] != b[2]:
            continue
        (e0, n0), (e1, n1) = _en(a), _en(b)
        k = max(2, int(math.hypot(e1 - e0, n1 - n0) / 5.0))
        for s in np.linspace(0.0, 1.0, k, endpoint=False):
            e, n, h = e0 + s * (e1 - e0), n0 + s * (n1 - n0), a[2]
            horiz = math.hypot(e - 150.0, n - 150.0)
            d = math.sqrt(horiz ** 2 + (h - 1.5) ** 2)
            el = math.degrees(math.atan2(h - 1.5, horiz))
            sh = (low if h < 70 else high).values(np.array([e]), np.array([n]))[0]
            p = 40.0 - 25.0 * math.log10(d) + float(pattern(math.radians(el))) + sh + rng.normal(0, 1.0)
            lat, lon = F.to_latlon(e, n)
            t += 1.0
            out.append({"lat": float(lat), "lon": float(lon), "alt_m": h, "power_db": p, "t_end": t,
                        "kind": "measured", "accepted": True})
    return out, true_gain


def test_the_analysis_tells_a_field_over_the_ground_from_one_per_altitude():
    """The same flight, the same law and pattern: with one shadowing field for both altitudes the residuals
    over the same ground agree across altitudes about as well as on a revisit (5 dB of field against 1 dB white:
    at most 25 / 26 = 0.96, less what the fit absorbs); with a field of its own at each altitude they do not.
    Over 30 draws of this flight (seeds 1..30) the ratio across / same ran 0.69..1.03 with one field and
    -0.39..0.39 with two, so 0.6 and 0.45 split them; the exponent came within 1.7 and the null's knots within
    3.0 of their standard errors (the generalised least squares' own, 2.5..3.7 dB per knot here: one cross cannot
    pin the null better under 5-dB shadowing over 30 m)."""
    truth = F.to_latlon(150.0, 150.0)
    res = {}
    for shared in (True, False):
        samples, true_gain = _synthetic_flight(shared)
        res[shared] = r = C.analyse_two_altitude(samples, truth)
        assert r["levels_m"] == [40.0, 100.0]
        assert abs(r["exponent"] - 2.5) < 4.0 * r["exponent_se"] and r["exponent_se"] < 1.0
        g = np.array([np.nan if v is None else v for v in r["pattern"]["gain_db"]])
        se = np.array([np.nan if v is None else v for v in r["pattern"]["se_db"]])
        assert np.all(np.abs(g[6:] - true_gain[6:]) < 3.5 * se[6:]) and np.all(se[6:] < 5.0), (g, se, true_gain)
        assert r["coherence"]["same"]["rho"] > 0.8
    a_sh, a_ind = res[True]["coherence"], res[False]["coherence"]
    assert a_sh["across"]["rho"] > 0.55 and a_sh["ratio"] > 0.6
    assert abs(a_ind["across"]["rho"]) < 0.45 and a_ind["ratio"] < 0.45


def test_a_record_at_one_altitude_is_refused_with_the_reason():
    samples, _ = _synthetic_flight(True)
    one = [s for s in samples if s["alt_m"] < 70]
    with pytest.raises(ValueError, match="two altitudes"):
        C.analyse_two_altitude(one, F.to_latlon(150.0, 150.0))
    with pytest.raises(ValueError, match="transmitter"):
        C.analyse_two_altitude(samples, None)


def _bench(*args, cwd):
    return subprocess.run([sys.executable, str(REPO / "apps" / "afar_bench"), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_the_plan_flown_on_the_twin_measures_its_null(tmp_path):
    """The app flies the plan on the reading-level twin (its emulated autopilot, filter and channel) and fits
    it. Its estimate of the pattern at 80 degrees must come within 3 of its standard errors of the twin's own
    overhead null there (``sim/afar_channel.json``: -19.8 dB against 40 degrees, where the map's calibration on
    the shared flights, which have no sample above 80 degrees, says -8.6), and a revisit at one altitude must
    see the same shadowing (the twin's shadowing and blockage are fixed in space; only the white part and the
    fading differ: 5.2 dB against ~2 gives ~0.85 and more)."""
    pp = json.loads((REPO / "python" / "afar_blocks" / "sim" / "afar_channel.json").read_text())["pattern"]

    def null(el):
        return -pp["depth_db"] * abs(math.sin(math.radians(el))) ** pp["sharpness"]
    out = tmp_path / "cal.json"
    p = _bench("calibration", "twin", "--seed", "7", "--rover", ",".join(map(str, F.to_latlon(150.0, 150.0))),
               "-o", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["levels_m"][0] == pytest.approx(40.0, abs=2.0) and r["levels_m"][1] == pytest.approx(100.0, abs=2.0)
    k80 = r["pattern"]["knots_deg"].index(80.0)
    g80, se80 = r["pattern"]["gain_db"][k80], r["pattern"]["se_db"][k80]
    assert abs(g80 - (null(80) - null(40))) < 3.0 * se80 and se80 < 5.0, (g80, se80)
    assert r["coherence"]["same"]["rho"] > 0.8 and r["coherence"]["across"]["pairs"] > 100
    assert "across / same" in p.stdout
    # a real shared record was flown at one altitude: refused, with the reason, exit 2
    rec = REPO.parent / "shared" / "data" / "afar-testbed" / "afar2023-team288-loc1.csv"
    if rec.exists():
        q = _bench("calibration", "fit", str(rec), "-o", str(tmp_path / "r.json"), cwd=tmp_path)
        assert q.returncode == 2 and "two altitudes" in q.stderr
    q = _bench("calibration", "plan", "--rover", "35.7282,-78.6979", "--alts", "40,130", "-o",
               str(tmp_path / "x.waypoints"), cwd=tmp_path)
    assert q.returncode == 2 and "outside the limits" in q.stderr


def test_fit_reads_an_apps_samples_file_as_the_real_drone_writes_it(tmp_path):
    """On the drone the pilot flies the plan in AUTO while `afar_rx_usrp --dry-run` records: its samples.csv
    (written by the apps' own CsvLog) goes to `calibration fit` with the transmitter's position; the result is
    the in-memory analysis of the same samples. A row torn by a crash is dropped; no position, exit 2."""
    from afar_blocks.core.mission_record import SAMPLE_COLUMNS, CsvLog
    samples, _ = _synthetic_flight(True)
    log = CsvLog(tmp_path / "samples.csv", SAMPLE_COLUMNS)
    for s in samples:
        log.write(dict(s, t_mission=s["t_end"], n=30, reason="ok"))
    log.close()
    with open(tmp_path / "samples.csv", "a") as fh:
        fh.write("601.0,600.0,601.0,35.72")            # torn mid-row
    truth = F.to_latlon(150.0, 150.0)
    out = tmp_path / "fit.json"
    p = _bench("calibration", "fit", str(tmp_path / "samples.csv"), "--truth", ",".join(map(str, truth)),
               "-o", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    ref = C.analyse_two_altitude(samples, truth)
    assert r["samples"] == ref["samples"] and r["exponent"] == pytest.approx(ref["exponent"], rel=1e-9)
    assert r["coherence"]["across"]["rho"] == pytest.approx(ref["coherence"]["across"]["rho"], rel=1e-9)
    q = _bench("calibration", "fit", str(tmp_path / "samples.csv"), "-o", str(out), cwd=tmp_path)
    assert q.returncode == 2 and "--truth" in q.stderr

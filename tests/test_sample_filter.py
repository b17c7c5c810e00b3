"""The sample filter: positions interpolated per reading, what is not used and why, the paper's threshold rule,
censoring of pilot-lost readings, and the real records."""
import math

import numpy as np
import pytest

from afar_blocks.core import flightlog
from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.core.messages import MessageError, check
from afar_blocks.core.offline import filter_record, hover_windows
from afar_blocks.core.sample_filter import SampleFilter, _gmm_lower_mode, filter_config

PERIOD = 0.03276  # one reading per PN period
LAT0, LON0 = AFAR_FIELD.drone_box.centre


def _line_telemetry(t0, t1, rate_hz=5.0, v_north=4.0, alt=40.0):
    """Telemetry of a drone flying north at v_north m/s (positions exactly linear in time)."""
    t = np.arange(t0, t1 + 1e-9, 1.0 / rate_hz)
    lat = LAT0 + v_north * (t - t0) / 110_950.0
    return t, lat, np.full(t.size, LON0), np.full(t.size, alt)


def _readings(t0, t1, power=10.0, quality=72.0, rng=None, p_sd=0.0, q_sd=0.0):
    t = np.arange(t0, t1, PERIOD)
    rng = rng or np.random.default_rng(0)
    return t, power + p_sd * rng.standard_normal(t.size), quality + q_sd * rng.standard_normal(t.size)


def test_every_sample_has_the_message_keys_and_positions_are_interpolated_per_reading():
    f = SampleFilter(filter_config("default"))
    tt, la, lo, al = _line_telemetry(0.0, 12.0)
    out = f.add_telemetry(tt, la, lo, al)
    t, p, q = _readings(0.5, 10.5)
    out += f.add_readings(t, p, q)
    out += f.flush()
    assert len(out) >= 9
    for s in out:
        check("sample", s)
        assert s["kind"] in ("measured", "censored", "saturated", "rejected")
        assert isinstance(s["reason"], str) and s["reason"]
    s = out[2]
    # a 1-s bin at 4 m/s: the sample position is the mean of the per-reading positions, i.e. the position at
    # the mean reading time (positions are linear in time); 1e-9 deg = 0.1 mm
    ts = t[(t >= s["t_start"]) & (t <= s["t_end"])]
    assert s["n"] == ts.size
    assert abs(s["lat"] - (LAT0 + 4.0 * ts.mean() / 110_950.0)) < 1e-9
    # bins close at bin_s = 1 s (4 m < bin_m = 5 m): every complete bin spans just under 1 s
    spans = [x["t_end"] - x["t_start"] for x in out[:-1]]
    assert all(1.0 - 2 * PERIOD <= d < 1.0 for d in spans)


def test_bins_close_on_distance_when_flying_fast():
    f = SampleFilter(filter_config("default"))
    tt, la, lo, al = _line_telemetry(0.0, 12.0, v_north=10.0)
    f.add_telemetry(tt, la, lo, al)
    t, p, q = _readings(0.5, 10.5)
    out = f.add_readings(t, p, q) + f.flush()
    # at 10 m/s a 5 m bin lasts 0.5 s: about 20 bins, each within 5 m + one reading's travel (0.33 m)
    assert 18 <= len(out) <= 22
    d = [(s["t_end"] - s["t_start"]) * 10.0 for s in out[:-1]]
    assert max(d) < 5.0 + 10.0 * PERIOD


def test_readings_without_telemetry_nan_and_gaps_are_counted_not_used():
    f = SampleFilter(filter_config("default"))
    tt, la, lo, al = _line_telemetry(0.0, 20.0)
    keep = (tt < 5.0) | (tt > 8.0)          # a 3-s GPS dropout
    f.add_telemetry(tt[keep], la[keep], lo[keep], al[keep])
    t, p, q = _readings(1.0, 15.0)
    p[10:15] = np.nan                       # five NaN readings
    gap = (t > 11.0) & (t < 11.5)           # a 0.5-s hole in the stream
    t, p, q = t[~gap], p[~gap], q[~gap]
    out = f.add_readings(t, p, q) + f.flush()
    c = f.counts
    assert c["nan"] == 5
    # a reading needs a fix within 0.5 s on both sides: every reading between the last fix before the dropout
    # (4.8 s) and the first after it (8.2 s) is left out, 3.4 s of readings (interpolating over 3.4 s could
    # put a turning drone tens of metres off)
    assert abs(c["no_telemetry"] - 3.4 / PERIOD) <= 1
    assert c["gap"] == 1                    # the first reading after the hole (its window may straddle it)
    assert c["readings"] == t.size and c["used"] == t.size - c["nan"] - c["no_telemetry"] - c["gap"] - c["below_alt"]
    # no sample spans the stream gap
    assert not any(s["t_start"] < 11.0 and s["t_end"] > 11.5 for s in out)


def test_readings_below_the_minimum_altitude_are_not_used():
    f = SampleFilter(filter_config("default"))
    tt, la, lo, _ = _line_telemetry(0.0, 6.0)
    f.add_telemetry(tt, la, lo, np.full(tt.size, 5.0))   # 5 m: still climbing
    t, p, q = _readings(0.5, 5.5)
    out = f.add_readings(t, p, q) + f.flush()
    assert f.counts["below_alt"] == t.size and all(s["kind"] == "rejected" for s in out)


def test_paper_threshold_grows_5_plus_2k_until_the_first_acceptance_then_stays():
    f = SampleFilter(filter_config("paper"))
    tt, la, lo, al = _line_telemetry(0.0, 200.0, v_north=0.0)
    f.add_telemetry(tt, la, lo, al)
    rng = np.random.default_rng(1)
    # quality variance 30 dB^2: rejected at 5, 7, 11 and 19 dB^2, accepted at 35 (the published sequence); the
    # threshold then stays: 30 again is accepted, 50 is rejected and the threshold no longer grows
    thresholds, verdicts = [], []
    t0 = 1.0
    for var in (30, 30, 30, 30, 30, 30, 50, 50):
        f.control({"mode": "hover", "duration_s": 6.0, "t_start": t0})
        t, p, q = _readings(t0, t0 + 6.5, rng=rng)
        q = 72.0 + math.sqrt(var) * rng.choice([-1.0, 1.0], t.size)   # variance exactly var
        out = f.add_readings(t, p, q)
        out += f.add_readings([t0 + 7.0], [10.0], [72.0])             # a reading after the window closes it
        (s,) = [x for x in out if x["t_start"] >= t0]
        thresholds.append(s["threshold_db2"])
        verdicts.append(s["accepted"])
        t0 += 10.0
    assert thresholds == [5, 7, 11, 19, 35, 35, 35, 35]
    assert verdicts == [False, False, False, False, True, True, False, False]
    assert f.mode == "off"   # after a hover sample the filter waits for the next request


def test_floor_estimate_and_censoring_of_pilot_lost_readings():
    rng = np.random.default_rng(2)
    floor = -27.0
    # noise-only power: 20 log10 of a Rayleigh magnitude has a spread of 5.6 dB; distorted strong readings
    # (quality broken by saturation) sit 40 dB above: the lower mode is the floor
    noise = floor + 20 * np.log10(rng.rayleigh(1.0, 3000) / math.sqrt(math.pi / 2))
    strong = 15.0 + 2.0 * rng.standard_normal(1500)
    est = _gmm_lower_mode(np.r_[noise, strong])
    # the mean of 20 log10 Rayleigh/mean is -1.0 dB below the floor so defined; EM on 0.5 dB bins: +-1 dB
    assert abs(est - (floor - 1.0)) < 1.0
    f = SampleFilter(filter_config("default"))
    tt, la, lo, al = _line_telemetry(0.0, 40.0)
    f.add_telemetry(tt, la, lo, al)
    t = np.arange(0.5, 39.5, PERIOD)
    n = t.size
    p = np.where(t < 20, floor + 20 * np.log10(rng.rayleigh(1.0, n) / math.sqrt(math.pi / 2)), 20.0)
    q = np.where(t < 20, 44.0 + 4.0 * rng.standard_normal(n), 72.0)
    # the strong part has a low quality half the time (distortion): it must stay a measurement
    q = np.where((t >= 30) & (np.arange(n) % 2 == 0), 45.0, q)
    out = f.add_readings(t, p, q) + f.flush()
    assert abs(f.floor_db - (floor - 1.0)) < 1.5
    lost = [s for s in out if s["t_end"] < 20 and s["t_start"] > 2]
    assert lost and all(s["kind"] == "censored" for s in lost)
    # each censored sample's bound is the floor known when it closed + 15 dB; after a few seconds of noise
    # (a few hundred readings) that floor is within 2 dB of the truth
    assert all(abs(s["bound_db"] - (s["floor_db"] + 15.0)) < 1e-9 for s in lost)
    assert all(abs(s["floor_db"] - (floor - 1.0)) < 2.0 for s in lost if s["t_start"] > 5)
    strong_s = [s for s in out if s["t_start"] > 21]
    assert strong_s and all(s["kind"] in ("measured", "saturated") for s in strong_s)
    assert all(abs(s["power_db"] - 20.0) < 1e-9 for s in strong_s)


def test_samples_do_not_depend_on_how_the_readings_are_batched(testbed):
    """A block takes whatever has queued: one reading or thousands at a time. The samples must be the same."""
    rec = flightlog.read_flight(testbed / "afar2023-team328-loc2.csv")
    a, _ = filter_record(rec, "default", chunk_s=0.1)
    b, _ = filter_record(rec, "default", chunk_s=37.0)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            assert x[k] == y[k] or (isinstance(x[k], float) and math.isnan(x[k]) and math.isnan(y[k])), k


def test_linear_power_mean_is_robust_to_deep_fades():
    f = SampleFilter(filter_config("default"))
    tt, la, lo, al = _line_telemetry(0.0, 3.0)
    f.add_telemetry(tt, la, lo, al)
    t = np.arange(0.1, 1.05, PERIOD)
    p = np.full(t.size, 10.0)
    p[::5] = -20.0                       # one reading in five in a 30 dB fade
    (s,) = f.add_readings(t, p, np.full(t.size, 72.0)) + f.flush()
    # mean of linear power: 10 + 10 log10((1 - f) + f 1e-3) = 9.0 dB for f ~ 1/5; the mean of dB would be 4 dB
    frac = np.mean(p < 0)
    assert s["n"] == t.size
    assert abs(s["power_db"] - (10 + 10 * math.log10((1 - frac) + frac * 1e-3))) < 1e-9


def test_bad_input_is_refused_clearly():
    with pytest.raises(ValueError, match="unknown sample filter preset"):
        filter_config("fancy")
    with pytest.raises(ValueError, match="unknown sample filter option"):
        filter_config("default", {"bin_sec": 1})
    with pytest.raises(ValueError, match="positive"):
        filter_config("default", {"bin_s": -1})
    f = SampleFilter()
    with pytest.raises(ValueError, match="one length"):
        f.add_readings([0.0, 1.0], [1.0], [72.0, 72.0])
    with pytest.raises(ValueError, match="finite time"):
        f.add_readings([math.nan], [1.0], [72.0])
    with pytest.raises(MessageError):
        f.control({"mode": "dance"})
    with pytest.raises(MessageError):
        f.meas_msg({"t": 1.0, "power_db": 3.0})


@pytest.fixture(scope="module")
def records(testbed):
    return {p.stem: flightlog.read_flight(p) for p in flightlog.list_flights(testbed)}


def test_real_records_every_reading_accounted_for(records):
    for name, rec in records.items():
        samples, f = filter_record(rec, "default")
        c = f.counts
        assert c["readings"] == len(rec)
        assert c["used"] + c["nan"] + c["no_telemetry"] + c["gap"] + c["below_alt"] + c["out_of_order"] == len(rec)
        # the records pair every reading with a position: nothing lacks telemetry beyond a handful at the ends
        assert c["no_telemetry"] < 0.01 * len(rec), name
        # the readings' noise floor, where the pilot was lost: AERPAW's power is -20..-45 dB there
        if f.floor_db is not None:
            assert -45.0 < f.floor_db < -20.0, (name, f.floor_db)
        kinds = {k: sum(s["kind"] == k for s in samples) for k in ("measured", "censored", "saturated")}
        assert kinds["measured"] > 300, (name, kinds)


def test_paper_preset_samples_where_team_288_hovered(records):
    rec = records["afar2023-team288-loc1"]
    hov = hover_windows(rec)
    # team 288 flew the published method: a 6-s hover per waypoint; 9 minutes of search give tens of them
    assert 20 <= len(hov) <= 120
    samples, f = filter_record(rec, "paper")
    assert len(samples) == len(hov)
    acc = [s for s in samples if s["accepted"]]
    assert len(acc) >= 0.5 * len(samples)
    # a 6-s hover holds 6 / 0.03276 = 183 readings
    assert all(170 <= s["n"] <= 185 for s in acc)

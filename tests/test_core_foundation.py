"""The shared foundation: waveform against GNU Radio's own chain, geodesy, field, logs, flight records."""
import json
import subprocess
import sys

import numpy as np
import pytest

from afar_blocks.core import clock, field, flightlog, geodesy, jsonlog, waveform


def test_glfsr_and_rrc_match_gnuradio():
    from gnuradio import blocks, digital, gr
    from gnuradio.filter import firdes
    for degree in (5, 9, 12, 15):
        assert waveform.glfsr_mask(degree) == digital.glfsr.glfsr_mask(degree)
        n = (1 << degree) - 1
        tb = gr.top_block()
        snk = blocks.vector_sink_b()
        tb.connect(digital.glfsr_source_b(degree, True, 0, 1), blocks.head(gr.sizeof_char, 2 * n), snk)
        tb.run()
        assert np.array_equal(np.array(snk.data(), np.uint8), waveform.glfsr_bits(degree, n=2 * n))
    for alpha, ntaps in ((0.99, 161), (0.35, 101), (1.0, 161), (0.25, 64)):
        ref = np.array(firdes.root_raised_cosine(16, 2e6, 125e3, alpha, ntaps))
        assert np.allclose(waveform.root_raised_cosine(16, 2e6, 125e3, alpha, ntaps), ref, atol=1e-6)


def test_pilot_period_is_an_m_sequence():
    p = waveform.AFAR_PILOT
    assert p.period_samples == 65520 and abs(p.period_s - 0.03276) < 1e-12
    assert p.symbols.sum() == 1  # 2048 ones, 2047 zeros
    # circular autocorrelation of an m-sequence: N at lag 0, -1 elsewhere
    s = p.symbols
    ac = np.fft.ifft(np.abs(np.fft.fft(s)) ** 2).real
    assert abs(ac[0] - 4095) < 1e-6 and np.allclose(ac[1:], -1, atol=1e-6)


def test_enu_round_trip_and_scale():
    f = geodesy.EnuFrame(35.7269, -78.6995)
    lat = np.array([35.7269, 35.7303, 35.7280])
    lon = np.array([-78.6995, -78.6962, -78.6980])
    e, n, u = f.to_enu(lat, lon, 40.0)
    la2, lo2, h2 = f.to_geodetic(e, n, u)
    assert np.allclose(la2, lat, atol=1e-10) and np.allclose(lo2, lon, atol=1e-10) and np.allclose(h2, 40, atol=1e-3)
    m_lat, m_lon = geodesy.metres_per_degree(35.728)
    assert abs(m_lat - 110_950) < 100 and abs(m_lon - 90_390) < 100
    assert abs(n[1] - (35.7303 - 35.7269) * m_lat) < 0.5


def test_field_boxes_match_the_kml(testbed):
    drone = field.read_kml_box(testbed / "AFAR_Drone.kml")
    rover = field.read_kml_box(testbed / "AFAR_Rover.kml")
    assert drone == field.AFAR_DRONE_BOX and rover == field.AFAR_ROVER_BOX
    w, h = drone.size_m()
    assert 290 < w < 310 and 260 < h < 280
    f = field.AFAR_FIELD
    assert f.safe_target(*drone.centre, 40.0)
    assert not f.safe_target(*drone.centre, 101.0) and not f.safe_target(*drone.centre, 19.0)
    assert not f.safe_target(drone.lat_max + 1e-6, drone.centre[1], 40.0)
    assert not f.safe_target(float("nan"), drone.centre[1], 40.0)
    # 5 m margin: a point 3 m inside the edge is refused
    m_lat, _ = geodesy.metres_per_degree(drone.centre[0])
    assert not f.safe_target(drone.lat_max - 3 / m_lat, drone.centre[1], 40.0)


def test_jsonl_survives_a_torn_line(tmp_path):
    p = tmp_path / "log.jsonl"
    with jsonlog.JsonLinesWriter(p) as w:
        w.write({"a": 1, "x": float("nan")})
        w.write({"a": 2, "arr": np.arange(3)})
    with open(p, "a") as f:
        f.write('{"a": 3, "b"')  # a write cut by SIGKILL
    recs = jsonlog.read_jsonl(p)
    assert recs == [{"a": 1, "x": None}, {"a": 2, "arr": [0, 1, 2]}]
    with pytest.raises(ValueError, match="log.jsonl:3"):
        jsonlog.read_jsonl(p, strict=True)


def test_sim_clock_wakes_sleepers():
    import threading
    c = clock.SimClock()
    woke = []
    th = threading.Thread(target=lambda: woke.append(c.sleep(5.0)))
    th.start()
    c.advance(2.0)
    assert not woke
    c.advance(3.5)
    th.join(2)
    assert woke == [True] and c.now() == 5.5


def test_flight_records_load(testbed):
    paths = flightlog.list_flights(testbed)
    assert len(paths) == 5
    for p in paths:
        fr = flightlog.read_flight(p)
        assert len(fr) > 15000 and fr.truth is not None
        assert np.all(np.diff(fr.t_s) >= 0)
        rate = len(fr) / (fr.t_s[-1] - fr.t_s[0])
        assert 25 < rate < 32, rate  # ~30 readings/s
        assert 0 < fr.takeoff_s < 60


def test_bad_flight_record_is_named(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("t_s,lat,lon\n0,1,2\n")
    with pytest.raises(ValueError, match="bad.csv.*lacks"):
        flightlog.read_flight(p)
    p.write_text("t_s,lat,lon,alt_m,power_db,quality_db\n0,1,2,3,x,5\n")
    with pytest.raises(ValueError, match="power_db"):
        flightlog.read_flight(p)

"""Recordings and the sounder apps: afar_tx -> SigMF -> afar_replay (as subprocesses, with the venv's python),
cfile replay, bad files, NaN in a recording, afar_record's and afar_rx_usrp's flowgraphs with a stand-in for the
B210, and the example replay flowgraph compiled by grcc and run headless."""
import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pmt
import pytest
from gnuradio import blocks, gr

import afar_blocks
from afar_blocks.core import recording
from afar_blocks.core.readings import COLUMNS, read_readings_csv
from afar_blocks.core.recording import RecordingError
from afar_blocks.core.waveform import AFAR_PILOT

REPO = Path(__file__).resolve().parents[1]
L = AFAR_PILOT.period_samples
FS = AFAR_PILOT.samp_rate
PERIOD_S = L / FS
T0 = "2024-05-01T12:00:00.250000000Z"
T0_S = 1714564800.25


def app(venv_python, name, *args, check=True):
    res = subprocess.run([venv_python, str(REPO / "apps" / name), *map(str, args)], capture_output=True, text=True,
                         timeout=300, cwd=str(REPO))
    if check:
        assert res.returncode == 0, res.stderr
    return res


def noisy_pilot(n_periods, snr_db=10.0, cfo_hz=600.0, seed=4, level=1.0):
    rng = np.random.default_rng(seed)
    n = n_periods * L
    x = AFAR_PILOT.stream(n).astype(np.complex128) * level * np.exp(2j * np.pi * cfo_hz / FS * np.arange(n))
    s = np.mean(np.abs(AFAR_PILOT.period) ** 2) * level ** 2
    nv = math.sqrt(s * AFAR_PILOT.samples_per_chip / 10 ** (snr_db / 10))
    return (x + nv * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / math.sqrt(2)).astype(np.complex64)


@pytest.mark.parametrize("datatype,snr_db,cfo_hz,delay,level_db,ppm", [
    ("cf32_le", 10.0, -4321.0, 1234.25, 0.0, 0.0),
    ("ci16_le", 20.0, 8765.0, 40000.6, -20.0, 10.0),
])
def test_afar_tx_sigmf_replays_to_the_expected_readings(tmp_path, venv_python, datatype, snr_db, cfo_hz, delay,
                                                        level_db, ppm):
    rec = tmp_path / "pilot"
    app(venv_python, "afar_tx", "--sigmf", rec, "--duration", 1.2, "--datatype", datatype, "--snr-db", snr_db,
        "--cfo-hz", cfo_hz, "--delay-samples", delay, "--level-db", level_db, "--clock-ppm", ppm,
        "--start-time", T0, "--noise-seed", 3)
    # real SigMF: the sigmf package's own reader and validator accept it
    import sigmf.sigmffile
    sf = sigmf.sigmffile.fromfile(str(rec) + ".sigmf-meta")
    sf.validate()
    assert sf.get_global_field("core:datatype") == datatype
    assert sf.get_captures()[0]["core:datetime"] == T0

    out = tmp_path / "readings.csv"
    res = app(venv_python, "afar_replay", str(rec) + ".sigmf-meta", "-o", out)
    assert "readings" in res.stderr
    r = read_readings_csv(out)
    n = int(1.2 * FS) // L
    assert len(r["t"]) == n  # one row per PN period
    assert list(r) == list(COLUMNS)
    # times: the recording's own, middle of each period
    assert np.allclose(r["t"], T0_S + (np.arange(n) + 0.5) * PERIOD_S, atol=2e-6)
    det = ~np.isnan(r["snr_db"])
    assert det[6:].all()  # acquired within the first sweep of carrier sub-ranges, then held
    assert np.all(np.abs(r["snr_db"][det] - snr_db) < 1.0)
    rss_true = 10 * math.log10(np.mean(np.abs(AFAR_PILOT.period) ** 2)) + level_db
    assert abs(np.mean(r["rss_dbfs"][det]) - rss_true) < 0.3
    assert np.all(np.abs(r["cfo_hz"][det] - cfo_hz) < 50.0)
    # code phase: as asked at the start, drifting with the clock offset; timing CRB here < 0.05 sample
    k = np.flatnonzero(det)
    want = (delay - ppm * 1e-6 * L * (k + 0.5)) % L
    err = (r["delay_samples"][det] - want + L / 2) % L - L / 2
    assert np.all(np.abs(err) < 0.3), err
    # a clean strong pilot: AERPAW's power is 72.24 dB over our rss (unit-gain matched filter, rx gain 0)
    assert abs(np.mean(r["power_db"][det] - r["rss_dbfs"][det]) - 20 * math.log10(4093)) < 0.3


def test_cfile_replay_needs_its_rate(tmp_path, venv_python):
    x = noisy_pilot(8, snr_db=5.0, cfo_hz=-1500.0)
    path = tmp_path / "cap.cfile"
    x.tofile(path)
    out = tmp_path / "r.csv"
    res = app(venv_python, "afar_replay", path, "-o", out, check=False)
    assert res.returncode == 2 and "cap.cfile" in res.stderr and "--samp-rate" in res.stderr
    app(venv_python, "afar_replay", path, "-o", out, "--samp-rate", FS, "--start-time", 50.0)
    r = read_readings_csv(out)
    assert len(r["t"]) == 8
    assert np.allclose(r["t"], 50.0 + (np.arange(8) + 0.5) * PERIOD_S)
    det = ~np.isnan(r["snr_db"])
    assert det.sum() >= 5 and np.all(np.abs(r["cfo_hz"][det] + 1500.0) < 50.0)


# ------------------------------------------------------------------------------------------------ bad files
def _good_sigmf(tmp_path, name="ok", n=1000, datatype="cf32_le"):
    x = (np.arange(n) * (1 + 1j) / n).astype(np.complex64)
    return recording.write_sigmf(tmp_path / name, x, 2e6, datatype=datatype, frequency=3.24e9,
                                 rx_time=(1_700_000_000, 0.5))


def _edit_meta(rec, fn):
    meta = json.loads(rec.meta_path.read_text())
    fn(meta)
    rec.meta_path.write_text(json.dumps(meta))


@pytest.mark.parametrize("case,match", [
    ("missing meta", r"ok\.sigmf-meta: no such file"),
    ("missing data", r"ok\.sigmf-data: no such file"),
    ("truncated data", r"ok\.sigmf-data: truncated: 7999 bytes is not a whole number of cf32_le samples"),
    ("wrong datatype", r"ok\.sigmf-meta: datatype 'ri16_le' is not supported"),
    ("big endian", r"datatype 'cf32_be' is not supported"),
    ("capture beyond data", r"inconsistent metadata: capture 1 starts at sample 5000 but ok\.sigmf-data holds 1000"),
    ("annotation beyond data", r"annotation 0 covers samples 900\.\.1900 but ok\.sigmf-data holds 1000"),
    ("no rate", r"global core:sample_rate is missing"),
    ("bad rate", r"core:sample_rate must be a positive number, got -2"),
    ("two channels", r"2 channels"),
    ("bad datetime", r"core:datetime 'yesterday' is not ISO 8601"),
    ("not json", r"ok\.sigmf-meta: not valid JSON \(line 1"),
    ("captures out of order", r"captures out of order"),
])
def test_bad_sigmf_is_named(tmp_path, case, match):
    rec = _good_sigmf(tmp_path)
    if case == "missing meta":
        rec.meta_path.unlink()
    elif case == "missing data":
        rec.data_path.unlink()
    elif case == "truncated data":
        with open(rec.data_path, "r+b") as f:
            f.truncate(7999)
    elif case == "wrong datatype":
        _edit_meta(rec, lambda m: m["global"].update({"core:datatype": "ri16_le"}))
    elif case == "big endian":
        _edit_meta(rec, lambda m: m["global"].update({"core:datatype": "cf32_be"}))
    elif case == "capture beyond data":
        _edit_meta(rec, lambda m: m["captures"].append({"core:sample_start": 5000}))
    elif case == "annotation beyond data":
        _edit_meta(rec, lambda m: m["annotations"].append({"core:sample_start": 900, "core:sample_count": 1000}))
    elif case == "no rate":
        _edit_meta(rec, lambda m: m["global"].pop("core:sample_rate"))
    elif case == "bad rate":
        _edit_meta(rec, lambda m: m["global"].update({"core:sample_rate": -2}))
    elif case == "two channels":
        _edit_meta(rec, lambda m: m["global"].update({"core:num_channels": 2}))
    elif case == "bad datetime":
        _edit_meta(rec, lambda m: m["captures"][0].update({"core:datetime": "yesterday"}))
    elif case == "not json":
        rec.meta_path.write_text("{not json")
    elif case == "captures out of order":
        _edit_meta(rec, lambda m: m["captures"].extend([{"core:sample_start": 500}, {"core:sample_start": 200}]))
    with pytest.raises(RecordingError, match=match):
        recording.open_sigmf(rec.meta_path)
    # the block refuses it the same way, when it is made
    with pytest.raises(RecordingError, match=match):
        afar_blocks.sigmf_source(str(rec.meta_path))


def test_bad_cfile_is_named(tmp_path):
    with pytest.raises(RecordingError, match=r"nope\.cfile: no such file"):
        recording.open_cfile(tmp_path / "nope.cfile", 2e6)
    p = tmp_path / "odd.cfile"
    p.write_bytes(b"\0" * 20)
    with pytest.raises(RecordingError, match=r"odd\.cfile: truncated: 20 bytes .* 4 bytes left over"):
        afar_blocks.cfile_source(str(p), 2e6)
    e = tmp_path / "empty.cfile"
    e.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty\.cfile: empty"):
        recording.open_cfile(e, 2e6)
    p.write_bytes(b"\0" * 16)
    with pytest.raises(RecordingError, match="sample rate must be positive"):
        recording.open_cfile(p, 0)


def test_replay_app_reports_a_bad_file(tmp_path, venv_python):
    rec = _good_sigmf(tmp_path)
    with open(rec.data_path, "r+b") as f:
        f.truncate(1001)
    res = app(venv_python, "afar_replay", rec.meta_path, "-o", tmp_path / "r.csv", check=False)
    assert res.returncode == 2
    assert "ok.sigmf-data: truncated" in res.stderr and "Traceback" not in res.stderr


def test_ci16_round_trip_and_times(tmp_path):
    x = (np.array([0.5 + 0.25j, -1.0 - 1.0j, 2.0 + 0j, 1e-4j])).astype(np.complex64)
    rec = recording.write_sigmf(tmp_path / "c", x, 1e6, datatype="ci16_le", rx_time=(1_700_000_000, 0.75))
    y = rec.read()
    assert np.allclose(y[[0, 1, 3]], x[[0, 1, 3]], atol=1 / 32768)
    assert y[2].real == pytest.approx(32767 / 32768)  # saturates at full scale, as an ADC does
    assert rec.rx_times() == [(0, 1_700_000_000, 0.75)]
    assert recording.parse_datetime("2023-11-09T15:04:05.123456789Z") == (1699542245, pytest.approx(0.123456789))
    assert recording.format_datetime(1699542245, 0.123456789) == "2023-11-09T15:04:05.123456789Z"


def test_nan_in_a_recording(tmp_path, venv_python):
    """NaN samples in a file: counted, the period that holds many of them gives no row, the others are read."""
    x = noisy_pilot(8, snr_db=10.0)
    x[2 * L + 10: 2 * L + 20] = np.nan
    x[5 * L: 5 * L + 10_000] = np.nan
    rec = recording.write_sigmf(tmp_path / "nan", x, FS, rx_time=(1_700_000_000, 0.0))
    out = tmp_path / "r.csv"
    res = app(venv_python, "afar_replay", rec.meta_path, "-o", out)
    r = read_readings_csv(out)
    assert len(r["t"]) == 7
    assert not np.any(np.abs(r["t"] - (1_700_000_000 + 5.5 * PERIOD_S)) < 1e-3)
    assert "10010 bad samples, 1 periods without a reading" in res.stderr
    for k in COLUMNS[:3]:
        assert np.all(np.isfinite(r[k]))


# ------------------------------------------------------------------------------- apps' flowgraphs, no B210
def test_rx_usrp_top_block_with_a_file_for_the_b210(tmp_path):
    """afar_rx_usrp's top block with its source swapped: a SigMF file source stands in for the B210 (the one
    piece of hardware we cannot have here); sounder, printer, CSV and ZMQ publisher are the real ones."""
    import io
    import zmq
    from afar_blocks.apps import rx_usrp
    from afar_blocks.core.publisher import JsonPublisher  # noqa: F401 - the publisher used by --publish

    rec = recording.write_sigmf(tmp_path / "b210", noisy_pilot(10, snr_db=15.0, cfo_hz=3000.0), FS,
                                frequency=3.24e9, rx_time=(1_700_000_100, 0.0))

    class FileRx(rx_usrp.RxUsrp):
        def make_source(self):
            return afar_blocks.sigmf_source(str(rec.meta_path))

    opts = rx_usrp.build_parser().parse_args(["--csv", str(tmp_path / "live.csv"), "--publish",
                                              "tcp://127.0.0.1:*", "--gain", "30"])
    printed = io.StringIO()
    tb = FileRx(opts, print_file=printed)
    block, port = tb.sounder, tb.meas_port
    assert port == "meas" and isinstance(block, afar_blocks.pn_sounder)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.connect(tb.publisher.endpoint)
    sub.setsockopt(zmq.SUBSCRIBE, b"meas")
    sub.setsockopt(zmq.RCVTIMEO, 3000)
    import time
    time.sleep(0.3)  # let the subscription reach the publisher
    tb.run()
    tb.readings.close()
    r = read_readings_csv(tmp_path / "live.csv")
    assert len(r["t"]) == 10 and tb.readings.count == 10
    assert np.allclose(r["t"], 1_700_000_100 + (np.arange(10) + 0.5) * PERIOD_S, atol=1e-6)
    # AERPAW's convention: the receive gain is taken off power_db
    det = ~np.isnan(r["snr_db"])
    assert np.allclose(r["power_db"][det] - r["rss_dbfs"][det], 20 * math.log10(4093) - 30.0, atol=0.5)
    assert len(printed.getvalue().splitlines()) == 10 and "cfo=" in printed.getvalue()
    topic, body = sub.recv_multipart()
    msg = json.loads(body)
    assert topic == b"meas" and set(COLUMNS) <= set(msg)
    sub.close()


def test_record_top_block_with_a_stand_in_for_the_b210(tmp_path):
    """afar_record's flowgraph, its source a vector of sc16 samples with UHD's rx_time tags (first sample and
    after an overflow): the recording gets one capture per tag, and replays with those times."""
    from afar_blocks.apps import record
    x = noisy_pilot(6, snr_db=15.0, level=0.3)  # well inside the int16 full scale
    iq = np.clip(np.round(x.view(np.float32) * 32768), -32768, 32767).astype(np.int16)
    lost = 12_345
    gap_at = 3 * L  # samples lost there (an overflow): UHD tags the next sample with its true time
    t0s, t0f = 1_700_000_200, 0.5

    def tag(off, s, f):
        return gr.tag_utils.python_to_tag((off, pmt.intern("rx_time"),
                                           pmt.make_tuple(pmt.from_uint64(s), pmt.from_double(f)), pmt.intern("uhd")))

    class StandIn(record.Recorder):
        def make_source(self):
            return blocks.vector_source_s(iq.tolist(), False, 2,
                                          [tag(0, t0s, t0f), tag(gap_at, t0s, t0f + (gap_at + lost) / FS)])

    opts = record.build_parser().parse_args(["-o", str(tmp_path / "rec")])
    tb = StandIn(opts)
    tb.run()
    tb.sink.close()
    rec = recording.open_sigmf(tmp_path / "rec")
    assert rec.datatype == "ci16_le" and rec.num_samples == x.size and rec.frequency == 3.24e9
    assert [c.sample_start for c in rec.captures] == [0, gap_at]
    assert rec.rx_times()[1][2] == pytest.approx(t0f + (gap_at + lost) / FS)
    assert np.allclose(rec.read(0, 100), x[:100], atol=1 / 32768)
    # the overflow is an annotation of the gap, with the samples lost, and counted in the global fields
    ann = [a for a in rec.meta["annotations"] if a.get("core:label") == "overflow"]
    assert [(a["core:sample_start"], a["afar:lost_samples"]) for a in ann] == [(gap_at, lost)]
    assert rec.meta["global"]["afar:overflows"] == 1 and rec.meta["global"]["afar:lost_samples"] == lost
    assert (tb.sink.overflows(), tb.sink.lost_samples()) == (1, lost)
    # replay: the periods after the gap carry the time after the gap
    snd_t = []
    tb2 = gr.top_block()
    src = afar_blocks.sigmf_source(str(rec.meta_path))
    snd = afar_blocks.pn_sounder()
    dbg = blocks.message_debug()
    tb2.connect(src, snd)
    tb2.connect((snd, 0), blocks.null_sink(4))
    tb2.connect((snd, 1), blocks.null_sink(4))
    tb2.msg_connect(snd, "meas", dbg, "store")
    tb2.run()
    from afar_blocks.pmtutil import from_pmt
    snd_t = [from_pmt(dbg.get_message(i))["t"] for i in range(dbg.num_messages())]
    assert len(snd_t) == 6
    assert snd_t[3] == pytest.approx(t0s + t0f + (gap_at + lost) / FS + 0.5 * PERIOD_S, abs=1e-6)


def _run_replay_flowgraph(tmp_path, venv_python, name, *args):
    """grcc grc/NAME.grc, run NAME_fg.py headless with ARGS; (its result, power_db, quality_db streams)."""
    env = dict(os.environ, GRC_BLOCKS_PATH=str(REPO / "grc"))
    res = subprocess.run([venv_python, "/usr/bin/grcc", "-o", str(tmp_path), str(REPO / "grc" / f"{name}.grc")],
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    res = subprocess.run([venv_python, str(tmp_path / f"{name}_fg.py"), *map(str, args), "--out-prefix",
                          str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return (res, np.fromfile(tmp_path / "out_power_db.f32", np.float32),
            np.fromfile(tmp_path / "out_quality_db.f32", np.float32))


def test_replay_flowgraph_runs_headless(tmp_path, venv_python):
    rec = recording.write_sigmf(tmp_path / "fg", noisy_pilot(5, snr_db=10.0), FS, rx_time=(1_700_000_300, 0.0))
    res, power, quality = _run_replay_flowgraph(tmp_path, venv_python, "afar_replay", "--recording", rec.meta_path)
    assert power.size == quality.size == 5
    assert np.all(quality[3:] > 65)  # locked on a 10 dB pilot: near AERPAW's clean 72 dB
    assert res.stdout.count("delay_samples") == 5


def test_cfile_replay_flowgraph_runs_headless(tmp_path, venv_python):
    """grc/afar_replay_cfile.grc: the AFAR Complex File Source at the rate given, through the sounder."""
    path = tmp_path / "fg.cfile"
    noisy_pilot(5, snr_db=10.0).astype(np.complex64).tofile(path)
    res, power, quality = _run_replay_flowgraph(tmp_path, venv_python, "afar_replay_cfile", "--recording", path,
                                                "--samp-rate", FS)
    assert power.size == quality.size == 5
    assert np.all(quality[3:] > 65)  # locked on a 10 dB pilot: near AERPAW's clean 72 dB
    assert res.stdout.count("delay_samples") == 5


def test_replay_flight_hook(tmp_path, venv_python):
    """--flight is handed to afar_blocks.apps.replay_flight (issue 3); until it exists, a clear error."""
    from importlib.util import find_spec
    res = app(venv_python, "afar_replay", "--flight", tmp_path / "f.csv", "-o", tmp_path / "e.json", check=False)
    if find_spec("afar_blocks.apps.replay_flight") is None:
        assert res.returncode == 2 and "replay_flight is missing" in res.stderr
    res = app(venv_python, "afar_replay", "-o", tmp_path / "r.csv", check=False)
    assert res.returncode == 2 and "RECORDING" in res.stderr


def test_replay_stops_cleanly_on_sigint(tmp_path, venv_python):
    """Ctrl-C: exit code 0, the CSV holds whole rows for every reading made so far."""
    import signal
    import time
    rec = recording.write_sigmf(tmp_path / "loop", noisy_pilot(4, snr_db=10.0), FS, rx_time=(1_700_000_400, 0.0))
    out = tmp_path / "r.csv"
    p = subprocess.Popen([venv_python, str(REPO / "apps" / "afar_replay"), str(rec.meta_path), "-o", str(out),
                          "--repeat"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(REPO))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not out.exists() or out.read_text().count("\n") < 12):
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "stopped early" in err
    text = out.read_text()
    assert text.endswith("\n")
    r = read_readings_csv(out)
    assert len(r["t"]) >= 11

"""A short mission on the wall clock (afar_sim --iq --realtime), the pilot absent throughout: the rover ~1 km
away, far outside the drone box, so the sounder searches pure noise (its slowest regime) the whole flight.

This test is about a real-time outcome, on purpose: the twin's samples are made on the wall clock at 2 Msps by
a producer that does not wait (realtime_source) and are dropped, as a B210 drops them, if the sounder (in its
own process), the mission, the map, the bridge and the vehicle emulator at 1x do not keep up. It fails if a
single sample is lost, whether dropped by the ring (the receive chain too slow) or skipped by the producer (the
twin itself too slow), and if any reading is missing or mistimed. On a machine much busier than its 2 cores,
this can fail: that is the outcome it measures (bench/bench_realtime.py runs the long version)."""
import json
import math
import os
import subprocess

import pytest

from afar_blocks.core.jsonlog import read_jsonl
from afar_blocks.core.waveform import AFAR_PILOT

FAR_ROVER = "35.7360,-78.6900"  # ~1.1 km north-east of the drone box: no pilot anywhere the drone flies
L = AFAR_PILOT.period_samples
FS = AFAR_PILOT.samp_rate

# About a minute of wall time: take off to 20 m (the lowest allowed: the shortest climb and descent), 15 s of
# search, a mark, land where it is.
CONFIG = {"mission": {"marks_s": [15.0], "end_s": 18.0, "end_action": "land", "search_alt_m": 20.0},
          "vehicle": {"ready_delay_s": 0.0}}  # ready at once: the emulator's SITL-like 40-s boot is not the subject


def _busy():
    """The 1-minute load average when it is over twice the cores (the machine shared by other jobs): then no
    wall-clock chain can hold real time, and a loss would measure the neighbours, not the chain."""
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    return load if load > 2 * cores else None


def test_a_wall_clock_mission_loses_no_sample(tmp_path, venv_python):
    if _busy():
        pytest.skip(f"load average {_busy():.1f} on {os.cpu_count()} cores: too busy for a real-time outcome")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(CONFIG))
    out = tmp_path / "out"
    res = subprocess.run([venv_python, "-m", "afar_blocks.apps.sim", "--iq", "--realtime", "--rover", FAR_ROVER,
                          "--config", str(cfg), "--zmq", "none", "-q", "-o", str(out), "--seed", "3"],
                         capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["done"]
    rt = s["stats"]["realtime"]
    # the thing measured: not a sample lost, anywhere
    assert (rt["overflows"], rt["lost_samples"], rt["late_samples"]) == (0, 0, 0), rt
    assert rt["sounder_gaps"] == 0 and rt["sounder_lost_samples"] == 0, rt
    assert not [r for r in read_jsonl(out / "mission.jsonl") if r.get("kind") == "overflow"]
    # every PN period of what was delivered gave one reading, but for what is still in flight at the stop: the
    # transport ring (buffer_s of samples), the ZMQ queue to the sounder's process (HWM messages of at most one
    # RT_CHUNK work call each) and a period or two in GNU Radio's buffers and the sounder's window
    from afar_blocks.apps.iq_mission import RT_CHUNK
    from afar_blocks.apps.sounder_process import HWM
    periods = rt["delivered"] // L
    in_flight = math.ceil((rt["buffer_s"] * FS + HWM * RT_CHUNK) / L) + 3
    assert periods - in_flight <= s["stats"]["readings"] <= periods, (periods, s["stats"]["readings"], in_flight)
    assert rt["delivered"] > 40 * FS  # the mission did run for most of a minute on the wall clock
    # no reading is stamped later than the time it came in (its window's middle is half a period before its
    # end, which must have arrived): a reading timed after a gap with the wrong time would show here
    assert rt["latency_min_s"] >= L / 2 / FS - 1e-3, rt
    # and each reading's time is its true time, from the producer's own sample times: the middle of a whole
    # period of the stream, to a microsecond (half a sample is 0.25 us; float64 at ~100 s resolves 1e-14 s)
    assert rt["time_errors_over_1us"] == 0 and rt["readings_outside_their_segment"] == 0, rt
    assert rt["time_error_max_s"] < 1e-6, rt
    assert "real time: 0 overflows, 0 samples lost, 0 the twin made late" in res.stdout

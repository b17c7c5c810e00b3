"""The IQ-level twin's synthesis in a child process (sim/twin_process.py): the same samples and time tags as
the in-process twin, bit for bit, for the same inputs (true states asked from the parent, telemetry, a gap,
an interference burst, a skip); a bad argument or a dead child is a clear error, never a hang; twin_source in
a real flowgraph ends its stream when its child dies."""
import os
import signal
import time

import numpy as np
import pytest

from afar_blocks.core.field import AFAR_FIELD
from afar_blocks.sim.twin_iq import IqTwin
from afar_blocks.sim.twin_process import RemoteIqTwin

ROVER = (35.72806709, -78.69730398)  # team 288's rover (location 1)
FRAME = AFAR_FIELD.frame


def truth(t):
    """A drone flying east-north-east at 40 m and turning, as VehicleSim.state_at gives it; none before 0.05 s
    (the emulator's physics a step behind: the twin then holds the nearest state)."""
    if t < 0.05:
        return None
    lat, lon = FRAME.to_latlon(60.0 + 4.0 * t, 120.0 + 1.5 * t)
    return {"lat": float(lat), "lon": float(lon), "alt_m": 40.0 + 0.2 * t, "heading_deg": (350.0 + 30.0 * t) % 360,
            "pitch_deg": -2.0, "roll_deg": 1.0, "ve_mps": 4.0, "vn_mps": 1.5, "vd_mps": -0.2}


def _fly(twin, steps):
    xs, tags = [], []
    for op, *a in steps:
        if op == "gen":
            x, tg = twin.generate(*a)
            xs.append(np.array(x, copy=True))
            tags.append(tg)
        else:
            getattr(twin, op)(*a)
    return np.concatenate(xs), tags


STEPS = [("add_gap", 0.2, 7000), ("add_interference", 0.15, 0.1, 25.0), ("gen", 1000), ("gen", 131072),
         ("gen", 131072), ("gen", 131072), ("skip", 5000), ("gen", 65536), ("add_gap", 0.26, 100), ("gen", 131072)]


@pytest.mark.parametrize("channel", [None, "two-ray"], ids=["afar", "two-ray"])
def test_remote_twin_makes_the_same_samples(channel):
    kw = dict(seed=7, truth=truth, channel=channel)
    local = IqTwin(*ROVER, **kw)
    remote = RemoteIqTwin(*ROVER, **kw)
    try:
        xa, ta = _fly(local, STEPS)
        xb, tb = _fly(remote, STEPS)
        assert xa.dtype == xb.dtype == np.complex64 and xa.size == xb.size == 1000 + 4 * 131072 + 65536
        assert np.array_equal(xa, xb)                      # bit for bit
        assert ta == tb and len(sum(ta, [])) == 4           # start, the gap, the skip, the second gap
        assert (remote.t, remote.dropped, remote.emitted) == (local.t, local.dropped, local.emitted)
        assert remote.channel.draw == local.channel.draw    # the channel the parent shows is the child's
    finally:
        remote.close()
    assert remote.proc.returncode == 0


def test_remote_twin_follows_telemetry_without_truth():
    """Without a true state the twin interpolates telemetry: sent from the parent as it comes, applied in its
    order, the same samples; out-of-order telemetry is ignored on both sides; a non-finite one is refused here."""
    local, remote = IqTwin(*ROVER, seed=3), RemoteIqTwin(*ROVER, seed=3)
    try:
        outs = []
        for tw in (local, remote):
            xs = []
            for k in range(6):
                t = 0.065 * k
                lat, lon = FRAME.to_latlon(100.0 + 5.0 * t, 150.0)
                tw.add_telemetry({"t": t, "lat": lat, "lon": lon, "alt_m": 40.0, "heading_deg": 90.0,
                                  "ve_mps": 5.0, "vn_mps": 0.0, "vd_mps": 0.0})
                tw.add_telemetry({"t": t - 0.01, "lat": 0.0, "lon": 0.0, "alt_m": 0.0})  # late: ignored
                xs.append(np.array(tw.generate(131072)[0], copy=True))
            outs.append(np.concatenate(xs))
        assert np.array_equal(outs[0], outs[1])
        assert remote.last_telemetry_t == local.last_telemetry_t == pytest.approx(0.325)
        with pytest.raises(ValueError, match="non-finite"):
            remote.add_telemetry({"t": 9.0, "lat": float("nan"), "lon": 0.0, "alt_m": 0.0})
    finally:
        remote.close()


def test_remote_twin_bad_arguments_are_clear_errors():
    with pytest.raises(RuntimeError, match="did not start.*no-such-model"):
        RemoteIqTwin(*ROVER, channel="no-such-model")
    with pytest.raises(ValueError, match="JSON-able"):
        RemoteIqTwin(*ROVER, overrides={"receiver": object()})
    with pytest.raises(ValueError, match="not spec"):
        RemoteIqTwin(*ROVER, spec=None)


def test_a_dead_twin_process_is_an_error_not_a_hang():
    remote = RemoteIqTwin(*ROVER, seed=1)
    remote.generate(4096)
    os.kill(remote.proc.pid, signal.SIGKILL)
    remote.proc.wait(5)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="gone"):
        remote.generate(4096)
    assert time.monotonic() - t0 < 2.0
    remote.close()


def test_twin_source_in_a_flowgraph_ends_when_its_process_dies():
    """A real flowgraph, twin_source(process=True) -> head -> sink: the samples are the in-process source's;
    with the child killed mid-stream the source ends the stream (the flowgraph finishes) and keeps the error."""
    from gnuradio import blocks, gr
    import afar_blocks

    def run(process, n, kill_after=None):
        src = afar_blocks.twin_source(*ROVER, seed=4, sync_telemetry=False, truth=truth, chunk=65536,
                                      process=process)
        # whole chunks, as afar_sim runs it: the twin's noise draws follow its call sizes, so the same samples
        # need the same calls (GNU Radio would otherwise ask for whatever buffer space happens to be free)
        src.set_min_output_buffer(4 * 65536)
        src.set_min_noutput_items(65536)
        hd = blocks.head(gr.sizeof_gr_complex, n)
        snk = blocks.vector_sink_c()
        tb = gr.top_block()
        tb.connect(src, hd, snk)
        tb.start()
        if kill_after is not None:
            while len(snk.data()) < kill_after:
                time.sleep(0.01)
            os.kill(src.twin.proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        tb.wait()
        took = time.monotonic() - t0
        src.close()
        return np.array(snk.data(), np.complex64), src, took

    a, _, _ = run(False, 400_000)
    b, src, _ = run(True, 400_000)
    assert np.array_equal(a, b)
    c, src, took = run(True, 400_000_000, kill_after=200_000)
    assert src.error is not None and "gone" in src.error
    assert 200_000 <= c.size < 400_000_000 and took < 10.0
    assert np.array_equal(c[:200_000], a[:200_000])


def test_the_twin_process_dies_with_its_parent(venv_python):
    """A mission SIGKILLed (no clean-up at all) leaves no twin behind: its child goes within a second or two."""
    import subprocess
    code = ("import sys, time; from afar_blocks.sim.twin_process import RemoteIqTwin; "
            f"tw = RemoteIqTwin({ROVER[0]}, {ROVER[1]}); tw.generate(4096); print(tw.proc.pid, flush=True); "
            "time.sleep(60)")
    p = subprocess.Popen([venv_python, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child = int(p.stdout.readline())
        os.kill(child, 0)                      # alive while its parent is
        p.kill()
        p.wait(5)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            with open(f"/proc/{child}/stat") as f:   # a zombie awaiting its reaper is gone too
                if f.read().split(") ", 1)[1].startswith("Z"):
                    break
            time.sleep(0.05)
        else:
            raise AssertionError(f"the twin's process {child} outlived its SIGKILLed parent")
    finally:
        if p.poll() is None:
            p.kill()


def test_afar_sim_ends_with_a_clear_error_when_the_twin_dies(venv_python, tmp_path):
    """afar_sim --iq with its twin's process SIGKILLed mid-mission: no more samples means no more simulated
    time, so without a check the app would wait forever; it ends within seconds, says why, exit status 1,
    and its log's end record gives the reason."""
    import json
    import subprocess
    from pathlib import Path
    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    p = subprocess.Popen([venv_python, str(repo / "apps" / "afar_sim"), "--iq", "--seed", "2", "--zmq", "none",
                          "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        child, deadline = None, time.monotonic() + 60.0
        while child is None and time.monotonic() < deadline:   # the app's child running the twin
            for pid in os.listdir("/proc"):
                if pid.isdigit():
                    try:
                        with open(f"/proc/{pid}/cmdline", "rb") as f:
                            cmd = f.read().split(b"\0")
                        with open(f"/proc/{pid}/stat") as f:
                            ppid = int(f.read().split(") ", 1)[1].split()[1])
                    except OSError:
                        continue
                    if ppid == p.pid and b"afar_blocks.sim.twin_process" in cmd:
                        child = int(pid)
            time.sleep(0.2)
        assert child is not None, "no twin process under afar_sim"
        while not (out / "mission.jsonl").exists() or (out / "mission.jsonl").stat().st_size < 2000:
            assert time.monotonic() < deadline and p.poll() is None, "the mission did not get going"
            time.sleep(0.2)
        os.kill(child, signal.SIGKILL)
        t_kill = time.monotonic()
        text, _ = p.communicate(timeout=60)
        assert time.monotonic() - t_kill < 30.0
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, text[-2000:]
    assert "the twin stopped: the twin's process is gone" in text, text[-2000:]
    end = [json.loads(x) for x in (out / "mission.jsonl").read_text().splitlines() if '"kind": "end"' in x
           or '"kind":"end"' in x]
    assert end and end[-1]["reason"] == "twin failed"

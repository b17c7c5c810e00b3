"""Every app stops as cleanly on SIGTERM and SIGHUP as on Ctrl-C (issue 11, item 2).

Each app runs as a real process of its own (loopback sockets only), in a session of its own, and once it is at
work gets the signal the way ``timeout`` gives it: to the process, then to its whole process group (a
terminal's Ctrl-C and hang-up, and systemd, reach the group too: child processes such as afar_sim's sounder
and afar_bench's workers get it as well, and the app gets it twice). Then, for SIGINT, SIGTERM and SIGHUP alike:
exit status 0 (the documented clean stop), no "terminate" (a C++ std::terminate from a GNU Radio thread) and
no Traceback on stderr, the app saying it was stopped by that signal, nothing of its process group left
running, and its output files complete and parseable: JSON lines valid to the last line, CSVs whole, SigMF
metadata valid for the sigmf package, a PNG; afar_sim gives the command that resumes its mission.

afar_rx_usrp and afar_record need a B210: here a recording played in real time through a file source stands in
for it (the make_source() hook tests/test_sim_rx_usrp.py uses), run by this file as a script in a process of
its own (see the bottom), which is otherwise the app's own main(). Everything after the source is the app's.
"""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from test_sim_rx_usrp import _file_rx, recording  # noqa: F401 - the B210's stand-in and its recording

REPO = Path(__file__).resolve().parents[1]
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
READY_TIMEOUT_S = 120.0   # app start (GNU Radio import, the twin's first chunks) on a loaded 2-core machine
STOP_TIMEOUT_S = 60.0     # a clean stop takes a second or two; a hung one never ends


def _lines(path, n):
    try:
        return Path(path).read_text().count("\n") >= n
    except OSError:
        return False


def _size(path, n):
    try:
        return Path(path).stat().st_size >= n
    except OSError:
        return False


def _valid_jsonl(path):
    from afar_blocks.core.jsonlog import read_jsonl
    text = Path(path).read_text()
    assert text.endswith("\n"), f"{path}: last line cut"
    return read_jsonl(path, strict=True)  # every line, the last included, a whole JSON record


def _valid_csv(path, min_rows=1):
    from afar_blocks.core.readings import read_readings_csv
    text = Path(path).read_text()
    assert text.endswith("\n"), f"{path}: last row cut"
    r = read_readings_csv(path)
    assert len(r["t"]) >= min_rows
    return r


def _valid_sigmf(base):
    import sigmf.sigmffile

    from afar_blocks.core import recording as rec_mod
    sf = sigmf.sigmffile.fromfile(str(base) + ".sigmf-meta")
    sf.validate()
    rec = rec_mod.open_sigmf(base, verify_checksum=True)  # the checksum covers every sample written
    assert rec.num_samples > 0
    return rec


# -- the apps: how to start each, when it is at work, and what it must leave -------------------------------------
def _sim_iq(d, ctx):
    return ([ctx["py"], str(REPO / "apps" / "afar_sim"), "--iq", "--out", str(d / "out"), "--zmq", "none", "-q"],
            lambda: _lines(d / "out" / "readings.csv", 4))


def _check_sim(d, out, err, sig, level, min_rows=3):
    o = d / "out"
    recs = _valid_jsonl(o / "mission.jsonl")
    assert recs[0]["kind"] == "run" and recs[0]["level"] == level
    end = recs[-1]
    assert end["kind"] == "end" and end["reason"] == "signal" and end["signal"] == sig.name and not end["done"]
    s = json.loads((o / "summary.json").read_text())
    assert s["end"] == "signal" and not s["done"]
    json.loads((o / "estimates.json").read_text())
    json.loads((o / "path.geojson").read_text())
    if level == "iq":
        _valid_csv(o / "readings.csv", min_rows)
        assert f"continue with: afar_sim --resume {o / 'mission.jsonl'}" in out


def _sim_readings(d, ctx):
    return ([ctx["py"], str(REPO / "apps" / "afar_sim"), "--readings", "--out", str(d / "out"), "-q"],
            lambda: _lines(d / "out" / "mission.jsonl", 20))


def _rx_usrp(d, ctx):
    return ([ctx["py"], __file__, "rx_usrp", str(ctx["recording"]), "--out", str(d / "flight"), "--zmq", "none",
             "-q", "--csv", str(d / "live.csv")],
            lambda: _lines(d / "flight" / "readings.csv", 4)
            and '"kind":"position"' in _read(d / "flight" / "mission.jsonl"))


def _check_rx_usrp(d, out, err, sig):
    recs = _valid_jsonl(d / "flight" / "mission.jsonl")
    assert recs[0]["kind"] == "run" and recs[-1]["kind"] == "end" and recs[-1]["signal"] == sig.name
    assert any(r["kind"] == "position" for r in recs)  # the mission ran on the emulator's telemetry
    _valid_csv(d / "flight" / "readings.csv", 3)
    _valid_csv(d / "live.csv", 3)
    assert json.loads((d / "flight" / "summary.json").read_text())["done"] is False


def _record(d, ctx):
    return ([ctx["py"], __file__, "record", str(ctx["recording"]), "-o", str(d / "rec"), "--datatype", "cf32_le"],
            lambda: _size(d / "rec.sigmf-data", 400_000))


def _replay(d, ctx):
    return ([ctx["py"], str(REPO / "apps" / "afar_replay"), str(ctx["recording"]), "--samp-rate", "2e6", "--repeat",
             "-q", "-o", str(d / "r.csv")],
            lambda: _lines(d / "r.csv", 4))


def _tx(d, ctx):
    # an hour of the pilot to SigMF (250 kS/s, 2 samples per chip: a small file), stopped once it has begun
    return ([ctx["py"], str(REPO / "apps" / "afar_tx"), "--sigmf", str(d / "pilot"), "--duration", "3600",
             "--samp-rate", "250e3", "--samples-per-chip", "2", "--datatype", "ci16_le", "--snr-db", "10"],
            lambda: _size(d / "pilot.sigmf-data", 100_000))


def _vehicle_sim(d, ctx):
    return ([ctx["py"], str(REPO / "apps" / "afar_vehicle_sim"), "--listen", "tcp:127.0.0.1:0", "--speedup", "5",
             "--truth", str(d / "truth.jsonl")],
            lambda: _lines(d / "truth.jsonl", 5))


def _check_vehicle_sim(d, out, err, sig):
    assert len(_valid_jsonl(d / "truth.jsonl")) >= 5
    m = re.search(r"afar_vehicle_sim: stopped (\{.*\})", out)
    assert m and json.loads(m.group(1))["sim_s"] > 0


def _monitor(d, ctx):
    # nothing publishes at this (unused) port: the monitor subscribes, waits, draws its empty map
    return ([ctx["py"], str(REPO / "apps" / "afar_monitor"), "--connect", "tcp://127.0.0.1:1", "--png",
             str(d / "live.png"), "--every", "0.5"],
            lambda: _size(d / "live.png", 1000))


def _bench(d, ctx):
    return ([ctx["py"], str(REPO / "apps" / "afar_bench"), "closed-loop", "--missions", "6", "--jobs", "2",
             "--strategies", "default", "-o", str(d / "bench.json")],
            lambda: "afar_bench: closed loop" in _read(d / "stderr"))


def _child_starting(start, word):
    """``start``, but at work the moment a child process with ``word`` in its command line exists, and the
    signal then goes to the group only, once, as a terminal's Ctrl-C: the children are still starting
    (afar_bench's loky workers importing joblib, afar_sim's sounder process importing GNU Radio), and must
    neither print a traceback nor fail the app's start (what a loaded CI machine once showed)."""
    def _start(d, ctx):
        cmd, _ = start(d, ctx)
        ctx["group_only"] = True
        return cmd, lambda: _has_child(ctx.get("pid"), word)
    return _start


def _has_child(pid, word) -> bool:
    """A descendant of ``pid`` with ``word`` in its command line."""
    if pid is None:
        return False
    try:
        kids = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return False
    for p in kids:
        try:
            if any(word in a for a in p.cmdline()):
                return True
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return False


def _check_bench(d, out, err, sig):
    assert "no results written" in err
    assert not (d / "bench.json").exists() and not (d / "bench.json.part").exists()


def _read(path):
    try:
        return Path(path).read_text()
    except OSError:
        return ""


APPS = {
    "afar_sim --iq": (_sim_iq, lambda d, o, e, s: _check_sim(d, o, e, s, "iq")),
    "afar_sim --iq (sounder starting)": (_child_starting(_sim_iq, "sounder_process"),
                                         lambda d, o, e, s: _check_sim(d, o, e, s, "iq", min_rows=0)),
    "afar_sim --readings": (_sim_readings, lambda d, o, e, s: _check_sim(d, o, e, s, "readings")),
    "afar_rx_usrp": (_rx_usrp, _check_rx_usrp),
    "afar_record": (_record, lambda d, o, e, s: _valid_sigmf(d / "rec")),
    "afar_replay": (_replay, lambda d, o, e, s: _valid_csv(d / "r.csv", 3) and None),
    "afar_tx": (_tx, lambda d, o, e, s: _valid_sigmf(d / "pilot")),
    "afar_vehicle_sim": (_vehicle_sim, _check_vehicle_sim),
    "afar_monitor": (_monitor, lambda d, o, e, s: (d / "live.png").read_bytes().startswith(b"\x89PNG")),
    "afar_bench": (_bench, _check_bench),
    "afar_bench (workers starting)": (_child_starting(_bench, "loky"), _check_bench),
}


def _group_alive(pgid) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
@pytest.mark.parametrize("app", list(APPS))
def test_app_stops_cleanly_on_signal(app, sig, tmp_path, recording, venv_python):  # noqa: F811 - the fixture
    start, check = APPS[app]
    ctx = {"py": venv_python, "recording": recording}
    cmd, ready = start(tmp_path, ctx)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(tmp_path / "stdout", "w") as fo, open(tmp_path / "stderr", "w") as fe:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL, cwd=str(REPO), env=env,
                                start_new_session=True)
    ctx["pid"] = proc.pid
    try:
        t_end = time.monotonic() + READY_TIMEOUT_S
        while not ready():
            assert proc.poll() is None, f"{app} ended before it was at work: {_read(tmp_path / 'stderr')[-3000:]}"
            assert time.monotonic() < t_end, f"{app} not at work in {READY_TIMEOUT_S:g} s"
            time.sleep(0.1)
        if not ctx.get("group_only"):
            os.kill(proc.pid, sig)   # as timeout(1) does: the process ...
            time.sleep(0.2)          # (its handler has run by then: two signals, not one coalesced)
        os.killpg(proc.pid, sig)     # ... and its process group
        rc = proc.wait(STOP_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    out, err = _read(tmp_path / "stdout"), _read(tmp_path / "stderr")
    assert rc == 0, f"{app} exit status {rc} on {sig.name}: {err[-3000:]}"
    assert "terminate" not in err and "Traceback" not in err, err[-3000:]
    check(tmp_path, out, err, sig)
    t_end = time.monotonic() + 15.0  # its children (sounder process, bench workers) end with it
    while _group_alive(proc.pid) and time.monotonic() < t_end:
        time.sleep(0.1)
    assert not _group_alive(proc.pid), f"{app}: processes of its group still running after it exited"
    assert f"stopped by {sig.name}" in err, err[-2000:]


STUCK_STOP = """
import os, signal, sys, time
from afar_blocks.apps.common import StopFlag
stop = StopFlag(prog="stuck").install()
os.kill(os.getpid(), signal.SIGTERM)
time.sleep(0.3)
os.kill(os.getpid(), signal.SIGTERM)   # the same request again (a group delivery): ignored
time.sleep(0.3)
print("still stopping", bool(stop), flush=True)
time.sleep(float(sys.argv[1]))           # a stop that hangs ...
os.kill(os.getpid(), signal.SIGINT)     # ... and the user asks again, later than the grace
time.sleep(5)
print("not reached", flush=True)
"""


def test_a_later_signal_while_stopping_exits_at_once(venv_python):
    """The first signal asks for a clean stop and its repeat within 2 s is the same request; one that comes
    later, while the app is still stopping (hung), ends it at once with 128+N and says so."""
    r = subprocess.run([venv_python, "-c", STUCK_STOP, "2.0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 128 + signal.SIGINT, r.stderr
    assert "still stopping True" in r.stdout and "not reached" not in r.stdout
    assert "stuck: SIGINT again while stopping: exiting now" in r.stderr and "Traceback" not in r.stderr


CHILD_SIGNALS = """
import os, signal, sys, threading
from afar_blocks.apps.common import children_ignore_stop_signals


def child_dispositions():
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.set_inheritable(w, True)
        # exec'd as a fresh interpreter, as loky's workers are: what its signals are at start-up
        os.execv(sys.executable, [sys.executable, "-c", "import signal, os; os.write(%d, repr([str(signal."
                 "getsignal(s)) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)]).encode())" % w])
    os.close(w)
    out = os.read(r, 4096).decode()
    os.waitpid(pid, 0)
    return out


print("before", child_dispositions())
with children_ignore_stop_signals():
    box = {}
    th = threading.Thread(target=lambda: box.update(v=child_dispositions()))  # loky forks from its own threads
    th.start(); th.join()
    print("inside", box["v"])
print("after", child_dispositions())
"""


def test_children_forked_inside_the_block_ignore_the_stop_signals_from_start_up(venv_python):
    """The at-fork rule behind afar_bench's workers: a fresh interpreter exec'd from a fork made inside
    children_ignore_stop_signals() (from any thread) starts with SIGINT, SIGTERM and SIGHUP ignored (Python then
    puts no KeyboardInterrupt handler over SIGINT); one forked before or after the block has the defaults."""
    r = subprocess.run([venv_python, "-c", CHILD_SIGNALS], capture_output=True, text=True, timeout=60, cwd=str(REPO))
    assert r.returncode == 0, r.stderr
    lines = dict(line.split(" ", 1) for line in r.stdout.strip().splitlines())
    ignored = str([str(signal.SIG_IGN)] * 3)
    assert lines["inside"] == ignored, r.stdout
    assert lines["before"] == lines["after"] != ignored and "default_int_handler" in lines["before"], r.stdout


# -- the B210's stand-in, as a process of its own -----------------------------------------------------------------
def _stand_in_main(kind, path, argv) -> int:
    """``rx_usrp RECORDING ARGS``: afar_rx_usrp's main() with --autopilot to a vehicle emulator in this process;
    ``record RECORDING ARGS``: afar_record's main(). Their B210 is the recording played at 2 MS/s in real time."""
    if kind == "rx_usrp":
        from afar_blocks.apps import rx_usrp
        from afar_blocks.core.clock import WallClock
        from afar_blocks.sim.vehicle import VehicleSim
        veh = VehicleSim("tcp:127.0.0.1:0", clock=WallClock(), seed=1).start()
        try:
            return rx_usrp.main(["--autopilot", veh.address, *argv], flowgraph=_file_rx(path))
        finally:
            veh.stop()
    if kind == "record":
        from gnuradio import blocks, gr

        from afar_blocks.apps import record

        class FileRecorder(record.Recorder):
            """The B210 swapped for a recording played in real time (cf32, as with --datatype cf32_le)."""

            def make_source(self):
                self._file = blocks.file_source(gr.sizeof_gr_complex, str(path), True)
                self._throttle = blocks.throttle(gr.sizeof_gr_complex, self.options.samp_rate)
                self.connect(self._file, self._throttle)
                return self._throttle
        return record.main(argv, flowgraph=FileRecorder)
    raise SystemExit(f"unknown stand-in {kind!r}")


if __name__ == "__main__":
    sys.exit(_stand_in_main(sys.argv[1], sys.argv[2], sys.argv[3:]))


SIGNAL_IN_WAIT = """
import os, random, signal, sys, threading, time
from afar_blocks.apps.common import StopFlag
rng = random.Random(7)
for i in range(int(sys.argv[1])):
    stop = StopFlag(prog="race").install()
    # the signal comes from another thread at a random moment, while the main thread is in stop.wait()
    threading.Timer(rng.uniform(0.002, 0.02), os.kill, (os.getpid(), signal.SIGTERM)).start()
    t_end = time.monotonic() + 5.0
    while not stop and time.monotonic() < t_end:
        stop.wait(0 if i % 2 else 1e-4)   # both a busy loop and a short sleep
    assert stop, "the signal did not raise the flag"
    stop.restore()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
waiter = StopFlag()
woken = []
t = threading.Thread(target=lambda: woken.append(waiter.wait(30.0)))
t.start()
time.sleep(0.1)
t0 = time.monotonic()
waiter.set()
t.join(5.0)
print("rounds done; a waiting thread woke after %.3f s: %s" % (time.monotonic() - t0, woken), flush=True)
"""


def test_a_signal_that_comes_inside_the_wait_never_hangs_the_stop(venv_python):
    """The first signal is handled in the main thread, wherever it is: also inside ``stop.wait()``. With a
    threading.Event, the handler's set() waited for the lock that wait() held at that moment, in the same
    thread, for ever (27 of 40 stops hung with a loop of stop.wait(0)). 200 signals at random moments in a
    loop of waits must each raise the flag at once; a thread waiting on the flag is woken by set()."""
    r = subprocess.run([venv_python, "-c", SIGNAL_IN_WAIT, "200"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r"woke after ([\d.]+) s: \[True\]", r.stdout)
    assert m and float(m.group(1)) < 1.0, r.stdout

"""grc/afar_sim_mission.grc, the example flowgraph of the whole simulated mission, as a GRC user runs it: the
installed example (a fresh CMake install prefix, the `installed` fixture) compiled by `grcc` and run headless with
the system interpreter /usr/bin/python3 (its own process, as GRC's Run does), short and accelerated: marks 20 s
and 40 s after takeoff through the mission config. The vehicle emulator starts from the flowgraph's Python
snippet, on the same simulated clock as the twin, and the bridge reaches it over loopback TCP."""
import json
import subprocess
import sys

from afar_blocks.core.jsonlog import read_jsonl
from afar_install import SYSPY


def test_example_flowgraph_flies_a_mission(tmp_path, installed):
    env = installed.env
    res = subprocess.run(["grcc", "-o", str(tmp_path), str(installed.examples / "afar_sim_mission.grc")],
                         env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    script = tmp_path / "afar_sim_mission.py"
    cfg = tmp_path / "short.json"
    cfg.write_text(json.dumps({"mission": {"marks_s": [20.0, 40.0], "end_action": "hold"}}))
    log = tmp_path / "mission.jsonl"
    run = subprocess.run([SYSPY, str(script), "--config", str(cfg), "--vehicle-port", "0", "--log-path",
                          str(log), "--zmq", "tcp://127.0.0.1:*"], env=env, capture_output=True, text=True,
                         timeout=240, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "estimate 20s" in run.stdout and "estimate 40s" in run.stdout
    recs = read_jsonl(log, strict=True)
    assert [r["to"] for r in recs if r["kind"] == "phase"] == ["guided", "arm", "takeoff", "search", "return", "done"]
    assert [r["mark"] for r in recs if r["kind"] == "estimate" and r["mark"] != "live"] == ["20s", "40s"]
    assert sum(1 for r in recs if r["kind"] == "sample") >= 20


if __name__ == "__main__":
    import pytest
    sys.exit(pytest.main([__file__, "-q"]))

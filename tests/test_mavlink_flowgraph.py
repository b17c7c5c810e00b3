"""The mavlink_bridge block in real GNU Radio flowgraphs: PMT messages in and out, a small mission block that
reacts to the bridge's status, telemetry into blocks.message_debug, a clean stop; and the GRC definition's make
template compiled by grcc and run."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pmt
from gnuradio import blocks, gr

import afar_blocks
from afar_blocks.core.clock import ScaledClock
from afar_blocks.core.messages import KEYS, check
from afar_blocks.pmtutil import from_pmt, to_pmt
from afar_blocks.sim.vehicle import VehicleSim
from mavlink_testutil import wait_until

REPO = Path(__file__).resolve().parents[1]
K = 10.0


class mini_mission(gr.basic_block):
    """guided -> arm -> takeoff -> one target, each step sent when the bridge's status says the last one went."""

    STEPS = [{"action": "guided"}, {"action": "arm"}, {"action": "takeoff", "alt_m": 30.0}]

    def __init__(self):
        gr.basic_block.__init__(self, name="mini_mission", in_sig=None, out_sig=None)
        self.message_port_register_out(pmt.intern("command"))
        self.message_port_register_out(pmt.intern("target"))
        self.message_port_register_in(pmt.intern("status"))
        self.set_msg_handler(pmt.intern("status"), self.handle_status)
        self.step = -1
        self.seen = []
        self.target_status = None

    def _next(self):
        self.step += 1
        if self.step < len(self.STEPS):
            self.message_port_pub(pmt.intern("command"), to_pmt(self.STEPS[self.step]))
        else:
            self.message_port_pub(pmt.intern("target"), to_pmt({"lat": 35.7276, "lon": -78.6966, "alt_m": 30.0,
                                                                "heading_deg": 270.0, "speed_mps": 4.0,
                                                                "reason": "flowgraph test"}))

    def handle_status(self, msg):
        st = from_pmt(msg)
        self.seen.append(st)
        if st["event"] == "link" and st["ok"] and self.step < 0:
            self._next()
        elif st["event"] == "command" and st["ok"] and self.step < len(self.STEPS) and \
                st.get("action") == self.STEPS[self.step]["action"]:
            self._next()
        elif st["event"] == "target":
            self.target_status = st


def test_block_in_a_flowgraph_messages_in_and_out_and_clean_stop():
    clock = ScaledClock(K)
    with VehicleSim("tcp:127.0.0.1:0", clock=clock, ready_delay_s=0) as v:  # ready at once: not the topic
        tb = gr.top_block("mavlink_bridge test")
        bridge = afar_blocks.mavlink_bridge(connection=v.address, clock=clock, command_timeout_s=3.0)
        mission = mini_mission()
        tel = blocks.message_debug()
        status = blocks.message_debug()
        tb.msg_connect(mission, "command", bridge, "command")
        tb.msg_connect(mission, "target", bridge, "target")
        tb.msg_connect(bridge, "status", mission, "status")
        tb.msg_connect(bridge, "telemetry", tel, "store")
        tb.msg_connect(bridge, "status", status, "store")
        # a message that is not a PMT dict is reported, not fatal
        tb.start()
        bridge.to_basic_block()._post(pmt.intern("target"), pmt.intern("garbage"))
        try:
            assert wait_until(lambda: mission.target_status is not None, 20), mission.seen[-3:]
            assert mission.target_status["result"] == "sent", mission.target_status
            assert wait_until(lambda: abs(v.state().lon - (-78.6966)) < 1e-5 and v.state().alt_m > 29, 20)
            assert tel.num_messages() > 20
            t = from_pmt(tel.get_message(tel.num_messages() - 1))
            check("telemetry", t)
            assert set(KEYS["telemetry"]) <= set(t) and t["armed"] is True and t["mode"] == "GUIDED"
            statuses = [from_pmt(status.get_message(i)) for i in range(status.num_messages())]
            assert any(s["event"] == "error" and "not a PMT dict" in s["detail"] for s in statuses)
        finally:
            t0 = time.monotonic()
            tb.stop()
            tb.wait()
            stop_s = time.monotonic() - t0
        assert stop_s < 5.0
        assert not bridge.core.running
        # the vehicle saw the link close
        assert wait_until(lambda: not v._tr.has_peer, 5)
        n = tel.num_messages()
        time.sleep(0.2)
        assert tel.num_messages() == n  # nothing published after stop


GRC = """options:
  parameters: {{id: mavlink_grc_test, generate_options: no_gui, run_options: prompt, output_language: python,
               category: '[GRC Hier Blocks]', title: mavlink_grc_test}}
  states: {{state: enabled}}
blocks:
- name: bridge
  id: afar_blocks_mavlink_bridge
  parameters: {{connection: '"{conn}"', on_violation: '"refuse"', hold_mode: '"brake"', margin_m: '7.5'}}
  states: {{state: enabled}}
- name: dbg
  id: blocks_message_debug
  parameters: {{en_uvec: 'True'}}
  states: {{state: enabled}}
connections:
- [bridge, telemetry, dbg, store]
- [bridge, status, dbg, print]
metadata: {{file_format: 1}}
"""


def test_grc_definition_compiles_and_runs(tmp_path):
    fg = tmp_path / "mavlink_grc_test.grc"
    fg.write_text(GRC.format(conn="udpin:127.0.0.1:0"))
    env = dict(os.environ, GRC_BLOCKS_PATH=str(REPO / "grc"))
    res = subprocess.run([sys.executable, "/usr/bin/grcc", "-o", str(tmp_path), str(fg)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    py = tmp_path / "mavlink_grc_test.py"
    assert "afar_blocks.mavlink_bridge(" in py.read_text()
    run = subprocess.run([sys.executable, str(py)], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                         timeout=60, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr

"""The PN sounder in a process of its own, so that a simulated mission keeps both cores busy.

Python's GIL lets one thread at a time run Python code, so in one process the twin's synthesis and the
sounder's correlation take turns. Here the sounder runs in a child process: the twin's samples go to it over a
ZMQ PUSH/PULL pair on a private ``ipc://`` socket (gr-zeromq, rx_time tags passed along; the socket's
high-water mark holds the twin back when the sounder falls behind), and its ``meas`` messages come back over a
second one (PMT serialization, no pickle). The child dies with its parent (PR_SET_PDEATHSIG), also when the
parent is killed with SIGKILL.

- :class:`RemoteSounder` (parent side): a hierarchical block with one complex input, and the ``meas`` message
  port of a relay block (``.meas_block``, port ``"meas"``), with ``readings()`` and ``dropped_periods()`` from
  the child's periodic counters.
- ``python -m afar_blocks.apps.sounder_process --samples ENDPOINT --meas ENDPOINT [--samp-rate 2e6]``: the child.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pmt
from gnuradio import blocks, gr, zeromq

from ..pmtutil import from_pmt, to_pmt
from .common import die_with_parent

STATS_KEY = "afar_sounder_stats"
HWM = 8  # messages (of one work call's samples each) queued between the twin and the sounder


def _die_with_parent():
    """In the child before exec: SIGTERM when the parent goes, however it goes (Linux prctl); and the stop
    signals ignored from the start (kept through exec), not only once main() has set its own: a Ctrl-C, a
    hang-up or a SIGTERM to the whole process group that came while the child was importing GNU Radio killed
    it (a KeyboardInterrupt traceback), and the parent then failed ("the sounder process did not start")
    instead of stopping cleanly. The parent ends the child itself; main() checks that the parent (--parent)
    is still there, should its death signal have come during that window."""
    die_with_parent(signal.SIGTERM)


class _Relay(gr.basic_block):
    """Parent side: the child's messages in; readings out on ``meas``, counters kept."""

    def __init__(self):
        gr.basic_block.__init__(self, name="afar_sounder_relay", in_sig=None, out_sig=None)
        self._in, self._out = pmt.intern("in"), pmt.intern("meas")
        self._key = pmt.intern(STATS_KEY)
        self.message_port_register_in(self._in)
        self.message_port_register_out(self._out)
        self.set_msg_handler(self._in, self._on_msg)
        self.stats = {"readings": 0, "dropped_periods": 0, "bad_samples": 0, "overflows": 0, "lost_samples": 0}

    def _on_msg(self, msg):
        if pmt.is_dict(msg) and pmt.dict_has_key(msg, self._key):
            try:
                self.stats = from_pmt(msg)
            except ValueError:
                pass
            return
        self.message_port_pub(self._out, msg)


class RemoteSounder(gr.hier_block2):
    """pn_sounder (default AFAR pilot at ``samp_rate``) in a child process; see the module docstring."""

    def __init__(self, samp_rate: float = 2e6, start_timeout_s: float = 20.0):
        gr.hier_block2.__init__(self, "afar_remote_sounder", gr.io_signature(1, 1, gr.sizeof_gr_complex),
                                gr.io_signature(0, 0, 0))
        self._dir = tempfile.mkdtemp(prefix="afar-sounder-")
        self.samples_ep = f"ipc://{self._dir}/samples"
        self.meas_ep = f"ipc://{self._dir}/meas"
        env = dict(os.environ)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self.proc = subprocess.Popen([sys.executable, "-m", "afar_blocks.apps.sounder_process", "--samples",
                                      self.samples_ep, "--meas", self.meas_ep, "--samp-rate", repr(float(samp_rate)),
                                      "--parent", str(os.getpid())],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env, preexec_fn=_die_with_parent)
        line = self.proc.stdout.readline()  # "ready" once its sockets are bound
        if "ready" not in line:
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            self.close()
            raise RuntimeError(f"the sounder process did not start: {line.strip()} {err.strip()[-500:]}")
        self.push = zeromq.push_sink(gr.sizeof_gr_complex, 1, self.samples_ep, 100, True, HWM)
        self.pull = zeromq.pull_msg_source(self.meas_ep, 100, False)
        self.meas_block = _Relay()
        self.connect(self, self.push)
        self.msg_connect(self.pull, "out", self.meas_block, "in")

    def readings(self) -> int:
        return int(self.meas_block.stats.get("readings", 0))

    def dropped_periods(self) -> int:
        return int(self.meas_block.stats.get("dropped_periods", 0))

    def overflows(self) -> int:
        """Gaps the child's sounder saw in the stream (rx_time tags after lost samples)."""
        return int(self.meas_block.stats.get("overflows", 0))

    def lost_samples(self) -> int:
        return int(self.meas_block.stats.get("lost_samples", 0))

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()
        shutil.rmtree(self._dir, ignore_errors=True)


class _Forward(gr.basic_block):
    """Child side: readings through, and the sounder's counters every ``every_s`` seconds of wall time."""

    def __init__(self, sounder, every_s=1.0):
        gr.basic_block.__init__(self, name="afar_sounder_forward", in_sig=None, out_sig=None)
        self.sounder = sounder
        self.every_s = every_s
        self._last = 0.0
        self._p = pmt.intern("meas")
        self.message_port_register_in(self._p)
        self.message_port_register_out(self._p)
        self.set_msg_handler(self._p, self._on_meas)

    def _on_meas(self, msg):
        self.message_port_pub(self._p, msg)
        now = time.monotonic()
        if now - self._last >= self.every_s:
            self._last = now
            self.publish_stats()

    def publish_stats(self):
        s = self.sounder
        self.message_port_pub(self._p, to_pmt({STATS_KEY: True, "readings": int(s.readings()),
                                               "dropped_periods": int(s.dropped_periods()),
                                               "bad_samples": int(s.bad_samples()),
                                               "overflows": int(s.overflows()),
                                               "lost_samples": int(s.lost_samples())}))


def main(argv=None) -> int:
    from .. import pn_sounder
    p = argparse.ArgumentParser(prog="afar_sounder_process", description="pn_sounder between two ZMQ sockets")
    p.add_argument("--samples", required=True, help="ZMQ endpoint of the samples (the parent's PUSH socket)")
    p.add_argument("--meas", required=True, help="ZMQ endpoint to bind for the readings (PUSH)")
    p.add_argument("--samp-rate", type=float, default=2e6)
    p.add_argument("--parent", type=int, default=None, help="the parent's pid: gone, this process ends too")
    a = p.parse_args(argv)
    tb = gr.top_block("afar_sounder_process")
    src = zeromq.pull_source(gr.sizeof_gr_complex, 1, a.samples, 100, True, HWM)
    snd = pn_sounder(samp_rate=a.samp_rate)
    fwd = _Forward(snd)
    out = zeromq.push_msg_sink(a.meas, 100, True)
    nulls = [blocks.null_sink(gr.sizeof_float), blocks.null_sink(gr.sizeof_float)]
    tb.connect(src, snd)
    tb.connect((snd, 0), nulls[0])
    tb.connect((snd, 1), nulls[1])
    tb.msg_connect(snd, "meas", fwd, "meas")
    tb.msg_connect(fwd, "meas", out, "in")
    parent = a.parent if a.parent is not None else os.getppid()
    sock_dir = os.path.dirname(a.meas[len("ipc://"):]) if a.meas.startswith("ipc://") else None

    def _stop(*_):
        # Nothing here to flush or close for anyone, and a ZMQ sink with no peer left can hold a flowgraph's
        # stop() forever: leave at once (taking the private socket folder along if the parent could not).
        if sock_dir and os.path.basename(sock_dir).startswith("afar-sounder-"):
            shutil.rmtree(sock_dir, ignore_errors=True)
        os._exit(0)
    signal.signal(signal.SIGTERM, _stop)
    # Ctrl-C and a hang-up reach the whole process group: the parent stops cleanly and then ends this process
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    tb.start()
    print("ready", flush=True)
    while os.getppid() == parent:  # and should the death signal not come, the parent's disappearance
        time.sleep(0.5)
    _stop()


if __name__ == "__main__":
    sys.exit(main())

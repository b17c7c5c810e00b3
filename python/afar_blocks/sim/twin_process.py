"""The IQ-level twin's synthesis in a process of its own, so that it does not share the GIL.

In one process the twin's synthesis (numpy, but with much Python between the array operations) takes turns
with the mission's Python threads (the vehicle emulator, the bridge, the mission's map and planner, the
flowgraph's message handlers): measured, the twin's ``generate`` took twice its standalone time inside the
IQ-level mission, which used 1.3 of the 2 cores. :class:`RemoteIqTwin` has the interface of
:class:`~afar_blocks.sim.twin_iq.IqTwin` that ``twin_source`` and the apps use (``generate``, ``skip``,
``add_telemetry``, ``add_interference``, ``add_gap``, ``set_time``, ``t``, ``last_telemetry_t``, ``truth``,
``channel``, ``dropped``, ``emitted``), and runs the real IqTwin in a child process
(``python -m afar_blocks.sim.twin_process``), which makes exactly the samples the in-process twin makes for the
same inputs.

The protocol, over a private socket pair: length-prefixed JSON messages (no pickle), the samples as raw
complex64 bytes after their header, received straight into the caller's buffer. The parent sends ``init``
(the IqTwin's keyword arguments), then ``gen`` (n samples), ``skip``, ``tele``, ``interference``, ``gap``,
``set_time``, ``close``; the child answers ``gen`` with ``done`` (tags, counters) and the samples. With a
``truth`` (the vehicle emulator's ``state_at``, which lives in the parent), the child asks for the true states
at a chunk's knot times with ``state`` and the parent answers ``rows`` while it waits for the chunk: the child
sees the same states the in-process twin would read. Messages that come while the child waits for ``rows``
(telemetry from another thread, a fault) are applied after that chunk, in their order.

The child dies with its parent (PR_SET_PDEATHSIG, and it ends on the socket's end of file) and ignores the stop
signals (the parent ends it: a signal to the process group leaves it to the parent's clean stop); a child that
fails sends its error, and the parent raises it (``RuntimeError``) from the call that was waiting.
"""
from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import traceback

import numpy as np

from ..apps.common import die_with_parent
from .twin_iq import IqTwin, check_burst, check_gap, telemetry_position, truth_rows

_LEN = struct.Struct("!I")
INIT_KEYS = ("seed", "params", "overrides", "t0", "start_lat", "start_lon", "start_alt_m", "link_db",
             "power_offset_db", "ppm", "extrapolate_s", "channel")


def _send(sock, msg: dict, payload=None) -> None:
    b = json.dumps(msg, separators=(",", ":")).encode()
    sock.sendall(_LEN.pack(len(b)) + b)
    if payload is not None:
        sock.sendall(payload)


def _recv_into(sock, mv) -> None:
    got = 0
    while got < len(mv):
        k = sock.recv_into(mv[got:])
        if k == 0:
            raise EOFError("the peer closed the twin's socket")
        got += k


def _recv(sock) -> dict:
    h = bytearray(_LEN.size)
    _recv_into(sock, memoryview(h))
    (n,) = _LEN.unpack(h)
    b = bytearray(n)
    _recv_into(sock, memoryview(b))
    return json.loads(b)


# In the child before exec: killed when the parent goes (SIGKILL, which nothing can ignore: the twin sets no
# handler of its own), and SIGINT, SIGTERM and SIGHUP ignored for good: the parent ends the child itself, and a
# signal to the whole process group (a Ctrl-C, a SIGTERM to the group) must not take the twin from under a
# mission that is stopping cleanly. Without prctl the child still ends at the socket's end of file.
_die_with_parent = functools.partial(die_with_parent, signal.SIGKILL)


class RemoteIqTwin:
    """An :class:`~afar_blocks.sim.twin_iq.IqTwin` in a child process (module docstring). Takes IqTwin's
    arguments (``spec`` and ``frame`` only at their defaults: the AFAR pilot and field); ``truth`` stays here
    and is asked from the child. ``start_timeout_s``: how long the child may take to start."""

    def __init__(self, rover_lat: float, rover_lon: float, *, truth=None, start_timeout_s: float = 30.0, **kw):
        bad = sorted(set(kw) - set(INIT_KEYS))
        if bad:
            raise ValueError(f"the twin's process takes {', '.join(INIT_KEYS)} (not {', '.join(bad)})")
        self.rover = (float(rover_lat), float(rover_lon))
        self.truth = truth
        self._kw = dict(kw)
        init = {"op": "init", "rover": list(self.rover), "kw": self._kw, "truth": truth is not None}
        try:
            json.dumps(init)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"the twin's process needs JSON-able arguments: {exc}") from None
        self._sock, child = socket.socketpair()
        env = dict(os.environ)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "afar_blocks.sim.twin_process", "--fd",
                                          str(child.fileno())], pass_fds=(child.fileno(),), env=env,
                                         stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        finally:
            child.close()
        self._lock = threading.Lock()     # sends come from several threads; only the generating one reads
        self._local = None
        self.closed = False
        self._sock.settimeout(float(start_timeout_s))
        try:
            _send(self._sock, init)
            m = _recv(self._sock)
        except (OSError, EOFError) as exc:
            self.close()
            raise RuntimeError(f"the twin's process did not start: {exc}") from None
        if m.get("op") != "ready":
            self.close()
            raise RuntimeError(f"the twin's process did not start: {m.get('error', m)}")
        self._sock.settimeout(None)
        self.fs = float(m["fs"])
        self.t0 = float(m["t0"])
        self.v = 0
        self.dropped = 0
        self.emitted = 0
        self._last_tele = None
        self._cpu0 = float(m["cpu_s"])  # its start-up (imports, the channel's draw)
        self.cpu_s = 0.0        # the child's CPU time since, as of the last chunk

    # --- what IqTwin offers
    @property
    def t(self) -> float:
        return self.t0 + self.v / self.fs

    @property
    def last_telemetry_t(self):
        return self._last_tele

    @property
    def channel(self):
        """The flight's channel, as the child's (built here the same way, on first use)."""
        if self._local is None:
            self._local = IqTwin(*self.rover, **self._kw)
        return self._local.channel

    def _post(self, msg: dict) -> None:
        if self.closed:
            raise RuntimeError("the twin's process is closed")
        with self._lock:
            try:
                _send(self._sock, msg)
            except OSError as exc:
                raise RuntimeError(f"the twin's process is gone ({exc})") from None

    def set_time(self, t: float) -> None:
        if self.v:
            raise RuntimeError("set_time only before the first sample")
        self.t0 = float(t)
        self._post({"op": "set_time", "t": self.t0})

    def add_telemetry(self, d: dict) -> None:
        t, lat, lon, alt = telemetry_position(d)   # refused here, where the caller can hear it
        if self._last_tele is not None and t <= self._last_tele:
            return
        msg = {"t": t, "lat": lat, "lon": lon, "alt_m": alt}
        for k in ("heading_deg", "pitch_deg", "roll_deg", "ve_mps", "vn_mps", "vd_mps"):
            if d.get(k) is not None:
                msg[k] = float(d[k])       # as given (JSON carries a NaN too): the child's IqTwin decides
        self._post({"op": "tele", "d": msg})
        self._last_tele = t

    def add_interference(self, start_s: float, duration_s: float, inr_db: float) -> None:
        check_burst(duration_s)
        self._post({"op": "interference", "a": [float(start_s), float(duration_s), float(inr_db)]})

    def add_gap(self, t_s: float, n_samples: int) -> None:
        check_gap(n_samples)
        self._post({"op": "gap", "a": [float(t_s), int(n_samples)]})

    def skip(self, n: int) -> None:
        n = int(n)
        if n <= 0:
            return
        self._post({"op": "skip", "n": n})
        self.v += n
        self.dropped += n

    def generate(self, n: int, out=None):
        """The next ``n`` samples (into ``out``, a complex64 array of at least n, if given) and their tags."""
        n = int(n)
        buf = np.empty(n, np.complex64) if out is None else out[:n]
        self._post({"op": "gen", "n": n})
        try:
            while True:
                m = _recv(self._sock)
                op = m.get("op")
                if op == "state":
                    self._post({"op": "rows", "rows": truth_rows(self.truth, m["t"])})
                elif op == "done":
                    _recv_into(self._sock, memoryview(buf).cast("B"))
                    self.v, self.dropped, self.emitted = int(m["v"]), int(m["dropped"]), int(m["emitted"])
                    self.cpu_s = float(m["cpu_s"]) - self._cpu0
                    return buf, [(int(o), float(t)) for o, t in m["tags"]]
                elif op == "error":
                    raise RuntimeError(f"the twin's process failed: {m.get('error')}")
                else:
                    raise RuntimeError(f"the twin's process sent {op!r}")
        except (OSError, EOFError) as exc:
            raise RuntimeError(f"the twin's process is gone ({exc})") from None

    def close(self) -> None:
        """End the child (idempotent)."""
        if self.closed:
            return
        self.closed = True
        with self._lock:
            try:
                _send(self._sock, {"op": "close"})
            except OSError:
                pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self._sock.close()

    def __del__(self):
        try:
            if not self.closed and self.proc.poll() is None:
                self.proc.kill()
        except Exception:  # noqa: BLE001 - at interpreter exit anything may be gone
            pass


class _AskParent:
    """The child's ``truth``: asks the parent for the states at the knot times; the messages that come
    meanwhile wait in ``pending``."""

    def __init__(self, sock, pending):
        self.sock, self.pending = sock, pending

    def many(self, t):
        _send(self.sock, {"op": "state", "t": [float(x) for x in np.ravel(t)]})
        while True:
            m = _recv(self.sock)
            if m.get("op") == "rows":
                return [None if r is None else tuple(r) for r in m["rows"]]
            self.pending.append(m)

    def __call__(self, t):
        return self.many([t])[0]


def _serve(sock) -> None:
    m = _recv(sock)
    if m.get("op") != "init":
        raise RuntimeError(f"expected init, got {m.get('op')!r}")
    pending = collections.deque()
    try:
        twin = IqTwin(*m["rover"], truth=_AskParent(sock, pending) if m.get("truth") else None, **m["kw"])
    except Exception as exc:  # noqa: BLE001 - a bad argument: the parent raises it
        _send(sock, {"op": "error", "error": f"{type(exc).__name__}: {exc}"})
        return
    _send(sock, {"op": "ready", "fs": twin.fs, "t0": twin.t0, "cpu_s": time.process_time()})
    while True:
        m = pending.popleft() if pending else _recv(sock)
        op = m.get("op")
        if op == "gen":
            x, tags = twin.generate(int(m["n"]))
            _send(sock, {"op": "done", "tags": [[int(o), float(t)] for o, t in tags], "v": twin.v,
                         "dropped": twin.dropped, "emitted": twin.emitted, "cpu_s": time.process_time()},
                  memoryview(x).cast("B"))
        elif op == "tele":
            twin.add_telemetry(m["d"])
        elif op == "skip":
            twin.skip(int(m["n"]))
        elif op == "interference":
            twin.add_interference(*m["a"])
        elif op == "gap":
            twin.add_gap(*m["a"])
        elif op == "set_time":
            twin.set_time(float(m["t"]))
        elif op == "close":
            return
        else:
            raise RuntimeError(f"unknown message {op!r}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="afar_twin_process", description="the IQ twin for its parent (RemoteIqTwin)")
    p.add_argument("--fd", type=int, required=True, help="the socket inherited from the parent")
    a = p.parse_args(argv)
    sock = socket.socket(fileno=a.fd)
    try:
        _serve(sock)
    except EOFError:
        return 0          # the parent went: nothing to report to anyone
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        try:
            _send(sock, {"op": "error", "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-1500:]}"})
        except OSError:
            pass
        return 1
    finally:
        sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

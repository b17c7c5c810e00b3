"""Helpers for the MAVLink tests: waiting on callbacks, the emulator as a process, a raw MAVLink peer.

Everything goes over real sockets on 127.0.0.1 and real MAVLink bytes; nothing is mocked.
"""
from __future__ import annotations

import re
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from afar_blocks.core.mavlink_transport import mavlink2 as M, new_mavlink, pack, parse_connection

REPO = Path(__file__).resolve().parents[1]
PY = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").exists() else sys.executable


# The longest stall of a test process we tolerate on a loaded shared machine (2 cores, several test runs at
# once), in wall seconds. Timing bounds in mission seconds add speedup * SLACK_WALL_S on top of what the
# physics or the protocol give; the real timings are measured in bench/bench_mavlink.py, not here.
SLACK_WALL_S = 0.25


def wait_until(pred, timeout: float, poll: float = 0.005) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


class Recorder:
    """Collects a bridge's status and telemetry dicts (thread-safe)."""

    FINAL_TARGET = ("sent", "clipped", "refused", "superseded", "blocked", "invalid")

    def __init__(self):
        self.status = []
        self.telemetry = []
        self.by_id = {}
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)

    def on_status(self, st):
        with self._cv:
            self.status.append(st)
            if "id" in st and (st["event"] != "target" or st.get("result") in self.FINAL_TARGET):
                self.by_id[st["id"]] = st
                self._cv.notify_all()

    def wait_id(self, i, timeout):
        """The final status of command/target ``i`` (None on timeout)."""
        with self._cv:
            self._cv.wait_for(lambda: i in self.by_id, timeout)
            return self.by_id.get(i)

    def on_telemetry(self, tel):
        with self._lock:
            self.telemetry.append(tel)

    def events(self, event, **match):
        with self._lock:
            return [s for s in self.status if s["event"] == event and all(s.get(k) == v for k, v in match.items())]

    def find(self, event, **match):
        ev = self.events(event, **match)
        return ev[-1] if ev else None

    def wait_for(self, event, timeout, **match):
        ok = wait_until(lambda: self.find(event, **match) is not None, timeout)
        return self.find(event, **match) if ok else None

    def last_telemetry(self):
        with self._lock:
            return self.telemetry[-1] if self.telemetry else None


def command(bridge, rec: Recorder, msg: dict, timeout: float) -> dict:
    """Send a command and return the status reporting its outcome (AssertionError on no answer)."""
    cid = bridge.send_command(msg)
    st = rec.wait_for("command", timeout, id=cid)
    assert st is not None, f"no outcome for {msg} within {timeout} s; statuses: {rec.status[-5:]}"
    return st


class VehicleProcess:
    """afar_vehicle_sim as its own process, on a free port; ``address`` is what it printed."""

    def __init__(self, *args, timeout: float = 20.0):
        cmd = [PY, str(REPO / "apps" / "afar_vehicle_sim"), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        self.lines = []
        line = ""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                self.lines.append(line)
                break
            if self.proc.poll() is not None:
                break
        mm = re.search(r"serving MAVLink on (\S+)", line)
        if not mm:
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            self.kill()
            raise RuntimeError(f"afar_vehicle_sim did not start: {line!r} {err}")
        self.address = mm.group(1)

    def stop(self, sig=None, timeout: float = 10.0):
        import signal
        if self.proc.poll() is None:
            self.proc.send_signal(sig or signal.SIGINT)
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        self.lines += out.splitlines(keepends=True)
        return self.proc.returncode, "".join(self.lines), err

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.kill()


class RawPeer:
    """A minimal MAVLink endpoint on a socket for the tests: either a TCP server the bridge connects to (a fake
    autopilot that records everything the bridge sends), or a client of the emulator.

    As an autopilot (``autopilot=True``) it sends a HEARTBEAT (quadrotor, ArduPilot, GUIDED, armed) every
    ``hb_period`` wall seconds from sysid 1/compid 1, and at 20 Hz GLOBAL_POSITION_INT with, at 2 Hz, what
    says "ready to arm" (GPS_RAW_INT 3D fix, EKF_STATUS_REPORT with an absolute position, SYS_STATUS with the
    pre-arm bit healthy) unless ``ready=False``; answers every COMMAND_LONG with ACCEPTED (and, given
    ``param_echo``, every PARAM_SET with the PARAM_VALUE it returns) and keeps every
    message it decodes in ``received`` (in arrival order) with the raw bytes in ``raw``."""

    def __init__(self, *, autopilot: bool = True, hb_period: float = 0.2, sysid: int = 1, compid: int = 1,
                 connect: str | None = None, ready: bool = True, param_echo=None):
        self.mav = new_mavlink(sysid, compid)
        self.ready = ready
        self.param_echo = param_echo  # (name, value) -> value: answer PARAM_SET with this PARAM_VALUE
        self.parser = new_mavlink(0, 0)
        self.autopilot = autopilot
        self.hb_period = hb_period
        self.received = []
        self.raw = bytearray()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.conn = None
        if connect is None:
            self.lsock = socket.socket()
            self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.lsock.bind(("127.0.0.1", 0))
            self.lsock.listen(1)
            self.address = f"tcp:127.0.0.1:{self.lsock.getsockname()[1]}"
        else:
            spec = parse_connection(connect)
            self.lsock = None
            self.conn = socket.create_connection((spec.host, spec.port), timeout=5)
            self.conn.setblocking(False)
            self.address = connect
        self.position = (357280000, -786980000, 40000)  # lat_e7, lon_e7, relative_alt mm
        self.extra_out = []  # raw byte strings to interleave with the traffic
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        next_hb = 0.0
        next_pos = 0.0
        next_ready = 0.0
        t0 = time.monotonic()
        while not self._stop.is_set():
            if self.conn is None:
                r, _, _ = select.select([self.lsock], [], [], 0.05)
                if r:
                    self.conn, _ = self.lsock.accept()
                    self.conn.setblocking(False)
                continue
            now = time.monotonic()
            if self.autopilot and now >= next_hb:
                next_hb = now + self.hb_period
                self.send(self.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                    M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED |
                                                    M.MAV_MODE_FLAG_SAFETY_ARMED, 4, M.MAV_STATE_ACTIVE))
            if self.autopilot and now >= next_pos:
                next_pos = now + 0.05
                la, lo, alt = self.position
                self.send(self.mav.global_position_int_encode(int((now - t0) * 1000), la, lo, alt + 100000, alt,
                                                              0, 0, 0, 0))
            if self.autopilot and self.ready and now >= next_ready:
                next_ready = now + 0.5
                la, lo, alt = self.position
                self.send(self.mav.gps_raw_int_encode(int(now * 1e6), M.GPS_FIX_TYPE_3D_FIX, la, lo, alt, 70, 120,
                                                      0, 0, 12))
                self.send(self.mav.ekf_status_report_encode(M.EKF_ATTITUDE | M.EKF_POS_HORIZ_ABS |
                                                            M.EKF_PRED_POS_HORIZ_ABS, 0.1, 0.1, 0.1, 0.1, 0.1))
                bits = M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK
                self.send(self.mav.sys_status_encode(bits, bits, bits, 200, 12600, 100, 90, 0, 0, 0, 0, 0, 0))
            while self.extra_out:
                self.send_raw(self.extra_out.pop(0))
            r, _, _ = select.select([self.conn], [], [], 0.01)
            if r:
                try:
                    data = self.conn.recv(65536)
                except (BlockingIOError, OSError):
                    data = b""
                if not data:
                    continue
                with self._lock:
                    self.raw += data
                for m in self.parser.parse_buffer(data) or []:
                    with self._lock:
                        self.received.append(m)
                    if self.autopilot and self.param_echo is not None and m.get_type() == "PARAM_SET":
                        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
                        self.send(self.mav.param_value_encode(m.param_id.encode() if isinstance(m.param_id, str)
                                                              else m.param_id, self.param_echo(name, m.param_value),
                                                              m.param_type, 1390, 65535))
                    if self.autopilot and m.get_type() == "COMMAND_LONG":
                        self.send(self.mav.command_ack_encode(m.command, M.MAV_RESULT_ACCEPTED, 0, 0,
                                                              m.get_srcSystem(), m.get_srcComponent()))

    def send(self, msg):
        self.send_raw(pack(self.mav, msg))

    def send_raw(self, data: bytes):
        if self.conn is None:
            return
        try:
            self.conn.setblocking(True)
            self.conn.sendall(data)
        except OSError:
            pass
        finally:
            try:
                self.conn.setblocking(False)
            except OSError:
                pass

    def messages(self, typ=None):
        with self._lock:
            return [m for m in self.received if typ is None or m.get_type() == typ]

    def recv_match(self, typ, timeout: float, cond=None):
        """The first message of this type received after the call (polling ``received``)."""
        with self._lock:
            start = len(self.received)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                new = self.received[start:]
            for m in new:
                if m.get_type() == typ and (cond is None or cond(m)):
                    return m
            time.sleep(0.002)
        return None

    def close(self):
        self._stop.set()
        self._thread.join(2)
        for s in (self.conn, self.lsock):
            if s is not None:
                s.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class CaptureReplay:
    """One side of a real MAVLink capture (``.tlog``: ArduCopter SITL in ../shared/data/ardupilot-sitl) served
    as a TCP server on 127.0.0.1, each packet's bytes unchanged and at its recorded moment, ``speed`` times as
    fast (the capture's own time_boot_ms stamps are untouched, so a bridge on ``clock="vehicle"`` follows the
    replay at that speed). ``sysid``: whose packets are replayed (the autopilot's); ``t_end``: stop after this
    many capture seconds. Whatever the client sends is read and kept (``received``) but not answered."""

    def __init__(self, path, speed: float, *, sysid: int = 1, t_end: float | None = None):
        from pymavlink import mavutil
        conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        self.packets = []  # (capture time s, raw bytes, message)
        t0 = None
        while True:
            m = conn.recv_match()
            if m is None:
                break
            if m.get_type() == "BAD_DATA" or m.get_srcSystem() != sysid:
                continue
            t0 = m._timestamp if t0 is None else t0
            if t_end is not None and m._timestamp - t0 > t_end:
                break
            self.packets.append((m._timestamp, bytes(m.get_msgbuf()), m))
        conn.close()
        self.t0 = self.packets[0][0]
        self.speed = float(speed)
        self.received = []
        self.sent = 0
        self.late = []  # (capture s, wall s late) of every packet: how far this process fell behind
        self.done = threading.Event()
        self._stop = threading.Event()
        self._parser = new_mavlink(0, 0)
        self.lsock = socket.socket()
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind(("127.0.0.1", 0))
        self.lsock.listen(1)
        self.address = f"tcp:127.0.0.1:{self.lsock.getsockname()[1]}"
        self.wall0 = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def messages(self, typ=None):
        return [(ts - self.t0, m) for ts, _b, m in self.packets if typ is None or m.get_type() == typ]

    def stall_s(self, t0: float, t1: float) -> float:
        """The longest the replay fell behind its schedule (wall s) for the packets of capture s t0..t1."""
        return max((late for t, late in self.late if t0 <= t <= t1), default=0.0)

    def _drain(self, conn):
        while True:
            r, _, _ = select.select([conn], [], [], 0)
            if not r:
                return
            try:
                data = conn.recv(65536)
            except OSError:
                return
            if not data:
                return
            self.received += self._parser.parse_buffer(data) or []

    def _run(self):
        r, _, _ = select.select([self.lsock], [], [], 30)
        if not r:
            return
        conn, _ = self.lsock.accept()
        self.wall0 = time.monotonic()
        try:
            for ts, raw, _m in self.packets:
                if self._stop.is_set():
                    return
                due = self.wall0 + (ts - self.t0) / self.speed
                while True:
                    left = due - time.monotonic()
                    if left <= 0:
                        break
                    self._drain(conn)
                    time.sleep(min(left, 0.005))
                conn.sendall(raw)
                self.late.append((ts - self.t0, time.monotonic() - due))
                self.sent += 1
            self.done.set()
            while not self._stop.wait(0.02):
                self._drain(conn)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self):
        self._stop.set()
        self._thread.join(3)
        self.lsock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class UdpRouter:
    """A small mavlink-router: a TCP client of the vehicle (as mavlink-router's TcpEndpoint) and UDP endpoints,
    every whole packet from one side forwarded to all the others. ``normal`` endpoints send to a port where a
    client listens (the client uses ``udpin:``, as AERPAW exposes the vehicle to the companion); ``server``
    endpoints bind a port and answer whoever sent last (the client uses ``udpout:``)."""

    def __init__(self, vehicle: str):
        spec = parse_connection(vehicle)
        self.tcp = socket.create_connection((spec.host, spec.port), timeout=5)
        self.tcp.setblocking(False)
        self.ends = []  # [socket, destination or None, parser]
        self.parsers = {self.tcp: new_mavlink(0, 0)}
        self.forwarded = 0
        self._stop = threading.Event()
        self._thread = None

    def add_normal(self) -> str:
        """An endpoint that sends to a free port: returns the ``udpin:`` connection for its client."""
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        self.ends.append([s, ("127.0.0.1", port)])
        self.parsers[s] = new_mavlink(0, 0)
        return f"udpin:127.0.0.1:{port}"

    def add_server(self) -> str:
        """An endpoint bound to a port: returns the ``udpout:`` connection for its client."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        self.ends.append([s, None])
        self.parsers[s] = new_mavlink(0, 0)
        return f"udpout:127.0.0.1:{s.getsockname()[1]}"

    def start(self):
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _out(self, src, buf):
        if src is not self.tcp:
            try:
                self.tcp.setblocking(True)
                self.tcp.sendall(buf)
            except OSError:
                pass
            finally:
                self.tcp.setblocking(False)
        for end in self.ends:
            if end[0] is not src and end[1] is not None:
                try:
                    end[0].sendto(buf, end[1])
                except OSError:
                    pass
        self.forwarded += 1

    def _run(self):
        socks = [self.tcp] + [e[0] for e in self.ends]
        while not self._stop.is_set():
            r, _, _ = select.select(socks, [], [], 0.05)
            for s in r:
                try:
                    if s is self.tcp:
                        data = s.recv(65536)
                        if not data:
                            return
                    else:
                        data, addr = s.recvfrom(65536)
                        for end in self.ends:
                            if end[0] is s and end[1] is None:
                                end[1] = addr  # a server endpoint answers its client
                except (BlockingIOError, OSError):
                    continue
                for m in self.parsers[s].parse_buffer(data) or []:
                    if m.get_type() != "BAD_DATA":
                        self._out(s, bytes(m.get_msgbuf()))

    def close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        for s in [self.tcp] + [e[0] for e in self.ends]:
            s.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


class GroundStation:
    """Another ground station on the link (system 255, component 190, MAV_TYPE_GCS): a 1 Hz heartbeat, and
    requests of its own (a parameter read, a message interval) whose answers are addressed to it. Keeps what
    it receives."""

    def __init__(self, connection: str, sysid: int = 255, compid: int = 190):
        from afar_blocks.core.mavlink_transport import open_transport
        self.tr = open_transport(connection)
        self.mav = new_mavlink(sysid, compid)
        self.parser = new_mavlink(0, 0)
        self.received = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def send(self, msg):
        self.tr.send(pack(self.mav, msg))

    def _run(self):
        next_hb = next_req = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
            if now >= next_req:
                next_req = now + 2.0
                self.send(self.mav.param_request_read_encode(1, 1, b"FENCE_ENABLE", -1))
                self.send(self.mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                       M.MAVLINK_MSG_ID_VFR_HUD, 500000, 0, 0, 0, 0, 0))
            r, _, _ = select.select(self.tr.fds(), [], [], 0.02)
            for fd in r:
                data = self.tr.on_readable(fd)
                if data:
                    self.received += self.parser.parse_buffer(data) or []

    def start(self):
        self._thread.start()
        return self

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.tr.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

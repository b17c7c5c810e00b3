"""JSON over ZMQ: the mission's status, samples, estimates and map snapshots for monitors and logs.

A PUB socket bound to loopback unless told otherwise (``allow_remote=True``); each message is two frames,
the topic and the JSON text. Sending never blocks the caller: when a slow subscriber lets the queue fill,
messages are dropped and counted.
"""
from __future__ import annotations

import json
import re
import threading

import zmq

from .jsonlog import dumps

LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}


def check_endpoint(endpoint: str, allow_remote: bool = False) -> str:
    m = re.fullmatch(r"(tcp)://(\[[^\]]+\]|[^:]+):(\d+|\*)", endpoint) or re.fullmatch(r"(ipc|inproc)://(.+)()",
                                                                                      endpoint)
    if not m:
        raise ValueError(f"ZMQ endpoint {endpoint!r}: expected tcp://HOST:PORT, ipc://PATH or inproc://NAME")
    if m.group(1) == "tcp" and m.group(2) not in LOOPBACK and not allow_remote:
        raise ValueError(f"ZMQ endpoint {endpoint!r} is not on loopback; pass allow_remote=True "
                         "(--allow-remote) to publish beyond this machine")
    return endpoint


class JsonPublisher:
    def __init__(self, endpoint: str = "tcp://127.0.0.1:5556", allow_remote: bool = False, hwm: int = 10000):
        check_endpoint(endpoint, allow_remote)
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.PUB)
        self._sock.setsockopt(zmq.SNDHWM, hwm)
        self._sock.setsockopt(zmq.LINGER, 200)
        try:
            self._sock.bind(endpoint)
        except zmq.ZMQError as exc:
            self._sock.close()
            raise ValueError(f"cannot bind ZMQ publisher to {endpoint}: {exc}") from exc
        self.endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._lock = threading.Lock()
        self.sent = 0
        self.dropped = 0

    def publish(self, topic: str, msg: dict) -> bool:
        frames = [topic.encode(), dumps(msg).encode()]
        with self._lock:
            if self._sock.closed:
                return False
            try:
                self._sock.send_multipart(frames, flags=zmq.NOBLOCK)
                self.sent += 1
                return True
            except zmq.Again:
                self.dropped += 1
                return False

    def close(self):
        with self._lock:
            if not self._sock.closed:
                self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class JsonSubscriber:
    """A SUB socket on ``endpoint`` for ``topics`` (prefixes; "" is all). Its receive queue holds ``hwm``
    messages (100000 by default, against ZMQ's 1000): a monitor busy drawing a frame, or a reading-level
    mission publishing a whole flight in seconds, does not lose messages."""

    def __init__(self, endpoint: str = "tcp://127.0.0.1:5556", topics=("",), hwm: int = 100000):
        self._sock = zmq.Context.instance().socket(zmq.SUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, int(hwm))
        for t in topics:
            self._sock.setsockopt(zmq.SUBSCRIBE, t.encode())
        self._sock.connect(endpoint)

    def recv(self, timeout_s: float = 1.0):
        """(topic, dict) or None when nothing came within the timeout; malformed messages raise ValueError."""
        if not self._sock.poll(int(timeout_s * 1000)):
            return None
        frames = self._sock.recv_multipart()
        if len(frames) != 2:
            raise ValueError(f"expected 2 frames (topic, JSON), got {len(frames)}")
        try:
            return frames[0].decode(), json.loads(frames[1])
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"malformed message on topic {frames[0][:40]!r}: {exc}") from exc

    def close(self):
        self._sock.close()

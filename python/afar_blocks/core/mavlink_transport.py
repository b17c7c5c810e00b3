"""MAVLink byte transports and codec helpers shared by the autopilot bridge and the vehicle emulator.

Connection strings follow pymavlink's ``mavutil`` syntax, so that anything written for mavutil, MAVProxy or
ArduPilot's SITL carries over:

============================  ==================================================================================
``tcp:HOST:PORT``             TCP client (ArduPilot SITL serves MAVLink on ``tcp:127.0.0.1:5760``)
``tcpin:HOST:PORT``           TCP server (one peer at a time; a new peer replaces the old one)
``udpin:HOST:PORT``           bind and listen; replies go to whoever sent last (``udp:`` is the same)
``udpout:HOST:PORT``          send to HOST:PORT; replies are read on the same socket
``/dev/ttyACM0:57600``        serial device and baud (also ``serial:/dev/ttyACM0:57600`` or ``/dev/ttyACM0,57600``)
============================  ==================================================================================

The transports are non-blocking (the owner ``select``\\ s on :meth:`Transport.fds`), keep a bounded output
buffer (a peer that stops reading makes us drop messages, counted, instead of blocking the I/O thread), and
never print. pymavlink's generated ardupilotmega MAVLink 2 module is used directly for encoding and parsing,
not through ``mavutil``'s process-wide dialect state.
"""
from __future__ import annotations

import errno
import hashlib
import os
import socket
import termios
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

OUT_BUFFER_MAX = 256 * 1024
_BAUDS = {b: getattr(termios, f"B{b}") for b in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000,
                                                  921600, 1000000, 1500000, 2000000) if hasattr(termios, f"B{b}")}


class TransportClosed(ConnectionError):
    """The transport's peer went away for good (a TCP client's connection closed); reopen to continue."""


@dataclass(frozen=True)
class ConnSpec:
    kind: str  # tcp, tcpin, udpin, udpout, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def __str__(self):
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def _host_port(rest: str, s: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"connection {s!r}: expected HOST:PORT after the prefix")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"connection {s!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"connection {s!r}: port {p} out of range")
    return host, p


def parse_connection(s: str, baud: int = 57600) -> ConnSpec:
    """A :class:`ConnSpec` from a mavutil-style connection string; ValueError with the reason otherwise."""
    if not isinstance(s, str) or not s.strip():
        raise ValueError(f"connection string must be a non-empty string, got {s!r}")
    s = s.strip()
    for prefix, kind in (("tcpin:", "tcpin"), ("tcp:", "tcp"), ("udpin:", "udpin"), ("udpout:", "udpout"),
                         ("udp:", "udpin")):
        if s.startswith(prefix):
            host, port = _host_port(s[len(prefix):], s)
            return ConnSpec(kind, host, port)
    dev = s[len("serial:"):] if s.startswith("serial:") else s
    if dev.startswith("/dev/") or s.startswith("serial:"):
        b = baud
        for sep in (",", ":"):
            if sep in dev:
                dev, _, bs = dev.rpartition(sep)
                try:
                    b = int(bs)
                except ValueError:
                    raise ValueError(f"connection {s!r}: baud {bs!r} is not a number") from None
                break
        if b not in _BAUDS:
            raise ValueError(f"connection {s!r}: unsupported baud {b} (one of {sorted(_BAUDS)})")
        return ConnSpec("serial", device=dev, baud=b)
    raise ValueError(f"connection {s!r}: use tcp:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT, "
                     "udpout:HOST:PORT or a serial device /dev/...:BAUD")


# -- transports ----------------------------------------------------------------------------------------------
class Transport:
    """Base: a non-blocking byte pipe with a bounded output buffer."""

    def __init__(self, spec: ConnSpec):
        self.spec = spec
        self._out = bytearray()
        self.dropped_bytes = 0
        self.generation = 0  # bumped whenever a new peer appears (parsers must be reset)

    def fds(self) -> list[int]:
        raise NotImplementedError

    def write_fds(self) -> list[int]:
        return []

    def on_readable(self, fd: int) -> bytes:
        raise NotImplementedError

    def on_writable(self, fd: int) -> None:
        pass

    def send(self, data: bytes) -> bool:
        raise NotImplementedError

    @property
    def has_peer(self) -> bool:
        return True

    def close(self) -> None:
        raise NotImplementedError

    @property
    def address(self) -> str:
        return str(self.spec)

    def _stream_send(self, sock_send, data: bytes) -> bool:
        if len(self._out) + len(data) > OUT_BUFFER_MAX:
            self.dropped_bytes += len(data)
            return False
        self._out += data
        self._stream_flush(sock_send)
        return True

    def _stream_flush(self, sock_send) -> None:
        while self._out:
            try:
                n = sock_send(self._out)
            except (BlockingIOError, InterruptedError):
                return
            if n <= 0:
                return
            del self._out[:n]


class TcpClient(Transport):
    def __init__(self, spec: ConnSpec, connect_timeout: float = 2.0):
        super().__init__(spec)
        self.sock = socket.create_connection((spec.host, spec.port), timeout=connect_timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)
        self.generation = 1

    def fds(self):
        return [self.sock.fileno()]

    def write_fds(self):
        return [self.sock.fileno()] if self._out else []

    def on_readable(self, fd):
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            raise TransportClosed(f"{self.spec}: {exc}") from exc
        if not data:
            raise TransportClosed(f"{self.spec}: connection closed by the peer")
        return data

    def on_writable(self, fd):
        try:
            self._stream_flush(self.sock.send)
        except OSError as exc:
            raise TransportClosed(f"{self.spec}: {exc}") from exc

    def send(self, data):
        try:
            return self._stream_send(self.sock.send, data)
        except OSError as exc:
            raise TransportClosed(f"{self.spec}: {exc}") from exc

    def close(self):
        try:
            self.sock.close()
        except OSError:
            pass


class TcpServer(Transport):
    """Listens; one peer at a time (a new connection replaces the current one, as a reconnecting client
    expects). Sending without a peer drops the bytes (counted)."""

    def __init__(self, spec: ConnSpec):
        super().__init__(spec)
        self.lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind((spec.host, spec.port))
        self.lsock.listen(4)
        self.lsock.setblocking(False)
        self.peer = None
        self.peer_addr = None
        self.connections = 0

    @property
    def address(self):
        h, p = self.lsock.getsockname()[:2]
        return f"tcp:{h}:{p}"

    @property
    def has_peer(self):
        return self.peer is not None

    def fds(self):
        return [self.lsock.fileno()] + ([self.peer.fileno()] if self.peer is not None else [])

    def write_fds(self):
        return [self.peer.fileno()] if (self.peer is not None and self._out) else []

    def _drop_peer(self):
        if self.peer is not None:
            try:
                self.peer.close()
            except OSError:
                pass
        self.peer = None
        self.peer_addr = None
        self._out.clear()

    def on_readable(self, fd):
        if fd == self.lsock.fileno():
            try:
                conn, addr = self.lsock.accept()
            except (BlockingIOError, InterruptedError, OSError):
                return b""
            self._drop_peer()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setblocking(False)
            self.peer, self.peer_addr = conn, addr
            self.generation += 1
            self.connections += 1
            return b""
        if self.peer is None or fd != self.peer.fileno():
            return b""
        try:
            data = self.peer.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self._drop_peer()
        return data

    def on_writable(self, fd):
        if self.peer is None:
            return
        try:
            self._stream_flush(self.peer.send)
        except OSError:
            self._drop_peer()

    def send(self, data):
        if self.peer is None:
            self.dropped_bytes += len(data)
            return False
        try:
            return self._stream_send(self.peer.send, data)
        except OSError:
            self._drop_peer()
            return False

    def close(self):
        self._drop_peer()
        try:
            self.lsock.close()
        except OSError:
            pass


class _Udp(Transport):
    def _mk(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)

    def fds(self):
        return [self.sock.fileno()]

    def on_readable(self, fd):
        try:
            data, addr = self.sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:  # ICMP port unreachable on a connected-less socket, and the like
            return b""
        self._from(addr)
        return data

    def _from(self, addr):
        pass

    def _dest(self):
        raise NotImplementedError

    def send(self, data):
        dest = self._dest()
        if dest is None:
            self.dropped_bytes += len(data)
            return False
        try:
            self.sock.sendto(data, dest)
            return True
        except (BlockingIOError, InterruptedError, OSError):
            self.dropped_bytes += len(data)
            return False

    def close(self):
        try:
            self.sock.close()
        except OSError:
            pass


class UdpIn(_Udp):
    """Bound to HOST:PORT; replies to the address of the last datagram received (as mavutil's udpin)."""

    def __init__(self, spec: ConnSpec):
        super().__init__(spec)
        self._mk()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((spec.host, spec.port))
        self.peer_addr = None

    @property
    def address(self):
        h, p = self.sock.getsockname()[:2]
        return f"udpin:{h}:{p}"

    @property
    def has_peer(self):
        return self.peer_addr is not None

    def _from(self, addr):
        if addr != self.peer_addr:
            self.peer_addr = addr
            self.generation += 1

    def _dest(self):
        return self.peer_addr


class UdpOut(_Udp):
    """Sends to HOST:PORT from an ephemeral port, reads the replies."""

    def __init__(self, spec: ConnSpec):
        super().__init__(spec)
        self._mk()
        self.sock.bind(("0.0.0.0" if spec.host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
        self.generation = 1

    def _dest(self):
        return (self.spec.host, self.spec.port)


class SerialPort(Transport):
    """A serial device in raw 8N1 mode at the given baud (termios; no pyserial needed)."""

    def __init__(self, spec: ConnSpec):
        super().__init__(spec)
        self.fd = os.open(spec.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            attr = termios.tcgetattr(self.fd)
            iflag, oflag, cflag, lflag, _, _, cc = attr
            iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
                       | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF)
            oflag &= ~termios.OPOST
            lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
            cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios, "CRTSCTS", 0))
            cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
            cc[termios.VMIN] = 0
            cc[termios.VTIME] = 0
            speed = _BAUDS[spec.baud]
            termios.tcsetattr(self.fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
        except termios.error:
            pass  # a pty or a device without line settings: raw bytes still flow
        self.generation = 1

    def fds(self):
        return [self.fd]

    def write_fds(self):
        return [self.fd] if self._out else []

    def _write(self, buf):
        return os.write(self.fd, bytes(buf))

    def on_readable(self, fd):
        try:
            data = os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # the other end of a pty went away; the device was unplugged
                raise TransportClosed(f"{self.spec.device}: {exc}") from exc
            raise TransportClosed(f"{self.spec.device}: {exc}") from exc
        return data

    def on_writable(self, fd):
        try:
            self._stream_flush(self._write)
        except OSError as exc:
            raise TransportClosed(f"{self.spec.device}: {exc}") from exc

    def send(self, data):
        try:
            return self._stream_send(self._write, data)
        except OSError as exc:
            raise TransportClosed(f"{self.spec.device}: {exc}") from exc

    def close(self):
        try:
            os.close(self.fd)
        except OSError:
            pass


def open_transport(spec: ConnSpec | str, *, server: bool = False, connect_timeout: float = 2.0) -> Transport:
    """Open a transport. ``server=True`` is the vehicle's side: ``tcp:`` then means listen (as SITL does on
    5760) and ``udpout:`` sends to a ground station listening with ``udpin:``."""
    if isinstance(spec, str):
        spec = parse_connection(spec)
    kind = spec.kind
    if server and kind == "tcp":
        kind = "tcpin"
    if kind == "tcp":
        return TcpClient(spec, connect_timeout)
    if kind == "tcpin":
        return TcpServer(spec)
    if kind == "udpin":
        return UdpIn(spec)
    if kind == "udpout":
        return UdpOut(spec)
    if kind == "serial":
        return SerialPort(spec)
    raise ValueError(f"unknown transport kind {kind!r}")


# -- codec ---------------------------------------------------------------------------------------------------
def signing_key_bytes(key) -> bytes | None:
    """A 32-byte MAVLink 2 signing key from bytes (32), a 64-digit hex string, or a passphrase (SHA-256 of it,
    as MAVProxy's ``signing setup PASSPHRASE`` does); None for an empty key."""
    if key is None or key == "" or key == b"":
        return None
    if isinstance(key, (bytes, bytearray)):
        if len(key) != 32:
            raise ValueError(f"a binary signing key must be 32 bytes, got {len(key)}")
        return bytes(key)
    if not isinstance(key, str):
        raise ValueError(f"signing key must be bytes or str, got {type(key).__name__}")
    k = key.strip()
    if len(k) == 64:
        try:
            return bytes.fromhex(k)
        except ValueError:
            pass
    return hashlib.sha256(k.encode("utf-8")).digest()


SIGNING_EPOCH = 1420070400  # 2015-01-01, the MAVLink 2 signing time base


def new_mavlink(src_system: int, src_component: int, signing_key=None, *, allow_unsigned=False,
                link_id: int = 0, unix_time: float | None = None) -> "mavlink2.MAVLink":
    """A MAVLink 2 codec (ardupilotmega dialect) with robust parsing (bad bytes become BAD_DATA messages, never
    exceptions) and optional signing; incoming unsigned messages are then refused unless ``allow_unsigned``."""
    for v, name in ((src_system, "system id"), (src_component, "component id")):
        if not isinstance(v, int) or not 0 <= v <= 255:
            raise ValueError(f"MAVLink {name} must be an integer 0..255, got {v!r}")
    mav = mavlink2.MAVLink(None, src_system, src_component)
    mav.robust_parsing = True
    key = signing_key_bytes(signing_key)
    if key is not None:
        import time
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = int(link_id) & 0xFF
        now = time.time() if unix_time is None else unix_time
        mav.signing.timestamp = int(max(now - SIGNING_EPOCH, 0) * 100_000)
        if allow_unsigned:
            mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
    return mav


def pack(mav, msg) -> bytes:
    """Encode one message with ``mav``'s ids, sequence and signing, and advance the sequence."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return bytes(buf)


def reset_parser(mav) -> None:
    """Forget a half-received frame (a new peer connected)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

"""Thin byte adapters for MAVLink links: UDP (udpin / udpout), TCP client, serial.

Each link is non-blocking, exposes ``fileno()`` for ``select``, ``receive(max_items) ->
list[bytes]`` (at most ``max_items`` datagrams, or stream chunks for TCP/serial: ``datagram``
says which, for the codec; the rest waits in the socket for the next call) and
``send(data)``. No parsing here (that is ``companion.codecs.mavlink_codec``).

URLs as pymavlink's (``companion.config.parse_mavlink_url``):
- ``udpin:HOST:PORT`` binds HOST:PORT and answers every peer heard in the last
  ``peer_timeout_s`` (PX4-style "answer to the source address": a stock MAVSDK planner with
  ``udpout://HOST:PORT`` works unchanged);
- ``udpout:HOST:PORT`` sends to HOST:PORT from an ephemeral port and reads the replies
  (a MAVSDK planner listening with ``udpin://0.0.0.0:PORT``, as it listens for PX4 SITL);
- ``tcp:HOST:PORT`` connects (reconnecting every ``reconnect_s``);
- ``/dev/...`` (or ``serial:/dev/...``) opens a serial port at ``baud`` with termios.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
import time

from companion.config import parse_mavlink_url

__all__ = ["Link", "SerialLink", "TcpLink", "UdpLink", "open_link"]

_MAX_DATAGRAM = 65535
_RECEIVE_BUFFER_BYTES = 1024 * 1024


class Link:
    """Common interface; see the module docstring."""

    name = "link"
    datagram = True
    url = ""

    def fileno(self) -> int:  # pragma: no cover - interface
        raise NotImplementedError

    def receive(self, max_items: int = 256) -> list[bytes]:  # pragma: no cover - interface
        raise NotImplementedError

    def send(self, data: bytes) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        return True

    def close(self) -> None:  # pragma: no cover - interface
        pass


class UdpLink(Link):
    def __init__(
        self, mode: str, host: str, port: int, *, name: str = "udp", peer_timeout_s: float = 10.0
    ) -> None:
        if mode not in ("udpin", "udpout"):
            raise ValueError(f"mode must be udpin or udpout, got {mode!r}")
        self.name = name
        self.mode = mode
        self.url = f"{mode}:{host}:{port}"
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if mode == "udpin":
                self._sock.bind((host, int(port)))
                self._peers: dict[tuple, float] = {}
            else:
                self._sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
                self._peers = {}
            self._sock.setblocking(False)
            # Room for bursts (a parameter download, the loop busy with a flood, a stalled
            # CPU): held in the socket rather than dropped by the kernel. The kernel caps it
            # at net.core.rmem_max (often 208 KB, the default, which then stays).
            with contextlib.suppress(OSError):
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RECEIVE_BUFFER_BYTES)
        except OSError:
            self._sock.close()
            raise
        self._remote = (host, int(port)) if mode == "udpout" else None
        self.peer_timeout_s = float(peer_timeout_s)
        self.sent = 0
        self.received = 0
        self.send_errors = 0

    @property
    def local_address(self) -> tuple:
        return self._sock.getsockname()

    @property
    def connected(self) -> bool:
        return self._remote is not None or bool(self._peers)

    def fileno(self) -> int:
        return self._sock.fileno()

    def receive(self, max_items: int = 256) -> list[bytes]:
        out = []
        now = time.monotonic()
        while len(out) < max_items:
            try:
                data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable surfaced as ECONNREFUSED
                break
            if self.mode == "udpin":
                self._peers[addr] = now
            out.append(data)
        self.received += len(out)
        return out

    def _targets(self) -> list[tuple]:
        if self._remote is not None:
            return [self._remote]
        now = time.monotonic()
        stale = [a for a, t in self._peers.items() if now - t > self.peer_timeout_s]
        for a in stale:
            del self._peers[a]
        return list(self._peers)

    def send(self, data: bytes) -> bool:
        ok = False
        for addr in self._targets():
            try:
                self._sock.sendto(data, addr)
                ok = True
            except (BlockingIOError, InterruptedError):
                self.send_errors += 1
            except OSError:
                self.send_errors += 1
        if ok:
            self.sent += 1
        return ok

    def close(self) -> None:
        self._sock.close()


class TcpLink(Link):
    datagram = False

    def __init__(self, host: str, port: int, *, name: str = "tcp", reconnect_s: float = 1.0):
        self.name = name
        self.url = f"tcp:{host}:{port}"
        self._addr = (host, int(port))
        self.reconnect_s = float(reconnect_s)
        self._sock: socket.socket | None = None
        self._next_try = 0.0
        self._dummy = socket.socketpair()  # a quiet fd for select while disconnected
        self.sent = self.received = self.send_errors = 0
        self._connect()

    def _connect(self) -> None:
        now = time.monotonic()
        if self._sock is not None or now < self._next_try:
            return
        self._next_try = now + self.reconnect_s
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.settimeout(0.2)
        try:
            s.connect(self._addr)
        except OSError:
            s.close()
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = s

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def fileno(self) -> int:
        self._connect()
        return self._sock.fileno() if self._sock is not None else self._dummy[0].fileno()

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None

    def receive(self, max_items: int = 256) -> list[bytes]:
        self._connect()
        if self._sock is None:
            return []
        out = []
        while len(out) < max_items:
            try:
                data = self._sock.recv(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop()
                break
            if not data:
                self._drop()
                break
            out.append(data)
        self.received += len(out)
        return out

    def send(self, data: bytes) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendall(data)
        except OSError:
            self.send_errors += 1
            self._drop()
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self._drop()
        for s in self._dummy:
            s.close()


class SerialLink(Link):
    datagram = False

    def __init__(self, device: str, baud: int, *, name: str = "serial") -> None:
        import termios
        import tty

        self.name = name
        self.url = device
        self._fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._fd)
            attrs = termios.tcgetattr(self._fd)
            speed = getattr(termios, f"B{int(baud)}", None)
            if speed is None:
                raise ValueError(f"baud {baud} is not supported by this system's termios")
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        except Exception:
            os.close(self._fd)
            raise
        self.sent = self.received = self.send_errors = 0

    def fileno(self) -> int:
        return self._fd

    def receive(self, max_items: int = 256) -> list[bytes]:
        out = []
        while len(out) < max_items:
            try:
                data = os.read(self._fd, 4096)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EINTR):
                    break
                raise
            if not data:
                break
            out.append(data)
        self.received += len(out)
        return out

    def send(self, data: bytes) -> bool:
        try:
            os.write(self._fd, data)
        except OSError:
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self._fd)


def open_link(url: str, *, name: str, baud: int = 921600) -> Link:
    """Open the link for a pymavlink-style URL (see the module docstring)."""
    u = url.strip()
    if u.startswith("serial:"):
        u = u[len("serial:") :]
    kind, host, port = parse_mavlink_url(u)
    if kind in ("udpin", "udpout"):
        return UdpLink(kind, host, port, name=name)
    if kind == "tcp":
        return TcpLink(host, port, name=name)
    if kind == "serial":
        return SerialLink(host, baud, name=name)
    raise ValueError(f"{url!r}: link kind {kind!r} is not supported by the daemon")

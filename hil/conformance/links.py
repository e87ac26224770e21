"""Raw frame links for the kit: bytes in and out exactly as given, with arrival times.

The nodes' links (`hil.link`) refuse to send what is not one well-framed frame and hide
what the stream reader skipped; the kit must send truncated frames, garbage and squatting
connections, and see every byte the target sends. So it keeps its own: a TCP client or server
(one data connection at a time, replaced by a new one) and a zenoh session with the same keys
and QoS as `hil.link.zenoh_link`.
"""

from __future__ import annotations

import abc
import json
import select
import socket
import threading
import time
from collections import deque
from typing import NamedTuple

from hil.core.errors import ConfigError, FrameError
from hil.link import DEFAULT_PREFIX, parse_host_port
from hil.protocol import wire


class KitError(Exception):
    """Something that keeps the kit from testing at all (no target, bad options)."""


class Arrival(NamedTuple):
    wall_ns: int   # time.time_ns() when read: what the kit's own stamps compare with
    mono_ns: int
    data: bytes
    conn: int      # which connection (1, 2, ...) it came on


def _now() -> tuple[int, int]:
    return time.time_ns(), time.monotonic_ns()


class RawLink(abc.ABC):
    """What both back-ends offer the kit."""

    transport = "?"
    is_server = False

    def __init__(self) -> None:
        self.conn = 0                      # the current connection's number (0: none)
        self.opened: list[tuple[int, int]] = []  # (mono_ns, conn)
        self.closed: list[tuple[int, int, str]] = []  # (mono_ns, conn, why)
        self.garbage_runs = 0
        self.garbage_bytes = 0

    @property
    @abc.abstractmethod
    def connected(self) -> bool: ...

    @abc.abstractmethod
    def send(self, data: bytes) -> bool: ...

    @abc.abstractmethod
    def poll(self, timeout_s: float) -> list[Arrival]: ...

    @abc.abstractmethod
    def drop(self, why: str) -> None:
        """End the current connection (a TCP client then reconnects on `reconnect`)."""

    def reconnect(self, timeout_s: float) -> bool:
        return self.connected

    @abc.abstractmethod
    def close(self) -> None: ...


class TcpRaw(RawLink):
    """A TCP client (`connect`) or server (`listen`) with one data connection."""

    transport = "tcp"

    def __init__(self, *, listen: str | None = None, connect: str | None = None) -> None:
        super().__init__()
        if bool(listen) == bool(connect):
            raise ConfigError("give --listen or --connect")
        self.endpoint = listen or connect or ""
        self.addr = parse_host_port(self.endpoint, what="tcp endpoint")
        self.is_server = bool(listen)
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._in_garbage = False
        self._listener: socket.socket | None = None
        if self.is_server:
            try:
                self._listener = socket.create_server(self.addr, reuse_port=False)
            except OSError as e:
                raise KitError(f"cannot listen on {self.endpoint}: {e}") from None
            self._listener.setblocking(False)

    @property
    def local_endpoint(self) -> str:
        s = self._listener or self._sock
        if s is None:
            return ""
        host, port = s.getsockname()[:2]
        return f"{host}:{port}"

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def _adopt(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock
        self._buf.clear()
        self._in_garbage = False
        self.conn += 1
        self.opened.append((time.monotonic_ns(), self.conn))

    def reconnect(self, timeout_s: float) -> bool:
        """Client: connect (again), retrying until `timeout_s`; server: wait for the target."""
        deadline = time.monotonic() + timeout_s
        while not self.connected and time.monotonic() < deadline:
            if self.is_server:
                self.poll(min(0.05, max(0.0, deadline - time.monotonic())))
                continue
            try:
                sock = socket.create_connection(self.addr, timeout=max(
                    0.05, min(1.0, deadline - time.monotonic())))
            except OSError:
                time.sleep(0.05)
                continue
            self._adopt(sock)
        return self.connected

    def drop(self, why: str) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self.closed.append((time.monotonic_ns(), self.conn, why))

    def send(self, data: bytes) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.setblocking(True)
            self._sock.settimeout(1.0)
            self._sock.sendall(data)
            self._sock.setblocking(False)
            return True
        except OSError as e:
            self.drop(f"send failed: {e}")
            return False

    def poll(self, timeout_s: float) -> list[Arrival]:
        socks = [s for s in (self._sock, self._listener) if s is not None]
        if not socks:
            time.sleep(timeout_s)
            return []
        ready, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        out: list[Arrival] = []
        if self._listener is not None and self._listener in ready:
            try:
                sock, _ = self._listener.accept()
            except OSError:
                sock = None
            if sock is not None:  # the newest connection replaces the old one
                self.drop("replaced by a new connection from the target")
                self._adopt(sock)
                return out
        if self._sock is not None and self._sock in ready:
            while self._sock is not None:
                try:
                    chunk = self._sock.recv(65536)
                except BlockingIOError:
                    break
                except OSError as e:
                    self.drop(f"receive failed: {e}")
                    break
                if not chunk:
                    self._cut(out)
                    self.drop("closed by the target")
                    break
                self._buf += chunk
                if len(chunk) < 65536:
                    break
            self._cut(out)
        return out

    def _cut(self, out: list[Arrival]) -> None:
        wall, mono = _now()
        buf = self._buf
        while len(buf) >= wire.PREFIX_SIZE:
            try:
                n = wire.frame_length(buf[:wire.PREFIX_SIZE])
            except FrameError:
                j = buf.find(wire.MAGIC, 1)
                j = j if j > 0 else len(buf)
                self.garbage_bytes += j
                if not self._in_garbage:
                    self._in_garbage = True
                    self.garbage_runs += 1
                del buf[:j]
                continue
            if len(buf) < n:
                break
            self._in_garbage = False
            out.append(Arrival(wall, mono, bytes(buf[:n]), self.conn))
            del buf[:n]

    def close(self) -> None:
        self.drop("closed by the kit")
        if self._listener is not None:
            self._listener.close()
            self._listener = None


class Squatter:
    """A keyless TCP client that holds a connection to a target server, sends `says` (None:
    nothing) on each connection, reconnects every `every_s`, and counts what it is sent."""

    def __init__(self, addr: tuple[str, int], says: bytes | None, every_s: float) -> None:
        self.addr, self.says, self.every_s = addr, says, every_s
        self.sock: socket.socket | None = None
        self.since = 0.0
        self.received = 0
        self.connections = 0

    def service(self) -> None:
        now = time.monotonic()
        if self.sock is not None:
            try:
                while True:
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        self._close()
                        break
                    self.received += len(chunk)
            except BlockingIOError:
                pass
            except OSError:
                self._close()
        if self.sock is not None and now - self.since > self.every_s:
            self._close()
        if self.sock is None:
            try:
                self.sock = socket.create_connection(self.addr, timeout=0.5)
            except OSError:
                return
            self.connections += 1
            self.since = now
            if self.says:
                try:
                    self.sock.sendall(self.says)
                except OSError:
                    self._close()
                    return
            self.sock.setblocking(False)

    def _close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class ZenohRaw(RawLink):
    """A zenoh session playing `role` ("plant" or "controller") on `prefix`: it publishes
    the frames of its role and receives the other's, raw, with arrival times."""

    transport = "zenoh"

    def __init__(self, role: str, *, listen: str | None = None, connect: str | None = None,
                 prefix: str = DEFAULT_PREFIX, mode: str = "peer") -> None:
        super().__init__()
        import zenoh

        self._zenoh = zenoh
        self.role, self.prefix, self.mode = role, prefix, mode
        self.listen = [listen] if listen else []
        self.connect = [connect] if connect else []
        self.endpoint = listen or connect or ""
        if not self.listen and not self.connect:
            raise ConfigError("give --listen or --connect")
        out_key, in_key = ("state", "command") if role == "plant" else ("command", "state")
        self.out_key, self.in_key = f"{prefix}/{out_key}", f"{prefix}/{in_key}"
        self._q: deque[Arrival] = deque()
        self._cond = threading.Condition()
        self._session = None
        self._open()

    def _open(self) -> None:
        zenoh = self._zenoh
        # a "connection" is one session of the kit's: what arrives is counted to the session
        # it arrived on (zenoh's matching events on either side race with the first samples)
        self.conn += 1
        self.opened.append((time.monotonic_ns(), self.conn))
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.connect:
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}))
        try:
            self._session = zenoh.open(conf)
            self._pub = self._session.declare_publisher(
                self.out_key, congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME, express=True,
                reliability=zenoh.Reliability.RELIABLE)
            self._sub = self._session.declare_subscriber(self.in_key, self._deliver)
        except Exception as e:  # zenoh's own error type
            self.close()
            raise KitError(f"zenoh session could not open (listen={self.listen}, connect="
                           f"{self.connect}): {e}") from None

    def _deliver(self, sample: object) -> None:
        data = sample.payload.to_bytes()  # type: ignore[attr-defined]
        wall, mono = _now()
        with self._cond:
            self._q.append(Arrival(wall, mono, data, self.conn))
            self._cond.notify()

    @property
    def connected(self) -> bool:
        """A subscriber of our key (the target) is there."""
        if self._session is None:
            return False
        try:
            status = self._pub.matching_status
            return bool(getattr(status, "matching", status))
        except Exception:
            return False

    def reconnect(self, timeout_s: float) -> bool:
        if self._session is None:
            self._open()
        deadline = time.monotonic() + timeout_s
        while not self.connected and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.connected

    def send(self, data: bytes) -> bool:
        if self._session is None:
            return False
        try:
            self._pub.put(data)
            return True
        except Exception:
            return False

    def poll(self, timeout_s: float) -> list[Arrival]:
        with self._cond:
            if not self._q and timeout_s > 0:
                self._cond.wait(timeout_s)
            out = list(self._q)
            self._q.clear()
        return out

    def drop(self, why: str) -> None:
        """Close the session (the target sees its peer go); `reconnect` opens a new one."""
        if self._session is not None:
            self.close()
            self.closed.append((time.monotonic_ns(), self.conn, why))

    def close(self) -> None:
        session, self._session = self._session, None
        if session is None:
            return
        for name in ("_sub", "_pub"):
            entity = getattr(self, name, None)
            try:
                if entity is not None:
                    entity.undeclare()
            except Exception:
                pass
        try:
            session.close()
        except Exception:
            pass

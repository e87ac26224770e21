"""Raw TCP transport: one `send` per frame, frames cut back out of the byte stream.

The plant listens and the controller connects (by default; either role can take either side,
e.g. for a target that can only be a TCP client). No threads: every call services the sockets
with one `poll`, in the caller's thread, so a frame reaches the caller with no thread hand-off
(the round trip stays close to a bare blocking ping-pong, bench/bench_transport.py).

- Framing: the stream is cut into frames by their header (magic and length field,
  `hil.protocol.wire.frame_length`), whatever the read boundaries. Bytes that do not start a frame
  are skipped up to the next magic and counted once per garbage run in `rejected`.
- Server: one client at a time. With admission (`Link.set_admission`, what the nodes use), a
  new connection holds no slot: it is a candidate that is read but sent nothing, and none of
  its frames reach the caller, until one passes the admission test (it decodes and carries a
  valid tag for the session key). It then takes the slot if the slot is free or its client
  has not been vouched for (`Link.vouch`: the node found a frame of it valid and applied it)
  for `idle_s`; a proven candidate waits for that (it replaces a half-open connection as soon
  as that goes idle). At most `max_candidates` wait; a new one pushes out the oldest, and one
  that proves nothing within `admit_timeout_s` is closed (`refused`). So clients that connect
  and reconnect without the key never keep a keyed client out. Without admission the first
  client holds the slot, a second one is refused, and one idle for `idle_s` is replaced by
  the next to connect.
- Client: a non-blocking connect; on failure or loss it retries with exponential backoff
  (`backoff_initial_s` doubling up to `backoff_max_s`), counted in `reconnects`.
- TCP_NODELAY on both ends. `send` never waits: when the socket buffer is full, the unsent
  rest of the frame is kept and goes out before anything else (a frame is never cut), new
  frames are dropped meanwhile (counted), and a peer that has not taken that rest within
  `send_timeout_s` (it stopped reading) is dropped.
- `send_many` writes a train of frames with one system call, as a real link carries them
  back to back (netem releases the frames due at once this way).
- `wait_fd` is the link's epoll descriptor: a relay waits on two links at once with it.
- While a client is connected the listener is looked at every `accept_interval_s` only, and
  refusals are logged at the 1st, 2nd, 4th, ... time: a flood of connections costs the loop a
  bounded share, not an accept, a close and a log line each.
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import time
from collections import deque
from collections.abc import Sequence
from typing import Any, ClassVar

from hil.core.errors import ConfigError, FrameError, TransportError
from hil.link.base import Link, parse_host_port
from hil.protocol import wire

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "127.0.0.1:7600"
_READ_SIZE = 65536
_POLL_IN = select.EPOLLIN | select.EPOLLPRI
_POLL_OUT = select.EPOLLOUT
_POLL_BAD = select.EPOLLERR | select.EPOLLHUP


def _resolve(endpoint: str, *, passive: bool) -> tuple[int, tuple]:
    host, port = parse_host_port(endpoint, what="tcp endpoint")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE if passive else 0)
    except socket.gaierror as e:
        raise ConfigError(f"tcp endpoint {endpoint!r}: cannot resolve {host!r} ({e})") from None
    family, _, _, _, addr = infos[0]
    return family, addr


def _tune(sock: socket.socket) -> None:
    sock.setblocking(False)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class TcpLink(Link):
    """A frame link over one TCP connection.

    Parameters
    ----------
    role : {"plant", "controller"}
    listen : str, optional
        ``HOST:PORT`` to listen on (port 0: any free port, see `local_endpoint`).
    connect : str, optional
        ``HOST:PORT`` to connect to. Give at most one of `listen` / `connect`; with neither,
        the plant listens on and the controller connects to 127.0.0.1:7600.
    backoff_initial_s, backoff_max_s : float
        Client reconnection backoff (default 0.05 s doubling to 2 s).
    connect_timeout_s : float
        Give up a connection attempt after this long (default 1 s).
    send_timeout_s : float
        Longest the peer may leave a frame's rest unsent (its receive window full) before the
        connection is dropped (default 0.05 s). `send` itself never waits.
    idle_s : float
        Server: a client the caller has not vouched for (`Link.vouch`) for this long only
        holds the slot, and the next client to connect replaces it (default 1 s).
    accept_interval_s : float
        Server, while a client is connected: how often pending connections are looked at
        (default 0.1 s).
    max_pending : int
        Received frames kept for the caller; beyond it the oldest are discarded (default
        65536).
    max_candidates, admit_timeout_s : int, float
        Server with admission: connections waiting to prove themselves (default 4), and how
        long one may take (default 2 s).
    """

    name: ClassVar[str] = "tcp"
    stream: ClassVar[bool] = True
    default_port: ClassVar[int | None] = 7600

    def __init__(self, role: str, *, listen: str | None = None, connect: str | None = None,
                 backoff_initial_s: float = 0.05, backoff_max_s: float = 2.0,
                 connect_timeout_s: float = 1.0, send_timeout_s: float = 0.05,
                 max_pending: int = 65536, idle_s: float = 1.0,
                 accept_interval_s: float = 0.1, max_candidates: int = 4,
                 admit_timeout_s: float = 2.0, newest_only: bool = False, **options: Any):
        if options:
            raise ConfigError(f"tcp link: unknown option(s) {sorted(options)}")
        super().__init__(role, newest_only=newest_only)
        for name, value in (("listen", listen), ("connect", connect)):
            if isinstance(value, list | tuple):
                if len(value) != 1:
                    raise ConfigError(f"tcp link takes one {name} endpoint, got {value!r}")
        listen = listen[0] if isinstance(listen, list | tuple) else listen
        connect = connect[0] if isinstance(connect, list | tuple) else connect
        if listen and connect:
            raise ConfigError("tcp link: give listen or connect, not both "
                              f"(listen={listen!r}, connect={connect!r})")
        if not listen and not connect:
            if role == "plant":
                listen = DEFAULT_ENDPOINT
            else:
                connect = DEFAULT_ENDPOINT
        if not 0 < backoff_initial_s <= backoff_max_s:
            raise ConfigError(f"tcp link: need 0 < backoff_initial_s ({backoff_initial_s}) <= "
                              f"backoff_max_s ({backoff_max_s})")
        if connect_timeout_s <= 0 or send_timeout_s <= 0 or idle_s <= 0:
            raise ConfigError("tcp link: connect_timeout_s, send_timeout_s and idle_s must be "
                              "> 0")
        self._idle_s = idle_s
        self._vouched = 0.0  # monotonic time of the last `vouch` (or of the connection)
        if max_candidates < 1 or admit_timeout_s <= 0:
            raise ConfigError("tcp link: max_candidates must be >= 1 and admit_timeout_s > 0")
        self._max_candidates = max_candidates
        self._admit_timeout = admit_timeout_s
        self._admit: Any = None  # Link.set_admission's test; None: first come holds the slot
        self._candidates: list[_Candidate] = []
        if accept_interval_s <= 0:
            raise ConfigError(f"tcp link: accept_interval_s={accept_interval_s} must be > 0")
        self._accept_interval = accept_interval_s
        self._next_accept = 0.0
        self._out = b""  # the unsent rest of a frame: it goes before anything else
        self._out_since = 0.0
        self._backoff_initial = backoff_initial_s
        self._backoff_max = backoff_max_s
        self._backoff = backoff_initial_s
        self._connect_timeout = connect_timeout_s
        self._send_timeout = send_timeout_s
        if max_pending < 1:
            raise ConfigError(f"tcp link: max_pending={max_pending} must be >= 1")
        self._max_pending = max_pending

        self._sock: socket.socket | None = None  # the data connection
        self._pending: socket.socket | None = None  # client: connect in progress
        self._pending_deadline = 0.0
        self._next_attempt = 0.0
        self._ever_connected = False
        self._buf = bytearray()
        self._pos = 0
        self._ready: deque[bytes] = deque()
        self._in_garbage = False
        self.rejected_bytes = 0
        self._poll = select.epoll()
        self._polled: dict[int, socket.socket] = {}

        self._listener: socket.socket | None = None
        self.endpoint = listen or connect
        if listen:
            family, addr = _resolve(listen, passive=True)
            sock = socket.socket(family, socket.SOCK_STREAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(addr)
                sock.listen(4)
            except OSError as e:
                sock.close()
                raise TransportError(f"tcp link cannot listen on {listen}: {e}") from e
            sock.setblocking(False)
            self._listener = sock
            self._watch(sock, _POLL_IN)
        else:
            self._family, self._addr = _resolve(connect, passive=False)
            self._start_connect()

    # --- public ---------------------------------------------------------------------------

    @property
    def is_server(self) -> bool:
        return self._listener is not None

    @property
    def local_endpoint(self) -> str:
        """``HOST:PORT`` this end is bound to (the real port when listening on port 0)."""
        sock = self._listener or self._sock or self._pending
        if sock is None:
            return ""
        host, port = sock.getsockname()[:2]
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def vouch(self) -> None:
        self._vouched = time.monotonic()

    def set_admission(self, key: bytes | None) -> None:
        decoder = wire.Decoder(key)
        self._admit = lambda frame: decoder.try_decode(frame) is not None

    def drop_peer(self, reason: str) -> None:
        if self._sock is not None:
            self._lost(reason)

    def wait_fd(self) -> int | None:
        return self._poll.fileno()

    def send(self, frame: bytes) -> bool:
        self._check_outgoing(frame)
        return self._write(frame, 1) == 1

    def send_many(self, frames: Sequence[bytes]) -> int:
        for frame in frames:
            self._check_outgoing(frame)
        if len(frames) == 1:
            return self._write(frames[0], 1)
        return self._write(b"".join(frames), len(frames))

    def _write(self, data: bytes, n_frames: int) -> int:
        """Write `n_frames` whole frames in `data` at once; how many went (all or none)."""
        if self._sock is None:
            self._service(0.0)
            if self._sock is None:
                self.counters.dropped += n_frames
                return 0
        if self._out and not self._flush():
            self.counters.dropped += n_frames  # the peer is behind: these wait for nobody
            return 0
        try:
            n = self._sock.send(data)
        except BlockingIOError:
            n = 0
        except OSError as e:
            self._lost(f"send failed: {e}")
            self.counters.dropped += n_frames
            return 0
        if n < len(data):
            self._out, self._out_since = data[n:], time.monotonic()
        self.counters.sent += n_frames
        return n_frames

    def _flush(self) -> bool:
        """Send the held rest of a frame; True when it has all gone."""
        try:
            n = self._sock.send(self._out)
        except BlockingIOError:
            n = 0
        except OSError as e:
            self._lost(f"send failed: {e}")
            return False
        self._out = self._out[n:]
        if self._out and time.monotonic() - self._out_since > self._send_timeout:
            self._lost(f"peer stopped reading (a frame unsent for > {self._send_timeout} s)")
            return False
        return not self._out

    # --- receive --------------------------------------------------------------------------

    def _recv(self, timeout_s: float | None) -> bytes | None:
        ready = self._ready
        if ready:
            return ready.popleft()
        if timeout_s == 0:  # the loop's poll: one service pass, no clock reads
            self._service(0.0)
            return ready.popleft() if ready else None
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            self._service(wait)
            if ready:
                return ready.popleft()
            if self._closed or (deadline is not None and time.monotonic() >= deadline):
                return None

    def recv_latest(self) -> bytes | None:
        # One poll per call (the base class would poll again to learn the queue is empty).
        self._check_open()
        self._service(0.0)
        ready = self._ready
        if not ready:
            return None
        self.counters.discarded += len(ready) - 1
        newest = ready[-1]
        ready.clear()
        return newest

    def _cut_frames(self) -> None:
        """Move every complete frame out of the stream buffer into `_ready`, skip garbage."""
        buf = self._buf
        while True:
            p = self._pos
            avail = len(buf) - p
            if avail < wire.PREFIX_SIZE:
                break
            try:
                n = wire.frame_length(buf[p:p + wire.PREFIX_SIZE])
            except FrameError:
                self._skip_garbage()
                continue
            if avail < n:
                break
            self._pos = p + n
            self._deliver(bytes(buf[p:p + n]))
        if self._pos:
            del buf[:self._pos]
            self._pos = 0

    @staticmethod
    def _is_one_frame(data: bytes) -> bool:
        try:
            return wire.frame_length(data) == len(data)
        except FrameError:
            return False

    def _deliver(self, frame: bytes) -> None:
        self._in_garbage = False
        self.counters.received += 1
        if len(self._ready) >= self._max_pending:  # the caller stopped reading: keep the newest
            self._ready.popleft()
            self.counters.discarded += 1
        self._ready.append(frame)

    def _skip_garbage(self) -> None:
        buf, p = self._buf, self._pos
        j = buf.find(wire.MAGIC, p + 1)
        if j < 0:  # keep a trailing first magic byte: the next read may complete it
            j = len(buf) - 1 if buf[-1:] == wire.MAGIC[:1] else len(buf)
        self.rejected_bytes += j - p
        if not self._in_garbage:
            self._in_garbage = True
            self.counters.rejected += 1
        self._pos = j

    # --- socket servicing -------------------------------------------------------------------

    def _watch(self, sock: socket.socket, events: int) -> None:
        self._poll.register(sock.fileno(), events)
        self._polled[sock.fileno()] = sock

    def _unwatch(self, sock: socket.socket) -> None:
        fd = sock.fileno()
        if fd >= 0 and fd in self._polled:
            self._poll.unregister(fd)
            del self._polled[fd]

    def _service(self, wait_s: float | None) -> None:
        """Wait up to `wait_s` (None: forever) for socket events, then handle all of them."""
        if self._listener is not None and self._sock is not None:
            now = time.monotonic()
            if now >= self._next_accept:  # the listener is not polled while a client is here
                self._next_accept = now + self._accept_interval
                self._accept()
        if self._listener is None and self._sock is None and self._pending is None:
            now = time.monotonic()
            if now >= self._next_attempt:
                self._start_connect()
            if self._pending is None:  # attempt failed at once: sleep out the backoff
                pause = self._next_attempt - time.monotonic()
                if wait_s is not None:
                    pause = min(pause, wait_s)
                if pause > 0:
                    time.sleep(pause)
                return
        if self._pending is not None:
            left = self._pending_deadline - time.monotonic()
            wait_s = left if wait_s is None else min(wait_s, left)
        # epoll's timeout is in seconds, but the kernel rounds it up to whole milliseconds
        # as poll did: 0 polls, None waits forever
        timeout = -1 if wait_s is None else max(0.0, wait_s)
        try:
            events = self._poll.poll(timeout)
        except InterruptedError:
            return
        for fd, ev in events:
            sock = self._polled.get(fd)
            if sock is self._sock and sock is not None:
                self._read(ev)
            elif sock is None:
                continue
            elif sock is self._listener:
                self._accept()
            elif sock is self._pending:
                self._finish_connect(ev)
            else:
                cand = next((c for c in self._candidates if c.sock is sock), None)
                if cand is not None:
                    self._read_candidate(cand)
        if self._candidates:
            self._admit_candidates()
        if self._pending is not None and time.monotonic() >= self._pending_deadline:
            self._connect_failed(f"timed out after {self._connect_timeout} s")

    def _read(self, ev: int) -> None:
        sock = self._sock
        lost = ""
        while True:
            try:
                data = sock.recv(_READ_SIZE)
            except BlockingIOError:
                break
            except OSError as e:
                lost = f"receive failed: {e}"
                break
            if not data:
                lost = "peer closed the connection"
                break
            if not self._buf and self._is_one_frame(data):
                self._deliver(data)  # the usual case: one read, one whole frame, no copy
            else:
                self._buf += data
            if len(data) < _READ_SIZE:
                break
        if self._buf:
            self._cut_frames()  # before a loss too: complete frames that arrived are good
        if lost:
            self._lost(lost)

    # --- admission (server) -----------------------------------------------------------------

    def _read_candidate(self, cand: _Candidate) -> None:
        """Read what a candidate sent; remember the newest frame that passes the test."""
        gone = False
        while True:
            try:
                data = cand.sock.recv(_READ_SIZE)
            except BlockingIOError:
                break
            except OSError:
                gone = True
                break
            if not data:
                gone = True
                break
            cand.buf += data
            if len(cand.buf) > 4 * wire.MAX_FRAME_SIZE + _READ_SIZE:
                del cand.buf[:-4 * wire.MAX_FRAME_SIZE]  # a flood: keep the tail only
            if len(data) < _READ_SIZE:
                break
        for frame in _cut(cand.buf):
            if self._admit(frame):
                cand.proof = frame
            else:
                self.counters.unadmitted += 1
        if gone:
            self._drop_candidate(cand, refused=cand.proof is None)

    def _admit_candidates(self) -> None:
        now = time.monotonic()
        for cand in list(self._candidates):
            if cand.proof is None and now - cand.since > self._admit_timeout:
                self._drop_candidate(cand, refused=True)
        proven = [c for c in self._candidates if c.proof is not None]
        if not proven:
            return
        idle = now - self._vouched
        if self._sock is not None and idle <= self._idle_s:
            return  # the client in the slot is working: the proven candidate waits
        cand = proven[-1]  # the newest proof
        self._candidates.remove(cand)
        self._unwatch(cand.sock)
        if self._sock is not None:
            self._lost(f"replaced by {cand.peer}, which proved the key: nothing valid from "
                       f"the client for {idle:.1f} s")
            log.warning("tcp %s link: a client that proved the key replaced one idle for "
                        "%.1f s", self.role, idle)
        self._adopt(cand.sock, cand.peer)
        self._buf += cand.buf
        self._deliver(cand.proof)
        if self._buf:
            self._cut_frames()

    def _drop_candidate(self, cand: _Candidate, *, refused: bool) -> None:
        if cand in self._candidates:
            self._candidates.remove(cand)
        self._unwatch(cand.sock)
        cand.sock.close()
        if refused:
            self._count_refused(cand.peer, "it proved nothing")

    def _count_refused(self, peer: Any, why: str) -> None:
        self.counters.refused += 1
        n = self.counters.refused
        if n & (n - 1) == 0:  # the 1st, 2nd, 4th, ...: counted, not a log line each
            log.warning("tcp %s link: refused %s, %s (%d refused so far)", self.role, peer,
                        why, n)

    def _adopt(self, sock: socket.socket, peer: Any) -> None:
        _tune(sock)
        if self._listener is not None:
            self._unwatch(self._listener)
            self._next_accept = time.monotonic() + self._accept_interval
        self._sock = sock
        self._buf.clear()
        self._pos = 0
        self._in_garbage = False
        self._watch(sock, _POLL_IN)
        if self._ever_connected:
            self.counters.reconnects += 1
        self._ever_connected = True
        self.peers += 1
        self._vouched = time.monotonic()
        self._backoff = self._backoff_initial
        log.info("tcp %s link connected to %s", self.role, peer)

    def _accept(self) -> None:
        for _ in range(64):  # bounded: a flood waits in the kernel's backlog, not in the loop
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. EMFILE: keep serving the current client
                log.warning("tcp %s link: accept failed: %s", self.role, e)
                return
            if self._admit is not None:  # a candidate until it proves itself
                _tune(sock)
                if len(self._candidates) >= self._max_candidates:
                    oldest = self._candidates[0]
                    self._drop_candidate(oldest, refused=oldest.proof is None)
                self._candidates.append(_Candidate(sock, peer, time.monotonic()))
                self._watch(sock, _POLL_IN)
                continue
            idle = time.monotonic() - self._vouched
            if self._sock is not None and idle > self._idle_s:
                self._lost(f"replaced by {peer}: nothing valid from the client for "
                           f"{idle:.1f} s")
                log.warning("tcp %s link: a new client replaced one idle for %.1f s",
                            self.role, idle)
            if self._sock is None:
                self._adopt(sock, peer)
            else:
                sock.close()
                self._count_refused(peer, "a client is already connected")

    def _start_connect(self) -> None:
        sock = socket.socket(self._family, socket.SOCK_STREAM)
        _tune(sock)
        err = sock.connect_ex(self._addr)
        if err in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EAGAIN):
            self._pending = sock
            self._pending_deadline = time.monotonic() + self._connect_timeout
            self._watch(sock, _POLL_OUT)
        else:
            sock.close()
            self._schedule_retry(f"connect to {self.endpoint} failed: {errno.errorcode.get(err)}")

    def _finish_connect(self, ev: int) -> None:
        sock = self._pending
        err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err == 0 and not ev & _POLL_BAD:
            self._unwatch(sock)
            self._pending = None
            self._adopt(sock, self.endpoint)
        else:
            self._connect_failed(errno.errorcode.get(err, str(err)))

    def _connect_failed(self, why: str) -> None:
        sock, self._pending = self._pending, None
        self._unwatch(sock)
        sock.close()
        self._schedule_retry(f"connect to {self.endpoint} failed: {why}")

    def _schedule_retry(self, why: str) -> None:
        log.debug("tcp %s link: %s; retry in %.3f s", self.role, why, self._backoff)
        self._next_attempt = time.monotonic() + self._backoff
        self._backoff = min(2 * self._backoff, self._backoff_max)

    def _lost(self, why: str) -> None:
        sock, self._sock = self._sock, None
        if sock is None:
            return
        log.info("tcp %s link: %s", self.role, why)
        self._unwatch(sock)
        sock.close()
        # Frames that arrived complete before the loss stay in `_ready`; a partial one is lost.
        self._out = b""
        self._buf.clear()
        self._pos = 0
        if self._listener is None:
            self._next_attempt = time.monotonic() + self._backoff
        else:
            self._watch(self._listener, _POLL_IN)  # the slot is free: accept at once

    def _close(self) -> None:
        for cand in list(self._candidates):
            self._drop_candidate(cand, refused=False)
        for sock in (self._sock, self._pending, self._listener):
            if sock is not None:
                self._unwatch(sock)
                sock.close()
        self._sock = self._pending = self._listener = None
        self._poll.close()


class _Candidate:
    """A connection that has not proved itself yet (server with admission)."""

    __slots__ = ("sock", "peer", "since", "buf", "proof")

    def __init__(self, sock: socket.socket, peer: Any, since: float) -> None:
        self.sock, self.peer, self.since = sock, peer, since
        self.buf = bytearray()
        self.proof: bytes | None = None  # the newest frame that passed the test


def _cut(buf: bytearray) -> list[bytes]:
    """Cut the complete frames off the front of `buf` (garbage skipped)."""
    frames = []
    while len(buf) >= wire.PREFIX_SIZE:
        try:
            n = wire.frame_length(buf[:wire.PREFIX_SIZE])
        except FrameError:
            j = buf.find(wire.MAGIC, 1)
            del buf[:j if j > 0 else len(buf)]
            continue
        if len(buf) < n:
            break
        frames.append(bytes(buf[:n]))
        del buf[:n]
    return frames

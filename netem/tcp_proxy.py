"""The TCP shim: a frame-aware proxy between one controller and the plant.

It listens for the controller on ``--listen`` and connects to the plant at ``--connect``. The
byte stream is cut into frames by their 6-byte prefix (`hil.protocol.wire.frame_length`), each
frame is delayed on its own and leaves with one ``sendall`` (TCP_NODELAY on every socket), never
before the frame ahead of it in the same direction (TCP cannot reorder); frames due at the
same time leave together in one ``sendall``, as a train. Bytes that do not
start a frame are skipped up to the next magic and counted once per run (``rejected``); the
connection stays up. One thread: a `select` loop whose timeout is the next release time,
finishing with a short spin so frames leave within tens of microseconds of their time.

The plant connection is retried with exponential backoff when it fails or drops; when the
controller goes away the next one is accepted (a second controller while one is connected is
refused, unless the connected one sent no frame for `idle_s`: then it only holds the slot and
the newcomer replaces it). Frames queued for a peer that went away are dropped
(``undeliverable``).
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from hil.core.errors import FrameError, TransportError
from hil.link import parse_host_port
from hil.protocol import wire
from netem.core import NetemCore, wait_until_wall
from netem.scheduler import DOWNLINK, UPLINK

log = logging.getLogger("netem")

_READ_SIZE = 65536


def cut_frames(buf: bytearray) -> tuple[list[bytes], int]:
    """Cut every complete frame off the front of `buf` (in place).

    Returns the frames and the number of garbage runs skipped; an incomplete frame stays in
    `buf` for the next read.
    """
    frames: list[bytes] = []
    garbage = 0
    while len(buf) >= wire.PREFIX_SIZE:
        try:
            n = wire.frame_length(buf[:wire.PREFIX_SIZE])
        except FrameError:
            garbage += 1
            nxt = buf.find(wire.MAGIC, 1)
            if nxt < 0:  # keep a trailing "H": it may start the next frame's magic
                keep = 1 if buf[-1:] == wire.MAGIC[:1] else 0
                del buf[:len(buf) - keep]
            else:
                del buf[:nxt]
            continue
        if len(buf) < n:
            break
        frames.append(bytes(buf[:n]))
        del buf[:n]
    return frames, garbage


def _tune(sock: socket.socket, send_timeout_s: float) -> None:
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.settimeout(send_timeout_s)  # recv only after select says readable; bounds sendall


class TcpProxy:
    """The frame-aware TCP proxy.

    Parameters
    ----------
    core : NetemCore
    listen : str
        ``HOST:PORT`` for the controller (port 0: any free port, see `local_endpoint`).
    connect : str
        ``HOST:PORT`` of the plant.
    spin_ns : int
        Spin this long before a release instead of sleeping (precision against CPU).
    backoff_initial_s, backoff_max_s : float
        Plant reconnection backoff (doubling).
    send_timeout_s : float
        A peer that does not take a frame within this long is disconnected.
    """

    def __init__(self, core: NetemCore, listen: str, connect: str, *, spin_ns: int = 200_000,
                 backoff_initial_s: float = 0.05, backoff_max_s: float = 2.0,
                 send_timeout_s: float = 0.05, idle_s: float = 1.0) -> None:
        self.core = core
        self.spin_ns = int(spin_ns)
        self._plant_addr = parse_host_port(connect, what="netem --connect")
        host, port = parse_host_port(listen, what="netem --listen")
        try:
            self._server = socket.create_server((host, port), reuse_port=False, backlog=4)
        except OSError as e:
            raise TransportError(f"netem cannot listen on {listen}: {e}") from e
        self._server.setblocking(False)
        self._backoff_initial = self._backoff = backoff_initial_s
        self._backoff_max = backoff_max_s
        self._send_timeout = send_timeout_s
        self._ctrl: socket.socket | None = None
        self._ctrl_heard = 0.0  # monotonic time of the controller's last frame
        self._idle_s = idle_s
        self._plant: socket.socket | None = None
        self._bufs: dict[socket.socket, bytearray] = {}
        self._next_attempt = 0.0
        self._stop = threading.Event()
        self.connections = {"controller": 0, "plant": 0, "refused": 0}

    @property
    def local_endpoint(self) -> str:
        host, port = self._server.getsockname()[:2]
        return f"{host}:{port}"

    @property
    def plant_connected(self) -> bool:
        return self._plant is not None

    @property
    def controller_connected(self) -> bool:
        return self._ctrl is not None

    def stop(self) -> None:
        self._stop.set()

    # -- the loop ------------------------------------------------------------------------------
    def run(self, duration_s: float = 0.0,
            on_status: Callable[[dict[str, Any]], None] | None = None,
            status_every_s: float = 0.25) -> None:
        """Forward until `stop()` or `duration_s` (0: no limit), then close every socket."""
        clock = self.core.clock
        end = None if duration_s <= 0 else time.monotonic() + duration_s
        next_status = time.monotonic() + status_every_s
        try:
            while not self._stop.is_set():
                mono = time.monotonic()
                if end is not None and mono >= end:
                    break
                if self._plant is None and mono >= self._next_attempt:
                    self._connect_plant()
                nxt = self.core.queue.next_ns()
                timeout = 0.02
                if nxt is not None:
                    timeout = min(timeout, max(0.0, (nxt - clock.wall_ns() - self.spin_ns) / 1e9))
                socks = [s for s in (self._server, self._ctrl, self._plant) if s is not None]
                readable, _, _ = select.select(socks, [], [], timeout)
                for s in readable:
                    if s is self._server:
                        self._accept()
                    else:
                        self._read(s)
                nxt = self.core.queue.next_ns()
                if nxt is not None and nxt - clock.wall_ns() <= self.spin_ns:
                    wait_until_wall(clock, nxt, self.spin_ns)
                    self.core.release_due(self._send, stream=True)
                if mono >= next_status:
                    next_status = mono + status_every_s
                    self.core.housekeeping()
                    if on_status is not None:
                        on_status(self.core.status() | {
                            "plant_connected": self.plant_connected,
                            "controller_connected": self.controller_connected})
        finally:
            self.close()

    def close(self) -> None:
        for s in (self._ctrl, self._plant, self._server):
            if s is not None:
                s.close()
        self._ctrl = self._plant = None
        self._bufs.clear()

    # -- sockets -------------------------------------------------------------------------------
    def _connect_plant(self) -> None:
        try:
            s = socket.create_connection(self._plant_addr, timeout=0.2)
        except OSError as e:
            self._next_attempt = time.monotonic() + self._backoff
            log.info("netem: plant at %s:%d not reachable (%s); retry in %.2f s",
                     *self._plant_addr, e, self._backoff)
            self._backoff = min(self._backoff * 2, self._backoff_max)
            return
        _tune(s, self._send_timeout)
        self._plant = s
        self._bufs[s] = bytearray()
        self._backoff = self._backoff_initial
        self.connections["plant"] += 1
        log.warning("netem: connected to the plant at %s:%d", *self._plant_addr)

    def _accept(self) -> None:
        try:
            s, addr = self._server.accept()
        except (BlockingIOError, InterruptedError):
            return
        idle = time.monotonic() - self._ctrl_heard
        if self._ctrl is not None and idle > self._idle_s:
            log.warning("netem: %s replaces a controller silent for %.1f s", addr, idle)
            self._drop(self._ctrl)
        if self._ctrl is not None:
            self.connections["refused"] += 1
            log.warning("netem: refused a second controller from %s", addr)
            s.close()
            return
        _tune(s, self._send_timeout)
        self._ctrl = s
        self._ctrl_heard = time.monotonic()
        self._bufs[s] = bytearray()
        self.connections["controller"] += 1
        log.warning("netem: controller connected from %s", addr)

    def _drop(self, s: socket.socket) -> None:
        self._bufs.pop(s, None)
        s.close()
        if s is self._ctrl:
            self._ctrl = None
            self.core.discard(UPLINK)
            log.warning("netem: the controller went away")
        elif s is self._plant:
            self._plant = None
            self.core.discard(DOWNLINK)
            self._next_attempt = time.monotonic() + self._backoff
            log.warning("netem: lost the plant; reconnecting")

    def _read(self, s: socket.socket) -> None:
        try:
            data = s.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(s)
            return
        arrival = self.core.clock.wall_ns()
        buf = self._bufs[s]
        buf += data
        frames, garbage = cut_frames(buf)
        if garbage:
            self.core.rejected(garbage)
        direction = UPLINK if s is self._plant else DOWNLINK
        if frames and s is self._ctrl:
            self._ctrl_heard = time.monotonic()
        for f in frames:
            self.core.on_frame(direction, f, arrival)

    def _send(self, direction: str, frame: bytes) -> bool:
        s = self._ctrl if direction == UPLINK else self._plant
        if s is None:
            return False
        try:
            s.sendall(frame)
        except OSError:
            self._drop(s)
            return False
        return True

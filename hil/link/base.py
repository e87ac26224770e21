"""The transport interface, its shared behaviour, and the registry of back-ends by name.

Modelled on python-can's `BusABC` and its interface table: a small abstract `Link` with the
common behaviour in the base class (counters, `recv_latest`, context manager, idempotent
close), back-ends looked up by name and imported only when asked for, and third-party
back-ends through the entry-point group ``hil.transports``::

    [project.entry-points."hil.transports"]
    serial = "my_package.serial_link:SerialLink"

A link moves whole wire frames (bytes), never parses their contents: it checks only the
framing every protocol version shares (magic and length, `hil.protocol.wire.check_framing`), counts
what fails as `rejected`, and leaves the rest to a `hil.protocol.wire.Decoder`.

A link is used from one thread (the node's loop). Peer loss never raises from `send` or
`recv`: `connected` turns False and the counters say what happened.

Two ways to receive: the owner pulls with `recv` / `recv_latest` (waiting on several links at
once through `wait_fd`), or, on a back-end that receives on a thread of its own (`pushes`),
it passes ``on_frame=`` and is handed every arrival on that thread (`recv` then raises). A
relay between two links (`hil.link.relay`, what netem runs on) uses either.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Literal

from hil.core import plugins
from hil.core.errors import ConfigError, FrameError, TransportError
from hil.protocol import wire

Role = Literal["plant", "controller"]
ROLES: tuple[str, ...] = ("plant", "controller")
ENTRY_POINT_GROUP = "hil.transports"
DEFAULT_PREFIX = "hil/session"

#: `Link(on_frame=...)`: called with each well-framed arrival on the back-end's thread
OnFrame = Callable[[bytes], None]


@dataclass
class LinkCounters:
    """What a link has seen so far.

    Attributes
    ----------
    sent : int
        Frames handed to the network.
    received : int
        Well-framed frames that arrived (including those later discarded).
    discarded : int
        Arrived frames never returned because a newer one superseded them (`recv_latest`, or
        a full newest-only receive queue).
    dropped : int
        Frames `send` could not deliver (no peer connected, peer gone mid-send).
    rejected : int
        Arrivals that were not one well-delimited frame (bad magic or length, garbage runs).
    reconnects : int
        Connections (re-)established after the first one.
    refused : int
        Connection attempts refused (a second client while one is connected, or a client
        that never proved it holds the key).
    unadmitted : int
        Frames from connections that had not been admitted yet (`Link.set_admission`),
        never returned to the caller.
    """

    sent: int = 0
    received: int = 0
    discarded: int = 0
    dropped: int = 0
    rejected: int = 0
    reconnects: int = 0
    refused: int = 0
    unadmitted: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class Link(ABC):
    """One end of a frame link between the plant and the controller.

    Parameters
    ----------
    role : {"plant", "controller"}
        Which end this is: the plant sends STATE and receives COMMAND, the controller the
        reverse. Back-ends use it to pick directions, keys and who listens.
    on_frame : callable, optional
        Only on a back-end that `pushes`: called with each well-framed arrival on the
        back-end's receive thread instead of queueing it (`recv` and `recv_latest` then raise
        `TransportError`). It must be quick and must not raise. Given to a back-end that
        does not push, a `ConfigError`.
    newest_only : bool
        `recv` returns the newest pending frame and discards (and counts) the older ones: what
        a loop that acts on the newest sample at its own period wants. Every back-end takes it;
        one that can keep only the newest itself (zenoh's ring) does so below Python.
    """

    #: registry name of the back-end
    name: ClassVar[str] = "abstract"
    #: True if every frame `send` accepts reaches a connected peer (no silent drops)
    lossless: bool = True
    #: False for a back-end whose peer lives in the caller's process (the loopback twin): it
    #: cannot run in a helper process (`hil.link.process`)
    crosses_processes: ClassVar[bool] = True
    #: True if the back-end receives on a thread of its own and can hand each arrival to
    #: ``on_frame`` there (no queue, no hand-off); False: the owner pulls with `recv`
    pushes: ClassVar[bool] = False
    #: True for a byte stream (tcp): frames arrive in the order sent (netem never releases a
    #: frame before the one ahead of it, its order "auto" is fifo), and frames sent together
    #: go out in one write (`send_many`)
    stream: ClassVar[bool] = False
    #: the port the plant listens on by default (None: the back-end has no ports); netem
    #: listens on the next one
    default_port: ClassVar[int | None] = None

    @classmethod
    def endpoint(cls, host: str, port: int) -> str:
        """This back-end's spelling of an endpoint at `host`:`port` (``HOST:PORT``; zenoh:
        ``tcp/HOST:PORT``), for `hil lab` and netem's defaults."""
        return f"{host}:{port}"

    @classmethod
    def session_options(cls, link: dict[str, Any]) -> dict[str, Any]:
        """The keyword options of this back-end that a session's [link] table sets (its own
        keys, e.g. zenoh's `zenoh_mode`); none by default."""
        return {}

    def __init__(self, role: str, *, on_frame: OnFrame | None = None,
                 newest_only: bool = False):
        if role not in ROLES:
            raise ConfigError(f"role {role!r} is not one of {ROLES}")
        if on_frame is not None and not self.pushes:
            raise ConfigError(f"{self.name} link has no receive thread of its own to call "
                              f"on_frame on: pull its frames with recv")
        #: the arrival callback (`pushes` back-ends only), or None: frames wait for `recv`
        self.on_frame: OnFrame | None = on_frame
        self.newest_only = bool(newest_only)
        self.role: str = role
        self.counters = LinkCounters()
        self._closed = False
        #: how many peers this link has had so far (each new connection or matched peer
        #: adds one): a node sends its HELLO to each new peer before anything else
        self.peers = 0

    # --- what a back-end implements -------------------------------------------------------

    @abstractmethod
    def send(self, frame: bytes) -> bool | None:
        """Send one frame (a complete wire frame, as `hil.protocol.wire` encodes it).

        Returns True when the frame was handed to the network, False when it was not (it is
        then counted as `dropped`); a back-end that cannot tell returns None, read as
        delivered. Never blocks for long and never raises for a missing peer. Raises
        `FrameError` for bytes that are not one frame (a programming error) and
        `TransportError` after `close`.
        """

    @abstractmethod
    def _recv(self, timeout_s: float | None) -> bytes | None:
        """Next arrived frame in order, waiting up to `timeout_s` (None: forever, 0: poll).

        Implementations count `received` and `rejected`; the base counts `discarded`.
        """

    @abstractmethod
    def _close(self) -> None:
        """Release every resource (called once)."""

    @property
    @abstractmethod
    def connected(self) -> bool:
        """True while a peer is there to exchange frames with."""

    # --- shared behaviour -----------------------------------------------------------------

    def set_admission(self, key: bytes | None) -> None:  # noqa: B027 - no slot: no admission
        """Require a new peer to prove itself before it holds the link: back-ends with a
        single peer slot (tcp) hold a new connection apart, send it nothing and return none
        of its frames until one decodes with the session `key` (its tag checked; without a
        key, until one decodes at all; docs/protocol.md, P-23). The others, where nobody
        holds a slot, ignore it."""

    def drop_peer(self, reason: str) -> None:  # noqa: B027 - a no-op without a connection
        """End the connection to the current peer (tcp: close it, freeing the slot)."""

    def vouch(self) -> None:  # noqa: B027 - a no-op unless the back-end has a peer slot
        """The caller found the peer's latest frame valid (decoded, authenticated, its own
        session). A back-end with a single peer slot uses it to tell a working peer from one
        that only holds the slot (tcp: `idle_s`); the others ignore it."""

    def send_many(self, frames: Sequence[bytes]) -> int:
        """Send several frames back to back (a train); returns how many were handed to the
        network. This default sends them one by one; a byte stream writes them at once."""
        return sum(1 for frame in frames if self.send(frame) is not False)

    def wait_fd(self) -> int | None:
        """A file descriptor that turns readable when `recv(0)` has something to do (a frame,
        a connection), for an owner that waits on several links at once with `select`/`poll`
        (python-can's `fileno`); None when the back-end has none (the owner then polls)."""
        return None

    def recv(self, timeout_s: float | None = None) -> bytes | None:
        """Return the next frame in arrival order, or None if none came within `timeout_s`.

        `timeout_s` None waits forever, 0 only polls.
        """
        self._check_pull()
        if timeout_s is not None and timeout_s < 0:
            raise ValueError(f"timeout_s={timeout_s} is negative")
        frame = self._recv(timeout_s)
        if self.newest_only and frame is not None:
            while (newer := self._recv(0.0)) is not None:
                frame = newer
                self.counters.discarded += 1
        return frame

    def recv_latest(self) -> bytes | None:
        """Return the newest pending frame without waiting, discarding (and counting) older
        ones; None if nothing is pending. What a loop that acts on the newest sample calls."""
        self._check_pull()
        newest = self._recv(0.0)
        if newest is None:
            return None
        while (frame := self._recv(0.0)) is not None:
            newest = frame
            self.counters.discarded += 1
        return newest

    def close(self) -> None:
        """Close the link; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        self._close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("connected" if self.connected else "waiting")
        return f"<{type(self).__name__} role={self.role} {state}>"

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError(f"{self.name} link ({self.role}) is closed")

    def _check_pull(self) -> None:
        self._check_open()
        if self.on_frame is not None:
            raise TransportError(f"{self.name} link ({self.role}) hands its frames to on_frame: "
                                 f"recv has nothing to return")

    def _check_outgoing(self, frame: bytes) -> None:
        self._check_open()
        wire.check_framing(frame)


class Inbox:
    """A bounded, thread-safe receive queue for back-ends that get frames on another thread.

    `put` is called from whichever thread delivers (the loopback peer, a plug-in's receive
    thread or callback); `get` from the link's owner. When full, the oldest frame makes room
    and is counted as discarded: capacity 1 is "newest sample only". With `on_frame`, a frame
    is handed to it on the delivering thread instead of being queued (`Link(on_frame=)`).
    """

    def __init__(self, capacity: int, counters: LinkCounters,
                 on_frame: OnFrame | None = None):
        if capacity < 1:
            raise ConfigError(f"receive queue capacity {capacity} must be >= 1")
        self._q: deque[bytes] = deque()
        self._capacity = capacity
        self._cond = threading.Condition(threading.Lock())
        self._counters = counters
        self._on_frame = on_frame

    def put(self, frame: bytes) -> None:
        try:
            wire.check_framing(frame)
        except FrameError:
            self._counters.rejected += 1
            return
        if self._on_frame is not None:
            self._counters.received += 1
            self._on_frame(frame)
            return
        with self._cond:
            self._counters.received += 1
            if len(self._q) >= self._capacity:
                self._q.popleft()
                self._counters.discarded += 1
            self._q.append(frame)
            self._cond.notify()

    def get(self, timeout_s: float | None) -> bytes | None:
        q = self._q
        if q:  # fast path, no lock: deque.popleft is atomic
            try:
                return q.popleft()
            except IndexError:
                pass
        if timeout_s == 0:
            return None
        with self._cond:
            if not q and not self._cond.wait_for(lambda: q, timeout_s):
                return None
            return q.popleft()

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._q)


# --- registry -------------------------------------------------------------------------------

# name -> module:class; imported on first use, so `tcp` never loads zenoh.
BUILTIN: dict[str, str] = {
    "loopback": "hil.link.loopback:LoopbackLink",
    "tcp": "hil.link.tcp:TcpLink",
    "zenoh": "hil.link.zenoh_link:ZenohLink",
}


def available() -> list[str]:
    """Names of every transport: built-in ones and those installed through entry points."""
    return plugins.names(ENTRY_POINT_GROUP, BUILTIN)


def get_link_class(name: str) -> type[Link]:
    """The `Link` subclass registered under `name` (imported now)."""
    cls: type[Link] = plugins.load_named(name, ENTRY_POINT_GROUP, BUILTIN, kind="transport",
                                         base=Link)
    return cls


def open_link(name: str, role: str, *, listen: str | list[str] | None = None,
              connect: str | list[str] | None = None, **options: Any) -> Link:
    """Open a link by transport name.

    Parameters
    ----------
    name : str
        "tcp", "zenoh", "loopback", or a plug-in's name (`available()`).
    role : {"plant", "controller"}
        The end this process is. For tcp the plant listens and the controller connects by
        default; for zenoh the plant publishes ``{prefix}/state`` and subscribes
        ``{prefix}/command``, the controller the reverse.
    listen, connect : str or list of str, optional
        Endpoints: ``HOST:PORT`` for tcp, ``tcp/HOST:PORT`` for zenoh, a channel name for
        loopback.
    **options
        Back-end options (see each back-end's class docstring).

    Raises
    ------
    ConfigError
        Unknown transport, role, option, or a malformed endpoint.
    TransportError
        The link could not be opened (e.g. the port is taken).
    """
    cls = get_link_class(name)
    if role not in ROLES:
        raise ConfigError(f"role {role!r} is not one of {ROLES}")
    if options.get("on_frame") is not None and not cls.pushes:
        raise ConfigError(f"{name} link has no receive thread of its own to call on_frame on: "
                          f"pull its frames with recv")
    try:
        return cls(role, listen=listen, connect=connect, **options)
    except TypeError as e:
        raise ConfigError(f"transport {name!r}: {e}") from e


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now (for tests, benchmarks and `hil lab`)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def parse_host_port(endpoint: str, *, what: str = "endpoint") -> tuple[str, int]:
    """Split ``HOST:PORT`` (``[v6addr]:PORT`` for IPv6) with a clear error.

    The zenoh form ``tcp/HOST:PORT`` is accepted too, so one endpoint setting (compose,
    a session file) serves both transports."""
    if not isinstance(endpoint, str) or ":" not in endpoint:
        raise ConfigError(f"{what} {endpoint!r} is not HOST:PORT")
    endpoint = endpoint.removeprefix("tcp/")
    host, _, port_s = endpoint.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"{what} {endpoint!r}: port {port_s!r} is not a number") from None
    if not host or not 0 <= port <= 65535:
        raise ConfigError(f"{what} {endpoint!r} is not HOST:PORT with PORT in 0..65535")
    return host, port

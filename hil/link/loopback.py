"""In-memory twin of the real transports, for tests (python-can's `virtual` bus, in pairs).

Two links opened on the same channel name in one process, one per role, exchange frames
through `Inbox` queues. A role end may close and reopen: the other side then sees
`connected` drop and come back (counted in `reconnects`), as with a real peer.
"""

from __future__ import annotations

import threading
from typing import Any, ClassVar

from hil.core.errors import ConfigError, TransportError
from hil.link.base import Inbox, Link, OnFrame

_channels: dict[str, dict[str, LoopbackLink]] = {}
_lock = threading.Lock()


class LoopbackLink(Link):
    """A link whose peer lives in the same process.

    Parameters
    ----------
    role : {"plant", "controller"}
    listen, connect : str, optional
        The channel name (either; they mean the same here). Default "default".
    queue_size : int
        Receive queue capacity (1: newest frame only). Default 65536.
    on_frame : callable, optional
        Called with each frame on the sending thread instead of queueing it (`Link`).
    """

    name: ClassVar[str] = "loopback"
    crosses_processes: ClassVar[bool] = False
    pushes: ClassVar[bool] = True  # the peer's `send` is the receive thread

    def __init__(self, role: str, *, listen: str | None = None, connect: str | None = None,
                 queue_size: int = 65536, on_frame: OnFrame | None = None,
                 newest_only: bool = False, **options: Any):
        if options:
            raise ConfigError(f"loopback link: unknown option(s) {sorted(options)}")
        super().__init__(role, on_frame=on_frame, newest_only=newest_only)
        if listen and connect and listen != connect:
            raise ConfigError(f"loopback link: listen={listen!r} and connect={connect!r} name "
                              f"two channels")
        self.channel = listen or connect or "default"
        self._inbox = Inbox(queue_size, self.counters, on_frame)
        self._ever_connected = False
        with _lock:
            ends = _channels.setdefault(self.channel, {})
            if role in ends:
                raise TransportError(f"loopback channel {self.channel!r} already has a "
                                     f"{role} end")
            ends[role] = self
            peer = self._peer_locked()
            if peer is not None:
                self._note_connect()
                peer._note_connect()

    def _peer_locked(self) -> LoopbackLink | None:
        other = "controller" if self.role == "plant" else "plant"
        return _channels.get(self.channel, {}).get(other)

    def _note_connect(self) -> None:
        if self._ever_connected:
            self.counters.reconnects += 1
        self._ever_connected = True
        self.peers += 1

    @property
    def connected(self) -> bool:
        return not self._closed and self._peer_locked() is not None

    def send(self, frame: bytes) -> bool:
        self._check_outgoing(frame)
        peer = self._peer_locked()
        if peer is None:
            self.counters.dropped += 1
            return False
        self.counters.sent += 1
        peer._inbox.put(bytes(frame))
        return True

    def inject(self, data: bytes) -> None:
        """Deliver raw bytes to this link as if the peer had sent them (tests: garbage)."""
        self._inbox.put(bytes(data))

    def _recv(self, timeout_s: float | None) -> bytes | None:
        return self._inbox.get(timeout_s)

    def _close(self) -> None:
        with _lock:
            ends = _channels.get(self.channel, {})
            if ends.get(self.role) is self:
                del ends[self.role]
            if not ends:
                _channels.pop(self.channel, None)
        self._inbox.wake()

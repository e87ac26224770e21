"""zenoh transport: the same frames as zenoh samples under a session key prefix.

The plant publishes ``{prefix}/state`` and subscribes ``{prefix}/command``; the controller the
reverse. Peer mode by default with explicit endpoints and multicast scouting off, so two
processes find each other with no router; client mode to a router is an option. The QoS and
why (docs/protocol.md, "zenoh QoS"): congestion control DROP (a stale sample is worth less than
a late one; never block the 2 kHz loop), express (no batching delay), priority REAL_TIME,
reliable. Samples arrive on a zenoh thread through a tiny callback into a bounded `Inbox`
(capacity 1 with ``newest_only=True``, the equivalent of `RingChannel(1)`, or an ordered queue);
a blocking `recv` waits on it with a timeout, which zenoh's own handlers cannot.

Sessions are closed explicitly by `close()`, and at interpreter exit for any link left open
(a callback subscriber left declared can hang the exit).
"""

from __future__ import annotations

import atexit
import json
import logging
import re
import threading
import weakref
from collections.abc import Callable
from typing import Any, ClassVar

import zenoh

from hil import wire
from hil.errors import ConfigError, FrameError, TransportError
from hil.transport.base import DEFAULT_PREFIX, Inbox, Link

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_ENDPOINT = re.compile(r"^[a-z][a-z0-9]*/\S+$")
_open_links: weakref.WeakSet[ZenohLink] = weakref.WeakSet()


def _endpoints(value: str | list[str] | tuple[str, ...] | None, what: str) -> list[str]:
    if value is None:
        return []
    items = [value] if isinstance(value, str) else list(value)
    for e in items:
        if not isinstance(e, str) or not _ENDPOINT.match(e):
            raise ConfigError(f"zenoh {what} endpoint {e!r} is not PROTO/ADDRESS "
                              f"(e.g. tcp/127.0.0.1:7447)")
    return items


class ZenohLink(Link):
    """A frame link over a zenoh session.

    Parameters
    ----------
    role : {"plant", "controller"}
    listen, connect : str or list of str, optional
        zenoh endpoints (``tcp/HOST:PORT``). With neither, the plant listens on and the
        controller connects to tcp/127.0.0.1:7447.
    mode : {"peer", "client"}
        zenoh session mode; "client" needs a router at `connect`.
    prefix : str
        Key prefix of the session (default "hil/session").
    newest_only : bool
        Keep only the newest unread sample (older ones are discarded and counted). Default
        False: an ordered queue of `queue_size` samples.
    queue_size : int
        Capacity of the ordered receive queue (default 4096; the oldest goes when full).
    congestion_control : {"drop", "block"}
        What a put does when zenoh's transmit queue is full: "drop" the sample (default: the
        loop never waits; under a burst the network cannot drain, samples are lost) or
        "block" until there is room (lossless, for bulk transfers, never for the loop).
    config : str, optional
        A zenoh JSON5 configuration file to start from; the settings above override it.
    on_frame : callable, optional
        Called with each well-framed arrival on zenoh's thread instead of queueing it (`recv`
        then returns nothing): for a relay that must not wait for a thread hand-off (netem).
        It must be quick and must not raise.
    """

    name: ClassVar[str] = "zenoh"

    def __init__(self, role: str, *, listen: str | list[str] | None = None,
                 connect: str | list[str] | None = None, mode: str = "peer",
                 prefix: str = DEFAULT_PREFIX, newest_only: bool = False,
                 queue_size: int = 4096, congestion_control: str = "drop",
                 config: str | None = None, on_frame: Callable[[bytes], None] | None = None,
                 **options: Any):
        if options:
            raise ConfigError(f"zenoh link: unknown option(s) {sorted(options)}")
        super().__init__(role)
        if congestion_control not in ("drop", "block"):
            raise ConfigError(f"zenoh congestion_control {congestion_control!r} is not 'drop' "
                              f"or 'block'")
        if mode not in ("peer", "client"):
            raise ConfigError(f"zenoh mode {mode!r} is not 'peer' or 'client'")
        if not prefix or prefix.startswith("/") or prefix.endswith("/") or any(
                c in prefix for c in "*$?#"):
            raise ConfigError(f"zenoh key prefix {prefix!r} must be a plain key like "
                              f"'hil/session'")
        listen_eps = _endpoints(listen, "listen")
        connect_eps = _endpoints(connect, "connect")
        if not listen_eps and not connect_eps:
            (listen_eps if role == "plant" and mode == "peer" else connect_eps).append(
                DEFAULT_ENDPOINT)
        if mode == "client" and not connect_eps:
            raise ConfigError("zenoh client mode needs a router endpoint in connect")
        self.prefix = prefix
        self.lossless = congestion_control == "block"
        self.listen_endpoints = listen_eps
        self.connect_endpoints = connect_eps
        out_key, in_key = ("state", "command") if role == "plant" else ("command", "state")
        self.out_key = f"{prefix}/{out_key}"
        self.in_key = f"{prefix}/{in_key}"
        self._inbox = Inbox(1 if newest_only else queue_size, self.counters)
        self._matched_once = False
        self._lock = threading.Lock()

        try:
            conf = zenoh.Config.from_file(config) if config else zenoh.Config()
        except Exception as e:  # zenoh raises its own ZError for a bad file
            raise ConfigError(f"zenoh config {config!r}: {e}") from e
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps(listen_eps))
        conf.insert_json5("connect/endpoints", json.dumps(connect_eps))
        if connect_eps:
            # zenoh retries a missing or lost peer in the background; retry it quickly (the
            # default starts at 1 s) so a restarted plant is back within ~0.1 s
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}))
        try:
            self._session = zenoh.open(conf)
        except Exception as e:
            raise TransportError(f"zenoh session could not open (listen={listen_eps}, "
                                 f"connect={connect_eps}): {e}") from e
        try:
            self._pub = self._session.declare_publisher(
                self.out_key,
                congestion_control=getattr(zenoh.CongestionControl, congestion_control.upper()),
                priority=zenoh.Priority.REAL_TIME, express=True,
                reliability=zenoh.Reliability.RELIABLE)
            put = self._inbox.put if on_frame is None else self._direct(on_frame)
            # Tiny callback: copy the payload out and queue it; zenoh runs it on its own
            # Python thread (indirect), which measured faster than on the network thread.
            self._sub = self._session.declare_subscriber(
                self.in_key, zenoh.handlers.Callback(lambda s: put(s.payload.to_bytes())))
            self._matching = self._pub.declare_matching_listener(
                zenoh.handlers.Callback(self._on_matching))
        except Exception as e:
            self._session.close()
            raise TransportError(f"zenoh link could not declare {self.out_key} / "
                                 f"{self.in_key}: {e}") from e
        _open_links.add(self)

    def _direct(self, on_frame: Callable[[bytes], None]) -> Callable[[bytes], None]:
        counters = self.counters

        def put(frame: bytes) -> None:
            try:
                wire.check_framing(frame)
            except FrameError:
                counters.rejected += 1
                return
            counters.received += 1
            on_frame(frame)

        return put

    def _on_matching(self, status: Any) -> None:
        if status.matching:
            with self._lock:
                if self._matched_once:
                    self.counters.reconnects += 1
                self._matched_once = True

    @property
    def connected(self) -> bool:
        """True while a subscriber of our key (the peer) is known to zenoh."""
        if self._closed:
            return False
        try:
            status = self._pub.matching_status
            return bool(getattr(status, "matching", status))
        except Exception:  # session already gone
            return False

    def send(self, frame: bytes) -> None:
        self._check_outgoing(frame)
        try:
            self._pub.put(frame)
        except Exception as e:  # zenoh raises ZError when the session is closing
            log.info("zenoh %s link: put failed: %s", self.role, e)
            self.counters.dropped += 1
            return
        self.counters.sent += 1

    def _recv(self, timeout_s: float | None) -> bytes | None:
        return self._inbox.get(timeout_s)

    def _close(self) -> None:
        _open_links.discard(self)
        for entity in (self._matching, self._sub, self._pub):
            try:
                entity.undeclare()
            except Exception as e:  # already undeclared with the session
                log.debug("zenoh undeclare: %s", e)
        self._session.close()
        self._inbox.wake()


@atexit.register
def _close_open_links() -> None:
    for link in list(_open_links):
        link.close()

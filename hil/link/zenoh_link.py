"""zenoh transport: the same frames as zenoh samples under a session key prefix.

The plant publishes ``{prefix}/state`` and subscribes ``{prefix}/command``; the controller the
reverse. Peer mode by default with explicit endpoints and multicast scouting off, so two
processes find each other with no router; client mode to a router is an option. The QoS and
why (docs/protocol.md, "zenoh QoS"): congestion control DROP (a stale sample is worth less than
a late one; never block the 2 kHz loop), express (no batching delay), priority REAL_TIME,
reliable.

Receiving uses zenoh's own `RingChannel` (capacity 1 with ``newest_only=True``, else
`queue_size`): no Python callback, so no thread hand-off and no Python thread for zenoh to
create. `recv_latest` and `recv(0)` are `try_recv`; a blocking `recv` waits inside zenoh with
the GIL released, exactly as z_ping does. zenoh's `recv()` has no timeout, so a finite timeout
is served by a small waker thread that, at the deadline, puts a session-local wake-up sample on
our own key (it never leaves the process). Matching events (peer present or gone) are drained
from a channel too.

Sessions are closed explicitly by `close()`, and at interpreter exit for any link left open.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import re
import threading
import time
import weakref
from typing import Any, ClassVar

import zenoh

from hil.core.errors import ConfigError, FrameError, TransportError
from hil.link.base import DEFAULT_PREFIX, Link, OnFrame
from hil.protocol import wire

log = logging.getLogger(__name__)

DROP_WAIT_US = 50  # a tenth of the plant's 0.5 ms tick (see ZenohLink.__init__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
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


def _conf_has(conf: Any, key: str) -> bool:
    try:
        return bool(json.loads(conf.get_json(f"transport/link/tls/{key}")))
    except Exception:  # no such key in this zenoh
        return False


def _tls(conf: Any, ca: str | None, cert: str | None, key: str | None, mtls: bool) -> bool:
    """Put the TLS options into `conf`; True when the session's links are TLS.

    zenoh's keys (transport/link/tls): root_ca_certificate verifies the other side,
    listen_certificate / listen_private_key are shown to a connecting peer,
    connect_certificate / connect_private_key to the listener when it asks (enable_mtls).
    verify_name_on_connect stays on: the listener's certificate must name the host connected
    to (the session CA's certificates name 127.0.0.1 and localhost, hil/session/tls.py).
    """
    if not ca:
        if cert or key:
            raise ConfigError("zenoh TLS: a certificate or key without the CA (tls_ca; "
                              "link.zenoh_tls_ca) that verifies the other side")
        return _conf_has(conf, "root_ca_certificate") or _conf_has(conf, "listen_certificate")
    if bool(cert) != bool(key):
        raise ConfigError("zenoh TLS: the certificate and its private key go together "
                          "(tls_cert and tls_key; link.zenoh_tls_cert, link.zenoh_tls_key)")
    if mtls and not cert:
        raise ConfigError("zenoh mTLS needs this node's certificate and key (tls_cert, "
                          "tls_key), or tls_mtls=False (link.zenoh_tls_mtls = false)")
    for what, path in (("CA", ca), ("certificate", cert), ("key", key)):
        if path and not os.path.isfile(path):
            raise ConfigError(f"zenoh TLS {what} {path!r}: no such file")
    tls = {"root_ca_certificate": ca, "enable_mtls": bool(mtls)}
    if cert:
        tls |= {"listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key}
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    # no link of another protocol either, even to a locator a peer gossips
    conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    return True


def _check_tls_endpoints(tls: bool, listen: list[str], connect: list[str]) -> None:
    for e in (*listen, *connect):
        proto = e.split("/", 1)[0]
        if tls and proto != "tls":
            raise ConfigError(f"zenoh endpoint {e!r} with TLS on: use tls/{e.split('/', 1)[1]} "
                              f"(every link of a TLS session is TLS)")
        if not tls and proto == "tls":
            raise ConfigError(f"zenoh endpoint {e!r} with TLS off: give the session's CA, "
                              f"certificate and key (link.zenoh_tls_ca, zenoh_tls_cert, "
                              f"zenoh_tls_key) or use tcp/{e.split('/', 1)[1]}")


class _Waker:
    """Ends a blocking zenoh `recv()` at a deadline by firing `fire(token)` from a thread.

    Arming with the same timeout again and again (a loop's steady state) costs no thread
    wake-up: the thread sleeps toward the earliest deadline it knows and re-checks.
    """

    def __init__(self, fire):
        self._fire = fire
        self._cond = threading.Condition(threading.Lock())
        self._deadline: float | None = None
        self._sleeping_until: float | None = None  # what the thread waits for; None: forever
        self._token = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="hil-zenoh-waker", daemon=True)
        self._thread.start()

    def arm(self, timeout_s: float) -> int:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._token += 1
            self._deadline = deadline
            if self._sleeping_until is None or deadline < self._sleeping_until:
                self._cond.notify()
            return self._token

    def disarm(self) -> None:
        self._deadline = None  # the thread notices when it next wakes

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        with self._cond:
            while not self._stop:
                deadline = self._deadline
                if deadline is None:
                    self._sleeping_until = None
                    self._cond.wait()
                    continue
                left = deadline - time.monotonic()
                if left > 0:
                    self._sleeping_until = deadline
                    self._cond.wait(left)
                    continue
                self._deadline = None
                token = self._token
                self._cond.release()
                try:
                    self._fire(token)
                finally:
                    self._cond.acquire()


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
        Keep only the newest unread sample (a zenoh `RingChannel`, drained to its newest
        entry on every receive). Default False: an ordered ring of `queue_size` samples.
    queue_size : int
        Capacity of the ordered receive ring (default 4096; the oldest goes when full, which
        zenoh does not report: sequence gaps show it).
    congestion_control : {"drop", "block"}
        What a put does when zenoh's transmit queue is full: "drop" the sample (default: the
        loop never waits; under a burst the network cannot drain, samples are lost) or
        "block" until there is room (lossless, for bulk transfers, never for the loop).
    config : str, optional
        A zenoh JSON5 configuration file to start from; the settings above override it.
    tls_ca, tls_cert, tls_key : str, optional
        TLS on zenoh's links (files, PEM): the CA that signs every node's certificate of the
        session, and this node's certificate and private key. TLS is on when `tls_ca` is
        given (or the `config` file sets zenoh's own ``transport/link/tls``); then every
        endpoint must be ``tls/HOST:PORT``, and with it off none may be. A listening node needs
        its certificate and key; with `tls_mtls` a connecting node does too.
    tls_mtls : bool
        Mutual TLS (default True): each side proves itself with a certificate signed by the
        CA, so a zenoh peer without one is refused at the transport, before any of its
        frames is decoded (docs/protocol.md, "Authentication"). False: only the listening
        side is authenticated.
    on_frame : callable, optional
        Called with each well-framed arrival on zenoh's thread instead of queueing it (`Link`;
        `recv` then raises): for a relay that must not wait for a thread hand-off (netem).
        It must be quick and must not raise.
    """

    name: ClassVar[str] = "zenoh"
    pushes: ClassVar[bool] = True
    default_port: ClassVar[int | None] = 7447

    @classmethod
    def endpoint(cls, host: str, port: int) -> str:
        return f"tcp/{host}:{port}"

    @classmethod
    def session_options(cls, link: dict[str, Any]) -> dict[str, Any]:
        options = {"prefix": link["prefix"], "mode": link["zenoh_mode"],
                   "congestion_control": link["zenoh_congestion"],
                   "config": link["zenoh_config"] or None}
        tls = {"tls_ca": link["zenoh_tls_ca"] or None,
               "tls_cert": link["zenoh_tls_cert"] or None,
               "tls_key": link["zenoh_tls_key"] or None}
        if any(tls.values()):  # TLS off: no TLS options at all
            options |= tls | {"tls_mtls": link["zenoh_tls_mtls"]}
        return options

    def __init__(self, role: str, *, listen: str | list[str] | None = None,
                 connect: str | list[str] | None = None, mode: str = "peer",
                 prefix: str = DEFAULT_PREFIX, newest_only: bool = False,
                 queue_size: int = 4096, congestion_control: str = "drop",
                 config: str | None = None, tls_ca: str | None = None,
                 tls_cert: str | None = None, tls_key: str | None = None,
                 tls_mtls: bool = True, on_frame: OnFrame | None = None,
                 **options: Any):
        if options:
            raise ConfigError(f"zenoh link: unknown option(s) {sorted(options)}")
        super().__init__(role, on_frame=on_frame, newest_only=newest_only)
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
        try:
            conf = zenoh.Config.from_file(config) if config else zenoh.Config()
        except Exception as e:  # zenoh raises its own ZError for a bad file
            raise ConfigError(f"zenoh config {config!r}: {e}") from e
        self.tls = _tls(conf, tls_ca, tls_cert, tls_key, tls_mtls)
        if not listen_eps and not connect_eps:
            (listen_eps if role == "plant" and mode == "peer" else connect_eps).append(
                DEFAULT_TLS_ENDPOINT if self.tls else DEFAULT_ENDPOINT)
        _check_tls_endpoints(self.tls, listen_eps, connect_eps)
        if self.tls and listen_eps and not (tls_cert or _conf_has(conf, "listen_certificate")):
            raise ConfigError("zenoh TLS: a listening node needs its certificate and key "
                              "(tls_cert, tls_key; link.zenoh_tls_cert, link.zenoh_tls_key)")
        if mode == "client" and not connect_eps:
            raise ConfigError("zenoh client mode needs a router endpoint in connect")
        self.prefix = prefix
        self.lossless = congestion_control == "block"
        self.listen_endpoints = listen_eps
        self.connect_endpoints = connect_eps
        out_key, in_key = ("state", "command") if role == "plant" else ("command", "state")
        self.out_key = f"{prefix}/{out_key}"
        self.in_key = f"{prefix}/{in_key}"
        if queue_size < 1:
            raise ConfigError(f"zenoh receive queue capacity {queue_size} must be >= 1")
        # newest_only: a 2-slot ring, so that a stray wake-up sample (below) can never evict
        # the newest frame; `_recv` returns the newest of what is there.
        self._capacity = 2 if newest_only else queue_size
        self._matched_once = False
        self._was_matched = False
        # A wake-up sample carries this link's random marker, so no peer can forge one.
        self._wake_prefix = b"\0hil-wake" + os.urandom(8)
        self._waker: _Waker | None = None
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps(listen_eps))
        conf.insert_json5("connect/endpoints", json.dumps(connect_eps))
        if congestion_control == "drop" and not config:
            # zenoh's defaults hold 2 express samples per priority and make a `put` that finds
            # them unsent wait 1 ms before it drops: longer than two plant ticks, and in netem
            # that wait blocks the thread receiving the other side, whose socket then buffers
            # seconds of samples (seen in compose). 16 slots (zenoh's maximum) absorb a busy
            # moment of the sending thread; past them a sample is dropped within a tenth of a
            # tick, superseded by the next (docs/protocol.md, "zenoh QoS").
            conf.insert_json5("transport/link/tx/queue/size/real_time", "16")
            conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                              str(DROP_WAIT_US))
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
            handler = zenoh.handlers.RingChannel(self._capacity) if on_frame is None else \
                zenoh.handlers.Callback(self._deliver)
            self._sub = self._session.declare_subscriber(self.in_key, handler)
            # a ring: a FIFO that nobody drains would block zenoh's thread when full
            self._matching = self._pub.declare_matching_listener(zenoh.handlers.RingChannel(16))
        except Exception as e:
            self._session.close()
            raise TransportError(f"zenoh link could not declare {self.out_key} / "
                                 f"{self.in_key}: {e}") from e
        _open_links.add(self)
        if self.tls:
            log.info("zenoh %s link: TLS on every link%s", role,
                     " with mutual authentication (mTLS)" if tls_ca and tls_mtls else "")

    def _drain_matching(self) -> bool:
        """Apply pending matching events (peer came or went); return the current state."""
        while (event := self._matching.try_recv()) is not None:
            if event.matching and not self._was_matched:
                if self._matched_once:
                    self.counters.reconnects += 1
                self._matched_once = True
                self.peers += 1
            self._was_matched = event.matching
        return self._was_matched

    @property
    def connected(self) -> bool:
        """True while a subscriber of our key (the peer) is known to zenoh."""
        if self._closed:
            return False
        try:
            self._drain_matching()
            status = self._pub.matching_status
            return bool(getattr(status, "matching", status))
        except Exception:  # session already gone
            return False

    def send(self, frame: bytes) -> bool:
        self._check_outgoing(frame)
        try:
            self._pub.put(frame)
        except Exception as e:  # zenoh raises ZError when the session is closing
            log.info("zenoh %s link: put failed: %s", self.role, e)
            self.counters.dropped += 1
            return False
        self.counters.sent += 1
        return True

    def _take(self, sample: Any) -> bytes | None:
        """The frame in `sample`, or None for a wake-up or a rejected sample."""
        data = sample.payload.to_bytes()
        if data.startswith(self._wake_prefix):
            return None
        try:
            wire.check_framing(data)
        except FrameError:
            self.counters.rejected += 1
            return None
        self.counters.received += 1
        return data

    def _deliver(self, sample: Any) -> None:
        """`on_frame` mode: hand each frame over on zenoh's thread."""
        frame = self._take(sample)
        if frame is not None and self.on_frame is not None:
            self.on_frame(frame)

    def _newest(self, frame: bytes) -> bytes:
        """With newest_only, skip to the newest frame already queued (counting the rest)."""
        if self.newest_only:
            while (sample := self._sub.try_recv()) is not None:
                newer = self._take(sample)
                if newer is not None:
                    self.counters.discarded += 1
                    frame = newer
        return frame

    def _recv(self, timeout_s: float | None) -> bytes | None:
        sub = self._sub
        self._drain_matching()
        while (sample := sub.try_recv()) is not None:
            frame = self._take(sample)
            if frame is not None:
                return self._newest(frame)
        if timeout_s == 0:
            return None
        token = None
        if timeout_s is not None:
            if self._waker is None:
                self._waker = _Waker(self._wake)
            token = self._wake_prefix + self._waker.arm(timeout_s).to_bytes(8, "little")
        try:
            while True:
                try:
                    sample = sub.recv()  # blocks inside zenoh, GIL released
                except Exception as e:  # undeclared: the link is closing
                    log.debug("zenoh recv ended: %s", e)
                    return None
                frame = self._take(sample)
                if frame is not None:
                    return self._newest(frame)
                if token is not None and sample.payload.to_bytes() == token:
                    return None
        finally:
            if self._waker is not None:
                self._waker.disarm()

    def _wake(self, token: int) -> None:
        try:
            self._session.put(self.in_key, self._wake_prefix + token.to_bytes(8, "little"),
                              allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except Exception as e:  # the session is closing
            log.debug("zenoh wake-up put failed: %s", e)

    def _close(self) -> None:
        _open_links.discard(self)
        if self._waker is not None:
            self._waker.stop()
        for entity in (self._matching, self._sub, self._pub):
            try:
                entity.undeclare()
            except Exception as e:  # already undeclared with the session
                log.debug("zenoh undeclare: %s", e)
        self._session.close()


def _close_open_links() -> None:
    for link in list(_open_links):
        link.close()


# zenoh runs a callback subscriber on a non-daemon Python thread that ends only when the
# subscriber is undeclared, and the interpreter joins such threads *before* `atexit` hooks
# run. This link declares no callbacks, but whoever adds one must keep this: links left open
# are closed in `threading._register_atexit` (what concurrent.futures uses for the same
# reason), which runs first; plain atexit stays as the fallback.
_register = getattr(threading, "_register_atexit", None)
if _register is not None:
    _register(_close_open_links)
atexit.register(_close_open_links)

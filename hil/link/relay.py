"""A relay between two Links through a release queue: what netem runs on, over any transport.

One link faces the plant (role "controller": it connects to the plant), the other faces the
controller (role "plant": it listens for it). Every frame that arrives on either is handed
to the core with its arrival time, ``core.on_frame(direction, frame, arrival_ns)`` (frames
from the plant go ``uplink``, from the controller ``downlink``), and what the core releases,
``core.release_due(send, stream=...)``, leaves on the other link. The relay knows no
transport by name; it asks the link class two things:

- `Link.pushes`: the back-end receives on a thread of its own (zenoh, loopback). Each link
  is opened with ``on_frame=``: an arrival is stamped and decided on that thread, and a frame
  that is due already (the uplink in "rtt" mode) is sent from there at once, no hand-off. A
  release thread sends the others at their time: it waits on the queue (woken when an
  earlier frame comes), sleeps to `spin_ns` before the deadline, then spins.
- otherwise the relay pulls (tcp, most plug-ins): one thread does everything, as the TCP
  proxy did: it waits on both links' `Link.wait_fd` at once (`select`, microsecond timeout:
  the next release time minus `spin_ns`), takes what arrived with `recv(0)` (stamped when the
  link returns it), then spins to the first release. A back-end without a `wait_fd` is
  polled every `poll_s`.

On a byte stream (`Link.stream`) the frames of one direction released together go in one
write (`Link.send_many`), as a real link carries a train back to back. Whether a frame was
delivered is what `send` / `send_many` return. A frame the core accepts (a decision, not a
forgery) vouches for its sender (`Link.vouch`: the one-client slot of tcp); frames that fail
the framing are counted by the link and passed on to ``core.rejected``; when a side loses
its peer, what is queued for it is dropped (``core.discard``).
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from hil.link.base import Link, get_link_class, open_link

log = logging.getLogger(__name__)

UPLINK, DOWNLINK = "uplink", "downlink"  # plant -> controller, controller -> plant


class _Clock(Protocol):
    def wall_ns(self) -> int: ...


class _Queue(Protocol):
    def next_ns(self) -> int | None: ...
    def wait(self, timeout_s: float) -> None: ...
    def wake(self) -> None: ...


class Core(Protocol):
    """What the relay needs of its core (`netem.core.NetemCore` is one)."""

    clock: _Clock
    queue: _Queue

    def on_frame(self, direction: str, frame: bytes, arrival_ns: int | None = None) -> Any:
        """Decide on a frame; None drops it unseen (a forgery), else an object with
        ``dropped`` and ``release_ns``."""

    def release_due(self, send: Callable[[str, Any], bool], *, stream: bool = False) -> int:
        """Send what is due: ``send(direction, frame)``, or with `stream`
        ``send(direction, frames)`` for each train of one direction."""

    def rejected(self, n: int = 1) -> None: ...
    def discard(self, direction: str) -> None: ...
    def housekeeping(self) -> None: ...
    def status(self) -> dict[str, Any]: ...


class Relay:
    """Two links of one transport and the release thread between them.

    Parameters
    ----------
    core : Core
    transport : str
        The registry name of both links (`hil.link.available`).
    plant_side, controller_side : dict
        Keyword arguments of `open_link` for the link facing the plant (role "controller",
        e.g. ``connect=``) and the one facing the controller (role "plant", ``listen=``).
    spin_ns : int
        Spin this long before a release instead of sleeping (precision against CPU).
    poll_s : float
        How often a back-end with neither `pushes` nor `wait_fd` is polled.
    """

    def __init__(self, core: Core, transport: str, *, plant_side: dict[str, Any],
                 controller_side: dict[str, Any], spin_ns: int = 200_000,
                 poll_s: float = 0.0005) -> None:
        cls = get_link_class(transport)
        self.core = core
        self.transport = transport
        self.pushes = cls.pushes
        self.stream = cls.stream
        self.spin_ns = int(spin_ns)
        self.poll_s = float(poll_s)
        self._stop = threading.Event()
        self._send: Callable[[str, Any], bool] = self._send_train if self.stream else \
            self._send_one
        # where each direction arrives and where it leaves; a side that is not open yet
        # (a push arrives on the plant side before the other exists) takes nothing
        self._in: dict[str, Link | None] = {UPLINK: None, DOWNLINK: None}
        self._out: dict[str, Link | None] = {UPLINK: None, DOWNLINK: None}
        self._rejected = {UPLINK: 0, DOWNLINK: 0}
        self._connected = {UPLINK: False, DOWNLINK: False}
        plant_opts, ctrl_opts = dict(plant_side), dict(controller_side)
        if self.pushes:
            plant_opts["on_frame"] = self._arrival(UPLINK)
            ctrl_opts["on_frame"] = self._arrival(DOWNLINK)
        self.plant_side = open_link(transport, "controller", **plant_opts)
        self._in[UPLINK] = self._out[DOWNLINK] = self.plant_side
        try:
            self.controller_side = open_link(transport, "plant", **ctrl_opts)
        except Exception:
            self.plant_side.close()
            raise
        self._in[DOWNLINK] = self._out[UPLINK] = self.controller_side

    # -- state -----------------------------------------------------------------------------
    @property
    def plant_connected(self) -> bool:
        return self.plant_side.connected

    @property
    def controller_connected(self) -> bool:
        return self.controller_side.connected

    def stop(self) -> None:
        self._stop.set()
        self.core.queue.wake()

    # -- the hot path ------------------------------------------------------------------------
    def _send_one(self, direction: str, frame: bytes) -> bool:
        link = self._out[direction]
        return link is not None and link.send(frame) is not False

    def _send_train(self, direction: str, frames: Sequence[bytes]) -> bool:
        link = self._out[direction]
        return link is not None and link.send_many(frames) == len(frames)

    def _arrival(self, direction: str) -> Callable[[bytes], None]:
        """The `on_frame` of a pushing link: stamp, decide, send at once what is due."""
        core, wall, links = self.core, self.core.clock.wall_ns, self._in

        def arrived(frame: bytes) -> None:
            arrival = wall()
            if self._stop.is_set():
                return
            try:
                d = core.on_frame(direction, frame, arrival)
                if d is None:
                    return
                link = links[direction]
                if link is not None:
                    link.vouch()
                if not d.dropped and d.release_ns <= wall():
                    core.release_due(self._send, stream=self.stream)  # no hand-off
            except Exception:  # never into the back-end's thread: log it, the relay goes on
                log.exception("relay: %s frame could not be handled", direction)
        return arrived

    def _take(self, direction: str, link: Link) -> None:
        """Hand what arrived on a pulled link to the core, stamped when it came out."""
        frame = link.recv(0)
        if frame is not None:
            core = self.core
            arrival = core.clock.wall_ns()
            vouched = False
            while frame is not None:
                if core.on_frame(direction, frame, arrival) is not None and not vouched:
                    link.vouch()
                    vouched = True
                frame = link.recv(0)
        self._pass_rejected(direction, link)

    def _pass_rejected(self, direction: str, link: Link) -> None:
        rejected = link.counters.rejected
        if rejected != self._rejected[direction]:
            self.core.rejected(rejected - self._rejected[direction])
            self._rejected[direction] = rejected

    def _spin_to(self, t_ns: int) -> None:
        """Sleep until `spin_ns` before `t_ns` (wall ns), then spin, yielding the GIL."""
        wall = self.core.clock.wall_ns
        remaining = t_ns - wall()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) / 1e9)
        while wall() < t_ns:
            time.sleep(0)

    def poll(self) -> int:
        """One pass without waiting: take what arrived, release what is due by the core's
        clock (no spin); how many frames were handled. For a caller with its own loop, and
        tests on a `FakeClock`."""
        if not self.pushes:
            for direction, link in self._in.items():
                self._take(direction, link)
        self._check_links()
        return self.core.release_due(self._send, stream=self.stream)

    # -- bookkeeping -------------------------------------------------------------------------
    def _check_links(self) -> None:
        """Pass on the links' rejections; drop what is queued for a side that lost its peer."""
        for direction in (UPLINK, DOWNLINK):
            self._pass_rejected(direction, self._in[direction])
            out = self._out[direction]
            up = out.connected
            if self._connected[direction] and not up:
                self.core.discard(direction)
            self._connected[direction] = up

    def _status(self, on_status: Callable[[dict[str, Any]], None] | None) -> None:
        self.core.housekeeping()
        self._check_links()
        if on_status is not None:
            on_status(self.core.status() | {"plant_connected": self._connected[DOWNLINK],
                                            "controller_connected": self._connected[UPLINK]})

    # -- the loops ---------------------------------------------------------------------------
    def run(self, duration_s: float = 0.0,
            on_status: Callable[[dict[str, Any]], None] | None = None,
            status_every_s: float = 0.25) -> None:
        """Forward until `stop()` or `duration_s` (0: no limit), then close both links."""
        try:
            if self.pushes:
                self._run_pushed(duration_s, on_status, status_every_s)
            else:
                self._run_pulled(duration_s, on_status, status_every_s)
        finally:
            self.close()

    def _release(self) -> None:
        """The release thread of pushing links."""
        core, wall, queue = self.core, self.core.clock.wall_ns, self.core.queue
        while not self._stop.is_set():
            nxt = queue.next_ns()
            if nxt is None:
                queue.wait(0.05)
                continue
            wait = nxt - wall()
            if wait > self.spin_ns:
                queue.wait((wait - self.spin_ns) / 1e9)  # an earlier frame may come meanwhile
                continue
            while wall() < nxt:
                time.sleep(0)
            core.release_due(self._send, stream=self.stream)

    def _run_pushed(self, duration_s: float, on_status: Any, status_every_s: float) -> None:
        thread = threading.Thread(target=self._release, daemon=True, name="relay-release")
        thread.start()
        end = None if duration_s <= 0 else time.monotonic() + duration_s
        try:
            while not self._stop.is_set():
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                self._stop.wait(status_every_s if remaining is None
                                else min(status_every_s, remaining))
                self._status(on_status)
        finally:
            self.stop()
            thread.join(timeout=2.0)

    def _run_pulled(self, duration_s: float, on_status: Any, status_every_s: float) -> None:
        core, wall, queue = self.core, self.core.clock.wall_ns, self.core.queue
        spin = self.spin_ns
        sides = [(UPLINK, self.plant_side), (DOWNLINK, self.controller_side)]
        fds: dict[int, tuple[str, Link]] = {}
        for direction, link in sides:
            fd = link.wait_fd()
            if fd is not None:
                fds[fd] = (direction, link)
        waitable = len(fds) == len(sides)
        watched = list(fds)
        end = None if duration_s <= 0 else time.monotonic() + duration_s
        next_status = time.monotonic() + status_every_s
        while not self._stop.is_set():
            mono = time.monotonic()
            if end is not None and mono >= end:
                break
            nxt = queue.next_ns()
            timeout = 0.02
            if nxt is not None:
                timeout = min(timeout, max(0.0, (nxt - wall() - spin) / 1e9))
            if waitable:
                readable, _, _ = select.select(watched, [], [], timeout)
                if readable:
                    for fd in readable:
                        self._take(*fds[fd])
                else:  # a quiet moment: connect, accept, back off as each back-end needs
                    for direction, link in sides:
                        self._take(direction, link)
            else:
                if timeout > 0:
                    time.sleep(min(timeout, self.poll_s))
                for direction, link in sides:
                    self._take(direction, link)
            nxt = queue.next_ns()
            if nxt is not None and nxt - wall() <= spin:
                self._spin_to(nxt)
                core.release_due(self._send, stream=self.stream)
            if mono >= next_status:
                next_status = mono + status_every_s
                for direction, link in sides:  # one that was busy servicing
                    self._take(direction, link)
                self._status(on_status)

    def close(self) -> None:
        self.stop()
        for link in (self.plant_side, self.controller_side):
            link.close()

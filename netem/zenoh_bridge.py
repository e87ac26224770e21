"""The zenoh shim: a bridge between the plant's and the controller's key prefixes.

Two zenoh sessions, opened by `hil.link.zenoh_link.ZenohLink` (peer mode, multicast
scouting off, explicit endpoints, CongestionControl.DROP, express, priority REAL_TIME):

- towards the plant, a "controller" link on ``plant_prefix`` that connects to the plant's
  endpoint (``--connect``): it subscribes ``{plant_prefix}/state`` and publishes
  ``{plant_prefix}/command``;
- towards the controller, a "plant" link on ``controller_prefix`` that listens on
  ``--listen``: it publishes ``{controller_prefix}/state`` and subscribes
  ``{controller_prefix}/command``.

The two sessions are not connected to each other, so nothing reaches the other side except
through the shim. In zenoh client mode (``mode="client"``) both sessions are clients of the
router(s) at ``--connect`` instead, and ``--listen`` is not used: the plant and the controller
are clients of the same router, and only their prefixes, which differ, keep them apart.
Arrivals are handed to the core on zenoh's own thread (`ZenohLink(on_frame=...)`),
which sends a frame that is due already at once; one release thread sends the others at their
time (zenoh samples may overtake each other: with independent draws they do, as on a real
reordering network).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from hil.link.zenoh_link import ZenohLink
from netem.core import NetemCore
from netem.scheduler import DOWNLINK, UPLINK

log = logging.getLogger("netem")


class ZenohBridge:
    """The zenoh bridge.

    Parameters
    ----------
    core : NetemCore
    listen : str or list of str
        Endpoint(s) the controller connects to (``tcp/HOST:PORT``).
    connect : str or list of str
        The plant's endpoint(s).
    plant_prefix, controller_prefix : str
        Key prefixes of the plant and of the controller; they must differ.
    spin_ns : int
        Spin this long before a release instead of sleeping.
    mode : {"peer", "client"}
        zenoh session mode: "client" opens both sessions as clients of the router at `connect`.
    """

    def __init__(self, core: NetemCore, listen: str | list[str], connect: str | list[str], *,
                 plant_prefix: str, controller_prefix: str, spin_ns: int = 200_000,
                 mode: str = "peer") -> None:
        from hil.core.errors import ConfigError

        if plant_prefix == controller_prefix:
            raise ConfigError(f"netem: the plant and controller prefixes must differ (both "
                              f"{plant_prefix!r}), or the two sides would talk past the shim")
        self.core = core
        self.spin_ns = int(spin_ns)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # The plant side delivers samples as soon as it exists, before the controller side
        # does: until then they are undeliverable, not an error.
        self._ctrl: ZenohLink | None = None
        self._plant = ZenohLink("controller", connect=connect, prefix=plant_prefix, mode=mode,
                                on_frame=lambda f: self._arrived(UPLINK, f))
        ctrl_side = {"connect": connect} if mode == "client" else {"listen": listen}
        try:
            self._ctrl = ZenohLink("plant", **ctrl_side, prefix=controller_prefix, mode=mode,
                                   on_frame=lambda f: self._arrived(DOWNLINK, f))
        except Exception:
            self._plant.close()
            raise

    def stop(self) -> None:
        self._stop.set()
        self.core.queue.wake()

    def _arrived(self, direction: str, frame: bytes) -> None:
        """A sample arrived (on zenoh's thread): decide; send it now if it is due already."""
        if self._stop.is_set():
            return
        core = self.core
        try:
            d = core.on_frame(direction, frame)
            if d is not None and not d.dropped and d.release_ns <= core.clock.wall_ns():
                core.release_due(self._send)  # no hand-off to the release thread
        except Exception:  # never into zenoh's thread: log it, the shim goes on
            log.exception("netem: %s frame could not be handled", direction)

    def _send(self, direction: str, frame: bytes) -> bool:
        link = self._ctrl if direction == UPLINK else self._plant
        if link is None:
            return False
        before = link.counters.dropped
        link.send(frame)
        return link.counters.dropped == before

    def _release(self) -> None:
        core, clock, queue = self.core, self.core.clock, self.core.queue
        while not self._stop.is_set():
            nxt = queue.next_ns()
            if nxt is None:
                queue.wait(0.05)
                continue
            wait = nxt - clock.wall_ns()
            if wait > self.spin_ns:
                queue.wait((wait - self.spin_ns) / 1e9)  # an earlier frame may come meanwhile
                continue
            while clock.wall_ns() < nxt:
                time.sleep(0)
            core.release_due(self._send)

    def run(self, duration_s: float = 0.0,
            on_status: Callable[[dict[str, Any]], None] | None = None,
            status_every_s: float = 0.25) -> None:
        """Forward until `stop()` or `duration_s` (0: no limit), then close both sessions."""
        self._threads = [threading.Thread(target=self._release, daemon=True,
                                          name="netem-release")]
        for t in self._threads:
            t.start()
        end = None if duration_s <= 0 else time.monotonic() + duration_s
        try:
            while not self._stop.is_set():
                remaining = None if end is None else end - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                self._stop.wait(status_every_s if remaining is None
                                else min(status_every_s, remaining))
                self.core.housekeeping()
                if on_status is not None:
                    on_status(self.core.status() | {
                        "plant_connected": self._plant.connected,
                        "controller_connected": self._ctrl.connected})
        finally:
            self.stop()
            for t in self._threads:
                t.join(timeout=2.0)
            self.close()

    def close(self) -> None:
        self._plant.close()
        self._ctrl.close()

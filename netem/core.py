"""The transport-independent part of the shim: shaper + release queue + counters + recording.

The relay between two links (`hil.link.relay.Relay`, any transport) calls `on_frame` for each
frame that arrives and `release_due(send)` when the first queued frame is due (`stream=True`
on a byte stream: a train of frames leaves in one send); `NetemCore` decides, queues, counts
and records every frame on ``/netem/delay`` (forwarded or dropped) and every configuration
change on ``/events`` (kind ``config_change``).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable
from itertools import groupby
from typing import Any

from hil.core.clock import Clock, SystemClock
from hil.core.errors import ConfigError
from hil.core.rt import Histogram
from hil.protocol import wire
from hil.recording.events import EventLog
from netem.scheduler import DIRECTIONS, Decision, ReleaseQueue, Shaper

log = logging.getLogger("netem")

#: ``send(direction, frame) -> delivered``; with ``stream=True`` the second argument is the
#: list of frames of one train
Send = Callable[[str, Any], bool]
CONTROL_KEYS = ("delay", "loss", "order", "split", "partition_s", "get")


class NetemCore:
    """Decisions, queue, counters and the recording of one shim.

    Parameters
    ----------
    shaper : Shaper
    clock : Clock, optional
        Its ``wall_ns`` stamps arrivals and releases (the plant's stamps are wall clock).
    recorder : hil.recording.Recorder, optional
    """

    def __init__(self, shaper: Shaper, *, clock: Clock | None = None,
                 recorder: Any | None = None, key: bytes | None = None) -> None:
        self.shaper = shaper
        self.key = key  # with the session key, forged frames go no further than the shim
        self.clock = clock or SystemClock()
        self.recorder = recorder
        self.queue = ReleaseQueue()
        self.counters: dict[str, int] = {"received": 0, "forwarded": 0, "dropped": 0, "lost": 0,
                                         "partitioned": 0, "undeliverable": 0, "rejected": 0,
                                         "forged": 0, "config_changes": 0}
        self.per_direction = {d: {"forwarded": 0, "dropped": 0} for d in DIRECTIONS}
        self.release_error = Histogram()  # fixed memory; every release is in the recording
        self._lock = threading.Lock()
        self._record_seq = 0
        # A ring topic has one writer: frames are recorded from zenoh's threads and the release
        # thread alike, so each write happens under the lock.
        ch = recorder.channel if recorder is not None else None
        self._rec_delay = ch("/netem/delay").write if ch else None
        #: netem's events (every kind at WARNING: a change of the link is worth seeing)
        self.event = EventLog("netem", self.clock.wall_ns, recorder, log, warn=None,
                              threadsafe=True)

    # -- frames --------------------------------------------------------------------------------
    def on_frame(self, direction: str, frame: bytes,
                 arrival_ns: int | None = None) -> Decision | None:
        """A frame arrived: decide, then queue it or record its drop. None: a forged frame
        (the tag does not match the session key), counted and dropped before any draw."""
        if self.key is not None and not wire.authentic(frame, self.key):
            with self._lock:
                self.counters["forged"] += 1
                n = self.counters["forged"]
            if n & (n - 1) == 0:
                log.warning("netem: %d %s frame(s) without a valid tag dropped", n, direction)
            return None
        arrival = self.clock.wall_ns() if arrival_ns is None else arrival_ns
        d = self.shaper.decide(direction, frame, arrival)
        with self._lock:
            self.counters["received"] += 1
        if d.dropped:
            self._dropped(d, d.dropped)
        else:
            self.queue.push(d, frame)
        return d

    def rejected(self, n: int = 1) -> None:
        """Count bytes that were not a frame (a garbage run)."""
        with self._lock:
            self.counters["rejected"] += n

    def release_due(self, send: Send, *, stream: bool = False) -> int:
        """Send every frame whose release time has come; returns how many were handled.

        Every frame of the batch goes out before any is counted or recorded, so the last
        frame of a train (a fifo process releases the commands a long draw held back all
        at once) does not wait for the bookkeeping of those ahead of it. On a byte stream
        (`stream`, TCP) the frames of one direction leave in one `send(direction, frames)`
        (a list; `hil.link.Link.send_many`), as a real link carries a train back to back:
        per-frame sends made the 8th frame of a train leave 120 µs late at the median."""
        wall = self.clock.wall_ns
        items = self.queue.pop_due(wall())
        if not items:
            return 0
        done: list[tuple[Decision, int, bool]] = []
        if stream:
            for direction, run in groupby(items, key=lambda item: item[0].direction):
                train = list(run)
                ok = send(direction, [frame for _, frame in train])
                t = wall()
                done.extend((d, t, ok) for d, _ in train)
        else:
            for d, frame in items:
                ok = send(d.direction, frame)
                done.append((d, wall(), ok))
        for d, t, ok in done:
            if ok:
                with self._lock:
                    self.counters["forwarded"] += 1
                    self.per_direction[d.direction]["forwarded"] += 1
                    self.release_error.add(t - d.release_ns)
                self._record(d, t, False, "")
            else:
                self._dropped(d, "undeliverable")
        return len(items)

    def discard(self, direction: str) -> None:
        """Drop everything queued for one direction (its receiver went away)."""
        for d, _ in self.queue.drop_direction(direction):
            self._dropped(d, "undeliverable")

    def _dropped(self, d: Decision, reason: str) -> None:
        key = {"loss": "lost", "partition": "partitioned"}.get(reason, reason)
        with self._lock:
            self.counters["dropped"] += 1
            self.counters[key] += 1
            self.per_direction[d.direction]["dropped"] += 1
        self._record(d, d.arrival_ns, True, reason)

    def _record(self, d: Decision, released_ns: int, dropped: bool, reason: str) -> None:
        if self._rec_delay is None:
            return
        with self._lock:
            self._record_seq += 1
            self._rec_delay(self._record_seq, released_ns, d.direction, d.frame_seq,
                            d.arrival_ns, released_ns, d.delay_s, dropped, reason, d.release_ns,
                            d.drawn_s, d.anchor_ns)

    # -- control -------------------------------------------------------------------------------
    def apply(self, message: dict[str, Any]) -> dict[str, Any]:
        """Apply one control message (see docs/netem.md); returns the current configuration.

        Raises
        ------
        ConfigError
            An unknown key or a bad value; nothing is changed then.
        """
        if not isinstance(message, dict) or not message:
            raise ConfigError(f"control message {message!r} is not a non-empty JSON object")
        unknown = sorted(set(message) - set(CONTROL_KEYS))
        if unknown:
            raise ConfigError(f"unknown control key(s) {unknown} (known: "
                              f"{', '.join(CONTROL_KEYS)})")
        partition = message.get("partition_s")
        if partition is not None and (isinstance(partition, bool) or not isinstance(
                partition, int | float) or not math.isfinite(partition) or partition < 0):
            raise ConfigError(f"partition_s={partition!r} must be a non-negative number")
        settings = {k: message[k] for k in ("delay", "loss", "order", "split") if k in message}
        for k, v in settings.items():
            if not isinstance(v, str | int | float) or isinstance(v, bool):
                raise ConfigError(f"{k}={v!r} must be a spec string")
            settings[k] = v if k == "split" else str(v)
        changed = bool(settings) or partition is not None
        if settings:
            self.shaper.configure(**settings)
        now = self.clock.wall_ns()
        if partition is not None:
            self.shaper.partition(float(partition), now)
        config = self.shaper.snapshot(now)
        if changed:
            with self._lock:
                self.counters["config_changes"] += 1
            change = dict(settings)
            if partition is not None:
                change["partition_s"] = partition
            self.event("config_change", json.dumps({"change": change, "config": config}))
        return config

    # -- reporting -----------------------------------------------------------------------------
    def housekeeping(self) -> None:
        """A few times a second: restart a recorder process that died."""
        poll = getattr(self.recorder, "poll", None)
        if poll is not None and poll():
            self.event("recorder_restart", "the recorder process died; restarted")

    def status(self) -> dict[str, Any]:
        with self._lock:
            c = dict(self.counters)
        return {"node": "netem", "forwarded": c["forwarded"], "dropped": c["dropped"],
                "in_flight": len(self.queue), "rejected": c["rejected"],
                "delay_model": self.shaper.delay_spec,
                "loss_model": self.shaper.config["loss"],
                "partition_left_s": self.shaper.snapshot(self.clock.wall_ns())[
                    "partition_left_s"]}

    def summary(self) -> dict[str, Any]:
        with self._lock:
            c = dict(self.counters)
            per = {k: dict(v) for k, v in self.per_direction.items()}
            err = self.release_error

        def pct(q: float) -> float | None:
            return err.percentile_us(q)

        return c | {"in_flight": len(self.queue), "per_direction": per,
                    "release_error_us": {"p50": pct(50), "p99": pct(99), "max": pct(100)},
                    "config": self.shaper.snapshot()}

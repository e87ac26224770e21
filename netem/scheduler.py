"""What the shim does to each frame, independent of the transport: the shaper and the
release queue (docs/netem.md).

`Shaper.decide(direction, frame, arrival_ns)` returns a `Decision`: dropped (loss model,
partition) or released at a scheduled wall-clock time. Two ways to apply the round-trip model
(`split`):

- ``"rtt"`` (default): the uplink is forwarded at once and each COMMAND is released at
  ``echo_stamp_ns + d - lead`` with ``d`` drawn from the round-trip model, where
  ``echo_stamp_ns`` is the plant's own stamp of the sample the command answers. The RTT the
  plant measures is then ``d`` whatever the controller waited (as long as the command reaches
  the shim before its release time). ``lead`` is what lies between the release and the
  plant's reading of the command (the hop, the plant's receive path, its tick): with
  ``adapt_lead`` the shim measures it from what it forwards, in the plant's own clock. Each
  STATE says which command the plant applies (``applied_seq``) and when (``stamp_ns``), so
  for a command released on time, ``stamp - (echo_stamp + d - lead)`` is that latency; the
  lead is the median of the last `LEAD_WINDOW`, updated every `LEAD_EVERY`. Needs the shim
  and the plant to share a clock (one host, or containers on one host).
- a fraction ``f`` in [0, 1]: `DelayModel.split(f)` gives an uplink and a downlink model
  (gamma shapes that add up), each direction drawn on its own from its arrival time.

Order (`order`): a process spec of `hil.channel.parse_process` (``independent``,
``ar1:tau=S``, ``hold:tau=S``, ``fifo``) or ``auto``: ``fifo`` on a link that keeps order
(TCP), ``independent`` on one that may reorder (zenoh). Every process is fed the real anchor
times (in "rtt" mode the echo stamp of each COMMAND, else the arrival), so ``fifo``'s
released delays have exactly the model's law whatever the controller's rate: netem needs to
know nothing about the controller. A link that keeps order also never releases a frame
before the one ahead of it in the same direction (``max(release, previous release)``), which
is what distorts the other modes on TCP.

Times are integer wall-clock nanoseconds (the plant's stamps are wall clock).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import struct
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.channel import (
    DEFAULT_DELAY_SPEC,
    DelayModel,
    DelayProcess,
    LossModel,
    parse_delay,
    parse_loss,
    parse_process,
    parse_split,
    resolve_order,
)
from hil.core.errors import ConfigError, FrameError
from hil.link.relay import DOWNLINK, UPLINK  # the relay names the directions
from hil.protocol import wire

log = logging.getLogger("netem")

DIRECTIONS = (UPLINK, DOWNLINK)
_SEQ = struct.Struct("<I")
_OFFSET = {name: off for off, _, _, name in wire.layout(wire.FrameType.STATE)}
_STATE_SIZE = wire.FRAME_SIZES[wire.FrameType.STATE]
_STAMP, _APPLIED = struct.Struct("<q"), struct.Struct("<I")
LEAD_WINDOW = 512  # latencies the adaptive lead is the median of
LEAD_EVERY = 64    # new latencies between two updates of the lead
# The lead never exceeds this: past it a command could not reach the shim in time for the
# model's 10 ms minimum round trip; the paper's link measures 0.2-0.8 ms here.
LEAD_MAX_NS = 5_000_000
_AIMS = 4096       # commands released on time whose application is still awaited


def frame_seq(frame: bytes) -> int:
    """The sequence number in a frame's header (0 if the frame is too short to carry one)."""
    return _SEQ.unpack_from(frame, 8)[0] if len(frame) >= 12 else 0


@dataclass
class Decision:
    """What the shaper decided for one frame.

    Attributes
    ----------
    direction : {"uplink", "downlink"}
        uplink = plant → controller (STATE), downlink = controller → plant (COMMAND).
    frame_seq : int
        The frame's own sequence number.
    arrival_ns, release_ns : int
        When the frame reached the shim and when it is scheduled to leave (wall ns).
    delay_s : float
        ``(release_ns - arrival_ns) / 1e9``: the one-way delay the shim adds.
    drawn_s : float
        The delay drawn from the model (in "rtt" mode the round trip it aims at).
    anchor_ns : int
        The time the draw is added to: the arrival, or in "rtt" mode the echo stamp.
    dropped : str
        "" if the frame goes through, else why not ("loss", "partition").
    """

    direction: str
    frame_seq: int
    arrival_ns: int
    release_ns: int
    delay_s: float
    drawn_s: float
    anchor_ns: int
    dropped: str = ""


@dataclass
class _Direction:
    model: DelayModel
    process: DelayProcess | None  # None: no delay at all (the uplink in "rtt" mode)
    loss: Any
    epoch_ns: int | None = None  # the first anchor: process times are seconds after it
    last_t: float = -math.inf


class Shaper:
    """Per-frame decisions of the shim; thread-safe, reconfigurable while running.

    Parameters
    ----------
    delay : str
        Round-trip delay model spec (docs/delay-models.md).
    loss : str
        Loss model spec, applied to each direction on its own.
    order : str
        ``auto`` or a process spec (see the module docstring).
    split : str or float
        ``"rtt"`` or the uplink fraction.
    keeps_order : bool
        The transport delivers in order (TCP): never release a frame before its predecessor.
    seed : int
        Seeds every draw (each reconfiguration draws new, reproducible streams).
    lead_s : float
        "rtt" mode: release this much earlier than ``echo + d`` (half the plant tick centres
        the plant's rounding of arrivals up to its next tick); with `adapt_lead` the start.
    adapt_lead : bool
        "rtt" mode: measure the lead from the STATEs (see the module docstring).
    """

    def __init__(self, delay: str = DEFAULT_DELAY_SPEC, loss: str = "none", order: str = "auto",
                 split: str | float = "rtt", *, keeps_order: bool, seed: int = 0,
                 lead_s: float = 0.0, adapt_lead: bool = False) -> None:
        self.keeps_order = keeps_order
        if lead_s < 0 or not math.isfinite(lead_s):
            raise ConfigError(f"lead {lead_s!r} s must be a non-negative number")
        self.lead_ns = int(round(lead_s * 1e9))
        self.adapt_lead = adapt_lead
        self.lead_samples = 0  # latencies measured so far
        self._latency = np.zeros(LEAD_WINDOW, dtype=np.int64)
        self._aims: dict[int, tuple[int, int]] = {}  # command seq -> (echo + d, lead used)
        self._last_applied = 0
        self._seeds = np.random.SeedSequence(seed)
        self._lock = threading.Lock()
        self._last_release = dict.fromkeys(DIRECTIONS, 0)
        self.partition_until_ns = 0
        self._dirs: dict[str, _Direction] = {}
        self.config: dict[str, Any] = {}
        self.configure(delay=delay, loss=loss, order=order, split=split)

    # -- configuration -------------------------------------------------------------------------
    def _process(self, model: DelayModel, order: str,
                 seed: np.random.SeedSequence) -> DelayProcess:
        return parse_process(resolve_order(order, model, keeps_order=self.keeps_order), model,
                             seed)

    def configure(self, *, delay: str | None = None, loss: str | None = None,
                  order: str | None = None, split: str | float | None = None) -> dict[str, Any]:
        """Change any of the settings (None: keep). Validates everything before changing
        anything; returns the new `config`. Raises `ConfigError` naming a bad value."""
        cfg = dict(self.config)
        model = parse_delay(delay if delay is not None else cfg["delay"])
        loss_model: LossModel = parse_loss(loss if loss is not None else cfg["loss"])
        order = (order if order is not None else cfg["order"]).strip()
        split = parse_split(split if split is not None else cfg["split"])
        seeds = self._seeds.spawn(4)
        dirs: dict[str, _Direction] = {}
        if split == "rtt":
            proc = self._process(model, order, seeds[1])
            dirs[UPLINK] = _Direction(parse_delay("const:0"), None, loss_model.process(seeds[2]))
            dirs[DOWNLINK] = _Direction(model, proc, loss_model.process(seeds[3]))
        else:
            up, down = model.split(float(split))
            for i, (d, m) in enumerate(((UPLINK, up), (DOWNLINK, down))):
                dirs[d] = _Direction(m, self._process(m, order, seeds[i]),
                                     loss_model.process(seeds[2 + i]))
        new = {"delay": model.spec, "loss": loss_model.spec, "order": order, "split": split,
               "lead": "auto" if self.adapt_lead else self.lead_ns / 1e9,
               "uplink_delay": dirs[UPLINK].model.spec,
               "downlink_delay": dirs[DOWNLINK].model.spec,
               "downlink_process": dirs[DOWNLINK].process.mode  # type: ignore[union-attr]
               if dirs[DOWNLINK].process else "none",
               "keeps_order": self.keeps_order}
        with self._lock:
            self._dirs = dirs
            self.config = new
        return self.snapshot()

    def partition(self, duration_s: float, now_ns: int) -> None:
        """Drop every frame, both ways, for the next `duration_s` seconds."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ConfigError(f"partition_s={duration_s!r} must be a non-negative number")
        with self._lock:
            self.partition_until_ns = now_ns + int(round(duration_s * 1e9))

    def snapshot(self, now_ns: int | None = None) -> dict[str, Any]:
        """The current settings (and the partition's remaining time)."""
        with self._lock:
            cfg = dict(self.config)
            until = self.partition_until_ns
            cfg["lead_s"] = self.lead_ns / 1e9
        if now_ns is not None:
            cfg["partition_left_s"] = max(0, until - now_ns) / 1e9
        return cfg

    @property
    def delay_spec(self) -> str:
        return str(self.config["delay"])

    # -- one frame -----------------------------------------------------------------------------
    def decide(self, direction: str, frame: bytes, arrival_ns: int) -> Decision:
        """Decide the fate of one frame that reached the shim at `arrival_ns` (wall ns)."""
        seq = frame_seq(frame)
        with self._lock:
            if self.adapt_lead and direction == UPLINK:
                self._observe(frame)
            d = self._dirs[direction]
            anchor = arrival_ns
            if direction == DOWNLINK and self.config["split"] == "rtt":
                anchor = _echo_stamp(frame, arrival_ns)
            if d.process is None:
                drawn = 0.0
                target = arrival_ns
            else:
                if d.epoch_ns is None:
                    d.epoch_ns = anchor
                # Seconds since the first anchor: float seconds since 1970 resolve only
                # 0.24 us, and the process's law depends on the gaps.
                t = (anchor - d.epoch_ns) / 1e9
                if d.process.mode != "fifo":  # fifo takes an anchor before the latest itself
                    t = max(t, d.last_t)
                    d.last_t = t
                drawn = d.process.next(t)
                target = anchor + int(round(drawn * 1e9))
                if anchor != arrival_ns:
                    target -= self.lead_ns
            lost = d.loss.next()  # drawn for every frame: the loss sequence does not shift
            reason = ("partition" if arrival_ns < self.partition_until_ns
                      else "loss" if lost else "")
            release = max(target, arrival_ns)
            if not reason and self.keeps_order:
                release = max(release, self._last_release[direction])
                self._last_release[direction] = release
            if self.adapt_lead and anchor != arrival_ns and not reason and release == target:
                if len(self._aims) >= _AIMS:  # oldest first: dicts keep insertion order
                    del self._aims[next(iter(self._aims))]
                self._aims[seq] = (target + self.lead_ns, self.lead_ns)
        return Decision(direction, seq, arrival_ns, release, (release - arrival_ns) / 1e9,
                        drawn, anchor, reason)


    def _observe(self, frame: bytes) -> None:
        """A STATE on its way up: if it shows a command applied that was released on time,
        one more latency from release to the plant's reading (under the lock)."""
        if len(frame) != _STATE_SIZE or frame[3] != wire.FrameType.STATE:
            return
        applied = _APPLIED.unpack_from(frame, _OFFSET["applied_seq"])[0]
        if applied == self._last_applied:
            return
        self._last_applied = applied
        aim = self._aims.pop(applied, None)
        if aim is None:
            return
        stamp = _STAMP.unpack_from(frame, _OFFSET["stamp_ns"])[0]
        self._latency[self.lead_samples % LEAD_WINDOW] = stamp - aim[0] + aim[1]
        self.lead_samples += 1
        if self.lead_samples % LEAD_EVERY == 0:
            n = min(self.lead_samples, LEAD_WINDOW)
            lead = int(np.median(self._latency[:n]))
            self.lead_ns = min(max(lead, 0), LEAD_MAX_NS)


def _echo_stamp(frame: bytes, default: int) -> int:
    """The echo stamp of a COMMAND (the plant's stamp of the sample it answers), else
    `default` (a frame that does not decode, a HELLO, a command with no echo yet)."""
    try:
        f = wire.decode(frame, verify=False)
    except FrameError:
        return default
    if isinstance(f, wire.Command) and f.echo_seq != 0 and 0 < f.echo_stamp_ns <= default:
        return f.echo_stamp_ns
    return default


class ReleaseQueue:
    """Frames waiting for their release time; thread-safe. `pop_due` returns them in release
    order (ties in arrival order, so a FIFO direction stays FIFO)."""

    def __init__(self) -> None:
        # (release_ns, arrival order, decision, frame): tuples compare in C, so popping a
        # train of 100 frames costs ~40 µs where a dataclass's generated __lt__ cost ~100 µs.
        # One list for the queue's life (changed in place), so no caller holds a stale one.
        self._heap: list[tuple[int, int, Decision, bytes]] = []
        self._count = itertools.count()
        self._cond = threading.Condition(threading.Lock())

    def push(self, decision: Decision, frame: bytes) -> None:
        # Wake a waiting release thread only when its next release moved earlier, to a time
        # still ahead (a frame due at arrival is released by whoever pushed it): at 2 kHz a
        # wake-up per frame cost the shim's thread switches for nothing.
        item = (decision.release_ns, next(self._count), decision, frame)
        with self._cond:
            heapq.heappush(self._heap, item)
            if self._heap[0] is item and decision.release_ns > decision.arrival_ns:
                self._cond.notify()

    def next_ns(self) -> int | None:
        """Release time of the first frame, None if empty."""
        heap = self._heap
        return heap[0][0] if heap else None

    def pop_due(self, now_ns: int) -> list[tuple[Decision, bytes]]:
        out = []
        pop = heapq.heappop
        with self._cond:
            heap = self._heap
            while heap and heap[0][0] <= now_ns:
                _, _, decision, frame = pop(heap)
                out.append((decision, frame))
        return out

    def drop_direction(self, direction: str) -> list[tuple[Decision, bytes]]:
        """Remove every frame of one direction (its peer is gone)."""
        with self._cond:
            gone = [(i[2], i[3]) for i in self._heap if i[2].direction == direction]
            self._heap[:] = [i for i in self._heap if i[2].direction != direction]
            heapq.heapify(self._heap)
        return gone

    def wait(self, timeout_s: float) -> None:
        """Wait until something is pushed or `timeout_s` passes."""
        with self._cond:
            self._cond.wait(timeout_s)

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._heap)

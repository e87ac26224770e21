"""The plant node's loop: the emulated real-time board.

Every tick (0.5 ms, absolute deadlines): take every command that arrived (each one that echoes
a sample gives an RTT), keep the newest valid one (zero-order hold), run the watchdog, read the
driver, write the valve command to it, publish the sample, and record. Recording only queues
(hil.recording); the file work happens on the recorder's thread.

Commands that never reach the valve, each counted by reason: undecodable frames (hil.wire), an
echo of a sample this plant never sent or sent too long ago (stale), commands of a controller
other than the one driving the plant (not_owner), and commands older than the newest one
applied. The watchdog closes the valve when no valid command arrived for `plant.watchdog_s`,
and opens it again when commands return.

One controller drives the plant at a time (docs/protocol.md, "Who drives the plant"): the first
valid command makes its `controller_id` the owner; the owner's lapse (the watchdog tripping)
frees the plant for the next one. A second controller is refused, counted and logged.
"""

from __future__ import annotations

import json
import logging
import random
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil import wire
from hil.clock import Clock
from hil.config import SessionConfig
from hil.errors import FrameVersionError
from hil.rt import Histogram, Ticker
from hil.transport import Link
from plant_node.driver import PlantDriver

log = logging.getLogger("plant_node")

_RING = 1 << 14  # stamps of the last 16384 samples (8 s at 2 kHz): what an echo may refer to


@dataclass
class PlantStats:
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    # Fixed memory however long the node runs (the per-tick values are in the recording).
    lateness: Histogram = field(default_factory=Histogram)
    compute: Histogram = field(default_factory=Histogram)
    rtt: Histogram = field(default_factory=Histogram)
    recent_lateness_ns: deque[int] = field(default_factory=lambda: deque(maxlen=2000))
    recent_rtt_s: deque[float] = field(default_factory=lambda: deque(maxlen=1000))
    last_rtt_s: float | None = None
    commands: int = 0  # COMMAND frames decoded, valid or not
    accepted: int = 0  # of those, the ones that passed every check (the newest is applied)
    rejected: Counter[str] = field(default_factory=Counter)
    watchdog_trips: int = 0
    owners: int = 0  # how many times a controller took the plant over

    def summary(self) -> dict[str, Any]:
        lat, comp = self.lateness, self.compute
        return {"ticks": self.ticks, "overruns": self.overruns, "skipped": self.skipped,
                "lateness_us": {"p50": lat.percentile_us(50), "p99": lat.percentile_us(99),
                                "p99.9": lat.percentile_us(99.9), "max": lat.percentile_us(100)},
                "compute_us": {"p50": comp.percentile_us(50), "p99": comp.percentile_us(99)},
                "commands": self.commands, "accepted": self.accepted,
                "rejected": dict(self.rejected),
                "rtt_n": self.rtt.count,
                "rtt_mean_s": self.rtt.mean_ns / 1e9 if self.rtt.count else None,
                "watchdog_trips": self.watchdog_trips, "owners": self.owners}


class PlantNode:
    """One plant: a driver behind a link, on a clock. `run()` loops; `tick()` is one tick."""

    def __init__(self, session: SessionConfig, link: Link, driver: PlantDriver, clock: Clock,
                 *, recorder: Any | None = None, key: bytes | None = None,
                 spin_ns: int = 0) -> None:
        self.session, self.link, self.driver, self.clock = session, link, driver, clock
        self.recorder = recorder
        self.key = key
        self.period_ns = int(round(session["plant.tick_s"] * 1e9))
        self.watchdog_ns = int(round(session["plant.watchdog_s"] * 1e9))
        self.stale_ns = 5 * self.watchdog_ns
        self.publish_every = max(1, session["plant.publish_every"])
        self.max_overruns = session["plant.max_overruns"]
        self.session_id = random.SystemRandom().randrange(1, 1 << 32)
        self.decoder = wire.Decoder(key, session=None)
        self.stats = PlantStats()
        self.ticker = Ticker(self.period_ns, clock, spin_ns=spin_ns)
        self._stamps = np.zeros(_RING, dtype=np.int64)
        self._seq = 0
        self._u = 0.0
        self._cmd_seq = 0
        self._last_valid_ns = clock.monotonic_ns()
        self._tripped = True  # no controller yet: the valve starts closed
        self._event_seq = 0
        self._stop = False
        self._last_position = float("nan")
        self._hello_seq = 0
        self._versions_seen: set[int] = set()
        self._owner = 0  # controller_id whose commands the valve applies (0: none)
        self._refused: set[int] = set()  # ids already logged as refused (bounded)
        self._free_since = 0  # seq of the first sample that showed the plant free (0: start)

    # -- recording helpers --------------------------------------------------------------------
    def _record(self, topic: str, message: dict[str, Any], stamp_ns: int, seq: int) -> None:
        if self.recorder is not None:
            self.recorder.write(topic, message, publish_time_ns=stamp_ns, sequence=seq)

    def _event(self, kind: str, detail: str, count: int = 1) -> None:
        self._event_seq += 1
        stamp = self.clock.wall_ns()
        warn = kind in {"watchdog_trip", "overrun", "controller_refused"}
        (log.warning if warn else log.info)("%s: %s", kind, detail)
        self._record("/events", {"seq": self._event_seq, "stamp_ns": stamp, "source": "plant",
                                 "kind": kind, "detail": detail, "count": count},
                     stamp, self._event_seq)

    # -- the loop -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop = True

    def run(self, duration_s: float, *, on_status: Any = None,
            status_every: int = 500) -> PlantStats:
        """Tick until `duration_s` has passed (0: until `stop()`), then close the valve.

        `on_status(dict)` is called every `status_every` ticks (the live view of `hil lab`)."""
        end = None if duration_s <= 0 else self.clock.monotonic_ns() + int(duration_s * 1e9)
        try:
            while not self._stop and (end is None or self.clock.monotonic_ns() < end):
                self.tick()
                if on_status is not None and self.stats.ticks % status_every == 0:
                    on_status(self.status())
                if self.max_overruns and self.stats.overruns >= self.max_overruns:
                    self._event("overrun", f"stopping after {self.stats.overruns} overruns")
                    break
        finally:
            self.driver.safe_state()
            self._event("stats", json.dumps(self.stats.summary() | {
                "link": self.link.counters.as_dict()}))
        return self.stats

    def status(self) -> dict[str, Any]:
        """A snapshot for a live view: cheap, from the counters the loop keeps anyway."""
        s = self.stats
        # From the short recent windows: this runs inside the tick loop, and a whole-run
        # histogram's percentile walks 20,000 bins in Python (about a millisecond).
        recent = np.asarray(s.recent_lateness_ns, dtype=float)
        rtts = np.asarray(s.recent_rtt_s, dtype=float)
        return {"node": "plant", "ticks": s.ticks, "position_m": self._last_position,
                "valve": self._u, "watchdog": self._tripped, "overruns": s.overruns,
                "lateness_p99_us": float(np.percentile(recent, 99)) / 1e3 if recent.size
                else None,
                "rtt_s": s.last_rtt_s,
                "rtt_p99_s": float(np.percentile(rtts, 99)) if rtts.size else None,
                "rejected": sum(s.rejected.values()),
                "recorder_dropped": self.recorder.stats.total_dropped if self.recorder
                else 0}

    def tick(self) -> None:
        if self._hello_seq == 0:
            self._hello()  # announce the session on start (protocol.md, "Session start")
        t = self.ticker.wait()
        clock, stats = self.clock, self.stats
        now_wall = clock.wall_ns()
        self._receive(now_wall, t.woke_ns)
        # watchdog
        status = 0
        if t.woke_ns - self._last_valid_ns > self.watchdog_ns:
            if not self._tripped:
                self._tripped = True
                stats.watchdog_trips += 1
                self._event("watchdog_trip", f"no valid command for "
                                             f"{(t.woke_ns - self._last_valid_ns) / 1e6:.1f} ms")
            self._u = 0.0
            if self._owner:
                self._event("owner_released", f"controller {self._owner:08x} lapsed")
                self._owner = 0
                self._free_since = wire.next_seq(self._seq)  # this tick's sample says so
        if self._tripped:
            status |= wire.STATUS_WATCHDOG
        reading = self.driver.read(t.woke_ns, self.period_ns)
        self._last_position = reading.position_m
        self.driver.write(t.woke_ns, self.period_ns, self._u)
        status |= reading.status
        self._seq = wire.next_seq(self._seq)
        seq = self._seq
        self._stamps[seq % _RING] = now_wall
        if stats.ticks % self.publish_every == 0:
            frame = wire.State(seq=seq, stamp_ns=now_wall, position_m=reading.position_m,
                               status=status, applied_seq=self._cmd_seq,
                               velocity_m_s=reading.velocity_m_s,
                               load_pressure_pa=reading.load_pressure_pa,
                               spool=reading.spool, valve_applied=self._u,
                               session=self.session_id, owner=self._owner)
            self.link.send(frame.encode(self.key))
        self._record("/plant/state", {
            "seq": seq, "stamp_ns": now_wall, "position_m": reading.position_m,
            "velocity_m_s": reading.velocity_m_s, "load_pressure_pa": reading.load_pressure_pa,
            "spool": reading.spool, "valve_command": self._u, "status": status,
            "command_seq": self._cmd_seq or -1}, now_wall, seq)
        done = clock.monotonic_ns()
        compute = done - t.woke_ns
        overrun = done > t.deadline_ns + self.period_ns
        stats.ticks += 1 + t.skipped
        stats.skipped += t.skipped
        if overrun or t.skipped:
            stats.overruns += 1
            n = stats.overruns
            if n & (n - 1) == 0:  # warn at the 1st, 2nd, 4th, … overrun: counted, not spam
                self._event("overrun", f"tick {t.index}: {compute / 1e3:.0f} us compute, "
                                       f"{t.lateness_ns / 1e3:.0f} us late, {t.skipped} "
                                       f"skipped", n)
        stats.lateness.add(t.lateness_ns)
        stats.compute.add(compute)
        stats.recent_lateness_ns.append(t.lateness_ns)
        self._record("/plant/timing", {
            "seq": seq, "stamp_ns": now_wall, "lateness_ns": t.lateness_ns,
            "compute_ns": compute, "overrun": bool(overrun or t.skipped),
            "overruns_total": stats.overruns}, now_wall, seq)

    def _receive(self, now_wall: int, now_mono: int) -> None:
        newest: wire.Command | None = None
        while (data := self.link.recv(0)) is not None:
            frame = self.decoder.try_decode(data)
            if frame is None:
                err = self.decoder.last_error
                if isinstance(err, FrameVersionError) and err.peer_version not in \
                        self._versions_seen:
                    self._versions_seen.add(err.peer_version)
                    self._event("version_mismatch", f"peer speaks protocol "
                                f"v{err.peer_version}, this plant v{wire.VERSION}")
                    self._hello()
                self._reject(err.reason if err else "decode")
                continue
            if isinstance(frame, wire.Hello):
                self._hello()  # the answer tells the controller our session id (protocol.md)
                continue
            if not isinstance(frame, wire.Command):
                self._reject("unexpected_type")
                continue
            self.stats.commands += 1
            echo_ok = (frame.echo_seq != 0
                       and self._stamps[frame.echo_seq % _RING] == frame.echo_stamp_ns)
            if echo_ok:
                rtt = (now_wall - frame.echo_stamp_ns) / 1e9
                self.stats.rtt.add(now_wall - frame.echo_stamp_ns)
                self.stats.last_rtt_s = rtt
                self.stats.recent_rtt_s.append(rtt)
                self._record("/link/rtt", {"seq": frame.echo_seq, "stamp_ns": now_wall,
                                           "rtt_s": rtt, "command_seq": frame.seq},
                             now_wall, frame.seq)
            if frame.session != self.session_id:
                self._reject("session")
                continue
            if not echo_ok or now_wall - frame.echo_stamp_ns > self.stale_ns:
                self._reject("stale")
                continue
            if frame.controller_id != self._owner and not self._claim(frame.controller_id,
                                                                      frame.echo_seq):
                continue
            if self._cmd_seq and not wire.seq_newer(frame.seq, self._cmd_seq):
                self._reject("out_of_order")
                continue
            self.stats.accepted += 1
            if newest is None or wire.seq_newer(frame.seq, newest.seq):
                newest = frame
        if newest is not None:
            self.link.vouch()
            self._u = newest.u
            self._cmd_seq = newest.seq
            self._last_valid_ns = now_mono
            if self._tripped:
                self._tripped = False
                self._event("watchdog_clear", f"commands resumed (seq {newest.seq})")

    def _claim(self, controller_id: int, echo_seq: int) -> bool:
        """A valid command from a controller that is not the owner: it takes the plant over
        if nobody drives it and it answers a sample that showed the plant free, else it is
        refused (counted, and logged once per controller)."""
        if not self._owner:
            if self._free_since and echo_seq != self._free_since and \
                    not wire.seq_newer(echo_seq, self._free_since):
                # Computed before the controller could see the valve closed: it would start
                # from the old opening, not bumplessly from the safe state.
                self._reject("early_claim")
                return False
            self._owner, self._cmd_seq = controller_id, 0  # its own sequence starts afresh
            self.stats.owners += 1
            self._event("owner", f"controller {controller_id:08x} drives the plant")
            return True
        if controller_id not in self._refused:
            if len(self._refused) >= 1024:
                self._refused.clear()
            self._refused.add(controller_id)
            self._event("controller_refused", f"controller {controller_id:08x}: the plant is "
                                              f"driven by {self._owner:08x}")
        self._reject("not_owner")
        return False

    def _hello(self) -> None:
        self._hello_seq = wire.next_seq(self._hello_seq)
        hello = wire.Hello(seq=self._hello_seq, stamp_ns=self.clock.wall_ns(),
                           role=wire.ROLE_PLANT, period_ns=self.period_ns,
                           nonce=random.getrandbits(64), session=self.session_id)
        self.link.send(hello.encode(self.key))

    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] += 1
        n = self.stats.rejected[reason]
        if n & (n - 1) == 0:  # log the 1st, 2nd, 4th, 8th … of each reason: counted, not spam
            self._event("frame_rejected", reason, n)

"""The plant node's loop: the emulated real-time board.

Every tick (0.5 ms, absolute deadlines): take every frame that arrived, keep the newest
accepted COMMAND (zero-order hold), run the watchdog, read the driver and write the valve
command to it, publish the STATE, and record. The tick measures its phases (/plant/timing:
receive, driver, send, record); what is not time-critical (the live status, the recorder
process's supervision, garbage collection) runs after the tick's work, in the time left
before the next deadline.

Which commands reach the valve is `hil.protocol.command_gate.CommandGate` (docs/protocol.md, P-14 to
P-22): undecodable frames are rejected by `hil.protocol.wire` (framing, CRC, tag, session, values),
then the echo, freshness, ownership and sequence rules. Each rejection is counted by reason and
logged at its 1st, 2nd, 4th, ... occurrence. A genuine command gives an RTT, stamped when the
frame was read: an accepted one, or one a newer command overtook (`CommandGate.measured`).
The watchdog closes the valve when no command was accepted for `plant.watchdog_s` and the
owner's next command opens it again; the owner lapses after
`plant.owner_lapse_s` (both derived from the delay model by default, `hil.session.limits`).

Recording only writes ring slots (`hil.recording.process`): the file work happens in the
recorder's own process.
"""

from __future__ import annotations

import gc
import json
import logging
import random
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.core.clock import Clock
from hil.core.errors import FrameError, FrameVersionError
from hil.core.rt import Histogram, Ticker
from hil.link import Link
from hil.protocol import wire
from hil.protocol.command_gate import CommandGate
from hil.recording.events import EventLog
from hil.session import limits
from hil.session.config import SessionConfig
from plant_node.driver import PlantDriver

log = logging.getLogger("plant_node")

_HOUSEKEEPING_NS = 250_000  # housekeeping runs only when this much is left before the deadline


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
    invalid_readings: int = 0  # driver readings without a finite position (not published)
    recorder_restarts: int = 0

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
                "watchdog_trips": self.watchdog_trips, "owners": self.owners,
                "invalid_readings": self.invalid_readings,
                "recorder_restarts": self.recorder_restarts}


class PlantNode:
    """One plant: a driver behind a link, on a clock. `run()` loops; `tick()` is one tick.

    `recorder` is anything with `channel(topic)` whose writers take the message's field
    values (`hil.recording.process.RecorderProcess`, or `hil.recording.Recorder` off line).
    """

    def __init__(self, session: SessionConfig, link: Link, driver: PlantDriver, clock: Clock,
                 *, recorder: Any | None = None, key: bytes | None = None,
                 spin_ns: int = 0) -> None:
        self.session, self.link, self.driver, self.clock = session, link, driver, clock
        self.recorder = recorder
        self.key = key
        self.period_ns = int(round(session["plant.tick_s"] * 1e9))
        self.limits = limits.describe(session)
        self.watchdog_ns = int(round(self.limits["watchdog_s"] * 1e9))
        self.publish_every = max(1, session["plant.publish_every"])
        self.max_overruns = session["plant.max_overruns"]
        self.session_id = random.SystemRandom().randrange(1, 1 << 32)
        self.decoder = wire.Decoder(key, session=self.session_id)
        # A TCP client holds the plant's one slot only once a frame of it decodes with the
        # session key (P-23): clients without the key never keep a controller out.
        link.set_admission(key)
        self.gate = CommandGate(watchdog_ns=self.watchdog_ns,
                                owner_lapse_ns=int(round(self.limits["owner_lapse_s"] * 1e9)),
                                echo_max_age_ns=int(round(self.limits["echo_max_age_s"] * 1e9)))
        self.encoder = wire.StateEncoder(key, self.session_id)
        self.stats = PlantStats(rejected=self.decoder.rejected)  # one counter of rejections
        self.ticker = Ticker(self.period_ns, clock, spin_ns=spin_ns)
        self._seq = 0
        self._u = 0.0
        self._stop = False
        self._last_position = float("nan")
        self._hello_seq = 0
        self._peer_epoch = -1  # the link's peer count when we last sent our HELLO
        self._versions_seen: set[int] = set()
        self._refused: set[int] = set()  # ids already logged as refused (bounded)
        self._housekeeping_due = 0
        ch = recorder.channel if recorder is not None else None
        self._rec_state = ch("/plant/state").write if ch else None
        self._rec_timing = ch("/plant/timing").write if ch else None
        self._rec_rtt = ch("/link/rtt").write if ch else None
        self._event = EventLog("plant", clock.wall_ns, recorder, log, warn=(
            "watchdog_trip", "overrun", "controller_refused", "recorder_restart",
            "invalid_reading"))

    # -- what others may look at --------------------------------------------------------------
    @property
    def versions_seen(self) -> frozenset[int]:
        """Protocol versions of peers whose frames this plant refused for their version."""
        return frozenset(self._versions_seen)

    @property
    def valve(self) -> float:
        """The valve command applied now (0 while the watchdog holds the valve closed)."""
        return self._u

    @property
    def tripped(self) -> bool:
        return self.gate.tripped

    @property
    def owner(self) -> int:
        return self.gate.owner

    @property
    def seq(self) -> int:
        """seq of the last STATE sent."""
        return self._seq

    # -- events -------------------------------------------------------------------------------
    # -- the loop -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop = True

    def run(self, duration_s: float, *, on_status: Any = None,
            status_every: int = 500) -> PlantStats:
        """Tick until `duration_s` has passed (0: until `stop()`), then close the valve.

        `on_status(dict)` is called about every `status_every` ticks (the live view of
        `hil lab`), in the time left after a tick."""
        clock = self.clock
        end = None if duration_s <= 0 else clock.monotonic_ns() + int(duration_s * 1e9)
        # Everything built so far lives for the whole run: out of the collector's sight, so a
        # collection scans only what the loop allocates (zenoh's, numpy's and scipy's objects
        # would cost tens of ms per full collection).
        gc.collect()
        gc.freeze()
        try:
            while not self._stop and (end is None or clock.monotonic_ns() < end):
                self.tick()
                if self.max_overruns and self.stats.overruns >= self.max_overruns:
                    self._event("overrun", f"stopping after {self.stats.overruns} overruns")
                    break
                if self.stats.ticks >= self._housekeeping_due and \
                        self.ticker.next_deadline_ns - clock.monotonic_ns() > _HOUSEKEEPING_NS:
                    self._housekeeping_due = self.stats.ticks + status_every
                    self._housekeeping(on_status)
        finally:
            self.driver.safe_state()
            self._event("stats", json.dumps(self.stats.summary() | {
                "link": self.link.counters.as_dict(), "limits": self.limits}))
        return self.stats

    def _housekeeping(self, on_status: Any) -> None:
        if on_status is not None:
            on_status(self.status())
        poll = getattr(self.recorder, "poll", None)
        if poll is not None and poll():
            self.stats.recorder_restarts += 1
            self._event("recorder_restart", f"the recorder process died; restarted, now "
                                            f"writing {self.recorder.file}")
        gc.collect(0)

    def status(self) -> dict[str, Any]:
        """A snapshot for a live view, from the short recent windows."""
        s = self.stats
        recent = np.asarray(s.recent_lateness_ns, dtype=float)
        rtts = np.asarray(s.recent_rtt_s, dtype=float)
        return {"node": "plant", "ticks": s.ticks, "position_m": self._last_position,
                "valve": self._u, "watchdog": self.gate.tripped, "owner": self.gate.owner,
                "overruns": s.overruns,
                "lateness_p99_us": float(np.percentile(recent, 99)) / 1e3 if recent.size
                else None,
                "rtt_s": s.last_rtt_s,
                "rtt_p99_s": float(np.percentile(rtts, 99)) if rtts.size else None,
                "rejected": dict(s.rejected),
                "recorder_dropped": getattr(self.recorder, "dropped_total", 0)}

    def tick(self) -> None:
        t = self.ticker.wait()
        clock, stats, gate = self.clock, self.stats, self.gate
        mono = clock.monotonic_ns
        woke = t.woke_ns
        self._receive(woke)
        # after receiving: a TCP candidate is admitted inside recv, and the new peer's first
        # frame must be our HELLO, not this tick's STATE (P-26)
        peers = self.link.peers
        if peers != self._peer_epoch:
            self._peer_epoch = peers
            self._hello()
        t_received = mono()
        seq = wire.next_seq(self._seq)
        tripped, released = gate.expire(t_received, seq)
        if tripped:
            stats.watchdog_trips += 1
            quiet = gate.silence_ns(t_received) or 0
            self._event("watchdog_trip", f"no accepted command for {quiet / 1e6:.1f} ms "
                                         f"(watchdog {self.watchdog_ns / 1e6:.0f} ms)")
        if released:
            self._event("owner_released", f"controller {released:08x} lapsed")
        if gate.tripped:
            self._u = 0.0
        period = self.period_ns
        reading = self.driver.read(woke, period)
        position = reading.position_m
        valid = position - position == 0.0  # finite (False for NaN and ±Inf)
        self.driver.write(woke, period, self._u if valid else 0.0)
        t_driver = mono()
        status = reading.status | (wire.STATUS_WATCHDOG if gate.tripped else 0)
        self._seq = seq
        now_wall = clock.wall_ns()
        u = self._u
        if valid:
            self._last_position = position
            if stats.ticks % self.publish_every == 0:
                gate.sent(seq, now_wall)
                self.link.send(self.encoder.encode(
                    seq, now_wall, position, status, gate.applied_seq, gate.owner,
                    reading.velocity_m_s, reading.load_pressure_pa, reading.spool, u))
        else:
            stats.invalid_readings += 1
            n = stats.invalid_readings
            if n & (n - 1) == 0:
                self._event("invalid_reading", f"the driver gave position {position!r}; no "
                                               f"STATE sent, valve closed for the tick", n)
        t_sent = mono()
        if self._rec_state is not None and valid:
            self._rec_state(seq, now_wall, position, reading.velocity_m_s,
                            reading.load_pressure_pa, reading.spool, u, status,
                            gate.applied_seq)
        done = mono()
        compute = done - woke
        overrun = done > t.deadline_ns + period or t.skipped > 0
        stats.ticks += 1 + t.skipped
        stats.skipped += t.skipped
        lateness = t.lateness_ns
        if overrun:
            stats.overruns += 1
            n = stats.overruns
            if n & (n - 1) == 0:  # warn at the 1st, 2nd, 4th, … overrun: counted, not spam
                self._event("overrun", f"tick {t.index}: {compute / 1e3:.0f} us compute, "
                                       f"{lateness / 1e3:.0f} us late, {t.skipped} skipped", n)
        stats.lateness.add(lateness)
        stats.compute.add(compute)
        stats.recent_lateness_ns.append(lateness)
        if self._rec_timing is not None:
            self._rec_timing(seq, now_wall, lateness, compute, t_received - woke,
                             t_driver - t_received, t_sent - t_driver, done - t_sent,
                             t.skipped, overrun, stats.overruns)

    def _receive(self, woke_ns: int) -> None:
        link, decoder, gate, stats = self.link, self.decoder, self.gate, self.stats
        wall = self.clock.wall_ns
        newest: wire.Command | None = None
        while (data := link.recv(0)) is not None:
            arrived = wall()  # stamped when read: a stall earlier in the tick dates nothing
            try:
                frame = decoder.decode(data)
            except FrameError as err:  # counted by the decoder
                self._rejected_frame(err)
                continue
            if type(frame) is not wire.Command:
                if type(frame) is wire.Hello:
                    if frame.role == wire.ROLE_CONTROLLER:  # (never two plants ping-ponging)
                        self._hello()  # the answer tells the controller our session id
                else:
                    self._reject("unexpected_type")
                continue
            stats.commands += 1
            refused = gate.check(frame, arrived)
            if gate.measured:
                rtt_ns = arrived - frame.echo_stamp_ns
                stats.rtt.add(rtt_ns)
                stats.last_rtt_s = rtt = rtt_ns / 1e9
                stats.recent_rtt_s.append(rtt)
                if self._rec_rtt is not None:
                    self._rec_rtt(frame.echo_seq, arrived, rtt, frame.seq)
            if refused is not None:
                if refused == "not_owner":
                    self._refuse(frame.controller_id)
                self._reject(refused)
                continue
            if gate.claimed:
                stats.owners += 1
                self._event("owner", f"controller {frame.controller_id:08x} drives the plant")
            stats.accepted += 1
            if newest is None or wire.seq_newer(frame.seq, newest.seq):
                newest = frame
        gate.end_receive()
        if newest is not None:
            link.vouch()
            self._u = newest.u
            if gate.apply(newest, woke_ns):
                self._event("watchdog_clear", f"commands resumed (seq {newest.seq})")

    def _rejected_frame(self, err: FrameError) -> None:
        if isinstance(err, FrameVersionError):
            if err.peer_version not in self._versions_seen:
                self._versions_seen.add(err.peer_version)
                self._event("version_mismatch", f"peer speaks protocol v{err.peer_version}, "
                                                f"this plant v{wire.VERSION}")
            self._hello()  # so that the peer can report the mismatch in its own terms
            self.link.drop_peer(f"peer speaks protocol v{err.peer_version}")
        self._logged(err.reason)

    def _refuse(self, controller_id: int) -> None:
        if controller_id in self._refused:
            return
        if len(self._refused) >= 1024:
            self._refused.clear()
        self._refused.add(controller_id)
        self._event("controller_refused", f"controller {controller_id:08x}: the plant is "
                                          f"driven by {self.gate.owner:08x}")

    def _hello(self) -> None:
        self._hello_seq = wire.next_seq(self._hello_seq)
        hello = wire.Hello(seq=self._hello_seq, stamp_ns=self.clock.wall_ns(),
                           role=wire.ROLE_PLANT, period_ns=self.period_ns,
                           nonce=random.getrandbits(64), session=self.session_id)
        self.link.send(hello.encode(self.key))

    def _reject(self, reason: str) -> None:
        """Count a frame that decoded but is refused (P-14..P-22), and log it."""
        self.stats.rejected[reason] += 1
        self._logged(reason)

    def _logged(self, reason: str) -> None:
        n = self.stats.rejected[reason]
        if n & (n - 1) == 0:  # log the 1st, 2nd, 4th, 8th … of each reason: counted, not spam
            self._event("frame_rejected", reason, n)

"""The controller node's loop: the remote PC of the paper.

Periodic mode (default): every `controller.period_s` take the newest sample that arrived, run
the 2DOF law on it and send a command that echoes the sample. Every-sample mode: run on each
sample as it arrives (the law then runs at the plant's publish interval).

No sample for `controller.stale_s` (plant gone, link partitioned; by default the watchdog time
derived from the delay model, `hil.session.limits`): the integrator holds and no command is sent;
the plant's watchdog then closes the valve. The first sample (and the first after a plant
restart, seen as a new session id) starts the law bumplessly from the valve opening the plant
reports, and so does every sample that shows the plant's watchdog holding the valve closed:
the law tracks the closed valve, so the commands that reopen it start from there.

One controller drives the plant at a time (docs/protocol.md, "Who drives the plant"): each
run has a random `controller_id`, and every STATE names the owner. While another controller
owns the plant this one is on standby: it logs that it was refused, keeps its law tracking the
opening the valve applies (so it starts bumplessly), and keeps sending, so that it takes over
when the owner lapses. The same holds after it lapsed itself (stopped, partitioned): it claims
the plant again from the closed valve, not from where its law was.
"""

from __future__ import annotations

import json
import logging
import random
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.core.clock import Clock
from hil.core.errors import ConfigError, FrameError, FrameVersionError
from hil.core.rt import Histogram, Ticker
from hil.law.pid2dof import ControllerConfig, TwoDofPid
from hil.law.profiles import parse_profile
from hil.link import Link
from hil.protocol import wire
from hil.recording.events import EventLog
from hil.session import limits
from hil.session.config import SessionConfig

log = logging.getLogger("controller_node")


@dataclass
class ControllerStats:
    periods: int = 0
    commands: int = 0
    held: int = 0
    samples: int = 0
    rejected: Counter[str] = field(default_factory=Counter)  # the decoder's own counter
    restarts: int = 0
    standby: int = 0  # periods another controller owned the plant
    tracked_closed: int = 0  # periods the plant's watchdog held the valve closed
    lateness: Histogram = field(default_factory=Histogram)  # fixed memory

    def summary(self) -> dict[str, Any]:
        return {"periods": self.periods, "commands": self.commands, "held": self.held,
                "samples": self.samples, "rejected": dict(self.rejected),
                "plant_sessions": self.restarts, "standby": self.standby,
                "tracked_closed": self.tracked_closed,
                "lateness_us_p99": self.lateness.percentile_us(99)}


class ControllerNode:
    def __init__(self, session: SessionConfig, link: Link, config: ControllerConfig,
                 clock: Clock, *, recorder: Any | None = None, key: bytes | None = None) -> None:
        self.session, self.link, self.clock, self.recorder = session, link, clock, recorder
        self.config = config
        self.key = key
        self.mode = session["controller.mode"]
        self.profile = parse_profile(session["controller.profile"])
        self.stale_ns = int(round(limits.controller_stale_s(session) * 1e9))
        self.decoder = wire.Decoder(key)
        # When this controller is the TCP server (a plant that can only be a client), a client
        # holds the slot only once a frame of it decodes with the key (P-23).
        link.set_admission(key)
        self.law = TwoDofPid(config)
        self.stats = ControllerStats(rejected=self.decoder.rejected)
        self._plant_session: int | None = None
        self._sample: wire.State | None = None
        self._sample_ns = 0          # monotonic time the newest sample arrived
        self._sample_wall_ns = 0     # ... and on the wall clock (recorded: echo_arrival_ns)
        self._used_seq = 0           # seq of the sample the last update used
        self._seq = 0
        self._seq_hello = 0
        self._start_ns: int | None = None
        self._stop = False
        self.controller_id = random.SystemRandom().randrange(1, 1 << 32)
        self._standby = False
        self._arbitrated = False  # this plant session has named an owner
        ch = recorder.channel if recorder is not None else None
        self._rec_command = ch("/controller/command").write if ch else None
        self._rec_reference = ch("/controller/reference").write if ch else None
        # recorded, not logged: the controller logs what changes itself (ownership, restarts)
        self._event = EventLog("controller", clock.wall_ns, recorder, None)

    def stop(self) -> None:
        self._stop = True

    @property
    def sample(self) -> wire.State | None:
        """The newest STATE taken, None before the first."""
        return self._sample

    # -- receiving ----------------------------------------------------------------------------
    def receive(self, data: bytes | None) -> bool:
        """Decode one arrival; True when it is a new sample (the loop calls it with what the
        link gave)."""
        if data is None:
            return False
        try:
            frame = self.decoder.decode(data)  # a rejection is counted in stats.rejected
        except FrameVersionError as err:
            # A mismatch never resolves itself: stop with a clear error (protocol.md).
            raise ConfigError(f"the plant speaks protocol v{err.peer_version}, this "
                              f"controller v{wire.VERSION}") from None
        except FrameError:
            return False
        if isinstance(frame, wire.Hello):
            return False  # the session id also arrives with every STATE
        if not isinstance(frame, wire.State):
            return False
        self.stats.samples += 1
        if self._sample is not None and frame.session == self._plant_session and \
                not wire.seq_newer(frame.seq, self._sample.seq):
            return False  # older than what we have (a reordering link)
        if frame.session != self._plant_session:
            self._plant_session = frame.session
            self._arbitrated = False
            self.stats.restarts += 1
            self._restart(frame)
        self._sample = frame
        self._sample_ns = self.clock.monotonic_ns()
        self._sample_wall_ns = self.clock.wall_ns()
        self.link.vouch()
        return True

    def _restart(self, first: wire.State) -> None:
        """Bumpless (re)start on a plant session's first sample."""
        if self._start_ns is None:
            self._start_ns = self.clock.monotonic_ns()
        self._track(first)
        log.warning("controller: plant session %08x, starting at x = %.4f m",
                    first.session, first.position_m)

    def _track(self, sample: wire.State) -> None:
        """Put the law at rest where the plant is: its output is the opening the valve
        applies now (the inverse dead-zone's input for it)."""
        u = sample.valve_applied or 0.0
        delta = self.config.overlap
        opening = float(np.sign(u) * max(abs(u) - delta, 0.0)) if delta else u
        self.law.reset(self.reference_now(), sample.position_m, u0=opening)

    def _ownership(self, sample: wire.State) -> None:
        """Stand by (law tracking the valve, commands sent to claim) whenever an arbitrating
        plant names another owner or none; log each change."""
        if sample.owner:
            self._arbitrated = True  # a plant that never names an owner does not arbitrate
        standby = self._arbitrated and sample.owner != self.controller_id
        if standby:
            self.stats.standby += 1
            self._track(sample)
        elif sample.status & wire.STATUS_WATCHDOG:
            self.stats.tracked_closed += 1
            self._track(sample)  # the valve is closed: reopen it from there, bumplessly
        if standby == self._standby:
            return
        self._standby = standby
        if not standby:
            detail = f"controller {self.controller_id:08x} drives the plant"
            kind = "owner"
        elif sample.owner:
            detail = (f"refused: the plant is driven by controller {sample.owner:08x}; "
                      f"standing by as {self.controller_id:08x}")
            kind = "controller_refused"
        else:
            detail = f"the plant was released; {self.controller_id:08x} claims it"
            kind = "owner_released"
        log.warning("controller: %s", detail)
        self._event(kind, detail)

    def reference_now(self) -> float:
        start = self._start_ns if self._start_ns is not None else self.clock.monotonic_ns()
        return float(self.profile((self.clock.monotonic_ns() - start) / 1e9))

    # -- one period ---------------------------------------------------------------------------
    def step(self, lateness_ns: int = 0) -> None:
        """Run the law once on the newest sample (if there is a usable one) and send."""
        self.stats.periods += 1
        self.stats.lateness.add(lateness_ns)
        sample = self._sample
        now = self.clock.monotonic_ns()
        # no peer: nothing to send to (and a TCP client's send would connect for it, so that
        # the new connection heard a COMMAND before our HELLO, P-28)
        if sample is None or now - self._sample_ns > self.stale_ns or not self.link.connected:
            self.stats.held += 1
            return
        fresh = sample.seq != self._used_seq
        self._ownership(sample)
        r = self.reference_now()
        out = self.law.update(r, sample.position_m, fresh=fresh)
        self._used_seq = sample.seq
        self._seq = wire.next_seq(self._seq)
        stamp = self.clock.wall_ns()
        u = float(out.u)
        cmd = wire.Command(seq=self._seq, stamp_ns=stamp, u=u, echo_seq=sample.seq,
                           echo_stamp_ns=sample.stamp_ns, session=sample.session,
                           controller_id=self.controller_id)
        self.link.send(cmd.encode(self.key))
        self.stats.commands += 1
        if self._rec_command is not None:
            self._rec_command(self._seq, stamp, sample.seq, sample.stamp_ns,
                              self._sample_wall_ns, u, float(out.v),
                              float(out.p_term), float(out.i_term), float(out.d_term), r,
                              sample.position_m, bool(out.saturated))
            self._rec_reference(self._seq, stamp, r, float(out.reference_filtered))

    def status(self) -> dict[str, Any]:
        s = self._sample
        return {"node": "controller", "periods": self.stats.periods,
                "commands": self.stats.commands, "held": self.stats.held,
                "reference_m": self.reference_now() if self._start_ns is not None else None,
                "position_m": s.position_m if s is not None else None,
                "plant_session": self._plant_session,
                "recorder_dropped": getattr(self.recorder, "dropped_total", 0)}

    def run(self, duration_s: float, *, on_status: Any = None,
            status_every_s: float = 0.25) -> ControllerStats:
        try:
            return self._run(duration_s, on_status, int(status_every_s * 1e9))
        finally:
            self._event("stats", json.dumps(self.stats.summary()
                                            | {"link": self.link.counters.as_dict()}))

    def hello(self) -> None:
        """Announce ourselves; the plant answers with its HELLO (protocol.md)."""
        self._seq_hello += 1
        period = int(round(self.config.period_s * 1e9))
        self.link.send(wire.Hello(seq=self._seq_hello, stamp_ns=self.clock.wall_ns(),
                                  role=wire.ROLE_CONTROLLER, period_ns=period,
                                  nonce=random.getrandbits(64)).encode(self.key))

    def _greet(self, peers: int) -> int:
        """Our HELLO on every new connection of the link, before anything else on it (P-28):
        called after each receive (a TCP connection completes inside it) and before the step
        that could send a COMMAND. Returns the peer count greeted."""
        if self.link.peers != peers and self.link.connected:
            self.hello()
            return self.link.peers
        return peers

    def _run(self, duration_s: float, on_status: Any, status_ns: int) -> ControllerStats:
        clock = self.clock
        peers = self._greet(-1)
        end = None if duration_s <= 0 else clock.monotonic_ns() + int(duration_s * 1e9)
        next_status = clock.monotonic_ns() + status_ns
        ticker = Ticker(int(round(self.config.period_s * 1e9)), clock) \
            if self.mode == "periodic" else None
        while not self._stop and (end is None or clock.monotonic_ns() < end):
            if ticker is not None:
                tick = ticker.wait()
                data = self.link.recv_latest()
                peers = self._greet(peers)
                self.receive(data)
                self.step(tick.lateness_ns)
            else:  # every sample: wait for one, newest only
                data = self.link.recv(0.05)
                peers = self._greet(peers)
                if self.receive(data):
                    while self.receive(self.link.recv(0)):
                        pass
                    peers = self._greet(peers)
                    self.step()
            if clock.monotonic_ns() >= next_status:
                next_status += status_ns
                if on_status is not None:
                    on_status(self.status())
                poll = getattr(self.recorder, "poll", None)
                if poll is not None and poll():
                    self._event("recorder_restart", "the recorder process died; restarted")
        return self.stats

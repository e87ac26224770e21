"""`hil conformance controller`: the kit plays the plant against a target controller.

The kit's plant is real: a simulated cylinder (`hil.plant.model.Cylinder`) ticking at
2 kHz behind the plant's own command rules (`hil.protocol.command_gate.CommandGate`). Phases, each
bounded: another controller (a virtual one inside the kit) owns the plant at first, so the
target must stand by, tracking the valve, and claim it after the lapse (P-31); the kit then
loses the target's commands for longer than its watchdog, so the target must track the closed
valve (P-31); steady driving with bad STATEs of every kind between the good ones, none of
which a COMMAND may ever echo (P-6 to P-16, P-30); the STATEs stop (the target must hold,
P-32); the link is dropped (a HELLO on reconnection, P-28; through squatters when the target
is the TCP server, P-27); and the plant speaks v2 (a HELLO, then its STATEs), after which
the target must stop (P-9).
A bad STATE is the newest frame for two controller periods (the good stream pauses after it),
so that a controller that reads only the newest frame of each period reads it too.
"""

from __future__ import annotations

import bisect
import math
import random
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.conformance.frames import (
    Incoming,
    d,
    judge_sending,
    judge_seqs,
    patch,
    pct,
    random_key,
    reseal,
    resize,
    u32,
)
from hil.conformance.links import Arrival, KitError, Squatter, TcpRaw
from hil.conformance.options import Options, open_raw
from hil.conformance.report import Report
from hil.conformance.run import KitRun, TargetGone
from hil.plant.model import Cylinder
from hil.plant.params import HydraulicParams
from hil.protocol import wire
from hil.protocol.command_gate import CommandGate

TICK_S = 0.0005
OTHER_U = -0.6        # the virtual owner's valve opening: beyond any overlap, away from a PID
TRACK_TOL = 0.1       # |u - the valve opening reported| of a controller that tracks it
BAD_EVERY_S = 0.04
WINDOW_S = 0.3


@dataclass
class BadState:
    kind: str
    clause: str
    mono_ns: int
    seq: int | None
    stamp: int | None


@dataclass
class SentState:
    stamp_ns: int
    mono_ns: int
    owner: int
    status: int
    valve: float
    x: float


class ControllerRun(KitRun):
    def __init__(self, opts: Options, report: Report) -> None:
        self.o, self.r, self.key = opts, report, opts.key
        self.link = open_raw(opts, "plant")
        self.tcp_server_target = isinstance(self.link, TcpRaw) and not self.link.is_server
        self.S = random.SystemRandom().randrange(1, 1 << 32)
        self.encoder = wire.StateEncoder(opts.key, self.S)
        self.cyl = Cylinder(HydraulicParams.load(None), tick_s=TICK_S, initial_position=0.05)
        ns = lambda s: int(round(s * 1e9))  # noqa: E731
        self.gate = CommandGate(watchdog_ns=ns(opts.watchdog_s),
                                owner_lapse_ns=ns(opts.owner_lapse_s),
                                echo_max_age_ns=ns(opts.echo_max_age_s))
        self.inc = Incoming(opts.key)
        self.cmds: list[tuple[Arrival, wire.Command]] = []
        self.pending: list[tuple[Arrival, wire.Command]] = []
        self.hellos: list[tuple[Arrival, wire.Hello]] = []
        self.sent: dict[int, SentState] = {}
        self.trace: list[tuple[int, float]] = []  # (mono_ns, true position) per tick
        self.bad: list[BadState] = []
        self.seq = 0
        self.hello_seq = 0
        self.hello_conn = -1
        self.u = 0.0
        self.streaming = True
        self.accepting = True
        self.other = random.SystemRandom().randrange(1, 1 << 32)
        self.other_seq = 0
        self.other_on = True
        self.next_other = 0
        self.deadline = time.monotonic_ns()
        self.refused: dict[str, int] = {}
        self.squatters: list[Squatter] = []
        self.notes: dict[str, object] = {}
        self.phase = "connect"
        self.expect_connected = True
        self.last_sent_mono = 0
        self.pause_until = 0
        self.version = wire.VERSION  # a v2 plant at the end (P-9)

    # -- the kit's plant -----------------------------------------------------------------
    def take(self, a: Arrival) -> None:
        f = self.inc.take(a)
        if isinstance(f, wire.Command):
            self.cmds.append((a, f))
            self.pending.append((a, f))
        elif isinstance(f, wire.Hello):
            self.hellos.append((a, f))
            if f.role == wire.ROLE_CONTROLLER:
                self.hello()  # a plant answers every controller's HELLO (P-26)

    def hello(self) -> None:
        self.hello_seq = wire.next_seq(self.hello_seq)
        self.link.send(wire.Hello(seq=self.hello_seq, stamp_ns=time.time_ns(),
                                  role=wire.ROLE_PLANT, period_ns=int(TICK_S * 1e9),
                                  nonce=random.getrandbits(64), session=self.S).encode(self.key))

    def tick(self) -> None:
        gate = self.gate
        mono = time.monotonic_ns()
        newest: wire.Command | None = None
        for a, c in self.pending:
            if not self.accepting:
                continue  # lost on the way: the watchdog phase
            if c.session != self.S:
                self.refused["session"] = self.refused.get("session", 0) + 1
                continue
            why = gate.check(c, a.wall_ns)
            if why is not None:
                self.refused[why] = self.refused.get(why, 0) + 1
            elif newest is None or wire.seq_newer(c.seq, newest.seq):
                newest = c
        self.pending.clear()
        if self.other_on and mono >= self.next_other and self.seq:
            self.next_other = mono + 10_000_000
            self.other_seq += 1
            s = self.sent[self.seq]
            c = wire.Command(seq=self.other_seq, stamp_ns=time.time_ns(), u=OTHER_U,
                             echo_seq=self.seq, echo_stamp_ns=s.stamp_ns, session=self.S,
                             controller_id=self.other)
            if gate.check(c, time.time_ns()) is None and newest is None:
                newest = c
        gate.end_receive()
        if newest is not None:
            self.u = newest.u
            gate.apply(newest, mono)
        seq = wire.next_seq(self.seq)
        gate.expire(mono, seq)
        u = 0.0 if gate.tripped else self.u
        st = self.cyl.state
        x = float(self.cyl.measure())
        status = self.cyl.status() | (wire.STATUS_WATCHDOG if gate.tripped else 0)
        self.seq = seq
        if self.streaming and self.link.connected and mono >= self.pause_until:
            if self.link.conn != self.hello_conn:  # a new peer hears our HELLO first (P-26)
                self.hello_conn = self.link.conn
                self.hello()
            stamp = time.time_ns()
            data = self.encoder.encode(seq, stamp, x, status, gate.applied_seq, gate.owner,
                                       st.velocity, st.load_pressure, st.spool, u)
            if self.version != wire.VERSION:
                b = bytearray(data)
                b[2] = self.version
                data = reseal(b, self.key)
            self.link.send(data)
            gate.sent(seq, stamp)
            self.sent[seq] = SentState(stamp, mono, gate.owner, status, u, st.position)
            self.last_sent_mono = mono
        self.trace.append((mono, float(st.position)))
        self.cyl.step(u)

    def run_for(self, seconds: float, until: object = None) -> bool:
        """Tick at 2 kHz, receiving between ticks, for `seconds` or until `until()`."""
        end = time.monotonic_ns() + int(seconds * 1e9)
        period = int(TICK_S * 1e9)
        polls = 0
        while True:
            if until is not None and until():  # type: ignore[operator]
                return True
            now = time.monotonic_ns()
            if now >= end:
                return False
            if not self.link.connected and self.expect_connected:
                if not self.link.reconnect(3.0):
                    raise TargetGone(f"the target went away during '{self.phase}' and did "
                                     "not come back within 3 s")
            if now >= self.deadline:
                self.tick()
                self.deadline += period
                if self.deadline < now:  # late by more than a tick: skip to the grid
                    self.deadline = now + period
                polls += 1
                if polls % 20 == 0:
                    for s in self.squatters:
                        s.service()
                continue
            for a in self.link.poll((self.deadline - now) / 1e9):
                self.take(a)

    # -- the run -------------------------------------------------------------------------
    @property
    def target_period_s(self) -> float:
        h = [f for _, f in self.hellos if f.role == wire.ROLE_CONTROLLER]
        return h[-1].period_ns / 1e9 if h else 0.01

    @property
    def cid(self) -> int:
        ids = [c.controller_id for _, c in self.cmds]
        return max(set(ids), key=ids.count) if ids else 0

    def phases(self) -> tuple[Callable[[], None], ...]:
        return (self._standby, self._watchdog, self._drive_and_abuse, self._hold,
                self._reconnect, self._version)

    def _connect(self) -> None:
        self._reach()
        o = self.o
        self.notes["start"] = time.monotonic_ns()
        if not self.run_for(min(o.wait_s, 8.0), until=lambda: len(self.cmds) >= 3):
            raise KitError(
                f"no COMMAND from the target at {o.endpoint} within 8 s of connecting "
                f"(received {len(self.inc.frames)} frames, refused {dict(self.inc.rejected)}): "
                "is it a controller, and does it hold the same key?")

    def _standby(self) -> None:
        """The virtual owner drives; the target stands by, then claims after the lapse."""
        self.run_for(0.4)
        self.other_on = False
        self.notes["other_off"] = time.monotonic_ns()
        claimed = self.run_for(self.o.owner_lapse_s + 1.0,
                               until=lambda: self.gate.owner not in (0, self.other))
        self.notes["claimed"] = (time.monotonic_ns(), claimed)
        self.run_for(0.05)

    def _watchdog(self) -> None:
        """Its commands lost for longer than the watchdog: the valve closes under it."""
        self.accepting = False
        t = time.monotonic_ns()
        self.run_for(self.o.watchdog_s + 0.25)
        self.accepting = True
        self.notes["wd"] = (t, time.monotonic_ns())
        self.run_for(0.1)

    def _drive_and_abuse(self) -> None:
        t0 = time.monotonic_ns()
        self.run_for(0.3)
        kinds = self._bad_kinds()
        for i, (kind, clause, go) in enumerate(kinds):
            self.run_for(BAD_EVERY_S)
            go(kind, clause)
            del i
        left = self.o.duration_s - 0.3 - len(kinds) * BAD_EVERY_S
        self.run_for(max(WINDOW_S, left))
        self.notes["drive"] = (t0, time.monotonic_ns())

    def _hold(self) -> None:
        self.streaming = False
        t = time.monotonic_ns()
        last = self.last_sent_mono
        self.run_for(2 * self.o.watchdog_s + 0.1)
        self.streaming = True
        t1 = time.monotonic_ns()
        n = len(self.cmds)
        self.run_for(1.0, until=lambda: len(self.cmds) > n + 2)
        self.notes["hold"] = (t, last, t1)

    def _reconnect(self) -> None:
        link = self.link
        n_conn = link.conn
        self.expect_connected = False
        link.drop("the kit, to see the HELLO on reconnection")
        t0 = time.monotonic_ns()
        if self.tcp_server_target:
            assert isinstance(link, TcpRaw)
            hello = wire.Hello(seq=1, stamp_ns=time.time_ns(), role=wire.ROLE_PLANT,
                               period_ns=500_000, nonce=7, session=self.S)
            says = [None, hello.encode(None) if self.key else b"\x00no frame\x00" * 4,
                    hello.encode(random_key()) if self.key else b"HL\x01\x02\xff\xff" + bytes(20)]
            self.squatters = [Squatter(link.addr, s, 0.25 + 0.05 * i)
                              for i, s in enumerate(says)]
            self.run_for(0.5)
            t0 = time.monotonic_ns()
            if not link.reconnect(2.0):
                raise TargetGone("the kit could not connect again")
            self.hello()  # the proof of key (a plant's HELLO goes first anyway)
            self.hello_conn = link.conn
        else:
            self.run_for(0.3)
            if not link.reconnect(4.0):
                raise TargetGone("the target did not reconnect within 4 s")
        self.expect_connected = True
        k = len(self.inc.frames)
        got = self.run_for(2.0, until=lambda: len(self.inc.frames) > k)
        first = self.inc.frames[k][0].mono_ns if got else None
        m = len(self.cmds)
        self.run_for(1.0, until=lambda: len(self.cmds) > m + 2)
        self.notes["reconnect"] = (t0, first, n_conn)
        for s in self.squatters:
            s._close()

    def _version(self) -> None:
        data = bytearray(wire.Hello(seq=wire.next_seq(self.hello_seq), stamp_ns=time.time_ns(),
                                    role=wire.ROLE_PLANT, period_ns=500_000, proto_max=2,
                                    nonce=9, session=self.S).encode(self.key))
        data[2] = 2
        self.expect_connected = False
        self.version = 2  # a v2 plant: its HELLO, then its STATEs, all v2
        self.link.send(reseal(data, self.key))
        t = time.monotonic_ns()
        self.run_for(0.3 + 3 * self.target_period_s)
        self.notes["v2"] = (t, not self.link.connected)

    # -- bad STATEs ----------------------------------------------------------------------
    def _bad_kinds(self) -> list[tuple[str, str, object]]:
        key, tcp = self.key, self.o.transport == "tcp"

        def state(**kw: object) -> tuple[bytes, int, int]:
            """A good-looking STATE with a unique seq (the good stream skips it) and a stamp
            no good STATE has."""
            self.seq = wire.next_seq(self.seq)
            stamp = time.time_ns() - 123_457
            g = self.gate
            st = self.cyl.state
            values = dict(seq=self.seq, stamp_ns=stamp, position_m=0.15, status=0,
                          applied_seq=g.applied_seq, velocity_m_s=st.velocity,
                          load_pressure_pa=st.load_pressure, spool=st.spool,
                          valve_applied=0.0, session=self.S, owner=g.owner)
            values.update(kw)
            return wire.State(**values).encode(key), self.seq, stamp  # type: ignore[arg-type]

        def send(kind: str, clause: str, data: bytes, seq: int | None,
                 stamp: int | None) -> None:
            self.bad.append(BadState(kind, clause, time.monotonic_ns(), seq, stamp))
            self.link.send(data)
            # nothing after it for two of its periods: a controller that reads only the
            # newest frame (recv_latest) must read this one
            self.pause_until = time.monotonic_ns() + int(2 * self.target_period_s * 1e9)

        def patched(name: str, value: bytes, by_seq: bool = True,
                    by_stamp: bool = True) -> object:
            def go(kind: str, clause: str) -> None:
                data, seq, stamp = state()
                send(kind, clause, patch(data, name, value, key), seq if by_seq else None,
                     stamp if by_stamp else None)
            return go

        def with_key(k: bytes | None) -> object:
            def go(kind: str, clause: str) -> None:
                self.seq = wire.next_seq(self.seq)
                stamp = time.time_ns() - 123_457
                data = wire.State(seq=self.seq, stamp_ns=stamp, position_m=0.15,
                                  valve_applied=0.0, session=self.S,
                                  owner=self.gate.owner).encode(k)
                send(kind, clause, data, self.seq, stamp)
            return go

        def mangled(how: object) -> object:
            def go(kind: str, clause: str) -> None:
                data, seq, stamp = state()
                send(kind, clause, how(data), seq, stamp)  # type: ignore[operator]
            return go

        def garbage(kind: str, clause: str) -> None:
            send(kind, clause, b"\x00garbage\xffHX\x01H" * 2, None, None)

        def older(kind: str, clause: str) -> None:
            stamp = time.time_ns() - 123_457
            seq = (self.seq - 50) % (1 << 32) or 1
            data = wire.State(seq=seq, stamp_ns=stamp, position_m=0.15, valve_applied=0.0,
                              session=self.S, owner=self.gate.owner).encode(key)
            send(kind, clause, data, None, stamp)

        def type9(data: bytes) -> bytes:
            b = bytearray(data)
            b[3] = 9
            return reseal(b, key)

        def cut(n: int) -> object:
            def how(data: bytes) -> bytes:
                if wire.MIN_FRAME_SIZE <= n <= wire.MAX_FRAME_SIZE:
                    return resize(data, n, key)
                b = bytearray(data[:24]) + bytes(max(0, n - 24))
                b = b[:n]
                b[4:6] = n.to_bytes(2, "little")
                return bytes(b)
            return how

        def tag_no_flag(data: bytes) -> bytes:
            b = bytearray(data)
            b[-20:-4] = b"\x5a" * 16
            return reseal(b, None)

        size_clause, magic_clause = ("P-6", "P-6") if tcp else ("P-7", "P-8")
        kinds: list[tuple[str, str, object]] = [
            ("bad CRC", "P-12", mangled(lambda b: b[:-1] + bytes([b[-1] ^ 0xFF]))),
            ("NaN position", "P-16", patched("position_m", d(math.nan))),
            ("+Inf position", "P-16", patched("position_m", d(math.inf))),
            ("valve_applied 2", "P-16", patched("valve_applied", d(2.0))),
            ("absent channel not NaN", "P-16", patched("channels", u32(wire.CHANNEL_ALL
                                                                        & ~wire.CHANNEL_SPOOL))),
            ("seq 0", "P-16", patched("seq", u32(0), by_seq=False)),
            ("negative stamp", "P-16", patched("stamp_ns", struct.pack("<q", -5),
                                               by_stamp=False)),
            ("unknown status bit", "P-13", patched("status", u32(0x40))),
            ("unknown channel bit", "P-13", patched("channels", u32(wire.CHANNEL_ALL | 0x10))),
            ("unknown flag bit", "P-13", patched("flags", struct.pack(
                "<H", 0x4 | (wire.FLAG_AUTH if key else 0)))),
            ("unknown type 9", "P-10", mangled(type9)),
            ("truncated (92 B)", "P-11", mangled(cut(92))),
            ("oversized (108 B)", "P-11", mangled(cut(108))),
            ("short (40 B)", size_clause, mangled(cut(40))),
            ("long (600 B)", size_clause, mangled(cut(600))),
            ("bad magic", magic_clause, mangled(lambda b: b"XL" + b[2:])),
            ("older than the newest", "P-30", older),
        ]
        if tcp:
            kinds.append(("garbage between frames", "P-6", garbage))
        else:
            kinds.append(("garbage sample", "P-8", garbage))
        if key is not None:
            kinds += [("wrong key", "P-14", with_key(random_key())),
                      ("unsigned", "P-14", with_key(None))]
        else:
            kinds += [("tag without FLAG_AUTH", "P-13", mangled(tag_no_flag))]
        return kinds

    # -- judging -------------------------------------------------------------------------
    def _judge(self) -> None:
        r = self.r
        gone = self.notes.get("gone")
        if gone:
            r.check("P-1", None, f"the run ended early: {gone}")
        judge_sending(r, self.inc, self.link.garbage_runs, (wire.Command, wire.Hello),
                      value_clause="P-29")
        hellos = [(a, h) for a, h in self.hellos if h.role == wire.ROLE_CONTROLLER]
        judge_seqs(r, self.inc.headers(wire.FrameType.COMMAND), "COMMAND",
                   self.o.transport == "tcp", hellos)
        self._judge_bad()
        self._judge_hello(hellos)
        self._judge_command()
        self._judge_standby()
        self._judge_hold()
        self._judge_version()
        self._judge_admission()
        if gone:
            for c in ("P-28", "P-29", "P-31", "P-32", "P-9"):
                if r.rows[c].verdict == "n/a":
                    r.check(c, False, f"not reached: {gone}")

    def _cmds_between(self, t0: int, t1: int) -> list[tuple[Arrival, wire.Command]]:
        return [(a, c) for a, c in self.cmds if t0 <= a.mono_ns <= t1]

    def _judge_bad(self) -> None:
        r = self.r
        ok: dict[str, list[str]] = {}
        sent = [b.mono_ns for b in self.bad]
        culprits = set()
        last_conn = max((c for _, c in self.link.opened), default=0)
        for t, conn, why in self.link.closed:
            if self.notes.get("gone") and conn == last_conn:
                continue  # the target went for good: no frame of ours is to blame
            k = bisect.bisect_right(sent, t) - 1
            if "kit" not in why and k >= 0 and t - sent[k] <= WINDOW_S * 1e9:
                culprits.add(k)
        for k, b in enumerate(self.bad):
            echoed = [c for _, c in self.cmds if (b.seq is not None and c.echo_seq == b.seq)
                      or (b.stamp is not None and c.echo_stamp_ns == b.stamp)]
            after = self._cmds_between(b.mono_ns, b.mono_ns + int(WINDOW_S * 1e9))
            closed = k in culprits
            why = []
            if echoed:
                why.append(f"COMMAND seq {echoed[0].seq} echoes it (u {echoed[0].u:+.3f})")
            if closed:
                why.append("the target closed the connection")
            elif not any(c.echo_seq in self.sent for _, c in after):
                why.append(f"no COMMAND answered a good STATE in the {WINDOW_S:.1f} s after")
            if why:
                r.check(b.clause, False, f"{b.kind} (seq {b.seq}): " + ", ".join(why))
            else:
                ok.setdefault(b.clause, []).append(b.kind)
        for clause, kinds in ok.items():
            r.check(clause, True, f"sent {', '.join(kinds)}: no COMMAND echoed any, COMMANDs "
                                  "went on answering good STATEs")
        if self.o.transport == "tcp":
            r.na("P-7", "over TCP a length outside [44, 512] is garbage (P-6)")
            r.na("P-8", "over TCP a frame without the magic is garbage (P-6)")
        else:
            r.na("P-6", "zenoh delivers whole frames: no stream framing")
        if self.key is None:
            r.na("P-14", "no key: a signed frame is accepted unchecked")

    def _judge_hello(self, hellos: list[tuple[Arrival, wire.Hello]]) -> None:
        r = self.r
        if not hellos:
            r.check("P-28", False, "no HELLO from the controller, ever")
        first: dict[int, str] = {}
        for a, f in self.inc.frames:
            first.setdefault(a.conn, type(f).__name__)
        conns = sorted(first)
        late = [c for c in conns if first[c] != "Hello"]
        r.check("P-28", not late and bool(conns),
                f"HELLO first on each of {len(conns)} connection(s)" if not late else
                f"connection(s) {late} of {len(conns)} began with a COMMAND, not a HELLO")
        rc = self.notes.get("reconnect")
        if rc is not None:
            _, got, n_conn = rc
            again = [h for a, h in hellos if a.conn > n_conn]
            r.check("P-28", bool(again), "a HELLO again on reconnection" if again else
                    "no HELLO after the reconnection")
        wrong = sum(1 for _, c in self.cmds if c.session != self.S)
        r.check("P-28", wrong == 0 and bool(self.cmds),
                f"{wrong} of {len(self.cmds)} COMMANDs not of the plant's session "
                f"{self.S:#010x}" if wrong else f"every COMMAND carries the session "
                                               f"{self.S:#010x} it learnt")

    def _judge_command(self) -> None:
        r, o = self.r, self.o
        if not self.cmds:
            r.check("P-29", False, "no COMMAND")
            return
        unknown = [c for _, c in self.cmds if c.echo_seq not in self.sent
                   or self.sent[c.echo_seq].stamp_ns != c.echo_stamp_ns]
        bad_ids = {c for _, c in self.cmds if c.echo_seq in {b.seq for b in self.bad}}
        unknown = [c for c in unknown if c not in bad_ids]
        ages = [(a.mono_ns - self.sent[c.echo_seq].mono_ns) / 1e9 for a, c in self.cmds
                if c.echo_seq in self.sent]
        old = sum(1 for x in ages if x > o.echo_max_age_s)
        back = sum(1 for (_, a), (_, b) in zip(self.cmds, self.cmds[1:], strict=False)
                   if wire.seq_newer(a.echo_seq, b.echo_seq))
        ids = {c.controller_id for _, c in self.cmds}
        r.check("P-29", not unknown, f"{len(unknown)} of {len(self.cmds)} COMMANDs echo a "
                                     f"(seq, stamp) the kit never sent (e.g. seq "
                                     f"{unknown[0].echo_seq}, stamp {unknown[0].echo_stamp_ns})"
                if unknown else f"all {len(self.cmds)} COMMANDs echo a STATE's seq and stamp "
                                "exactly")
        r.check("P-29", old == 0 and back == 0,
                f"echo age at arrival p50 {pct(ages, 50) * 1e3:.1f} ms p99 "
                f"{pct(ages, 99) * 1e3:.1f} ms, {old} older than {o.echo_max_age_s:.2f} s; "
                f"{back} echoes of an older STATE than the COMMAND before")
        r.check("P-29", len(ids) == 1, f"controller_id {ids.pop():#010x} throughout"
                if len(ids) == 1 else f"{len(ids)} different controller_ids")
        bad_u = [(a, reason, data) for a, reason, data in self.inc.rejected_raw
                 if reason == "value" and len(data) == wire.FRAME_SIZES[wire.FrameType.COMMAND]
                 and data[3] == wire.FrameType.COMMAND]
        us = [c.u for _, c in self.cmds]
        if bad_u:
            vals = [struct.unpack_from("<d", data, 24)[0] for _, _, data in bad_u]
            r.check("P-29", False, f"{len(bad_u)} COMMANDs with a bad value (u "
                                   f"{vals[:3]}...)")
        else:
            r.check("P-29", True, f"u finite in [{min(us):+.3f}, {max(us):+.3f}]")
        self._judge_tracking()

    def _judge_tracking(self) -> None:
        r, o = self.r, self.o
        drive = self.notes.get("drive")
        if o.expect_position is None:
            r.na("P-29", "tracking: no --expect-position given")
            return
        if drive is None:
            r.check("P-29", False, "tracking: the driving phase was not reached")
            return
        t1 = drive[1]  # type: ignore[index]
        xs = [x for t, x in self.trace if t1 - 500_000_000 <= t <= t1]
        med = float(np.median(xs)) if xs else math.nan
        err = abs(med - o.expect_position)
        r.check("P-29", err <= o.position_tolerance,
                f"tracking: the cylinder at {med:.4f} m over the last 0.5 s of driving, "
                f"expected {o.expect_position:.4f} +- {o.position_tolerance:.4f} m (u > 0 "
                f"extends it)")

    def _judge_standby(self) -> None:
        r = self.r
        cid = self.cid
        stand, closed = [], []
        for _, c in self.cmds:
            s = self.sent.get(c.echo_seq)
            if s is None or s.stamp_ns != c.echo_stamp_ns:
                continue
            # standing by for the kit's virtual owner, whose valve opening (OTHER_U) is beyond
            # any overlap: a tracking law's u is that opening
            if s.owner == self.other and not s.status & wire.STATUS_WATCHDOG:
                stand.append(abs(c.u - s.valve))
            elif s.owner == cid and s.status & wire.STATUS_WATCHDOG:
                closed.append(abs(c.u))
        for name, dev, what in (("standing by", stand, "the valve opening the plant reports"),
                                ("under STATUS_WATCHDOG", closed, "the closed valve (0)")):
            if len(dev) < 3:
                r.check("P-31", None, f"{name}: {len(dev)} COMMANDs, too few to judge")
                continue
            frac = float(np.mean(np.asarray(dev[1:]) <= TRACK_TOL))
            r.check("P-31", frac >= 0.9,
                    f"{name}: {len(dev)} COMMANDs, |u - {what}| p50 {pct(dev, 50):.3f} max "
                    f"{max(dev):.3f}, {frac:.0%} within {TRACK_TOL} (90 % required)")
        t_off = self.notes.get("other_off")
        tc, claimed = self.notes.get("claimed", (0, False))  # type: ignore[misc]
        valid = [c for _, c in self.cmds if c.session == self.S and c.echo_seq in self.sent
                 and self.sent[c.echo_seq].stamp_ns == c.echo_stamp_ns]
        if t_off is not None and not valid:
            r.na("P-31", "take-over not judged: no COMMAND of it answers a STATE the kit sent "
                         "(P-29)")
        elif t_off is not None:
            span = (int(tc) - int(t_off)) / 1e9  # type: ignore[arg-type]
            kept = self._cmds_between(int(t_off), int(tc))  # type: ignore[arg-type]
            expect = span / self.target_period_s
            r.check("P-31", bool(claimed) and len(kept) >= 0.5 * expect,
                    f"kept sending through the lapse ({len(kept)} COMMANDs in {span:.2f} s, "
                    f"period {self.target_period_s * 1e3:.0f} ms) and took the plant over"
                    if claimed else f"did not take the plant over within "
                                    f"{self.o.owner_lapse_s + 1.0:.2f} s of the owner's "
                                    f"silence ({len(kept)} COMMANDs meanwhile)")

    def _judge_hold(self) -> None:
        r = self.r
        h = self.notes.get("hold")
        if h is None:
            return
        t, last, t1 = h  # type: ignore[misc]
        hold = self.o.watchdog_s
        limit = last + int((1.25 * hold + 2 * self.target_period_s + 0.01) * 1e9)
        late = self._cmds_between(limit, t1)
        during = self._cmds_between(last, t1)
        stop = max((a.mono_ns for a, _ in during), default=last)
        resumed = self._cmds_between(t1, t1 + 1_000_000_000)
        r.check("P-32", not late, f"the last COMMAND came {(stop - last) / 1e6:.0f} ms after "
                                  f"the last STATE (hold time {hold * 1e3:.0f} ms; within it + "
                                  f"25 % + 2 periods required)" + (
                                      f"; {len(late)} COMMANDs later" if late else ""))
        r.check("P-32", bool(resumed), "COMMANDs resumed with the STATEs" if resumed else
                "no COMMAND within 1 s of the STATEs' return")

    def _judge_version(self) -> None:
        r = self.r
        v = self.notes.get("v2")
        if v is None:
            return
        t, closed = v  # type: ignore[misc]
        limit = int(t) + int((2 * self.target_period_s + 0.1) * 1e9)
        later = [a for a, _ in self.cmds if a.mono_ns > limit]
        r.check("P-9", not later, f"it stopped when the plant spoke v2 (no COMMAND after "
                                  f"{(limit - int(t)) / 1e6:.0f} ms"
                + ("; closed the connection" if closed and self.o.transport == "tcp" else "")
                + "; its exit code is not observable)" if not later else
                f"{len(later)} COMMANDs after the plant spoke v2: it did not stop")

    def _judge_admission(self) -> None:
        r = self.r
        if not self.tcp_server_target:
            r.na("P-27", "the target is not a TCP server")
            return
        rc = self.notes.get("reconnect")
        if rc is None:
            return
        t0, first, _ = rc  # type: ignore[misc]
        got = sum(s.received for s in self.squatters)
        conns = sum(s.connections for s in self.squatters)
        if first is None:
            r.check("P-27", False, "the keyed kit heard nothing within 2 s among "
                                   f"{len(self.squatters)} squatting clients")
        else:
            dt = (int(first) - int(t0)) / 1e9
            r.check("P-27", dt <= 1.0, f"the keyed kit was admitted (first frame) "
                                       f"{dt * 1e3:.0f} ms after connecting among "
                                       f"{len(self.squatters)} keyless clients that connected "
                                       f"{conns} times (within 1 s required)")
        r.check("P-27", got == 0, f"the squatters were sent {got} bytes (nothing required)")


def run_controller(opts: Options) -> Report:
    report = Report("controller", opts.meta())
    ControllerRun(opts, report).run()
    return report

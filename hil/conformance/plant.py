"""`hil conformance plant`: the kit plays the controller against a target plant.

Phases, each bounded in time: connect and prove the key; watch the stream without commanding
(P-25, P-26); drive as controller A with good COMMANDs every 10 ms, bad frames of every kind
between them (P-6 to P-21: each must leave the valve alone while the good ones go on being
applied); fall silent until the watchdog closes the valve, and reopen it (P-23); fall silent
until the ownership lapses, then claim too early and too late as controller B (P-24, P-20); a
v2 frame (P-9); and on a TCP server target, reconnect through squatting keyless clients
(P-27). Everything the target sends is kept and judged at the end.
"""

from __future__ import annotations

import bisect
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.conformance.frames import (
    RING,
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
from hil.protocol import wire

CMD_PERIOD_S = 0.01   # the kit's command period (the paper's controller)
WINDOW_S = 0.3        # how long after a bad frame the valve is watched
BAD_QUIET_S = 0.005  # 10 ticks of the 2 kHz plant, a tenth of the fastest watchdog
BAD_EVERY_S = 0.04


@dataclass
class Sent:
    """A frame that must not move the valve, and how to tell if it did."""

    kind: str
    clause: str
    mono_ns: int
    seq: int | None      # applied_seq would show it
    u: float | None      # valve_applied would show it (a unique value)
    cid: int
    regress: bool = False  # an old seq: applied_seq would go back to it


def _ids(n: int) -> list[int]:
    ids: set[int] = set()
    while len(ids) < n:
        ids.add(random.SystemRandom().randrange(1, 1 << 32))
    return list(ids)


class PlantRun(KitRun):
    def __init__(self, opts: Options, report: Report) -> None:
        self.o, self.r = opts, report
        self.key = opts.key
        self.link = open_raw(opts, "controller")
        self.tcp_server_target = isinstance(self.link, TcpRaw) and not self.link.is_server
        self.inc = Incoming(opts.key)
        self.states: list[tuple[Arrival, wire.State]] = []
        self.mono: list[int] = []            # arrival times of `states`, for bisect
        self.by_seq: dict[int, tuple[Arrival, wire.State]] = {}
        self.hellos: list[tuple[Arrival, wire.Hello]] = []
        self.session = 0
        self.A, self.X, self.B = _ids(3)
        self.seq = {self.A: 0, self.X: 2_000_000, self.B: 3_000_000}
        self.good: list[tuple[int, int, float, int]] = []  # (mono_ns, seq, u, cid)
        self.bad: list[Sent] = []
        self.bad_u = 0.6
        self.kit_hellos: list[int] = []
        self.driver: int | None = None
        self.next_cmd = 0.0
        self.drive_spans: list[tuple[int, int]] = []   # (start, end) mono_ns of driving
        self._drive_start = 0
        self.squatters: list[Squatter] = []
        self.expect_connected = True
        self.phase = "connect"
        self.notes: dict[str, object] = {}

    # -- plumbing ------------------------------------------------------------------------
    @property
    def tick_s(self) -> float:
        h = self._plant_hellos()
        return h[-1][1].period_ns / 1e9 if h else 0.0005

    def _plant_hellos(self) -> list[tuple[Arrival, wire.Hello]]:
        return [(a, h) for a, h in self.hellos if h.role == wire.ROLE_PLANT]

    @property
    def newest(self) -> wire.State:
        return self.states[-1][1]

    def take(self, a: Arrival) -> None:
        f = self.inc.take(a)
        if isinstance(f, wire.State):
            self.states.append((a, f))
            self.mono.append(a.mono_ns)
            self.by_seq[f.seq] = (a, f)
            self.session = self.session or f.session
        elif isinstance(f, wire.Hello):
            self.hellos.append((a, f))
            if f.role == wire.ROLE_PLANT and f.session:
                self.session = f.session

    def hello(self, role: int = wire.ROLE_CONTROLLER) -> None:
        self.kit_hellos.append(time.monotonic_ns())
        self.link.send(wire.Hello(seq=len(self.kit_hellos), stamp_ns=time.time_ns(), role=role,
                                  period_ns=int(CMD_PERIOD_S * 1e9),
                                  nonce=random.getrandbits(64)).encode(self.key))

    def pump(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Receive (and command, while driving) for `seconds` or until `until()`."""
        end = time.monotonic() + seconds
        while True:
            if until is not None and until():
                return True
            now = time.monotonic()
            if now >= end:
                return False
            if not self.link.connected and self.expect_connected:
                self._reconnect(min(3.0, end - now))
            wait = min(end - now, 0.02)
            if self.driver is not None:
                if now >= self.next_cmd:
                    self.command_good(self.driver)
                    self.next_cmd = max(self.next_cmd + CMD_PERIOD_S, now + 0.5 * CMD_PERIOD_S)
                wait = min(wait, max(0.0, self.next_cmd - now))
            for s in self.squatters:
                s.service()
            for a in self.link.poll(wait):
                self.take(a)

    def _reconnect(self, timeout_s: float) -> None:
        if not self.link.reconnect(max(0.1, timeout_s)):
            raise TargetGone(f"the target went away during '{self.phase}' and did not come "
                             f"back within {timeout_s:.1f} s")
        self.hello()

    def command(self, cid: int, u: float, echo: wire.State, *, seq: int | None = None,
                key: bytes | None | str = "kit", **fields: int) -> tuple[bytes, int]:
        """A COMMAND of `cid` answering `echo` (not sent): its bytes and its seq."""
        if seq is None:
            self.seq[cid] = wire.next_seq(self.seq[cid])
            seq = self.seq[cid]
        values = dict(seq=seq, stamp_ns=time.time_ns(), u=u, echo_seq=echo.seq,
                      echo_stamp_ns=echo.stamp_ns, session=echo.session, controller_id=cid)
        values.update(fields)
        return wire.Command(**values).encode(self.key if key == "kit" else key), seq

    def _good_u(self) -> float:
        k = len(self.good)
        return (0.1 + 0.002 * (k % 50)) * (1.0 if (k // 50) % 2 == 0 else -1.0)

    def command_good(self, cid: int) -> int:
        if not self.states:
            return 0
        u = self._good_u()
        data, seq = self.command(cid, u, self.newest)
        self.good.append((time.monotonic_ns(), seq, u, cid))
        self.link.send(data)
        return seq

    def drive(self, cid: int | None) -> None:
        now = time.monotonic_ns()
        if cid is not None and self.driver is None:
            self._drive_start = now
            self.next_cmd = time.monotonic()
        if cid is None and self.driver is not None:
            self.drive_spans.append((self._drive_start, now))
        self.driver = cid

    def next_bad_u(self) -> float:
        self.bad_u = round(self.bad_u + 0.01, 2)
        return -self.bad_u if len(self.bad) % 2 else self.bad_u

    def send_bad(self, kind: str, clause: str, data: bytes, seq: int | None, u: float | None,
                 cid: int, regress: bool = False) -> None:
        self.bad.append(Sent(kind, clause, time.monotonic_ns(), seq, u, cid, regress))
        self.link.send(data)
        # No good command for a while: a target that wrongly takes the bad one gets ticks to
        # show it before a newer good one supersedes it (a loaded kit sends the two together).
        self.next_cmd = max(self.next_cmd, time.monotonic() + BAD_QUIET_S)

    def states_between(self, t0: int, t1: int) -> list[wire.State]:
        i, j = bisect.bisect_left(self.mono, t0), bisect.bisect_right(self.mono, t1)
        return [s for _, s in self.states[i:j]]

    # -- the run -------------------------------------------------------------------------
    def phases(self) -> tuple[Callable[[], None], ...]:
        return (self._watch, self._drive_and_abuse, self._watchdog, self._lapse, self._version,
                self._admission)

    def _stop_driving(self) -> None:
        self.drive(None)

    def _connect(self) -> None:
        self._reach()
        o = self.o
        self.hello()
        if not self.pump(min(o.wait_s, 5.0), until=lambda: len(self.states) >= 20):
            raise KitError(
                f"no STATE from the target at {o.endpoint} within 5 s of connecting "
                f"(received {len(self.inc.frames)} frames, refused {dict(self.inc.rejected)}): "
                "is it a plant, and does it hold the same key? Over TCP a plant sends nothing "
                "until a frame of the client decodes with its key (P-27)")

    def _watch(self) -> None:
        """No command yet: the plant streams anyway (P-25); HELLO answers (P-26)."""
        self.notes["watch_start"] = time.monotonic_ns()
        self.pump(0.1)
        t = time.monotonic_ns()
        self.hello(role=wire.ROLE_PLANT)  # another plant's HELLO: never answered
        self.pump(0.2)
        self.notes["plant_hello"] = (t, time.monotonic_ns())
        t = time.monotonic_ns()
        n = len(self.hellos)
        self.hello()
        self.pump(0.5, until=lambda: len(self.hellos) > n)
        self.notes["answer"] = (t, self.hellos[n][0].mono_ns if len(self.hellos) > n else None)
        self.notes["watch_end"] = time.monotonic_ns()

    def _bad_kinds(self) -> list[tuple[str, str, Callable[[], None]]]:
        A, key, tcp = self.A, self.key, self.o.transport == "tcp"

        def cmd(**kw: int) -> tuple[bytes, int, float]:
            u = self.next_bad_u()
            data, seq = self.command(A, u, self.newest, **kw)
            return data, seq, u

        def patched(name: str, value: bytes) -> Callable[[], tuple[bytes, int, float]]:
            def build() -> tuple[bytes, int, float]:
                data, seq, u = cmd()
                return patch(data, name, value, key), seq, u
            return build

        def simple(kind: str, clause: str, build: Callable[[], tuple[bytes, int, float]],
                   by_seq: bool = True) -> tuple[str, str, Callable[[], None]]:
            def go() -> None:
                data, seq, u = build()
                self.send_bad(kind, clause, data, seq if by_seq else None,
                              u if math.isfinite(u) and abs(u) <= 1 else None, A)
            return kind, clause, go

        def u_value(x: float) -> Callable[[], tuple[bytes, int, float]]:
            def build() -> tuple[bytes, int, float]:
                data, seq, _ = cmd()
                return patch(data, "u", d(x), key), seq, x
            return build

        def other_key() -> tuple[bytes, int, float]:
            u = self.next_bad_u()
            data, seq = self.command(A, u, self.newest, key=random_key())
            return data, seq, u

        def unsigned() -> tuple[bytes, int, float]:
            u = self.next_bad_u()
            data, seq = self.command(A, u, self.newest, key=None)
            return data, seq, u

        def bad_crc() -> tuple[bytes, int, float]:
            data, seq, u = cmd()
            return data[:-1] + bytes([data[-1] ^ 0xFF]), seq, u

        def forged_stamp() -> tuple[bytes, int, float]:
            e = self.newest
            return cmd(echo_stamp_ns=e.stamp_ns + 1)

        def ring_seq() -> tuple[bytes, int, float]:
            e = self.newest
            return cmd(echo_seq=(e.seq + RING) % (1 << 32) or 1)

        def stale() -> None:
            limit = time.monotonic_ns() - int(1.5 * self.o.echo_max_age_s * 1e9) - 50_000_000
            newest = self.newest.seq
            old = [s for a, s in self.states if a.mono_ns < limit
                   and (newest - s.seq) % (1 << 32) < RING - 1000]
            if not old:
                self.r.na("P-18", "no STATE old enough yet within the echo ring: run longer "
                                  "(--duration)")
                return
            u = self.next_bad_u()
            data, seq = self.command(A, u, old[-1])
            self.send_bad("stale echo", "P-18", data, seq, u, A)

        def old_seq() -> None:
            applied = [g[1] for g in self.good if g[3] == A]
            if len(applied) < 10:
                return
            u = self.next_bad_u()
            data, seq = self.command(A, u, self.newest, seq=applied[-8])
            self.send_bad("old seq", "P-21", data, seq, u, A, regress=True)

        def duplicate() -> None:
            last = [g for g in self.good if g[3] == A][-1]
            u = self.next_bad_u()
            data, _ = self.command(A, u, self.newest, seq=last[1])
            self.send_bad("duplicate seq", "P-21", data, None, u, A)

        def intruder() -> None:
            u = self.next_bad_u()
            data, seq = self.command(self.X, u, self.newest)
            self.send_bad("another controller_id", "P-19", data, seq, u, self.X)

        def garbage_then_good() -> None:
            u = self._good_u()
            data, seq = self.command(A, u, self.newest)
            now = time.monotonic_ns()
            self.good.append((now + 1, seq, u, A))
            self.bad.append(Sent("garbage between frames", "P-6", now, None, None, A))
            self.link.send(b"\x00garbage\xffHX\x01H" + data)

        def framed(kind: str, clause: str, n: int) -> tuple[str, str, Callable[[], None]]:
            def go() -> None:
                data, seq, u = cmd()
                if n < wire.MIN_FRAME_SIZE or n > wire.MAX_FRAME_SIZE:
                    b = bytearray(data[:24]) + bytes(max(0, n - 24))
                    b = b[:n]
                    b[4:6] = n.to_bytes(2, "little")
                    data = bytes(b)
                    self.send_bad(kind, clause, data, None, None, A)
                else:
                    self.send_bad(kind, clause, resize(data, n, key), seq, u, A)
            return kind, clause, go

        def bad_magic() -> tuple[bytes, int, float]:
            data, seq, u = cmd()
            return b"XL" + data[2:], seq, u

        def unknown_type() -> tuple[bytes, int, float]:
            data, seq, u = cmd()
            b = bytearray(data)
            b[3] = 9
            return reseal(b, key), seq, u

        def flag_bits(value: int) -> Callable[[], tuple[bytes, int, float]]:
            def build() -> tuple[bytes, int, float]:
                data, seq, u = cmd()
                b = bytearray(data)
                b[6:8] = value.to_bytes(2, "little")
                if value & wire.FLAG_AUTH and key is None:  # the flag on a zero tag
                    b[-4:] = u32(__import__("zlib").crc32(bytes(b[:-4])))
                    return bytes(b), seq, u
                return reseal(b, key), seq, u
            return build

        def tag_without_flag() -> tuple[bytes, int, float]:
            data, seq, u = cmd()
            b = bytearray(data)
            b[-20:-4] = b"\x5a" * 16
            return reseal(b, None), seq, u

        magic_clause = "P-6" if tcp else "P-8"
        size_clause = "P-6" if tcp else "P-7"
        kinds = [
            simple("bad CRC", "P-12", bad_crc),
            simple("wrong session", "P-15", lambda: cmd(session=self.newest.session ^ 0x5A5A)),
            simple("NaN u", "P-16", u_value(math.nan)),
            simple("+Inf u", "P-16", u_value(math.inf)),
            simple("-Inf u", "P-16", u_value(-math.inf)),
            simple("u 1.5", "P-16", u_value(1.5)),
            simple("u just below -1", "P-16", u_value(math.nextafter(-1.0, -2.0))),
            simple("controller_id 0", "P-16", patched("controller_id", u32(0))),
            simple("seq 0", "P-16", patched("seq", u32(0)), by_seq=False),
            simple("echo stamp without echo seq", "P-16", patched("echo_seq", u32(0))),
            simple("forged echo stamp", "P-17", forged_stamp),
            simple("echo seq off by the ring", "P-17", ring_seq),
            ("another controller_id", "P-19", intruder),
            ("old seq", "P-21", old_seq),
            ("duplicate seq", "P-21", duplicate),
            framed("truncated (60 B)", "P-11", 60),
            framed("oversized (76 B)", "P-11", 76),
            framed("short (40 B)", size_clause, 40),
            framed("long (600 B)", size_clause, 600),
            simple("bad magic", magic_clause, bad_magic, by_seq=False),
            simple("unknown type 9", "P-10", unknown_type),
            simple("unknown flag bit", "P-13", flag_bits(0x4 | (wire.FLAG_AUTH if key else 0))),
            ("stale echo", "P-18", stale),
        ]
        if tcp:
            kinds.append(("garbage between frames", "P-6", garbage_then_good))
        else:
            kinds.append(simple("garbage sample", "P-8",
                                lambda: (b"\x00garbage, no frame\xff" * 3, 0, 0.0),
                                by_seq=False))
        if key is not None:
            kinds += [simple("wrong key", "P-14", other_key), simple("unsigned", "P-14",
                                                                     unsigned)]
        else:
            kinds += [simple("tag without FLAG_AUTH", "P-13", tag_without_flag),
                      simple("FLAG_AUTH on a zero tag", "P-13", flag_bits(wire.FLAG_AUTH))]
        return kinds

    def _drive_and_abuse(self) -> None:
        self.drive(self.A)
        self.pump(0.3)
        self.notes["drive_start"] = time.monotonic_ns()
        kinds = self._bad_kinds()
        # the stale echo needs an old STATE: last, after the rest
        kinds.sort(key=lambda k: k[1] == "P-18")
        spare = max(0.0, self.o.duration_s - 0.3 - len(kinds) * BAD_EVERY_S - WINDOW_S)
        for _, _, go in kinds:
            self.pump(BAD_EVERY_S)
            go()
        self.pump(spare + WINDOW_S)
        self.notes["drive_end"] = time.monotonic_ns()

    def _watchdog(self) -> None:
        self.drive(None)
        last = self.good[-1]
        seen = self.pump(1.5 * self.o.watchdog_s + 0.5, until=self._after_shown(
            last[1], lambda s: bool(s.status & wire.STATUS_WATCHDOG)))
        self.notes["wd_last"] = last
        self.notes["wd_seen"] = seen
        self.pump(0.05)
        seq = self.command_good(self.A)
        self.notes["wd_reopen"] = self.good[-1]
        self.pump(0.5, until=self._seen(lambda s: s.applied_seq == seq))
        self.drive(self.A)
        self.pump(0.1)

    def _after_applied(self, cmd: tuple[int, int, float, int]) -> list[wire.State]:
        """The STATEs from the first that shows command `cmd` (as in `good`) applied."""
        after = self.states_between(cmd[0], 1 << 62)
        i = next((k for k, s in enumerate(after) if s.applied_seq == cmd[1]), None)
        return [] if i is None else after[i:]

    def _seen(self, cond: Callable[[wire.State], bool]) -> Callable[[], bool]:
        """A `pump` condition: a STATE arriving from now on satisfies `cond`."""
        i = len(self.states)

        def check() -> bool:
            nonlocal i
            while i < len(self.states):
                i += 1
                if cond(self.states[i - 1][1]):
                    return True
            return False
        return check

    def _after_shown(self, seq: int, cond: Callable[[wire.State], bool]) -> Callable[[], bool]:
        """`_seen`, counting only from the first STATE that shows command `seq` applied."""
        shown = False

        def c(s: wire.State) -> bool:
            nonlocal shown
            shown = shown or s.applied_seq == seq
            return shown and cond(s)
        return self._seen(c)

    def _lapse(self) -> None:
        self.drive(None)
        last = self.good[-1]
        L = self.o.owner_lapse_s
        released = self.pump(1.5 * L + 0.5, until=self._after_shown(
            last[1], lambda s: s.owner == 0))
        self.notes["lapse_last"] = last
        self.notes["lapse_seen"] = released
        if not released:
            self.drive(self.A)
            return
        after = self._after_applied(last)
        release = next(s for s in after if s.owner == 0)
        self.notes["release"] = release
        before = self.by_seq.get((release.seq - 1) % (1 << 32))
        t = time.monotonic_ns()
        if before is not None:
            u = self.next_bad_u()
            data, seq = self.command(self.B, u, before[1])
            self.send_bad("claim answering the STATE before the release", "P-20", data, seq, u,
                          self.B)
        a_applied = [g[1] for g in self.good if g[3] == self.A]
        u = self.next_bad_u()
        data, seq = self.command(self.A, u, self.newest, seq=a_applied[-3])
        self.send_bad("old seq after the lapse", "P-21", data, seq, u, self.A, regress=True)
        self.pump(0.15)
        self.notes["free_until_claim"] = all(s.owner == 0 for s in self.states_between(
            t, time.monotonic_ns()))
        t = time.monotonic_ns()
        first = len(self.good)

        def claims() -> set[int]:  # B's commands since it began to claim
            return {g[1] for g in self.good[first:] if g[3] == self.B}

        # B claims as a controller does, a fresh command every period, so one command that
        # a stall on the kit's host made stale is not taken for a refused hand-over
        self.drive(self.B)
        took = self.pump(0.5, until=self._seen(lambda s: s.owner == self.B
                                               and s.applied_seq in claims()))
        self.notes["claim"] = (t, claims())
        # whoever owns the plant drives on (a plant that never released keeps A)
        owner = self.newest.owner
        self.drive(self.B if took or owner == self.B else self.A if owner == self.A
                   else self.B)
        self.pump(0.2)

    def _version(self) -> None:
        cid = self.driver or self.B
        self.notes["v2_cid"] = cid
        self.drive(None)
        u = self.next_bad_u()
        data, seq = self.command(cid, u, self.newest)
        b = bytearray(data)
        b[2] = 2
        n = len(self.hellos)
        self.expect_connected = False
        conn = self.link.conn
        self.send_bad("v2 COMMAND", "P-9", reseal(b, self.key), seq, u, cid)
        t = time.monotonic_ns()
        tcp = self.o.transport == "tcp"
        self.pump(0.5, until=lambda: len(self.hellos) > n and (
            not tcp or not self.link.connected or self.link.conn != conn))
        self.notes["v2"] = (t, len(self.hellos) > n,
                            not self.link.connected or self.link.conn != conn)

    def _admission(self) -> None:
        """TCP: back in through keyless squatters (P-27), or the target reconnects."""
        cid = self.notes.get("v2_cid", self.B)
        if self.o.transport != "tcp":
            self.expect_connected = True
            self.drive(cid)  # type: ignore[arg-type]
            self.pump(0.2)
            return
        link = self.link
        assert isinstance(link, TcpRaw)
        if self.tcp_server_target:
            if link.connected:
                link.drop("the kit, for the admission test")
            key = self.key
            hello = wire.Hello(seq=1, stamp_ns=time.time_ns(), role=wire.ROLE_CONTROLLER,
                               period_ns=10_000_000, nonce=7)
            says = [None, hello.encode(None) if key else b"\x00no frame\x00" * 4,
                    hello.encode(random_key()) if key else b"HL\x01\x02\xff\xff" + bytes(20)]
            self.squatters = [Squatter(link.addr, s, 0.25 + 0.05 * i)
                              for i, s in enumerate(says)]
            self.pump(0.5)
            t0 = time.monotonic_ns()
            conn = link.conn
            if not link.reconnect(2.0):
                raise TargetGone("the kit could not connect again for the admission test")
            self.hello()
            first = len(self.inc.frames)
            got = self.pump(2.0, until=lambda: len(self.inc.frames) > first)
            t1 = self.inc.frames[first][0].mono_ns if got else None
            self.notes["admission"] = (t0, t1, conn)
        else:
            got = link.reconnect(4.0)
            if got:
                self.hello()
        self.expect_connected = True
        self.drive(cid)  # type: ignore[arg-type]
        self.pump(0.3)
        self.notes["after_admission"] = [g for g in self.good if g[0] > time.monotonic_ns()
                                         - 250_000_000]
        self.pump(0.2)  # for the STATEs that show them
        for s in self.squatters:
            s._close()

    # -- judging -------------------------------------------------------------------------
    def _judge(self) -> None:
        r, o = self.r, self.o
        gone = self.notes.get("gone")
        if gone:
            r.check("P-1", None, f"the run ended early: {gone}")
        judge_sending(r, self.inc, self.link.garbage_runs, (wire.State, wire.Hello))
        lossless = o.transport == "tcp"
        judge_seqs(r, self.inc.headers(wire.FrameType.STATE), "STATE", lossless,
                   self._plant_hellos())
        self._judge_state_stream(lossless)
        self._judge_hello()
        self._judge_bad()
        self._judge_apply()
        self._judge_watchdog()
        self._judge_lapse()
        self._judge_version()
        self._judge_admission()
        if gone:  # the phases it did not reach fail: a clause is never passed by default
            for clause in ("P-9", "P-20", "P-23", "P-24") + (
                    ("P-27",) if self.tcp_server_target else ()):
                if r.rows[clause].verdict == "n/a":
                    r.check(clause, False, f"not reached: {gone}")

    def _judge_state_stream(self, lossless: bool) -> None:
        r = self.r
        hellos = self._plant_hellos()
        if not self.states:
            r.check("P-25", False, "no STATE at all")
            return
        period = hellos[-1][1].period_ns if hellos else None
        wrong_s = sum(1 for _, s in self.states if s.session != self.session)
        runs: list[tuple[int, int]] = []  # (seq steps, stamp span) over consecutive seqs
        diffs = []
        for (pa, ps), (a, s) in zip(self.states, self.states[1:], strict=False):
            if pa.conn == a.conn and s.seq == wire.next_seq(ps.seq):
                diffs.append(s.stamp_ns - ps.stamp_ns)
        if period is None:
            r.check("P-25", None, "no HELLO announced the period")
            return
        if not diffs:
            r.check("P-25", False, "no two consecutive STATEs")
            return
        mean = float(np.mean(diffs))
        med = float(np.median(diffs))  # robust to a loaded host's late ticks, unlike the mean
        jit = np.abs(np.asarray(diffs, dtype=float) - period)
        quiet = self.states_between(self.notes.get("watch_start", 0),
                                    self.notes.get("watch_end", 0))
        ok = abs(med / period - 1) <= 0.2 and not wrong_s
        text = (f"{len(self.states)} STATEs; period from its stamps p50 {med / 1e3:.1f} us "
                f"(within 20 % of the {period / 1e3:.1f} us announced required), mean "
                f"{mean / 1e3:.1f} us; jitter "
                f"|dt - period| p50 {pct(jit, 50) / 1e3:.1f} p99 {pct(jit, 99) / 1e3:.1f} max "
                f"{jit.max() / 1e3:.1f} us; {len(quiet)} STATEs in the "
                f"{(self.notes.get('watch_end', 0) - self.notes.get('watch_start', 0)) / 1e9:.2f}"
                f" s before any command")
        if wrong_s:
            text += f"; {wrong_s} STATEs not of session {self.session:#010x}"
        r.check("P-25", ok and bool(quiet), text)
        del runs

    def _judge_hello(self) -> None:
        r = self.r
        hellos = self._plant_hellos()
        if not hellos:
            r.check("P-26", False, "no HELLO from the plant, ever")
            return
        bad = []
        if self.o.transport == "tcp":
            first: dict[int, str] = {}
            for a, f in self.inc.frames:
                first.setdefault(a.conn, type(f).__name__)
            not_first = [c for c, t in first.items() if t != "Hello"]
            if not_first:
                bad.append(f"connection(s) {not_first} of {len(first)} began with a STATE, "
                           "not a HELLO")
            else:
                r.check("P-26", True, f"HELLO first on each of {len(first)} connection(s)")
        else:
            r.na("P-26", "the HELLO at start is not observable over zenoh (sent before the "
                         "kit's subscription)")
        t, answered = self.notes.get("answer", (0, None))
        if answered is None:
            bad.append("the kit's controller HELLO was not answered within 0.5 s")
        else:
            r.check("P-26", True, f"answered the kit's HELLO in {(answered - t) / 1e6:.1f} ms")
        t0, t1 = self.notes.get("plant_hello", (0, 0))
        wrong = [h for a, h in hellos if t0 < a.mono_ns <= t1]
        if wrong:
            bad.append("answered a HELLO of role plant (never to another plant's)")
        sessions = {h.session for _, h in hellos}
        nonces = [h.nonce for _, h in hellos]
        if 0 in sessions or len(sessions) != 1:
            bad.append(f"session ids {sorted(sessions)} (want one, non-zero)")
        if len(set(nonces)) != len(nonces):
            bad.append("a nonce repeated")
        for b in bad:
            r.check("P-26", False, b)
        r.check("P-26", True, f"{len(hellos)} HELLOs, session {self.session:#010x}, "
                              f"distinct nonces, period {hellos[-1][1].period_ns} ns")

    def _judge_bad(self) -> None:
        r = self.r
        by_clause: dict[str, list[str]] = {}
        fails: dict[str, list[str]] = {}
        good_mono = np.array([g[0] for g in self.good], dtype=np.int64)
        good_seq = [g[1] for g in self.good]
        # a connection the target closed is charged to the last bad frame sent before it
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
            if b.clause == "P-9":
                continue
            end = b.mono_ns + int(WINDOW_S * 1e9)
            win = self.states_between(b.mono_ns, end)
            before = self.states_between(0, b.mono_ns)
            prev_applied = before[-1].applied_seq if before else None
            why = []
            if b.seq is not None and any(s.applied_seq == b.seq for s in win) and not (
                    b.regress and prev_applied == b.seq):
                why.append(f"applied_seq {b.seq} shown")
            if b.u is not None and any(s.valve_applied == b.u for s in win):
                why.append(f"valve_applied {b.u} shown")
            if b.cid not in (self.A, self.B) and any(s.owner == b.cid for s in win):
                why.append(f"owner became {b.cid:#x}")
            if b.clause == "P-20":  # judged with the lapse
                if why:
                    fails.setdefault("P-20", []).append(f"{b.kind}: " + ", ".join(why))
                else:
                    by_clause.setdefault("P-20", []).append(b.kind)
                continue
            i, j = np.searchsorted(good_mono, [b.mono_ns, end - int(0.1e9)])
            later = set(good_seq[i:j])
            flowing = any(s.applied_seq in later for s in win)
            if k in culprits:
                why.append("the target closed the connection")
            elif later and not flowing:
                why.append(f"no good command applied in the {WINDOW_S:.1f} s after it")
            if why:
                fails.setdefault(b.clause, []).append(f"{b.kind} (seq {b.seq}, u {b.u}): "
                                                      + ", ".join(why))
            else:
                by_clause.setdefault(b.clause, []).append(b.kind)
        for clause in sorted(set(by_clause) | set(fails), key=lambda c: int(c[2:])):
            if clause == "P-20":
                continue
            for f in fails.get(clause, []):
                r.check(clause, False, f)
            ok = by_clause.get(clause, [])
            if ok:
                r.check(clause, True, f"sent {', '.join(ok)}: none moved the valve "
                                      f"(applied_seq, valve_applied, owner), good commands "
                                      f"applied after each")
        self.notes["p20"] = (by_clause.get("P-20", []), fails.get("P-20", []))
        tcp = self.o.transport == "tcp"
        if tcp:
            r.na("P-7", "over TCP a length outside [44, 512] is garbage (P-6)")
            r.na("P-8", "over TCP a frame without the magic is garbage (P-6)")
        else:
            r.na("P-6", "zenoh delivers whole frames: no stream framing")
        if self.key is None:
            r.na("P-14", "the target has no key: a signed frame is accepted unchecked")

    def _judge_apply(self) -> None:
        r = self.r
        tick = self.tick_s
        spans = self.drive_spans
        shown, lat, total = 0, [], 0
        first_seen: dict[int, int] = {}
        for a, s in self.states:
            first_seen.setdefault(s.applied_seq, a.mono_ns)
        for t, seq, _u, _c in self.good:
            if not any(s0 <= t <= s1 - 250_000_000 for s0, s1 in spans):
                continue
            total += 1
            seen = first_seen.get(seq)
            if seen is not None and seen >= t:
                shown += 1
                lat.append((seen - t) / 1e9)
        # the hold: every STATE naming a good command shows its u (while not tripped)
        us = {g[1]: g[2] for g in self.good}
        bad_us = {b.u for b in self.bad if b.u is not None}  # charged to their own clause
        held = wrong = absent = 0
        bad_example = ""
        for _, s in self.states:
            u = us.get(s.applied_seq)
            if u is None or s.status & wire.STATUS_WATCHDOG:
                continue
            if s.valve_applied is None:
                absent += 1
            elif s.valve_applied == u or s.valve_applied in bad_us:
                held += 1
            else:
                wrong += 1
                bad_example = bad_example or (f"STATE {s.seq}: applied_seq {s.applied_seq} "
                                              f"(u {u}) but valve_applied {s.valve_applied}")
        if total == 0:
            r.check("P-22", None, "no steady driving to measure")
            return
        med = float(np.median(lat)) if lat else math.inf
        bound = 2 * tick + 0.01
        r.check("P-22", shown >= 0.8 * total and med <= bound,
                f"{shown} of {total} commands shown by applied_seq; send to the first STATE "
                f"showing it p50 {med * 1e3:.2f} ms p99 {pct(lat, 99) * 1e3:.2f} ms "
                f"(p50 within 2 ticks + 10 ms of transport required)")
        if absent and not held and not wrong:
            r.check("P-22", None, "valve_applied absent: the hold is not observable")
        else:
            r.check("P-22", wrong == 0 and held > 0,
                    f"{held} STATEs hold the applied command's u exactly"
                    + (f", {wrong} do not ({bad_example})" if wrong else ""))

    def _judge_watchdog(self) -> None:
        r, W, tick = self.r, self.o.watchdog_s, self.tick_s
        last = self.notes.get("wd_last")
        if last is None:
            return
        # No early trip while driving: the trip STATE names the command the valve applied;
        # by the target's own stamps, W must have passed since the tick that applied it
        # (whatever the kit's own delays on a loaded host).
        first: dict[int, int] = {}
        for _, s in self.states:
            first.setdefault(s.applied_seq, s.stamp_ns)
        trips = early = 0
        for t0, t1 in self.drive_spans:
            span = self.states_between(t0, t1)
            prev = bool(span and span[0].status & wire.STATUS_WATCHDOG)  # tripped before it
            for s in span:
                tripped = bool(s.status & wire.STATUS_WATCHDOG)
                if tripped and not prev and s.applied_seq in first:
                    trips += 1
                    early += (s.stamp_ns - first[s.applied_seq]) / 1e9 < W - 2 * tick
                prev = tripped
        if early:
            r.check("P-23", False, f"{early} trip(s) while driving sooner than the watchdog "
                                   "after the command applied before it")
        elif trips:
            r.check("P-23", True, f"{trips} trip(s) while driving, each a watchdog after the "
                                  "command applied before it (the kit's own delays)")
        after = [s for s in self.states_between(last[0], 1 << 62)]
        i = next((k for k, s in enumerate(after) if s.applied_seq == last[1]), None)
        if i is None:
            r.check("P-23", False, "the last command before the silence was never shown")
            return
        s1 = after[i]
        trip = next((s for s in after[i:] if s.status & wire.STATUS_WATCHDOG), None)
        if trip is None:
            r.check("P-23", False, f"no STATUS_WATCHDOG within {1.5 * W + 0.5:.2f} s of silence"
                                   f" (watchdog {W:.3f} s)")
            return
        dt = (trip.stamp_ns - s1.stamp_ns) / 1e9
        margin = 0.25 * W
        ok = W - 2 * tick <= dt <= W + tick + margin
        closed = trip.valve_applied in (None, 0.0)
        r.check("P-23", ok and closed,
                f"valve closed (STATUS_WATCHDOG, valve_applied {trip.valve_applied}) {dt * 1e3:.1f}"
                f" ms after the last command was applied, by the target's stamps (watchdog "
                f"{W * 1e3:.0f} ms + 1 tick; within [-2 ticks, +1 tick + 25 %] required); owner "
                f"{'kept' if trip.owner == self.A else f'{trip.owner:#x}'}")
        if trip.owner != self.A:
            r.check("P-23", False, "the owner was not kept through the trip")
        t, seq, u, _ = self.notes["wd_reopen"]
        shown = next((s for s in self.states_between(t, 1 << 62) if s.applied_seq == seq), None)
        if shown is None:
            r.check("P-23", False, "the owner's next command did not reopen the valve")
        else:
            ok = not shown.status & wire.STATUS_WATCHDOG and shown.valve_applied in (None, u)
            r.check("P-23", ok, f"the owner's next command reopened it (STATE {shown.seq}: "
                                f"valve_applied {shown.valve_applied}, status {shown.status:#x})")

    def _judge_lapse(self) -> None:
        r, L, tick = self.r, self.o.owner_lapse_s, self.tick_s
        last = self.notes.get("lapse_last")
        if last is None:
            return
        if not self.notes.get("lapse_seen"):
            r.check("P-24", False, f"owner not released within {1.5 * L + 0.5:.2f} s of silence "
                                   f"(owner lapse {L:.3f} s)")
            r.na("P-20", "no release to claim after (P-24)")
            return
        after = self.states_between(last[0], 1 << 62)
        s1 = next(s for s in after if s.applied_seq == last[1])
        rel = self.notes["release"]
        dt = (rel.stamp_ns - s1.stamp_ns) / 1e9
        ok = L - 2 * tick <= dt <= L + tick + 0.25 * L
        r.check("P-24", ok, f"owner 0 in STATE {rel.seq}, {dt * 1e3:.1f} ms after the last "
                            f"command was applied (owner lapse {L * 1e3:.0f} ms + 1 tick; within "
                            f"[-2 ticks, +1 tick + 25 %] required)")
        t, seqs = self.notes["claim"]
        shown = next((s for s in self.states_between(t, 1 << 62)
                      if s.applied_seq in seqs and s.owner == self.B), None)
        free = self.notes.get("free_until_claim")
        if not free:
            r.na("P-24", "hand-over not tested: the plant was not free when B claimed")
        else:
            r.check("P-24", shown is not None,
                    "a second controller_id took over with a claim answering a STATE after "
                    "the release" if shown else "a second controller_id's valid claim was "
                                                "not applied")
        ok20, bad20 = self.notes.get("p20", ([], []))
        for b in bad20:
            r.check("P-20", False, b)
        if ok20:
            r.check("P-20", True, "a claim answering the STATE just before the release was "
                                  "refused (owner stayed 0, valve unmoved)")

    def _judge_version(self) -> None:
        r = self.r
        v2 = self.notes.get("v2")
        b = next((x for x in self.bad if x.clause == "P-9"), None)
        if v2 is None or b is None:
            return
        t, answered, closed = v2
        win = self.states_between(b.mono_ns, b.mono_ns + int(WINDOW_S * 1e9))
        moved = any(s.applied_seq == b.seq or s.valve_applied == b.u for s in win)
        r.check("P-9", not moved, "a v2 COMMAND " + ("moved the valve" if moved else
                                                     "did not move the valve"))
        if self._plant_hellos():
            r.check("P-9", answered, "the plant answered it with its HELLO" if answered else
                    "no HELLO in answer within 0.5 s")
        else:
            r.na("P-9", "the plant sends no HELLO at all (P-26): the answer is not judged here")
        if self.o.transport == "tcp":
            r.check("P-9", closed, "and closed the TCP connection" if closed else
                    "the TCP connection stayed open")

    def _judge_admission(self) -> None:
        r = self.r
        if not self.tcp_server_target:
            r.na("P-27", "the target is not a TCP server" + (
                " (over zenoh nobody holds a slot)" if self.o.transport == "zenoh" else
                " (it connects to the kit)"))
            return
        adm = self.notes.get("admission")
        if adm is None:
            return
        t0, t1, _ = adm
        got = sum(s.received for s in self.squatters)
        conns = sum(s.connections for s in self.squatters)
        if t1 is None:
            r.check("P-27", False, f"the keyed kit got nothing within 2 s of connecting among "
                                   f"{len(self.squatters)} squatting clients ({conns} "
                                   f"connections)")
        else:
            dt = (t1 - t0) / 1e9
            r.check("P-27", dt <= 1.0, f"the keyed kit was admitted {dt * 1e3:.0f} ms after "
                                       f"connecting among {len(self.squatters)} keyless clients "
                                       f"that connected {conns} times (within 1 s required)")
        r.check("P-27", got == 0, f"the squatters were sent {got} bytes (nothing required)")
        after = self.notes.get("after_admission", [])
        # every STATE since the re-admission (not only the last ones: a loaded kit may have
        # stopped driving, and the watchdog closed the valve, before the run ended)
        applied = {s.applied_seq for s in self.states_between(t0, 1 << 62)}
        r.check("P-27", any(g[1] in applied for g in after),
                "commands applied again after re-admission" if any(
                    g[1] in applied for g in after) else "no command applied after re-admission")


def run_plant(opts: Options) -> Report:
    report = Report("plant", opts.meta())
    PlantRun(opts, report).run()
    return report


__all__ = ["run_plant", "PlantRun", "KitError"]

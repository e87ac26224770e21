"""Real-time helpers for the node loops: the best scheduling Linux gives a Python process, and
a ticker on absolute deadlines.

`configure_realtime` tries, in turn: 1 ns timer slack (prctl PR_SET_TIMERSLACK, so sleeps end
on time instead of being coalesced up to 50 µs late), SCHED_FIFO priority, CPU affinity,
mlockall (no page faults in the loop) and a zero wake-up latency target (PM QoS through
/dev/cpu_dma_latency, held while the process lives, as cyclictest does: an idle CPU then
polls instead of halting, and waking from a halt is what a virtual machine's CPU pays most
for; measured here, the empty loop's lateness p99 goes from 50–86 µs to 0.4–12 µs). Each step
that the host refuses (no CAP_SYS_NICE in a container, no access to the device) is logged and
reported, and the loop runs anyway.

`Ticker` keeps absolute deadlines (deadline_k = start + k·period, no drift); it sleeps until
`spin_ns` before a deadline and busy-waits the rest, which trades CPU for wake-up accuracy. On a
`FakeClock` it never sleeps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass

from hil.core.clock import Clock
from hil.core.errors import ConfigError

log = logging.getLogger(__name__)

_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


_latency_fd: int | None = None  # the PM QoS request lives as long as this stays open


def _latency_target() -> str:
    global _latency_fd
    if _latency_fd is not None:
        return "0 us (held)"
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        return f"none (/dev/cpu_dma_latency refused: {exc.strerror})"
    try:
        os.write(fd, (0).to_bytes(4, sys.byteorder))
    except OSError as exc:
        os.close(fd)
        return f"none (/dev/cpu_dma_latency refused: {exc.strerror})"
    _latency_fd = fd
    return "0 us (/dev/cpu_dma_latency, while this process lives)"


def configure_realtime(*, priority: int = 0, cpu: int | None = None, lock_memory: bool = False,
                       switch_interval_s: float | None = 0.0002,
                       latency_target: bool | None = None) -> dict[str, str]:
    """Apply what the host allows to the calling thread; return {setting: outcome}.

    Call it after the threads that must not inherit it (transport, recorder) have started:
    Linux applies scheduling policy and affinity per thread. `latency_target` (default: when
    a priority is asked) holds the zero wake-up latency request.
    """
    outcome: dict[str, str] = {}
    libc = _libc()
    if sys.platform.startswith("linux") and libc is not None:
        if libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            outcome["timerslack"] = "1 ns"
        else:
            outcome["timerslack"] = f"refused (errno {ctypes.get_errno()})"
    else:
        outcome["timerslack"] = "not available on this platform"
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            outcome["scheduler"] = f"SCHED_FIFO {priority}"
        except (PermissionError, OSError, AttributeError) as exc:
            outcome["scheduler"] = f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    else:
        outcome["scheduler"] = "SCHED_OTHER (no priority asked)"
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            outcome["affinity"] = f"CPU {cpu}"
        except (OSError, ValueError, AttributeError) as exc:
            outcome["affinity"] = f"any CPU (pinning to {cpu} refused: {exc})"
    if lock_memory and libc is not None:
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            outcome["mlockall"] = "locked"
        else:
            outcome["mlockall"] = f"refused (errno {ctypes.get_errno()})"
    if latency_target if latency_target is not None else priority > 0:
        outcome["latency_target"] = _latency_target()
    if switch_interval_s is not None:
        # Another Python thread holding the GIL delays our wake-up by up to this interval.
        sys.setswitchinterval(switch_interval_s)
        outcome["switchinterval"] = f"{switch_interval_s * 1e6:.0f} us"
    for key, value in outcome.items():
        (log.warning if "refused" in value else log.info)("real-time %s: %s", key, value)
    return outcome


@dataclass(frozen=True)
class Placement:
    """Where a real-time process runs: its loop's CPU, and the CPUs for everything else.

    `hil lab`, the plant and docker-compose place the plant's tick on a CPU of its own and
    every other thread and process (the plant's link threads and recorder process, netem, the
    controller, zenoh's runtime threads) on the rest, so nothing competes with the tick for
    its CPU; a SCHED_FIFO loop that spins on a CPU it shares with the thread holding the GIL
    would wait for it (a priority inversion)."""

    tick_cpu: int | None          # None: not pinned
    others: frozenset[int] | None  # None: not restricted
    why: str

    def as_dict(self) -> dict[str, object]:
        return {"tick_cpu": self.tick_cpu,
                "others": sorted(self.others) if self.others is not None else None,
                "why": self.why}


def plan_placement(cpu: str | int | None) -> Placement:
    """`--cpu auto|N|none`: auto takes the highest CPU this process may use for the tick and
    leaves it the others, on a host with 2 CPUs or more (else it does not pin)."""
    allowed = frozenset(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        frozenset()
    text = str(cpu).strip().lower() if cpu is not None else "none"
    if text in ("none", ""):
        return Placement(None, None, "not pinned (cpu none)")
    if text == "auto":
        if len(allowed) < 2:
            return Placement(None, None, f"not pinned: this process may use only "
                                         f"{len(allowed)} CPU")
        tick = max(allowed)
        return Placement(tick, allowed - {tick}, f"auto: CPU {tick} for the tick, "
                                                 f"{sorted(allowed - {tick})} for the rest")
    try:
        n = int(text)
    except ValueError:
        raise ConfigError(f"cpu must be auto, none or a CPU number, got {cpu!r}") from None
    if allowed and n not in allowed:
        raise ConfigError(f"cpu {n} is not one this process may use ({sorted(allowed)})")
    rest = allowed - {n}
    return Placement(n, rest or None, f"CPU {n} for the tick, {sorted(rest)} for the rest")


def place_other_threads(cpus: frozenset[int] | None) -> str:
    """Put every thread of this process but the caller on `cpus` (threads that started before
    the process was placed: numpy's, a transport's)."""
    if not cpus:
        return "not restricted"
    me, moved, total = threading.get_native_id(), 0, 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as exc:
        return f"not available ({exc})"
    for tid in tids:
        if tid == me:
            continue
        total += 1
        try:
            os.sched_setaffinity(tid, cpus)
            moved += 1
        except OSError:
            continue
    return f"{moved} of {total} other threads on CPUs {sorted(cpus)}"


@dataclass
class Tick:
    index: int          # tick number since start (skipped ticks included)
    deadline_ns: int    # when it should have started (monotonic)
    woke_ns: int        # when it did
    skipped: int        # deadlines missed entirely before this one

    @property
    def lateness_ns(self) -> int:
        return self.woke_ns - self.deadline_ns


class Ticker:
    """Absolute-deadline periodic wake-ups on an injected clock."""

    def __init__(self, period_ns: int, clock: Clock, *, spin_ns: int = 0,
                 start_ns: int | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = int(period_ns)
        self.clock = clock
        self.spin_ns = max(0, int(spin_ns))
        self._next = (clock.monotonic_ns() if start_ns is None else start_ns) + self.period_ns
        self._index = 0
        self.skipped_total = 0

    @property
    def next_deadline_ns(self) -> int:
        """The deadline the next `wait` waits for (monotonic ns)."""
        return self._next

    def wait(self) -> Tick:
        """Sleep until the next deadline. When a whole period or more was missed, the missed
        deadlines are skipped (counted), so the schedule stays on the original grid."""
        clock, deadline = self.clock, self._next
        now = clock.monotonic_ns()
        skipped = 0
        if now >= deadline + self.period_ns:
            skipped = (now - deadline) // self.period_ns
            deadline += skipped * self.period_ns
            self.skipped_total += skipped
        if self.spin_ns:
            clock.sleep_until_ns(deadline - self.spin_ns)
            while clock.monotonic_ns() < deadline:
                pass
        else:
            clock.sleep_until_ns(deadline)
        woke = clock.monotonic_ns()
        self._index += 1 + skipped
        self._next = deadline + self.period_ns
        return Tick(self._index, deadline, woke, skipped)


class StopSignals:
    """SIGINT/SIGTERM as a request to stop, from the first moment of a node's start-up.

    Installed before the slow part of start-up (imports, opening links), so a `docker stop`
    or `hil lab` stopping a node that is still starting ends it cleanly instead of killing
    it; once the node exists, `attach(node.stop)` forwards the request (at once if it came
    already)."""

    def __init__(self) -> None:
        import signal

        self.requested = False
        self._stop: Callable[[], None] | None = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, *_: object) -> None:
        self.requested = True
        if self._stop is not None:
            self._stop()

    def attach(self, stop: Callable[[], None]) -> None:
        self._stop = stop
        if self.requested:
            stop()


class Histogram:
    """Counts of non-negative durations (ns) in fixed memory, for a loop's statistics.

    1 µs bins up to 10 ms, 1 ms bins up to 10 s, one overflow bin: a node that runs for days
    keeps 160 kB instead of a list per tick. Percentiles are exact to the bin; the mean and the
    maximum are exact. `add` costs a few tens of nanoseconds.
    """

    _FINE = 10_000       # 1 µs bins below 10 ms
    _COARSE = 10_000     # then 1 ms bins below 10 s

    def __init__(self) -> None:
        self.bins = [0] * (self._FINE + self._COARSE + 1)
        self.count = 0
        self.total_ns = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        us = ns // 1000 if ns > 0 else 0
        i = us if us < self._FINE else min(self._FINE + (us - self._FINE) // 1000,
                                           self._FINE + self._COARSE)
        self.bins[i] += 1
        self.count += 1
        self.total_ns += ns
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_us(self, q: float) -> float | None:
        """The q-th percentile (0..100) in µs: the upper edge of its bin, or None if empty."""
        if not self.count:
            return None
        if q >= 100:
            return self.max_ns / 1e3
        rank = q / 100 * self.count
        seen = 0
        for i, n in enumerate(self.bins):
            seen += n
            if seen > rank:
                return float(i + 1) if i < self._FINE else \
                    float(self._FINE + (i - self._FINE + 1) * 1000)
        return self.max_ns / 1e3

    @property
    def mean_ns(self) -> float | None:
        return self.total_ns / self.count if self.count else None

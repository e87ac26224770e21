"""Injected time source.

Loop timing inside a process uses `monotonic_ns`; stamps that cross processes use `wall_ns`
(integer nanoseconds, as docs/protocol.md fixes for every stamp). Tests and the offline
simulator use `FakeClock`, which never sleeps: `sleep_until_ns` just moves its time forward.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def monotonic_ns(self) -> int: ...

    def wall_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Return once `monotonic_ns() >= deadline_ns` (at once if already past)."""
        ...


class SystemClock:
    """The real clocks of the host. `offset_ns` is added to the wall clock only (the session
    setting `clock.offset_s`): a node whose stamps are off by a constant, as a host whose clock
    is not synchronised; loop timing (`monotonic_ns`, `sleep_until_ns`) is untouched."""

    def __init__(self, offset_ns: int = 0) -> None:
        self.offset_ns = int(offset_ns)

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        return time.time_ns() + self.offset_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        # clock_nanosleep(TIMER_ABSTIME) would be ideal; time.sleep on a relative delay is what
        # Python offers. With PR_SET_TIMERSLACK at 1 ns (plant_node sets it) it wakes within
        # tens of microseconds on an idle core.
        remaining = deadline_ns - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining * 1e-9)


class FakeClock:
    """A clock that only moves when told to, or when someone sleeps on it."""

    def __init__(self, start_ns: int = 0, wall_offset_ns: int = 1_700_000_000_000_000_000):
        self._now = int(start_ns)
        self._wall_offset = int(wall_offset_ns)

    def monotonic_ns(self) -> int:
        return self._now

    def wall_ns(self) -> int:
        return self._now + self._wall_offset

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self._now = max(self._now, int(deadline_ns))

    def advance(self, delta_ns: int) -> None:
        if delta_ns < 0:
            raise ValueError(f"FakeClock cannot go backwards (delta_ns={delta_ns})")
        self._now += int(delta_ns)

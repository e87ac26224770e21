"""What a kit's run of either side shares: reaching the target, its phases in order, and the
clean-up that leaves no socket behind, whether the target stayed to the end or went away."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

from hil.conformance.links import KitError


class TargetGone(Exception):
    """The target stopped answering in the middle of a phase: the phases so far are judged."""


class KitRun(ABC):
    """A kit's run: `run()` reaches the target, runs `phases()` in order and judges them.

    A side fills in `phases`, `_connect` (after `_reach`), `_judge`, and `_stop_driving`
    (what must be undone when the phases end, however they end)."""

    o: Any  # the kit's Options
    link: Any
    squatters: list[Any]
    notes: dict[str, Any]
    phase: str

    @abstractmethod
    def phases(self) -> tuple[Callable[[], None], ...]:
        """The side's phases, in the order they run."""

    @abstractmethod
    def _connect(self) -> None:
        """Reach the target (`_reach`) and see it answer."""

    @abstractmethod
    def _judge(self) -> None:
        """Turn what the phases saw into the report's verdicts."""

    def _stop_driving(self) -> None:  # noqa: B027 - optional hook: most sides undo nothing
        """Leave the target as found (the plant kit stops commanding); nothing by default."""

    def run(self) -> None:
        try:
            self._connect()
            for phase in self.phases():
                self.phase = phase.__name__.strip("_").replace("_", " ")
                phase()
            self._stop_driving()
        except TargetGone as e:
            self._stop_driving()
            self.notes["gone"] = str(e)
        finally:
            for s in self.squatters:
                s._close()
            self.link.close()
        self._judge()

    def _reach(self) -> None:
        """Wait for the target's link, or fail with what to do about it."""
        o = self.o
        if not self.link.reconnect(o.wait_s):
            raise KitError(f"no {o.transport} target at {o.endpoint} within {o.wait_s:.0f} s"
                           + (" (the kit listens: start the target with --connect)"
                              if o.listen else ""))

"""A node's event log: each event numbered, logged and recorded on /events, in one place for
the plant, the controller and netem (docs/recording.md, "/events")."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Collection
from typing import Any

__all__ = ["EventLog"]


class EventLog:
    """``events(kind, detail, count=1)``: the next event of `source`, stamped on `wall_ns`.

    It goes to `logger` (WARNING for the kinds in `warn`, or for every kind with
    ``warn=None``; INFO otherwise; not at all without a logger) and, when a recorder is given,
    to its /events channel.
    With ``threadsafe``, events may come from several threads (netem's receive, release and
    control threads); the node loops call it from their one thread."""

    def __init__(self, source: str, wall_ns: Callable[[], int], recorder: Any | None,
                 logger: logging.Logger | None, *, warn: Collection[str] | None = (),
                 threadsafe: bool = False) -> None:
        self.source, self._wall_ns, self._log = source, wall_ns, logger
        self._warn = warn
        self._write = recorder.channel("/events").write if recorder is not None else None
        self._lock = threading.Lock() if threadsafe else None
        self.seq = 0

    def __call__(self, kind: str, detail: str, count: int = 1) -> None:
        if self._log is not None:
            loud = self._warn is None or kind in self._warn
            (self._log.warning if loud else self._log.info)("%s: %s", kind, detail)
        if self._lock is None:
            self._emit(kind, detail, count)
        else:
            with self._lock:
                self._emit(kind, detail, count)

    def _emit(self, kind: str, detail: str, count: int) -> None:
        self.seq += 1
        if self._write is not None:
            self._write(self.seq, self._wall_ns(), self.source, kind, detail, count)

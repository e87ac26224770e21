"""A node's recording, written by a recorder process of its own.

`RecorderProcess` creates the node's ring (`hil.recording.ring`), starts the recorder process
(`hil.recording.service`) on it and supervises it. The node's loop calls `channel(topic)
.write(*values)`, one slot write each; nothing in the node's process encodes, compresses or
writes files.

- Start: the recorder process is spawned with `os.posix_spawn` under SCHED_OTHER, in a session
  of its own (a terminal's Ctrl-C reaches the node, which then closes the recording), on the
  CPUs given (`cpus`: the ones the real-time loop does not use). `start()` returns once the
  process has opened the file.
- `poll()` (cheap; the node calls it a few times a second): a recorder process that died is
  reported (a `recorder_restart` event and a warning) and restarted. The new process first
  rebuilds the unfinished file the old one left, then writes a continuation file
  (`plant.1.mcap`, `plant.2.mcap`, ...) from where the ring stands. Nothing the node writes
  meanwhile is lost while the ring has room (8 s at 2 kHz by default), and what the old
  process had not flushed yet is lost (at most `flush_interval_s`).
- `close()`: marks the ring closed, waits for the recorder process to take the rest and
  finish the file, and removes the ring.
"""

from __future__ import annotations

import atexit
import logging
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.core.errors import RecordingError
from hil.recording.messages import Message
from hil.recording.ring import RingWriter, TopicWriter

log = logging.getLogger(__name__)


def continuation(path: Path, n: int) -> Path:
    """The n-th continuation file of a recording: plant.mcap -> plant.1.mcap."""
    return path if n == 0 else path.with_name(f"{path.stem}.{n}{path.suffix}")


class RecorderProcess:
    """Record the node's messages to `path` through a recorder process.

    Parameters
    ----------
    path
        The MCAP file (continuations after a restart go beside it).
    node
        The node's name (in the file and in the ring's name).
    messages
        The message types the node writes.
    capacities
        Ring slots per topic (default `default_capacity`).
    cpus
        CPUs the recorder process may use (None: inherit).
    flush_interval_s
        How often the recorder process flushes and fsyncs.
    wall_ns
        The log time of the node's messages: its clock's `wall_ns` (`clock.offset_s` moves it;
        the recorder process's own /recorder/stats are on the host's clock).
    """

    def __init__(self, path: str | os.PathLike[str], *, node: str, messages: Sequence[Message],
                 capacities: Mapping[str, int] | None = None, default_capacity: int = 16384,
                 cpus: Iterable[int] | None = None, flush_interval_s: float = 0.25,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.path = Path(path)
        self.node = node
        self.cpus = set(cpus) if cpus is not None else None
        self.flush_interval_s = float(flush_interval_s)
        self.ring = RingWriter(messages, capacities=capacities, name=node,
                               default_capacity=default_capacity, wall_ns=wall_ns)
        self.restarts = 0
        self._pid: int | None = None
        self._closed = False
        self._event: TopicWriter | None = None
        self._event_seq = 0

    # -- the node's side ---------------------------------------------------------------------
    def channel(self, topic: str) -> TopicWriter:
        return self.ring.channel(topic)

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        self.ring.add_metadata(name, data)

    @property
    def dropped_total(self) -> int:
        return sum(self.ring.dropped().values())

    @property
    def file(self) -> Path:
        """The file the recorder process writes now."""
        return continuation(self.path, self.restarts)

    def files(self) -> list[Path]:
        return [continuation(self.path, n) for n in range(self.restarts + 1)]

    # -- the process -------------------------------------------------------------------------
    def start(self, timeout_s: float = 30.0) -> RecorderProcess:
        self._spawn(resume=None)
        deadline = time.monotonic() + timeout_s
        while self.ring.consumer_pid != self._pid:
            if self._exited():
                self.ring.unlink()
                raise RecordingError(f"the recorder process for {self.path} exited at start "
                                     f"(see its error above)")
            if time.monotonic() > deadline:
                raise RecordingError(f"the recorder process for {self.path} did not start "
                                     f"within {timeout_s:g} s")
            time.sleep(0.005)
        atexit.register(self.close)
        return self

    def _spawn(self, resume: Path | None) -> None:
        argv = [sys.executable, "-m", "hil.commands.record_ring", str(self.ring.path),
                str(self.file), "--node", self.node,
                "--flush-interval", repr(self.flush_interval_s)]
        if resume is not None:
            argv += ["--resume", str(resume)]
        # posix_spawn: SCHED_OTHER from the first instruction, whatever the spawning thread
        # runs under (a restart is spawned from the plant's SCHED_FIFO tick thread, and a FIFO
        # child starting Python on the tick's CPU would hold it for tens of ms).
        self._pid = os.posix_spawn(
            sys.executable, argv, dict(os.environ), setsid=True,
            scheduler=(os.SCHED_OTHER, os.sched_param(0)),
            file_actions=[(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                          (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0)])
        if self.cpus:
            try:
                os.sched_setaffinity(self._pid, self.cpus)
            except OSError as exc:
                log.warning("recorder process: cannot place it on CPUs %s: %s",
                            sorted(self.cpus), exc)

    def _exited(self) -> bool:
        if self._pid is None:
            return True
        try:
            pid, _ = os.waitpid(self._pid, os.WNOHANG)
        except ChildProcessError:
            return True
        return pid != 0

    @property
    def pid(self) -> int | None:
        return self._pid

    def poll(self) -> bool:
        """Restart a recorder process that died; True if it had to."""
        if self._closed or not self._exited():
            return False
        old = self.file
        self.restarts += 1
        log.warning("recorder process for %s died; restarting it (%d), continuing in %s",
                    old, self.restarts, self.file)
        self._spawn(resume=old)
        return True

    def close(self, timeout_s: float = 30.0) -> None:
        """Let the recorder process take everything and finish the file; remove the ring."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self.ring.mark_closed()
        deadline = time.monotonic() + timeout_s
        while not self._exited():
            if time.monotonic() > deadline:
                self.ring.unlink()
                raise RecordingError(f"the recorder process for {self.file} did not finish "
                                     f"within {timeout_s:g} s")
            time.sleep(0.01)
        self.ring.unlink()

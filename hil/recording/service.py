"""The recorder process behind a node's ring: ``python -m hil.commands.record_ring``.

It maps the node's ring file (`hil.recording.ring`), takes the slots every `poll_s`, turns
them into JSON messages and writes them with a `McapSink`: the same topics, fields, schemas,
chunking and compression as an in-process recording, flushed and fsynced every
`flush_interval_s`. The ring's drop counters go into `/recorder/stats` and `recorder_drop`
events, as the in-process recorder's queue drops do.

It finishes the file (summary, footer) when the node closes the ring, and also when the node
dies: it then takes what is left in the ring, records a `producer_lost` event, finishes the
file and removes the ring. SIGINT is ignored (a terminal's Ctrl-C goes to the node, which then
closes the ring); SIGTERM asks it to finish once the node has closed the ring or died, or
after `grace_s`.

With ``--resume`` (a restart after an earlier recorder process of the same node died) the
earlier, unfinished file is first rebuilt in place by `hil.recording.recover`, and this process
writes to the continuation file it is given.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from pathlib import Path

from hil.core.errors import HilError

log = logging.getLogger("hil.recording.service")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def serve(ring_path: str | os.PathLike[str], out: str | os.PathLike[str], *, node: str,
          flush_interval_s: float = 0.25, poll_s: float = 0.01, compression: str = "zstd",
          grace_s: float = 5.0, resume: str | None = None) -> int:
    """Record the ring at `ring_path` to `out` until the node closes the ring or dies."""
    from hil.recording.messages import MESSAGES
    from hil.recording.recorder import McapSink
    from hil.recording.ring import RingReader
    from hil.recording.topics import TOPICS

    stop_at: list[float] = []
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: stop_at.append(time.monotonic() + grace_s))

    reader = RingReader(ring_path)
    if resume:
        _rebuild(Path(resume))
    sink = McapSink(out, node=node, schemas=TOPICS, compression=compression).open()
    reader.attach()
    producer = reader.producer_pid
    messages = {t: MESSAGES[t] for t in reader.topics}

    def take_all() -> None:
        for name, data in reader.take_metadata():
            sink.add_metadata(name, data)
        for topic, msg in messages.items():
            slots = reader.take(topic)
            if not len(slots):
                continue
            add = sink.add
            for log_time, m in msg.dicts(slots):
                add(topic, log_time, m["stamp_ns"], m["seq"], m)

    next_flush = time.monotonic() + flush_interval_s
    lost = False
    while True:
        closed = reader.closed
        if not closed and not _alive(producer):
            lost = True
        if closed or lost or (stop_at and time.monotonic() >= stop_at[0]):
            break
        take_all()
        now = time.monotonic()
        if now >= next_flush:
            sink.checkpoint(reader.dropped(), queued=reader.pending())
            next_flush = now + flush_interval_s
        time.sleep(poll_s)
    take_all()
    if lost:
        sink.event("producer_lost", f"the {node} process (pid {producer}) ended without "
                                    f"closing its recording; what it had written is kept")
    elif not closed:
        sink.event("recorder_stopped", f"SIGTERM: the {node} process had not closed its "
                                       f"recording within {grace_s:g} s")
    sink.finish(reader.dropped(), queued=reader.pending())
    reader.close()
    if lost:  # nobody else will remove it
        Path(ring_path).unlink(missing_ok=True)
    return 0


def _rebuild(path: Path) -> None:
    """Finish, in place, the file an earlier recorder process left unfinished."""
    from hil.recording.read import check_finished
    from hil.recording.recover import recover

    if not path.exists():
        return
    try:
        check_finished(path)
        return  # it did finish
    except HilError:
        pass
    fixed = path.with_name(path.name + ".recovered")
    report = recover(path, fixed, overwrite=True)
    fixed.replace(path)
    log.warning("recorder: rebuilt %s after its recorder process died (%d messages kept)",
                path, report.messages_kept)

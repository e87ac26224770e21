"""The MCAP recorder: a non-blocking `write()` for real-time loops, the file work on a thread.

The caller's side of `write()` stamps the message with the recorder's clock and appends one
tuple to a bounded deque; nothing else (no JSON, no locks, no I/O). A background thread drains
the deque, JSON-encodes, adds the messages to the MCAP writer (chunking, zstd/lz4 compression)
and every `flush_interval_s` closes the current chunk, flushes and fsyncs the file and records
the recorder's own counters on `/recorder/stats`. A killed process therefore loses at most the
last interval (plus what was still queued), and `hil recover` rebuilds an indexed file from
what reached the disk.

When the deque is full, `write()` returns False and counts the message as dropped; the count
goes into the file (`/recorder/stats`, and a `recorder_drop` event on `/events`).
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import operator
import os
import platform
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from hil import __version__
from hil.clock import Clock, SystemClock
from hil.errors import ConfigError, RecordingError
from hil.recording import topics as _topics

log = logging.getLogger(__name__)

COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

_UINT32 = 0xFFFFFFFF
# The writer thread sleeps briefly every _YIELD_EVERY messages (about 0.4 ms of work) so that a
# real-time thread waking up gets the GIL at once instead of after the interpreter's switch
# interval (5 ms by default); it costs the writer about a tenth of its throughput.
_YIELD_EVERY = 32
_YIELD_S = 20e-6


@dataclass(frozen=True)
class RecorderStats:
    """Counters of one recorder, per topic.

    Attributes
    ----------
    written
        Messages written to the file (the recorder's own `/recorder/stats` and `/events`
        messages included).
    dropped
        Messages refused by `write()` because the queue was full (or the recorder was closed).
    failed
        Messages that could not be recorded (a type JSON does not know, a stamp or sequence
        that is not a non-negative integer); logged once per topic.
    queued
        Messages waiting in the queue when the stats were taken.
    """

    written: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    failed: dict[str, int] = field(default_factory=dict)
    queued: int = 0

    @property
    def total_written(self) -> int:
        return sum(self.written.values())

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())

    @property
    def total_failed(self) -> int:
        return sum(self.failed.values())


class _Control:
    """A queue item that is not a message: topic registration, metadata or a flush request."""

    __slots__ = ("kind", "payload", "done")

    def __init__(self, kind: str, payload: Any = None, done: threading.Event | None = None):
        self.kind = kind
        self.payload = payload
        self.done = done


def _json_default(value: Any) -> Any:
    # numpy scalars and arrays (the nodes compute with numpy); called only for unknown types.
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def _finite(value: Any) -> Any:
    """Replace NaN and infinities by None (JSON has no such numbers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


_encode_strict = json.JSONEncoder(
    separators=(",", ":"), allow_nan=False, default=_json_default
).encode


def encode_message(message: Mapping[str, Any]) -> bytes:
    """JSON-encode a message as the recorder does (compact; NaN and inf become null)."""
    try:
        return _encode_strict(message).encode()
    except ValueError:
        plain = json.loads(json.dumps(message, default=_json_default))
        return _encode_strict(_finite(plain)).encode()


def encode_metadata(data: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata values are strings: keep strings, JSON-encode everything else.

    Raises
    ------
    ConfigError
        If a key is not a string or a value cannot be JSON-encoded.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"metadata must be a mapping of str to values, got {data!r}")
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise ConfigError(f"metadata key must be a string, got {key!r}")
        if isinstance(value, str):
            out[key] = value
            continue
        try:
            out[key] = json.dumps(value, default=_json_default, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"metadata value for {key!r} cannot be encoded: {exc}") from exc
    return out


def software_metadata(node: str) -> dict[str, str]:
    """The `software` metadata record every recording carries."""
    try:
        from importlib.metadata import version

        mcap_version = version("mcap")
    except Exception:  # the distribution metadata may be missing in odd installs
        mcap_version = "unknown"
    return {
        "name": "hydraulic-hil",
        "version": __version__,
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "mcap": mcap_version,
        "node": node,
        "pid": str(os.getpid()),
    }


class Recorder:
    """Record messages to an MCAP file without blocking the caller.

    Parameters
    ----------
    path
        The MCAP file to write (overwritten; parent directories are created).
    node
        Name of the recording node (goes into `/recorder/stats` and the `software` metadata).
    clock
        Source of `log_time` (its `wall_ns`); the system clock if None.
    queue_size
        Messages the queue holds; `write()` drops (and counts) beyond that.
    flush_interval_s
        Close the current chunk and flush/fsync the file this often (seconds). This bounds what
        a killed process loses: the last interval, plus whatever was still queued.
    compression
        Chunk compression: "zstd", "lz4" or "none".
    chunk_size
        Close a chunk earlier when it holds this many (uncompressed) bytes.

    Notes
    -----
    All topics of `hil.recording.topics.TOPICS` are registered; `register_topic` adds others.
    After `write()` the recorder owns the message dict: do not change it afterwards (it is
    encoded later, on the writer thread).

    Examples
    --------
    >>> with Recorder("run.mcap", node="plant") as rec:            # doctest: +SKIP
    ...     rec.write("/link/rtt", {...}, publish_time_ns=t, sequence=n)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        node: str,
        clock: Clock | None = None,
        queue_size: int = 65536,
        flush_interval_s: float = 0.25,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
    ):
        if not isinstance(node, str) or not node:
            raise ConfigError(f"node must be a non-empty string, got {node!r}")
        if not isinstance(queue_size, int) or isinstance(queue_size, bool) or queue_size < 1:
            raise ConfigError(f"queue_size must be a positive integer, got {queue_size!r}")
        if not isinstance(flush_interval_s, int | float) or not 0 < flush_interval_s <= 60:
            raise ConfigError(f"flush_interval_s must be in (0, 60] s, got {flush_interval_s!r}")
        if compression not in COMPRESSIONS:
            raise ConfigError(
                f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}"
            )
        if not isinstance(chunk_size, int) or chunk_size < 1024:
            raise ConfigError(f"chunk_size must be an integer >= 1024 bytes, got {chunk_size!r}")
        self.path = Path(path)
        self.node = node
        self.compression = compression
        self.queue_size = queue_size
        self.flush_interval_s = float(flush_interval_s)
        self._chunk_size = chunk_size
        self._clock = clock if clock is not None else SystemClock()
        # The system clock's wall_ns is time.time_ns: call it directly, one call less per write.
        self._wall_ns: Callable[[], int] = (
            time.time_ns if type(self._clock) is SystemClock else self._clock.wall_ns
        )
        self._schemas: dict[str, dict[str, Any]] = dict(_topics.TOPICS)
        self._queue: deque[tuple[Any, ...] | _Control] = deque()
        self._accepting = False
        self._state = "new"  # new -> open -> closing -> closed
        self._dropped: dict[str, int] = dict.fromkeys(self._schemas, 0)
        self._drop_lock = threading.Lock()
        self._written: dict[str, int] = dict.fromkeys(self._schemas, 0)
        self._failed: dict[str, int] = dict.fromkeys(self._schemas, 0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._stats_seq = 0
        self._event_seq = 0
        self._dropped_reported = 0

    # -- caller side ---------------------------------------------------------------------------

    def write(
        self, topic: str, message: dict[str, Any], *, publish_time_ns: int, sequence: int
    ) -> bool:
        """Queue one message; never blocks.

        Parameters
        ----------
        topic
            A registered topic (`TOPICS`, or one added by `register_topic`).
        message
            The message, matching the topic's schema. The recorder owns it from now on.
        publish_time_ns
            The sender's stamp (ns), the MCAP `publish_time`.
        sequence
            The sender's counter; MCAP keeps it modulo 2**32 (the message keeps the full value).

        Returns
        -------
        bool
            True if queued; False if the queue was full or the recorder closed (counted).

        Raises
        ------
        ConfigError
            If the topic is not registered.
        RecordingError
            If the recorder was never started.
        """
        if self._accepting and len(self._queue) < self.queue_size:
            if topic in self._schemas:
                self._queue.append((topic, self._wall_ns(), publish_time_ns, sequence, message))
                return True
            raise ConfigError(f"unknown topic {topic!r}: register it first (register_topic)")
        return self._refuse(topic)

    def _refuse(self, topic: str) -> bool:
        if topic not in self._schemas:
            raise ConfigError(f"unknown topic {topic!r}: register it first (register_topic)")
        if self._state == "new":
            raise RecordingError(f"recorder for {self.path} is not started (call start())")
        with self._drop_lock:
            self._dropped[topic] += 1
        return False

    def register_topic(self, name: str, schema: Mapping[str, Any]) -> None:
        """Add a topic beyond the fixed set (before or after `start`).

        Raises
        ------
        ConfigError
            If the name or schema is invalid, or the name is taken with a different schema.
        """
        checked = _topics.check_topic(name, schema)
        existing = self._schemas.get(name)
        if existing is not None:
            if existing != checked:
                raise ConfigError(f"topic {name} is already registered with another schema")
            return
        for counters in (self._dropped, self._written, self._failed):
            counters.setdefault(name, 0)
        # The registration reaches the writer thread before any message on the topic can.
        self._queue.append(_Control("topic", (name, checked)))
        self._schemas[name] = checked

    @property
    def topics(self) -> dict[str, dict[str, Any]]:
        """The registered topics and their schemas."""
        return dict(self._schemas)

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add an MCAP metadata record (e.g. "session", "design").

        Values that are not strings are JSON-encoded (MCAP metadata values are strings).

        Raises
        ------
        ConfigError
            If the name is empty or a value cannot be encoded.
        RecordingError
            If the recorder is closed.
        """
        if not isinstance(name, str) or not name:
            raise ConfigError(f"metadata name must be a non-empty string, got {name!r}")
        encoded = encode_metadata(data)
        if self._state in ("closing", "closed"):
            raise RecordingError(f"recorder for {self.path} is closed; metadata {name!r} lost")
        self._queue.append(_Control("metadata", (name, encoded)))

    def flush(self, timeout_s: float | None = 5.0) -> bool:
        """Write everything queued so far to disk (chunk closed, file fsynced); wait for it.

        Returns
        -------
        bool
            True once flushed; False on timeout or if the recorder is not running.
        """
        if self._state != "open" or self._thread is None or not self._thread.is_alive():
            return False
        done = threading.Event()
        self._queue.append(_Control("flush", done=done))
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not done.wait(0.05):
            if not self._thread.is_alive():  # the writer failed: nothing will flush
                return done.is_set()
            if deadline is not None and time.monotonic() >= deadline:
                return False
        return True

    @property
    def stats(self) -> RecorderStats:
        """A snapshot of the counters."""
        return RecorderStats(
            written=dict(self._written),
            dropped=dict(self._dropped),
            failed=dict(self._failed),
            queued=len(self._queue),
        )

    @property
    def running(self) -> bool:
        """True between `start()` and `close()`."""
        return self._state == "open"

    def start(self) -> Recorder:
        """Open the file, write header, schemas, channels and `software` metadata; start the
        writer thread. Returns self.

        Raises
        ------
        RecordingError
            If the file cannot be created, or the recorder was started before.
        """
        if self._state != "new":
            raise RecordingError(f"recorder for {self.path} was already started")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by the writer thread
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc
        self._writer = Writer(
            self._file,
            chunk_size=self._chunk_size,
            compression=COMPRESSIONS[self.compression],
        )
        self._writer.start(profile="", library=f"hydraulic-hil {__version__}")
        for name, schema in self._schemas.items():
            self._register_channel(name, schema)
        self._writer.add_metadata(_topics.METADATA_SOFTWARE, software_metadata(self.node))
        self._file.flush()
        self._state = "open"
        self._accepting = True
        self._thread = threading.Thread(
            target=self._run, name=f"recorder:{self.path.name}", daemon=True
        )
        self._thread.start()
        # A forgotten close() still finishes the file at interpreter exit (the thread is a
        # daemon, so it is alive when atexit runs).
        atexit.register(self._close_at_exit)
        return self

    def close(self, timeout_s: float | None = None) -> None:
        """Write what is queued, finish the file (summary, footer) and close it. Idempotent.

        Raises
        ------
        RecordingError
            If the writer thread failed (disk full, ...) or did not finish in `timeout_s`.
        """
        if self._state == "new":
            self._state = "closed"
            return
        self._accepting = False
        if self._state == "open":
            self._state = "closing"
            atexit.unregister(self._close_at_exit)
            self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
            if thread.is_alive():
                raise RecordingError(f"recorder for {self.path} did not finish in {timeout_s} s")
        if self._state == "closed":
            return
        self._state = "closed"
        if self._error is not None:
            raise RecordingError(f"recording {self.path} failed: {self._error}") from self._error

    def _close_at_exit(self) -> None:
        try:
            self.close(timeout_s=10.0)
        except RecordingError as exc:
            log.error("%s", exc)

    def __enter__(self) -> Recorder:
        if self._state == "new":
            self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Recorder({str(self.path)!r}, node={self.node!r}, state={self._state})"

    # -- writer thread -------------------------------------------------------------------------

    def _register_channel(self, name: str, schema: dict[str, Any]) -> None:
        assert self._writer is not None
        schema_id = self._writer.register_schema(
            name=_topics.schema_name(name, schema),
            encoding=SchemaEncoding.JSONSchema,
            data=json.dumps(schema).encode(),
        )
        self._channels[name] = self._writer.register_channel(
            topic=name, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )

    def _run(self) -> None:
        # The flush cadence is real time (it bounds what a crash loses on disk); the injected
        # clock only stamps the messages.
        poll_s = min(0.02, self.flush_interval_s / 4)
        next_flush = time.monotonic() + self.flush_interval_s
        try:
            while True:
                stopping = self._stop.is_set() if self._queue else self._stop.wait(poll_s)
                if stopping:
                    break
                self._drain(next_flush)
                now = time.monotonic()
                if now >= next_flush:
                    self._checkpoint()
                    next_flush = now + self.flush_interval_s
            self._drain(None)
            self._count_leftovers()
            self._checkpoint(sync=False)
            assert self._writer is not None
            self._writer.finish()
            self._sync()
        except BaseException as exc:  # recorded, re-raised by close(); the loop must not hang
            self._error = exc
            self._accepting = False
            log.error("recorder for %s failed: %s", self.path, exc)
        finally:
            if self._file is not None:
                try:
                    self._file.close()
                except OSError as exc:
                    self._error = self._error or exc

    def _drain(self, deadline: float | None) -> None:
        queue = self._queue
        writer = self._writer
        assert writer is not None
        channels = self._channels
        written = self._written
        n = 0
        while queue:
            item = queue.popleft()
            if type(item) is _Control:
                self._control(item)
                continue
            topic, log_time, publish_time, sequence, message = item
            try:
                # Checked before add_message: a bad field must not leave half a record behind.
                publish_time = operator.index(publish_time)
                if not 0 <= publish_time < 1 << 64:
                    raise ValueError(f"publish_time_ns {publish_time} out of range")
                sequence = operator.index(sequence) & _UINT32
                data = encode_message(message)
            except (TypeError, ValueError) as exc:
                self._failed[topic] += 1
                if self._failed[topic] == 1:
                    log.error("cannot record a message on %s (%s); counting failures", topic, exc)
                continue
            writer.add_message(
                channel_id=channels[topic],
                log_time=log_time,
                data=data,
                publish_time=publish_time,
                sequence=sequence,
            )
            written[topic] += 1
            n += 1
            if n % _YIELD_EVERY == 0:
                time.sleep(_YIELD_S)
            # Check the time now and then so a backlog does not delay the periodic flush.
            if deadline is not None and n % 512 == 0 and time.monotonic() >= deadline:
                return

    def _control(self, item: _Control) -> None:
        assert self._writer is not None
        if item.kind == "topic":
            name, schema = item.payload
            if name not in self._channels:
                self._register_channel(name, schema)
        elif item.kind == "metadata":
            name, data = item.payload
            self._writer.add_metadata(name, data)
        elif item.kind == "flush":
            self._checkpoint()
            if item.done is not None:
                item.done.set()

    def _own_message(self, topic: str, message: dict[str, Any], seq: int) -> None:
        assert self._writer is not None
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=message["stamp_ns"],
            data=encode_message(message),
            publish_time=message["stamp_ns"],
            sequence=seq & _UINT32,
        )
        self._written[topic] += 1

    def _checkpoint(self, sync: bool = True) -> None:
        """Record drops and counters, close the chunk, flush and fsync."""
        now = self._wall_ns()
        dropped = dict(self._dropped)
        total_dropped = sum(dropped.values())
        if total_dropped > self._dropped_reported:
            new = total_dropped - self._dropped_reported
            per_topic = ", ".join(f"{t}: {n}" for t, n in dropped.items() if n)
            self._own_message(
                "/events",
                {
                    "seq": self._event_seq,
                    "stamp_ns": now,
                    "source": "recorder",
                    "kind": "recorder_drop",
                    "detail": f"queue full ({self.queue_size}): {new} messages dropped since "
                    f"the last report; totals {per_topic}",
                    "count": new,
                },
                self._event_seq,
            )
            self._event_seq += 1
            self._dropped_reported = total_dropped
        self._own_message(
            "/recorder/stats",
            {
                "seq": self._stats_seq,
                "stamp_ns": now,
                "node": self.node,
                "written": sum(self._written.values()),
                "dropped": total_dropped,
                "dropped_by_topic": {t: n for t, n in dropped.items() if n},
                "failed": sum(self._failed.values()),
                "queued": len(self._queue),
            },
            self._stats_seq,
        )
        self._stats_seq += 1
        if sync:
            assert self._writer is not None
            self._writer.flush()
            self._sync()

    def _sync(self) -> None:
        assert self._file is not None
        self._file.flush()
        os.fsync(self._file.fileno())

    def _count_leftovers(self) -> None:
        # A write() racing close() can append after the final drain: count it as dropped.
        with self._drop_lock:
            while self._queue:
                item = self._queue.popleft()
                if type(item) is not _Control:
                    self._dropped[item[0]] += 1
                elif item.done is not None:
                    item.done.set()


def install_signal_handlers(
    *recorders: Recorder,
    signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM),
) -> Callable[[], None]:
    """Finish the recordings on SIGINT/SIGTERM, then let the process exit.

    On the signal, every recorder is closed (its file gets summary and footer), then
    SIGINT raises KeyboardInterrupt and SIGTERM raises SystemExit(128 + signum) in the main
    thread, so `finally` blocks and context managers still run. A second signal while closing
    is ignored. Must be called from the main thread.

    Returns
    -------
    Callable[[], None]
        Restores the previous handlers.

    Raises
    ------
    RecordingError
        If not called from the main thread.
    """
    if threading.current_thread() is not threading.main_thread():
        raise RecordingError("install_signal_handlers must be called from the main thread")
    closing = False

    def handler(signum: int, frame: FrameType | None) -> None:
        nonlocal closing
        if closing:
            return
        closing = True
        for rec in recorders:
            try:
                rec.close(timeout_s=10.0)
            except RecordingError as exc:
                log.error("%s", exc)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    previous = {sig: signal.signal(sig, handler) for sig in signals}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore

"""Writing MCAP files: a synchronous sink, and a non-blocking recorder on a thread.

`McapSink` is the file side, used from one thread: it registers a channel per topic (json +
jsonschema), JSON-encodes and adds each message, and at every checkpoint records the counters
on `/recorder/stats` (and a `recorder_drop` event on `/events` when there are new drops),
closes the current chunk, flushes and fsyncs. A killed process therefore loses at most what
came after the last checkpoint, and `hil recover` rebuilds an indexed file from what reached
the disk. The recorder process behind the nodes' shared-memory rings
(`hil.recording.service`) drives a sink directly.

`Recorder` is for code that is not real time (the simulator, tools, tests): `write()` stamps
the message with the recorder's clock and appends one tuple to a bounded deque (no JSON, no
locks, no I/O); a background thread drains the deque into a sink and checkpoints every
`flush_interval_s`. When the deque is full, `write()` returns False and counts the drop. The
real-time nodes do not use it: a Python thread that encodes JSON holds the GIL their tick needs
(docs/recording.md); they write to a `hil.recording.ring` instead.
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
from hil.core.clock import Clock, SystemClock
from hil.core.errors import ConfigError, RecordingError
from hil.recording import topics as _topics
from hil.recording.messages import MESSAGES, Message

log = logging.getLogger(__name__)

COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

_UINT32 = 0xFFFFFFFF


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


class _PackedIndex:
    """One chunk index kept as the bytes of its record (what the summary gets)."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, stream: Any) -> None:
        stream.write(self.data)


class _PackedIndexes(list):  # type: ignore[type-arg]
    """The writer's list of chunk indexes, each packed into its record's bytes as it comes.

    The official writer keeps a `ChunkIndex` object per chunk until `finish` writes the
    summary: about 1 KB each, and a recording flushed every 0.25 s makes 4 chunks a second (a
    recorder process grew 2.8 MiB, 6.7 %, in a 10-minute soak). Packed, one takes about 200
    bytes, and the summary written is the same bytes."""

    def append(self, index: Any) -> None:
        from mcap.data_stream import RecordBuilder

        builder = RecordBuilder()
        index.write(builder)
        super().append(_PackedIndex(builder.end()))


class McapSink:
    """The file side of a recording, used from one thread.

    Parameters
    ----------
    path
        The MCAP file to write (overwritten; parent directories are created).
    node
        Name of the recording node (in `/recorder/stats` and the `software` metadata).
    schemas
        Topic -> JSON Schema of every channel to register at `open()`.
    compression, chunk_size
        Chunk compression ("zstd", "lz4", "none") and the uncompressed size at which a chunk is
        closed early.
    clock
        Stamps the sink's own messages (`/recorder/stats`, drop events): its `wall_ns`.
    """

    def __init__(self, path: str | os.PathLike[str], *, node: str,
                 schemas: Mapping[str, Mapping[str, Any]], compression: str = "zstd",
                 chunk_size: int = 1 << 20, clock: Clock | None = None) -> None:
        if not isinstance(node, str) or not node:
            raise ConfigError(f"node must be a non-empty string, got {node!r}")
        if compression not in COMPRESSIONS:
            raise ConfigError(
                f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}"
            )
        if not isinstance(chunk_size, int) or chunk_size < 1024:
            raise ConfigError(f"chunk_size must be an integer >= 1024 bytes, got {chunk_size!r}")
        self.path = Path(path)
        self.node = node
        self.compression = compression
        self._chunk_size = chunk_size
        self._clock = clock if clock is not None else SystemClock()
        self.schemas: dict[str, dict[str, Any]] = {k: dict(v) for k, v in schemas.items()}
        self.written: dict[str, int] = dict.fromkeys(self.schemas, 0)
        self.failed: dict[str, int] = dict.fromkeys(self.schemas, 0)
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._stats_seq = 0
        self._event_seq = 0
        self._dropped_reported = 0

    def open(self) -> McapSink:
        """Create the file; write the header, every schema and channel, and the `software`
        metadata. Raises `RecordingError` if the file cannot be created."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by finish()
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc
        self._writer = Writer(self._file, chunk_size=self._chunk_size,
                              compression=COMPRESSIONS[self.compression])
        # The writer's private list of chunk indexes (mcap-python 1.x); if a future version
        # renames it, indexes stay full objects, which only costs memory.
        if isinstance(getattr(self._writer, "_Writer__chunk_indices", None), list):
            self._writer._Writer__chunk_indices = _PackedIndexes()  # type: ignore[attr-defined]
        self._writer.start(profile="", library=f"hydraulic-hil {__version__}")
        for name, schema in self.schemas.items():
            self._register_channel(name, schema)
        self._writer.add_metadata(_topics.METADATA_SOFTWARE, software_metadata(self.node))
        self._file.flush()
        return self

    def register(self, name: str, schema: dict[str, Any]) -> None:
        """Add a channel (a topic beyond those given at construction)."""
        if name in self._channels:
            return
        self.schemas[name] = schema
        self.written.setdefault(name, 0)
        self.failed.setdefault(name, 0)
        if self._writer is not None:
            self._register_channel(name, schema)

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

    def add(self, topic: str, log_time: int, publish_time: int, sequence: int,
            message: Mapping[str, Any]) -> bool:
        """Encode and add one message; False (counted in `failed`, logged once per topic)
        when it cannot be recorded (a type JSON does not know, a bad stamp or sequence)."""
        assert self._writer is not None
        try:
            # Checked before add_message: a bad field must not leave half a record behind.
            publish_time = operator.index(publish_time)
            if not 0 <= publish_time < 1 << 64:
                raise ValueError(f"publish_time_ns {publish_time} out of range")
            sequence = operator.index(sequence) & _UINT32
            data = encode_message(message)
        except (TypeError, ValueError) as exc:
            self.failed[topic] += 1
            if self.failed[topic] == 1:
                log.error("cannot record a message on %s (%s); counting failures", topic, exc)
            return False
        self._writer.add_message(channel_id=self._channels[topic], log_time=log_time,
                                 data=data, publish_time=publish_time, sequence=sequence)
        self.written[topic] += 1
        return True

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        assert self._writer is not None
        self._writer.add_metadata(name, dict(data))

    def event(self, kind: str, detail: str, count: int = 1) -> None:
        """The recorder's own event on `/events` (source "recorder")."""
        now = self._clock.wall_ns()
        self._own("/events", {"seq": self._event_seq, "stamp_ns": now, "source": "recorder",
                              "kind": kind, "detail": detail, "count": count}, self._event_seq)
        self._event_seq += 1

    def _own(self, topic: str, message: dict[str, Any], seq: int) -> None:
        assert self._writer is not None
        self._writer.add_message(channel_id=self._channels[topic], log_time=message["stamp_ns"],
                                 data=encode_message(message), publish_time=message["stamp_ns"],
                                 sequence=seq & _UINT32)
        self.written[topic] += 1

    def checkpoint(self, dropped: Mapping[str, int], *, queued: int = 0,
                   sync: bool = True) -> None:
        """Record new drops and the counters, close the chunk, flush and fsync.

        `dropped` holds the totals so far per topic (what the caller's queue or ring refused).
        """
        now = self._clock.wall_ns()
        total_dropped = sum(dropped.values())
        if total_dropped > self._dropped_reported:
            new = total_dropped - self._dropped_reported
            per_topic = ", ".join(f"{t}: {n}" for t, n in dropped.items() if n)
            self.event("recorder_drop", f"{new} messages dropped since the last report "
                                        f"(queue or ring full); totals {per_topic}", new)
            self._dropped_reported = total_dropped
        self._own("/recorder/stats", {
            "seq": self._stats_seq, "stamp_ns": now, "node": self.node,
            "written": sum(self.written.values()), "dropped": total_dropped,
            "dropped_by_topic": {t: n for t, n in dropped.items() if n},
            "failed": sum(self.failed.values()), "queued": queued}, self._stats_seq)
        self._stats_seq += 1
        if sync:
            assert self._writer is not None
            self._writer.flush()
            self._sync()

    def _sync(self) -> None:
        assert self._file is not None
        self._file.flush()
        os.fsync(self._file.fileno())

    def finish(self, dropped: Mapping[str, int], *, queued: int = 0) -> None:
        """A last checkpoint, then the summary and footer; closes the file."""
        try:
            self.checkpoint(dropped, queued=queued, sync=False)
            assert self._writer is not None
            self._writer.finish()
            self._sync()
        finally:
            self.close_file()

    def close_file(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class Recorder:
    """Record messages to an MCAP file without blocking the caller (not for real-time loops:
    the writer thread runs Python code that holds the GIL).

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
    ...     rec.channel("/link/rtt").write(seq, stamp_ns, rtt_s, command_seq)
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
        if not isinstance(queue_size, int) or isinstance(queue_size, bool) or queue_size < 1:
            raise ConfigError(f"queue_size must be a positive integer, got {queue_size!r}")
        if not isinstance(flush_interval_s, int | float) or not 0 < flush_interval_s <= 60:
            raise ConfigError(f"flush_interval_s must be in (0, 60] s, got {flush_interval_s!r}")
        self._clock = clock if clock is not None else SystemClock()
        self._sink = McapSink(path, node=node, schemas=_topics.TOPICS, compression=compression,
                              chunk_size=chunk_size, clock=self._clock)
        self.path = self._sink.path
        self.node = node
        self.compression = compression
        self.queue_size = queue_size
        self.flush_interval_s = float(flush_interval_s)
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
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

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

    def channel(self, topic: str) -> _Channel:
        """A writer of one declared message type (`hil.recording.messages`): its
        `write(*values)` takes the field values in order, as a ring's channel does."""
        message = MESSAGES.get(topic)
        if message is None:
            raise ConfigError(f"{topic!r} is not a declared message type; known: "
                              f"{sorted(MESSAGES)}")
        return _Channel(self, message)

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
        self._dropped.setdefault(name, 0)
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
            written=dict(self._sink.written),
            dropped=dict(self._dropped),
            failed=dict(self._sink.failed),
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
        self._sink.open()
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

    def _run(self) -> None:
        # The flush cadence is real time (it bounds what a crash loses on disk); the injected
        # clock only stamps the messages.
        poll_s = min(0.02, self.flush_interval_s / 4)
        next_flush = time.monotonic() + self.flush_interval_s
        sink = self._sink
        try:
            while True:
                stopping = self._stop.is_set() if self._queue else self._stop.wait(poll_s)
                if stopping:
                    break
                self._drain(next_flush)
                now = time.monotonic()
                if now >= next_flush:
                    sink.checkpoint(self._dropped, queued=len(self._queue))
                    next_flush = now + self.flush_interval_s
            self._drain(None)
            self._count_leftovers()
            sink.finish(self._dropped)
        except BaseException as exc:  # recorded, re-raised by close(); the loop must not hang
            self._error = exc
            self._accepting = False
            log.error("recorder for %s failed: %s", self.path, exc)
        finally:
            try:
                sink.close_file()
            except OSError as exc:
                self._error = self._error or exc

    def _drain(self, deadline: float | None) -> None:
        queue = self._queue
        add = self._sink.add
        n = 0
        while queue:
            item = queue.popleft()
            if type(item) is _Control:
                self._control(item)
                continue
            add(*item)
            n += 1
            # Check the time now and then so a backlog does not delay the periodic flush.
            if deadline is not None and n % 512 == 0 and time.monotonic() >= deadline:
                return

    def _control(self, item: _Control) -> None:
        if item.kind == "topic":
            self._sink.register(*item.payload)
        elif item.kind == "metadata":
            self._sink.add_metadata(*item.payload)
        elif item.kind == "flush":
            self._sink.checkpoint(self._dropped, queued=len(self._queue))
            if item.done is not None:
                item.done.set()

    def _count_leftovers(self) -> None:
        # A write() racing close() can append after the final drain: count it as dropped.
        with self._drop_lock:
            while self._queue:
                item = self._queue.popleft()
                if type(item) is not _Control:
                    self._dropped[item[0]] += 1
                elif item.done is not None:
                    item.done.set()


class _Channel:
    """`Recorder.channel(topic)`: one declared message type, values in field order."""

    __slots__ = ("_recorder", "message", "_topic")

    def __init__(self, recorder: Recorder, message: Message) -> None:
        self._recorder, self.message, self._topic = recorder, message, message.topic

    def write(self, *values: Any) -> bool:
        msg = self.message.as_dict(values)
        return self._recorder.write(self._topic, msg, publish_time_ns=msg["stamp_ns"],
                                    sequence=msg["seq"])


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

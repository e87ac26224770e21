"""Shared-memory rings between a real-time loop and a helper process.

A `RingFile` is a file in /dev/shm (memory, no disk I/O, when the host has it) holding one or
more rings of fixed-size slots. Each ring has one writer and one reader, in two processes: the
writer owns `head` (slots written) and `dropped` (slots refused because the ring was full),
the reader owns `tail` (slots taken). A slot is written before `head` moves past it and read
before `tail` does, and the writer never overwrites a slot the reader has not passed, so
neither side waits for the other: no lock, no system call, one `struct.pack_into` per slot.
The two processes rely on stores becoming visible in program order, which x86-64's memory
model (TSO) gives; on a weakly ordered CPU a reader could see `head` before the slot's bytes.

Two users:

- recording (`hil.recording.process`): the node's loop writes each message as one slot of
  its `Message.slot` layout (`TopicWriter`); the recorder process (`hil.recording.service`)
  takes the slots with numpy (`RingReader`) and does the JSON, compression and file work in
  its own interpreter. Metadata records (the session, the design) travel through a ring of
  their own, `METADATA_TOPIC`, of a few large slots;
- a link whose back-end runs in a helper process (`hil.link.process`): frames, one per
  slot, length first (`FrameWriter`, `FrameReader`).

Layout (little-endian):

    0     header, 64 bytes: magic "HILRING2", version, ring count, writer's pid, state (0 open,
          1 closed by the writer), reader's pid (0 until a reader is attached)
    64    64 words for the users' own counters (`RingFile.user`)
    576   one 256-byte entry per ring: name (64 bytes); capacity, slot size, data offset;
          head and dropped (written by the writer, offset 128); tail (by the reader, 192)
    ...   the slots of each ring, 64-byte aligned
"""

from __future__ import annotations

import json
import mmap
import os
import secrets
import struct
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.errors import ConfigError, RecordingError
from hil.recording.messages import MESSAGES, Message

MAGIC = b"HILRING2"
VERSION = 2
METADATA_TOPIC = "#metadata"
_HEADER = struct.Struct("<8sIIQQQ")  # magic, version, n_rings, writer_pid, state, reader_pid
_HEADER_SIZE = 64
USER_WORDS = 64
_ENTRIES = _HEADER_SIZE + 8 * USER_WORDS
_ENTRY = 256
_NAME = 64
# u64 word indices: in the header, and inside an entry
_W_STATE, _W_READER = 3, 4
_E_CAPACITY, _E_SLOT, _E_OFFSET, _E_HEAD, _E_DROPPED, _E_TAIL = 8, 9, 10, 16, 17, 24
_META_NAME = 64
_META_SLOT = 65536
_META_CAPACITY = 16
_FRAME_LEN = struct.Struct("<H")

STATE_OPEN, STATE_CLOSED = 0, 1


def ring_dir() -> Path:
    """/dev/shm where the host has it (memory), else the temporary directory."""
    shm = Path("/dev/shm")
    return shm if shm.is_dir() and os.access(shm, os.W_OK) else Path(tempfile.gettempdir())


def _align(n: int) -> int:
    return (n + 63) & ~63


class Slots:
    """One ring of a `RingFile`: where its slots are and the indices of its words."""

    __slots__ = ("name", "base", "size", "capacity", "w_head", "w_tail", "w_dropped")

    def __init__(self, words: memoryview, index: int, name: str) -> None:
        entry = (_ENTRIES + index * _ENTRY) // 8
        self.name = name
        self.capacity = int(words[entry + _E_CAPACITY])
        self.size = int(words[entry + _E_SLOT])
        self.base = int(words[entry + _E_OFFSET])
        self.w_head, self.w_tail = entry + _E_HEAD, entry + _E_TAIL
        self.w_dropped = entry + _E_DROPPED


class RingFile:
    """The mapped file of one or more rings. Build with `create` (the writer) or `attach`."""

    def __init__(self, path: Path, mm: mmap.mmap) -> None:
        self.path = path
        self.mm = mm
        self.words = memoryview(mm).cast("Q")
        magic, version, n, pid, _, _ = _HEADER.unpack_from(mm, 0)
        if magic != MAGIC or version != VERSION:
            raise RecordingError(f"{path} is not a version-{VERSION} hil ring file")
        self.writer_pid = int(pid)
        self.rings: dict[str, Slots] = {}
        for i in range(n):
            base = _ENTRIES + i * _ENTRY
            name = bytes(mm[base:base + _NAME]).rstrip(b"\0").decode()
            self.rings[name] = Slots(self.words, i, name)

    @classmethod
    def create(cls, rings: Sequence[tuple[str, int, int]], *, name: str = "node",
               path: str | os.PathLike[str] | None = None) -> RingFile:
        """A new ring file with `rings` = (name, slot size, capacity) each; every page is
        touched now, so that a first write to one never costs a page fault in the loop."""
        for ring, slot, cap in rings:
            if not isinstance(cap, int) or cap < 1 or slot < 1:
                raise ConfigError(f"ring {ring}: capacity and slot size must be positive")
        where = Path(path) if path is not None else \
            ring_dir() / f"hil-{name}-{os.getpid()}-{secrets.token_hex(4)}.ring"
        offset = _align(_ENTRIES + _ENTRY * len(rings))
        layout = []
        for ring, slot, cap in rings:
            layout.append((ring, slot, cap, offset))
            offset = _align(offset + slot * cap)
        fd = os.open(where, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.ftruncate(fd, offset)
            mm = mmap.mmap(fd, offset)
        finally:
            os.close(fd)
        zeros = bytes(1 << 20)
        for off in range(0, offset, len(zeros)):
            n = min(len(zeros), offset - off)
            mm[off:off + n] = zeros[:n]
        _HEADER.pack_into(mm, 0, MAGIC, VERSION, len(rings), os.getpid(), STATE_OPEN, 0)
        words = memoryview(mm).cast("Q")
        for i, (ring, slot, cap, off) in enumerate(layout):
            base = _ENTRIES + i * _ENTRY
            mm[base:base + _NAME] = ring.encode().ljust(_NAME, b"\0")
            words[base // 8 + _E_CAPACITY] = cap
            words[base // 8 + _E_SLOT] = slot
            words[base // 8 + _E_OFFSET] = off
        words.release()
        return cls(where, mm)

    @classmethod
    def attach(cls, path: str | os.PathLike[str]) -> RingFile:
        where = Path(path)
        try:
            fd = os.open(where, os.O_RDWR)
        except OSError as exc:
            raise RecordingError(f"cannot open ring file {where}: {exc}") from exc
        try:
            mm = mmap.mmap(fd, os.fstat(fd).st_size)
        finally:
            os.close(fd)
        return cls(where, mm)

    def slots(self, name: str) -> Slots:
        try:
            return self.rings[name]
        except KeyError:
            raise ConfigError(f"{self.path} has no ring {name!r}; it has "
                              f"{sorted(self.rings)}") from None

    def user(self, i: int) -> int:
        """The word index of user counter `i` (0 <= i < USER_WORDS)."""
        if not 0 <= i < USER_WORDS:
            raise ConfigError(f"user word {i} outside [0, {USER_WORDS})")
        return _HEADER_SIZE // 8 + i

    @property
    def closed(self) -> bool:
        return int(self.words[_W_STATE]) == STATE_CLOSED

    def mark_closed(self) -> None:
        """Tell the reader that nothing more will come."""
        self.words[_W_STATE] = STATE_CLOSED

    @property
    def reader_pid(self) -> int:
        return int(self.words[_W_READER])

    def mark_attached(self) -> None:
        """Say that the reader is there (the writer waits for it at start)."""
        self.words[_W_READER] = os.getpid()

    def pending(self) -> int:
        w = self.words
        return sum(int(w[s.w_head] - w[s.w_tail]) for s in self.rings.values())

    def close(self) -> None:
        self.words.release()
        try:
            self.mm.close()
        except BufferError:  # a numpy view still exists; the mapping goes with the process
            pass

    def unlink(self) -> None:
        self.close()
        self.path.unlink(missing_ok=True)


# -- recorded messages -----------------------------------------------------------------------

class TopicWriter:
    """The writer's side of one topic: `write(*values)` with the field values in order.

    Values are in slot form: numbers as they are, NaN (or None) for an absent (nullable)
    float; str and enum fields also take text and names (converted). Returns False when the
    ring is full, and counts it (`dropped`)."""

    __slots__ = ("message", "_pack", "_buf", "_words", "_base", "_size", "_capacity", "_head",
                 "_w_head", "_w_tail", "_w_dropped", "dropped", "_always", "_nullable",
                 "_clock")

    def __init__(self, rf: RingFile, message: Message,
                 clock: Callable[[], int] = time.time_ns) -> None:
        s = rf.slots(message.topic)
        w = rf.words
        self.message = message
        self._pack = message.slot.pack_into
        self._buf, self._words = rf.mm, w
        self._base, self._size, self._capacity = s.base, s.size, s.capacity
        self._w_head, self._w_tail, self._w_dropped = s.w_head, s.w_tail, s.w_dropped
        self._head = int(w[s.w_head])
        self.dropped = int(w[s.w_dropped])
        self._always = any(f.kind in ("str", "enum") for f in message.fields)
        self._nullable = any(f.nullable for f in message.fields)
        self._clock = clock  # the log time: the node's wall clock

    @property
    def written(self) -> int:
        return self._head

    def write(self, *values: Any) -> bool:
        head = self._head
        if head - self._words[self._w_tail] >= self._capacity:
            self.dropped += 1
            self._words[self._w_dropped] = self.dropped
            return False
        if self._always or (self._nullable and None in values):
            values = self.message.pack_values(values)
        self._pack(self._buf, self._base + (head % self._capacity) * self._size,
                   self._clock(), *values)
        self._head = head = head + 1
        self._words[self._w_head] = head
        return True


class RingWriter:
    """Create the ring file of a node's recording and write to it (the node's side).

    Parameters
    ----------
    messages
        The message types this node records (`hil.recording.messages`).
    capacities
        Slots per topic; topics not named get `default_capacity`.
    wall_ns
        The log time of every slot: the node's wall clock (its `Clock.wall_ns`).
    """

    def __init__(self, messages: Sequence[Message], *, capacities: Mapping[str, int] | None = None,
                 default_capacity: int = 4096, path: str | os.PathLike[str] | None = None,
                 name: str = "node", wall_ns: Callable[[], int] = time.time_ns) -> None:
        capacities = dict(capacities or {})
        rings = [(m.topic, m.slot.size, capacities.pop(m.topic, default_capacity))
                 for m in messages]
        if capacities:
            raise ConfigError(f"ring capacities for topics it does not record: "
                              f"{sorted(capacities)}")
        rings.append((METADATA_TOPIC, _META_SLOT, _META_CAPACITY))
        self.file = rf = RingFile.create(rings, name=name, path=path)
        self.path = rf.path
        self.messages = {m.topic: m for m in messages}
        self._writers = {m.topic: TopicWriter(rf, m, wall_ns) for m in messages}
        self._meta = rf.slots(METADATA_TOPIC)

    def channel(self, topic: str) -> TopicWriter:
        try:
            return self._writers[topic]
        except KeyError:
            raise ConfigError(f"this ring does not record {topic!r}; it has "
                              f"{sorted(self._writers)}") from None

    def add_metadata(self, name: str, data: Mapping[str, Any], timeout_s: float = 5.0) -> None:
        """One MCAP metadata record; waits (up to `timeout_s`) while the metadata slots are
        full. Not for the real-time loop."""
        from hil.recording.recorder import encode_metadata

        if not isinstance(name, str) or not name or len(name.encode()) > _META_NAME:
            raise ConfigError(f"metadata name must be 1..{_META_NAME} bytes, got {name!r}")
        text = json.dumps(encode_metadata(data)).encode()
        if len(text) > _META_SLOT - _META_NAME - 4:
            raise RecordingError(f"metadata {name!r} is {len(text)} bytes, more than a "
                                 f"metadata slot holds ({_META_SLOT - _META_NAME - 4})")
        rf, s = self.file, self._meta
        deadline = time.monotonic() + timeout_s
        head = int(rf.words[s.w_head])
        while head - rf.words[s.w_tail] >= s.capacity:
            if time.monotonic() > deadline:
                raise RecordingError(f"metadata {name!r} lost: the recorder process took "
                                     f"none of the last {s.capacity} records")
            time.sleep(0.01)
        off = s.base + (head % s.capacity) * s.size
        rf.mm[off:off + _META_NAME] = name.encode().ljust(_META_NAME, b"\0")
        struct.pack_into("<I", rf.mm, off + _META_NAME, len(text))
        rf.mm[off + _META_NAME + 4:off + _META_NAME + 4 + len(text)] = text
        rf.words[s.w_head] = head + 1

    @property
    def consumer_pid(self) -> int:
        return self.file.reader_pid

    def dropped(self) -> dict[str, int]:
        return {t: w.dropped for t, w in self._writers.items()}

    def written(self) -> dict[str, int]:
        return {t: w.written for t, w in self._writers.items()}

    def mark_closed(self) -> None:
        self.file.mark_closed()

    def unlink(self) -> None:
        self.file.unlink()


class RingReader:
    """Attach to a node's recording ring file and take what was written (the recorder
    process's side)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.file = rf = RingFile.attach(path)
        self.path = rf.path
        self.producer_pid = rf.writer_pid
        unknown = [t for t in rf.rings if t != METADATA_TOPIC and t not in MESSAGES]
        if unknown:
            raise RecordingError(f"{self.path}: unknown topics {unknown}")
        self._views = {t: np.frombuffer(rf.mm, dtype=MESSAGES[t].dtype, count=s.capacity,
                                        offset=s.base)
                       for t, s in rf.rings.items() if t != METADATA_TOPIC}

    @property
    def topics(self) -> list[str]:
        return list(self._views)

    @property
    def closed(self) -> bool:
        return self.file.closed

    def attach(self) -> None:
        self.file.mark_attached()

    def pending(self) -> int:
        return self.file.pending()

    def dropped(self) -> dict[str, int]:
        w = self.file.words
        return {t: int(w[self.file.rings[t].w_dropped]) for t in self._views}

    def take(self, topic: str, limit: int | None = None) -> np.ndarray:
        """Copy out the slots written since the last call (at most `limit`) and free them."""
        w, s = self.file.words, self.file.rings[topic]
        tail, head = int(w[s.w_tail]), int(w[s.w_head])
        n = head - tail if limit is None else min(head - tail, limit)
        view = self._views[topic]
        if n <= 0:
            return view[:0].copy()
        start = tail % s.capacity
        if start + n <= s.capacity:
            out = view[start:start + n].copy()
        else:
            out = np.concatenate([view[start:], view[:start + n - s.capacity]])
        w[s.w_tail] = tail + n
        return out

    def take_metadata(self) -> list[tuple[str, dict[str, str]]]:
        rf = self.file
        s, w, mm = rf.slots(METADATA_TOPIC), rf.words, rf.mm
        out = []
        while (tail := int(w[s.w_tail])) < int(w[s.w_head]):
            off = s.base + (tail % s.capacity) * s.size
            name = bytes(mm[off:off + _META_NAME]).rstrip(b"\0").decode()
            (size,) = struct.unpack_from("<I", mm, off + _META_NAME)
            out.append((name, json.loads(bytes(mm[off + _META_NAME + 4:
                                                  off + _META_NAME + 4 + size]))))
            w[s.w_tail] = tail + 1
        return out

    def close(self) -> None:
        self._views.clear()
        self.file.close()


# -- frames ------------------------------------------------------------------------------------

FRAME_SLOT = _FRAME_LEN.size + 512  # length, then a frame of at most wire.MAX_FRAME_SIZE


class FrameWriter:
    """Write whole frames (bytes) into one ring; False (counted) when it is full."""

    __slots__ = ("_mm", "_words", "_s", "_head", "dropped")

    def __init__(self, rf: RingFile, name: str) -> None:
        self._mm, self._words, self._s = rf.mm, rf.words, rf.slots(name)
        self._head = int(self._words[self._s.w_head])
        self.dropped = int(self._words[self._s.w_dropped])

    def write(self, frame: bytes) -> bool:
        s, w, head = self._s, self._words, self._head
        n = len(frame)
        if head - w[s.w_tail] >= s.capacity or n > s.size - 2:
            self.dropped += 1
            w[s.w_dropped] = self.dropped
            return False
        off = s.base + (head % s.capacity) * s.size
        _FRAME_LEN.pack_into(self._mm, off, n)
        self._mm[off + 2:off + 2 + n] = frame
        self._head = head + 1
        w[s.w_head] = head + 1
        return True


class FrameReader:
    """Take whole frames out of one ring, oldest first."""

    __slots__ = ("_mm", "_words", "_s")

    def __init__(self, rf: RingFile, name: str) -> None:
        self._mm, self._words, self._s = rf.mm, rf.words, rf.slots(name)

    def take(self) -> bytes | None:
        s, w = self._s, self._words
        tail = w[s.w_tail]
        if tail == w[s.w_head]:
            return None
        off = s.base + (tail % s.capacity) * s.size
        (n,) = _FRAME_LEN.unpack_from(self._mm, off)
        frame = self._mm[off + 2:off + 2 + n]
        w[s.w_tail] = tail + 1
        return frame

    def __len__(self) -> int:
        return int(self._words[self._s.w_head] - self._words[self._s.w_tail])

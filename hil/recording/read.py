"""Reading recordings back with the official `mcap` reader.

A file whose writer was killed has no summary and no footer; the official reader's behaviour
on such files ranges from a clear error to garbage, so every function here checks the end of
the file first and raises `RecordingError` that says to run `hil recover`.
"""

from __future__ import annotations

import json
import operator
import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE, McapReader, make_reader
from mcap.records import Chunk
from mcap.writer import MCAP0_MAGIC

from hil.core.errors import RecordingError


class RecordedMessage(NamedTuple):
    """One message read back from a recording."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: dict[str, Any]


@dataclass(frozen=True)
class RecordingInfo:
    """What a finished recording's summary says.

    Attributes
    ----------
    message_counts
        Messages per topic (every channel, also the empty ones).
    start_ns, end_ns
        log_time of the first and last message (0 if none).
    metadata
        Names of the metadata records.
    library
        The writer named in the header.
    """

    message_counts: dict[str, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    metadata: list[str] = field(default_factory=list)
    library: str = ""

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def check_finished(path: str | os.PathLike[str]) -> None:
    """Raise RecordingError unless `path` is an MCAP file with its footer (a finished file)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(len(MCAP0_MAGIC))
            tail = b""
            if size >= len(MCAP0_MAGIC) * 2 + FOOTER_SIZE:
                f.seek(size - len(MCAP0_MAGIC) - FOOTER_SIZE)
                tail = f.read()
    except OSError as exc:
        raise RecordingError(f"cannot read recording {p}: {exc}") from exc
    if head != MCAP0_MAGIC:
        raise RecordingError(f"{p} is not an MCAP file (no MCAP magic at its start)")
    finished = (
        len(tail) == FOOTER_SIZE + len(MCAP0_MAGIC)
        and tail[-len(MCAP0_MAGIC) :] == MCAP0_MAGIC
        and tail[0] == Opcode.FOOTER
        and struct.unpack_from("<Q", tail, 1)[0] == FOOTER_SIZE - 9
    )
    if not finished:
        raise RecordingError(
            f"{p} has no MCAP footer: its writer did not finish it (killed, or the file was cut "
            f"short). Run `hil recover {p} -o FIXED.mcap` to rebuild a readable file."
        )


def _open(path: str | os.PathLike[str]) -> tuple[IO[bytes], McapReader]:
    check_finished(path)
    f = open(path, "rb")  # noqa: SIM115 - the callers close it
    try:
        return f, make_reader(f)
    except (McapError, OSError, ValueError, struct.error) as exc:
        f.close()
        raise RecordingError(f"cannot read recording {path}: {exc}") from exc


def iter_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | str | None = None,
    *,
    log_time_order: bool = True,
) -> Iterator[RecordedMessage]:
    """Yield the messages of a finished recording, JSON-decoded.

    Parameters
    ----------
    path
        The MCAP file.
    topics
        Only these topics (all if None).
    log_time_order
        In log_time order (True) or in file order (False, faster).

    Yields
    ------
    RecordedMessage
        (topic, log_time_ns, publish_time_ns, sequence, data).

    Raises
    ------
    RecordingError
        If the file is not a finished MCAP file (then it says to run `hil recover`), or a
        message is not JSON.
    """
    if isinstance(topics, str):
        topics = [topics]
    f, reader = _open(path)
    with f:
        try:
            for _schema, channel, message in reader.iter_messages(
                topics=list(topics) if topics is not None else None,
                log_time_order=log_time_order,
            ):
                try:
                    data = json.loads(message.data)
                except ValueError as exc:
                    raise RecordingError(
                        f"{path}: message on {channel.topic} at log_time {message.log_time} "
                        f"is not JSON: {exc}"
                    ) from exc
                yield RecordedMessage(
                    channel.topic, message.log_time, message.publish_time, message.sequence, data
                )
        except (McapError, struct.error, EOFError) as exc:
            raise RecordingError(f"cannot read recording {path}: {exc}") from exc


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """The metadata records of a finished recording, by name (values are strings as stored;
    the recorder JSON-encodes values that were not strings)."""
    f, reader = _open(path)
    with f:
        try:
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except (McapError, struct.error, EOFError) as exc:
            raise RecordingError(f"cannot read recording {path}: {exc}") from exc


def recording_info(path: str | os.PathLike[str]) -> RecordingInfo:
    """Message counts per topic, time range and metadata names, from the file's summary."""
    f, reader = _open(path)
    with f:
        try:
            header = reader.get_header()
            summary = reader.get_summary()
        except (McapError, struct.error, EOFError) as exc:
            raise RecordingError(f"cannot read recording {path}: {exc}") from exc
    if summary is None or summary.statistics is None:
        raise RecordingError(f"{path} has no summary statistics; run `hil recover` on it")
    stats = summary.statistics
    counts = {
        ch.topic: stats.channel_message_counts.get(ch.id, 0) for ch in summary.channels.values()
    }
    return RecordingInfo(
        message_counts=counts,
        start_ns=stats.message_start_time,
        end_ns=stats.message_end_time,
        metadata=[m.name for m in summary.metadata_indexes],
        library=header.library,
    )


@dataclass(frozen=True)
class TopicTable:
    """All messages of one topic as columns, in log_time order.

    Attributes
    ----------
    topic
        The topic name.
    log_time_ns, publish_time_ns
        int64 arrays: when the recorder got each message, and the sender's stamp.
    sequence
        int64 array of the MCAP sequence (the sender's counter modulo 2**32; the full value
        is the `seq` column).
    columns
        One array per message field: float64 for numbers (null becomes NaN), int64 for
        integers, bool, or object (strings, nested values, mixed).
    """

    topic: str
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    sequence: np.ndarray
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def __getitem__(self, field_name: str) -> np.ndarray:
        try:
            return self.columns[field_name]
        except KeyError:
            raise KeyError(
                f"{self.topic} has no field {field_name!r}; fields: {sorted(self.columns)}"
            ) from None


def _column(values: Sequence[Any]) -> np.ndarray:
    kinds = set(map(type, values))
    if kinds <= {bool}:
        return np.array(values, dtype=bool)
    if kinds <= {int}:
        try:
            return np.array(values, dtype=np.int64)
        except OverflowError:
            pass
    elif kinds <= {int, float}:
        return np.array(values, dtype=np.float64)
    elif kinds <= {int, float, type(None)}:
        return np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def _columns(decoded: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Messages (dicts) to one array per field."""
    fields: dict[str, None] = {}
    for message in decoded[:1] + decoded[-1:]:
        fields.update(dict.fromkeys(message))
    names = list(fields)
    if not names:
        return {}
    columns = {}
    for name in names:
        # One field at a time (a C-speed map when every message has it): transposing all
        # rows at once, zip(*rows), is twice as slow on a million messages.
        try:
            values = list(map(operator.itemgetter(name), decoded))
        except KeyError:
            values = [m.get(name) for m in decoded]
        columns[name] = _column(values)
    return columns


def _chunk_records(f: IO[bytes], offset: int) -> bytes:
    from hil.recording.recover import decompress_chunk

    f.seek(offset + 9)  # past the chunk record's opcode and length
    return decompress_chunk(Chunk.read(ReadDataStream(f)))


def read_tables(
    path: str | os.PathLike[str], topics: Iterable[str] | str | None = None
) -> dict[str, TopicTable]:
    """Read whole topics into columns (numpy arrays), fast: for analysis of long sessions.

    The summary (channels, chunk index) comes from the official reader; the chunks' message
    records are walked directly and each topic's JSON is decoded in one call, several times
    faster than `iter_messages`.

    Parameters
    ----------
    path
        A finished recording.
    topics
        Only these topics (all if None). A topic with no messages gives an empty table.

    Returns
    -------
    dict[str, TopicTable]
        By topic.

    Raises
    ------
    RecordingError
        If the file is not a finished MCAP file (run `hil recover`), or is damaged.
    """
    if isinstance(topics, str):
        topics = [topics]
    wanted_topics = None if topics is None else set(topics)
    f, reader = _open(path)
    with f:
        try:
            summary = reader.get_summary()
            if summary is None:
                raise RecordingError(f"{path} has no summary; run `hil recover` on it")
            wanted = {
                cid: ch.topic
                for cid, ch in summary.channels.items()
                if wanted_topics is None or ch.topic in wanted_topics
            }
            rows: dict[int, tuple[list[tuple[int, int, int]], list[bytes]]] = {
                cid: ([], []) for cid in wanted
            }
            # opcode, record length, channel id, sequence, log time, publish time
            message_header = struct.Struct("<BQHIQQ").unpack_from
            for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if index.message_index_offsets and not (
                    index.message_index_offsets.keys() & wanted.keys()
                ):
                    continue
                records = _chunk_records(f, index.chunk_start_offset)
                pos, end = 0, len(records)
                while pos < end:
                    if records[pos] != Opcode.MESSAGE:  # schema or channel: skip it
                        pos += 9 + int.from_bytes(records[pos + 1 : pos + 9], "little")
                        continue
                    _, length, cid, seq, log_time, publish_time = message_header(records, pos)
                    row = rows.get(cid)
                    if row is not None:
                        row[0].append((log_time, publish_time, seq))
                        row[1].append(records[pos + 31 : pos + 9 + length])
                    pos += 9 + length
        except (McapError, struct.error, EOFError, ValueError) as exc:
            raise RecordingError(f"cannot read recording {path}: {exc}") from exc

    tables: dict[str, TopicTable] = {}
    for cid, (stamps, datas) in rows.items():
        topic = wanted[cid]
        try:
            decoded = json.loads(b"[" + b",".join(datas) + b"]")
        except ValueError as exc:
            raise RecordingError(f"{path}: a message on {topic} is not JSON: {exc}") from exc
        times = np.array(stamps, dtype=np.int64).reshape(-1, 3)
        order = np.argsort(times[:, 0], kind="stable")
        columns = {name: col[order] for name, col in _columns(decoded).items()}
        tables[topic] = TopicTable(
            topic=topic,
            log_time_ns=times[order, 0],
            publish_time_ns=times[order, 1],
            sequence=times[order, 2],
            columns=_renamed(topic, columns),
        )
    return tables


def _renamed(topic: str, columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Files recorded before /plant/state took the wire's names (`valve_command`,
    `command_seq` with -1 for none) read as files recorded since (`valve_applied`,
    `applied_seq` with 0 for none)."""
    if topic == "/plant/state" and "valve_command" in columns and "valve_applied" not in columns:
        columns["valve_applied"] = columns.pop("valve_command")
        if "command_seq" in columns:
            columns["applied_seq"] = np.maximum(columns.pop("command_seq"), 0)
    return columns

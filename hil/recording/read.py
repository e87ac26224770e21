"""Reading recordings back with the official `mcap` reader.

A file whose writer was killed has no summary and no footer; the official reader's behaviour
on such files ranges from a clear error to garbage, so every function here checks the end of
the file first and raises `RecordingError` that says to run `hil recover`.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE, McapReader, make_reader
from mcap.writer import MCAP0_MAGIC

from hil.errors import RecordingError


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

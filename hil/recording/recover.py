"""Rebuild a valid, indexed MCAP file from one whose writer was killed or that was cut short.

The data section is walked record by record (the framing is opcode, u64 length, body). Every
complete record is used; a chunk that the end of the file cuts short is decompressed as far as
its bytes go (zstd and lz4 frames decode incrementally) and every complete message in it is
kept. Complete chunks whose CRC does not match are skipped and counted. The messages, schemas,
channels, metadata and attachments found go through the official `mcap` writer into a new file
with summary and footer, plus a "recovery" metadata record saying what happened.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.writer import MCAP0_MAGIC, Writer

from hil.core.errors import ConfigError, RecordingError
from hil.recording.recorder import COMPRESSIONS, encode_metadata
from hil.recording.topics import METADATA_RECOVERY

_OPCODES = {int(op) for op in Opcode}
_PARSE_ERRORS = (struct.error, McapError, UnicodeDecodeError, ValueError, EOFError, IndexError)


@dataclass
class RecoveryReport:
    """What `recover` kept and what it lost.

    Attributes
    ----------
    source, output
        The damaged file and the rebuilt one.
    bytes_in
        Size of the damaged file.
    bytes_used
        Where the last complete record ends (everything after it is lost).
    had_footer
        The source was a finished file (then nothing was lost).
    messages
        Messages kept, per topic.
    chunks
        Complete chunks read.
    partial_chunk_messages
        Messages salvaged from a chunk the end of the file cut short.
    damaged_chunks
        Complete chunks skipped because they did not decompress or their CRC did not match.
    damaged_records
        Other complete records that did not parse.
    orphan_messages
        Messages skipped because their channel record was lost.
    metadata
        Names of the metadata records kept.
    attachments
        Attachments kept.
    last_log_time_ns
        log_time of the newest message kept (0 if none).
    last_recorder_stats
        The newest `/recorder/stats` message kept (the recorder's counters), if any.
    """

    source: str
    output: str
    bytes_in: int = 0
    bytes_used: int = 0
    had_footer: bool = False
    messages: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    partial_chunk_messages: int = 0
    damaged_chunks: int = 0
    damaged_records: int = 0
    orphan_messages: int = 0
    metadata: list[str] = field(default_factory=list)
    attachments: int = 0
    last_log_time_ns: int = 0
    last_recorder_stats: dict[str, Any] | None = None

    @property
    def messages_kept(self) -> int:
        return sum(self.messages.values())

    @property
    def bytes_lost(self) -> int:
        return self.bytes_in - self.bytes_used

    @property
    def lost_anything(self) -> bool:
        return bool(
            self.bytes_lost
            or self.damaged_chunks
            or self.damaged_records
            or self.orphan_messages
            or not self.had_footer
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["messages_kept"] = self.messages_kept
        out["bytes_lost"] = self.bytes_lost
        return out

    def describe(self) -> str:
        """A few human-readable lines."""
        lines = [
            f"kept {self.messages_kept} messages on {len(self.messages)} topics "
            f"({self.chunks} chunks, {self.partial_chunk_messages} messages from a cut chunk), "
            f"{len(self.metadata)} metadata records, {self.attachments} attachments",
        ]
        for topic, n in sorted(self.messages.items()):
            lines.append(f"  {topic}: {n}")
        if self.had_footer:
            lines.append("the source was a finished file: nothing lost")
        else:
            lines.append(
                "the source had no footer (its writer was killed, or the file was cut short): "
                "what the writer had not flushed yet is not in it"
            )
            if self.bytes_lost:
                lines.append(
                    f"lost: the last {self.bytes_lost} of {self.bytes_in} bytes, which do not "
                    "form a complete record"
                )
        if self.last_recorder_stats:
            st = self.last_recorder_stats
            lines.append(
                f"at its last flush the recorder of node {st.get('node')!r} had written "
                f"{st.get('written')} and dropped {st.get('dropped')} messages"
            )
        if self.damaged_chunks or self.damaged_records or self.orphan_messages:
            lines.append(
                f"skipped: {self.damaged_chunks} damaged chunks, {self.damaged_records} damaged "
                f"records, {self.orphan_messages} messages without a channel"
            )
        return "\n".join(lines)


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def _decompress_prefix(compression: str, data: bytes) -> bytes:
    """Decompress as much of a cut-short chunk as its bytes allow."""
    try:
        if compression == "zstd":
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if compression == "lz4":
            return lz4.frame.LZ4FrameDecompressor().decompress(data)
    except (zstandard.ZstdError, RuntimeError, ValueError):
        return b""
    return data if compression == "" else b""


def _chunk_prefix(body: bytes) -> bytes:
    """The decompressed records of a chunk whose end is missing (b"" if too little is left)."""
    try:
        if len(body) < 32:
            return b""
        (n,) = struct.unpack_from("<I", body, 28)
        start = 32 + n + 8
        if len(body) <= start:
            return b""
        compression = body[32 : 32 + n].decode()
    except (struct.error, UnicodeDecodeError):
        return b""
    return _decompress_prefix(compression, body[start:])


def _chunk_records(records: bytes) -> Iterator[Schema | Channel | Message]:
    """The complete schema, channel and message records in (a prefix of) a chunk's data."""
    pos, end = 0, len(records)
    while pos + 9 <= end:
        opcode = records[pos]
        (length,) = struct.unpack_from("<Q", records, pos + 1)
        stop = pos + 9 + length
        if stop > end:
            return
        body = records[pos + 9 : stop]
        if opcode == Opcode.SCHEMA:
            yield Schema.read(_stream(body))
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(_stream(body))
        elif opcode == Opcode.MESSAGE:
            yield Message.read(_stream(body), length)
        pos = stop


def _complete_chunk(body: bytes) -> bytes:
    """Decompress a complete chunk and check its CRC; raise ValueError if damaged."""
    return decompress_chunk(Chunk.read(_stream(body)))


def decompress_chunk(chunk: Chunk) -> bytes:
    """The records of a chunk, decompressed and CRC-checked (ValueError if damaged)."""
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size
        )
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unknown chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return data


class _Rebuilder:
    """Feeds recovered records into a fresh writer, renumbering schemas and channels."""

    def __init__(self, writer: Writer, report: RecoveryReport):
        self.writer = writer
        self.report = report
        self.schemas: dict[int, Schema] = {}
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.topics: dict[int, str] = {}
        self.pending: dict[int, Channel] = {}

    def schema(self, schema: Schema) -> None:
        self.schemas.setdefault(schema.id, schema)

    def channel(self, channel: Channel) -> None:
        if channel.id in self.channel_ids:
            return
        if channel.schema_id == 0:
            new_schema = 0
        elif channel.schema_id in self.schema_ids:
            new_schema = self.schema_ids[channel.schema_id]
        elif channel.schema_id in self.schemas:
            s = self.schemas[channel.schema_id]
            new_schema = self.writer.register_schema(s.name, s.encoding, s.data)
            self.schema_ids[channel.schema_id] = new_schema
        else:
            self.report.damaged_records += 1  # a channel whose schema was lost
            return
        self.channel_ids[channel.id] = self.writer.register_channel(
            channel.topic, channel.message_encoding, new_schema, dict(channel.metadata)
        )
        self.topics[channel.id] = channel.topic

    def message(self, message: Message) -> bool:
        new_id = self.channel_ids.get(message.channel_id)
        if new_id is None:
            self.report.orphan_messages += 1
            return False
        self.writer.add_message(
            new_id, message.log_time, message.data, message.publish_time, message.sequence
        )
        topic = self.topics[message.channel_id]
        self.report.messages[topic] = self.report.messages.get(topic, 0) + 1
        if topic == "/recorder/stats":
            try:
                self.report.last_recorder_stats = json.loads(message.data)
            except ValueError:
                pass
        self.report.last_log_time_ns = max(self.report.last_log_time_ns, message.log_time)
        return True

    def chunk_contents(self, records: Iterator[Schema | Channel | Message]) -> int:
        kept = 0
        for record in records:
            if isinstance(record, Schema):
                self.schema(record)
            elif isinstance(record, Channel):
                self.channel(record)
            else:
                kept += self.message(record)
        return kept


def recover(
    source: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    compression: str = "zstd",
    overwrite: bool = False,
) -> RecoveryReport:
    """Rebuild `output`, a finished and indexed MCAP file, from what `source` holds.

    Parameters
    ----------
    source
        A recording, finished or not (writer killed, file cut short at any byte).
    output
        The file to write; must differ from `source`.
    compression
        Chunk compression of the output: "zstd", "lz4" or "none".
    overwrite
        Replace `output` if it exists.

    Returns
    -------
    RecoveryReport

    Raises
    ------
    RecordingError
        If `source` cannot be read or is not an MCAP file (its magic is missing), or
        `output` exists and `overwrite` is False.
    ConfigError
        If `compression` is unknown or `output` is `source`.
    """
    src, dst = Path(source), Path(output)
    if compression not in COMPRESSIONS:
        raise ConfigError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
    try:
        data = src.read_bytes()
    except OSError as exc:
        raise RecordingError(f"cannot read {src}: {exc}") from exc
    if dst.exists():
        if dst.resolve() == src.resolve():
            raise ConfigError(f"output {dst} is the source file; choose another name")
        if not overwrite:
            raise RecordingError(f"{dst} exists; choose another name, or overwrite it (--force)")
    if data[: len(MCAP0_MAGIC)] != MCAP0_MAGIC:
        raise RecordingError(
            f"{src} is not an MCAP file (its first bytes are not the MCAP magic); "
            "nothing to recover"
        )
    report = RecoveryReport(source=str(src), output=str(dst), bytes_in=len(data))

    tmp = dst.with_name(dst.name + ".partial")
    try:
        with open(tmp, "wb") as out:
            writer = Writer(out, compression=COMPRESSIONS[compression])
            _scan(data, writer, report)
            writer.add_metadata(METADATA_RECOVERY, encode_metadata(_recovery_metadata(report)))
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        tmp.replace(dst)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordingError(f"cannot write {dst}: {exc}") from exc
    return report


def _recovery_metadata(report: RecoveryReport) -> dict[str, Any]:
    d = report.to_dict()
    d.pop("output")
    d["source"] = Path(report.source).name
    return d


def _scan(data: bytes, writer: Writer, report: RecoveryReport) -> Header | None:
    """Walk the records of `data`, feeding what is usable to `writer` (started here)."""
    rebuild = _Rebuilder(writer, report)
    header: Header | None = None
    pos, end = len(MCAP0_MAGIC), len(data)
    report.bytes_used = pos
    while pos + 9 <= end:
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if opcode not in _OPCODES:
            break  # not a record: garbage after the last good one
        stop = pos + 9 + length
        if header is None and opcode != Opcode.HEADER:
            break  # an MCAP file starts with its header; without it nothing is trustworthy
        if stop > end:
            if opcode == Opcode.CHUNK:
                records = _chunk_prefix(data[pos + 9 :])
                try:
                    report.partial_chunk_messages += rebuild.chunk_contents(_chunk_records(records))
                except _PARSE_ERRORS:
                    report.damaged_chunks += 1
            break
        body = data[pos + 9 : stop]
        if opcode == Opcode.HEADER:
            try:
                header = Header.read(_stream(body))
            except _PARSE_ERRORS:
                break
            writer.start(header.profile, f"{header.library} (recovered by hil recover)")
        else:
            _record(opcode, body, length, rebuild, report)
        pos = stop
        report.bytes_used = pos
        if opcode == Opcode.FOOTER:
            if data[pos : pos + len(MCAP0_MAGIC)] == MCAP0_MAGIC:
                report.had_footer = True
                report.bytes_used = pos + len(MCAP0_MAGIC)
            break
    if header is None:
        writer.start("", "hil recover (source header lost)")
    return header


def _record(opcode: int, body: bytes, length: int, rebuild: _Rebuilder, report: RecoveryReport):
    try:
        if opcode == Opcode.CHUNK:
            try:
                records = _complete_chunk(body)
            except (zstandard.ZstdError, RuntimeError, *_PARSE_ERRORS):
                report.damaged_chunks += 1
                return
            rebuild.chunk_contents(_chunk_records(records))
            report.chunks += 1
        elif opcode == Opcode.SCHEMA:
            rebuild.schema(Schema.read(_stream(body)))
        elif opcode == Opcode.CHANNEL:
            rebuild.channel(Channel.read(_stream(body)))
        elif opcode == Opcode.MESSAGE:
            rebuild.message(Message.read(_stream(body), length))
        elif opcode == Opcode.METADATA:
            meta = Metadata.read(_stream(body))
            if meta.name != METADATA_RECOVERY:  # a new one describes this recovery
                rebuild.writer.add_metadata(meta.name, dict(meta.metadata))
                report.metadata.append(meta.name)
        elif opcode == Opcode.ATTACHMENT:
            att = Attachment.read(_stream(body))
            rebuild.writer.add_attachment(
                att.create_time, att.log_time, att.name, att.media_type, att.data
            )
            report.attachments += 1
        # Indexes, statistics, data end, summary offsets: rebuilt by the writer.
    except _PARSE_ERRORS:
        report.damaged_records += 1


def report_json(report: RecoveryReport) -> str:
    """The report as JSON (for `hil recover --json`)."""
    return json.dumps(report.to_dict(), indent=2, sort_keys=True)

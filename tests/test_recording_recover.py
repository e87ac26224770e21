"""`hil recover` rebuilds a readable, indexed file from one cut short at any byte, keeping
exactly the complete messages (a prefix of the original), and reports what it lost."""

from __future__ import annotations

import argparse
import json
import random
import struct
from importlib.metadata import entry_points
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hil.commands import recover as recover_cli
from hil.core.clock import FakeClock
from hil.core.errors import ConfigError, RecordingError
from hil.recording import Recorder, iter_messages, read_metadata, recover
from hil.recording.read import check_finished, recording_info
from hil.recording.topics import TOPICS, example_message


def _record(path: Path, compression: str, batches: int = 6, per_batch: int = 120) -> None:
    """A file with several chunks (one per explicit flush) and metadata between them."""
    clock = FakeClock()
    topics = list(TOPICS)[:6]
    with Recorder(path, node="t", clock=clock, compression=compression, flush_interval_s=60) as rec:
        rec.add_metadata("session", {"batches": batches})
        seq = 0
        for b in range(batches):
            for _ in range(per_batch):
                clock.advance(500_000)
                topic = topics[seq % len(topics)]
                rec.write(
                    topic,
                    example_message(topic, seq, clock.wall_ns()),
                    publish_time_ns=clock.wall_ns(),
                    sequence=seq,
                )
                seq += 1
            if b == 2:
                rec.add_metadata("design", {"ki": 3.0})
            assert rec.flush()


def _messages(path: Path) -> list[tuple]:
    with open(path, "rb") as f:
        return [
            (ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, ch, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)
        ]


def _record_starts(data: bytes) -> list[int]:
    starts, pos = [], 8
    while pos + 9 <= len(data):
        starts.append(pos)
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
        if data[starts[-1]] == 0x02:  # footer
            break
    return starts


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_truncation_at_any_byte_recovers_a_prefix(tmp_path: Path, compression: str) -> None:
    src = tmp_path / "src.mcap"
    _record(src, compression)
    data = src.read_bytes()
    original = _messages(src)
    assert len(original) > 700

    rng = random.Random(1234)
    starts = _record_starts(data)
    offsets = {0, 1, 7, 8, 9, 20, len(data) - 1, len(data) - 8, len(data)}
    offsets |= {s + d for s in starts for d in (0, 17) if s + d <= len(data)}
    offsets |= {rng.randrange(len(data)) for _ in range(30)}
    cut, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    kept_by_offset = {}
    salvaged = 0
    for offset in sorted(offsets):
        cut.write_bytes(data[:offset])
        if offset < 8:
            with pytest.raises(RecordingError, match="not an MCAP file"):
                recover(cut, out, overwrite=True)
            continue
        report = recover(cut, out, overwrite=True)
        check_finished(out)
        got = _messages(out)
        assert got == original[: len(got)], f"not a prefix at offset {offset}"
        assert report.messages_kept == len(got)
        assert report.bytes_in == offset and 0 <= report.bytes_lost <= offset
        kept_by_offset[offset] = len(got)
        salvaged += report.partial_chunk_messages
    counts = [kept_by_offset[o] for o in sorted(kept_by_offset)]
    assert counts == sorted(counts)  # more bytes never recover fewer messages
    assert counts[-1] == len(original)
    if compression == "none":
        assert salvaged > 0  # messages from a chunk the cut went through


def test_recovered_file_is_indexed_and_keeps_metadata_and_the_report(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    _record(src, "zstd")
    data = src.read_bytes()
    starts = _record_starts(data)
    # Cut through the fourth chunk: three chunks and the first metadata records survive.
    chunks = [s for s in starts if data[s] == 0x06]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: chunks[3] + 100])
    report = recover(cut, tmp_path / "out.mcap")
    assert not report.had_footer and report.lost_anything
    # Each flush also wrote one /recorder/stats message.
    assert report.chunks == 3 and report.messages.pop("/recorder/stats") == 3
    assert sum(report.messages.values()) == 3 * 120
    assert set(report.metadata) == {"software", "session", "design"}
    info = recording_info(tmp_path / "out.mcap")
    assert sum(info.message_counts.values()) == 3 * 120 + 3
    assert set(TOPICS) <= set(info.message_counts)  # every channel, the empty ones too
    meta = read_metadata(tmp_path / "out.mcap")
    assert meta["session"] == {"batches": "6"}
    recovery = meta["recovery"]
    assert recovery["had_footer"] == "false" and recovery["messages_kept"] == str(3 * 120 + 3)
    assert "recovered by hil recover" in info.library

    again = recover(tmp_path / "out.mcap", tmp_path / "again.mcap")
    assert again.had_footer and not again.lost_anything
    assert again.messages_kept == 3 * 120 + 3
    assert "recovery" in read_metadata(tmp_path / "again.mcap")


def test_damaged_chunk_is_skipped_and_counted(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    _record(src, "zstd")
    data = bytearray(src.read_bytes())
    chunks = [s for s in _record_starts(bytes(data)) if data[s] == 0x06]
    data[chunks[2] + 200] ^= 0xFF  # inside the compressed records of the third chunk
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "out.mcap")
    assert report.damaged_chunks == 1
    # 6 batches of 120 + one /recorder/stats per flush, one more at close; one chunk lost.
    assert report.messages_kept == (6 * 120 + 7) - 121
    assert "1 damaged chunks" in report.describe()


def test_lost_first_chunk_leaves_orphans_counted(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    _record(src, "none")
    data = bytearray(src.read_bytes())
    first = next(s for s in _record_starts(bytes(data)) if data[s] == 0x06)
    data[first + 200] ^= 0xFF  # the chunk that holds the schemas and channels
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "out.mcap")
    assert report.damaged_chunks == 1
    assert report.orphan_messages == (6 * 120 + 7) - 121 and report.messages_kept == 0
    check_finished(tmp_path / "out.mcap")


def test_recover_refuses_to_overwrite_and_rejects_non_mcap(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    _record(src, "zstd", batches=1)
    (tmp_path / "exists.mcap").write_bytes(b"x")
    with pytest.raises(RecordingError, match="exists"):
        recover(src, tmp_path / "exists.mcap")
    with pytest.raises(ConfigError, match="source"):
        recover(src, src, overwrite=True)
    with pytest.raises(ConfigError, match="gzip"):
        recover(src, tmp_path / "o.mcap", compression="gzip")
    with pytest.raises(RecordingError, match="cannot read"):
        recover(tmp_path / "missing.mcap", tmp_path / "o.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover(tmp_path / "empty.mcap", tmp_path / "o.mcap")
    assert not (tmp_path / "o.mcap").exists()


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="hil")
    sub = parser.add_subparsers(dest="command", required=True)
    recover_cli.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_recover_reports_kept_and_lost(tmp_path: Path, capsys) -> None:
    src = tmp_path / "src.mcap"
    _record(src, "zstd")
    data = src.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "fixed.mcap"
    assert _cli(["recover", str(tmp_path / "cut.mcap"), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "kept" in text and "no footer" in text and "at its last flush" in text
    assert len(list(iter_messages(out))) > 0
    assert _cli(["recover", str(tmp_path / "cut.mcap"), "-o", str(out), "--force", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["messages_kept"] == len(list(iter_messages(out)))
    assert report["had_footer"] is False and report["bytes_lost"] > 0
    # Errors are clean: exit code 2 and a message, no traceback.
    assert recover_cli.main([str(tmp_path / "cut.mcap"), "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_recover_is_registered_as_a_hil_command() -> None:
    eps = {ep.name: ep.value for ep in entry_points(group="hil.commands")}
    assert eps.get("recover") == "hil.commands.recover:register"


def test_random_corruption_never_crashes_recover(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    _record(src, "zstd", batches=4, per_batch=60)
    data = src.read_bytes()
    original = _messages(src)
    rng = random.Random(99)
    bad, out = tmp_path / "bad.mcap", tmp_path / "out.mcap"
    for _ in range(60):
        damaged = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            damaged[rng.randrange(8, len(damaged))] = rng.randrange(256)
        bad.write_bytes(bytes(damaged[: rng.randint(8, len(damaged))]))
        report = recover(bad, out, overwrite=True)
        got = _messages(out)  # always a readable, finished file
        assert report.messages_kept == len(got)
        if report.partial_chunk_messages == 0:
            # Complete chunks are CRC-checked: nothing invented (a cut chunk has no CRC).
            assert set(got) <= set(original)

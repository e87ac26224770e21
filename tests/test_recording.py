"""The recorder writes files the official mcap reader reads back exactly, never blocks, counts
what it drops (in the file too), and loses nothing after a normal stop."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from hil.core.clock import FakeClock
from hil.core.errors import ConfigError, RecordingError
from hil.recording import Recorder, iter_messages, read_metadata
from hil.recording.read import check_finished, recording_info
from hil.recording.recorder import encode_metadata
from hil.recording.topics import TOPICS, example_message, validate_message

TICK_NS = 500_000  # 2 kHz


def _official(path: Path) -> list[tuple[str, int, int, int, dict, str, str, str]]:
    """Everything read back by the official reader, without our helpers."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(
            log_time_order=False
        ):
            out.append(
                (
                    channel.topic,
                    message.log_time,
                    message.publish_time,
                    message.sequence,
                    json.loads(message.data),
                    channel.message_encoding,
                    schema.encoding,
                    schema.data.decode(),
                )
            )
    return out


def test_round_trip_of_every_topic(tmp_path: Path) -> None:
    clock = FakeClock()
    path = tmp_path / "all.mcap"
    sent = []
    # No periodic flush during the test: the only /recorder/stats is the one at close.
    with Recorder(path, node="plant", clock=clock, flush_interval_s=60) as rec:
        for seq in range(5):
            for topic in TOPICS:
                clock.advance(TICK_NS)
                msg = example_message(topic, seq, clock.wall_ns() - 1000)
                assert rec.write(topic, msg, publish_time_ns=msg["stamp_ns"], sequence=seq)
                sent.append((topic, clock.wall_ns(), msg["stamp_ns"], seq, msg))
    got = _official(path)
    # After the caller's messages comes the recorder's own /recorder/stats, written at close.
    assert [g[:5] for g in got[:-1]] == sent
    assert got[-1][0] == "/recorder/stats" and got[-1][4]["written"] == len(sent)
    for topic, _, _, _, data, encoding, schema_encoding, schema_text in got:
        assert encoding == "json" and schema_encoding == "jsonschema"
        assert json.loads(schema_text) == TOPICS[topic]
        validate_message(topic, data)
    assert [m.data for m in iter_messages(path, "/link/rtt")] == [
        s[4] for s in sent if s[0] == "/link/rtt"
    ]


def test_every_example_matches_its_schema_and_schemas_reject_bad_messages() -> None:
    for topic, schema in TOPICS.items():
        jsonschema.Draft202012Validator.check_schema(schema)
        msg = example_message(topic, 3)
        validate_message(topic, msg)
        for field in schema["required"]:
            broken = {k: v for k, v in msg.items() if k != field}
            with pytest.raises(jsonschema.ValidationError):
                validate_message(topic, broken)
    with pytest.raises(jsonschema.ValidationError):
        validate_message("/netem/delay", {**example_message("/netem/delay"), "direction": "up"})
    with pytest.raises(ConfigError, match="/nope"):
        validate_message("/nope", {})


def test_log_time_is_the_recorders_clock_and_sequence_wraps_modulo_2_32(tmp_path: Path) -> None:
    clock = FakeClock(start_ns=123)
    path = tmp_path / "wrap.mcap"
    seqs = [2**32 - 2, 2**32 - 1, 2**32, 2**32 + 1, 5 * 2**32 + 7]
    with Recorder(path, node="plant", clock=clock) as rec:
        for s in seqs:
            clock.advance(TICK_NS)
            msg = example_message("/plant/state", s, stamp_ns=42 + s)
            rec.write("/plant/state", msg, publish_time_ns=42 + s, sequence=s)
    got = list(iter_messages(path, ["/plant/state"]))
    assert [m.sequence for m in got] == [s % 2**32 for s in seqs]
    assert [m.data["seq"] for m in got] == seqs  # the full value stays in the message
    assert [m.publish_time_ns for m in got] == [42 + s for s in seqs]
    wall0 = FakeClock(start_ns=123).wall_ns()
    assert [m.log_time_ns for m in got] == [wall0 + TICK_NS * (i + 1) for i in range(len(seqs))]


def test_gap_free_at_2_khz_after_a_normal_stop(tmp_path: Path) -> None:
    clock = FakeClock()
    path = tmp_path / "2khz.mcap"
    n = 20_000
    topics = ("/plant/state", "/plant/timing", "/link/rtt", "/controller/command")
    start = {
        "/plant/state": 0,
        "/plant/timing": 0,
        "/link/rtt": 2**32 - 5_000,
        "/controller/command": 7,
    }
    # A queue that holds the whole burst: the test writes faster than 2 kHz of wall time.
    with Recorder(
        path, node="plant", clock=clock, queue_size=len(topics) * n + 10, flush_interval_s=0.05
    ) as rec:
        for i in range(n):
            clock.advance(TICK_NS)
            stamp = clock.wall_ns()
            for topic in topics:
                seq = start[topic] + i
                ok = rec.write(
                    topic, example_message(topic, seq, stamp), publish_time_ns=stamp, sequence=seq
                )
                assert ok
    assert rec.stats.total_dropped == 0
    seen: dict[str, list[int]] = {t: [] for t in topics}
    for m in iter_messages(path, topics, log_time_order=False):
        seen[m.topic].append(m.data["seq"])
    for topic in topics:
        assert seen[topic] == list(range(start[topic], start[topic] + n)), topic
    info = recording_info(path)
    assert all(info.message_counts[t] == n for t in topics)
    assert info.duration_s == pytest.approx((n - 1) * TICK_NS * 1e-9, abs=1e-3)
    stats = [m.data for m in iter_messages(path, "/recorder/stats")]
    assert len(stats) >= 2  # periodic (every 50 ms) and at close
    assert [s["seq"] for s in stats] == list(range(len(stats)))
    assert stats[-1]["written"] == len(topics) * n + len(stats) - 1
    assert stats[-1]["dropped"] == 0


def test_full_queue_drops_counts_and_records_the_count(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "drops.mcap"
    rec = Recorder(path, node="ctrl", clock=FakeClock(), queue_size=100)
    gate = threading.Event()
    drain = rec._drain

    def held(deadline):  # hold the writer thread so the queue fills deterministically
        gate.wait()
        drain(deadline)

    monkeypatch.setattr(rec, "_drain", held)
    rec.start()
    results = [
        rec.write("/link/rtt", example_message("/link/rtt", i), publish_time_ns=i, sequence=i)
        for i in range(250)
    ]
    assert results == [True] * 100 + [False] * 150
    assert rec.stats.dropped["/link/rtt"] == 150
    assert rec.stats.queued == 100
    gate.set()
    rec.close()
    assert rec.stats.written["/link/rtt"] == 100
    assert [m.data["seq"] for m in iter_messages(path, "/link/rtt")] == list(range(100))
    stats = [m.data for m in iter_messages(path, "/recorder/stats")]
    assert stats[-1]["dropped"] == 150
    assert stats[-1]["dropped_by_topic"] == {"/link/rtt": 150}
    events = [m.data for m in iter_messages(path, "/events")]
    assert sum(e["count"] for e in events if e["kind"] == "recorder_drop") == 150
    assert all(e["source"] == "recorder" for e in events)
    for e in events:
        validate_message("/events", e)
    for s in stats:
        validate_message("/recorder/stats", s)


def test_write_after_close_is_dropped_not_raised(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "c.mcap", node="n").start()
    rec.close()
    rec.close()  # idempotent
    assert rec.write("/events", example_message("/events"), publish_time_ns=1, sequence=1) is False
    assert rec.stats.dropped["/events"] == 1


def test_metadata_records_software_session_and_design(tmp_path: Path) -> None:
    path = tmp_path / "meta.mcap"
    with Recorder(path, node="controller") as rec:
        rec.add_metadata("session", {"name": "pulse", "kp": 1.5, "gains": {"ki": [1, 2]}})
        rec.add_metadata("design", {"ms": 1.4})
    meta = read_metadata(path)
    assert set(meta) == {"software", "session", "design"}
    assert meta["session"] == {"name": "pulse", "kp": "1.5", "gains": '{"ki": [1, 2]}'}
    assert json.loads(meta["design"]["ms"]) == 1.4
    sw = meta["software"]
    assert sw["node"] == "controller" and sw["version"] and sw["python"].startswith("3.")
    assert sw["host"] and sw["platform"]
    assert "software" in recording_info(path).metadata


def test_register_topic_for_extras(tmp_path: Path) -> None:
    path = tmp_path / "extra.mcap"
    schema = {"type": "object", "properties": {"x_m": {"type": "number"}}}
    with Recorder(path, node="n") as rec:
        rec.write("/events", example_message("/events"), publish_time_ns=1, sequence=0)
        rec.register_topic("/sim/extra", schema)
        rec.register_topic("/sim/extra", schema)  # the same again is fine
        with pytest.raises(ConfigError, match="another schema"):
            rec.register_topic("/sim/extra", {"type": "object"})
        assert rec.write("/sim/extra", {"x_m": 0.5}, publish_time_ns=2, sequence=0)
    got = [(m.topic, m.data) for m in iter_messages(path, "/sim/extra")]
    assert got == [("/sim/extra", {"x_m": 0.5})]
    assert recording_info(path).message_counts["/sim/extra"] == 1


@pytest.mark.parametrize(
    ("name", "schema", "match"),
    [
        ("nope", {"type": "object"}, "starting with '/'"),
        ("/x", {"type": "objekt"}, "not a valid JSON Schema"),
        ("/x", {"type": "array"}, "must describe an object"),
        ("/x", "string", "JSON Schema object"),
    ],
)
def test_bad_topic_registration_is_a_config_error(tmp_path, name, schema, match) -> None:
    rec = Recorder(tmp_path / "x.mcap", node="n")
    with pytest.raises(ConfigError, match=match):
        rec.register_topic(name, schema)


def test_unknown_topic_and_misuse_are_clear_errors(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "x.mcap", node="n")
    with pytest.raises(RecordingError, match="not started"):
        rec.write("/events", {}, publish_time_ns=0, sequence=0)
    with rec:
        with pytest.raises(ConfigError, match="/typo"):
            rec.write("/typo", {}, publish_time_ns=0, sequence=0)
        with pytest.raises(ConfigError, match="cannot be encoded"):
            rec.add_metadata("session", {"f": object()})
        with pytest.raises(RecordingError, match="already started"):
            rec.start()
    with pytest.raises(RecordingError, match="closed"):
        rec.add_metadata("late", {})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"node": ""}, "node"),
        ({"node": "n", "queue_size": 0}, "queue_size"),
        ({"node": "n", "flush_interval_s": 0}, "flush_interval_s"),
        ({"node": "n", "compression": "gzip"}, "gzip"),
    ],
)
def test_bad_parameters_are_config_errors(tmp_path, kwargs, match) -> None:
    with pytest.raises(ConfigError, match=match):
        Recorder(tmp_path / "x.mcap", **kwargs)


def test_unwritable_path_is_a_recording_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(RecordingError, match="cannot create"):
        Recorder(tmp_path / "file" / "x.mcap", node="n").start()


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compressions_and_bad_messages_are_counted_not_fatal(tmp_path, compression) -> None:
    import numpy as np

    path = tmp_path / f"{compression}.mcap"
    with Recorder(path, node="n", compression=compression, flush_interval_s=60) as rec:
        ok = example_message("/link/rtt", 1)
        rec.write("/link/rtt", {**ok, "rtt_s": float("nan")}, publish_time_ns=1, sequence=1)
        rec.write(
            "/link/rtt",
            {**ok, "rtt_s": np.float32(0.5), "seq": np.int64(2)},
            publish_time_ns=2,
            sequence=np.int64(2),
        )
        rec.write("/link/rtt", {**ok, "rtt_s": object()}, publish_time_ns=3, sequence=3)
        rec.write("/link/rtt", ok, publish_time_ns=-1, sequence=4)
        rec.write("/link/rtt", ok, publish_time_ns=5, sequence=5.5)
        rec.write("/link/rtt", ok, publish_time_ns=6, sequence=6)
    got = [(m.sequence, m.data["rtt_s"]) for m in iter_messages(path, "/link/rtt")]
    assert got == [(1, None), (2, 0.5), (6, ok["rtt_s"])]
    assert rec.stats.failed["/link/rtt"] == 3
    with open(path, "rb") as f:
        assert len(list(make_reader(f).iter_messages())) == 4  # + /recorder/stats


def test_unfinished_file_says_to_run_hil_recover(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    with Recorder(path, node="n") as rec:
        rec.write("/events", example_message("/events"), publish_time_ns=1, sequence=0)
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(RecordingError, match="hil recover"):
        list(iter_messages(path))
    with pytest.raises(RecordingError, match="hil recover"):
        read_metadata(path)
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        check_finished(tmp_path / "junk.mcap")
    with pytest.raises(RecordingError, match="cannot read"):
        check_finished(tmp_path / "missing.mcap")


def test_encode_metadata_keeps_strings_and_encodes_the_rest() -> None:
    assert encode_metadata({"a": "x", "b": 2, "c": [1.5, None], "d": True}) == {
        "a": "x",
        "b": "2",
        "c": "[1.5, null]",
        "d": "true",
    }
    with pytest.raises(ConfigError, match="key"):
        encode_metadata({1: "x"})


def test_flush_makes_data_readable_before_close(tmp_path: Path) -> None:
    from hil.recording import recover

    path = tmp_path / "live.mcap"
    with Recorder(path, node="n", flush_interval_s=60) as rec:
        for i in range(50):
            rec.write("/link/rtt", example_message("/link/rtt", i), publish_time_ns=i, sequence=i)
        assert rec.flush()
        report = recover(path, tmp_path / "snapshot.mcap")
        assert report.messages["/link/rtt"] == 50
    assert not rec.flush()  # closed


def test_read_tables_matches_iter_messages(tmp_path: Path) -> None:
    import numpy as np

    from hil.recording.read import read_tables

    clock = FakeClock()
    path = tmp_path / "tables.mcap"
    with Recorder(path, node="n", clock=clock, flush_interval_s=60) as rec:
        for i in range(600):
            clock.advance(TICK_NS)
            for topic in ("/plant/state", "/netem/delay", "/events"):
                msg = example_message(topic, i, clock.wall_ns())
                if topic == "/plant/state" and i == 7:
                    msg["position_m"] = float("nan")  # recorded as null, read as NaN
                rec.write(topic, msg, publish_time_ns=msg["stamp_ns"], sequence=i)
            if i % 200 == 0:
                assert rec.flush()  # several chunks
    tables = read_tables(path)
    assert set(tables) == set(TOPICS)
    assert len(tables["/link/rtt"]) == 0
    for topic in ("/plant/state", "/netem/delay", "/events", "/recorder/stats"):
        msgs = list(iter_messages(path, topic))
        table = tables[topic]
        assert len(table) == len(msgs)
        assert table.log_time_ns.tolist() == [m.log_time_ns for m in msgs]
        assert table.publish_time_ns.tolist() == [m.publish_time_ns for m in msgs]
        assert table.sequence.tolist() == [m.sequence for m in msgs]
        for name, column in table.columns.items():
            expected = [m.data[name] for m in msgs]
            if column.dtype == np.float64:
                expected = [np.nan if v is None else v for v in expected]
                np.testing.assert_array_equal(column, np.array(expected, dtype=float))
            else:
                assert column.tolist() == expected, (topic, name)
    state = tables["/plant/state"]
    assert np.isnan(state["position_m"][7]) and state["seq"].dtype == np.int64
    assert tables["/netem/delay"]["dropped"].dtype == bool
    assert tables["/netem/delay"]["direction"][:2].tolist() == ["uplink", "downlink"]
    only = read_tables(path, "/events")
    assert list(only) == ["/events"]
    with pytest.raises(KeyError, match="fields"):
        state["nope"]


def test_writer_failure_is_reported_at_close(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "fail.mcap", node="n", flush_interval_s=0.01).start()

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    rec._sink._writer.add_message = broken  # what a full disk looks like to the writer thread
    rec.write("/events", example_message("/events"), publish_time_ns=1, sequence=0)
    assert rec.flush(timeout_s=30) is False  # returns as soon as the writer thread is gone
    with pytest.raises(RecordingError, match="No space left"):
        rec.close()
    assert rec.write("/events", example_message("/events"), publish_time_ns=2, sequence=1) is False

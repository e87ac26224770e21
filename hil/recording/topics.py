"""The recorded topics and their JSON Schemas.

Every channel in a recording carries `json` messages described by a `jsonschema` schema, so
Foxglove and PlotJuggler plot the files with no plugin. Units are SI and named in the field
(`_m`, `_m_s`, `_pa`, `_s`, `_ns`). Every message has `seq` (the sender's counter, the full
value; the MCAP `sequence` field is this modulo 2**32) and `stamp_ns` (the sender's wall clock,
ns since the Unix epoch; the same value is the MCAP `publish_time`).

Every message is declared once in `hil.recording.messages`; docs/recording.md's tables are
generated from the same declarations.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from typing import Any

import jsonschema

from hil.core.errors import ConfigError
from hil.recording.messages import MESSAGES, SCHEMA_DIALECT  # noqa: F401 - re-exported

#: The fixed topic set: every recorder registers these channels. The schemas derive from the
#: message declarations of `hil.recording.messages`.
TOPICS: dict[str, dict[str, Any]] = {topic: m.schema for topic, m in MESSAGES.items()}

#: Names of the metadata records (values are strings; nested values are JSON-encoded).
METADATA_SESSION = "session"
METADATA_DESIGN = "design"
METADATA_SOFTWARE = "software"
METADATA_RECOVERY = "recovery"

_VALIDATORS: dict[str, jsonschema.Draft202012Validator] = {}


def check_topic(name: str, schema: Mapping[str, Any]) -> dict[str, Any]:
    """Check a topic name and its JSON Schema; return a private copy of the schema.

    Raises
    ------
    ConfigError
        If the name does not start with '/', or the schema is not a valid JSON Schema object.
    """
    if not isinstance(name, str) or not name.startswith("/") or len(name) < 2:
        raise ConfigError(f"topic name must be a string starting with '/', got {name!r}")
    if not isinstance(schema, Mapping):
        raise ConfigError(f"schema for {name} must be a JSON Schema object, got {schema!r}")
    schema = copy.deepcopy(dict(schema))
    try:
        json.dumps(schema)
        jsonschema.Draft202012Validator.check_schema(schema)
    except (TypeError, ValueError, jsonschema.SchemaError) as exc:
        raise ConfigError(f"schema for {name} is not a valid JSON Schema: {exc}") from exc
    if schema.get("type") != "object":
        raise ConfigError(f"schema for {name} must describe an object (type: object)")
    return schema


def schema_name(name: str, schema: Mapping[str, Any]) -> str:
    """The MCAP schema name: the schema's title, or one made from the topic."""
    title = schema.get("title")
    if isinstance(title, str) and title:
        return title
    return "hil" + name.replace("/", ".")


def validate_message(
    topic: str, message: Mapping[str, Any], schema: Mapping[str, Any] | None = None
) -> None:
    """Validate one message against its topic's schema (for tests; slow).

    Raises
    ------
    ConfigError
        If the topic is unknown (and no schema is given).
    jsonschema.ValidationError
        If the message does not match.
    """
    if schema is not None:
        jsonschema.Draft202012Validator(schema).validate(message)
        return
    validator = _VALIDATORS.get(topic)
    if validator is None:
        if topic not in TOPICS:
            raise ConfigError(f"unknown topic {topic!r}; known: {sorted(TOPICS)}")
        validator = _VALIDATORS[topic] = jsonschema.Draft202012Validator(TOPICS[topic])
    validator.validate(message)


def example_message(topic: str, seq: int = 0, stamp_ns: int = 1_700_000_000_000_000_000) -> dict:
    """A plausible message of a fixed topic (for tests, docs and the benchmark).

    Raises
    ------
    ConfigError
        If the topic is not one of `TOPICS`.
    """
    common = {"seq": seq, "stamp_ns": stamp_ns}
    x = 0.01 * math.sin(seq * 1e-3)
    examples: dict[str, dict[str, Any]] = {
        "/plant/state": {
            "position_m": x,
            "velocity_m_s": 1e-5 * math.cos(seq * 1e-3),
            "load_pressure_pa": 1.5e6,
            "spool": 0.02,
            "valve_applied": 0.05,
            "status": 0,
            "applied_seq": seq // 20,
        },
        "/plant/timing": {
            "lateness_ns": 12_000,
            "compute_ns": 40_000,
            "receive_ns": 5_000,
            "driver_ns": 10_000,
            "send_ns": 8_000,
            "record_ns": 2_000,
            "skipped": 0,
            "overrun": False,
            "overruns_total": 0,
        },
        "/controller/command": {
            "echo_seq": seq * 20,
            "echo_stamp_ns": stamp_ns - 3_000_000,
            "echo_arrival_ns": stamp_ns - 100_000,
            "u": 0.05,
            "v": 0.03,
            "p_term": 0.02,
            "i_term": 0.01,
            "d_term": 0.0,
            "reference_m": 0.01,
            "measured_m": x,
            "saturated": False,
        },
        "/controller/reference": {"reference_m": 0.01, "filtered_reference_m": 0.008},
        "/link/rtt": {"rtt_s": 0.0042, "command_seq": seq},
        "/netem/delay": {
            "direction": "uplink" if seq % 2 == 0 else "downlink",
            "frame_seq": seq,
            "arrival_ns": stamp_ns - 2_000_000,
            "release_ns": stamp_ns,
            "delay_s": 0.002,
            "dropped": False,
            "reason": "",
            "scheduled_ns": stamp_ns,
            "drawn_s": 0.002,
            "anchor_ns": stamp_ns - 2_000_000,
        },
        "/events": {
            "source": "plant",
            "kind": "watchdog_trip",
            "detail": "no command for 0.1 s",
            "count": 1,
        },
        "/recorder/stats": {"node": "plant", "written": seq * 10, "dropped": 0,
                            "dropped_by_topic": {}, "failed": 0, "queued": 0},
    }
    if topic not in examples:
        raise ConfigError(f"no example for topic {topic!r}; known: {sorted(examples)}")
    return {**common, **examples[topic]}

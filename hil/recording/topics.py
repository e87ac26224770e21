"""The recorded topics and their JSON Schemas.

Every channel in a recording carries `json` messages described by a `jsonschema` schema, so
Foxglove and PlotJuggler plot the files with no plugin. Units are SI and named in the field
(`_m`, `_m_s`, `_pa`, `_s`, `_ns`). Every message has `seq` (the sender's counter, the full
value; the MCAP `sequence` field is this modulo 2**32) and `stamp_ns` (the sender's wall clock,
ns since the Unix epoch; the same value is the MCAP `publish_time`).

`docs/recording.md` describes every field.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from typing import Any

import jsonschema

from hil.errors import ConfigError

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

_INT = {"type": "integer"}
_NUM = {"type": "number"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}
_SEQ = {"type": "integer", "minimum": 0, "description": "sender's counter (full value)"}
_STAMP = {"type": "integer", "description": "sender's wall clock, ns since the Unix epoch"}


def _schema(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    # Every field is required: a recording is a contract, and a missing field is a bug that the
    # schema test catches. Extra fields are allowed so a node can add diagnostics.
    return {
        "$schema": SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


def _doc(base: dict[str, Any], description: str) -> dict[str, Any]:
    return {**base, "description": description}


PLANT_STATE = _schema(
    "hil.PlantState",
    "The plant's measured state, published every tick (2 kHz).",
    {
        "seq": _SEQ,
        "stamp_ns": _STAMP,
        "position_m": _doc(_NUM, "measured piston position (m)"),
        "velocity_m_s": _doc(_NUM, "piston velocity (m/s)"),
        "load_pressure_pa": _doc(_NUM, "load pressure p_A - p_B (Pa)"),
        "spool": _doc(_NUM, "normalised spool position (-1..1)"),
        "valve_command": _doc(_NUM, "valve command u applied this tick"),
        "status": _doc({"type": "integer", "minimum": 0}, "status bit flags"),
        "command_seq": _doc(
            {"type": "integer", "minimum": -1}, "seq of the command being applied, -1 if none"
        ),
    },
)

PLANT_TIMING = _schema(
    "hil.PlantTiming",
    "Timing of the plant's real-time tick.",
    {
        "seq": _doc(_SEQ, "tick number"),
        "stamp_ns": _STAMP,
        "lateness_ns": _doc(_INT, "wake-up time minus deadline (ns)"),
        "compute_ns": _doc(_INT, "time spent computing the tick (ns)"),
        "overrun": _doc(_BOOL, "the tick missed its deadline"),
        "overruns_total": _doc({"type": "integer", "minimum": 0}, "overruns so far"),
    },
)

CONTROLLER_COMMAND = _schema(
    "hil.ControllerCommand",
    "A valve command sent by the remote controller, with the terms of its law.",
    {
        "seq": _SEQ,
        "stamp_ns": _STAMP,
        "echo_seq": _doc(_INT, "seq of the plant sample this command answers"),
        "echo_stamp_ns": _doc(_INT, "stamp_ns of that sample"),
        "u": _doc(_NUM, "valve command sent, after the inverse dead-zone"),
        "v": _doc(_NUM, "law output before the inverse dead-zone"),
        "p_term": _NUM,
        "i_term": _NUM,
        "d_term": _NUM,
        "reference_m": _doc(_NUM, "reference position (m)"),
        "measured_m": _doc(_NUM, "measured position the law used (m)"),
        "saturated": _doc(_BOOL, "the command hit its limit"),
    },
)

CONTROLLER_REFERENCE = _schema(
    "hil.ControllerReference",
    "The controller's reference, raw and after the set-point filter F_sp.",
    {
        "seq": _SEQ,
        "stamp_ns": _STAMP,
        "reference_m": _doc(_NUM, "reference position (m)"),
        "filtered_reference_m": _doc(_NUM, "reference after the set-point filter (m)"),
    },
)

LINK_RTT = _schema(
    "hil.LinkRtt",
    "A round-trip time measured by the plant from an echoed sample.",
    {
        "seq": _doc(_SEQ, "seq of the echoed plant sample"),
        "stamp_ns": _doc(_STAMP, "when the plant measured the RTT"),
        "rtt_s": _doc(_NUM, "round-trip time (s)"),
        "command_seq": _doc(_INT, "seq of the command that carried the echo"),
    },
)

NETEM_DELAY = _schema(
    "hil.NetemDelay",
    "What the latency shim did with one frame.",
    {
        "seq": _SEQ,
        "stamp_ns": _STAMP,
        "direction": {"type": "string", "enum": ["uplink", "downlink"]},
        "frame_seq": _doc(_INT, "seq carried by the frame"),
        "arrival_ns": _doc(_INT, "when the shim received the frame (wall ns)"),
        "release_ns": _doc(_INT, "when the shim forwarded it (wall ns)"),
        "delay_s": _doc(_NUM, "injected one-way delay (s)"),
        "dropped": _doc(_BOOL, "the frame was dropped, not forwarded"),
    },
)

EVENTS = _schema(
    "hil.Event",
    "Something that happened once: a watchdog trip, a rejected frame, a dropped recording.",
    {
        "seq": _doc(_SEQ, "the source's event counter"),
        "stamp_ns": _STAMP,
        "source": _doc(_STR, "who reports it (node name, or 'recorder')"),
        "kind": _doc(
            _STR,
            "watchdog_trip, watchdog_clear, frame_rejected, overrun, config_change, "
            "recorder_drop, ...",
        ),
        "detail": _STR,
        "count": _doc({"type": "integer", "minimum": 0}, "how many times (or items)"),
    },
)

RECORDER_STATS = _schema(
    "hil.RecorderStats",
    "The recorder's own counters, written periodically and at close.",
    {
        "seq": _SEQ,
        "stamp_ns": _STAMP,
        "node": _STR,
        "written": _doc({"type": "integer", "minimum": 0}, "messages written so far"),
        "dropped": _doc({"type": "integer", "minimum": 0}, "messages dropped (queue full)"),
    },
)

#: The fixed topic set: every recorder registers these channels.
TOPICS: dict[str, dict[str, Any]] = {
    "/plant/state": PLANT_STATE,
    "/plant/timing": PLANT_TIMING,
    "/controller/command": CONTROLLER_COMMAND,
    "/controller/reference": CONTROLLER_REFERENCE,
    "/link/rtt": LINK_RTT,
    "/netem/delay": NETEM_DELAY,
    "/events": EVENTS,
    "/recorder/stats": RECORDER_STATS,
}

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
            "valve_command": 0.05,
            "status": 0,
            "command_seq": seq // 20 - 1,
        },
        "/plant/timing": {
            "lateness_ns": 12_000,
            "compute_ns": 40_000,
            "overrun": False,
            "overruns_total": 0,
        },
        "/controller/command": {
            "echo_seq": seq * 20,
            "echo_stamp_ns": stamp_ns - 3_000_000,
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
        },
        "/events": {
            "source": "plant",
            "kind": "watchdog_trip",
            "detail": "no command for 0.1 s",
            "count": 1,
        },
        "/recorder/stats": {"node": "plant", "written": seq * 10, "dropped": 0},
    }
    if topic not in examples:
        raise ConfigError(f"no example for topic {topic!r}; known: {sorted(examples)}")
    return {**common, **examples[topic]}

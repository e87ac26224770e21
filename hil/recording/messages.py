"""Every recorded message, declared once.

A `Message` lists its typed `Field`s. Everything else derives from that declaration, so the
writers (the nodes through the shared-memory ring, `hil sim --record`, the in-process
`Recorder`), the schemas in every file and docs/recording.md cannot drift apart:

- `Message.schema`: the JSON Schema each file carries (a field that may be absent is
  ``["number", "null"]``, because that is what gets written);
- `Message.slot`: the fixed-size binary slot of the ring (`hil.recording.ring`): the log time,
  then the fields in order, little-endian, packed (`struct` format and the matching numpy
  dtype);
- `Message.as_dict` / `Message.dicts`: the JSON message from a tuple of values or from an array
  of slots (NaN of a nullable field becomes null, a string slot is decoded, an enum index
  becomes its name);
- `Message.doc_table`: the table in docs/recording.md (a test compares them).

Every message starts with `seq` (the sender's counter) and `stamp_ns` (the sender's wall
clock, ns since the Unix epoch): they are the MCAP `sequence` and `publish_time`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np

from hil.core.errors import ConfigError

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

Kind = Literal["uint", "int", "float", "bool", "str", "enum", "object"]
# struct code per kind; "str" is a fixed byte string (its size), "enum" an index byte.
_CODE = {"uint": "Q", "int": "q", "float": "d", "bool": "?", "enum": "B"}
_JSON_TYPE = {"uint": "integer", "int": "integer", "float": "number", "bool": "boolean",
              "str": "string", "enum": "string", "object": "object"}


@dataclass(frozen=True)
class Field:
    """One field of a recorded message.

    Attributes
    ----------
    name : str
        The JSON key; SI units in the name (`_m`, `_m_s`, `_pa`, `_s`, `_ns`).
    kind : {"uint", "int", "float", "bool", "str", "enum", "object"}
        ``object`` (a JSON object) exists only in messages the recorder writes itself; such a
        message has no ring slot.
    description : str
        What it means (the schema's and the docs' text).
    unit : str
        For the docs table ("m", "ns", "1", "bits", ...).
    nullable : bool
        A float that may be absent (NaN in the slot, null in the file).
    size : int
        Bytes a ``str`` takes in the slot (longer text is cut, and ends with "…").
    enum : tuple of str
        The names of an ``enum`` field.
    minimum : int, optional
        Lower bound of an integer in the schema.
    """

    name: str
    kind: Kind
    description: str
    unit: str = ""
    nullable: bool = False
    size: int = 0
    enum: tuple[str, ...] = ()
    minimum: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in _JSON_TYPE:
            raise ConfigError(f"field {self.name}: unknown kind {self.kind!r}")
        if self.nullable and self.kind != "float":
            raise ConfigError(f"field {self.name}: only a float can be nullable")
        if (self.kind == "str") != (self.size > 0):
            raise ConfigError(f"field {self.name}: a str needs a size, nothing else has one")
        if (self.kind == "enum") != bool(self.enum):
            raise ConfigError(f"field {self.name}: an enum needs names, nothing else has any")

    @property
    def code(self) -> str:
        return f"{self.size}s" if self.kind == "str" else _CODE[self.kind]

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": ["number", "null"] if self.nullable
                               else _JSON_TYPE[self.kind]}
        if self.enum:
            out["enum"] = list(self.enum)
        if self.minimum is not None:
            out["minimum"] = self.minimum
        out["description"] = self.description + (f" ({self.unit})" if self.unit
                                                 and self.unit not in ("1", "-") else "")
        return out


def _seq(description: str = "sender's counter (full value)") -> Field:
    return Field("seq", "uint", description, "-")


def _stamp(description: str = "sender's wall clock, ns since the Unix epoch") -> Field:
    return Field("stamp_ns", "int", description, "ns")


@dataclass(frozen=True)
class Message:
    """A recorded message type: its topic, who writes it, its fields in order."""

    topic: str
    title: str
    description: str
    writer: str  # who writes it and how often, for the docs heading
    fields: tuple[Field, ...]
    notes: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        names = [f.name for f in self.fields]
        if names[:2] != ["seq", "stamp_ns"]:
            raise ConfigError(f"{self.topic}: a message starts with seq and stamp_ns")
        if len(set(names)) != len(names):
            raise ConfigError(f"{self.topic}: duplicate field names")

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    @cached_property
    def schema(self) -> dict[str, Any]:
        """The JSON Schema: every field required, extra fields allowed (diagnostics)."""
        return {"$schema": SCHEMA_DIALECT, "title": self.title,
                "description": self.description, "type": "object",
                "properties": {f.name: f.schema() for f in self.fields},
                "required": list(self.names)}

    @property
    def has_slot(self) -> bool:
        return all(f.kind != "object" for f in self.fields)

    @cached_property
    def slot(self) -> struct.Struct:
        """The ring slot: ``log_time_ns`` (int64), then every field, packed little-endian."""
        if not self.has_slot:
            raise ConfigError(f"{self.topic} has object fields: it has no ring slot")
        return struct.Struct("<q" + "".join(f.code for f in self.fields))

    @cached_property
    def dtype(self) -> np.dtype:
        """The numpy dtype of one slot (the same bytes as `slot`)."""
        parts: list[tuple[str, str]] = [("log_time_ns", "<i8")]
        for f in self.fields:
            parts.append((f.name, {"Q": "<u8", "q": "<i8", "d": "<f8", "?": "?", "B": "u1"}
                          .get(f.code, f"S{f.size}")))
        dt = np.dtype(parts)
        assert dt.itemsize == self.slot.size
        return dt

    # -- values -> JSON messages ------------------------------------------------------------------
    @cached_property
    def _convert(self) -> list[tuple[int, Any]]:
        """(index, converter) for the fields whose slot value is not their JSON value."""
        out: list[tuple[int, Any]] = []
        for i, f in enumerate(self.fields):
            if f.nullable:
                out.append((i, lambda v: v if v == v else None))  # NaN -> null
            elif f.kind == "str":
                out.append((i, lambda v: v.rstrip(b"\0").decode("utf-8", "replace")
                            if isinstance(v, bytes) else v))
            elif f.kind == "enum":
                names = f.enum
                out.append((i, lambda v, names=names: names[v] if isinstance(v, int) else v))
        return out

    def as_dict(self, values: Sequence[Any]) -> dict[str, Any]:
        """The JSON message from the field values in order (slot form or plain form)."""
        if len(values) != len(self.fields):
            raise ConfigError(f"{self.topic}: {len(values)} values for {len(self.fields)} "
                              f"fields {self.names}")
        row = list(values)
        for i, conv in self._convert:
            row[i] = conv(row[i])
        return dict(zip(self.names, row, strict=True))

    def dicts(self, slots: np.ndarray) -> Iterator[tuple[int, dict[str, Any]]]:
        """(log_time_ns, message) for every slot of an array of `dtype`."""
        names, conv = self.names, self._convert
        for row in slots.tolist():  # plain Python values at C speed
            values = list(row[1:])
            for i, c in conv:
                values[i] = c(values[i])
            yield row[0], dict(zip(names, values, strict=True))

    def pack_values(self, values: Sequence[Any]) -> tuple[Any, ...]:
        """Field values in slot form: text encoded and cut to size, enum names to indices,
        None of a nullable float to NaN."""
        out = list(values)
        for i, f in enumerate(self.fields):
            v = out[i]
            if f.kind == "str" and isinstance(v, str):
                out[i] = encode_text(v, f.size)
            elif f.kind == "enum" and isinstance(v, str):
                out[i] = f.enum.index(v)
            elif f.nullable and v is None:
                out[i] = math.nan
        return tuple(out)

    # -- docs --------------------------------------------------------------------------------
    def doc_section(self) -> str:
        """The message's section of docs/recording.md: heading, marker, table."""
        return (f"### `{self.topic}` ({self.writer})\n<!-- message: {self.topic} -->\n"
                f"{self.description}\n\n{self.doc_table()}\n")

    def doc_table(self) -> str:
        rows = ["| field | unit | meaning |", "|---|---|---|"]
        for f in self.fields:
            meaning = f.description
            if f.nullable:
                meaning += "; null when the plant does not measure it"
            if f.enum:
                meaning += " (" + ", ".join(f'`"{e}"`' for e in f.enum) + ")"
            rows.append(f"| `{f.name}` | {f.unit or '–'} | {meaning} |")
        return "\n".join(rows)


def encode_text(text: str, size: int) -> bytes:
    """UTF-8 `text` in at most `size` bytes; cut text ends with "…" (never mid-character)."""
    data = text.encode("utf-8")
    if len(data) <= size:
        return data
    cut = data[: size - 3]
    while cut and (cut[-1] & 0xC0) == 0x80:  # drop a partial UTF-8 sequence
        cut = cut[:-1]
    if cut and cut[-1] >= 0xC0:
        cut = cut[:-1]
    return cut + "…".encode()


PLANT_STATE = Message(
    "/plant/state", "hil.PlantState",
    "The plant's measured state, published every tick (2 kHz).",
    "plant, every 0.5 ms tick",
    (_seq(), _stamp(),
     Field("position_m", "float", "measured piston position", "m"),
     Field("velocity_m_s", "float", "piston velocity", "m/s", nullable=True),
     Field("load_pressure_pa", "float", "load pressure p_A - p_B", "Pa", nullable=True),
     Field("spool", "float", "normalised spool position (-1..1)", "1", nullable=True),
     Field("valve_applied", "float", "valve command u the valve applies this tick (0 while "
           "the watchdog holds it closed)", "1"),
     Field("status", "uint", "status bit flags (docs/protocol.md)", "bits"),
     Field("applied_seq", "uint", "seq of the COMMAND being applied, 0 if none", "-")))

PLANT_TIMING = Message(
    "/plant/timing", "hil.PlantTiming", "Timing of the plant's real-time tick.",
    "plant, every tick",
    (_seq("tick number"), _stamp(),
     Field("lateness_ns", "int", "wake-up time minus deadline", "ns"),
     Field("compute_ns", "int", "time from the wake-up to the end of the tick's work", "ns"),
     Field("receive_ns", "int", "of which: receiving, decoding and checking commands", "ns"),
     Field("driver_ns", "int", "of which: the driver's read and write (the model step)",
           "ns"),
     Field("send_ns", "int", "of which: encoding and sending the STATE", "ns"),
     Field("record_ns", "int", "of which: recording this tick's messages", "ns"),
     Field("skipped", "uint", "deadlines missed entirely before this tick", "-"),
     Field("overrun", "bool", "the tick missed its deadline (or skipped some)", "bool"),
     Field("overruns_total", "uint", "overruns so far", "-")))

CONTROLLER_COMMAND = Message(
    "/controller/command", "hil.ControllerCommand",
    "A valve command sent by the remote controller, with the terms of its law.",
    "controller, every control period",
    (_seq(), _stamp(),
     Field("echo_seq", "uint", "seq of the plant sample this command answers", "-"),
     Field("echo_stamp_ns", "int", "stamp_ns of that sample", "ns"),
     Field("echo_arrival_ns", "int", "when the controller took that sample from its link (its "
           "wall clock): with echo_stamp_ns, stamp_ns and the plant's /link/rtt, the four "
           "stamps of a clock-offset estimate (docs/replay.md)", "ns"),
     Field("u", "float", "valve command sent, after the inverse dead-zone", "1"),
     Field("v", "float", "law output before the inverse dead-zone", "1"),
     Field("p_term", "float", "proportional term", "1"),
     Field("i_term", "float", "integral term", "1"),
     Field("d_term", "float", "derivative term", "1"),
     Field("reference_m", "float", "reference position", "m"),
     Field("measured_m", "float", "measured position the law used", "m"),
     Field("saturated", "bool", "the command hit its limit", "bool")))

CONTROLLER_REFERENCE = Message(
    "/controller/reference", "hil.ControllerReference",
    "The controller's reference, raw and after the set-point filter F_sp.",
    "controller, every control period",
    (_seq(), _stamp(),
     Field("reference_m", "float", "reference position r", "m"),
     Field("filtered_reference_m", "float", "reference after the set-point filter F_sp",
           "m")))

LINK_RTT = Message(
    "/link/rtt", "hil.LinkRtt",
    "A round-trip time measured by the plant from an accepted command's echo.",
    "plant, per accepted command",
    (_seq("seq of the echoed plant sample"), _stamp("when the plant received the command"),
     Field("rtt_s", "float", "round-trip time: the command's arrival minus the echoed "
           "sample's stamp", "s"),
     Field("command_seq", "uint", "seq of the command that carried the echo", "-")))

NETEM_DELAY = Message(
    "/netem/delay", "hil.NetemDelay", "What the latency shim did with one frame.",
    "netem, per frame",
    (_seq(), _stamp("when the shim released or dropped the frame"),
     Field("direction", "enum", "plant to controller, or controller to plant", "-",
           enum=("uplink", "downlink")),
     Field("frame_seq", "uint", "seq carried by the frame", "-"),
     Field("arrival_ns", "int", "when the shim received the frame (wall clock)", "ns"),
     Field("release_ns", "int", "when the shim forwarded it (wall clock)", "ns"),
     Field("delay_s", "float", "injected one-way delay", "s"),
     Field("dropped", "bool", "the frame was dropped, not forwarded", "bool"),
     Field("reason", "str", "why it was dropped: loss, partition, undeliverable (no peer to "
           "send it to); empty when forwarded", "-", size=16),
     Field("scheduled_ns", "int", "the release time the shaper scheduled", "ns"),
     Field("drawn_s", "float", "the delay drawn from the model (in rtt mode the round trip "
           "it aims at)", "s"),
     Field("anchor_ns", "int", "what the draw is added to: the arrival, or in rtt mode the "
           "echoed sample's stamp", "ns")))

EVENTS = Message(
    "/events", "hil.Event",
    "Something that happened once: a watchdog trip, a rejected frame, a dropped recording.",
    "every node and recorder, when it happens",
    (_seq("the source's event counter"), _stamp(),
     Field("source", "str", "who reports it (node name, or 'recorder')", "-", size=16),
     Field("kind", "str", "watchdog_trip, watchdog_clear, frame_rejected, overrun, owner, "
           "owner_released, controller_refused, config_change, recorder_drop, "
           "recorder_restart, stats, ...", "-", size=32),
     Field("detail", "str", "free text (JSON for kind stats)", "-", size=2048),
     Field("count", "uint", "how many times (or items)", "-")))

RECORDER_STATS = Message(
    "/recorder/stats", "hil.RecorderStats",
    "The recorder's own counters, written periodically and at close.",
    "the recorder itself, every flush and at close",
    (_seq(), _stamp(),
     Field("node", "str", "the recording node", "-", size=16),
     Field("written", "uint", "messages written so far", "-"),
     Field("dropped", "uint", "messages dropped (ring or queue full)", "-"),
     Field("dropped_by_topic", "object", "drops per topic", "-"),
     Field("failed", "uint", "messages that could not be encoded", "-"),
     Field("queued", "uint", "messages waiting to be written", "-")))

#: Every recorded message type, by topic.
MESSAGES: dict[str, Message] = {m.topic: m for m in (
    PLANT_STATE, PLANT_TIMING, CONTROLLER_COMMAND, CONTROLLER_REFERENCE, LINK_RTT,
    NETEM_DELAY, EVENTS, RECORDER_STATS)}

"""docs/protocol.md cannot drift from the code: its layout tables, hex examples and C
declarations are checked.

Regenerate the blocks with ``.venv/bin/python tests/test_wire_doc.py`` and paste them in.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest

from hil.protocol import wire

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
KEY = bytes(range(32))  # the doc's example key: 00 01 02 ... 1f
STAMP = 1_760_000_000_123_456_789
SESSION = 0x5EED0001
CONTROLLER = 0xC0DE0042

EXAMPLES: dict[str, tuple[wire.Frame, bytes | None]] = {
    "state": (wire.State(seq=1234, stamp_ns=STAMP, position_m=0.1, status=0, applied_seq=617,
                         velocity_m_s=0.05, load_pressure_pa=2.5e6, spool=0.25,
                         valve_applied=0.3, session=SESSION, owner=CONTROLLER), None),
    "state-target": (wire.State(seq=1235, stamp_ns=STAMP + 500_000, position_m=0.1,
                                status=wire.STATUS_WATCHDOG, applied_seq=617,
                                session=SESSION), None),
    "command": (wire.Command(seq=618, stamp_ns=STAMP + 2_100_000, u=-0.125, echo_seq=1234,
                             echo_stamp_ns=STAMP, session=SESSION, controller_id=CONTROLLER),
                 KEY),
    "hello": (wire.Hello(seq=1, stamp_ns=STAMP - 1_000_000_000, role=wire.ROLE_PLANT,
                         period_ns=500_000, nonce=0x0123456789ABCDEF, session=SESSION), None),
}

_FMT = {"B": "<B", "H": "<H", "I": "<I", "Q": "<Q", "q": "<q", "d": "<d"}


def dump(name: str) -> str:
    """Annotated hex dump of one example: offset, bytes, field = value."""
    frame, key = EXAMPLES[name]
    data = frame.encode(key)
    lines = []
    for offset, size, ctype, field in wire.layout(frame.TYPE):
        raw = data[offset:offset + size]
        if ctype.startswith("uint8_t["):
            value = repr(raw) if field == "magic" else raw.hex()
        else:
            fmt = {"uint8_t": "<B", "uint16_t": "<H", "uint32_t": "<I", "uint64_t": "<Q",
                   "int64_t": "<q", "double": "<d"}[ctype]
            (v,) = struct.unpack(fmt, raw)
            value = f"{v!r}" if ctype == "double" else (
                f"{v:#x}" if field in ("flags", "status", "channels", "session", "nonce",
                                       "owner", "controller_id", "crc32") else str(v))
        hex_bytes = " ".join(f"{b:02x}" for b in raw)
        if len(raw) > 8:
            hex_bytes = " ".join(f"{b:02x}" for b in raw[:8]) + "\n" + " " * 6 + " ".join(
                f"{b:02x}" for b in raw[8:])
            first, second = hex_bytes.split("\n")
            lines.append(f"{offset:4d}  {first:<24s}  {field} = {value}")
            lines.append(second)
            continue
        lines.append(f"{offset:4d}  {hex_bytes:<24s}  {field} = {value}")
    lines.append(f"the {len(data)} bytes, 32 a line:")
    lines += [data[i:i + 32].hex() for i in range(0, len(data), 32)]
    return "\n".join(lines)


def table(ftype: wire.FrameType) -> list[tuple[int, int, str, str]]:
    return wire.layout(ftype)


def doc_blocks() -> dict[str, str]:
    text = DOC.read_text()
    return {m.group(1): m.group(2).strip("\n") for m in re.finditer(
        r"<!-- example: ([\w-]+) -->\n```text\n(.*?)```", text, re.S)}


def doc_table(name: str) -> list[tuple[int, int, str, str]]:
    text = DOC.read_text()
    m = re.search(rf"<!-- layout: {name} -->\n(.*?)\n\n", text, re.S)
    assert m, f"docs/protocol.md has no '<!-- layout: {name} -->' table"
    rows = []
    for line in m.group(1).splitlines()[2:]:  # skip header and rule
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        rows.append((int(cells[0]), int(cells[1]), cells[2], cells[3]))
    return rows


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_hex_examples_match_the_code(name: str) -> None:
    blocks = doc_blocks()
    assert name in blocks, f"docs/protocol.md lacks the '{name}' example"
    assert blocks[name] == dump(name), f"regenerate: python {__file__}"


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_hex_examples_decode(name: str) -> None:
    frame, key = EXAMPLES[name]
    assert wire.decode(frame.encode(key), key) == frame


@pytest.mark.parametrize("ftype", list(wire.FrameType))
def test_layout_tables_match_the_code(ftype: wire.FrameType) -> None:
    header = wire.HEADER_SIZE
    body = [r for r in table(ftype) if header <= r[0] < wire.FRAME_SIZES[ftype] - 20]
    assert doc_table(ftype.name.lower()) == body
    assert doc_table("header") == table(ftype)[: len(_header_rows())]
    assert doc_table("trailer") == [(o - wire.FRAME_SIZES[ftype] + 20, s, c, f)
                                    for o, s, c, f in table(ftype)[-2:]]


def _header_rows() -> list:
    return [r for r in table(wire.FrameType.STATE) if r[0] < wire.HEADER_SIZE]


def doc_c_declarations() -> str:
    m = re.search(r"<!-- generated: c-declarations -->\n```c\n(.*?)```", DOC.read_text(), re.S)
    assert m, "docs/protocol.md has no '<!-- generated: c-declarations -->' block"
    return m.group(1).strip("\n")


def test_c_declarations_match_the_code() -> None:
    assert doc_c_declarations() == wire.c_declarations(), f"regenerate: python {__file__}"


def test_c_declarations_name_every_field() -> None:
    """Every layout field is a struct member under its Python name (no `reserved` standing in
    for `owner` or `controller_id`, the defect of the hand-written struct this replaced)."""
    text = wire.c_declarations()
    for ftype in wire.FrameType:
        body = re.search(rf"typedef struct {{\n([^}}]*)\n}} hil_{ftype.name.lower()}_t;", text,
                         re.S)
        assert body, ftype
        members = re.findall(r"^\s+\w+\s+(\w+)(?:\[\d+\])?;", body.group(1), re.M)
        assert members == [f for _, _, _, f in wire.layout(ftype)]


def test_sizes_quoted_in_the_doc() -> None:
    text = DOC.read_text()
    for ftype, size in wire.FRAME_SIZES.items():
        assert f"{ftype.name} frame: {size} bytes" in text


if __name__ == "__main__":
    for n in EXAMPLES:
        print(f"<!-- example: {n} -->\n```text\n{dump(n)}\n```\n")
    print(f"<!-- generated: c-declarations -->\n```c\n{wire.c_declarations()}\n```")

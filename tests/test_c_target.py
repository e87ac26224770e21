"""The C reference target (targets/c/): an outside engineer's board built from the docs.

Built with the strict C99 line of targets/c/README.md into pytest's tmp dir. The codec is
compared with hil.protocol.wire in both directions and on corpora of bad frames (fixed and
generated): same fields, same bytes, same rejection reason. The header's generated block must be
`wire.c_declarations()`.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import secrets
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.core.errors import FrameError, FrameVersionError
from hil.link import free_tcp_port
from hil.protocol import wire
from hil.recording.read import read_tables

ROOT = Path(__file__).resolve().parents[1]
C_DIR = ROOT / "targets" / "c"
CC = shutil.which("cc") or shutil.which("gcc")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]
BEGIN = ('/* BEGIN GENERATED: python -c "from hil.protocol import wire; '
         'print(wire.c_declarations())" */')
END = "/* END GENERATED */"

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
SESSION = 0x5EED0001


def build(out: Path, name: str, *sources: str, extra: tuple[str, ...] = ()) -> Path:
    if CC is None:
        pytest.skip("no C compiler on PATH (cc or gcc): the C target cannot be built")
    exe = out / name
    run = subprocess.run([CC, *CFLAGS, *extra, "-o", str(exe), *(str(C_DIR / s) for s in sources)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return exe


@pytest.fixture(scope="module")
def codec_bin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(tmp_path_factory.mktemp("ctarget"), "test_hil_wire", "test_hil_wire.c",
                 "hil_wire.c")


class Filter:
    """One `test_hil_wire decode|encode` process, asked one line at a time (it flushes per
    line); every read is bounded by a timeout so a hung process fails the test."""

    def __init__(self, exe: Path, *args: str) -> None:
        self.proc = subprocess.Popen([str(exe), *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)

    def ask(self, line: str, timeout_s: float = 10.0) -> str:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        assert ready, f"no answer from {self.proc.args} within {timeout_s} s"
        answer = self.proc.stdout.readline()
        assert answer, f"{self.proc.args} exited ({self.proc.poll()})"
        return answer.strip()

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def c_filters(codec_bin: Path) -> Iterator[dict[str, Filter]]:
    """Decoders with the options a plant uses (key, verify, its session) and a keyless one, and
    encoders with and without the key."""
    filters = {"decode-keyed": Filter(codec_bin, "decode", KEY.hex(), "--session", str(SESSION)),
               "decode-keyless": Filter(codec_bin, "decode", "-"),
               "encode-keyed": Filter(codec_bin, "encode", KEY.hex()),
               "encode-keyless": Filter(codec_bin, "encode", "-")}
    try:
        yield filters
    finally:
        for f in filters.values():
            f.close()


# --- the records the filter speaks -----------------------------------------------------------

def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def raw_fields(data: bytes) -> tuple[str, dict[str, int | str]]:
    """Every field of a frame straight from its bytes, by `wire.layout`, in the filter's
    notation: integers as ints, doubles as their bit pattern, byte arrays as hex."""
    ftype = wire.FrameType(data[3])
    out: dict[str, int | str] = {}
    for offset, size, ctype, name in wire.layout(ftype):
        raw = data[offset:offset + size]
        if ctype.startswith("uint8_t["):
            out[name] = raw.hex()
        elif ctype == "double":
            out[name] = struct.unpack("<Q", raw)[0]
        else:
            fmt = {"uint8_t": "<B", "uint16_t": "<H", "uint32_t": "<I", "uint64_t": "<Q",
                   "int64_t": "<q"}[ctype]
            out[name] = struct.unpack(fmt, raw)[0]
    return ftype.name.lower(), out


def parse_ok(answer: str) -> tuple[str, dict[str, int | str]]:
    """`ok TYPE name=value ...` from the C decoder, typed like `raw_fields`."""
    word, kind, *tokens = answer.split()
    assert word == "ok", answer
    ctypes = {name: ctype for _, _, ctype, name in wire.layout(wire.FrameType[kind.upper()])}
    out: dict[str, int | str] = {}
    for tok in tokens:
        name, value = tok.split("=")
        ctype = ctypes[name]
        out[name] = value if ctype.startswith("uint8_t[") else int(
            value, 16 if ctype == "double" else 10)
    assert list(out) == list(ctypes), "fields missing or out of layout order"
    return kind, out


def record(frame: wire.Frame) -> str:
    """A frame dataclass as the C encoder's input line (absent channels: NaN bits)."""
    kind = frame.TYPE.name.lower()
    values: dict[str, int | float] = {"seq": frame.seq, "session": frame.session,
                                      "stamp_ns": frame.stamp_ns}
    if isinstance(frame, wire.State):
        channels = 0
        for name, bit in (("velocity_m_s", wire.CHANNEL_VELOCITY),
                          ("load_pressure_pa", wire.CHANNEL_LOAD_PRESSURE),
                          ("spool", wire.CHANNEL_SPOOL), ("valve_applied", wire.CHANNEL_VALVE)):
            v = getattr(frame, name)
            channels |= bit if v is not None else 0
            values[name] = math.nan if v is None else v
        values.update(position_m=frame.position_m, status=frame.status,
                      applied_seq=frame.applied_seq, channels=channels, owner=frame.owner)
    elif isinstance(frame, wire.Command):
        values.update(u=frame.u, echo_seq=frame.echo_seq, controller_id=frame.controller_id,
                      echo_stamp_ns=frame.echo_stamp_ns)
    else:
        values.update(role=frame.role, proto_min=frame.proto_min, proto_max=frame.proto_max,
                      period_ns=frame.period_ns, nonce=frame.nonce)
    parts = [kind] + [f"{k}={_bits(v):016x}" if isinstance(v, float) else f"{k}={v}"
                      for k, v in values.items()]
    return " ".join(parts)


def py_verdict(data: bytes, key: bytes | None, session: int | None = None,
               verify: bool | None = None) -> str:
    """What hil.protocol.wire says, in the C filter's words (`ok` or `reject REASON ...`)."""
    try:
        wire.decode(data, key, verify=verify, session=session)
    except FrameVersionError as e:
        return f"reject version peer_version={e.peer_version}"
    except FrameError as e:
        return f"reject {e.reason}"
    return "ok"


def c_verdict(answer: str) -> str:
    return "ok" if answer.startswith("ok ") else answer


# --- the header and the self-test -------------------------------------------------------------

def test_header_block_is_the_generated_declarations() -> None:
    text = (C_DIR / "hil_wire.h").read_text()
    assert text.count(BEGIN) == 1 and text.count(END) == 1, "markers missing or repeated"
    block = text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n")
    assert block == wire.c_declarations(), \
        'regenerate: python -c "from hil.protocol import wire; print(wire.c_declarations())"'


def test_readme_builds_with_the_flags_tested() -> None:
    lines = [ln for ln in (C_DIR / "README.md").read_text().splitlines()
             if ln.startswith("cc ")]
    assert len(lines) == 2
    for line in lines:
        assert line.split()[1:1 + len(CFLAGS)] == CFLAGS


def test_self_test_passes(codec_bin: Path) -> None:
    run = subprocess.run([str(codec_bin)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "RFC 4231 case 7" in run.stdout and "all passed" in run.stdout
    assert "FAIL" not in run.stdout


def test_the_docs_examples_decode_in_c(c_filters: dict[str, Filter]) -> None:
    from test_wire_doc import EXAMPLES

    for name, (frame, key) in EXAMPLES.items():
        data = frame.encode(key)
        f = c_filters["decode-keyed" if key else "decode-keyless"]
        assert parse_ok(f.ask(data.hex())) == raw_fields(data), name
        enc = c_filters["encode-keyed" if key else "encode-keyless"].ask(record(frame))
        assert enc == f"ok {data.hex()}", name


# --- Python -> C and C -> Python ------------------------------------------------------------

u32 = st.integers(1, 2**32 - 1)
u32_0 = st.integers(0, 2**32 - 1)
stamps = st.integers(0, 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
unit = st.floats(-1.0, 1.0, allow_nan=False)
optional = st.none() | finite
states = st.builds(wire.State, seq=u32, stamp_ns=stamps, position_m=finite,
                   status=st.integers(0, wire.STATUS_ALL), applied_seq=u32_0,
                   velocity_m_s=optional, load_pressure_pa=optional, spool=st.none() | unit,
                   valve_applied=st.none() | unit, session=u32_0, owner=u32_0)
commands = st.builds(wire.Command, seq=u32, stamp_ns=stamps, u=unit, session=u32_0,
                     controller_id=u32, echo_seq=st.just(0), echo_stamp_ns=st.just(0)) | \
    st.builds(wire.Command, seq=u32, stamp_ns=stamps, u=unit, echo_seq=u32,
              echo_stamp_ns=stamps, session=u32_0, controller_id=u32)
hellos = st.builds(wire.Hello, seq=u32, stamp_ns=stamps,
                   role=st.sampled_from([wire.ROLE_PLANT, wire.ROLE_CONTROLLER]),
                   period_ns=u32, nonce=st.integers(0, 2**64 - 1), session=u32_0,
                   proto_min=st.just(1), proto_max=st.integers(1, 255))
frames = states | commands | hellos
keys = st.sampled_from([None, KEY])
FAST = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@FAST
@given(frame=frames, key=keys)
def test_python_frames_decode_in_c_to_the_same_fields(c_filters: dict[str, Filter],
                                                      frame: wire.Frame,
                                                      key: bytes | None) -> None:
    data = frame.encode(key)
    f = c_filters["decode-keyless"] if key is None else \
        c_filters["decode-keyed"]
    answer = f.ask(data.hex())
    if key is not None and not isinstance(frame, wire.Hello) and frame.session != SESSION:
        assert answer == "reject session"  # the keyed filter expects the plant's session
        return
    kind, fields = parse_ok(answer)
    assert (kind, fields) == raw_fields(data)
    assert fields["seq"] == frame.seq and fields["session"] == frame.session


@FAST
@given(frame=frames, key=keys)
def test_c_frames_are_the_python_bytes(c_filters: dict[str, Filter], frame: wire.Frame,
                                       key: bytes | None) -> None:
    answer = c_filters["encode-keyless" if key is None else "encode-keyed"].ask(record(frame))
    assert answer.startswith("ok "), answer
    data = bytes.fromhex(answer[3:])
    assert data == frame.encode(key)  # byte for byte, tag and CRC included
    assert wire.decode(data, key) == frame


def test_c_encoder_refuses_what_python_refuses(c_filters: dict[str, Filter]) -> None:
    enc = c_filters["encode-keyless"]
    refused = {
        "command seq=1 stamp_ns=1 u=7ff8000000000000 controller_id=5": "value",  # NaN u
        "command seq=1 stamp_ns=1 u=3ff8000000000000 controller_id=5": "value",  # u = 1.5
        "command seq=1 stamp_ns=1 u=0 controller_id=0": "value",
        "command seq=0 stamp_ns=1 u=0 controller_id=5": "value",
        "command seq=1 stamp_ns=1 u=0 controller_id=5 echo_stamp_ns=3": "value",
        "state seq=1 stamp_ns=1 position_m=7ff0000000000000 velocity_m_s=7ff8000000000000 "
        "load_pressure_pa=7ff8000000000000 spool=7ff8000000000000 "
        "valve_applied=7ff8000000000000": "value",  # +Inf position
        "state seq=1 stamp_ns=1 channels=0": "value",  # absent channels must be NaN, not 0
        "hello seq=1 stamp_ns=1 role=3 proto_min=1 proto_max=1 period_ns=1": "value",
    }
    for line, reason in refused.items():
        assert enc.ask(line) == f"reject {reason}", line
    assert c_filters["encode-keyless"].ask("command seq=1 stamp_ns=1 u=0 controller_id=5") \
        .startswith("ok ")


# --- bad frames: the same reason from both decoders ------------------------------------------

def reseal(data: bytes | bytearray, key: bytes | None = None) -> bytes:
    """Recompute the tag (with `key`, setting FLAG_AUTH) and the CRC of a patched frame, so
    that a later check is the one that sees the patch."""
    b = bytearray(data)
    n = len(b)
    if key is not None:
        b[6] |= wire.FLAG_AUTH
        b[n - 20:n - 4] = hmac.digest(key, bytes(b[:n - 20]), "sha256")[:16]
    b[n - 4:] = struct.pack("<I", zlib.crc32(bytes(b[:n - 4])))
    return bytes(b)


def patch(data: bytes, ftype: wire.FrameType, field: str, value: bytes,
          key: bytes | None = None) -> bytes:
    offset, size, _, _ = next(r for r in wire.layout(ftype) if r[3] == field)
    assert len(value) == size
    b = bytearray(data)
    b[offset:offset + size] = value
    return reseal(b, key)


def _d(x: float) -> bytes:
    return struct.pack("<d", x)


def _u32(x: int) -> bytes:
    return struct.pack("<I", x)


def corpus() -> list[tuple[str, bytes, bytes | None, str]]:
    """(name, frame, key, the reason hil.protocol.wire gives): every rejection reason at least
    once."""
    S, C, H = wire.FrameType.STATE, wire.FrameType.COMMAND, wire.FrameType.HELLO
    cmd = wire.Command(seq=7, stamp_ns=10**18, u=0.5, echo_seq=3, echo_stamp_ns=10**18 - 5,
                       session=SESSION, controller_id=0xC0DE0042)
    state = wire.State(seq=9, stamp_ns=10**18, position_m=0.1, velocity_m_s=0.0,
                       valve_applied=0.2, session=SESSION, owner=1)
    hello = wire.Hello(seq=1, stamp_ns=10**18, role=wire.ROLE_PLANT, period_ns=500_000,
                       nonce=99, session=SESSION)
    c0, ck, s0, h0 = cmd.encode(None), cmd.encode(KEY), state.encode(None), hello.encode(None)
    v2 = bytearray(ck)
    v2[2] = 2
    v2_hello = bytearray(h0)
    v2_hello[2] = 2
    unknown_type = bytearray(c0)
    unknown_type[3] = 9
    cases = [
        ("good command", c0, None, "ok"),
        ("good signed command", ck, KEY, "ok"),
        ("good state", s0, None, "ok"),
        ("good hello", h0, None, "ok"),
        ("empty", b"", None, "size"),
        ("10 bytes", c0[:10], None, "size"),
        ("truncated command", c0[:-1], None, "size"),
        ("truncated to the minimum", c0[:44], None, "size"),
        ("oversized command", c0 + b"\x00", None, "size"),
        ("513 bytes", c0 + bytes(445), None, "size"),
        ("length field of a state", patch(c0, C, "length", struct.pack("<H", 100)), None, "size"),
        ("bad magic", b"XL" + c0[2:], None, "magic"),
        ("v2 frame", reseal(v2, KEY), KEY, "version"),
        ("v2 hello keyless", reseal(v2_hello), None, "version"),
        ("v0 frame", reseal(bytes([*c0[:2], 0, *c0[3:]])), None, "version"),
        ("unknown type", reseal(unknown_type), None, "type"),
        ("bit flip", c0[:30] + bytes([c0[30] ^ 1]) + c0[31:], None, "crc"),
        ("crc of another frame", c0[:-4] + s0[-4:], None, "crc"),
        ("unknown flag", patch(c0, C, "flags", struct.pack("<H", 2)), None, "flags"),
        ("tag without flag", patch(c0, C, "tag", b"\x01" * 16), None, "flags"),
        ("flag on a zero tag", patch(c0, C, "flags", struct.pack("<H", 1)), None, "flags"),
        ("unknown status bit", patch(s0, S, "status", _u32(0x20)), None, "flags"),
        ("unknown channel bit", patch(s0, S, "channels", _u32(0x10 | 0x9)), None, "flags"),
        ("hello reserved", patch(h0, H, "reserved", b"\x01"), None, "flags"),
        ("unsigned with a key", c0, KEY, "auth"),
        ("wrong key", cmd.encode(OTHER_KEY), KEY, "auth"),
        ("forged tag", patch(ck, C, "tag", b"\x55" * 16), KEY, "auth"),
        ("wrong session", wire.Command(seq=7, stamp_ns=1, u=0.0, session=SESSION + 1,
                                       controller_id=5).encode(KEY), KEY, "session"),
        ("NaN u", patch(c0, C, "u", _d(math.nan)), None, "value"),
        ("+Inf u", patch(c0, C, "u", _d(math.inf)), None, "value"),
        ("-Inf u", patch(c0, C, "u", _d(-math.inf)), None, "value"),
        ("u 1.5", patch(c0, C, "u", _d(1.5)), None, "value"),
        ("u just past -1", patch(c0, C, "u", _d(math.nextafter(-1.0, -2.0))), None, "value"),
        ("NaN u signed", patch(ck, C, "u", _d(math.nan), KEY), KEY, "value"),
        ("controller_id 0", patch(c0, C, "controller_id", _u32(0)), None, "value"),
        ("controller_id 0 signed", patch(ck, C, "controller_id", _u32(0), KEY), KEY, "value"),
        ("seq 0", patch(c0, C, "seq", _u32(0)), None, "value"),
        ("negative stamp", patch(c0, C, "stamp_ns", struct.pack("<q", -1)), None, "value"),
        ("echo stamp without echo seq", patch(c0, C, "echo_seq", _u32(0)), None, "value"),
        ("negative echo stamp", patch(c0, C, "echo_stamp_ns", struct.pack("<q", -5)), None,
         "value"),
        ("NaN position", patch(s0, S, "position_m", _d(math.nan)), None, "value"),
        ("absent channel not NaN", patch(s0, S, "spool", _d(0.0)), None, "value"),
        ("present channel NaN", patch(s0, S, "velocity_m_s", _d(math.nan)), None, "value"),
        ("present channel Inf", patch(s0, S, "velocity_m_s", _d(-math.inf)), None, "value"),
        ("valve_applied 2", patch(s0, S, "valve_applied", _d(2.0)), None, "value"),
        ("role 3", patch(h0, H, "role", b"\x03"), None, "value"),
        ("proto range 2..3", patch(patch(h0, H, "proto_max", b"\x03"), H, "proto_min", b"\x02"),
         None, "value"),
        ("proto_min 0", patch(h0, H, "proto_min", b"\x00"), None, "value"),
        ("period 0", patch(h0, H, "period_ns", _u32(0)), None, "value"),
        # the order of the checks: each pair fails two of them, the earlier one wins
        ("short and bad magic", b"XL" + c0[2:20], None, "size"),
        ("bad magic and v2", b"XL\x02" + c0[3:], None, "magic"),
        ("v2 and unknown type", reseal(bytes([*c0[:2], 2, 9, *c0[4:]])), None, "version"),
        ("unknown type and wrong size", reseal(bytes([*s0[:3], 9, *s0[4:]])), None, "type"),
        ("wrong size and bad crc", c0[:-1], None, "size"),
        ("bad crc and unknown flag", patch(c0, C, "flags", struct.pack("<H", 2))[:-4] + b"\0" * 4,
         None, "crc"),
        ("unknown flag and wrong tag", patch(ck, C, "flags", struct.pack("<H", 3)), KEY, "flags"),
        ("wrong tag and wrong session", patch(ck, C, "session", _u32(1)), KEY, "auth"),
        ("tag without flag and wrong session",
         patch(patch(c0, C, "tag", b"\x01" * 16), C, "session", _u32(1)), None, "flags"),
        ("wrong session and NaN u", patch(wire.Command(
            seq=7, stamp_ns=1, u=0.0, session=SESSION + 1, controller_id=5).encode(KEY), C, "u",
            _d(math.nan), KEY), KEY, "session"),
        ("seq 0 and an unknown status bit",
         patch(patch(s0, S, "seq", _u32(0)), S, "status", _u32(0x40)), None, "value"),
        ("unknown status bit and NaN position",
         patch(patch(s0, S, "status", _u32(0x40)), S, "position_m", _d(math.nan)), None,
         "flags"),
        ("unknown channel bit and NaN position",
         patch(patch(s0, S, "channels", _u32(0x40)), S, "position_m", _d(math.nan)), None,
         "flags"),
        ("hello reserved and role 0", patch(patch(h0, H, "reserved", b"\x07"), H, "role", b"\0"),
         None, "flags"),
        ("negative stamp and hello reserved",
         patch(patch(h0, H, "stamp_ns", struct.pack("<q", -1)), H, "reserved", b"\x01"), None,
         "value"),
    ]
    return cases


CORPUS = corpus()


@pytest.mark.parametrize(("frame", "key", "reason"), [c[1:] for c in CORPUS],
                         ids=[c[0] for c in CORPUS])
def test_bad_frames_get_the_same_reason(codec_bin: Path, frame: bytes, key: bytes | None,
                                        reason: str) -> None:
    session = SESSION if key is not None else None
    expected = py_verdict(frame, key, session)
    assert expected.split(" peer_version")[0] == ("ok" if reason == "ok" else f"reject {reason}")
    args = ["decode", key.hex() if key else "-"] + (["--session", str(session)] if session
                                                    else [])
    run = subprocess.run([str(codec_bin), *args], input=frame.hex() + "\n", capture_output=True,
                         text=True, timeout=30)
    assert run.returncode == 0, run.stderr
    assert c_verdict(run.stdout.strip()) == expected


def test_corpus_covers_every_reason() -> None:
    reasons = {c[3] for c in CORPUS}
    assert reasons == {"ok", "size", "magic", "version", "type", "crc", "flags", "auth",
                       "session", "value"}


# A generated corpus: valid frames with fields overwritten by arbitrary bytes (NaN and ±Inf
# doubles among them), resealed or not, re-signed or not, cut or extended.
SPECIALS = [_d(x) for x in (math.nan, math.inf, -math.inf, -0.0, 1.0, -1.0, 1.0000000000000002)]


@st.composite
def mutated(draw: st.DrawFn) -> tuple[bytes, bool]:
    frame = draw(frames)
    keyed = draw(st.booleans())
    data = bytearray(frame.encode(KEY if keyed else None))
    rows = wire.layout(frame.TYPE)
    for _ in range(draw(st.integers(0, 4))):
        offset, size, ctype, _ = draw(st.sampled_from(rows))
        if ctype == "double" and draw(st.booleans()):
            value = draw(st.sampled_from(SPECIALS))
        elif ctype != "double" and draw(st.booleans()):  # the edges of an integer field
            value = draw(st.sampled_from([0, 1, 2, 3, 0x10, 0x20, 0x40, 2**(8 * size) - 1])) \
                .to_bytes(size, "little")
        else:
            value = draw(st.binary(min_size=size, max_size=size))
        data[offset:offset + size] = value
    how = draw(st.sampled_from(["reseal", "resign", "raw"]))
    if how == "resign":
        data = bytearray(reseal(data, KEY))
    elif how == "reseal":
        data = bytearray(reseal(data))
    cut = draw(st.sampled_from([None, None, None, "short", "long"]))
    if cut == "short":
        data = data[:draw(st.integers(0, len(data) - 1))]
    elif cut == "long":
        data += draw(st.binary(min_size=1, max_size=8))
    return bytes(data), keyed


@settings(max_examples=1000, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=mutated())
def test_generated_bad_frames_get_the_same_reason(c_filters: dict[str, Filter],
                                                  case: tuple[bytes, bool]) -> None:
    data, _ = case
    keyed = c_verdict(c_filters["decode-keyed"].ask(data.hex()))
    assert keyed == py_verdict(data, KEY, SESSION)
    keyless = c_filters["decode-keyless"].ask(data.hex())
    assert c_verdict(keyless) == py_verdict(data, None)
    if keyless.startswith("ok "):
        assert parse_ok(keyless) == raw_fields(data)


# --- the plant target against real processes -------------------------------------------------

PYTHON_CONTROLLER = [sys.executable, "-m", "controller_node", "--transport", "tcp"]


@pytest.fixture(scope="module")
def plant_bin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(tmp_path_factory.mktemp("ctarget"), "example_plant", "example_plant.c",
                 "hil_wire.c")


def test_plant_builds_as_plain_posix(tmp_path: Path) -> None:
    """Without the Linux extras (CPU pinning, timer slack) it is POSIX.1-2008 and C99 only."""
    build(tmp_path, "example_plant_posix", "example_plant.c", "hil_wire.c",
          extra=("-DHIL_POSIX_ONLY", "-pedantic"))


class Plant:
    """example_plant as a child process: started, its endpoint read from its start-up line,
    stopped with SIGTERM (it then prints its stats JSON), killed in any case."""

    def __init__(self, exe: Path, *args: str, key: str | None = None) -> None:
        env = {k: v for k, v in os.environ.items() if k not in ("HIL_KEY", "HIL_KEY_FILE")}
        if key is not None:
            env["HIL_KEY"] = key
        self.proc = subprocess.Popen([str(exe), *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, env=env)
        self.err = b""
        self.endpoint = ""
        if "--connect" not in args:
            line = self._wait_for(b"listening on ")
            self.endpoint = line.split(b"listening on ")[1].split(b",")[0].decode()

    def _wait_for(self, what: bytes, timeout_s: float = 10.0) -> bytes:
        assert self.proc.stderr is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.err.splitlines():
                if what in line:
                    return line
            ready, _, _ = select.select([self.proc.stderr], [], [], 0.1)
            if ready:
                chunk = os.read(self.proc.stderr.fileno(), 65536)
                assert chunk, f"example_plant exited: {self.err.decode()}"
                self.err += chunk
        raise AssertionError(f"example_plant did not log {what!r}: {self.err.decode()}")

    @property
    def port(self) -> int:
        return int(self.endpoint.rsplit(":", 1)[1])

    def stop(self) -> tuple[dict, str]:
        """SIGTERM, then the `final` stats from the last stdout line, and the whole log."""
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=10)
        log = (self.err + err).decode()
        assert self.proc.returncode == 0, log
        return json.loads(out.decode().strip().splitlines()[-1])["final"], log

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


class Peer:
    """A raw TCP client of the plant, built on hil.protocol.wire alone: what a conformance kit
    is."""

    def __init__(self, port: int, key: bytes | None = KEY) -> None:
        self.key = key
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = bytearray()
        self.eof = False
        self.received = 0  # bytes
        self.hellos: list[wire.Hello] = []
        self.session = 0
        self.seq = 0
        self.first: wire.Frame | None = None  # the first frame the plant sent

    def close(self) -> None:
        self.sock.close()

    def send(self, data: bytes) -> int:
        """Send raw bytes; returns the wall clock after the send (what STATE stamps compare
        with: the same clock on the same machine)."""
        self.sock.sendall(data)
        return time.time_ns()

    def hello(self) -> int:
        return self.send(wire.Hello(seq=1, stamp_ns=time.time_ns(), role=wire.ROLE_CONTROLLER,
                                    period_ns=10_000_000, nonce=7).encode(self.key))

    def frames(self, timeout_s: float) -> list[bytes]:
        """The whole frames there are, waiting up to `timeout_s` for the first bytes."""
        out: list[bytes] = []
        wait = timeout_s
        while not self.eof:
            ready, _, _ = select.select([self.sock], [], [], wait)
            if not ready:
                break
            wait = 0.0  # then only what is already there
            try:
                chunk = self.sock.recv(65536)
            except ConnectionResetError:
                chunk = b""
            if not chunk:
                self.eof = True
            self.received += len(chunk)
            self.buf += chunk
            while len(self.buf) >= wire.PREFIX_SIZE:
                n = wire.frame_length(self.buf[:wire.PREFIX_SIZE])
                if len(self.buf) < n:
                    break
                out.append(bytes(self.buf[:n]))
                del self.buf[:n]
        return out

    def states(self, n: int, *, after_ns: int = 0, timeout_s: float = 10.0) -> list[wire.State]:
        """The next `n` STATEs stamped after `after_ns` (earlier ones, already queued, are
        read and dropped); fewer only if the plant closes the connection. HELLOs are kept."""
        got: list[wire.State] = []
        deadline = time.monotonic() + timeout_s
        while len(got) < n and not self.eof:
            assert time.monotonic() < deadline, f"only {len(got)} of {n} STATEs"
            for data in self.frames(0.2):
                frame = wire.decode(data, self.key)
                self.first = self.first or frame
                if isinstance(frame, wire.Hello):
                    self.hellos.append(frame)
                    self.session = frame.session
                elif isinstance(frame, wire.State):
                    self.session = frame.session
                    if frame.stamp_ns > after_ns:
                        got.append(frame)
        return got[:n]

    def command(self, echo: wire.State, u: float, *, cid: int = 0xC1, seq: int | None = None,
                key: bytes | None | str = "mine", **fields: int) -> bytes:
        """A COMMAND answering `echo` (encoded, with this peer's key unless `key` says)."""
        if seq is None:
            self.seq += 1
            seq = self.seq
        values = dict(seq=seq, stamp_ns=time.time_ns(), u=u, echo_seq=echo.seq,
                      echo_stamp_ns=echo.stamp_ns, session=echo.session, controller_id=cid)
        values.update(fields)
        return wire.Command(**values).encode(self.key if key == "mine" else key)


def applied(states: list[wire.State], seq: int) -> bool:
    return any(s.applied_seq == seq for s in states)


def run_controller_session(plant_bin: Path, tmp_path: Path, *,
                           plant_listens: bool) -> tuple[dict, dict, Path]:
    key = secrets.token_hex(32)
    env = dict(os.environ, HIL_KEY=key)
    rec = tmp_path / "controller.mcap"
    ctrl_args = ["--duration", "5", "--record", str(rec)]
    plant = ctrl = None
    try:
        if plant_listens:
            plant = Plant(plant_bin, "--listen", "127.0.0.1:0", key=key)
            ctrl = subprocess.Popen([*PYTHON_CONTROLLER, "--connect", plant.endpoint,
                                     *ctrl_args], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=env)
        else:
            ep = f"127.0.0.1:{free_tcp_port()}"
            ctrl = subprocess.Popen([*PYTHON_CONTROLLER, "--listen", ep, *ctrl_args],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env=env)
            plant = Plant(plant_bin, "--connect", ep, key=key)  # retries until it listens
        out, err = ctrl.communicate(timeout=60)
        assert ctrl.returncode == 0, err
        final, log = plant.stop()
    finally:
        for p in (ctrl, plant):
            if p is not None:
                p.kill()
    return final, json.loads(out.strip().splitlines()[-1])["final"], rec


@pytest.mark.slow
@pytest.mark.parametrize("plant_listens", [True, False], ids=["plant-listens", "plant-connects"])
def test_python_controller_drives_the_c_plant(plant_bin: Path, tmp_path: Path,
                                              plant_listens: bool) -> None:
    plant, ctrl, rec = run_controller_session(plant_bin, tmp_path, plant_listens=plant_listens)
    cmd = read_tables(rec)["/controller/command"]
    assert len(cmd) > 300 and ctrl["plant_sessions"] == 1
    # every command the controller sent was accepted: one owner, nothing rejected
    assert plant["accepted"] == plant["commands"] == ctrl["commands"]
    assert plant["owners"] == 1 and plant["rejected"] == {} and ctrl["rejected"] == {}
    assert plant["rtt_n"] == plant["accepted"]
    x, r, t = cmd["measured_m"], cmd["reference_m"], cmd["stamp_ns"]
    assert x[0] == pytest.approx(0.05)  # where the integrator starts
    t_up = t[np.argmax(r > 0.1)]
    settled = (t > t_up + 2.5e9) & (r > 0.1)
    assert settled.sum() > 20
    # The controller's inverse dead-zone (meant for the real valve's overlap) makes the
    # integrator chatter around the reference by about a millimetre; 1 cm holds with margin.
    assert np.all(np.abs(x[settled] - 0.15) < 0.01)
    assert x.max() < 0.15 + 0.01  # no more than a centimetre over


@pytest.mark.slow
def test_clients_without_the_key_are_never_admitted(plant_bin: Path) -> None:
    plant = Plant(plant_bin, "--listen", "127.0.0.1:0", key=KEY.hex())
    rogues: list[Peer] = []
    observer = None
    try:
        rogues = [Peer(plant.port, key=None), Peer(plant.port, key=OTHER_KEY)]
        for rogue in rogues:  # they say hello as a controller would
            rogue.hello()
        observer = Peer(plant.port)  # holds the key; proves it, then only reads
        observer.hello()
        seen = observer.states(10)
        sent = len(rogues)
        for _ in range(10):  # the rogues answer real samples: everything right but the key
            echo = seen[-1]
            for rogue in rogues:
                t_sent = rogue.send(rogue.command(echo, 1.0, cid=0xBAD))
                sent += 1
            seen = observer.states(20, after_ns=t_sent)
            assert all(s.valve_applied == 0.0 and s.applied_seq == 0 and s.owner == 0
                       for s in seen)
        for rogue in rogues:
            rogue.frames(0.1)
            assert rogue.received == 0  # a candidate that proved nothing hears nothing
    finally:
        for p in [*rogues, observer]:
            if p is not None:
                p.close()
        final, log = plant.stop()
        plant.kill()
    assert final["accepted"] == 0 and final["owners"] == 0 and final["admitted"] == 1
    assert final["rejected"] == {"auth": sent}  # every rogue frame was read and refused


@pytest.mark.slow
def test_killing_the_controller_closes_the_valve(plant_bin: Path) -> None:
    key = secrets.token_hex(32)
    plant = Plant(plant_bin, "--listen", "127.0.0.1:0", key=key)
    ctrl = subprocess.Popen([*PYTHON_CONTROLLER, "--connect", plant.endpoint, "--status",
                             "--profile", "const:0.15", "--duration", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, HIL_KEY=key))
    observer = None
    try:
        assert ctrl.stdout is not None
        for line in ctrl.stdout:  # until it has driven the plant for a while
            if json.loads(line).get("commands", 0) > 50:
                break
        ctrl.kill()
        ctrl.wait(timeout=10)
        observer = Peer(plant.port, key=bytes.fromhex(key))  # the freed slot takes it
        observer.hello()
        states = observer.states(3000)  # 1.5 s of samples
    finally:
        if observer is not None:
            observer.close()
        ctrl.kill()
        ctrl.wait(timeout=10)
        final, log = plant.stop()
        plant.kill()
    assert final["owners"] == 1 and final["accepted"] > 50 and final["watchdog_trips"] == 1
    closed = [s for s in states if s.status & wire.STATUS_WATCHDOG]
    assert closed and all(s.valve_applied == 0.0 for s in closed)
    assert closed[0].applied_seq > 50  # it had been driven, and is no longer
    assert closed[-1].owner == 0  # and the controller's ownership lapsed after it


# --- each plant rule, and the --break switch that disables it --------------------------------
# A probe drives the plant through a raw socket with hil.protocol.wire, as a conformance kit would,
# and says whether the rule held. Run on the plant as it is, every rule must hold; with its
# `--break` switch, the probe must see it broken: the switch disables exactly what it names
# and the probe can tell.

Probe = Callable[[Plant, list[Peer]], bool]
COMMAND = wire.FrameType.COMMAND


def _admitted(plant: Plant, peers: list[Peer]) -> tuple[Peer, list[wire.State]]:
    """A peer with the key that proved it (a HELLO) and has read the first samples."""
    peer = Peer(plant.port)
    peers.append(peer)
    peer.hello()
    return peer, peer.states(5)


def _takes(peer: Peer, data: bytes) -> bool:
    """Send one frame; True if the valve applies the COMMAND in it."""
    seq = struct.unpack_from("<I", data, 8)[0]
    t = peer.send(data)
    return applied(peer.states(40, after_ns=t), seq)


def _probe_damaged(damage: Callable[[Peer, wire.State], bytes]) -> Probe:
    """The rule holds if a command, right but for one thing, is not applied."""
    def probe(plant: Plant, peers: list[Peer]) -> bool:
        peer, st = _admitted(plant, peers)
        return not _takes(peer, damage(peer, st[-1]))
    return probe


def _flip_crc(peer: Peer, echo: wire.State) -> bytes:
    data = bytearray(peer.command(echo, 0.5))
    data[-1] ^= 0xFF
    return bytes(data)


def _probe_stale_echo(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    peer.states(400)  # 0.2 s of samples: st[0] is now older than --echo-max-age 0.05
    return not _takes(peer, peer.command(st[0], 0.5))


def _probe_owner(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    assert _takes(peer, peer.command(st[-1], 0.1, cid=0xA))  # A owns the plant
    last = peer.states(1)[-1]
    return not _takes(peer, peer.command(last, -0.3, cid=0xB, seq=1000))


def _probe_early_claim(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    assert _takes(peer, peer.command(st[-1], 0.1, cid=0xA))  # A owns it, then goes silent
    before = None
    for _ in range(100):
        batch = peer.states(10)
        free = [s for s in batch if s.owner == 0]
        if free:
            i = batch.index(free[0])
            before = batch[i - 1] if i else before
            break
        before = batch[-1]
    assert free and before is not None and before.owner == 0xA, "the owner did not lapse"
    early = not _takes(peer, peer.command(before, -0.2, cid=0xB, seq=500))
    if early:  # a claim that saw the release is applied
        assert _takes(peer, peer.command(free[0], -0.2, cid=0xB, seq=501))
    return early


def _probe_seq(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    assert _takes(peer, peer.command(st[-1], 0.1, seq=10))
    return not _takes(peer, peer.command(peer.states(1)[-1], -0.2, seq=5))


def _probe_version(plant: Plant, peers: list[Peer]) -> bool:
    peer, _ = _admitted(plant, peers)
    v2 = bytearray(wire.Hello(seq=2, stamp_ns=time.time_ns(), role=wire.ROLE_CONTROLLER,
                              period_ns=10_000_000, proto_max=2).encode(KEY))
    v2[2] = 2
    t = peer.send(reseal(v2, KEY))
    hellos = len(peer.hellos)
    peer.states(400, after_ns=t)  # stops early when the plant closes the connection
    assert len(peer.hellos) > hellos, "the plant did not answer with its HELLO"
    return peer.eof


def _probe_watchdog(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    data = peer.command(st[-1], 0.4)
    t = peer.send(data)
    after = peer.states(400, after_ns=t)  # 0.2 s with nothing more: --watchdog 0.05
    assert applied(after, 1)
    return any(s.status & wire.STATUS_WATCHDOG and s.valve_applied == 0.0 for s in after)


def _probe_admission(plant: Plant, peers: list[Peer]) -> bool:
    rogue = Peer(plant.port, key=None)
    peers.append(rogue)
    rogue.frames(0.3)  # it proves nothing and says nothing
    return rogue.received == 0


def _probe_framing(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    peer.send(b"\x00garbage\xffHX\x01")
    return _takes(peer, peer.command(st[-1], 0.3)) and not peer.eof


def _probe_hello(plant: Plant, peers: list[Peer]) -> bool:
    peer, _ = _admitted(plant, peers)
    peer.states(50)
    # one HELLO (the admitting HELLO's answer), before the first STATE, on its own counter
    return isinstance(peer.first, wire.Hello) and [h.seq for h in peer.hellos] == [1]


def _probe_period(plant: Plant, peers: list[Peer]) -> bool:
    peer, _ = _admitted(plant, peers)
    stamps = np.array([s.stamp_ns for s in peer.states(400)])
    announced = peer.hellos[0].period_ns
    return float(np.median(np.diff(stamps))) < 1.5 * announced  # 0.5 ms, not 1 ms


def _probe_apply(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    t = peer.send(peer.command(st[-1], 0.4))
    shown = [s for s in peer.states(20, after_ns=t) if s.applied_seq == 1]
    return len(shown) > 5 and all(s.valve_applied == 0.4 for s in shown[1:])  # held


def _probe_lapse(plant: Plant, peers: list[Peer]) -> bool:
    peer, st = _admitted(plant, peers)
    assert _takes(peer, peer.command(st[-1], 0.1, cid=0xA))
    return any(s.owner == 0 for s in peer.states(600))  # 0.3 s: --owner-lapse 0.1


def _oversized(peer: Peer, echo: wire.State) -> bytes:
    """A COMMAND with 8 bytes more than its type's size, the length field saying so."""
    data = peer.command(echo, 0.5)
    body = bytearray(data[:-20]) + bytes(8)
    body[4:6] = struct.pack("<H", len(body) + 20)
    return reseal(bytes(body) + bytes(20), KEY)


PROBES: dict[str, tuple[tuple[str, ...], Probe, str | None]] = {
    # rule: (plant options, probe, the rejection reason counted when the rule holds)
    "crc": ((), _probe_damaged(_flip_crc), "crc"),
    "auth": ((), _probe_damaged(lambda p, e: p.command(e, 0.5, key=OTHER_KEY)), "auth"),
    "session": ((), _probe_damaged(lambda p, e: p.command(e, 0.5, session=e.session ^ 1)),
                "session"),
    "forged-echo": ((), _probe_damaged(lambda p, e: p.command(e, 0.5,
                                                              echo_stamp_ns=e.stamp_ns + 1)),
                    "stale"),
    "stale-echo": (("--echo-max-age", "0.05"), _probe_stale_echo, "stale"),
    "owner": ((), _probe_owner, "not_owner"),
    "early-claim": (("--watchdog", "0.05", "--owner-lapse", "0.1"), _probe_early_claim,
                    "early_claim"),
    "seq": ((), _probe_seq, "out_of_order"),
    "value": ((), _probe_damaged(lambda p, e: patch(p.command(e, 0.5), COMMAND, "u", _d(1.5),
                                                    KEY)), "value"),
    "version": ((), _probe_version, "version"),
    "watchdog": (("--watchdog", "0.05"), _probe_watchdog, None),
    "admission": ((), _probe_admission, None),
    "framing": ((), _probe_framing, "garbage"),
    "hello": ((), _probe_hello, None),
    "period": ((), _probe_period, None),
    "apply": ((), _probe_apply, None),
    "lapse": (("--watchdog", "0.05", "--owner-lapse", "0.1"), _probe_lapse, None),
    "size": ((), _probe_damaged(_oversized), "size"),
    "flags": ((), _probe_damaged(lambda p, e: patch(p.command(e, 0.5), COMMAND, "flags",
                                                    struct.pack("<H", 5), KEY)), "flags"),
}


def test_every_break_switch_has_a_probe(plant_bin: Path) -> None:
    run = subprocess.run([str(plant_bin), "--help"], capture_output=True, text=True, timeout=10)
    rules = run.stderr.split("RULE:")[1].split()
    assert sorted(rules) == sorted(PROBES)


@pytest.mark.slow
@pytest.mark.parametrize("rule", sorted(PROBES))
def test_each_rule_holds_and_its_break_switch_breaks_it(plant_bin: Path, rule: str) -> None:
    options, probe, reason = PROBES[rule]
    for broken in (False, True):
        peers: list[Peer] = []
        plant = Plant(plant_bin, "--listen", "127.0.0.1:0", *options,
                      *(("--break", rule) if broken else ()), key=KEY.hex())
        try:
            held = probe(plant, peers)
        finally:
            for peer in peers:
                peer.close()
            final, log = plant.stop()
            plant.kill()
        assert held is not broken, f"--break {rule}" if broken else f"{rule} broken: {log}"
        if reason and not broken:
            assert final["rejected"].get(reason, 0) >= 1, final
        # P-22: the accepted commands give round trips, and so does one a newer command
        # overtook (the seq probe's seq 5 after seq 10); no refused frame of another kind
        overtaken = 1 if rule == "seq" and not broken else 0
        assert final["rtt_n"] == final["accepted"] + overtaken, final


@pytest.mark.slow
def test_a_controller_seq_is_remembered_across_an_ownership_lapse(plant_bin: Path) -> None:
    """After its lapse, the same controller_id cannot come back with an older seq (a replay
    of its own commands), but it can with a newer one."""
    plant = Plant(plant_bin, "--listen", "127.0.0.1:0", "--watchdog", "0.05", "--owner-lapse",
                  "0.1", key=KEY.hex())
    peers: list[Peer] = []
    try:
        peer, st = _admitted(plant, peers)
        assert _takes(peer, peer.command(st[-1], 0.1, cid=0xA, seq=100))
        for _ in range(100):  # until the owner lapses
            released = [s for s in peer.states(10) if s.owner == 0]
            if released:
                break
        assert released
        replay = _takes(peer, peer.command(released[-1], 0.2, cid=0xA, seq=99))
        newer = _takes(peer, peer.command(peer.states(1)[-1], 0.2, cid=0xA, seq=101))
    finally:
        for peer in peers:
            peer.close()
        final, _ = plant.stop()
        plant.kill()
    assert not replay and newer
    assert final["rejected"] == {"out_of_order": 1} and final["owners"] == 2


@pytest.mark.slow
def test_admission_of_tcp_clients(plant_bin: Path) -> None:
    """An active peer keeps its slot against a client that proves the key; an idle one (no
    accepted command for 1 s) is replaced; a fifth silent candidate evicts the oldest, and
    silent candidates are closed."""
    plant = Plant(plant_bin, "--listen", "127.0.0.1:0", key=KEY.hex())
    peers: list[Peer] = []

    def client(key: bytes | None = KEY) -> Peer:
        peers.append(Peer(plant.port, key=key))
        return peers[-1]

    try:
        a, st = _admitted(plant, peers)
        assert _takes(a, a.command(st[-1], 0.1))  # A is active
        b = client()
        b.hello()  # proves the key, but the slot is A's
        b.frames(5.0)
        assert b.eof and b.received == 0
        a.states(2400)  # 1.2 s: A reads on but commands nothing
        c = client()
        c.hello()
        assert c.states(5)  # C takes the slot: A's is closed
        a.states(10_000)
        assert a.eof
        silent = [client(None) for _ in range(4)]
        c.frames(0)
        fifth = client(None)
        ready, _, _ = select.select([d.sock for d in [*silent, fifth]], [], [], 5.0)
        assert [r.fileno() for r in ready] == [silent[0].sock.fileno()]  # the oldest goes
        for d in silent[1:]:
            c.frames(0)
            d.frames(5.0)  # the others are closed when their 2 s are up
            assert d.eof and d.received == 0
        assert not c.eof
    finally:
        for peer in peers:
            peer.close()
        final, log = plant.stop()
        plant.kill()
    assert final["admitted"] == 2 and final["refused"] == 1, log

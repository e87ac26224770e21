"""The wire format: fixed-size, little-endian, versioned binary frames (docs/protocol.md).

Every frame is ``header (24 bytes) | body (per type) | tag (16 bytes) | crc32 (4 bytes)``::

    offset  size  type      field
    0       2     uint8[2]  magic  "HL"
    2       1     uint8     version (1)
    3       1     uint8     type (1 STATE, 2 COMMAND, 3 HELLO)
    4       2     uint16    length of the whole frame in bytes
    6       2     uint16    flags (bit 0: the tag is an HMAC)
    8       4     uint32    sequence number of the sender (1, 2, ...; 0 means "none")
    12      4     uint32    session id (chosen by the plant; 0 before it is known)
    16      8     int64     sender stamp, wall clock, ns since the Unix epoch

The tag is HMAC-SHA256 over every byte before it, truncated to 16 bytes, with a pre-shared
session key; all zero (and flag bit 0 clear) when no key is configured. The CRC-32 (zlib's, ISO
HDLC) covers every byte before it, the tag included. The same bytes travel over TCP and zenoh.

Frames are frozen dataclasses with symmetric `encode()` / `decode()`; a `Decoder` adds the
per-reason rejection counters a node reports. Each layout is declared once (`_FIELDS`) and the
precompiled `struct.Struct` objects, the docs' tables and the C struct all derive from it.
"""

from __future__ import annotations

import hmac
import math
import struct
import zlib
from collections import Counter
from dataclasses import dataclass
from enum import IntEnum
from typing import ClassVar

from hil.core.errors import (
    ConfigError,
    FrameAuthError,
    FrameChecksumError,
    FrameError,
    FrameFlagsError,
    FrameMagicError,
    FrameSessionError,
    FrameSizeError,
    FrameTypeError,
    FrameValueError,
    FrameVersionError,
)
from hil.protocol.status import (
    STATUS_ALL,
    STATUS_DRIVER_FAULT,
    STATUS_END_STOP_HIGH,
    STATUS_END_STOP_LOW,
    STATUS_PRESSURE_LIMIT,
    STATUS_WATCHDOG,
)

__all__ = [
    "MAGIC", "VERSION", "HEADER_SIZE", "TRAILER_SIZE", "TAG_SIZE", "PREFIX_SIZE",
    "MIN_FRAME_SIZE", "MAX_FRAME_SIZE", "FLAG_AUTH", "KEY_MIN_BYTES", "U_MAX", "SEQ_MODULUS",
    "STATUS_WATCHDOG", "STATUS_END_STOP_LOW", "STATUS_END_STOP_HIGH", "STATUS_PRESSURE_LIMIT",
    "STATUS_DRIVER_FAULT", "STATUS_ALL", "CHANNEL_VELOCITY", "CHANNEL_LOAD_PRESSURE",
    "CHANNEL_SPOOL", "CHANNEL_VALVE", "CHANNEL_ALL", "ROLE_PLANT", "ROLE_CONTROLLER",
    "FrameType", "State", "StateEncoder", "Command", "Hello", "Frame", "Decoder", "decode",
    "encode", "frame_length", "check_framing", "authentic", "next_seq", "seq_newer", "layout",
    "FRAME_SIZES", "c_declarations",
]

MAGIC = b"HL"
VERSION = 1
TAG_SIZE = 16
PREFIX_SIZE = 6  # magic, version, type, length: enough to delimit a frame in a byte stream
MAX_FRAME_SIZE = 512  # a bound every version keeps, so a stream reader can resynchronise
FLAG_AUTH = 1 << 0
FLAGS_ALL = FLAG_AUTH
KEY_MIN_BYTES = 16
U_MAX = 1.0  # valve command and spool are normalised to [-1, 1]
SEQ_MODULUS = 1 << 32

# STATE channel bits: which optional channels carry a value (absent ones are NaN on the wire).
CHANNEL_VELOCITY = 1 << 0
CHANNEL_LOAD_PRESSURE = 1 << 1
CHANNEL_SPOOL = 1 << 2
CHANNEL_VALVE = 1 << 3
CHANNEL_ALL = CHANNEL_VELOCITY | CHANNEL_LOAD_PRESSURE | CHANNEL_SPOOL | CHANNEL_VALVE

ROLE_PLANT = 1
ROLE_CONTROLLER = 2
_ROLES = {ROLE_PLANT: "plant", ROLE_CONTROLLER: "controller"}


class FrameType(IntEnum):
    STATE = 1
    COMMAND = 2
    HELLO = 3


_HEADER = (("magic", "2s"), ("version", "B"), ("type", "B"), ("length", "H"), ("flags", "H"),
           ("seq", "I"), ("session", "I"), ("stamp_ns", "q"))
_TRAILER = (("tag", f"{TAG_SIZE}s"), ("crc32", "I"))
_BODIES = {
    FrameType.STATE: (("position_m", "d"), ("status", "I"), ("applied_seq", "I"),
                      ("channels", "I"), ("owner", "I"), ("velocity_m_s", "d"),
                      ("load_pressure_pa", "d"), ("spool", "d"), ("valve_applied", "d")),
    FrameType.COMMAND: (("u", "d"), ("echo_seq", "I"), ("controller_id", "I"),
                        ("echo_stamp_ns", "q")),
    FrameType.HELLO: (("role", "B"), ("proto_min", "B"), ("proto_max", "B"), ("reserved", "B"),
                      ("period_ns", "I"), ("nonce", "Q")),
}
_FIELDS = {t: _HEADER + body + _TRAILER for t, body in _BODIES.items()}

HEADER_SIZE = struct.calcsize("<" + "".join(f for _, f in _HEADER))
TRAILER_SIZE = struct.calcsize("<" + "".join(f for _, f in _TRAILER))
MIN_FRAME_SIZE = HEADER_SIZE + TRAILER_SIZE

_C_TYPES = {"B": "uint8_t", "H": "uint16_t", "I": "uint32_t", "Q": "uint64_t", "q": "int64_t",
            "d": "double"}


def _struct(fields: tuple[tuple[str, str], ...]) -> struct.Struct:
    return struct.Struct("<" + "".join(f for _, f in fields))


# Whole frame, and everything before the tag (what encode packs, what the tag covers).
_FULL = {t: _struct(f) for t, f in _FIELDS.items()}
_SIGNED = {t: _struct(_HEADER + body) for t, body in _BODIES.items()}
FRAME_SIZES: dict[FrameType, int] = {t: s.size for t, s in _FULL.items()}
_LEN_BY_TYPE = {int(t): n for t, n in FRAME_SIZES.items()}
_FULL_BY_TYPE = {int(t): s for t, s in _FULL.items()}  # int keys: FrameType(x) costs µs
_LENGTH = struct.Struct("<H")
_CRC = struct.Struct("<I")
_ZERO_TAG = bytes(TAG_SIZE)


def layout(ftype: FrameType | int) -> list[tuple[int, int, str, str]]:
    """Byte layout of one frame type as ``(offset, size, C type, field)`` rows.

    The source of the tables in docs/protocol.md (a test checks that they agree).
    """
    rows = []
    offset = 0
    for name, fmt in _FIELDS[FrameType(ftype)]:
        size = struct.calcsize("<" + fmt)
        ctype = f"uint8_t[{size}]" if fmt.endswith("s") else _C_TYPES[fmt]
        rows.append((offset, size, ctype, name))
        offset += size
    return rows


_C_STRUCTS = (("header", None), ("state", FrameType.STATE), ("command", FrameType.COMMAND),
              ("hello", FrameType.HELLO))
_C_SIZES = ("HEADER_SIZE", "TRAILER_SIZE", "PREFIX_SIZE", "TAG_SIZE", "MIN_FRAME_SIZE",
            "MAX_FRAME_SIZE", "KEY_MIN_BYTES")
_C_BITS = ("FLAG_AUTH", "STATUS_WATCHDOG", "STATUS_END_STOP_LOW", "STATUS_END_STOP_HIGH",
           "STATUS_PRESSURE_LIMIT", "STATUS_DRIVER_FAULT", "STATUS_ALL", "CHANNEL_VELOCITY",
           "CHANNEL_LOAD_PRESSURE", "CHANNEL_SPOOL", "CHANNEL_VALVE", "CHANNEL_ALL")


def c_declarations() -> str:
    """C99 declarations of the frames (packed structs, size checks, constants), from `_FIELDS`.

    What docs/protocol.md shows for a microcontroller and targets/c/hil_wire.h includes (tests
    check both). Each frame struct lists the header fields itself, so every member has its
    Python name; on a little-endian target the structs match the wire byte for byte. The size
    checks are C99 typedefs because `_Static_assert` is C11.
    """
    g = globals()
    lines = [f"/* hil wire protocol v{VERSION}: generated by "
             "hil.protocol.wire.c_declarations() from "
             "hil/protocol/wire.py; do not edit. */", "#include <stdint.h>", "",
             f'#define HIL_MAGIC "{MAGIC.decode()}"',
             *(f"#define HIL_MAGIC_{i} 0x{b:02x}  /* '{chr(b)}' */" for i, b in enumerate(MAGIC)),
             f"#define HIL_VERSION {VERSION}",
             *(f"#define HIL_TYPE_{t.name} {int(t)}" for t in FrameType),
             *(f"#define HIL_{t.name}_SIZE {n}" for t, n in FRAME_SIZES.items()),
             *(f"#define HIL_{name} {g[name]}" for name in _C_SIZES),
             *(f"#define HIL_{name} 0x{g[name]:02x}u" for name in _C_BITS),
             *(f"#define HIL_ROLE_{role.upper()} {value}" for value, role in _ROLES.items()),
             "", "#pragma pack(push, 1)"]
    for name, ftype in _C_STRUCTS:
        rows = layout(ftype or FrameType.STATE)
        if ftype is None:
            rows = [r for r in rows if r[0] < HEADER_SIZE]
        lines.append("typedef struct {")
        for offset, size, ctype, field in rows:
            decl = f"uint8_t  {field}[{size}];" if ctype.startswith("uint8_t[") else \
                f"{ctype:<8} {field};"
            lines.append(f"    {decl:<30}/* offset {offset:2d} */")
        lines += [f"}} hil_{name}_t;", ""]
    lines += ["#pragma pack(pop)", ""]
    lines += [f"typedef char hil_assert_{name}_size[(sizeof(hil_{name}_t) == "
              f"{FRAME_SIZES[ftype] if ftype else HEADER_SIZE}) ? 1 : -1];"
              for name, ftype in _C_STRUCTS]
    return "\n".join(lines)


# --- sequence numbers ---------------------------------------------------------------------

def next_seq(seq: int) -> int:
    """The sequence number after `seq`: +1 modulo 2**32, skipping 0 (which means "none")."""
    seq = (seq + 1) % SEQ_MODULUS
    return seq or 1


def seq_newer(a: int, b: int) -> bool:
    """True if sequence number `a` comes after `b` (serial-number arithmetic, RFC 1982)."""
    d = (a - b) % SEQ_MODULUS
    return 0 < d < SEQ_MODULUS // 2


# --- framing (what a byte-stream transport needs) ------------------------------------------

def frame_length(prefix: bytes | bytearray | memoryview) -> int:
    """Total length of the frame that starts `prefix` (at least `PREFIX_SIZE` bytes).

    Checks only what every protocol version shares: the magic and a length within
    [MIN_FRAME_SIZE, MAX_FRAME_SIZE]. Version, type and contents are the decoder's job.

    Raises
    ------
    FrameMagicError, FrameSizeError
    """
    if len(prefix) < PREFIX_SIZE:
        raise FrameSizeError(f"frame prefix has {len(prefix)} bytes, need {PREFIX_SIZE}")
    if prefix[0:2] != MAGIC:
        raise FrameMagicError(f"bad magic {bytes(prefix[0:2]).hex()}, expected {MAGIC.hex()}")
    (n,) = _LENGTH.unpack_from(prefix, 4)
    if not MIN_FRAME_SIZE <= n <= MAX_FRAME_SIZE:
        raise FrameSizeError(f"length field {n} outside [{MIN_FRAME_SIZE}, {MAX_FRAME_SIZE}]")
    return n


def check_framing(data: bytes | bytearray | memoryview) -> None:
    """Raise a `FrameError` unless `data` is exactly one delimited frame (magic and length)."""
    n = frame_length(data)
    if n != len(data):
        raise FrameSizeError(f"frame is {len(data)} bytes, its length field says {n}")


# --- authentication and integrity -----------------------------------------------------------

def _check_key(key: bytes | None) -> bytes | None:
    if key is None:
        return None
    if not isinstance(key, bytes | bytearray) or len(key) < KEY_MIN_BYTES:
        size = len(key) if isinstance(key, bytes | bytearray) else type(key).__name__
        raise ConfigError(f"session key must be at least {KEY_MIN_BYTES} bytes, got {size}")
    return bytes(key)


def _seal(signed: bytes, key: bytes | None) -> bytes:
    """Append tag and CRC to the packed header+body (the auth flag must already be right)."""
    if key is None:
        tag = _ZERO_TAG
    else:
        tag = hmac.digest(_check_key(key), signed, "sha256")[:TAG_SIZE]
    out = signed + tag
    return out + _CRC.pack(zlib.crc32(out))


def authentic(data: bytes | bytearray | memoryview, key: bytes) -> bool:
    """True if `data` (one well-delimited frame, see `check_framing`) carries a valid tag for
    `key`: the check a forwarder (netem) makes without decoding the fields."""
    n = len(data)
    if n < MIN_FRAME_SIZE or not _LENGTH.unpack_from(data, 6)[0] & FLAG_AUTH:
        return False
    want = hmac.digest(key, bytes(data[: n - TRAILER_SIZE]), "sha256")[:TAG_SIZE]
    return hmac.compare_digest(want, bytes(data[n - TRAILER_SIZE:n - TRAILER_SIZE + TAG_SIZE]))


def _flags(key: bytes | None) -> int:
    return FLAG_AUTH if key is not None else 0


def _finite(name: str, x: float) -> None:
    if not math.isfinite(x):
        raise FrameValueError(f"{name}={x!r} is not finite")


def _unit(name: str, x: float) -> None:
    if not -U_MAX <= x <= U_MAX:  # also False for NaN
        raise FrameValueError(f"{name}={x!r} outside [-{U_MAX}, {U_MAX}]")


def _u32(name: str, x: int) -> None:
    if not 0 <= x < SEQ_MODULUS:
        raise FrameValueError(f"{name}={x!r} is not a uint32")


def _common(seq: int, session: int, stamp_ns: int) -> None:
    if not 0 < seq < SEQ_MODULUS:
        raise FrameValueError(f"seq={seq!r} outside [1, 2**32)")
    _u32("session", session)
    if not 0 <= stamp_ns < 1 << 63:
        raise FrameValueError(f"stamp_ns={stamp_ns!r} outside [0, 2**63)")


# --- frames ---------------------------------------------------------------------------------

_OPTIONAL = (("velocity_m_s", CHANNEL_VELOCITY), ("load_pressure_pa", CHANNEL_LOAD_PRESSURE),
             ("spool", CHANNEL_SPOOL), ("valve_applied", CHANNEL_VALVE))
_NAN = math.nan


@dataclass(frozen=True, slots=True)
class State:
    """Plant → controller: the measured sample.

    Parameters
    ----------
    seq, stamp_ns : int
        The plant's sequence number (>= 1) and wall-clock stamp (ns) of this sample.
    position_m : float
        Piston position (m); always present, finite.
    status : int
        ``STATUS_*`` bit flags.
    applied_seq : int
        Sequence number of the COMMAND the valve is applying (0: none yet).
    velocity_m_s, load_pressure_pa, spool, valve_applied : float or None
        Channels a simulated plant fills and a real target may leave out (None: absent, sent
        as NaN with its channel bit clear). `spool` and `valve_applied` lie in [-1, 1].
    session : int
        Session id (docs/protocol.md, "Session start").
    owner : int
        `controller_id` of the controller whose commands the plant applies (0: none; a
        target that does not arbitrate sends 0). docs/protocol.md, "Who drives the plant".
    """

    seq: int
    stamp_ns: int
    position_m: float
    status: int = 0
    applied_seq: int = 0
    velocity_m_s: float | None = None
    load_pressure_pa: float | None = None
    spool: float | None = None
    valve_applied: float | None = None
    session: int = 0
    owner: int = 0

    TYPE: ClassVar[FrameType] = FrameType.STATE
    SIZE: ClassVar[int] = FRAME_SIZES[FrameType.STATE]

    def encode(self, key: bytes | None = None) -> bytes:
        """Pack into wire bytes; with `key`, the tag is the HMAC and the auth flag is set."""
        _common(self.seq, self.session, self.stamp_ns)
        _finite("position_m", self.position_m)
        if self.status & ~STATUS_ALL or self.status < 0:
            raise FrameValueError(f"status={self.status:#x} has bits outside {STATUS_ALL:#x}")
        _u32("applied_seq", self.applied_seq)
        _u32("owner", self.owner)
        channels = 0
        values = []
        for name, bit in _OPTIONAL:
            v = getattr(self, name)
            if v is None:
                values.append(_NAN)
            else:
                _finite(name, v)
                channels |= bit
                values.append(v)
        if self.spool is not None:
            _unit("spool", self.spool)
        if self.valve_applied is not None:
            _unit("valve_applied", self.valve_applied)
        signed = _SIGNED[FrameType.STATE].pack(
            MAGIC, VERSION, FrameType.STATE, self.SIZE, _flags(key), self.seq, self.session,
            self.stamp_ns, self.position_m, self.status, self.applied_seq, channels, self.owner,
            *values)
        return _seal(signed, key)

    @classmethod
    def decode(cls, data: bytes, key: bytes | None = None, *, verify: bool | None = None) -> State:
        """Unpack wire bytes (see `decode` for the checks and `key` / `verify`)."""
        frame = decode(data, key, verify=verify)
        if not isinstance(frame, cls):
            raise FrameTypeError(f"expected a STATE frame, got {type(frame).__name__.upper()}")
        return frame


@dataclass(frozen=True, slots=True)
class Command:
    """Controller → plant: the valve command and the echo of the sample it answers.

    Parameters
    ----------
    seq, stamp_ns : int
        The controller's sequence number (>= 1) and wall-clock stamp (ns).
    u : float
        Valve command, normalised to [-1, 1].
    echo_seq, echo_stamp_ns : int
        `seq` and `stamp_ns` of the STATE this command answers (0, 0: none yet). The plant
        subtracts `echo_stamp_ns` from its own clock for the round trip: no clock sync needed.
    session : int
        Session id the plant announced.
    controller_id : int
        Who sends it: random, non-zero, fixed for one controller run. The plant applies the
        commands of one controller at a time (docs/protocol.md, "Who drives the plant").
    """

    seq: int
    stamp_ns: int
    u: float
    echo_seq: int = 0
    echo_stamp_ns: int = 0
    session: int = 0
    controller_id: int = 1

    TYPE: ClassVar[FrameType] = FrameType.COMMAND
    SIZE: ClassVar[int] = FRAME_SIZES[FrameType.COMMAND]

    def encode(self, key: bytes | None = None) -> bytes:
        """Pack into wire bytes; with `key`, the tag is the HMAC and the auth flag is set."""
        _common(self.seq, self.session, self.stamp_ns)
        _unit("u", self.u)
        _check_echo(self.echo_seq, self.echo_stamp_ns)
        _controller_id(self.controller_id)
        signed = _SIGNED[FrameType.COMMAND].pack(
            MAGIC, VERSION, FrameType.COMMAND, self.SIZE, _flags(key), self.seq, self.session,
            self.stamp_ns, self.u, self.echo_seq, self.controller_id, self.echo_stamp_ns)
        return _seal(signed, key)

    @classmethod
    def decode(cls, data: bytes, key: bytes | None = None, *,
               verify: bool | None = None) -> Command:
        """Unpack wire bytes (see `decode` for the checks and `key` / `verify`)."""
        frame = decode(data, key, verify=verify)
        if not isinstance(frame, cls):
            raise FrameTypeError(f"expected a COMMAND frame, got {type(frame).__name__.upper()}")
        return frame


class StateEncoder:
    """STATE frames for a loop that sends one every tick: the same bytes as `State.encode`,
    packed into a preallocated buffer with no dataclass and no per-call validation of the
    constants (session, flags). An absent or non-finite optional channel is sent absent (NaN,
    bit clear); `position_m` must be finite (the caller checks: a STATE without a position is
    not sent)."""

    def __init__(self, key: bytes | None, session: int) -> None:
        _u32("session", session)
        key = _check_key(key)
        # The keyed HMAC state, copied per frame: the key's pads are hashed once, not per call.
        self._mac = hmac.new(key, digestmod="sha256") if key is not None else None
        self._session = session
        self._flags = _flags(key)
        self._buf = bytearray(FRAME_SIZES[FrameType.STATE])
        self._view = memoryview(self._buf)
        self._pack = _SIGNED[FrameType.STATE].pack_into
        self._tag_at = len(self._buf) - TRAILER_SIZE

    def encode(self, seq: int, stamp_ns: int, position_m: float, status: int, applied_seq: int,
               owner: int, velocity_m_s: float | None, load_pressure_pa: float | None,
               spool: float | None, valve_applied: float | None) -> bytes:
        channels = 0
        if velocity_m_s is not None and velocity_m_s - velocity_m_s == 0.0:
            channels |= CHANNEL_VELOCITY
        else:
            velocity_m_s = _NAN
        if load_pressure_pa is not None and load_pressure_pa - load_pressure_pa == 0.0:
            channels |= CHANNEL_LOAD_PRESSURE
        else:
            load_pressure_pa = _NAN
        if spool is not None and -U_MAX <= spool <= U_MAX:
            channels |= CHANNEL_SPOOL
        else:
            spool = _NAN
        if valve_applied is not None and -U_MAX <= valve_applied <= U_MAX:
            channels |= CHANNEL_VALVE
        else:
            valve_applied = _NAN
        buf, view, t = self._buf, self._view, self._tag_at
        self._pack(buf, 0, MAGIC, VERSION, FrameType.STATE, len(buf), self._flags, seq,
                   self._session, stamp_ns, position_m, status, applied_seq, channels, owner,
                   velocity_m_s, load_pressure_pa, spool, valve_applied)
        if self._mac is not None:
            mac = self._mac.copy()
            mac.update(view[:t])
            buf[t:t + TAG_SIZE] = mac.digest()[:TAG_SIZE]
        else:
            buf[t:t + TAG_SIZE] = _ZERO_TAG
        _CRC.pack_into(buf, t + TAG_SIZE, zlib.crc32(view[:t + TAG_SIZE]))
        return bytes(buf)


def _controller_id(cid: int) -> None:
    _u32("controller_id", cid)
    if cid == 0:
        raise FrameValueError("controller_id=0 is reserved for 'none'")


def _check_echo(echo_seq: int, echo_stamp_ns: int) -> None:
    _u32("echo_seq", echo_seq)
    if not 0 <= echo_stamp_ns < 1 << 63:
        raise FrameValueError(f"echo_stamp_ns={echo_stamp_ns!r} outside [0, 2**63)")
    if echo_seq == 0 and echo_stamp_ns != 0:
        raise FrameValueError(f"echo_stamp_ns={echo_stamp_ns} without an echo_seq")


@dataclass(frozen=True, slots=True)
class Hello:
    """Session start, both directions (docs/protocol.md, "Session start").

    Parameters
    ----------
    seq, stamp_ns : int
        Sequence number (>= 1) and wall-clock stamp (ns) of the sender.
    role : int
        `ROLE_PLANT` or `ROLE_CONTROLLER`.
    period_ns : int
        The sender's loop period (ns), for the peer's log and sanity checks.
    nonce : int
        64-bit random number of the sender (fresh per session; issue 8's key confirmation).
    proto_min, proto_max : int
        Protocol versions the sender can speak (1, 1 in this version).
    session : int
        The plant announces the session id; a controller sends 0 until it knows it.
    """

    seq: int
    stamp_ns: int
    role: int
    period_ns: int
    nonce: int = 0
    proto_min: int = VERSION
    proto_max: int = VERSION
    session: int = 0

    TYPE: ClassVar[FrameType] = FrameType.HELLO
    SIZE: ClassVar[int] = FRAME_SIZES[FrameType.HELLO]

    def encode(self, key: bytes | None = None) -> bytes:
        """Pack into wire bytes; with `key`, the tag is the HMAC and the auth flag is set."""
        _common(self.seq, self.session, self.stamp_ns)
        _check_hello(self.role, self.proto_min, self.proto_max, self.period_ns, self.nonce)
        signed = _SIGNED[FrameType.HELLO].pack(
            MAGIC, VERSION, FrameType.HELLO, self.SIZE, _flags(key), self.seq, self.session,
            self.stamp_ns, self.role, self.proto_min, self.proto_max, 0, self.period_ns,
            self.nonce)
        return _seal(signed, key)

    @property
    def role_name(self) -> str:
        return _ROLES[self.role]

    @classmethod
    def decode(cls, data: bytes, key: bytes | None = None, *, verify: bool | None = None) -> Hello:
        """Unpack wire bytes (see `decode` for the checks and `key` / `verify`)."""
        frame = decode(data, key, verify=verify)
        if not isinstance(frame, cls):
            raise FrameTypeError(f"expected a HELLO frame, got {type(frame).__name__.upper()}")
        return frame


def _check_hello(role: int, proto_min: int, proto_max: int, period_ns: int, nonce: int) -> None:
    if role not in _ROLES:
        raise FrameValueError(f"role={role!r} is not {ROLE_PLANT} (plant) or "
                              f"{ROLE_CONTROLLER} (controller)")
    if not 1 <= proto_min <= proto_max <= 255:
        raise FrameValueError(f"protocol range [{proto_min}, {proto_max}] is not within [1, 255]")
    if not proto_min <= VERSION <= proto_max:
        raise FrameValueError(f"protocol range [{proto_min}, {proto_max}] excludes the frame's "
                              f"own version {VERSION}")
    if not 0 < period_ns < SEQ_MODULUS:
        raise FrameValueError(f"period_ns={period_ns!r} outside [1, 2**32)")
    if not 0 <= nonce < 1 << 64:
        raise FrameValueError(f"nonce={nonce!r} is not a uint64")


Frame = State | Command | Hello


def encode(frame: Frame, key: bytes | None = None) -> bytes:
    """Pack any frame (same as ``frame.encode(key)``)."""
    return frame.encode(key)


# --- decoding -------------------------------------------------------------------------------

def decode(data: bytes | bytearray | memoryview, key: bytes | None = None, *,
           verify: bool | None = None, session: int | None = None) -> Frame:
    """Decode one frame, rejecting anything malformed.

    Checks, in order: size, magic, version, type, length field, CRC-32, flags and reserved
    bytes, authentication tag, session, then every value against its type's range.

    Parameters
    ----------
    data : bytes-like
        Exactly one frame.
    key : bytes, optional
        Pre-shared session key (>= 16 bytes).
    verify : bool, optional
        Require a valid HMAC tag (default: True when a key is given). Without verification an
        unauthenticated frame must carry an all-zero tag; an authenticated one is accepted
        unchecked.
    session : int, optional
        If given, STATE and COMMAND frames must carry this session id (HELLO is exempt: it is
        how the id is learnt).

    Raises
    ------
    FrameError
        A subclass naming the reason (`FrameError.reason`).
    """
    if key is not None:
        key = _check_key(key)
    if verify is None:
        verify = key is not None
    if verify and key is None:
        raise ConfigError("verify=True needs a session key")
    return _decode(data, _mac(key) if verify else None, session)


def _mac(key: bytes | None) -> hmac.HMAC | None:
    """The keyed HMAC-SHA256 state a verifier copies per frame (the key's pads hashed once)."""
    return hmac.new(key, digestmod="sha256") if key is not None else None


def _decode(data: bytes | bytearray | memoryview, mac: hmac.HMAC | None,
            session: int | None) -> Frame:
    """`decode` with its arguments checked already (a `Decoder` checks them once); `mac` is
    the keyed state of `_mac` when the tag is verified, None when it is not."""
    n = len(data)
    if n < MIN_FRAME_SIZE:
        raise FrameSizeError(f"frame is {n} bytes, shorter than the minimum {MIN_FRAME_SIZE}")
    if data[0:2] != MAGIC:
        raise FrameMagicError(f"bad magic {bytes(data[0:2]).hex()}, expected {MAGIC.hex()}")
    version = data[2]
    if version != VERSION:
        raise FrameVersionError(f"peer speaks protocol version {version}, this side {VERSION}",
                                peer_version=version)
    ftype = data[3]
    size = _LEN_BY_TYPE.get(ftype)
    if size is None:
        raise FrameTypeError(f"unknown frame type {ftype}")
    if n != size:
        raise FrameSizeError(f"{FrameType(ftype).name} frame is {n} bytes, expected {size}")
    (length,) = _LENGTH.unpack_from(data, 4)
    if length != size:
        raise FrameSizeError(f"length field {length} != {FrameType(ftype).name} size {size}")
    (crc,) = _CRC.unpack_from(data, n - 4)
    if zlib.crc32(data[: n - 4]) != crc:
        raise FrameChecksumError(f"CRC-32 mismatch (frame says {crc:#010x})")
    fields = _FULL_BY_TYPE[ftype].unpack(data)
    flags, seq, sess, stamp = fields[4:8]
    tag = fields[-2]
    if flags & ~FLAGS_ALL:
        raise FrameFlagsError(f"unknown flag bits {flags:#06x}")
    if mac is not None:
        if not flags & FLAG_AUTH:
            raise FrameAuthError("frame is not authenticated (auth flag clear)")
        m = mac.copy()
        m.update(data[: n - TRAILER_SIZE])
        if not hmac.compare_digest(m.digest()[:TAG_SIZE], tag):
            raise FrameAuthError("authentication tag does not match the session key")
    elif (tag != _ZERO_TAG) != bool(flags & FLAG_AUTH):  # one encoding per frame
        raise FrameFlagsError("unauthenticated frame with a non-zero tag" if tag != _ZERO_TAG
                              else "auth flag set on an all-zero tag")
    if session is not None and ftype != 3 and sess != session:  # HELLO (3) is exempt
        raise FrameSessionError(f"frame of session {sess:#010x}, expected {session:#010x}")
    if seq == 0:
        raise FrameValueError("seq=0 is reserved for 'none'")
    if stamp < 0:
        raise FrameValueError(f"stamp_ns={stamp} is negative")
    if ftype == 1:  # FrameType.STATE
        return _state_from(fields)
    if ftype == 2:  # FrameType.COMMAND
        return _command_from(fields)
    return _hello_from(fields)


def _opt(name: str, present: int, v: float) -> float | None:
    """An optional channel: finite if its bit is set, NaN (-> None) if clear."""
    if present:
        if v - v != 0.0:  # NaN or ±Inf (cheaper than math.isfinite on the hot path)
            raise FrameValueError(f"{name}={v!r} is not finite")
        return v
    if v == v:
        raise FrameValueError(f"{name}={v!r} is absent (channel bit clear) but not NaN")
    return None


def _state_from(f: tuple) -> State:
    (_, _, _, _, _, seq, sess, stamp, pos, status, applied, channels, owner,
     vel, pres, spool, valve, _, _) = f
    if status & ~STATUS_ALL:
        raise FrameFlagsError(f"unknown status bits {status & ~STATUS_ALL:#x}")
    if channels & ~CHANNEL_ALL:
        raise FrameFlagsError(f"unknown channel bits {channels & ~CHANNEL_ALL:#x}")
    if pos - pos != 0.0:
        raise FrameValueError(f"position_m={pos!r} is not finite")
    vel = _opt("velocity_m_s", channels & CHANNEL_VELOCITY, vel)
    pres = _opt("load_pressure_pa", channels & CHANNEL_LOAD_PRESSURE, pres)
    spool = _opt("spool", channels & CHANNEL_SPOOL, spool)
    valve = _opt("valve_applied", channels & CHANNEL_VALVE, valve)
    if spool is not None and not -U_MAX <= spool <= U_MAX:
        raise FrameValueError(f"spool={spool!r} outside [-{U_MAX}, {U_MAX}]")
    if valve is not None and not -U_MAX <= valve <= U_MAX:
        raise FrameValueError(f"valve_applied={valve!r} outside [-{U_MAX}, {U_MAX}]")
    return State(seq, stamp, pos, status, applied, vel, pres, spool, valve, sess, owner)


def _command_from(f: tuple) -> Command:
    (_, _, _, _, _, seq, sess, stamp, u, echo_seq, cid, echo_stamp, _, _) = f
    # The checks of `_unit`, `_check_echo` and `_controller_id`, inlined: the plant decodes
    # a COMMAND inside its tick. echo_seq and cid are uint32 by the layout already.
    if not -U_MAX <= u <= U_MAX:  # also False for NaN
        raise FrameValueError(f"u={u!r} outside [-{U_MAX}, {U_MAX}]")
    if echo_stamp < 0:
        raise FrameValueError(f"echo_stamp_ns={echo_stamp!r} outside [0, 2**63)")
    if echo_seq == 0 and echo_stamp != 0:
        raise FrameValueError(f"echo_stamp_ns={echo_stamp} without an echo_seq")
    if cid == 0:
        raise FrameValueError("controller_id=0 is reserved for 'none'")
    return Command(seq, stamp, u, echo_seq, echo_stamp, sess, cid)


def _hello_from(f: tuple) -> Hello:
    (_, _, _, _, _, seq, sess, stamp, role, pmin, pmax, reserved, period, nonce, _, _) = f
    if reserved:
        raise FrameFlagsError(f"reserved HELLO field is {reserved:#x}, must be 0")
    _check_hello(role, pmin, pmax, period, nonce)
    return Hello(seq, stamp, role, period, nonce, pmin, pmax, sess)


class Decoder:
    """A `decode` with a key, options and per-reason rejection counters.

    Parameters
    ----------
    key : bytes, optional
        Pre-shared session key (>= 16 bytes).
    verify : bool, optional
        Require a valid tag (default: True when a key is given).
    session : int, optional
        Expected session id (settable later, e.g. once the plant's HELLO arrived).

    Attributes
    ----------
    accepted : int
        Frames decoded.
    rejected : collections.Counter
        Rejections by reason (``FrameError.reason``: "size", "magic", "version", "type",
        "crc", "flags", "auth", "session", "value"). A node counts its own refusals of frames
        that decoded in the same Counter (`PlantStats.rejected` is it): one count each.
    """

    def __init__(self, key: bytes | None = None, *, verify: bool | None = None,
                 session: int | None = None):
        self.key = _check_key(key)
        self.verify = self.key is not None if verify is None else bool(verify)
        if self.verify and self.key is None:
            raise ConfigError("verify=True needs a session key")
        self.session = session
        self._mac = _mac(self.key) if self.verify else None
        self.accepted = 0
        self.rejected: Counter[str] = Counter()

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def decode(self, data: bytes | bytearray | memoryview) -> Frame:
        """Decode one frame; a rejection is counted, then re-raised."""
        try:
            frame = _decode(data, self._mac, self.session)
        except FrameError as e:
            self.rejected[e.reason] += 1
            raise
        self.accepted += 1
        return frame

    def try_decode(self, data: bytes | bytearray | memoryview) -> Frame | None:
        """Decode one frame, or count the rejection and return None."""
        try:
            return self.decode(data)
        except FrameError:
            return None

"""The wire format: round trips, layout, and rejection of anything malformed."""

from __future__ import annotations

import hmac
import math
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
from hil.plant import model
from hil.protocol import wire

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))

u32 = st.integers(1, 2**32 - 1)
u32_0 = st.integers(0, 2**32 - 1)
stamp = st.integers(0, 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
unit = st.floats(-1.0, 1.0, allow_nan=False)
status = st.integers(0, wire.STATUS_ALL).map(lambda s: s & wire.STATUS_ALL)

states = st.builds(
    wire.State, seq=u32, stamp_ns=stamp, position_m=finite, status=status, applied_seq=u32_0,
    velocity_m_s=st.none() | finite, load_pressure_pa=st.none() | finite,
    spool=st.none() | unit, valve_applied=st.none() | unit, session=u32_0, owner=u32_0)
commands = st.one_of(
    st.builds(wire.Command, seq=u32, stamp_ns=stamp, u=unit, echo_seq=u32, echo_stamp_ns=stamp,
              session=u32_0, controller_id=u32),
    st.builds(wire.Command, seq=u32, stamp_ns=stamp, u=unit, session=u32_0))
hellos = st.builds(
    wire.Hello, seq=u32, stamp_ns=stamp, role=st.sampled_from([wire.ROLE_PLANT,
                                                               wire.ROLE_CONTROLLER]),
    period_ns=u32, nonce=st.integers(0, 2**64 - 1), session=u32_0)
frames = st.one_of(states, commands, hellos)
keys = st.none() | st.just(KEY)


def reseal(data: bytes, key: bytes | None = None) -> bytes:
    """Recompute tag and CRC after a deliberate change, so only the field checks can object."""
    signed = data[: -wire.TRAILER_SIZE]
    tag = hmac.digest(key, signed, "sha256")[:16] if key else data[-20:-4]
    body = signed + tag
    return body + struct.pack("<I", zlib.crc32(body))


def patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into("<" + fmt, b, offset, value)
    return reseal(bytes(b))


def offset_of(ftype: wire.FrameType, name: str) -> int:
    return next(o for o, _, _, n in wire.layout(ftype) if n == name)


# --- round trip and layout -----------------------------------------------------------------

@given(frames, keys)
def test_round_trip(frame, key) -> None:
    data = frame.encode(key)
    assert len(data) == frame.SIZE == wire.FRAME_SIZES[frame.TYPE]
    assert wire.decode(data, key) == frame
    assert type(frame).decode(data, key) == frame
    wire.check_framing(data)
    assert wire.frame_length(data[: wire.PREFIX_SIZE]) == len(data)


def test_sizes_and_alignment() -> None:
    assert wire.HEADER_SIZE == 24 and wire.TRAILER_SIZE == 20
    assert wire.FRAME_SIZES == {wire.FrameType.STATE: 100, wire.FrameType.COMMAND: 68,
                                wire.FrameType.HELLO: 60}
    for t in wire.FrameType:
        rows = wire.layout(t)
        assert rows[-1][0] + rows[-1][1] == wire.FRAME_SIZES[t]
        for offset, size, _, _ in rows:  # natural alignment: a C struct needs no packing
            assert offset % min(size, 8) == 0


def test_status_bits_match_the_plant_model() -> None:
    assert wire.STATUS_WATCHDOG == 1 << 0
    assert wire.STATUS_END_STOP_LOW == model.STATUS_END_STOP_LOW == 1 << 1
    assert wire.STATUS_END_STOP_HIGH == model.STATUS_END_STOP_HIGH == 1 << 2
    assert wire.STATUS_PRESSURE_LIMIT == model.STATUS_PRESSURE_LIMIT == 1 << 3
    assert wire.STATUS_DRIVER_FAULT == 1 << 4


def test_header_bytes_are_little_endian() -> None:
    data = wire.Command(0x01020304, 0x1112131415161718, 0.5, session=0xA1A2A3A4).encode()
    assert data[:2] == b"HL" and data[2] == wire.VERSION and data[3] == 2
    assert data[4:6] == (68).to_bytes(2, "little")
    assert data[8:12] == bytes([4, 3, 2, 1])
    assert data[12:16] == bytes([0xA4, 0xA3, 0xA2, 0xA1])
    assert data[16:24] == bytes.fromhex("1817161514131211")
    assert data[-20:-4] == bytes(16)  # no key: all-zero tag, auth flag clear
    assert data[6:8] == b"\0\0"


def test_absent_channels_are_nan_with_their_bit_clear() -> None:
    data = wire.State(1, 0, 0.1, velocity_m_s=0.2).encode()
    off = offset_of(wire.FrameType.STATE, "channels")
    assert struct.unpack_from("<I", data, off)[0] == wire.CHANNEL_VELOCITY
    assert math.isnan(struct.unpack_from("<d", data, offset_of(1, "spool"))[0])


def test_tag_is_truncated_hmac_sha256_over_the_preceding_bytes() -> None:
    data = wire.State(3, 4, 0.05).encode(KEY)
    assert struct.unpack_from("<H", data, 6)[0] == wire.FLAG_AUTH
    assert data[-20:-4] == hmac.digest(KEY, data[:-20], "sha256")[:16]
    assert struct.unpack_from("<I", data, 96)[0] == zlib.crc32(data[:-4])


def test_sequence_arithmetic() -> None:
    assert wire.next_seq(1) == 2
    assert wire.next_seq(2**32 - 1) == 1  # skips 0
    assert wire.seq_newer(2, 1) and not wire.seq_newer(1, 2)
    assert wire.seq_newer(3, 2**32 - 2)  # across the wrap
    assert not wire.seq_newer(5, 5)


# --- encode refuses what decode would reject ----------------------------------------------

@pytest.mark.parametrize("frame", [
    lambda: wire.State(1, 0, math.nan),
    lambda: wire.State(1, 0, math.inf),
    lambda: wire.State(1, 0, 0.0, spool=1.5),
    lambda: wire.State(1, 0, 0.0, valve_applied=-1.01),
    lambda: wire.State(1, 0, 0.0, velocity_m_s=math.nan),
    lambda: wire.State(1, 0, 0.0, status=1 << 9),
    lambda: wire.State(0, 0, 0.0),
    lambda: wire.State(1, -1, 0.0),
    lambda: wire.Command(1, 0, 1.0000001),
    lambda: wire.Command(1, 0, math.nan),
    lambda: wire.Command(1, 0, 0.0, echo_seq=0, echo_stamp_ns=5),
    lambda: wire.Hello(1, 0, role=7, period_ns=1),
    lambda: wire.Hello(1, 0, role=1, period_ns=0),
    lambda: wire.Hello(1, 0, role=1, period_ns=1, proto_min=2, proto_max=3),
])
def test_encode_rejects_invalid_values(frame) -> None:
    with pytest.raises(FrameValueError):
        frame().encode()


def test_short_keys_are_refused() -> None:
    with pytest.raises(ConfigError, match="16 bytes"):
        wire.State(1, 0, 0.0).encode(b"short")
    with pytest.raises(ConfigError, match="16 bytes"):
        wire.Decoder(b"short")
    with pytest.raises(ConfigError, match="needs a session key"):
        wire.Decoder(verify=True)


# --- decode rejects, with the right reason -------------------------------------------------

STATE = wire.State(7, 1_700_000_000_000_000_000, 0.1, wire.STATUS_WATCHDOG, 6, 0.01, 2e6,
                   0.2, 0.25, session=0x1234)
GOOD = STATE.encode()


@pytest.mark.parametrize(("data", "error"), [
    (b"", FrameSizeError),
    (GOOD[:50], FrameSizeError),
    (GOOD + b"\0", FrameSizeError),
    (b"XX" + GOOD[2:], FrameMagicError),
    (GOOD[:2] + b"\x02" + GOOD[3:], FrameVersionError),
    (GOOD[:3] + b"\x09" + GOOD[4:], FrameTypeError),
    (GOOD[:3] + b"\x02" + GOOD[4:], FrameSizeError),  # says COMMAND, is STATE-sized
    (GOOD[:-1] + bytes([GOOD[-1] ^ 1]), FrameChecksumError),
    (GOOD[:30] + bytes([GOOD[30] ^ 0x40]) + GOOD[31:], FrameChecksumError),
    (patch(GOOD, 4, "H", 99), FrameSizeError),
    (patch(GOOD, 6, "H", 1 << 3), FrameFlagsError),
    (reseal(GOOD[:80] + b"\x01" * 16 + GOOD[96:]), FrameFlagsError),  # non-zero tag, no auth
    (patch(GOOD, 8, "I", 0), FrameValueError),
    (patch(GOOD, 16, "q", -5), FrameValueError),
    (patch(GOOD, 24, "d", math.nan), FrameValueError),
    (patch(GOOD, 24, "d", -math.inf), FrameValueError),
    (patch(GOOD, 32, "I", 1 << 7), FrameFlagsError),
    (patch(GOOD, 40, "I", 1 << 5), FrameFlagsError),
    (patch(GOOD, 48, "d", math.inf), FrameValueError),  # present channel must be finite
    (patch(patch(GOOD, 40, "I", 0), 48, "d", 0.5), FrameValueError),  # absent must be NaN
    (patch(GOOD, 64, "d", 1.5), FrameValueError),
    (patch(GOOD, 72, "d", -2.0), FrameValueError),
])
def test_malformed_state_is_rejected(data, error) -> None:
    with pytest.raises(error):
        wire.decode(data)
    dec = wire.Decoder()
    assert dec.try_decode(data) is None
    assert dec.rejected == {error.reason: 1} and dec.accepted == 0
    with pytest.raises(error):  # the decoder's decode raises what it counted
        dec.decode(data)
    assert dec.rejected == {error.reason: 2}


CMD = wire.Command(9, 1_700_000_000_000_000_001, -0.25, 7, 1_700_000_000_000_000_000, 0x1234)


@pytest.mark.parametrize(("offset", "fmt", "value", "error"), [
    (24, "d", 1.5, FrameValueError),
    (24, "d", math.nan, FrameValueError),
    (24, "d", math.inf, FrameValueError),
    (36, "I", 0, FrameValueError),  # controller_id 0 means "none": not a sender
    (40, "q", -1, FrameValueError),
])
def test_malformed_command_is_rejected(offset, fmt, value, error) -> None:
    with pytest.raises(error):
        wire.decode(patch(CMD.encode(), offset, fmt, value))


def test_owner_and_controller_id_travel() -> None:
    cmd = wire.Command(9, 5, 0.5, controller_id=0xC0FFEE01)
    assert wire.decode(cmd.encode()).controller_id == 0xC0FFEE01
    state = wire.State(1, 5, 0.1, owner=0xC0FFEE01)
    assert wire.decode(state.encode()).owner == 0xC0FFEE01
    with pytest.raises(FrameValueError):
        wire.Command(9, 5, 0.5, controller_id=0).encode()
    with pytest.raises(FrameValueError):
        wire.State(1, 5, 0.1, owner=1 << 32).encode()


def test_command_echo_without_seq_is_rejected() -> None:
    data = patch(CMD.encode(), 32, "I", 0)
    with pytest.raises(FrameValueError, match="without an echo_seq"):
        wire.decode(data)


@pytest.mark.parametrize(("offset", "fmt", "value"), [
    (24, "B", 0), (24, "B", 3), (25, "B", 2), (26, "B", 0), (27, "B", 1), (28, "I", 0)])
def test_malformed_hello_is_rejected(offset, fmt, value) -> None:
    data = patch(wire.Hello(1, 2, wire.ROLE_PLANT, 500_000, 42).encode(), offset, fmt, value)
    with pytest.raises((FrameValueError, FrameFlagsError)):
        wire.decode(data)


def test_version_error_names_the_peer_version() -> None:
    with pytest.raises(FrameVersionError, match="version 2") as info:
        wire.decode(GOOD[:2] + b"\x02" + GOOD[3:])
    assert info.value.peer_version == 2


def test_typed_decode_rejects_the_other_type() -> None:
    with pytest.raises(FrameTypeError, match="COMMAND"):
        wire.Command.decode(GOOD)
    with pytest.raises(FrameTypeError, match="HELLO"):
        wire.Hello.decode(CMD.encode())


def test_every_frame_error_derives_from_value_error() -> None:
    with pytest.raises(ValueError):
        wire.decode(b"junk")


# --- authentication and session --------------------------------------------------------------

def test_verification_requires_the_right_key() -> None:
    signed = STATE.encode(KEY)
    assert wire.Decoder(KEY).decode(signed) == STATE
    dec = wire.Decoder(KEY)
    for data in (STATE.encode(), STATE.encode(OTHER_KEY)):
        with pytest.raises(FrameAuthError):
            dec.decode(data)
    assert dec.rejected == {"auth": 2}


def test_tampered_signed_frame_with_fixed_crc_fails_authentication() -> None:
    # A rogue that knows the protocol but not the key moves u and recomputes the CRC.
    data = bytearray(wire.Command(3, 4, 0.0, session=5).encode(KEY))
    struct.pack_into("<d", data, 24, 1.0)
    data[-4:] = struct.pack("<I", zlib.crc32(bytes(data[:-4])))
    with pytest.raises(FrameAuthError):
        wire.Decoder(KEY).decode(bytes(data))


def test_without_verification_a_signed_frame_is_accepted_unchecked() -> None:
    assert wire.Decoder().decode(STATE.encode(KEY)) == STATE
    assert wire.Decoder(KEY, verify=False).decode(STATE.encode()) == STATE


def test_session_filter_exempts_hello() -> None:
    dec = wire.Decoder(session=0x1234)
    assert dec.decode(GOOD) == STATE
    with pytest.raises(FrameSessionError):
        dec.decode(wire.State(1, 0, 0.0, session=0x9999).encode())
    hello = wire.Hello(1, 0, wire.ROLE_CONTROLLER, 10_000_000, session=0)
    assert dec.decode(hello.encode()) == hello
    assert dec.accepted == 2 and dec.rejected == {"session": 1}


# --- properties: anything but the exact bytes is rejected -------------------------------------

@settings(max_examples=300)
@given(frames, keys, st.data())
def test_any_mutation_is_rejected(frame, key, data) -> None:
    good = frame.encode(key)
    i = data.draw(st.integers(0, len(good) - 1), label="offset")
    k = data.draw(st.integers(1, min(8, len(good) - i)), label="bytes")
    new = data.draw(st.binary(min_size=k, max_size=k), label="value")
    bad = good[:i] + new + good[i + k:]
    if bad == good:
        return
    dec = wire.Decoder(key) if key else wire.Decoder()
    with pytest.raises(FrameError):
        dec.decode(bad)
    assert dec.rejected_total == 1


@given(frames, keys, st.integers(0, 200), st.binary(max_size=64))
def test_truncation_and_extension_are_rejected(frame, key, cut, extra) -> None:
    good = frame.encode(key)
    candidates = [good[: max(0, len(good) - 1 - cut)]]
    if extra:
        candidates.append(good + extra)
    for bad in candidates:
        with pytest.raises(FrameSizeError):
            wire.decode(bad, key)


@settings(max_examples=500)
@given(st.binary(max_size=wire.MAX_FRAME_SIZE))
def test_random_bytes_never_crash_the_decoder(data) -> None:
    dec = wire.Decoder()
    assert dec.try_decode(data) is None or dec.accepted == 1
    assert dec.accepted + dec.rejected_total == 1


@given(frames, st.data())
def test_field_mutations_with_a_valid_crc_decode_only_to_a_different_frame(frame, data) -> None:
    # With tag and CRC recomputed only the field checks stand guard: whatever they let through
    # must decode to a different frame, except for the two float encodings that mean the same:
    # the sign of a zero, and the payload of the NaN in an absent channel (MATLAB writes NaN as
    # 0xfff8..., C as 0x7ff8...: both are accepted).
    good = frame.encode()
    i = data.draw(st.integers(0, len(good) - wire.TRAILER_SIZE - 1))
    v = data.draw(st.integers(0, 255).filter(lambda v: v != good[i]))
    bad = reseal(good[:i] + bytes([v]) + good[i + 1:])
    try:
        other = wire.decode(bad)
    except FrameError:
        return
    if other == frame:
        offset, size, ctype, name = next(r for r in wire.layout(frame.TYPE)
                                         if r[0] <= i < r[0] + r[1])
        assert ctype == "double"
        assert getattr(frame, name) in (0.0, None), (name, getattr(frame, name))


def test_framing_helpers() -> None:
    with pytest.raises(FrameMagicError):
        wire.frame_length(b"XX\x01\x01d\x00")
    with pytest.raises(FrameSizeError):
        wire.frame_length(b"HL\x01\x01\x05\x00")  # below the minimum
    with pytest.raises(FrameSizeError):
        wire.frame_length(b"HL\x01\x01\xff\xff")  # above MAX_FRAME_SIZE
    with pytest.raises(FrameSizeError):
        wire.frame_length(b"HL\x01")
    with pytest.raises(FrameSizeError):
        wire.check_framing(GOOD[:-1])
    # Framing is version-independent: a v2 frame is still delimited (and then rejected).
    assert wire.frame_length(b"HL\x02\x07" + (64).to_bytes(2, "little")) == 64


def test_crc_is_the_common_crc32_the_docs_describe() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926
    data = wire.Hello(1, 0, wire.ROLE_PLANT, 500_000).encode()
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])


def test_wire_and_transports_do_not_load_the_plant_model() -> None:
    # The controller imports these; docs/architecture.md forbids it the plant model.
    import subprocess
    import sys

    code = ("import sys, hil.protocol.wire, hil.link, hil.link.tcp, hil.link.zenoh_link, "
            "hil.link.loopback\n"
            "print(sorted(m for m in sys.modules if m.startswith('hil.plant')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60).stdout.strip()
    assert out == "[]"

"""Frame helpers of the kit: patching and resealing bad frames, and reading what the target
sends (every frame decoded and classified, for P-1 to P-5 and the role checks)."""

from __future__ import annotations

import hmac
import math
import os
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hil.conformance.links import Arrival
from hil.conformance.report import Report
from hil.core.errors import FrameError, FrameFlagsError
from hil.protocol import wire

RING = 1 << 14  # the plant's echo ring (P-17): an echo off by this lands in the same slot


def d(x: float) -> bytes:
    return struct.pack("<d", x)


def u32(x: int) -> bytes:
    return struct.pack("<I", x)


def reseal(data: bytes | bytearray, key: bytes | None) -> bytes:
    """Recompute the tag (with `key`: the HMAC, FLAG_AUTH set) and the CRC of a patched frame,
    so that the check under test is the one that sees the patch."""
    b = bytearray(data)
    n = len(b)
    if key is not None:
        b[6] |= wire.FLAG_AUTH
        b[n - 20:n - 4] = hmac.digest(key, bytes(b[:n - 20]), "sha256")[:16]
    b[n - 4:] = u32(zlib.crc32(bytes(b[:n - 4])))
    return bytes(b)


def patch(data: bytes, field_name: str, value: bytes, key: bytes | None) -> bytes:
    """`data` with one field overwritten (by `wire.layout`), resealed."""
    ftype = wire.FrameType(data[3])
    offset, size, _, _ = next(r for r in wire.layout(ftype) if r[3] == field_name)
    assert len(value) == size
    b = bytearray(data)
    b[offset:offset + size] = value
    return reseal(b, key)


def resize(data: bytes, n: int, key: bytes | None) -> bytes:
    """The frame's signed part cut or zero-padded so that the whole frame is `n` bytes, its
    length field saying so: delimited correctly, the wrong size for its type (P-11)."""
    signed = bytearray(data[:len(data) - wire.TRAILER_SIZE])
    body = n - wire.TRAILER_SIZE
    signed = signed[:body] + bytes(max(0, body - len(signed)))
    signed[4:6] = struct.pack("<H", n)
    return reseal(bytes(signed) + bytes(wire.TRAILER_SIZE), key)


def random_key() -> bytes:
    return os.urandom(32)


def pct(values: list[float] | np.ndarray, q: float) -> float:
    a = np.asarray(values, dtype=float)
    return float(np.percentile(a, q)) if a.size else math.nan


@dataclass
class Incoming:
    """Every frame the target sent, decoded with the kit's key (verified when there is one)."""

    key: bytes | None
    frames: list[tuple[Arrival, wire.Frame]] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)
    examples: dict[str, str] = field(default_factory=dict)
    rejected_raw: list[tuple[Arrival, str, bytes]] = field(default_factory=list)
    signed_without_key = 0

    def __post_init__(self) -> None:
        self.decoder = wire.Decoder(self.key)
        # every arrival in order: (arrival, the frame or None, the rejection reason or None)
        self.log: list[tuple[Arrival, wire.Frame | None, str | None]] = []

    def take(self, a: Arrival) -> wire.Frame | None:
        try:
            frame = self.decoder.decode(a.data)
        except FrameError as e:
            reason = e.reason
            if isinstance(e, FrameFlagsError) and len(a.data) >= 8 and \
                    not struct.unpack_from("<H", a.data, 6)[0] & ~wire.FLAG_AUTH and \
                    "tag" in str(e):
                reason = "tag"  # the tag and FLAG_AUTH disagree: P-4, not a reserved bit
            self.rejected[reason] += 1
            self.examples.setdefault(reason, str(e))
            self.rejected_raw.append((a, reason, a.data))
            self.log.append((a, None, reason))
            return None
        if self.key is None and len(a.data) >= 8 and a.data[6] & wire.FLAG_AUTH:
            self.signed_without_key += 1
        self.frames.append((a, frame))
        self.log.append((a, frame, None))
        return frame

    def of(self, cls: type) -> list[tuple[Arrival, wire.Frame]]:
        return [(a, f) for a, f in self.frames if isinstance(f, cls)]

    def headers(self, ftype: wire.FrameType) -> list[tuple[Arrival, int, int]]:
        """(arrival, seq, stamp) of every frame of `ftype`, in arrival order: the decoded ones
        and those refused for a value in their body (their header is sound, P-2 counts it)."""
        size = wire.FRAME_SIZES[ftype]
        out = []
        for a, f, reason in self.log:
            if f is not None and f.TYPE == ftype:
                out.append((a, f.seq, f.stamp_ns))
            elif reason == "value" and len(a.data) == size and a.data[3] == ftype:
                seq, _, stamp = struct.unpack_from("<IIq", a.data, 8)
                out.append((a, seq, stamp))
        return out


def judge_sending(report: Report, inc: Incoming, garbage_runs: int, expected: tuple[type, ...],
                  value_clause: str = "P-1") -> None:
    """P-1, P-4 and P-5 from everything the target sent; a frame the decoder refused for its
    values counts under `value_clause` (P-29 for a controller's COMMAND, whose `u` that is)."""
    n = len(inc.frames) + sum(inc.rejected.values())
    kinds = Counter(type(f).__name__.upper() for _, f in inc.frames)
    wrong = {k: v for k, v in kinds.items() if k not in {c.__name__.upper() for c in expected}}
    layout = {r: c for r, c in inc.rejected.items()
              if r in ("size", "magic", "version", "type", "flags")}
    if value_clause == "P-1" and inc.rejected.get("value"):
        layout["value"] = inc.rejected["value"]
    bad = []
    if layout:
        bad.append(f"refused {dict(layout)} ({'; '.join(inc.examples[r] for r in layout)})")
    if wrong:
        bad.append(f"frames of a type this role does not send: {wrong}")
    if garbage_runs:
        bad.append(f"{garbage_runs} run(s) of bytes that are no frame in the stream")
    report.check("P-1", not bad and n > 0,
                 "; ".join(bad) if bad else f"{n} frames, every one well laid out "
                                            f"({dict(kinds)})")
    auth = inc.rejected.get("auth", 0) + inc.rejected.get("tag", 0)
    if inc.signed_without_key:
        report.check("P-4", False, f"{inc.signed_without_key} frames signed (FLAG_AUTH) but the "
                                   "kit was given no key (--key-file / HIL_KEY)")
    elif auth:
        why = "; ".join(inc.examples[r] for r in ("auth", "tag") if r in inc.examples)
        report.check("P-4", False, f"{auth} of {n} frames with a bad tag ({why})")
    else:
        report.check("P-4", n > 0, f"{n} frames, " + (
            "every tag the HMAC of the session key" if inc.key else
            "FLAG_AUTH clear and a zero tag in each (no key)"))
    crc = inc.rejected.get("crc", 0)
    report.check("P-5", crc == 0 and n > 0,
                 f"{crc} of {n} frames with a bad CRC" if crc else f"{n} frames, every CRC right")


def judge_seqs(report: Report, frames: list[tuple[Arrival, int, int]], what: str,
               lossless: bool, hellos: list[tuple[Arrival, wire.Frame]]) -> None:
    """P-2 (each type counted on its own, +1 each) and P-3 (ns stamps that grow) for the
    frames of one type, (arrival, seq, stamp) in arrival order (`Incoming.headers`)."""
    steps = gaps = back = zero = 0
    for (pa, pseq, _), (a, seq, _) in zip(frames, frames[1:], strict=False):
        if seq == wire.next_seq(pseq):
            steps += 1
        elif wire.seq_newer(seq, pseq):
            gaps += pa.conn == a.conn
        else:
            back += 1
    zero = sum(1 for _, seq, _ in frames if seq == 0)
    bad = back or zero or (lossless and gaps)
    text = (f"{what} seq +1 {steps} times, {gaps} gap(s)"
            + (" over zenoh (may be losses)" if gaps and not lossless else "")
            + f", {back} step(s) back")
    hseq = [f.seq for _, f in hellos]
    hbad = sum(1 for a, b in zip(hseq, hseq[1:], strict=False) if not wire.seq_newer(b, a))
    if hellos:
        text += f"; HELLO seqs {hseq[:6]}{'...' if len(hseq) > 6 else ''} on their own counter"
    report.check("P-2", not bad and not hbad and steps > 0,
                 text + (f", {hbad} HELLO seq(s) not newer" if hbad else ""))
    # P-3: stamps strictly grow, and advance at 1 ns per ns of the kit's clock
    stamps = [stamp for _, _, stamp in frames]
    back_s = sum(1 for a, b in zip(stamps, stamps[1:], strict=False) if b <= a)
    if len(frames) < 2:
        report.check("P-3", None, f"fewer than two {what}s")
        return
    (a0, _, s0), (a1, _, s1) = frames[0], frames[-1]
    span = (a1.mono_ns - a0.mono_ns) / 1e9
    if span < 0.5:
        report.check("P-3", back_s == 0, f"{back_s} {what} stamps not later than the one "
                                         "before; too short a run to check the unit")
        return
    rate = (s1 - s0) / (a1.mono_ns - a0.mono_ns)
    report.check("P-3", back_s == 0 and 0.95 <= rate <= 1.05,
                 f"{back_s} {what} stamps not later than the one before; stamps advance "
                 f"{rate:.4f} ns per ns of the kit's clock over {span:.1f} s (want 1: ns)")

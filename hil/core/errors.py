"""Exception root of the stack.

Every error raised on purpose derives from `HilError` *and* from the built-in it behaves
like, so callers can catch either (`except ValueError` keeps working).
"""

from __future__ import annotations


class HilError(Exception):
    """Root of every error this stack raises on purpose."""


class ConfigError(HilError, ValueError):
    """A configuration or parameter file, flag or environment variable is wrong."""


class DesignError(HilError, ValueError):
    """The design method cannot produce an answer for this plant or these settings."""


class InfeasibleDesignError(DesignError):
    """No controller of the requested form meets the constraint."""


class FrameError(HilError, ValueError):
    """A received wire frame is malformed (size, magic, version, type, checksum, value).

    Each subclass names one reason; `reason` is the key of the decoder's rejection counter.
    """

    reason = "malformed"


class FrameSizeError(FrameError):
    """The frame is shorter or longer than its type (or its own length field) says."""

    reason = "size"


class FrameMagicError(FrameError):
    """The frame does not start with the protocol's magic bytes."""

    reason = "magic"


class FrameVersionError(FrameError):
    """The frame speaks another protocol version; `peer_version` says which."""

    reason = "version"

    def __init__(self, message: str, peer_version: int):
        super().__init__(message)
        self.peer_version = peer_version


class FrameTypeError(FrameError):
    """The frame type byte is unknown (or not the type the caller expected)."""

    reason = "type"


class FrameChecksumError(FrameError):
    """The CRC-32 over the frame does not match: the bytes were damaged."""

    reason = "crc"


class FrameAuthError(FrameError):
    """The authentication tag is missing or wrong (the sender does not hold the key)."""

    reason = "auth"


class FrameFlagsError(FrameError):
    """Unknown flag or channel bits, or reserved bytes that are not zero."""

    reason = "flags"


class FrameSessionError(FrameError):
    """The frame belongs to another session (a stale peer or a replay)."""

    reason = "session"


class FrameValueError(FrameError):
    """A field is non-finite or outside the range its type defines."""

    reason = "value"


class TransportError(HilError, ConnectionError):
    """A transport could not be opened, or its peer went away."""


class HilTimeoutError(HilError, TimeoutError):
    """Something expected did not arrive in time."""


class RecordingError(HilError, OSError):
    """A recording could not be written, read or recovered."""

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
    """A received wire frame is malformed (size, magic, version, type, checksum, value)."""


class TransportError(HilError, ConnectionError):
    """A transport could not be opened, or its peer went away."""


class HilTimeoutError(HilError, TimeoutError):
    """Something expected did not arrive in time."""


class RecordingError(HilError, OSError):
    """A recording could not be written, read or recovered."""

"""Recording to MCAP: the topics and their schemas, the non-blocking recorder, reading back,
and recovering files whose writer was killed. See docs/recording.md."""

from __future__ import annotations

from hil.recording.read import RecordedMessage, iter_messages, read_metadata
from hil.recording.recorder import Recorder, RecorderStats, install_signal_handlers
from hil.recording.recover import RecoveryReport, recover
from hil.recording.topics import TOPICS, validate_message

__all__ = [
    "TOPICS",
    "RecordedMessage",
    "Recorder",
    "RecorderStats",
    "RecoveryReport",
    "install_signal_handlers",
    "iter_messages",
    "read_metadata",
    "recover",
    "validate_message",
]

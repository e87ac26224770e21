"""The session key and its policy (docs/protocol.md, "Authentication"): where it comes from,
how it is checked, and the refusal to run unauthenticated on an endpoint beyond localhost."""

from __future__ import annotations

import ipaddress
import logging
from pathlib import Path

from hil.core.errors import ConfigError
from hil.session.config import SessionConfig

__all__ = ["session_key", "parse_key", "node_key"]

log = logging.getLogger(__name__)


def session_key(session: SessionConfig) -> bytes | None:
    """The pre-shared session key (hex in `session.key` or in the file `session.key_file`),
    None when authentication is off (docs/protocol.md, "Authentication")."""
    text, where = session["session.key"].strip(), "session.key"
    path = session["session.key_file"].strip()
    if text and path:
        raise ConfigError("give session.key or session.key_file, not both")
    if path:
        where = f"session.key_file {path}"
        try:
            text = Path(path).read_text().strip()
        except OSError as e:
            raise ConfigError(f"cannot read {where}: {e.strerror}") from None
        if not text:
            raise ConfigError(f"{where} is empty")
    return parse_key(text, where)


def parse_key(text: str, where: str) -> bytes | None:
    """A session key from its hex text (None for none); `where` names its source in errors."""
    if not text:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ConfigError(f"{where} must be hex (e.g. `openssl rand -hex 32`)") from None
    if len(key) < 16:
        raise ConfigError(f"{where} must be at least 16 bytes, got {len(key)}")
    return key


def node_key(session: SessionConfig, node: str, endpoint: str | None) -> bytes | None:
    """A node's session key, checked and announced: no key on an endpoint beyond localhost
    is refused (a hydraulic cylinder must not obey anybody on the network) unless
    `session.insecure` says so, and the log says whether frames are authenticated."""
    key = session_key(session)
    if key is None:
        _exposure(session, endpoint)
        log.warning("%s: no session key, frames are not authenticated (docs/protocol.md, "
                    "Authentication)", node)
    else:
        log.info("%s: frames signed and verified with the session key", node)
    return key


def _exposure(session: SessionConfig, endpoint: str | None) -> None:
    if session["session.insecure"] or not endpoint:
        return
    for ep in str(endpoint).split(","):
        host = ep.strip().removeprefix("tcp/").rpartition(":")[0].strip("[]")
        try:
            local = host == "localhost" or ipaddress.ip_address(host).is_loopback
        except ValueError:
            local = False  # a host name: assume it is reachable from elsewhere
        if not local:
            raise ConfigError(f"{ep.strip()} is reachable beyond this machine and no session "
                              f"key is set: set HIL_KEY (`openssl rand -hex 32`, the same on "
                              f"both nodes) or HIL_KEY_FILE, or HIL_INSECURE=1 to run "
                              f"unauthenticated anyway")

"""Transports that carry wire frames between plant and controller (see `base`).

``open_link("tcp" | "zenoh" | "loopback" | plug-in, role, listen=..., connect=..., **options)``;
`hil.link.relay.Relay` joins two of them through a release queue (netem).
"""

from __future__ import annotations

from hil.link.base import (
    BUILTIN,
    DEFAULT_PREFIX,
    ENTRY_POINT_GROUP,
    ROLES,
    Inbox,
    Link,
    LinkCounters,
    OnFrame,
    available,
    free_tcp_port,
    get_link_class,
    open_link,
    parse_host_port,
)

__all__ = ["BUILTIN", "DEFAULT_PREFIX", "ENTRY_POINT_GROUP", "ROLES", "Inbox", "Link",
           "LinkCounters", "OnFrame", "available", "free_tcp_port", "get_link_class", "open_link",
           "parse_host_port"]

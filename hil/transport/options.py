"""The transport flags every node shares, with environment-variable defaults (docker-compose).

``--transport {tcp,zenoh,...} --listen ENDPOINT --connect ENDPOINT --zenoh-mode MODE
--prefix KEY``; each defaults to ``HIL_TRANSPORT``, ``HIL_LISTEN``, ``HIL_CONNECT``,
``HIL_ZENOH_MODE``, ``HIL_PREFIX`` when set. `--listen` / `--connect` may repeat (zenoh takes
several endpoints); in the environment, separate several with commas. TCP endpoints are
``HOST:PORT``, zenoh endpoints ``tcp/HOST:PORT``.

A node does::

    add_link_arguments(parser)
    ...
    link = open_link_from_args(args, role="plant")
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from typing import Any

from hil.errors import ConfigError
from hil.transport.base import DEFAULT_PREFIX, Link, available, open_link

ENV = {"transport": "HIL_TRANSPORT", "listen": "HIL_LISTEN", "connect": "HIL_CONNECT",
       "zenoh_mode": "HIL_ZENOH_MODE", "prefix": "HIL_PREFIX"}
DEFAULT_TRANSPORT = "tcp"


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared transport flags to `parser` (defaults resolved later, from the env)."""
    g = parser.add_argument_group("transport")
    g.add_argument("--transport", metavar="NAME",
                   help=f"transport: {', '.join(available())} (env {ENV['transport']}, "
                        f"default {DEFAULT_TRANSPORT})")
    g.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="endpoint to listen on: HOST:PORT (tcp), tcp/HOST:PORT (zenoh); "
                        f"repeatable (env {ENV['listen']}, comma-separated)")
    g.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help=f"endpoint to connect to; repeatable (env {ENV['connect']})")
    g.add_argument("--zenoh-mode", choices=("peer", "client"),
                   help=f"zenoh session mode (env {ENV['zenoh_mode']}, default peer)")
    g.add_argument("--prefix", metavar="KEY",
                   help=f"zenoh key prefix of the session (env {ENV['prefix']}, "
                        f"default {DEFAULT_PREFIX})")


def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def link_settings(args: argparse.Namespace, env: Mapping[str, str] | None = None
                  ) -> tuple[str, dict[str, Any]]:
    """Resolve flags over environment over defaults: ``(transport, open_link keywords)``."""
    env = os.environ if env is None else env
    transport = args.transport or env.get(ENV["transport"]) or DEFAULT_TRANSPORT
    if transport not in available():
        raise ConfigError(f"transport {transport!r} (from --transport or {ENV['transport']}) "
                          f"is not one of {', '.join(available())}")
    kw: dict[str, Any] = {}
    for name in ("listen", "connect"):
        value = getattr(args, name) or _split(env.get(ENV[name], ""))
        if value:
            kw[name] = value if transport == "zenoh" or len(value) > 1 else value[0]
    mode = args.zenoh_mode or env.get(ENV["zenoh_mode"])
    prefix = args.prefix or env.get(ENV["prefix"])
    if transport == "zenoh":
        if mode:
            kw["mode"] = mode
        if prefix:
            kw["prefix"] = prefix
    elif args.zenoh_mode or args.prefix:
        raise ConfigError(f"--zenoh-mode and --prefix apply to the zenoh transport, not "
                          f"{transport!r}")
    return transport, kw


def open_link_from_args(args: argparse.Namespace, role: str,
                        env: Mapping[str, str] | None = None, **options: Any) -> Link:
    """`open_link` with the settings `add_link_arguments` parsed (plus extra `options`)."""
    transport, kw = link_settings(args, env)
    return open_link(transport, role, **kw, **options)

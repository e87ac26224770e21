"""The control interface: line-oriented JSON over TCP on localhost.

Each request is one JSON object on one line; each reply is one line,
``{"ok": true, "config": {...}}`` or ``{"ok": false, "error": "..."}``. Keys (any together):
``delay``, ``loss``, ``order``, ``split`` (specs as on the command line), ``partition_s``
(drop everything for that many seconds), ``get`` (just reply with the configuration). Every
change is logged and recorded as an ``/events`` message of kind ``config_change``.
"""

from __future__ import annotations

import json
import logging
import socket
import socketserver
import threading
from typing import Any

from hil.core.errors import ConfigError, HilError, TransportError
from hil.link import parse_host_port
from netem.core import NetemCore

log = logging.getLogger("netem")

_LOCAL = {"127.0.0.1", "localhost", "::1"}
_MAX_LINE = 65536


def _local_address(endpoint: str) -> tuple[str, int]:
    host, port = parse_host_port(endpoint, what="netem control endpoint")
    if host not in _LOCAL:
        raise ConfigError(f"netem control endpoint {endpoint!r} must be on localhost "
                          f"(127.0.0.1, ::1): it changes the link unauthenticated")
    return host, port


def handle_line(core: NetemCore, line: bytes) -> dict[str, Any]:
    """One request line to its reply (never raises for bad input)."""
    try:
        message = json.loads(line)
    except ValueError as e:
        return {"ok": False, "error": f"not JSON: {e}"}
    try:
        return {"ok": True, "config": core.apply(message)}
    except HilError as e:
        return {"ok": False, "error": str(e)}


class ControlServer:
    """Serves the control protocol for one `NetemCore` on a background thread."""

    def __init__(self, core: NetemCore, endpoint: str) -> None:
        host, port = _local_address(endpoint)
        shim = core

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                while True:
                    line = self.rfile.readline(_MAX_LINE)
                    if not line:
                        return
                    if not line.strip():
                        continue
                    reply = handle_line(shim, line)
                    self.wfile.write((json.dumps(reply) + "\n").encode())

        family = socket.AF_INET6 if ":" in host else socket.AF_INET

        class Server(socketserver.ThreadingTCPServer):
            address_family = family
            allow_reuse_address = True
            daemon_threads = True

        try:
            self._server = Server((host, port), Handler)
        except OSError as e:
            raise TransportError(f"netem control cannot listen on {endpoint}: {e}") from e
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="netem-control")

    @property
    def endpoint(self) -> str:
        host, port = self._server.server_address[:2]
        return f"{host}:{port}"

    def start(self) -> ControlServer:
        self._thread.start()
        log.warning("netem: control interface on %s", self.endpoint)
        return self

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()


def send_control(endpoint: str, message: dict[str, Any] | str,
                 timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one control request to a running shim and return its reply.

    Raises
    ------
    TransportError
        The shim cannot be reached or did not answer.
    """
    host, port = _local_address(endpoint)
    text = message if isinstance(message, str) else json.dumps(message)
    if "\n" in text.strip():
        raise ConfigError("a control request is one line of JSON")
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(text.strip().encode() + b"\n")
            with s.makefile("rb") as f:
                reply = f.readline(_MAX_LINE)
    except OSError as e:
        raise TransportError(f"netem control at {endpoint}: {e}") from e
    if not reply:
        raise TransportError(f"netem control at {endpoint} closed without a reply")
    return json.loads(reply)

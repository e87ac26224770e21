"""The flags every node takes (`hil plant`, `hil controller`, `hil netem`), as configuration
keys, and what a node does with its run-time flags (status lines, health file, linger)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hil.session.config import SessionConfig

__all__ = ["add_node_arguments", "node_overrides", "status_sink", "run_duration"]


def add_node_arguments(parser: Any) -> None:
    """The flags every node takes; `node_overrides` maps them onto configuration keys."""
    parser.add_argument("--config", help="session TOML")
    parser.add_argument("--transport", help="link transport: tcp, zenoh or an installed "
                                            "plug-in (default zenoh; $HIL_TRANSPORT)")
    parser.add_argument("--listen", help="endpoint to listen on (tcp HOST:PORT, zenoh "
                                         "tcp/HOST:PORT, or tls/HOST:PORT with "
                                         "link.zenoh_tls_*)")
    parser.add_argument("--connect", help="endpoint to connect to")
    parser.add_argument("--duration", type=float, help="seconds to run; 0 = until stopped")
    parser.add_argument("--record", help="MCAP file to record to")
    parser.add_argument("--prefix", help="zenoh key prefix of the session")
    parser.add_argument("--zenoh-mode", choices=["peer", "client"],
                        help="zenoh session mode (client: to a router at --connect)")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--scenario", help="one of the paper's experiments: paper-ethernet, "
                                           "paper-wifi, paper-wifi-fsp (docs/scenarios.md)")
    parser.add_argument("--status", action="store_true",
                        help="print a JSON status line to stdout every 0.25 s (`hil lab`)")
    parser.add_argument("--health-file", help="touch this file with every status (for "
                                              "container healthchecks)")
    parser.add_argument("--linger", type=float, default=0.0, metavar="S",
                        help="run S seconds longer than the session duration (when that is "
                             "> 0): compose starts the nodes one after another and lets the "
                             "plant and netem outlast the controller")


def node_overrides(args: Any, role: str) -> dict[str, Any]:
    """The shared flags of a node of `role` ("plant" or "controller") as configuration keys:
    its `--listen` and `--connect` set `link.{role}_listen` and `link.{role}_connect`."""
    return {"link.transport": args.transport, f"link.{role}_listen": args.listen,
            f"link.{role}_connect": args.connect, "session.duration_s": args.duration,
            "link.prefix": args.prefix, "session.seed": args.seed,
            "session.scenario": getattr(args, "scenario", None),
            "link.zenoh_mode": getattr(args, "zenoh_mode", None)}


def status_sink(args: Any) -> Any:
    """The node's `on_status` callback from `--status` / `--health-file`, or None."""
    if not (args.status or args.health_file):
        return None
    health = Path(args.health_file) if args.health_file else None

    def sink(status: dict[str, Any]) -> None:
        if args.status:
            print(json.dumps(status), flush=True)
        if health is not None:
            health.write_text(json.dumps(status))

    return sink


def run_duration(session: SessionConfig, args: Any) -> float:
    """How long this node runs: the session duration plus `--linger` (0 stays 0: forever)."""
    duration = session["session.duration_s"]
    return duration + max(0.0, getattr(args, "linger", 0.0) or 0.0) if duration > 0 else 0.0

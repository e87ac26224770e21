"""zenoh infrastructure for a lab: a router, and a bus recorder (compose profiles).

- `hil zenoh-router`: a zenoh router (this process, in router mode), for nodes or tools that
  run as zenoh clients, or to join networks; it can also connect to peers (`--connect`).
- `hil record-bus`: subscribes to every key under a prefix (`--prefix hil` covers the
  plant's `hil/plant/...` and the controller's `hil/controller/...`, both sides of netem) and
  records each wire frame it sees (decoded, tag not verified) to MCAP, both directions:
  STATE frames on /bus/state and COMMAND frames on /bus/command, each with its zenoh key. It
  is passive: it never publishes. zenoh peers do not relay for each other, so as a peer it
  sees only what the sessions it connects to publish themselves: connected to the plant and
  to netem's controller-side endpoint, the STATE stream on both sides of netem, but no
  COMMAND (those come from the controller's session and netem's plant-side one, which it
  cannot reach). As a client of the router the nodes are clients of
  (`--zenoh-mode client --connect tcp/ROUTER:7447`) it sees every frame of both directions
  on both sides. Its final line counts the frames per kind and per key, and warns when it saw
  no COMMAND.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from typing import Any

from hil.core.rt import StopSignals
from hil.protocol import wire
from hil.session.config import load_session
from hil.session.flags import add_node_arguments, node_overrides, run_duration

log = logging.getLogger("hil.commands.zenoh_tools")

_FIELDS = {"key": {"type": "string"}, "seq": {"type": "integer"},
           "stamp_ns": {"type": "integer"}, "session": {"type": "integer"}}
BUS_STATE = {"title": "hil bus STATE frame", "type": "object", "properties": {
    **_FIELDS, "position_m": {"type": "number"}, "status": {"type": "integer"},
    "applied_seq": {"type": "integer"}}}
BUS_COMMAND = {"title": "hil bus COMMAND frame", "type": "object", "properties": {
    **_FIELDS, "u": {"type": "number"}, "echo_seq": {"type": "integer"},
    "echo_stamp_ns": {"type": "integer"}}}


def _open(mode: str, listen: list[str], connect: list[str]) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(conf)


def _endpoints(value: str | None) -> list[str]:
    return [v.strip() for v in (value or "").split(",") if v.strip()]


def run_router(args: argparse.Namespace) -> int:
    stop = StopSignals()
    session = load_session(args.config, overrides={"session.duration_s": args.duration})
    z = _open("router", _endpoints(args.listen) or ["tcp/127.0.0.1:7447"],
              _endpoints(args.connect))
    halt = {"now": False}
    stop.attach(lambda: halt.update(now=True))
    log.warning("zenoh router on %s", args.listen)
    duration = run_duration(session, args)
    end = time.monotonic() + duration if duration else None
    try:
        while not halt["now"] and (end is None or time.monotonic() < end):
            time.sleep(0.1)
    finally:
        z.close()
    return 0


def run_record_bus(args: argparse.Namespace) -> int:
    import zenoh

    from hil.recording.recorder import Recorder

    stop = StopSignals()
    session = load_session(args.config, overrides=node_overrides(
        args, "plant"))
    if not args.record:
        from hil.core.errors import ConfigError

        raise ConfigError("hil record-bus needs --record FILE")
    rec = Recorder(args.record, node="bus").start()
    rec.register_topic("/bus/state", BUS_STATE)
    rec.register_topic("/bus/command", BUS_COMMAND)
    rec.add_metadata("session", session.to_dict())
    z = _open(session["link.zenoh_mode"], _endpoints(args.listen), _endpoints(args.connect))
    sub = z.declare_subscriber(f"{session['link.prefix']}/**", zenoh.handlers.RingChannel(65536))
    halt = {"now": False}
    stop.attach(lambda: halt.update(now=True))
    decoder = wire.Decoder(verify=False)
    duration = run_duration(session, args)
    end = time.monotonic() + duration if duration else None
    seen = 0
    kinds = {"states": 0, "commands": 0, "other": 0}
    keys: dict[str, int] = {}
    try:
        while not halt["now"] and (end is None or time.monotonic() < end):
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.001)
                continue
            frame = decoder.try_decode(bytes(sample.payload.to_bytes()))
            key = str(sample.key_expr)
            base = {"key": key, "seq": getattr(frame, "seq", 0),
                    "stamp_ns": getattr(frame, "stamp_ns", 0),
                    "session": getattr(frame, "session", 0)}
            if isinstance(frame, wire.State):
                rec.write("/bus/state", base | {"position_m": frame.position_m,
                                                "status": frame.status,
                                                "applied_seq": frame.applied_seq},
                          publish_time_ns=frame.stamp_ns, sequence=frame.seq)
                kinds["states"] += 1
            elif isinstance(frame, wire.Command):
                rec.write("/bus/command", base | {"u": frame.u, "echo_seq": frame.echo_seq,
                                                  "echo_stamp_ns": frame.echo_stamp_ns},
                          publish_time_ns=frame.stamp_ns, sequence=frame.seq)
                kinds["commands"] += 1
            else:
                kinds["other"] += 1
            keys[key] = keys.get(key, 0) + 1
            seen += 1
    finally:
        sub.undeclare()
        z.close()
        rec.close()
    if kinds["states"] and not kinds["commands"]:
        log.warning("record-bus: no COMMAND frame seen: zenoh peers do not relay for each "
                    "other; join the nodes' router as its client (--zenoh-mode client "
                    "--connect tcp/ROUTER:7447) to see both directions")
    print(json.dumps({"node": "bus", "final": {"frames": seen, **kinds, "keys": keys,
                                              "rejected": decoder.rejected_total}}))
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    r = sub.add_parser("zenoh-router", help="run a zenoh router (compose profile 'router')")
    r.add_argument("--config")
    r.add_argument("--listen", help="endpoints, comma-separated (default tcp/127.0.0.1:7447)")
    r.add_argument("--connect", help="peers to join, comma-separated")
    r.add_argument("--duration", type=float)
    r.add_argument("--linger", type=float, default=0.0)
    r.set_defaults(func=run_router)
    b = sub.add_parser("record-bus", help="record every frame on the zenoh bus (compose "
                                          "profile 'recorder')",
                       description="Record the STATE and COMMAND frames under --prefix. "
                                   "zenoh peers do not relay for each other: to see both "
                                   "directions, join the nodes' router as its client "
                                   "(--zenoh-mode client --connect tcp/ROUTER:7447).")
    add_node_arguments(b)
    b.set_defaults(func=run_record_bus)

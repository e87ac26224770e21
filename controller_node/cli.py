"""`hil controller` / `python -m controller_node`: run the remote 2DOF PID."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from controller_node.node import ControllerNode
from hil.core.rt import StopSignals
from hil.law.pid2dof import ControllerConfig
from hil.link import open_link
from hil.recording.messages import CONTROLLER_COMMAND, CONTROLLER_REFERENCE, EVENTS
from hil.session.config import (
    link_endpoints,
    link_options,
    load_session,
    node_clock,
    setpoint_weight,
)
from hil.session.flags import add_node_arguments, node_overrides, run_duration, status_sink
from hil.session.keys import node_key

log = logging.getLogger("controller_node")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_node_arguments(p)
    p.add_argument("--design", help="controller configuration from `hil design --out`")
    p.add_argument("--period", type=float, help="controller period in s (default 0.01)")
    p.add_argument("--mode", choices=["periodic", "every-sample"])
    p.add_argument("--profile", help="reference profile spec (docs/delay-models.md)")
    p.add_argument("--delay", help="the session's round-trip delay model spec, from which the "
                                   "hold time derives (default: the paper's gamma)")
    p.add_argument("--stats-json", help="write the run's statistics to this file")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("controller", help="run the controller node (remote 2DOF PID)",
                       description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    stop = StopSignals()  # first: a stop during start-up must not kill the node
    overrides = node_overrides(args, "controller")
    overrides.update({"controller.design": args.design, "controller.period_s": args.period,
                      "controller.mode": args.mode, "controller.profile": args.profile,
                      "netem.delay": args.delay})
    session = load_session(args.config, overrides=overrides)
    endpoints = link_endpoints(session, "controller")
    key = node_key(session, "controller", endpoints["listen"] or endpoints["connect"])
    # Every-sample mode runs the law at the plant's publish interval: discretise for that.
    period = session["controller.period_s"] if session["controller.mode"] == "periodic" else \
        session["plant.tick_s"] * session["plant.publish_every"]
    config = ControllerConfig.load(session.path("controller.design"), period_s=period,
                                   b=setpoint_weight(session),
                                   setpoint_filter=session["controller.setpoint_filter"],
                                   antiwindup=session["controller.antiwindup"])
    clock = node_clock(session)
    recorder = None
    if args.record:
        from hil.recording.process import RecorderProcess

        recorder = RecorderProcess(args.record, node="controller", wall_ns=clock.wall_ns,
                                   messages=[CONTROLLER_COMMAND, CONTROLLER_REFERENCE,
                                             EVENTS]).start()
        recorder.add_metadata("session", session.to_dict())
        recorder.add_metadata("design", config.to_dict())
    options = link_options(session)
    if session["controller.mode"] == "periodic":
        # A periodic law acts on the newest sample only: the link keeps it and discards the
        # rest (zenoh's own ring, without Python touching them: 2 kHz in, 100 Hz used).
        options["newest_only"] = True
    link = open_link(session["link.transport"], "controller", **endpoints, **options)
    node = ControllerNode(session, link, config, clock, recorder=recorder,
                          key=key)
    stop.attach(node.stop)
    try:
        stats = node.run(run_duration(session, args), on_status=status_sink(args))
    finally:
        link.close()
        if recorder is not None:
            recorder.close()
    text = json.dumps({"node": "controller",
                       "final": stats.summary() | {"link": link.counters.as_dict()}})
    if args.stats_json:
        with open(args.stats_json, "w") as f:
            f.write(text)
    print(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    from hil.commands.main import main as hil_main

    return hil_main(["controller", *(sys.argv[1:] if argv is None else argv)])

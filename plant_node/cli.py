"""`hil plant` / `python -m plant_node`: run the plant node."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Any

from hil.clock import SystemClock
from hil.config import (
    add_node_arguments,
    link_endpoints,
    link_options,
    load_session,
    node_key,
    node_overrides,
    run_duration,
    status_sink,
)
from hil.rt import StopSignals, configure_realtime
from hil.transport import open_link
from plant_node.driver import load_driver
from plant_node.node import PlantNode

log = logging.getLogger("plant_node")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_node_arguments(p)
    p.add_argument("--driver", help="plant driver: sim (default), an entry-point name, or "
                                    "module:Class")
    p.add_argument("--params", help="HydraulicParams TOML of the simulated cylinder")
    p.add_argument("--watchdog", type=float, help="seconds without a valid command before the "
                                                  "valve closes (default 0.1)")
    p.add_argument("--publish-every", type=int, help="publish every n-th tick (default 1)")
    p.add_argument("--max-overruns", type=int, help="stop after this many overruns (0: never)")
    p.add_argument("--rt-priority", type=int, default=50,
                   help="SCHED_FIFO priority when permitted (0: do not ask)")
    p.add_argument("--cpu", type=int, help="pin the loop to this CPU when permitted")
    p.add_argument("--spin-us", type=float, default=100.0,
                   help="busy-wait this long before each deadline instead of sleeping")
    p.add_argument("--stats-json", help="write the run's statistics to this file")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("plant", help="run the plant node (emulated real-time board)",
                       description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    stop = StopSignals()  # first: a stop during start-up must not kill the node
    overrides: dict[str, Any] = node_overrides(args, "plant")
    overrides.update({"plant.driver": args.driver, "plant.params": args.params,
                      "plant.watchdog_s": args.watchdog,
                      "plant.publish_every": args.publish_every,
                      "plant.max_overruns": args.max_overruns})
    session = load_session(args.config, overrides=overrides)
    endpoints = link_endpoints(session, "plant")
    key = node_key(session, "plant", endpoints["listen"] or endpoints["connect"])
    clock = SystemClock()
    driver = load_driver(session["plant.driver"])(session)
    recorder = None
    if args.record:
        from hil.recording.recorder import Recorder

        recorder = Recorder(args.record, node="plant", clock=clock).start()
        recorder.add_metadata("session", session.to_dict())
    link = open_link(session["link.transport"], "plant", **endpoints, **link_options(session))
    node = PlantNode(session, link, driver, clock, recorder=recorder, key=key,
                     spin_ns=int(args.spin_us * 1e3))
    stop.attach(node.stop)
    # After the link's and recorder's threads exist: they keep the normal policy.
    # A 50 µs switch interval: shorter than the spin before each deadline, so the loop has the
    # GIL back from the recorder's thread by the time the tick starts.
    rt = configure_realtime(priority=args.rt_priority, cpu=args.cpu, switch_interval_s=5e-5)
    if recorder is not None:
        recorder.add_metadata("realtime", rt)
    log.warning("plant: %s on %s, driver %s, session id %08x", session["link.transport"],
                endpoints["listen"] or endpoints["connect"] or "default endpoint",
                session["plant.driver"], node.session_id)
    try:
        stats = node.run(run_duration(session, args),
                         on_status=status_sink(args))
    finally:
        link.close()
        driver.close()
        if recorder is not None:
            recorder.close()
    summary = stats.summary() | {"link": link.counters.as_dict(), "realtime": rt}
    text = json.dumps({"node": "plant", "final": summary})
    if args.stats_json:
        with open(args.stats_json, "w") as f:
            f.write(text)
    print(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    from hil.cli import main as hil_main

    return hil_main(["plant", *(sys.argv[1:] if argv is None else argv)])

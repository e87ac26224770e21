"""`hil plant` / `python -m plant_node`: run the plant node."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from typing import Any

from hil.core.errors import ConfigError
from hil.core.rt import StopSignals, configure_realtime, place_other_threads, plan_placement
from hil.link import get_link_class, open_link
from hil.recording.messages import EVENTS, LINK_RTT, PLANT_STATE, PLANT_TIMING
from hil.session import limits
from hil.session.config import link_endpoints, link_options, load_session, node_clock
from hil.session.flags import add_node_arguments, node_overrides, run_duration, status_sink
from hil.session.keys import node_key
from plant_node.driver import load_driver
from plant_node.node import PlantNode

log = logging.getLogger("plant_node")

# Ring slots per topic: 8 s of the 2 kHz topics, so a recorder process that stalls or is
# restarted loses nothing (the /link/rtt and /events rates are far lower).
RING_CAPACITIES = {"/plant/state": 16384, "/plant/timing": 16384, "/link/rtt": 4096,
                   "/events": 1024}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_node_arguments(p)
    p.add_argument("--driver", help="plant driver: sim (default), fmu (--fmu, --fmu-map), an "
                                    "entry-point name, or module:Class")
    p.add_argument("--fmu", help="the fmu driver's co-simulation FMU (docs/fmi.md)")
    p.add_argument("--fmu-map", help="the fmu driver's map TOML (docs/fmi.md)")
    p.add_argument("--params", help="HydraulicParams TOML of the simulated cylinder")
    p.add_argument("--watchdog", help="seconds without an accepted command before the valve "
                                      "closes, or auto (default: derived from the delay "
                                      "model, hil/session/limits.py)")
    p.add_argument("--owner-lapse", help="seconds without an accepted command before the "
                                         "owner lapses, or auto (default: 5 watchdogs)")
    p.add_argument("--delay", help="the session's round-trip delay model spec, from which the "
                                   "limits derive (default: the paper's gamma)")
    p.add_argument("--publish-every", type=int, help="publish every n-th tick (default 1)")
    p.add_argument("--max-overruns", type=int, help="stop after this many overruns (0: never)")
    p.add_argument("--rt-priority", type=int,
                   help="SCHED_FIFO priority when permitted (0: do not ask; default 50)")
    p.add_argument("--cpu", help="the tick's CPU: auto (default: a CPU of its own, everything "
                                 "else on the others), a CPU number, or none")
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
                      "plant.fmu": args.fmu, "plant.fmu_map": args.fmu_map,
                      "plant.watchdog_s": args.watchdog, "plant.owner_lapse_s": args.owner_lapse,
                      "netem.delay": args.delay, "plant.cpu": args.cpu,
                      "plant.rt_priority": args.rt_priority,
                      "plant.publish_every": args.publish_every,
                      "plant.max_overruns": args.max_overruns})
    session = load_session(args.config, overrides=overrides)
    derived = limits.describe(session)  # a bad limit or delay spec fails here, before anything
    endpoints = link_endpoints(session, "plant")
    key = node_key(session, "plant", endpoints["listen"] or endpoints["connect"])
    placement = plan_placement(session["plant.cpu"])
    if placement.others:
        # From here on every thread and process this one starts (the recorder process, the
        # link's threads) inherits the other CPUs; the tick thread moves to its own below.
        os.sched_setaffinity(0, placement.others)
    clock = node_clock(session)
    driver = load_driver(session["plant.driver"])(session)
    recorder = None
    if args.record:
        from hil.recording.process import RecorderProcess

        recorder = RecorderProcess(args.record, node="plant", wall_ns=clock.wall_ns,
                                   cpus=placement.others,
                                   messages=[PLANT_STATE, PLANT_TIMING, LINK_RTT, EVENTS],
                                   capacities=RING_CAPACITIES).start()
        recorder.add_metadata("session", session.to_dict())
        recorder.add_metadata("driver", driver.describe())
    link = _open(session, endpoints, placement.others)
    node = PlantNode(session, link, driver, clock, recorder=recorder, key=key,
                     spin_ns=int(args.spin_us * 1e3))
    stop.attach(node.stop)
    # A 50 µs switch interval: any other Python thread of this process (a transport's) gives
    # the GIL back within it.
    rt = configure_realtime(priority=session["plant.rt_priority"], cpu=placement.tick_cpu,
                            switch_interval_s=5e-5)
    rt["placement"] = placement.why
    rt["other_threads"] = place_other_threads(placement.others)
    if recorder is not None:
        recorder.add_metadata("realtime", rt | {"limits": derived})
    log.warning("plant: %s on %s, driver %s, session id %08x; watchdog %.3f s, owner lapse "
                "%.3f s; %s", session["link.transport"],
                endpoints["listen"] or endpoints["connect"] or "default endpoint",
                session["plant.driver"], node.session_id, derived["watchdog_s"],
                derived["owner_lapse_s"], placement.why)
    try:
        stats = node.run(run_duration(session, args),
                         on_status=status_sink(args))
    finally:
        link.close()
        driver.close()
        if recorder is not None:
            recorder.close()
    summary = stats.summary() | {"link": link.counters.as_dict(), "realtime": rt,
                                 "driver": driver.counters(),
                                 "placement": placement.as_dict(), "limits": derived}
    if recorder is not None:
        summary["recordings"] = [str(f) for f in recorder.files()]
    text = json.dumps({"node": "plant", "final": summary})
    if args.stats_json:
        with open(args.stats_json, "w") as f:
            f.write(text)
    print(text)
    return 0


def _open(session: Any, endpoints: dict[str, str | None], others: Any) -> Any:
    """The plant's link, in a helper process (`hil.link.process`): the tick then makes
    no call into a transport, whose work (a TCP stack over loopback, zenoh's threads) would
    be the tick's. `plant.link_process = no` opens it in the tick's own process."""
    name = session["link.transport"]
    choice = session["plant.link_process"].strip().lower()
    if choice not in ("auto", "yes", "no"):
        raise ConfigError(f"plant.link_process must be auto, yes or no, got {choice!r}")
    if choice == "yes" or (choice == "auto" and get_link_class(name).crosses_processes):
        from hil.link.process import ProcessLink

        return ProcessLink(name, "plant", cpus=others, **endpoints, **link_options(session))
    return open_link(name, "plant", **endpoints, **link_options(session))


def main(argv: list[str] | None = None) -> int:
    from hil.commands.main import main as hil_main

    return hil_main(["plant", *(sys.argv[1:] if argv is None else argv)])

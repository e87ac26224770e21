"""`hil netem` / `python -m netem`: the latency shim between plant and controller.

netem is a relay between two links of the session's transport (`hil.link.relay.Relay`, any
transport of the registry, plug-ins included): one connects to the plant at --connect, the
other listens for the controller on --listen, and each frame is delayed on its own (on a
byte stream such as TCP, in order). On a transport with key prefixes (zenoh) the plant side
uses --plant-prefix and the controller side --controller-prefix. The round-trip model is
applied as --split says (docs/netem.md).

Also: `--export-tc FILE` writes the model as a Linux tc netem table and exits;
`--send-control EP JSON` sends one request to a running shim's --control interface.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import sys
import threading
from pathlib import Path
from typing import Any

from hil.channel import netem_table, parse_delay
from hil.core.errors import ConfigError
from hil.core.rt import StopSignals, configure_realtime
from hil.session.config import load_session, node_clock
from hil.session.flags import add_node_arguments, run_duration, status_sink
from hil.session.keys import node_key

log = logging.getLogger("netem")



def add_arguments(p: argparse.ArgumentParser) -> None:
    add_node_arguments(p)
    p.add_argument("--delay", help="round-trip delay model spec (default: the paper's gamma, "
                                   "docs/delay-models.md)")
    p.add_argument("--loss", help="loss model: none, bernoulli:p=P, gilbert:p=P,r=R[,h=H][,k=K]")
    p.add_argument("--order", help="auto (fifo on a byte stream such as tcp, independent on "
                                   "zenoh), independent, ar1[:tau=S], hold[:tau=S], fifo")
    p.add_argument("--split", help="rtt (default: the whole round trip on the downlink, "
                                   "against the echoed sample's stamp) or the uplink fraction "
                                   "0..1 of a per-direction split")
    p.add_argument("--lead", default="auto",
                   help="rtt mode: release this many seconds early, or auto (default): "
                        "measured from the STATEs, the latency from a release to the plant's "
                        "reading of the command (starting at half the plant tick)")
    p.add_argument("--plant-prefix", help="key prefix of the plant, on a transport with "
                                          "prefixes (zenoh; default: --prefix)")
    p.add_argument("--controller-prefix",
                   help="key prefix the controller uses (default: PREFIX/netem)")
    p.add_argument("--control", metavar="EP",
                   help="serve the control interface on this localhost HOST:PORT")
    p.add_argument("--rt-priority", type=int,
                   help="SCHED_FIFO priority of the forwarding thread when permitted (0: do "
                        "not ask; default 40, the plant asks 50)")
    p.add_argument("--spin-us", type=float, default=100.0,
                   help="busy-wait this long before each release instead of sleeping")
    p.add_argument("--export-tc", metavar="FILE",
                   help="write the delay model as a tc netem distribution table and exit")
    p.add_argument("--send-control", nargs=2, metavar=("EP", "JSON"),
                   help="send one control request to a running shim, print the reply, exit")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("netem", help="run the latency shim between plant and controller",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)


def _print(obj: dict[str, Any]) -> None:
    print(json.dumps(obj), flush=True)


def export_tc(spec: str, path: str) -> int:
    table = netem_table(parse_delay(spec))
    name = Path(path).stem
    Path(path).write_text(table.text)
    print(f"wrote {path}: install it as {name}.dist in tc's lib directory (/usr/lib/tc) and "
          f"run: tc qdisc add dev DEV root netem {table.tc_args(name)}")
    if table.warning:
        print(f"warning: {table.warning}", file=sys.stderr)
    return 0


def _realtime_threads(priority: int) -> str:
    """Give the other threads of this process (recorder, zenoh) SCHED_FIFO ``priority - 10``.

    They run Python code: one preempted by an ordinary process while it holds the GIL would
    stall the forwarding thread for a whole time slice (priority inversion, tens of ms on a
    loaded host). Below the forwarding thread, so a long chunk compression never keeps it
    off a CPU; it still gets the GIL back within the switch interval. Threads started later
    by the forwarding thread inherit its own priority.
    """
    low = max(1, priority - 10)
    me = threading.get_native_id()
    done = 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as e:
        return f"not available ({e})"
    for tid in tids:
        if tid == me:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(low))
            done += 1
        except (OSError, AttributeError):
            continue
    return f"SCHED_FIFO {low} on {done} of {len(tids) - 1} other threads"


def run(args: argparse.Namespace) -> int:
    stop = StopSignals()  # first: a stop during start-up must not kill the shim
    if args.send_control:
        from netem.control import send_control

        endpoint, text = args.send_control
        try:
            json.loads(text)
        except ValueError as e:
            raise ConfigError(f"--send-control: {text!r} is not JSON ({e})") from None
        reply = send_control(endpoint, text)
        _print(reply)
        return 0 if reply.get("ok") else 1
    session = load_session(args.config, overrides={
        "link.transport": args.transport, "session.duration_s": args.duration,
        "session.seed": args.seed, "link.prefix": args.prefix, "netem.delay": args.delay,
        "netem.loss": args.loss, "netem.order": args.order, "netem.split": args.split,
        "netem.listen": args.listen, "netem.connect": args.connect,
        "netem.rt_priority": args.rt_priority, "link.zenoh_mode": args.zenoh_mode})
    if args.export_tc:
        return export_tc(session["netem.delay"], args.export_tc)
    return serve(session, args, stop)


def link_sides(session: Any, args: argparse.Namespace) -> tuple[dict[str, Any],
                                                                 dict[str, Any]]:
    """`open_link` options of the side facing the plant and of the side facing the
    controller: the session's [link] options for its transport, netem's endpoints (defaults:
    the transport's port and the next one), and on a transport with key prefixes one each."""
    from hil.link import get_link_class
    from hil.session.config import link_options

    transport = session["link.transport"]
    cls = get_link_class(transport)
    listen, connect = session["netem.listen"], session["netem.connect"]
    if cls.default_port is not None:
        listen = listen or cls.endpoint("127.0.0.1", cls.default_port + 1)
        connect = connect or cls.endpoint("127.0.0.1", cls.default_port)
    if not listen or not connect:
        raise ConfigError(f"netem over {transport!r} needs --listen and --connect (the "
                          f"transport has no default port)")
    options = link_options(session)
    plant_side = options | {"connect": connect}
    # A client of a router (zenoh's mode "client") listens on nothing: both sides reach the
    # router at --connect, and the prefixes keep them apart.
    client = options.get("mode") == "client"
    controller_side = options | ({"connect": connect} if client else {"listen": listen})
    if "prefix" in options:
        prefix = session["link.prefix"]
        plant_side["prefix"] = args.plant_prefix or prefix
        controller_side["prefix"] = args.controller_prefix or f"{prefix}/netem"
        if plant_side["prefix"] == controller_side["prefix"]:
            raise ConfigError(f"netem: the plant and controller prefixes must differ (both "
                              f"{plant_side['prefix']!r}), or the two sides would talk past "
                              f"the shim")
    return plant_side, controller_side


def serve(session: Any, args: argparse.Namespace, stop: StopSignals) -> int:
    from hil.channel import parse_split
    from hil.link import get_link_class
    from hil.link.relay import Relay
    from netem.core import NetemCore
    from netem.scheduler import Shaper

    transport = session["link.transport"]
    cls = get_link_class(transport)
    tick = session["plant.tick_s"]
    split = parse_split(session["netem.split"])
    clock = node_clock(session)
    auto_lead = args.lead == "auto"
    try:
        lead = 0.0 if auto_lead else float(args.lead)
    except ValueError:
        raise ConfigError(f"--lead {args.lead!r}: give seconds (e.g. 0.00025) or auto") \
            from None
    plant_side, controller_side = link_sides(session, args)
    # The processes follow the frames' own times: nothing about the controller is needed.
    shaper = Shaper(session["netem.delay"], session["netem.loss"], session["netem.order"],
                    split, keeps_order=cls.stream, seed=session["session.seed"],
                    lead_s=tick / 2 if auto_lead else lead, adapt_lead=auto_lead)
    listen = controller_side.get("listen") or controller_side["connect"]  # a client: the router
    connect = plant_side["connect"]
    key = node_key(session, "netem", listen)
    recorder = None
    if args.record:
        from hil.recording.messages import EVENTS, NETEM_DELAY
        from hil.recording.process import RecorderProcess

        # Two frames per plant tick at 2 kHz (STATE up, COMMAND down in every-sample mode):
        # 8 s of them.
        recorder = RecorderProcess(args.record, node="netem", wall_ns=clock.wall_ns,
                                   messages=[NETEM_DELAY, EVENTS],
                                   capacities={"/netem/delay": 32768, "/events": 1024}).start()
        recorder.add_metadata("session", session.to_dict())
    core = NetemCore(shaper, clock=clock, recorder=recorder, key=key)
    spin = int(args.spin_us * 1e3)
    control = None
    relay: Any = None
    try:
        relay = Relay(core, transport, plant_side=plant_side, controller_side=controller_side,
                      spin_ns=spin)
        if args.control:
            from netem.control import ControlServer

            control = ControlServer(core, args.control).start()
        stop.attach(relay.stop)
        priority = session["netem.rt_priority"]
        rt = configure_realtime(priority=priority, switch_interval_s=0.0002)
        if priority > 0:
            rt["threads"] = _realtime_threads(priority)
        core.event("config_change", json.dumps({"change": "start", "transport": transport,
                                                "listen": listen, "connect": connect,
                                                "config": shaper.snapshot(), "realtime": rt}))
        log.warning("netem: %s, controller side %s, plant %s, delay %s (%s), loss %s",
                    transport, listen, connect, shaper.delay_spec, shaper.config["split"],
                    shaper.config["loss"])
        # Everything built so far lives for the whole run: keep it out of the collector, so
        # a full collection does not scan numpy's, scipy's and zenoh's objects (tens of ms).
        gc.collect()
        gc.freeze()
        relay.run(run_duration(session, args), on_status=status_sink(args))
    finally:
        if control is not None:
            control.close()
        if relay is not None:
            relay.close()
        if recorder is not None:
            recorder.close()
    _print({"node": "netem", "final": core.summary()})
    return 0


def main(argv: list[str] | None = None) -> int:
    from hil.commands.main import main as hil_main

    return hil_main(["netem", *(sys.argv[1:] if argv is None else argv)])

"""`hil lab`: a two-node lab session in one command.

Starts plant_node, netem and controller_node as separate OS processes over real sockets (zenoh
peers by default, or TCP), each recording to its own MCAP file in `--out DIR`, shows a live
view of their status lines, and at the end writes `summary.json` (what `hil replay --json`
prints for the session's files) and the plots of `hil replay --plot` into the same directory.

Stopping: after `--duration` (or on Ctrl-C / SIGTERM) the plant stops first, so its
recording ends while it is still under control, then netem, then the controller. A child that
dies on its own is reported and the session is stopped the same way.

`--tls` (zenoh) makes a throwaway CA in `DIR/tls/` (hil/session/tls.py) with a certificate
for each node, and every link of the session, netem's two sides included, is a `tls/`
endpoint with mutual TLS: a zenoh session without a certificate of that CA is refused at the
transport, next to the frame HMAC of the session key (docs/protocol.md, "Authentication").

`--rigs N` (N > 1) runs N such rigs as zenoh clients of one router, `--router` one rig so:
hil/commands/lab_rigs.py.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hil.commands.lab_processes import (
    NODES,
    Child,
    _wait_ready,
    build_children,
    check_session,
    supervise,
)
from hil.core.errors import ConfigError
from hil.core.rt import Placement
from hil.protocol.command_gate import split_rejections
from hil.session import limits
from hil.session.config import load_session
from hil.session.keys import session_key


def _view(children: list[Child], elapsed: float, duration: float,
          placement: Placement | None = None) -> Any:
    from rich.table import Table

    plant = next(c for c in children if c.name == "plant").status
    ctrl = next(c for c in children if c.name == "controller").status
    netem = next(c for c in children if c.name == "netem").status

    def f(v: Any, scale: float = 1.0, unit: str = "", digits: int = 4) -> str:
        return "-" if v is None else f"{v * scale:.{digits}g}{unit}"

    t = Table(title=f"hil lab  {elapsed:5.1f} s / " + (f"{duration:g} s" if duration else "∞"))
    t.add_column("what")
    t.add_column("value", justify="right")
    t.add_row("reference", f(ctrl.get("reference_m"), 1e3, " mm"))
    t.add_row("position", f(plant.get("position_m"), 1e3, " mm"))
    t.add_row("RTT now / p99", f"{f(plant.get('rtt_s'), 1e3, ' ms', 3)} / "
                               f"{f(plant.get('rtt_p99_s'), 1e3, ' ms', 3)}")
    if placement is not None:
        t.add_row("placement", "plant tick on CPU " + str(placement.tick_cpu) + ", the rest on "
                  + str(sorted(placement.others)) if placement.others else "not pinned")
    t.add_row("plant lateness p99", f(plant.get("lateness_p99_us"), 1, " µs", 3))
    ticks = plant.get("ticks") or 0
    t.add_row("overruns", f"{plant.get('overruns', '-')}" + (
        f" ({plant.get('overruns', 0) / ticks:.3%} of {ticks} ticks)" if ticks else ""))
    t.add_row("watchdog", "TRIPPED" if plant.get("watchdog") else "ok")
    by_design, bad = split_rejections(plant.get("rejected") or {})
    t.add_row("commands superseded", f"{sum(by_design.values())} (reordered, by design)")
    t.add_row("frames rejected", ", ".join(f"{k} {n}" for k, n in sorted(bad.items())) or "0")
    t.add_row("netem forwarded / dropped",
              f"{netem.get('forwarded', '-')} / {netem.get('dropped', '-')}")
    t.add_row("recorder drops", str(sum(c.status.get("recorder_dropped", 0) for c in children)))
    for c in children:
        t.add_row(c.name, "running" if c.alive else f"exited {c.proc.returncode}"
                  if c.proc else "not started")
    return t


def run_lab(args: argparse.Namespace) -> int:
    session = load_session(args.config, overrides={
        "link.transport": args.transport, "session.duration_s": args.duration,
        "controller.profile": args.profile, "netem.delay": args.delay,
        "session.seed": args.seed, "controller.design": args.design, "plant.cpu": args.cpu,
        "session.scenario": args.scenario, "plant.driver": args.driver,
        "plant.fmu": args.fmu, "plant.fmu_map": args.fmu_map})
    duration = session["session.duration_s"]
    if args.rigs < 1:
        raise ConfigError(f"--rigs must be >= 1, got {args.rigs}")
    placement = check_session(session)
    tls = args.tls or bool(session["link.zenoh_tls_ca"])
    if tls and session["link.transport"] != "zenoh":
        raise ConfigError(f"--tls is TLS on zenoh links; the transport is "
                          f"{session['link.transport']!r} (--transport zenoh)")
    if args.tls and (args.rigs > 1 or args.router):
        raise ConfigError("--tls runs the two-node session; not yet with --rigs or --router")
    if args.rigs > 1 or args.router:
        from hil.commands.lab_rigs import run_rigs

        return run_rigs(session, args, placement)
    out = Path(args.out or Path(session["session.out"]) / time.strftime("lab-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "session.json").write_text(json.dumps(
        session.to_dict() | {"placement": placement.as_dict(),
                             "limits": limits.describe(session)}, indent=2))
    children = build_children(session, out, args, placement, tls=tls)
    if args.tls:
        from hil.session.tls import make_session_ca

        ca = make_session_ca(out / "tls", NODES)
        for child in children:
            child.env = ca.link_settings(child.name)
    env = dict(os.environ)
    if session_key(session) is None:
        # A fresh key per session, to the nodes through the environment (not argv: ps shows it)
        env["HIL_KEY"] = secrets.token_hex(32)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    failure = None
    try:
        plant, netem, controller = children
        plant.start(out, env)
        if placement.others:
            # netem and the controller (and their recorder processes) inherit the CPUs the
            # plant's tick does not use
            os.sched_setaffinity(0, placement.others)
        _wait_ready(plant)
        netem.start(out, env)
        _wait_ready(netem)
        controller.start(out, env)
        _wait_ready(controller)  # the duration counts from when all three run
        failure = supervise(children, duration, stop,
                            None if args.no_live else
                            (lambda elapsed: _view(children, elapsed, duration, placement)))
    finally:
        codes = {c.name: c.stop() for c in children}  # plant first: see the module docstring
    if failure:
        print(f"hil lab: {failure}; the session was stopped", file=sys.stderr)
    print(f"hil lab: exit codes {codes}; recordings in {out}")
    # plant.mcap, and plant.1.mcap, ... if a recorder process had to be restarted
    recordings = [str(f) for n in NODES for f in sorted(out.glob(f"{n}*.mcap"))]
    summary = subprocess.run([sys.executable, "-m", "hil", "replay", *recordings, "--json",
                              "--plot", str(out)], capture_output=True, text=True)
    if summary.returncode == 0:
        report = json.loads(summary.stdout) | {"placement": placement.as_dict(),
                                                "limits": limits.describe(session)}
        (out / "summary.json").write_text(json.dumps(report, indent=2))
        _print_summary(report, out)
    else:
        print(f"hil lab: replay failed: {summary.stderr.strip()}", file=sys.stderr)
    bad = failure or summary.returncode or any(v not in (0, None) for v in codes.values())
    return 1 if bad else 0


def _print_summary(report: dict[str, Any], out: Path) -> None:
    """The headline figures; everything is in summary.json."""
    def get(*path: str) -> Any:
        node: Any = report
        for key in path:
            node = node.get(key) if isinstance(node, dict) else None
        return node

    def f(v: Any, scale: float = 1.0, unit: str = "") -> str:
        return "-" if v is None else f"{v * scale:.3g}{unit}"

    print(f"tracking: overshoot {f(get('tracking', 'overshoot'), 100, ' %')}, settling (5 %) "
          f"{f(get('tracking', 'settling_time_5_s'), 1, ' s')}, IAE "
          f"{f(get('tracking', 'iae'), 1, ' m s')}")
    print(f"RTT: n {get('rtt', 'n')}, mean {f(get('rtt', 'mean_s'), 1e3, ' ms')}, p99 "
          f"{f(get('rtt', 'p99_s'), 1e3, ' ms')}; gamma fit shape "
          f"{f(get('rtt', 'fit', 'shape'))}, KS {f(get('rtt', 'fit', 'ks_statistic'))}")
    print(f"plant: {get('timing', 'ticks')} ticks, lateness p99 "
          f"{f(get('timing', 'lateness_p99_us'), 1, ' µs')}, overruns "
          f"{get('timing', 'overruns')}, watchdog trips {get('watchdog', 'trips')}; "
          f"{get('placement', 'why')}")
    print(f"summary.json and plots in {out}")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("lab", help="run a two-node lab session (plant, netem, controller)",
                       description=__doc__)
    p.add_argument("--config", help="session TOML")
    p.add_argument("--transport", choices=["zenoh", "tcp"])
    p.add_argument("--duration", type=float, help="seconds (0: until Ctrl-C); default 30")
    p.add_argument("--profile", help="reference profile spec")
    p.add_argument("--delay", help="round-trip delay model spec for netem")
    p.add_argument("--seed", type=int)
    p.add_argument("--scenario", help="one of the paper's experiments: paper-ethernet, "
                                      "paper-wifi, paper-wifi-fsp (docs/scenarios.md)")
    p.add_argument("--design", help="controller configuration from `hil design --out`")
    p.add_argument("--out", help="directory for recordings, summary.json and plots")
    p.add_argument("--cpu", help="the plant tick's CPU: auto (default: a CPU of its own, "
                                 "netem, the controller and every recorder on the others), "
                                 "a CPU number, or none")
    p.add_argument("--driver", help="the plant's driver: sim (default), fmu, an entry-point "
                                    "name or module:Class (docs/drivers.md)")
    p.add_argument("--fmu", help="the fmu driver's co-simulation FMU (docs/fmi.md)")
    p.add_argument("--fmu-map", help="the fmu driver's map TOML (docs/fmi.md)")
    p.add_argument("--rigs", type=int, default=1, metavar="N",
                   help="N plant/controller pairs (rigs) on one zenoh router, each with its "
                        "own netem, key prefix PREFIX/rigK and random session key; "
                        "recordings in DIR/rigK/ (default 1: the two-node session)")
    p.add_argument("--router", action="store_true",
                   help="every node a zenoh client of one `hil zenoh-router` this session "
                        "starts, recordings in DIR/rig1/ (implied by --rigs N > 1)")
    p.add_argument("--tls", action="store_true",
                   help="zenoh links over TLS with mutual authentication: a throwaway CA "
                        "and a certificate per node in DIR/tls/, every endpoint tls/")
    p.add_argument("--no-live", action="store_true", help="no live view (logs only)")
    p.set_defaults(func=run_lab)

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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError
from hil.core.rt import Placement, plan_placement
from hil.link import free_tcp_port, get_link_class
from hil.protocol.command_gate import split_rejections
from hil.session import limits
from hil.session.config import load_session, setpoint_weight
from hil.session.keys import session_key

NODES = ("plant", "netem", "controller")




@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[str] | None = None
    status: dict[str, Any] = field(default_factory=dict)
    final: dict[str, Any] | None = None
    log: Path | None = None
    env: dict[str, str] = field(default_factory=dict)  # this child's own, over the session's

    def start(self, out: Path, env: dict[str, str]) -> None:
        self.log = out / f"{self.name}.log"
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE,
                                     stderr=self.log.open("w"), text=True,
                                     env=env | self.env,
                                     start_new_session=True)
        threading.Thread(target=self._read, daemon=True, name=f"lab-{self.name}").start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if "final" in msg:
                self.final = msg["final"]
            else:
                self.status = msg

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM, then wait: a node finishes its recording before it exits, which takes a
        while on a loaded machine. SIGKILL only after `timeout_s`."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def check_session(session: Any) -> Placement:
    """Parse everything the three nodes will parse, before any of them starts or a folder is
    made: a bad value is one error naming its flag (or its key and where it was set). Returns
    the placement."""
    from hil.channel import parse_delay, parse_loss, parse_process, parse_split, resolve_order
    from hil.law.pid2dof import ControllerConfig
    from hil.law.profiles import parse_profile
    from hil.plant.params import HydraulicParams

    def order() -> None:
        model = parse_delay(session["netem.delay"])
        stream = get_link_class(session["link.transport"]).stream
        parse_process(resolve_order(session["netem.order"], model, keeps_order=stream), model)

    checks: list[tuple[str, Any]] = [
        ("netem.delay", lambda: parse_delay(session["netem.delay"])),
        ("netem.loss", lambda: parse_loss(session["netem.loss"])),
        ("netem.split", lambda: parse_split(session["netem.split"])),
        ("netem.order", order),
        ("controller.profile", lambda: parse_profile(session["controller.profile"])),
        ("controller.design", lambda: ControllerConfig.load(session.path("controller.design"))),
        ("plant.params", lambda: HydraulicParams.load(session.path("plant.params"))),
        ("plant.watchdog_s", lambda: limits.describe(session)),
        ("controller.b", lambda: setpoint_weight(session)),
    ]
    if session["plant.driver"] == "fmu":
        def fmu() -> None:
            from hil.plant.fmi.plant import FmuPlant

            if session.path("plant.fmu") is None or session.path("plant.fmu_map") is None:
                raise ConfigError("the fmu driver needs --fmu FILE.fmu and --fmu-map MAP.toml")
            FmuPlant(session.path("plant.fmu"), session.path("plant.fmu_map"),
                     tick_s=session["plant.tick_s"], instantiate=False)

        checks.append(("plant.fmu", fmu))
    for key, check in checks:
        try:
            check()
        except ConfigError as exc:
            raise ConfigError(f"{session.where(key)}: {exc}") from None
    try:
        return plan_placement(session["plant.cpu"])
    except ConfigError as exc:
        raise ConfigError(f"{session.where('plant.cpu')}: {exc}") from None


def build_children(session: Any, out: Path, args: argparse.Namespace,
                   placement: Placement, *, prefix: str | None = None,
                   router: str | None = None, tls: bool = False) -> list[Child]:
    """The three nodes of one session (one rig), recording into `out`. With `router` (a zenoh
    endpoint) every node is a client of that router and listens on nothing (`hil lab
    --rigs`); else the plant and netem listen on free ports of 127.0.0.1 (peers, or TCP).
    `tls`: zenoh `tls/` endpoints (the nodes' certificates come through their environment)."""
    py = [sys.executable, "-m"]
    transport = session["link.transport"]
    endpoint = get_link_class(transport).endpoint
    if tls:
        def endpoint(host: str, port: int) -> str:
            return f"tls/{host}:{port}"
    plant_ep = endpoint("127.0.0.1", free_tcp_port())
    netem_ep = endpoint("127.0.0.1", free_tcp_port())
    common = ["--transport", transport, "--duration", "0", "--seed", str(session["session.seed"])]
    if args.config:
        common += ["--config", args.config]
    if session["session.scenario"]:
        common += ["--scenario", session["session.scenario"]]
    prefix = prefix or session["link.prefix"]
    cpu = placement.tick_cpu if placement.tick_cpu is not None else "none"
    if router is not None:
        client = ["--zenoh-mode", "client", "--connect", router]
        plant_at, netem_at, controller_at = client, client, client
    else:
        plant_at = ["--listen", plant_ep]
        netem_at = ["--listen", netem_ep, "--connect", plant_ep]
        controller_at = ["--connect", netem_ep]
    # Every node gets the session's delay model: the plant's watchdog and the controller's
    # hold time derive from it (hil/session/limits.py).
    plant = ["plant_node", *common, *plant_at, "--record", str(out / "plant.mcap"),
             "--status", "--prefix", f"{prefix}/plant", "--cpu", str(cpu),
             "--delay", session["netem.delay"]]
    for key, flag in (("plant.driver", "--driver"), ("plant.fmu", "--fmu"),
                      ("plant.fmu_map", "--fmu-map")):
        if session.sources.get(key) == "flag":  # from a file or the environment the plant
            plant += [flag, session[key]]         # reads it itself
    netem = ["netem", *common, *netem_at,
             "--record", str(out / "netem.mcap"), "--status", "--delay", session["netem.delay"],
             "--plant-prefix", f"{prefix}/plant", "--controller-prefix", f"{prefix}/controller"]
    controller = ["controller_node", *common, *controller_at,
                  "--record", str(out / "controller.mcap"), "--status",
                  "--profile", session["controller.profile"], "--prefix",
                  f"{prefix}/controller", "--delay", session["netem.delay"]]
    if session["controller.design"]:
        controller += ["--design", session["controller.design"]]
    return [Child("plant", py + plant), Child("netem", py + netem),
            Child("controller", py + controller)]


def _wait_ready(child: Child, timeout_s: float = 20.0) -> None:
    """Until the node's first status line: it is printed from the running loop, after the
    node opened its link (listening). A TCP connect probe would not do: the plant and netem
    take the first client that connects as their peer."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not child.alive:
            raise ConfigError(f"{child.name} exited during start-up (see {child.log})")
        if child.status:
            return
        time.sleep(0.05)
    raise ConfigError(f"{child.name} did not come up within {timeout_s:.0f} s (see {child.log})")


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


def supervise(children: list[Child], duration: float, stop: threading.Event,
              view: Callable[[float], Any] | None, refresh_per_second: float = 4) -> str | None:
    """Watch a running session until `duration` s have passed (0: until `stop`) or a child
    exits; `view(elapsed)` is the live table (rich), None for none. Returns what failed, or
    None. `hil lab` and `hil lab --rigs` both run on it."""
    t0 = time.monotonic()
    live = None
    if view is not None:
        from rich.live import Live

        live = Live(view(0.0), refresh_per_second=refresh_per_second)
        live.start()
    try:
        while not stop.is_set():
            elapsed = time.monotonic() - t0
            if duration and elapsed >= duration:
                return None
            dead = [c for c in children if not c.alive]
            if dead:
                return f"{dead[0].name} exited with {dead[0].proc.returncode} (see {dead[0].log})"
            if live is not None:
                live.update(view(elapsed))
            time.sleep(0.25)
        return None
    finally:
        if live is not None:
            live.update(view(time.monotonic() - t0))  # type: ignore[misc]
            live.stop()
            print()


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

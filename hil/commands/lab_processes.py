"""The processes of a lab session: each node a child process (`Child`), started in order and
waited for (`build_children`, `wait_ready`), then watched (`supervise`). `hil lab` and `hil lab
--rigs` both run on these."""

from __future__ import annotations

import argparse
import json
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
from hil.session import limits
from hil.session.config import setpoint_weight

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



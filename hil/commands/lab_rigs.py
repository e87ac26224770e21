"""`hil lab --rigs N`: N rigs (plant, netem, controller) on one zenoh router, in one command.

(`hil lab --router` is the same with one rig: the two-node session through a router.)

One `hil zenoh-router` on a free port of 127.0.0.1; every node of every rig is a client of it
and of nothing else (the README's router mode). Rig K uses the key prefix `PREFIX/rigK`
(`PREFIX/rigK/plant`, `PREFIX/rigK/controller`) and its own random session key, handed to its
three nodes only, through the environment. One netem process per rig: each netem bridges one
rig's two prefixes with that rig's key and delay draws, and a fault or restart of one rig's
netem touches no other rig (all of them on this machine, the "net" host).

Recordings in `DIR/rigK/{plant,netem,controller}.mcap` (and each node's log beside them); per
rig `DIR/rigK/summary.json` (what `hil replay --json` prints for its files), and `DIR/summary.json`
with each rig's RTT median and p99, plant overruns and rejected frames, and the router's CPU
time (user + system from /proc/PID/stat, over the session). Plots: `hil replay DIR/rigK --plot`.

Stopping: every plant first, then every netem, then every controller, the router last.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hil.commands.lab_processes import NODES, Child, _wait_ready, build_children, supervise
from hil.core.errors import ConfigError
from hil.core.rt import Placement
from hil.link import free_tcp_port
from hil.protocol.command_gate import split_rejections
from hil.session import limits
from hil.session.keys import session_key


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid` so far (/proc/PID/stat, its threads included)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text.rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def _wait_port(child: Child, port: int, timeout_s: float = 30.0) -> None:
    """Until the router accepts TCP on `port` (a router serves any number of sessions, so a
    probe takes nothing from anybody)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not child.alive:
            raise ConfigError(f"{child.name} exited during start-up (see {child.log})")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise ConfigError(f"{child.name} did not listen within {timeout_s:.0f} s (see {child.log})")


def _stop_all(group: list[Child], timeout_s: float = 30.0) -> list[int | None]:
    """One SIGTERM to every child of `group` at once, then wait for each; SIGKILL only after
    `timeout_s`. Never a second SIGTERM: a node that is already finishing its recording may
    be in interpreter shutdown, where its handlers are gone and SIGTERM kills it."""
    for c in group:
        if c.alive and c.proc is not None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    codes: list[int | None] = []
    for c in group:
        if c.proc is None:
            codes.append(None)
            continue
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
        codes.append(c.proc.returncode)
    return codes


def _view(rigs: dict[str, list[Child]], elapsed: float, duration: float) -> Any:
    from rich.table import Table

    def f(v: Any, scale: float = 1.0, unit: str = "", digits: int = 3) -> str:
        return "-" if v is None else f"{v * scale:.{digits}g}{unit}"

    t = Table(title=f"hil lab --rigs {len(rigs)}  {elapsed:5.1f} s / "
                    + (f"{duration:g} s" if duration else "∞"))
    for col in ("rig", "position", "RTT now / p99", "overruns", "watchdog", "rejected",
                "netem fwd / drop", "nodes"):
        t.add_column(col, justify="right" if col != "rig" else "left")
    for name, (plant, netem, controller) in rigs.items():
        st, ns = plant.status, netem.status
        ticks = st.get("ticks") or 0
        _, bad = split_rejections(st.get("rejected") or {})
        t.add_row(name, f(st.get("position_m"), 1e3, " mm", 4),
                  f"{f(st.get('rtt_s'), 1e3, ' ms')} / {f(st.get('rtt_p99_s'), 1e3, ' ms')}",
                  f"{st.get('overruns', '-')}" + (f" ({st.get('overruns', 0) / ticks:.2%})"
                                                  if ticks else ""),
                  "TRIPPED" if st.get("watchdog") else "ok",
                  ", ".join(f"{k} {n}" for k, n in sorted(bad.items())) or "0",
                  f"{ns.get('forwarded', '-')} / {ns.get('dropped', '-')}",
                  " ".join("up" if c.alive else "DOWN" for c in (plant, netem, controller)))
    return t


def rig_figures(report: dict[str, Any]) -> dict[str, Any]:
    """The headline figures of one rig's `hil replay --json` report."""
    rtt, timing = report.get("rtt") or {}, report.get("timing") or {}
    ticks, overruns = timing.get("ticks"), timing.get("overruns")
    return {"rtt_n": rtt.get("n"), "rtt_p50_s": rtt.get("p50_s"), "rtt_p99_s": rtt.get("p99_s"),
            "rtt_mean_s": rtt.get("mean_s"), "ticks": ticks, "overruns": overruns,
            "overrun_fraction": overruns / ticks if ticks and overruns is not None else None,
            "watchdog_trips": (report.get("watchdog") or {}).get("trips"),
            "rejected": (report.get("rejected_frames") or {}).get("by_reason")}


def run_rigs(session: Any, args: argparse.Namespace, placement: Placement) -> int:
    n = args.rigs
    if session["link.transport"] != "zenoh":
        what = f"--rigs {n}: several rigs share" if n > 1 else "--router: the nodes share"
        raise ConfigError(f"{what} one zenoh router, so they run over zenoh only; drop "
                          f"--transport {session['link.transport']}")
    configured = session_key(session) is not None
    if configured and n > 1:
        raise ConfigError(f"--rigs {n} makes a fresh random key for each rig; a configured "
                          f"session key (session.key, HIL_KEY, HIL_KEY_FILE) would be shared "
                          f"by all of them: unset it")
    duration = session["session.duration_s"]
    out = Path(args.out or Path(session["session.out"]) / time.strftime("lab-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    port = free_tcp_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    base = session["link.prefix"]
    names = [f"rig{k}" for k in range(1, n + 1)]
    (out / "session.json").write_text(json.dumps(
        session.to_dict() | {"placement": placement.as_dict(), "limits": limits.describe(session),
                             "rigs": {r: {"prefix": f"{base}/{r}"} for r in names},
                             "router": router_ep}, indent=2))
    router = Child("router", [sys.executable, "-m", "hil", "zenoh-router", "--listen",
                              router_ep, "--duration", "0"])
    rigs: dict[str, list[Child]] = {}
    for r in names:
        (out / r).mkdir(exist_ok=True)
        rigs[r] = build_children(session, out / r, args, placement, prefix=f"{base}/{r}",
                                 router=router_ep)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    env = dict(os.environ)
    # One key per rig, never on a command line nor in a file (ps shows argv); one rig
    # (--router) with a configured key uses that
    envs = {r: env if configured else env | {"HIL_KEY": secrets.token_hex(32)} for r in names}
    everyone = [router, *(c for cs in rigs.values() for c in cs)]
    failure = None
    cpu0 = cpu1 = None
    t0 = t1 = time.monotonic()
    wall0 = wall1 = None
    try:
        router.start(out, env)
        if placement.others:
            os.sched_setaffinity(router.proc.pid, placement.others)  # type: ignore[union-attr]
        _wait_port(router, port)
        for i in range(len(NODES)):  # every plant, then every netem, then every controller
            for r in names:
                rigs[r][i].start(out / r, envs[r])
            if i == 0 and placement.others:
                os.sched_setaffinity(0, placement.others)  # the plants have placed themselves
            for r in names:
                _wait_ready(rigs[r][i], timeout_s=60.0)
        t0, cpu0 = time.monotonic(), cpu_seconds(router.proc.pid)  # type: ignore[union-attr]
        wall0 = time.time_ns()
        try:
            failure = supervise(everyone, duration, stop,
                                None if args.no_live else
                                (lambda elapsed: _view(rigs, elapsed, duration)),
                                refresh_per_second=2)
        finally:
            wall1 = time.time_ns()
            if router.alive:
                t1, cpu1 = time.monotonic(), cpu_seconds(router.proc.pid)  # type: ignore
    finally:
        codes: dict[str, Any] = {}
        for i, node in enumerate(NODES):  # plants first: see the module docstring
            for r, code in zip(names, _stop_all([rigs[r][i] for r in names]), strict=True):
                codes[f"{r}/{node}"] = code
        codes["router"] = _stop_all([router])[0]
    if failure:
        print(f"hil lab: {failure}; the session was stopped", file=sys.stderr)
    print(f"hil lab: exit codes {codes}; recordings in {out}/rig1..rig{n}")
    router_cpu = None
    if cpu0 is not None and cpu1 is not None and t1 > t0:
        router_cpu = {"cpu_s": cpu1 - cpu0, "window_s": t1 - t0,
                      "cpu_fraction_of_one_core": (cpu1 - cpu0) / (t1 - t0),
                      "endpoint": router_ep}
    # The wall-clock window in which every node of every rig ran (the nodes' stamps)
    report: dict[str, Any] = {"rigs": {}, "router": router_cpu, "window_wall_ns": [wall0, wall1],
                              "placement": placement.as_dict(), "limits": limits.describe(session)}
    replay_failed = False
    for r in names:
        recordings = [str(f) for node in NODES for f in sorted((out / r).glob(f"{node}*.mcap"))]
        res = subprocess.run([sys.executable, "-m", "hil", "replay", *recordings, "--json"],
                             capture_output=True, text=True)
        if res.returncode != 0:
            replay_failed = True
            print(f"hil lab: replay of {r} failed: {res.stderr.strip()}", file=sys.stderr)
            continue
        rig_report = json.loads(res.stdout)
        (out / r / "summary.json").write_text(json.dumps(rig_report, indent=2))
        report["rigs"][r] = {"prefix": f"{base}/{r}"} | rig_figures(rig_report)
    (out / "summary.json").write_text(json.dumps(report, indent=2))
    _print_summary(report, out)
    bad = failure or replay_failed or any(v not in (0, None) for v in codes.values())
    return 1 if bad else 0


def _print_summary(report: dict[str, Any], out: Path) -> None:
    def f(v: Any, scale: float = 1.0, unit: str = "") -> str:
        return "-" if v is None else f"{v * scale:.3g}{unit}"

    for r, fig in report["rigs"].items():
        print(f"{r} ({fig['prefix']}): RTT n {fig['rtt_n']}, median "
              f"{f(fig['rtt_p50_s'], 1e3, ' ms')}, p99 {f(fig['rtt_p99_s'], 1e3, ' ms')}; "
              f"plant {fig['ticks']} ticks, overruns {fig['overruns']} "
              f"({f(fig['overrun_fraction'], 100, ' %')}), watchdog trips "
              f"{fig['watchdog_trips']}, rejected {fig['rejected'] or 0}")
    cpu = report["router"]
    if cpu:
        print(f"router: {cpu['cpu_s']:.2f} s CPU over {cpu['window_s']:.1f} s "
              f"({cpu['cpu_fraction_of_one_core']:.1%} of one core)")
    print(f"summary.json in {out}; per rig rigK/summary.json")

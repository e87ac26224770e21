"""A three-host test topology from Linux network namespaces and veth pairs (needs root).

    rig 192.0.2.10/24 --- 192.0.2.1/24 net 198.51.100.1/24 --- 198.51.100.20/24 ops

`rig` (the plant), `net` (netem, and the zenoh router where one is used) and `ops` (the
controller) each have a network stack of their own: their own interfaces, `lo`, routes and
ports. rig and ops route everything else through net (a default route, as a real lab's hosts
would), but net does not forward IP (net.ipv4.ip_forward=0 inside it): the only way across is
an application on net that reads one side and writes the other (netem, a zenoh router).

Namespace names carry this process's pid and a counter (`hilt<pid>x<n><host>`), so parallel
runs and leftovers never collide; `sweep_stale()` removes those whose pid is gone. `close()`
kills every process started in the namespaces (their process groups, then whatever is still
inside, from `ip netns pids`) and deletes the namespaces; it never raises.
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

PREFIX = "hilt"
HOSTS = ("rig", "net", "ops")
#: (namespace, interface, address/prefix) of each end; the README's example addresses
ADDRESSES = {
    "rig": [("eth0", "192.0.2.10/24")],
    "net": [("eth0", "192.0.2.1/24"), ("eth1", "198.51.100.1/24")],
    "ops": [("eth0", "198.51.100.20/24")],
}
GATEWAYS = {"rig": "192.0.2.1", "ops": "198.51.100.1"}
_counter = itertools.count(1)
_NAME = re.compile(rf"^{PREFIX}(\d+)x\d+(?:{'|'.join(HOSTS)})$")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20,
                          check=check)


def unavailable() -> str | None:
    """Why a topology cannot be built here, or None when it can (a probe namespace)."""
    if os.geteuid() != 0:
        return "ip netns needs root (CAP_NET_ADMIN and CAP_SYS_ADMIN); not root here"
    probe = f"{PREFIX}{os.getpid()}x0rig"
    try:
        r = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"`ip netns add` is not usable here: {e}"
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def _kill_inside(ns: str) -> None:
    r = _ip("netns", "pids", ns, check=False)
    for pid in r.stdout.split():
        try:
            os.kill(int(pid), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


def _delete(ns: str) -> None:
    _kill_inside(ns)
    for _ in range(20):
        if _ip("netns", "del", ns, check=False).returncode == 0:
            return
        if ns not in list_namespaces():
            return
        time.sleep(0.1)


def list_namespaces() -> list[str]:
    r = _ip("netns", "list", check=False)
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]


def sweep_stale() -> list[str]:
    """Delete every namespace of this prefix whose creating process is gone; return them."""
    gone = []
    for ns in list_namespaces():
        m = _NAME.match(ns)
        if not m:
            continue
        pid = int(m.group(1))
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue  # its run is still going
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        _delete(ns)
        gone.append(ns)
    return gone


@dataclass
class Topology:
    """The three namespaces; `ns[host]` is a host's namespace name."""

    ns: dict[str, str] = field(default_factory=dict)
    procs: list[subprocess.Popen[Any]] = field(default_factory=list)

    @classmethod
    def create(cls) -> Topology:
        n = next(_counter)
        topo = cls({h: f"{PREFIX}{os.getpid()}x{n}{h}" for h in HOSTS})
        try:
            topo._build()
        except BaseException:
            topo.close()
            raise
        return topo

    def _build(self) -> None:
        rig, net, ops = (self.ns[h] for h in HOSTS)
        for ns in (rig, net, ops):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        # veth pairs made inside the namespaces, so their names never meet the host's
        _ip("-n", rig, "link", "add", "eth0", "type", "veth", "peer", "name", "eth0",
            "netns", net)
        _ip("-n", net, "link", "add", "eth1", "type", "veth", "peer", "name", "eth0",
            "netns", ops)
        for host, ends in ADDRESSES.items():
            for dev, addr in ends:
                _ip("-n", self.ns[host], "addr", "add", addr, "dev", dev)
                _ip("-n", self.ns[host], "link", "set", dev, "up")
        for host, gw in GATEWAYS.items():
            _ip("-n", self.ns[host], "route", "add", "default", "via", gw)
        self.run("net", ["sysctl", "-q", "-w", "net.ipv4.ip_forward=0"], check=True)
        self.run("net", ["sysctl", "-q", "-w", "net.ipv6.conf.all.forwarding=0"])

    def argv(self, host: str, cmd: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *cmd]

    def run(self, host: str, cmd: Sequence[str], *, timeout: float = 20,
            check: bool = False, **kw: Any) -> subprocess.CompletedProcess[str]:
        """Run `cmd` in `host`'s namespace to completion (killed after `timeout` s)."""
        return subprocess.run(self.argv(host, cmd), capture_output=True, text=True,
                              timeout=timeout, check=check, **kw)

    def start(self, host: str, cmd: Sequence[str], **kw: Any) -> subprocess.Popen[Any]:
        """Start `cmd` in `host`'s namespace, in a process group of its own; `close` ends it."""
        proc = subprocess.Popen(self.argv(host, cmd), start_new_session=True, **kw)
        self.procs.append(proc)
        return proc

    def listening(self, host: str, port: int) -> bool:
        """Whether a TCP socket listens on `port` in `host`'s namespace (read with ss, so the
        probe is no client: the plant and netem take the first client as their peer)."""
        r = self.run(host, ["ss", "-Hltn", f"sport = :{port}"])
        return r.returncode == 0 and bool(r.stdout.strip())

    def wait_listening(self, host: str, port: int, proc: subprocess.Popen[Any] | None = None,
                       timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.listening(host, port):
                return
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{proc.args!r} exited ({proc.returncode}) before it "
                                   f"listened on {host}:{port}")
            time.sleep(0.1)
        raise TimeoutError(f"nothing listened on {host}:{port} within {timeout} s")

    @staticmethod
    def stop(proc: subprocess.Popen[Any], sig: int = signal.SIGINT,
             timeout: float = 15) -> int:
        """Signal `proc`'s process group (SIGINT: Ctrl-C), then SIGKILL after `timeout` s."""
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(5)
        return proc.returncode

    def close(self) -> None:
        """Kill every process started in the namespaces and delete them. Never raises."""
        for proc in self.procs:
            try:
                self.stop(proc, signal.SIGTERM, timeout=5)
            except Exception:
                pass
        for ns in self.ns.values():
            try:
                _delete(ns)
            except Exception:
                pass

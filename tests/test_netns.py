"""The README's lab across machines ("Across machines: rig, net, ops"), run as written on three
network namespaces (tests/netns.py) that carry the README's example addresses: rig (the plant),
net (netem, and the zenoh router) and ops (the controller), with no way from rig to ops but an
application on net. Each command block the README marks `<!-- netns:MODE:HOST -->` runs
verbatim on its host, in a directory of that host's own, with `hil` on PATH (the project's
venv) and the README's key steps done first (`netns:keygen` on rig, its file copied to the
other two as the README says, `netns:env` before every command). Needs root; skipped without.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from netns import HOSTS, Topology


def _reaches(topo: Topology, src: str, addr: str, port: int) -> bool:
    code = (f"import socket\ntry:\n socket.create_connection(({addr!r}, {port}), timeout=1.5)"
            f"\nexcept OSError as e:\n print(e); raise SystemExit(1)")
    return topo.run(src, [sys.executable, "-c", code]).returncode == 0


def _assert_isolated(topo: Topology) -> None:
    """A TCP listener on ops: net reaches it, rig does not (the route is there, via net, but
    net does not forward)."""
    server = topo.start("ops", [sys.executable, "-c",
                                "import socket, time; s = socket.create_server(('0.0.0.0', 9))"
                                "; time.sleep(60)"])
    topo.wait_listening("ops", 9, server)
    assert _reaches(topo, "net", "198.51.100.20", 9)
    assert not _reaches(topo, "rig", "198.51.100.20", 9)
    assert not _reaches(topo, "ops", "192.0.2.10", 9)  # nor the other way
    topo.stop(server, signal.SIGKILL)


@pytest.mark.slow
def test_topology_separates_rig_from_ops(topology: Topology) -> None:
    topo = topology
    assert topo.run("net", ["sysctl", "-n", "net.ipv4.ip_forward"]).stdout.strip() == "0"
    addrs = {h: topo.run(h, ["ip", "-4", "-o", "addr", "show"]).stdout for h in HOSTS}
    assert "192.0.2.10/24" in addrs["rig"] and "198.51.100.20/24" in addrs["ops"]
    assert "192.0.2.1/24" in addrs["net"] and "198.51.100.1/24" in addrs["net"]
    assert all(" lo " in a for a in addrs.values())  # lo is up (it has its address)
    _assert_isolated(topo)


def _gone(pid: int) -> bool:
    """No such process, or only its zombie (killed, not yet reaped by its new parent)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.slow
def test_teardown_kills_everything_and_sweeps_leftovers(_netns_available: None) -> None:
    import netns

    topo = Topology.create()
    try:
        # one that ignores SIGTERM, one that left our process group (setsid) to live on
        stubborn = topo.start("rig", [sys.executable, "-c", "import signal, time; signal.signal("
                                      "signal.SIGTERM, signal.SIG_IGN); time.sleep(120)"])
        topo.run("ops", ["sh", "-c", "setsid sleep 120 > /dev/null 2>&1 < /dev/null &"])
        escaped = subprocess.run(["ip", "netns", "pids", topo.ns["ops"]], capture_output=True,
                                 text=True, check=True).stdout.split()
        assert len(escaped) == 1
    finally:
        topo.close()
    assert stubborn.poll() is not None
    time.sleep(0.2)
    assert all(_gone(int(pid)) for pid in escaped)
    assert not set(topo.ns.values()) & set(netns.list_namespaces())
    # a leftover of a run that is gone (its pid no longer exists) is swept; ours is kept
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale, ours = f"{netns.PREFIX}{dead.pid}x1rig", f"{netns.PREFIX}{os.getpid()}x999net"
    for ns in (stale, ours):
        subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        assert stale in netns.sweep_stale()
        assert stale not in netns.list_namespaces() and ours in netns.list_namespaces()
    finally:
        for ns in (stale, ours):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

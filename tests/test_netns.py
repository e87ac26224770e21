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
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from netns import HOSTS, Topology

from hil.recording.read import read_tables

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BLOCK = re.compile(r"<!-- netns:(\w+)(?::(\w+))? -->\s*\n```(?:bash|sh)\n(.*?)```", re.S)
SIGNED = "frames signed and verified with the session key"


def readme_blocks() -> dict[str, list[tuple[str | None, str]]]:
    """{mode: [(host, command text), ...]} in README order."""
    blocks: dict[str, list[tuple[str | None, str]]] = {}
    for mode, host, text in BLOCK.findall(README.read_text()):
        blocks.setdefault(mode, []).append((host or None, text.strip()))
    return blocks


def test_readme_has_every_mode_on_every_host() -> None:
    blocks = readme_blocks()
    assert [h for h, _ in blocks["keygen"]] == [None] and len(blocks["env"]) == 1
    for mode in ("tcp", "peers", "router"):
        hosts = [h for h, _ in blocks[mode]]
        assert set(hosts) == set(HOSTS), (mode, hosts)
        assert hosts[-1] == "ops" and hosts.index("rig") < hosts.index("net" if mode != "router"
                                                                       else "ops")
        for host, text in blocks[mode]:
            assert text.startswith("hil ") and "\n" not in text, (mode, host, text)
    routers = [t for h, t in blocks["router"] if "zenoh-router" in t]
    assert len(routers) == 1 and blocks["router"][0] == ("net", routers[0])


def _endpoints(cmd: str, flag: str) -> list[tuple[str, int]]:
    argv = shlex.split(cmd)
    if flag not in argv:
        return []
    out = []
    for ep in argv[argv.index(flag) + 1].split(","):
        host, _, port = ep.removeprefix("tcp/").rpartition(":")
        out.append((host, int(port)))
    return out


def _connected(topo: Topology, host: str, addr: str, port: int) -> bool:
    r = topo.run(host, ["ss", "-Htn", "state", "established", "dst", addr,
                        "dport", "=", f":{port}"])
    return r.returncode == 0 and bool(r.stdout.strip())


def _wait_ready(topo: Topology, host: str, cmd: str, proc: subprocess.Popen[Any],
                timeout: float = 40) -> None:
    """Until the command listens where it says (--listen) and reached what it connects to
    (--connect): watched from outside with ss, never probed with a client of our own."""
    for _, port in _endpoints(cmd, "--listen"):
        topo.wait_listening(host, port, proc, timeout)
    deadline = time.monotonic() + timeout
    for addr, port in _endpoints(cmd, "--connect"):
        while not _connected(topo, host, addr, port):
            assert proc.poll() is None, f"{cmd!r} exited ({proc.returncode})"
            assert time.monotonic() < deadline, f"{cmd!r} did not reach {addr}:{port}"
            time.sleep(0.1)


def _reaches(topo: Topology, src: str, addr: str, port: int) -> bool:
    code = (f"import socket\ntry:\n socket.create_connection(({addr!r}, {port}), timeout=1.5)"
            f"\nexcept OSError as e:\n print(e); raise SystemExit(1)")
    return topo.run(src, [sys.executable, "-c", code]).returncode == 0


def _assert_isolated(topo: Topology, both_ways: bool = False) -> None:
    """A TCP listener on ops (and rig): net reaches it, rig (ops) does not. The route is
    there, via net, but net does not forward."""
    pairs = [("ops", "198.51.100.20", "rig")] + ([("rig", "192.0.2.10", "ops")] if both_ways
                                                 else [])
    for host, addr, other in pairs:
        server = topo.start(host, [sys.executable, "-c", "import socket, time; s = socket."
                                   "create_server(('0.0.0.0', 9)); time.sleep(60)"])
        topo.wait_listening(host, 9, server)
        assert _reaches(topo, "net", addr, 9)
        assert not _reaches(topo, other, addr, 9)
        topo.stop(server, signal.SIGKILL)


@pytest.mark.slow
def test_topology_separates_rig_from_ops(topology: Topology) -> None:
    topo = topology
    assert topo.run("net", ["sysctl", "-n", "net.ipv4.ip_forward"]).stdout.strip() == "0"
    addrs = {h: topo.run(h, ["ip", "-4", "-o", "addr", "show"]).stdout for h in HOSTS}
    assert "192.0.2.10/24" in addrs["rig"] and "198.51.100.20/24" in addrs["ops"]
    assert "192.0.2.1/24" in addrs["net"] and "198.51.100.1/24" in addrs["net"]
    assert all(" lo " in a for a in addrs.values())  # lo is up (it has its address)
    _assert_isolated(topo, both_ways=True)


def _run_session(topo: Topology, mode: str, work: Path) -> dict[str, Path]:
    blocks = readme_blocks()
    dirs = {h: work / h for h in HOSTS}
    for d in dirs.values():
        d.mkdir()
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    for var in [v for v in env if v.startswith("HIL_")]:
        del env[var]  # only what the README sets
    (_, keygen), = blocks["keygen"]
    assert topo.run("rig", ["sh", "-ec", keygen], cwd=dirs["rig"], env=env).returncode == 0
    for h in ("net", "ops"):  # the README's "copy session.key to the other two"
        shutil.copy2(dirs["rig"] / "session.key", dirs[h] / "session.key")
    (_, setup), = blocks["env"]
    logs: list[tuple[str, str, Path, subprocess.Popen[Any]]] = []
    # `exec`: the command is the process, as a foreground job of a terminal is for Ctrl-C
    for i, (host, cmd) in enumerate(blocks[mode]):
        assert host is not None
        log = dirs[host] / f"{i}-{shlex.split(cmd)[1]}.log"
        with log.open("w") as out:
            proc = topo.start(host, ["sh", "-ec", f"{setup}\nexec {cmd}"], cwd=dirs[host], env=env,
                              stdout=out, stderr=subprocess.STDOUT)
        logs.append((host, cmd, log, proc))
        if host != "ops":
            _wait_ready(topo, host, cmd, proc)

    def tails() -> str:
        return "\n".join(f"--- {lg}\n{lg.read_text()[-2500:]}" for _, _, lg, _ in logs)

    _, _, _, controller = logs[-1]
    _assert_isolated(topo)  # while the session runs: rig still cannot reach ops
    try:
        controller.wait(60)
    except subprocess.TimeoutExpired:
        pytest.fail("the controller did not end after its --duration\n" + tails())
    assert controller.returncode == 0, tails()
    for _, cmd, _, proc in reversed(logs[:-1]):  # Ctrl-C: netem, the plant (the router)
        assert proc.poll() is None, f"{cmd!r} ended before Ctrl-C\n" + tails()
        assert topo.stop(proc, signal.SIGINT) == 0, tails()
    for _, cmd, log, _ in logs:
        if "zenoh-router" not in cmd:
            assert SIGNED in log.read_text(), (cmd, log.read_text()[-2000:])
    return dirs


def _check_recordings(dirs: dict[str, Path]) -> None:
    plant = read_tables(dirs["rig"] / "plant.mcap")
    netem = read_tables(dirs["net"] / "netem.mcap")
    ctrl = read_tables(dirs["ops"] / "controller.mcap")
    # no frame was refused for its tag: all three hold the one key
    for name, rec in (("plant", plant), ("netem", netem), ("controller", ctrl)):
        ev = rec["/events"]
        auth = [d for k, d in zip(ev["kind"], ev["detail"], strict=True)
                if k == "frame_rejected" and "auth" in d] if len(ev) else []
        assert auth == [], (name, auth)
    # the controller computed and sent commands through the 8 s, and the plant applied them:
    # each round trip it measured is one netem delayed by its own draw (no other path)
    assert len(ctrl["/controller/command"]) > 300
    rtt = plant["/link/rtt"]
    assert len(rtt) > 200
    shim = netem["/netem/delay"]
    down = shim["direction"] == "downlink"
    assert down.sum() > 300 and (~down).sum() > 1000  # commands down, states up
    # netem aims each command at the echoed sample's stamp + its draw, and releases it early
    # by its measured release-to-plant latency (the lead: --lead auto, a few ms through a
    # loaded router): measured minus drawn, plus that lead, is the path from netem's release
    # to the plant's tick, never negative. A shim that released on arrival, or a path that
    # bypassed it, would put most commands 10-40 ms early.
    seq = shim["frame_seq"][down]
    drawn = dict(zip(seq, shim["drawn_s"][down], strict=True))
    lead = dict(zip(seq, (shim["anchor_ns"][down] - shim["scheduled_ns"][down]) * 1e-9
                    + shim["drawn_s"][down], strict=True))
    pairs = [(r - drawn[c], lead[c]) for r, c in zip(rtt["rtt_s"], rtt["command_seq"],
                                                     strict=True) if c in drawn]
    assert len(pairs) > 0.9 * len(rtt)
    excess, leads = np.array(pairs).T
    assert np.mean(excess + leads < -1e-3) < 0.02, "commands reached the plant before their RTT"
    assert np.median(excess) < 0.010  # within one controller period of the draw
    # tracking: the reference's first pulse (0.05 -> 0.15 m) is followed, loosely
    ref = ctrl["/controller/reference"]
    state = plant["/plant/state"]
    x, t = state["position_m"], state["stamp_ns"]
    assert np.isfinite(x).all() and x.max() > 0.14 and x.max() < 0.17
    hi = ref["reference_m"] > 0.1
    start = int(np.argmax(hi))
    end = start + int(np.argmax(~hi[start:]))  # the first sample after the first pulse
    assert hi[start] and end > start + 100, "no whole pulse in the controller's 8 s"
    t0, t1 = ref["stamp_ns"][start], ref["stamp_ns"][end]
    before = (t > t0 - 200_000_000) & (t < t0)
    assert before.sum() > 100 and np.abs(x[before] - 0.05).max() < 0.005  # from 0.05 m
    late = (t > t1 - 500_000_000) & (t < t1)  # the pulse's last 0.5 s: settled at 0.15 m
    assert late.sum() > 500 and np.abs(x[late] - 0.15).max() < 0.01, x[late]

@pytest.mark.slow
@pytest.mark.parametrize("mode", ["tcp", "peers", "router"])
def test_readme_lab_across_machines(topology: Topology, tmp_path: Path, mode: str) -> None:
    dirs = _run_session(topology, mode, tmp_path)
    _check_recordings(dirs)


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

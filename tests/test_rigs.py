"""Several rigs on one zenoh router (issue 17, item 2), with real processes: `hil lab --rigs`,
and rig isolation: a party holding rig A's key never drives rig B, and nothing of A's session
is counted in B's statistics."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Node

from hil.link import free_tcp_port, open_link
from hil.protocol import wire
from hil.recording.read import read_metadata, read_tables, recording_info

KEY_A, KEY_B = "a1" * 32, "b2" * 32
DELAY = "gamma:shape=2,scale=0.005,loc=0.005"


def _router(tmp_path: Path) -> tuple[Node, str]:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = Node(["hil", "zenoh-router", "--listen", ep, "--duration", "0"], status=False)
    deadline = time.monotonic() + 60
    while True:
        assert router.proc.poll() is None, router.stderr[-2000:]
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return router, ep
        except OSError:
            assert time.monotonic() < deadline, "the router did not listen"
            time.sleep(0.1)


def _rig(name: str, key: str, router: str, out: Path) -> dict[str, Node]:
    """One rig's three nodes, each a zenoh client of the router, as `hil lab --rigs` runs it."""
    out.mkdir()
    env = dict(os.environ, HIL_KEY=key)
    common = ["--transport", "zenoh", "--zenoh-mode", "client", "--connect", router,
              "--duration", "0", "--delay", DELAY]
    prefix = f"hil/test/{name}"
    plant = Node(["plant_node", *common, "--prefix", f"{prefix}/plant", "--rt-priority", "0",
                  "--cpu", "none", "--record", str(out / "plant.mcap")], env=env).ready()
    netem = Node(["netem", *common, "--plant-prefix", f"{prefix}/plant", "--controller-prefix",
                  f"{prefix}/controller", "--rt-priority", "0",
                  "--record", str(out / "netem.mcap")], env=env).ready()
    controller = Node(["controller_node", *common, "--prefix", f"{prefix}/controller",
                       "--profile", "const:0.1", "--record", str(out / "controller.mcap")],
                      env=env).ready()
    return {"plant": plant, "netem": netem, "controller": controller}


def _stats_event(path: Path, source: str) -> dict:
    """The node's closing statistics as its recording holds them (/events, kind "stats")."""
    ev = read_tables(path)["/events"]
    found = [json.loads(d) for k, s, d in zip(ev["kind"], ev["source"], ev["detail"],
                                             strict=True) if k == "stats" and s == source]
    assert found, f"no stats event in {path}"
    return found[-1]


def _owners(path: Path) -> set[str]:
    """The controller ids the plant's recording says drove it ("owner" events)."""
    ev = read_tables(path, ["/events"])["/events"]
    return {d.split()[1] for k, d in zip(ev["kind"], ev["detail"], strict=True)
            if k == "owner"}


@pytest.mark.slow
def test_a_holder_of_rig_a_key_never_drives_rig_b(tmp_path: Path) -> None:
    router, ep = _router(tmp_path)
    a = _rig("rigA", KEY_A, ep, tmp_path / "rigA")
    b = _rig("rigB", KEY_B, ep, tmp_path / "rigB")
    for rig in (a, b):  # both loops closed: each plant measures its own RTTs
        rig["plant"].until(lambda s: s.get("rtt_s") is not None and s.get("owner"))
    env_a = dict(os.environ, HIL_KEY=KEY_A)
    # 1. A real controller holding A's key, on B's plant prefix (past B's netem). It cannot
    # read B's samples (their tags fail with A's key), so it has nothing to answer: only its
    # HELLO reaches B's plant.
    rogue = Node(["controller_node", "--transport", "zenoh", "--zenoh-mode", "client",
                  "--connect", ep, "--prefix", "hil/test/rigB/plant", "--duration", "3",
                  "--delay", DELAY, "--profile", "const:0.2"], env=env_a)
    # 2. Signed A-frames onto B's command key: every genuine command of rig A's session, as
    # netem A delivers it to plant A, copied byte for byte; and answers to B's own samples
    # (they are readable), well-formed and signed with A's key, carrying B's session id.
    key_a = bytes.fromhex(KEY_A)
    relayed = forged = 0
    states_b = wire.Decoder(verify=False)
    with open_link("zenoh", "controller", connect=ep, mode="client",
                   prefix="hil/test/rigB/plant") as to_b, \
            open_link("zenoh", "plant", connect=ep, mode="client",
                      prefix="hil/test/rigA/plant") as from_a:
        seq, ident = 0, random.SystemRandom().randrange(1, 1 << 32)
        end = time.monotonic() + 4.0
        while time.monotonic() < end:  # bounded: 4 s
            genuine = from_a.recv(0.002)
            if genuine is not None:
                to_b.send(genuine)
                relayed += 1
            state = states_b.try_decode(to_b.recv(0) or b"")
            if isinstance(state, wire.State) and state.seq % 4 == 0:
                seq += 1
                to_b.send(wire.Command(seq=seq, stamp_ns=time.time_ns(), u=1.0,
                                       echo_seq=state.seq, echo_stamp_ns=state.stamp_ns,
                                       session=state.session,
                                       controller_id=ident).encode(key_a))
                forged += 1
    rogue_final = rogue.final()
    sent = relayed + forged
    assert relayed > 50 and forged > 50, (relayed, forged)
    finals = {}
    for name, rig in (("A", a), ("B", b)):
        for node in ("plant", "netem", "controller"):  # plants first
            finals[name, node] = rig[node].end()
    router.signal(signal.SIGINT)
    assert router.wait() == 0
    pb, cb, pa = finals["B", "plant"], finals["B", "controller"], finals["A", "plant"]
    # The rogue controller never got a sample of B to answer: every one failed its tag.
    assert rogue_final["commands"] == 0 and rogue_final["rejected"].get("auth", 0) > 0
    # B's plant: every A-frame an authentication failure (zenoh may drop a few on the way
    # with drop congestion control, so at least 90 % of them arrived, none beyond them).
    auth = pb["rejected"].get("auth", 0)
    assert 0.9 * sent <= auth <= sent + 10, (auth, relayed, forged)
    # No A-frame got past its tag: none was refused for its session or its owner (stale and
    # reordered ones are B's own commands, late on a loaded host)
    assert not {"session", "not_owner"} & set(pb["rejected"]), pb["rejected"]
    # Only B's controller ever drove B (on a loaded host it may lapse and claim B again)
    owners_b = _owners(tmp_path / "rigB" / "plant.mcap")
    assert len(owners_b) == 1 and pb["owners"] >= 1, owners_b
    assert f"{ident:08x}" not in owners_b  # not the forger (nor A's controller: below)
    assert pb["accepted"] <= cb["commands"]
    # The recording counts the same rejections (the plant's closing stats event)
    rec = _stats_event(tmp_path / "rigB" / "plant.mcap", "plant")
    assert rec["rejected"]["auth"] == auth and rec["accepted"] == pb["accepted"]
    # Every RTT B's plant counted is one of B's controller's commands: its seq, the sample it
    # echoes and that sample's stamp (A's commands echo A's samples, stamped by another
    # clock phase); and none of A's.
    rtt = read_tables(tmp_path / "rigB" / "plant.mcap")["/link/rtt"]
    assert len(rtt) > 100
    echo_stamp = rtt["stamp_ns"] - np.round(rtt["rtt_s"] * 1e9).astype(np.int64)

    def matched(controller: Path) -> np.ndarray:
        cmd = read_tables(controller)["/controller/command"]
        sent_by = {(int(s), int(e)): int(t) for s, e, t in zip(
            cmd["seq"], cmd["echo_seq"], cmd["echo_stamp_ns"], strict=True)}
        return np.array([abs(sent_by.get((int(c), int(e)), -10**18) - int(t)) < 2000
                         for c, e, t in zip(rtt["command_seq"], rtt["seq"], echo_stamp,
                                            strict=True)])

    assert matched(tmp_path / "rigB" / "controller.mcap").all()
    assert not matched(tmp_path / "rigA" / "controller.mcap").any()
    # Rig A itself was untouched, and ran closed-loop throughout
    assert "auth" not in pa["rejected"] and pa["accepted"] > 100
    owners_a = _owners(tmp_path / "rigA" / "plant.mcap")
    assert len(owners_a) == 1 and not owners_a & owners_b
    for rig in ("rigA", "rigB"):
        for node in ("plant", "netem", "controller"):
            assert sum(recording_info(tmp_path / rig / f"{node}.mcap")
                       .message_counts.values()) > 0


@pytest.mark.slow
def test_lab_rigs_runs_n_rigs_on_one_router(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--rigs", "2", "--duration", "6",
                        "--no-live", "--out", str(out), "--seed", "3", "--delay", DELAY],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["rigs"]) == ["rig1", "rig2"]
    prefixes = set()
    for rig, fig in summary["rigs"].items():
        assert fig["prefix"].endswith(f"/{rig}")
        assert fig["rtt_n"] > 100 and fig["rtt_p50_s"] <= fig["rtt_p99_s"]
        assert fig["ticks"] > 6 * 2000 * 0.9 and fig["overruns"] is not None
        assert "auth" not in (fig["rejected"] or {})
        for node in ("plant", "netem", "controller"):
            info = recording_info(out / rig / f"{node}.mcap")
            assert sum(info.message_counts.values()) > 0, (rig, node)
        log = (out / rig / "plant.log").read_text()
        assert "signed and verified with the session key" in log
        meta = read_metadata(out / rig / "plant.mcap")["session"]
        assert fig["prefix"] in json.dumps(meta) and "client" in json.dumps(meta)
        prefixes.add(fig["prefix"])
    assert len(prefixes) == 2
    router = summary["router"]
    assert router["cpu_s"] >= 0 and 0 <= router["cpu_fraction_of_one_core"] <= 2
    assert json.loads((out / "session.json").read_text())["session"]["key"] == ""
    assert (out / "router.log").exists()


def test_lab_rigs_refuses_tcp(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--rigs", "2", "--transport", "tcp",
                        "--no-live", "--out", str(out)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    assert "--rigs 2: several rigs share one zenoh router" in p.stderr, p.stderr
    assert not out.exists()

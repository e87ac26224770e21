"""Who may command the plant: with a session key, a client that knows the protocol but not the
key cannot move the cylinder (real processes over TCP); and every decoder survives 100,000
generated inputs, each rejected and counted."""

from __future__ import annotations

import ipaddress
import os
import random
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest
from helpers import Node

from hil.link import free_tcp_port
from hil.protocol import wire
from hil.recording.read import read_tables

KEY = "6b" * 32


def _tree(pid: int) -> list[int]:
    """`pid` and its descendants (a node's link helper and recorder processes)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
    return out


def _listening(pid: int) -> list[ipaddress.IPv4Address | ipaddress.IPv6Address]:
    """The address of every TCP socket process `pid` (or a child of it) listens on."""
    inodes = set()
    for p in _tree(pid):
        try:
            fds = list(Path(f"/proc/{p}/fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] != "0A" or cols[9] not in inodes:  # 0A: LISTEN
                continue
            raw = bytes.fromhex(cols[1].split(":")[0])
            # /proc prints each 32-bit word in host (little-endian) order
            found.append(ipaddress.ip_address(b"".join(raw[i:i + 4][::-1]
                                                       for i in range(0, len(raw), 4))))
    return found


@pytest.mark.slow
@pytest.mark.parametrize(("args", "loopback"), [
    (["plant_node", "--transport", "tcp"], True),
    (["plant_node", "--transport", "zenoh"], True),
    (["netem", "--transport", "tcp"], True),
    (["netem", "--transport", "zenoh"], True),
    (["hil", "zenoh-router"], True),
    # configured otherwise, and the check sees it
    (["plant_node", "--transport", "tcp", "--listen", "0.0.0.0:0"], False),
], ids=lambda a: "-".join(a) if isinstance(a, list) else str(a))
def test_servers_listen_on_loopback_only_unless_configured(args: list[str],
                                                           loopback: bool) -> None:
    duration = ["--duration", "20"] if args[0] != "hil" else []
    proc = subprocess.Popen([sys.executable, "-m", *args, *duration],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, HIL_KEY=KEY))
    try:
        deadline = time.monotonic() + 60
        sockets: list = []
        while not sockets and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            sockets = _listening(proc.pid)
        time.sleep(0.5)  # let every listener come up
        if proc.poll() is not None:
            err = proc.stderr.read()
            if "in use" in err:
                pytest.skip(f"a default port of {args} is taken on this machine")
            pytest.fail(f"{args} exited: {err[-2000:]}")
        sockets = _listening(proc.pid)
        assert sockets, f"{args} listens on nothing"
        assert all(a.is_loopback for a in sockets) is loopback, sockets
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("node", ["plant_node", "netem"])
def test_no_node_listens_beyond_localhost_without_a_key(node: str) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("HIL_KEY", "HIL_KEY_FILE")}
    run = subprocess.run([sys.executable, "-m", node, "--transport", "tcp", "--listen",
                          "0.0.0.0:0", "--duration", "1"], capture_output=True, text=True,
                         timeout=60, env=env)
    assert run.returncode == 2
    assert "no session key is set" in run.stderr and "HIL_INSECURE" in run.stderr
    run = subprocess.run([sys.executable, "-m", node, "--transport", "tcp", "--listen",
                          "0.0.0.0:0", "--duration", "0.5"], capture_output=True, text=True,
                         timeout=60, env=dict(env, HIL_INSECURE="1"))
    assert run.returncode == 0, run.stderr[-2000:]


@pytest.mark.slow
def test_a_controller_without_the_key_cannot_move_the_cylinder(tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    plant_env = dict(os.environ, HIL_KEY=KEY)
    rogue_env = {k: v for k, v in os.environ.items() if k != "HIL_KEY"}
    plant = Node(["plant_node", "--transport", "tcp", "--listen", ep, "--duration", "0",
                  "--record", str(tmp_path / "plant.mcap"), "--rt-priority", "0"],
                 env=plant_env).ready()
    rogue = subprocess.run(  # a correct controller, with no key
        [sys.executable, "-m", "controller_node", "--transport", "tcp", "--connect", ep,
         "--duration", "3", "--profile", "const:0.15"],
        capture_output=True, text=True, timeout=60, env=rogue_env)
    final = plant.end()
    assert rogue.returncode in (0, 2)
    # Over TCP it never held the plant's slot: its frames fail the admission test (P-23), so
    # it got no sample to answer and none of its frames reached the valve's checks.
    assert final["link"]["unadmitted"] >= 1 and final["link"]["refused"] >= 1
    assert final["link"]["sent"] == 0  # not one sample went to it
    assert final["owners"] == 0 and final["accepted"] == 0  # it never got to own the plant
    state = read_tables(tmp_path / "plant.mcap")["/plant/state"]
    assert state["position_m"].min() == state["position_m"].max() == pytest.approx(0.05)
    assert (state["valve_applied"] == 0).all()


@pytest.mark.slow
def test_a_zenoh_rogue_that_reads_the_states_but_signs_with_another_key_is_ignored(
        tmp_path: Path) -> None:
    from hil.link import open_link

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    plant = Node(["plant_node", "--transport", "zenoh", "--listen", ep, "--duration", "0",
                  "--record", str(tmp_path / "plant.mcap"), "--rt-priority", "0"],
                 env=dict(os.environ, HIL_KEY=KEY)).ready()
    wrong = bytes.fromhex("5a" * 32)
    reader = wire.Decoder(verify=False)  # it can read the samples: they are not secret
    sent = 0
    with open_link("zenoh", "controller", connect=ep) as link:
        end = time.monotonic() + 3.0
        seq = 0
        while time.monotonic() < end and plant.proc.poll() is None:
            frame = reader.try_decode(link.recv(0.01) or b"")
            if isinstance(frame, wire.State):  # answer it exactly as a controller would
                seq += 1
                link.send(wire.Command(seq=seq, stamp_ns=time.time_ns(), u=1.0,
                                       echo_seq=frame.seq, echo_stamp_ns=frame.stamp_ns,
                                       session=frame.session, controller_id=77).encode(wrong))
                sent += 1
                time.sleep(0.005)
    final = plant.end()
    assert sent > 100
    assert final["rejected"]["auth"] >= 0.9 * sent and final["owners"] == 0
    state = read_tables(tmp_path / "plant.mcap")["/plant/state"]
    assert state["position_m"].min() == state["position_m"].max() == pytest.approx(0.05)
    assert (state["valve_applied"] == 0).all()


def test_the_keyed_controller_is_obeyed(tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    env = dict(os.environ, HIL_KEY=KEY)
    plant = Node(["plant_node", "--transport", "tcp", "--listen", ep, "--duration", "0",
                  "--rt-priority", "0"], env=env).ready()
    subprocess.run([sys.executable, "-m", "controller_node", "--transport", "tcp", "--connect",
                    ep, "--duration", "2", "--profile", "const:0.1"], capture_output=True,
                   text=True, timeout=60, env=env, check=True)
    final = plant.end()
    assert final["commands"] > 100 and not final["rejected"]
    assert final["accepted"] == final["commands"]


def test_every_decoder_rejects_100k_generated_inputs_without_crashing() -> None:
    rng = random.Random(1234)
    key = bytes.fromhex(KEY)
    decoders = [wire.Decoder(), wire.Decoder(key), wire.Decoder(key, session=77)]
    valid = [wire.State(seq=3, stamp_ns=10, position_m=0.1, session=77).encode(key),
             wire.Command(seq=4, stamp_ns=11, u=0.5, echo_seq=3, echo_stamp_ns=10,
                          session=77).encode(key),
             wire.Hello(seq=1, stamp_ns=12, role=wire.ROLE_PLANT, period_ns=500_000,
                        session=77).encode(key)]
    n = accepted_unkeyed = 0
    for i in range(100_000):
        base = bytearray(rng.choice(valid))
        kind = i % 4
        if kind == 0:      # random bytes of a random length
            data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 130)))
        elif kind == 1:    # one to four flipped bytes
            for _ in range(rng.randrange(1, 5)):
                base[rng.randrange(len(base))] ^= rng.randrange(1, 256)
            data = bytes(base)
        elif kind == 2:    # truncated or extended
            cut = rng.randrange(0, len(base) + 8)
            data = bytes(base[:cut]) + bytes(rng.getrandbits(8) for _ in range(max(0, cut
                                                                                  - len(base))))
        else:              # NaN / inf / out-of-range values, with a valid CRC again, so the
            off = rng.randrange(24, len(base) - 28)  # value checks (not the CRC) must catch it
            base[off:off + 8] = rng.choice([b"\x00\x00\x00\x00\x00\x00\xf8\x7f",
                                            b"\x00\x00\x00\x00\x00\x00\xf0\x7f",
                                            b"\x00\x00\x00\x00\x00\x00\x14\x40"])
            base[-4:] = struct.pack("<I", zlib.crc32(bytes(base[:-4])))
            data = bytes(base)
        if data in valid:
            continue
        n += 1
        for d in decoders[1:]:  # keyed: the tag covers every byte, nothing else gets through
            assert d.try_decode(data) is None
        frame = decoders[0].try_decode(data)  # unkeyed (no authentication configured):
        if frame is not None:                 # only frames whose every value is valid
            frame.encode()                    # (encode re-checks them all; raises if not)
            accepted_unkeyed += 1
    for d in decoders[1:]:
        assert d.rejected_total == n and d.accepted == 0
    assert decoders[0].rejected_total + accepted_unkeyed == n
    reasons = decoders[0].rejected
    assert reasons["crc"] > 0 and reasons["size"] > 0 and reasons["value"] > 0

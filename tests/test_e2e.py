"""The two nodes as two OS processes over real sockets (TCP and zenoh), 5 s of the square
pulse; the position tracks the reference, asserted on the recorded files."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Node

from hil.link import free_tcp_port
from hil.recording.read import read_tables


def run_pair(tmp: Path, transport: str, extra_plant: list[str] | None = None,
             extra_ctrl: list[str] | None = None, *, plant_listens: bool = True,
             seconds: float = 5.0) -> tuple[dict, dict]:
    """Plant and controller until the controller has run the loop for `seconds` (the plant
    listens, or, plant_listens False, a target that can only be a TCP client, the controller
    does). Each side runs until stopped: a slow start-up on a busy host shortens nothing."""
    port = free_tcp_port()
    ep = f"127.0.0.1:{port}" if transport == "tcp" else f"tcp/127.0.0.1:{port}"
    prefix = ["--prefix", f"test/e2e{port}"] if transport == "zenoh" else []
    plant_side, ctrl_side = ("--listen", "--connect") if plant_listens else \
        ("--connect", "--listen")
    plant_args = ["plant_node", "--transport", transport, plant_side, ep, "--duration", "0",
                  "--record", str(tmp / "plant.mcap"), "--rt-priority", "0", *prefix,
                  *(extra_plant or [])]
    ctrl_args = ["controller_node", "--transport", transport, ctrl_side, ep, "--duration",
                 "0", "--record", str(tmp / "controller.mcap"), *prefix, *(extra_ctrl or [])]
    first, second = (plant_args, ctrl_args) if plant_listens else (ctrl_args, plant_args)
    nodes = [Node(first)]
    try:
        nodes[0].ready()
        nodes.append(Node(second))
        ctrl = nodes[1] if plant_listens else nodes[0]
        plant = nodes[0] if plant_listens else nodes[1]
        ctrl.until(lambda s: s.get("position_m") is not None)  # it has the plant's samples
        time.sleep(seconds)
        ctrl.signal(signal.SIGTERM)
        ctrl_final = ctrl.final()
        plant.signal(signal.SIGTERM)
        return {"final": plant.final()}, {"final": ctrl_final}
    finally:
        for n in nodes:
            n.stop()


@pytest.mark.slow
@pytest.mark.parametrize("transport, plant_listens",
                         [("tcp", True), ("zenoh", True), ("tcp", False)],
                         ids=["tcp", "zenoh", "tcp-controller-listens"])
def test_two_processes_track_the_square_pulse(tmp_path: Path, transport: str,
                                              plant_listens: bool) -> None:
    plant, ctrl = run_pair(tmp_path, transport, plant_listens=plant_listens)
    assert plant["final"]["commands"] > 300
    assert ctrl["final"]["plant_sessions"] == 1
    state = read_tables(tmp_path / "plant.mcap")["/plant/state"]
    cmd = read_tables(tmp_path / "controller.mcap")["/controller/command"]
    rtt = read_tables(tmp_path / "plant.mcap")["/link/rtt"]
    # the reference the controller ran, zero-order held onto the plant's sample stamps
    order = np.searchsorted(cmd["stamp_ns"], state["stamp_ns"], side="right") - 1
    active = order >= 0
    ref = np.where(active, cmd["reference_m"][np.maximum(order, 0)], np.nan)
    x = state["position_m"]
    t_up = cmd["stamp_ns"][np.argmax(cmd["reference_m"] > 0.1)]
    after = (state["stamp_ns"] > t_up + 2.5e9) & active & (ref > 0.1)
    assert after.sum() > 200
    assert np.all(np.abs(x[after] - 0.15) < 5e-3)       # it followed the pulse up
    assert x[active].max() < 0.15 * 1.005 + 1e-3         # without overshoot
    assert len(rtt) > 300 and np.median(rtt["rtt_s"]) < 0.02  # no injected delay here


@pytest.mark.slow
def test_bus_recorder_records_the_frames_of_the_peers_it_joins(tmp_path: Path) -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    plant = Node(["plant_node", "--listen", ep, "--duration", "0", "--prefix", f"bus{port}/p",
                  "--rt-priority", "0"]).ready()
    bus = subprocess.Popen([sys.executable, "-m", "hil", "record-bus", "--connect", ep,
                            "--prefix", f"bus{port}", "--duration", "3",
                            "--record", str(tmp_path / "bus.mcap")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = bus.communicate(timeout=60)
    plant.end()
    assert bus.returncode == 0, err
    assert json.loads(out.strip().splitlines()[-1])["final"]["frames"] > 1000
    state = read_tables(tmp_path / "bus.mcap")["/bus/state"]
    assert len(state) > 1000
    assert set(state["key"]) == {f"bus{port}/p/state"}
    assert np.all(np.diff(state["seq"]) > 0)


def _wait_port(port: int, timeout_s: float = 60.0) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing listens on port {port}") from None
            time.sleep(0.1)


@pytest.mark.slow
def test_bus_recorder_as_a_router_client_records_both_directions(tmp_path: Path) -> None:
    """Plant, netem and controller all clients of `hil zenoh-router`, as the README's router
    setup; the bus recorder, a client of the same router, sees the STATE and the COMMAND
    frames on both sides of netem."""
    port = free_tcp_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    prefix = f"bus{port}"
    client = ["--transport", "zenoh", "--zenoh-mode", "client", "--connect", router_ep,
              "--duration", "0"]
    router = Node(["hil", "zenoh-router", "--listen", router_ep, "--duration", "0"],
                  status=False)
    nodes = [router]
    try:
        _wait_port(port)
        nodes.append(Node(["plant_node", *client, "--prefix", f"{prefix}/plant",
                           "--rt-priority", "0"]).ready())
        nodes.append(Node(["netem", *client, "--plant-prefix", f"{prefix}/plant",
                           "--controller-prefix", f"{prefix}/controller", "--rt-priority", "0",
                           "--delay", "const:0.01"]).ready())
        ctrl = Node(["controller_node", *client, "--prefix", f"{prefix}/controller",
                     "--delay", "const:0.01"])
        nodes.append(ctrl)
        ctrl.until(lambda s: s.get("position_m") is not None)
        bus = subprocess.run([sys.executable, "-m", "hil", "record-bus", *client[:-2],
                              "--prefix", prefix, "--duration", "3",
                              "--record", str(tmp_path / "bus.mcap")],
                             capture_output=True, text=True, timeout=120)
        assert bus.returncode == 0, bus.stderr
        final = json.loads(bus.stdout.strip().splitlines()[-1])["final"]
        ctrl.signal(signal.SIGTERM)
        ctrl.final()
    finally:
        for n in nodes:
            n.stop()
    tables = read_tables(tmp_path / "bus.mcap")
    state, cmd = tables["/bus/state"], tables["/bus/command"]
    # both sides of netem, both directions
    assert set(state["key"]) == {f"{prefix}/plant/state", f"{prefix}/controller/state"}
    assert set(cmd["key"]) == {f"{prefix}/plant/command", f"{prefix}/controller/command"}
    assert final["commands"] == len(cmd) and final["states"] == len(state)
    up = cmd["key"] == f"{prefix}/controller/command"   # as the controller sent them
    down = cmd["key"] == f"{prefix}/plant/command"      # as netem forwarded them
    assert up.sum() > 150  # 3 s at 100 Hz (some lost to a loaded host)
    # netem forwards each command unchanged: the plant side sees the controller's commands
    sent = dict(zip(cmd["seq"][up].tolist(), cmd["u"][up].tolist(), strict=True))
    forwarded = cmd["seq"][down].tolist()
    assert len(set(forwarded) & set(sent)) > 0.8 * min(len(forwarded), len(sent))
    assert all(sent[s] == u for s, u in zip(forwarded, cmd["u"][down].tolist(), strict=True)
               if s in sent)
    # and each echoes a STATE the plant published
    plant_seqs = set(state["seq"][state["key"] == f"{prefix}/plant/state"].tolist())
    assert np.isin(cmd["echo_seq"][up], list(plant_seqs)).mean() > 0.9

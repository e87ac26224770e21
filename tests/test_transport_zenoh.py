"""What only the zenoh transport has: newest-only receive, congestion control, keys, exit."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest
from test_transport_contract import ZenohHarness, state, wait_until

from hil.link import free_tcp_port as free_port
from hil.link import open_link
from hil.protocol import wire


@pytest.fixture
def harness():
    h = ZenohHarness()
    yield h
    h.close_all()


def test_keys_follow_role_and_prefix(harness) -> None:
    plant, controller = harness.pair()
    prefix = harness.plant_kw["prefix"]
    assert (plant.out_key, plant.in_key) == (f"{prefix}/state", f"{prefix}/command")
    assert (controller.out_key, controller.in_key) == (f"{prefix}/command", f"{prefix}/state")


def test_another_prefix_is_another_session(harness) -> None:
    plant, controller = harness.pair()
    stranger = open_link("zenoh", "controller", connect=harness.plant_kw["listen"],
                         prefix="hil/elsewhere")
    try:
        plant.send(state(1))
        assert controller.recv(5.0) == state(1)
        assert stranger.recv(0.1) is None
    finally:
        stranger.close()


def test_newest_only_never_goes_back_and_ends_on_the_newest(harness) -> None:
    harness.controller_kw["newest_only"] = True
    plant, controller = harness.pair()
    assert controller._capacity == 2  # zenoh RingChannel: newest frame + a stray wake-up
    for i in range(1, 201):
        plant.send(state(i))
    got = []
    for _ in range(5):  # DROP may shed the burst's tail: a paced last frame must get through
        plant.send(state(201))
        while (frame := controller.recv(1.0)) is not None:
            got.append(wire.decode(frame).seq)
            if got[-1] == 201:
                break
        if got and got[-1] == 201:
            break
    assert got[-1] == 201
    assert got == sorted(got)  # never goes back (201 may come twice: it was resent)
    assert controller.recv(0) is None


def test_block_congestion_control_makes_a_burst_lossless(harness) -> None:
    harness.plant_kw["congestion_control"] = "block"
    plant, controller = harness.pair()
    assert plant.lossless and not controller.lossless
    n = 5000
    frames = [state(i) for i in range(1, n + 1)]
    sender = threading.Thread(target=lambda: [plant.send(f) for f in frames])
    sender.start()
    got = [controller.recv(10.0) for _ in range(n)]
    sender.join()
    assert got == frames


def test_peers_find_each_other_without_scouting_in_either_order() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    controller = open_link("zenoh", "controller", connect=ep, prefix="hil/order")
    try:
        assert not controller.connected
        with open_link("zenoh", "plant", listen=ep, prefix="hil/order") as plant:
            assert wait_until(lambda: plant.connected and controller.connected)
            plant.send(state(1))
            assert wire.decode(controller.recv(5.0)).seq == 1
    finally:
        controller.close()


def test_a_link_left_open_does_not_hang_interpreter_exit() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    code = ("from hil.link import open_link\n"
            f"p = open_link('zenoh', 'plant', listen='{ep}')\n"
            f"c = open_link('zenoh', 'controller', connect='{ep}')\n"
            "print('open')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "open", out.stderr


def test_listen_endpoint_in_use_is_a_transport_error(harness) -> None:
    from hil.core.errors import TransportError

    plant = harness.open("plant")
    with pytest.raises(TransportError, match="could not open"):
        open_link("zenoh", "plant", listen=plant.listen_endpoints[0])

"""What only the tcp transport has: stream reassembly, one client at a time, backoff, NODELAY."""

from __future__ import annotations

import random
import socket

import pytest
from test_transport_contract import command, state, wait_until

from hil.link import free_tcp_port as free_port
from hil.link import open_link


@pytest.fixture
def plant():
    link = open_link("tcp", "plant", listen="127.0.0.1:0")
    yield link
    link.close()


def raw_client(link) -> socket.socket:
    host, port = link.local_endpoint.rsplit(":", 1)
    s = socket.create_connection((host, int(port)))
    assert wait_until(lambda: link.connected, link)
    return s


def test_port_zero_reports_the_bound_port(plant) -> None:
    host, port = plant.local_endpoint.rsplit(":", 1)
    assert host == "127.0.0.1" and int(port) > 0
    assert plant.is_server


def test_a_frame_split_across_reads_is_reassembled(plant) -> None:
    frame = command(1)
    with raw_client(plant) as s:
        for part in (frame[:3], frame[3:30], frame[30:-1]):
            s.sendall(part)
            assert plant.recv(0.02) is None  # incomplete: nothing yet
        s.sendall(frame[-1:])
        assert plant.recv(5.0) == frame


def test_frames_cut_at_random_boundaries_arrive_whole(plant) -> None:
    frames = [command(i) for i in range(1, 41)]
    stream = b"".join(frames)
    rng = random.Random(5)
    with raw_client(plant) as s:
        i = 0
        while i < len(stream):
            n = rng.randint(1, 150)
            s.sendall(stream[i:i + n])
            i += n
        assert [plant.recv(5.0) for _ in frames] == frames
    assert plant.counters.rejected == 0


def test_nodelay_on_both_ends(plant) -> None:
    controller = open_link("tcp", "controller", connect=plant.local_endpoint)
    try:
        assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
        for link in (plant, controller):
            assert link._sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    finally:
        controller.close()


def test_a_second_client_is_refused_and_the_first_keeps_working(plant) -> None:
    controller = open_link("tcp", "controller", connect=plant.local_endpoint)
    try:
        assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
        host, port = plant.local_endpoint.rsplit(":", 1)
        with socket.create_connection((host, int(port))) as rogue:
            assert wait_until(lambda: plant.counters.refused == 1, plant)
            rogue.settimeout(5.0)
            assert rogue.recv(100) == b""  # closed by the plant
        controller.send(command(3))
        assert plant.recv(5.0) == command(3)
    finally:
        controller.close()


def test_a_client_that_only_holds_the_slot_is_replaced_by_the_next_one() -> None:
    plant = open_link("tcp", "plant", listen="127.0.0.1:0", idle_s=0.2)
    try:
        squatter = raw_client(plant)  # connects, never sends a valid frame
        squatter.sendall(b"garbage" * 10)
        squatter.settimeout(5.0)
        plant.recv(0.4)  # serviced past idle_s, with no vouch
        controller = open_link("tcp", "controller", connect=plant.local_endpoint)
        try:
            assert wait_until(lambda: plant.counters.reconnects == 1, plant, controller)
            assert squatter.recv(100) == b""  # the plant dropped it for the newcomer
            controller.send(command(3))
            assert plant.recv(5.0) == command(3)
            assert plant.counters.refused == 0 and plant.counters.reconnects == 1
        finally:
            controller.close()
            squatter.close()
    finally:
        plant.close()


def test_a_client_the_node_vouches_for_keeps_the_slot() -> None:
    plant = open_link("tcp", "plant", listen="127.0.0.1:0", idle_s=0.2)
    controller = open_link("tcp", "controller", connect=plant.local_endpoint)
    try:
        assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
        plant.recv(0.4)
        plant.vouch()  # what the plant node does for each applied command
        host, port = plant.local_endpoint.rsplit(":", 1)
        with socket.create_connection((host, int(port))):
            assert wait_until(lambda: plant.counters.refused == 1, plant)
        controller.send(command(4))
        assert plant.recv(5.0) == command(4)
    finally:
        controller.close()
        plant.close()


def test_a_peer_that_stops_reading_is_dropped_without_a_cut_frame() -> None:
    from hil.protocol import wire

    plant = open_link("tcp", "plant", listen="127.0.0.1:0", send_timeout_s=0.2)
    host, port = plant.local_endpoint.rsplit(":", 1)
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((host, int(port)))
    try:
        assert wait_until(lambda: plant.connected, plant)
        seq = 0
        for _ in range(200_000):  # until the link gives the silent peer up (bounded)
            seq += 1
            plant.send(state(seq))
            if not plant.connected:
                break
        assert not plant.connected, "a peer that never reads was kept"
        assert plant.counters.dropped > 0  # frames that came while the peer was behind
        s.settimeout(5.0)
        stream = bytearray()
        while chunk := s.recv(65536):
            stream += chunk
    finally:
        s.close()
        plant.close()
    whole = len(stream) // wire.FRAME_SIZES[wire.FrameType.STATE]
    frames = [wire.decode(bytes(stream[i * 100:(i + 1) * 100])) for i in range(whole)]
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(frames) > 10  # every frame whole, in order


def test_a_flood_of_connections_is_refused_in_bounded_log_lines(plant, caplog) -> None:
    controller = open_link("tcp", "controller", connect=plant.local_endpoint)
    try:
        assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
        host, port = plant.local_endpoint.rsplit(":", 1)
        with caplog.at_level("WARNING", logger="hil.link.tcp"):
            for i in range(1, 41):
                with socket.create_connection((host, int(port))):
                    pass
                plant.vouch()
                assert wait_until(lambda i=i: plant.counters.refused == i, plant)
        refusals = [r for r in caplog.records if "refused" in r.getMessage()]
        assert len(refusals) == 6  # the 1st, 2nd, 4th, 8th, 16th and 32nd
        controller.send(command(5))
        assert plant.recv(5.0) == command(5)
    finally:
        controller.close()


def test_client_started_first_connects_when_the_server_appears() -> None:
    endpoint = f"127.0.0.1:{free_port()}"
    controller = open_link("tcp", "controller", connect=endpoint, backoff_initial_s=0.01,
                           backoff_max_s=0.05)
    try:
        assert controller.recv(0.05) is None and not controller.connected
        with open_link("tcp", "plant", listen=endpoint) as plant:
            assert wait_until(lambda: plant.connected and controller.connected,
                              plant, controller)
            assert controller.counters.reconnects == 0  # the first connection is no re-connect
            plant.send(state(1))
            assert controller.recv(5.0) == state(1)
    finally:
        controller.close()


def test_backoff_grows_to_its_cap_and_resets_on_success() -> None:
    endpoint = f"127.0.0.1:{free_port()}"
    controller = open_link("tcp", "controller", connect=endpoint, backoff_initial_s=0.005,
                           backoff_max_s=0.02)
    try:
        assert wait_until(lambda: controller._backoff == 0.02, controller)
        with open_link("tcp", "plant", listen=endpoint) as plant:
            assert wait_until(lambda: controller.connected, plant, controller)
            assert controller._backoff == 0.005
    finally:
        controller.close()


def test_frames_received_before_the_peer_left_are_still_delivered(plant) -> None:
    with raw_client(plant) as s:
        s.sendall(command(1) + command(2) + command(3)[:10])
    assert wait_until(lambda: not plant.connected, plant)
    assert plant.recv(0) == command(1)
    assert plant.recv(0) == command(2)
    assert plant.recv(0) is None  # the partial third is gone


def test_garbage_runs_are_counted_once_each_and_resynchronised(plant) -> None:
    with raw_client(plant) as s:
        s.sendall(b"\x00" * 300 + command(1) + b"xyz" * 50 + command(2))
        assert plant.recv(5.0) == command(1)
        assert plant.recv(5.0) == command(2)
    assert plant.counters.rejected == 2
    assert plant.rejected_bytes == 300 + 150

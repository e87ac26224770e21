"""One contract every transport must pass (python-can's back2back suite, per back-end).

Each registered built-in transport gets a `Harness` that knows how to pair two ends on this
machine (loopback channel, tcp on 127.0.0.1 with a free port, zenoh peers on 127.0.0.1) and how
a rogue would inject garbage. The tests themselves are transport-agnostic. Waits are bounded
polls for an event, never sleeps with a threshold.
"""

from __future__ import annotations

import itertools
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator

import pytest

from hil.core.errors import FrameError, TransportError
from hil.link import BUILTIN, Link, free_tcp_port, open_link
from hil.protocol import wire

_channel = itertools.count()




def wait_until(pred: Callable[[], bool], *links: Link, timeout_s: float = 10.0) -> bool:
    """Poll `pred`, servicing `links` meanwhile; True once it holds, False at the bound."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        for link in links:
            if not link.closed and hasattr(link, "_service"):
                link._service(0.005)
        time.sleep(0.002)
    return pred()


def state(seq: int) -> bytes:
    return wire.State(seq, 1_700_000_000_000_000_000 + seq, 0.001 * seq).encode()


def command(seq: int) -> bytes:
    return wire.Command(seq, 1_700_000_000_000_000_000 + seq, 0.5, seq, seq).encode()


GARBAGE = b"\x00\x01garbage that is not a frame\xff" * 4


class Harness(ABC):
    name = ""

    @abstractmethod
    def endpoints(self) -> tuple[dict, dict]:
        """Keyword arguments of `open_link` for the plant's and the controller's end."""

    def __init__(self) -> None:
        self.plant_kw, self.controller_kw = self.endpoints()
        self.opened: list[Link] = []

    def open(self, role: str, **options: object) -> Link:
        link = open_link(self.name, role, **(self.plant_kw if role == "plant"
                                             else self.controller_kw), **options)
        self.opened.append(link)
        return link

    def pair(self, **options: object) -> tuple[Link, Link]:
        plant = self.open("plant", **options)
        controller = self.open("controller", **options)
        assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
        return plant, controller

    @abstractmethod
    def inject(self, plant: Link, chunks: list[bytes]) -> None:
        """Deliver raw byte chunks to the plant's end as a rogue peer would."""

    def close_all(self) -> None:
        for link in self.opened:
            link.close()


class LoopbackHarness(Harness):
    name = "loopback"

    def endpoints(self) -> tuple[dict, dict]:
        ch = f"contract-{next(_channel)}"
        return {"listen": ch}, {"connect": ch}

    def inject(self, plant: Link, chunks: list[bytes]) -> None:
        for c in chunks:
            plant.inject(c)


class TcpHarness(Harness):
    name = "tcp"

    def endpoints(self) -> tuple[dict, dict]:
        ep = f"127.0.0.1:{free_tcp_port()}"
        return {"listen": ep}, {"connect": ep, "backoff_initial_s": 0.01, "backoff_max_s": 0.1}

    def inject(self, plant: Link, chunks: list[bytes]) -> None:
        # A raw socket client: it becomes the plant's client, sends, and goes away.
        with socket.create_connection(("127.0.0.1", int(plant.local_endpoint.rsplit(":")[1]))) as s:
            assert wait_until(lambda: plant.connected, plant)
            s.sendall(b"".join(chunks))
            assert wait_until(lambda: plant.counters.received + plant.counters.rejected
                              >= 1, plant)


class ZenohHarness(Harness):
    name = "zenoh"

    def endpoints(self) -> tuple[dict, dict]:
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        prefix = f"hil/test{next(_channel)}"
        return {"listen": ep, "prefix": prefix}, {"connect": ep, "prefix": prefix}

    def inject(self, plant: Link, chunks: list[bytes]) -> None:
        import json

        import zenoh

        # A raw TCP client speaking garbage to the zenoh listener: zenoh must drop it...
        port = int(self.plant_kw["listen"].rsplit(":")[1])
        with socket.create_connection(("127.0.0.1", port)) as s:
            s.sendall(GARBAGE)
        # ...and a zenoh peer that publishes garbage samples on the plant's command key.
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self.plant_kw["listen"]]))
        session = zenoh.open(conf)
        self.rogue = session  # kept open until close_all: samples in flight must land
        pub = session.declare_publisher(f"{self.plant_kw['prefix']}/command")
        assert wait_until(lambda: pub.matching_status.matching)
        for c in chunks:
            pub.put(c)

    def close_all(self) -> None:
        super().close_all()
        if getattr(self, "rogue", None) is not None:
            self.rogue.close()


HARNESSES = {"loopback": LoopbackHarness, "tcp": TcpHarness, "zenoh": ZenohHarness}


def test_every_builtin_transport_has_a_harness() -> None:
    assert set(HARNESSES) == set(BUILTIN)


@pytest.fixture(params=sorted(HARNESSES))
def harness(request) -> Iterator[Harness]:
    h = HARNESSES[request.param]()
    yield h
    h.close_all()


def lossless_pair(harness: Harness) -> tuple[Link, Link]:
    """A pair on the transport's lossless setting: zenoh's loop QoS drops under congestion by
    design (a loaded CI box triggers it, last frame of a burst included), and a test of what
    the receiver does with what arrived must know what was sent."""
    return harness.pair(**({"congestion_control": "block"} if harness.name == "zenoh" else {}))


def test_frames_arrive_intact_and_in_order(harness: Harness) -> None:
    plant, controller = lossless_pair(harness)
    states = [state(i) for i in range(1, 201)]
    commands = [command(i) for i in range(1, 201)]
    got_states, got_commands = [], []
    for i in range(0, 200, 20):  # windows of 20: order and integrity, not burst capacity
        for s, c in zip(states[i:i + 20], commands[i:i + 20], strict=True):
            plant.send(s)
            controller.send(c)
        got_states += [controller.recv(5.0) for _ in range(20)]
        got_commands += [plant.recv(5.0) for _ in range(20)]
    assert got_states == states
    assert got_commands == commands
    assert plant.recv(0) is None and controller.recv(0) is None
    for link in (plant, controller):
        assert link.counters.sent == link.counters.received == 200
        assert link.counters.rejected == link.counters.dropped == 0


def test_recv_latest_keeps_only_the_newest(harness: Harness) -> None:
    plant, controller = lossless_pair(harness)
    n = 50
    for i in range(1, n + 1):
        plant.send(state(i))
    got: list[int] = []

    def newest_seen() -> bool:
        frame = controller.recv_latest()
        if frame is not None:
            got.append(wire.decode(frame).seq)
        return bool(got) and got[-1] == n

    assert wait_until(newest_seen, controller)
    assert got == sorted(set(got))  # only ever newer
    assert controller.counters.discarded == n - len(got)
    assert controller.counters.received == n
    assert controller.recv_latest() is None


def test_large_burst_arrives_in_order_and_complete_if_lossless(harness: Harness) -> None:
    plant, controller = harness.pair()
    n = 5000
    frames = [state(i) for i in range(1, n + 1)]

    def burst() -> None:
        for f in frames:
            plant.send(f)

    sender = threading.Thread(target=burst)
    sender.start()
    got = []
    while len(got) < n and (frame := controller.recv(2.0)) is not None:
        got.append(frame)
    sender.join()
    assert plant.counters.sent == n and plant.counters.dropped == 0
    seqs = [wire.decode(f).seq for f in got]  # intact (decodes) ...
    assert seqs == sorted(set(seqs))  # ... in order, no duplicates
    assert got == [frames[s - 1] for s in seqs]
    if plant.lossless:
        assert got == frames
    else:  # zenoh with congestion control DROP may shed part of a burst it cannot drain
        assert len(got) >= 1 and controller.counters.received == len(got)


def test_recv_times_out_with_none(harness: Harness) -> None:
    plant, controller = harness.pair()
    assert controller.recv(0) is None
    assert controller.recv(0.02) is None
    assert controller.recv_latest() is None
    with pytest.raises(ValueError, match="negative"):
        controller.recv(-1.0)


def test_close_is_clean_and_idempotent(harness: Harness) -> None:
    plant, controller = harness.pair()
    with controller:
        controller.send(command(1))
    assert controller.closed and not controller.connected
    controller.close()
    for op in (lambda: controller.send(command(2)), lambda: controller.recv(0),
               controller.recv_latest):
        with pytest.raises(TransportError, match="closed"):
            op()
    assert wait_until(lambda: not plant.connected, plant)
    plant.close()
    plant.close()
    assert "closed" in repr(plant)


def test_send_without_a_peer_is_counted_not_raised(harness: Harness) -> None:
    plant = harness.open("plant")
    plant.send(state(1))
    assert plant.counters.dropped + plant.counters.sent == 1
    assert not plant.connected or harness.name == "zenoh"


def test_outgoing_bytes_must_be_one_frame(harness: Harness) -> None:
    plant, _ = harness.pair()
    for bad in (b"", b"junk", state(1)[:-1], state(1) + b"\0"):
        with pytest.raises(FrameError):
            plant.send(bad)
    assert plant.counters.sent == 0


def test_peer_going_away_is_reported_and_the_link_recovers(harness: Harness) -> None:
    plant, controller = harness.pair()
    plant.send(state(1))
    assert controller.recv(5.0) == state(1)
    plant.close()
    assert wait_until(lambda: not controller.connected, controller)
    assert controller.recv(0.01) is None
    controller.send(command(1))  # no peer: counted, not raised
    plant = harness.open("plant")  # the plant restarts on the same endpoint
    assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
    assert wait_until(lambda: controller.counters.reconnects == 1, controller)
    assert exchange(plant, controller, state(2))
    assert exchange(controller, plant, command(2))


def exchange(sender: Link, receiver: Link, frame: bytes) -> bool:
    """Send `frame` until it arrives: a lossy link may shed the first frames of a new route."""
    for _ in range(1 if sender.lossless else 5):
        sender.send(frame)
        if receiver.recv(5.0 if sender.lossless else 1.0) == frame:
            return True
    return False


def test_garbage_is_rejected_and_counted_without_killing_the_link(harness: Harness) -> None:
    plant = harness.open("plant")
    good = command(7)
    harness.inject(plant, [GARBAGE, good, GARBAGE[:9], b"HL\x01\x02\xff\xff" + GARBAGE])
    assert plant.recv(5.0) == good
    assert plant.recv(0.05) is None
    assert plant.counters.rejected >= 1
    controller = harness.open("controller")
    assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
    assert exchange(controller, plant, command(8))
    assert exchange(plant, controller, state(1))


def test_newest_only_keeps_only_the_newest_on_every_transport(harness: Harness) -> None:
    plant, controller = lossless_pair(harness)
    controller.close()
    controller = harness.open("controller", newest_only=True,
                              **({"congestion_control": "block"} if harness.name == "zenoh"
                                 else {}))
    assert wait_until(lambda: plant.connected and controller.connected, plant, controller)
    assert exchange(plant, controller, state(1))
    for i in range(2, 30):
        plant.send(state(i))
    got: list[int] = []

    def newest_seen() -> bool:
        frame = controller.recv(0.05)
        if frame is not None:
            got.append(wire.decode(frame).seq)
        return bool(got) and got[-1] == 29

    assert wait_until(newest_seen, controller)
    assert got == sorted(set(got))  # only ever newer
    if harness.name == "loopback":  # sends land in the peer's queue at once: one recv, newest
        assert got == [29]
    # every frame that reached the link was returned or counted as discarded (zenoh's own
    # ring sheds some before that, unreported: it keeps only the newest below Python)
    assert controller.counters.received == 1 + len(got) + controller.counters.discarded

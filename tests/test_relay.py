"""netem's relay (`hil.link.relay.Relay` + `netem.core.NetemCore`) over the loopback twin and
over a plug-in transport: every transport of the registry carries netem, in one process.

The plant's and the controller's ends are loopback links; the relay holds the other end of
each pair (its plant side on one channel, its controller side on another), so nothing reaches
the other side except through the relay. TCP and zenoh over real sockets: tests/test_netem.py.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator

import pytest
from helpers import collect_frames

from hil.core import plugins as plugin_loader
from hil.core.clock import FakeClock
from hil.core.errors import ConfigError, TransportError
from hil.link import get_link_class, open_link
from hil.link.loopback import LoopbackLink
from hil.link.relay import DOWNLINK, UPLINK, Relay
from hil.protocol import wire
from netem.core import NetemCore
from netem.scheduler import Shaper

_channel = itertools.count()
MS = 1_000_000


def state(seq: int, stamp_ns: int) -> bytes:
    return wire.State(seq=seq, stamp_ns=stamp_ns, position_m=0.05, session=7).encode()


def command(seq: int, echo_seq: int = 0, echo_stamp_ns: int = 0) -> bytes:
    return wire.Command(seq=seq, stamp_ns=1, u=0.1, echo_seq=echo_seq,
                        echo_stamp_ns=echo_stamp_ns, session=7).encode()


class PollOnlyLink(LoopbackLink):
    """A third-party back-end with neither a receive thread of its own nor a `wait_fd`: the
    relay has to poll it."""

    name = "pollonly"
    pushes = False


class FakeEntryPoint:
    def __init__(self, name: str, target: object):
        self.name, self.value, self._target = name, "pkg.mod:Cls", target

    def load(self) -> object:
        return self._target


@pytest.fixture
def plugin(monkeypatch) -> str:
    eps = [FakeEntryPoint("pollonly", PollOnlyLink)]
    monkeypatch.setattr(plugin_loader, "entry_points",
                        lambda group: eps if group == "hil.transports" else [])
    return "pollonly"


def _ends(transport: str, core: NetemCore) -> tuple[LoopbackLink, LoopbackLink, Relay]:
    """The plant's end, the controller's end, and the relay between them."""
    n = next(_channel)
    p, c = f"relay-test-p{n}", f"relay-test-c{n}"
    plant = open_link(transport, "plant", listen=p)
    relay = Relay(core, transport, plant_side={"connect": p}, controller_side={"listen": c})
    ctrl = open_link(transport, "controller", connect=c)
    return plant, ctrl, relay


# -- on a fake clock: exact times, no threads, no sleeping ----------------------------------------

def test_the_relay_delays_both_ways_by_the_model_on_a_fake_clock() -> None:
    clock = FakeClock()
    core = NetemCore(Shaper("const:0.02", split=0.5, keeps_order=False), clock=clock)
    plant, ctrl, relay = _ends("loopback", core)
    assert relay.pushes  # loopback hands arrivals over on the sender's thread
    try:
        t0 = clock.wall_ns()
        plant.send(state(1, t0))
        ctrl.send(command(1))
        assert relay.poll() == 0
        assert ctrl.recv(0) is None and plant.recv(0) is None
        clock.advance(10 * MS - 1)  # half the round trip each way
        assert relay.poll() == 0
        clock.advance(1)
        assert relay.poll() == 2
        assert ctrl.recv(0) == state(1, t0)
        assert plant.recv(0) == command(1)
        assert core.counters["forwarded"] == 2
        assert core.per_direction == {UPLINK: {"forwarded": 1, "dropped": 0},
                                      DOWNLINK: {"forwarded": 1, "dropped": 0}}
        assert core.summary()["release_error_us"]["max"] == 0  # released exactly on time
    finally:
        relay.close()
        plant.close()
        ctrl.close()


def test_rtt_mode_forwards_the_uplink_on_the_arrival_thread() -> None:
    clock = FakeClock()
    core = NetemCore(Shaper("const:0.03", keeps_order=False, lead_s=0.0), clock=clock)
    plant, ctrl, relay = _ends("loopback", core)
    try:
        stamp = clock.wall_ns()
        plant.send(state(1, stamp))
        assert ctrl.recv(0) == state(1, stamp)  # no poll: due at arrival, sent from there
        clock.advance(5 * MS)
        ctrl.send(command(1, 1, stamp))  # released at the echoed stamp + 30 ms
        clock.advance(25 * MS - 1)
        assert relay.poll() == 0
        clock.advance(1)
        assert relay.poll() == 1 and plant.recv(0) == command(1, 1, stamp)
    finally:
        relay.close()
        plant.close()
        ctrl.close()


def test_a_frame_failing_the_framing_is_counted() -> None:
    core = NetemCore(Shaper("const:0", keeps_order=False), clock=FakeClock())
    plant, ctrl, relay = _ends("loopback", core)
    try:
        relay.plant_side.inject(b"HL\xff\xffnot a frame")  # as if the plant had sent it
        relay.controller_side.inject(b"garbage")
        relay.poll()
        assert core.counters["rejected"] == 2 and core.counters["received"] == 0
    finally:
        relay.close()
        plant.close()
        ctrl.close()


def test_a_pushing_link_refuses_recv_and_a_pulling_one_refuses_on_frame() -> None:
    with open_link("loopback", "plant", listen="relay-test-x", on_frame=lambda f: None) as p:
        with pytest.raises(TransportError, match="on_frame"):
            p.recv(0.1)
        with pytest.raises(TransportError, match="on_frame"):
            p.recv_latest()
    with pytest.raises(ConfigError, match="no receive thread"):
        open_link("tcp", "plant", listen="127.0.0.1:0", on_frame=lambda f: None)


# -- real threads ---------------------------------------------------------------------------------

@pytest.fixture(params=["loopback", "plugin"])
def running(request, monkeypatch) -> Iterator[tuple]:
    transport = "loopback"
    if request.param == "plugin":
        transport = request.getfixturevalue("plugin")
        assert get_link_class(transport) is PollOnlyLink
    core = NetemCore(Shaper("const:0.02", split=0.5, keeps_order=False))
    plant, ctrl, relay = _ends(transport, core)
    thread = threading.Thread(target=relay.run, daemon=True)
    thread.start()
    yield plant, ctrl, relay, core
    relay.stop()
    thread.join(5)
    plant.close()
    ctrl.close()


def test_frames_pass_both_ways_with_the_delay(running) -> None:
    plant, ctrl, relay, core = running
    assert relay.pushes == (relay.transport == "loopback")
    sent_up, sent_down = {}, {}
    for k in range(1, 21):
        sent_up[k] = time.time_ns()
        plant.send(state(k, sent_up[k]))
        sent_down[k] = time.time_ns()
        ctrl.send(command(k))
        time.sleep(0.001)
    ups, downs = collect_frames(ctrl, 20), collect_frames(plant, 20)
    assert sorted(wire.decode(f).seq for f, _ in ups) == list(range(1, 21))
    assert sorted(wire.decode(f).seq for f, _ in downs) == list(range(1, 21))
    # never early: half the 20 ms round trip each way
    assert min(t - sent_up[wire.decode(f).seq] for f, t in ups) >= 10 * MS
    assert min(t - sent_down[wire.decode(f).seq] for f, t in downs) >= 10 * MS
    deadline = time.monotonic() + 5.0  # the release thread counts right after it sends
    while core.counters["forwarded"] < 40 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert core.counters["forwarded"] == 40 and core.counters["dropped"] == 0


def test_garbage_is_counted_while_running(running) -> None:
    plant, ctrl, relay, core = running
    relay.controller_side.inject(b"\x00garbage")
    ctrl.send(command(1))
    assert [f for f, _ in collect_frames(plant, 1)] == [command(1)]
    deadline = time.monotonic() + 5.0  # counted on the next pass (or status tick)
    while core.counters["rejected"] < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert core.counters["rejected"] == 1

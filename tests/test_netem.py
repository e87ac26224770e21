"""The netem shim: shaper decisions (fake times, deterministic), the relay over TCP and zenoh
on real sockets, loss, partitions, the control interface, the CLI and the tc export (the relay
over the loopback twin and a plug-in: tests/test_relay.py)."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import collect_frames
from scipy import stats

from hil.channel import DEFAULT_DELAY_SPEC, netem_table, parse_delay, parse_split
from hil.core.clock import FakeClock
from hil.core.errors import ConfigError
from hil.link import free_tcp_port, open_link
from hil.link.relay import Relay
from hil.protocol import wire
from hil.recording import Recorder
from hil.recording.read import read_tables
from netem.control import ControlServer, send_control
from netem.core import NetemCore
from netem.scheduler import DOWNLINK, UPLINK, Shaper

MODEL = parse_delay(DEFAULT_DELAY_SPEC)
T0 = 1_700_000_000_000_000_000  # a wall-clock epoch for fake times


def state(seq: int, stamp_ns: int = T0) -> bytes:
    return wire.State(seq=seq, stamp_ns=stamp_ns, position_m=0.05, session=7).encode()


def command(seq: int, echo_seq: int = 0, echo_stamp_ns: int = 0) -> bytes:
    return wire.Command(seq=seq, stamp_ns=T0, u=0.1, echo_seq=echo_seq,
                        echo_stamp_ns=echo_stamp_ns, session=7).encode()


def rtt_mode_round_trips(shaper: Shaper, n: int, gap_ns: int = 500_000,
                         answer_ns: int = 300_000) -> np.ndarray:
    """Simulated samples every `gap_ns`, each answered `answer_ns` after its stamp: the
    round trip of each (release of the command - stamp of the sample)."""
    rtt = np.empty(n)
    for k in range(n):
        stamp = T0 + k * gap_ns
        d = shaper.decide(DOWNLINK, command(k + 1, k + 1, stamp), stamp + answer_ns)
        rtt[k] = (d.release_ns - stamp) / 1e9
    return rtt


# -- shaper: deterministic, fake times -----------------------------------------------------------

@pytest.mark.parametrize("keeps_order", [True, False])
def test_rtt_mode_gives_the_model_round_trip(keeps_order: bool) -> None:
    shaper = Shaper(DEFAULT_DELAY_SPEC, keeps_order=keeps_order, seed=0)
    rtt = rtt_mode_round_trips(shaper, 20_000)
    ks = stats.kstest(rtt, MODEL.cdf).statistic
    # A fixed seed makes the draws deterministic. 20,000 independent draws show ~0.006; an
    # in-order path at 2 kHz decorrelates only over ~40 messages (its descent is at most one
    # interval per message), so across seeds its KS distance has median 0.016, p90 0.03 at
    # this length. 0.045 bounds both, while a model 5 ms off in its mean is far beyond it.
    assert ks < 0.045
    assert stats.kstest(rtt, parse_delay("gamma:mean=0.035,min=0.01").cdf).statistic > 0.08
    assert stats.kstest(rtt, parse_delay("gamma:mean=0.03,min=0.01,shape=4").cdf).statistic \
        > 0.06
    if keeps_order:
        assert np.all(np.diff(rtt) >= -0.0005 - 1e-12)  # released in order: never overtakes


def _controller_stream(rate: str, n: int) -> list[tuple[int, int]]:
    """(echo stamp, arrival) of n commands from a controller in this mode: every-sample
    answers each 0.5 ms sample 0.3 ms after its stamp; periodic answers, every 10 ms, the
    newest sample it holds (0.5 ms old at most), from a tick that is not on the plant's grid."""
    if rate == "every-sample":
        return [(T0 + k * 500_000, T0 + k * 500_000 + 300_000) for k in range(n)]
    out = []
    for k in range(n):
        tick = T0 + 1_234_567 + k * 10_000_000
        stamp = T0 + (tick - T0) // 500_000 * 500_000
        out.append((stamp, tick + 200_000))
    return out


@pytest.mark.parametrize("rate", ["every-sample", "periodic"])
def test_fifo_shaper_gives_the_model_round_trip_at_any_controller_rate(rate: str) -> None:
    """One netem configuration (nothing about the controller), two controllers 20x apart in
    rate: every command's round trip has the model's law. Independent shapers (seeds) give
    i.i.d. round trips at each command index; the 0.999 Kolmogorov bound applies."""
    shapers, n = 2000, 40
    stream = _controller_stream(rate, n)
    frames = [command(k + 1, k + 1, stamp) for k, (stamp, _) in enumerate(stream)]
    rtt = np.empty((shapers, n))
    for i in range(shapers):
        shaper = Shaper(DEFAULT_DELAY_SPEC, keeps_order=True, seed=i)
        assert shaper.config["downlink_process"] == "fifo"
        last = 0
        for k, ((stamp, arrival), frame) in enumerate(zip(stream, frames, strict=True)):
            d = shaper.decide(DOWNLINK, frame, arrival)
            assert d.anchor_ns == stamp
            # The process itself keeps order on the real anchors: the FIFO guard moves no
            # release by more than the rounding to a nanosecond.
            assert abs(d.release_ns - (stamp + round(d.drawn_s * 1e9))) <= 1
            assert d.release_ns >= last
            last = d.release_ns
            rtt[i, k] = (d.release_ns - stamp) / 1e9
    bound = 1.95 / math.sqrt(shapers)
    for k in (1, n // 2, n - 1):
        assert stats.kstest(rtt[:, k], MODEL.cdf).statistic <= bound
    # What netem did before: a virtual clock of one nominal interval per command, here the
    # other mode's (netem's own session said periodic while the controller answered every
    # sample, or the reverse). The same check rejects it.
    wrong = 0.01 if rate == "every-sample" else 0.0005
    anchors = np.array([s for s, _ in stream], dtype=float) / 1e9 - T0 / 1e9
    x = MODEL.ppf(0.0) + np.concatenate([[0.0], np.geomspace(1e-9, 1.0, 4000)])
    f = np.maximum.accumulate(np.nan_to_num(MODEL.cdf(x) / MODEL.cdf(x + wrong)))
    rng = np.random.default_rng(0)
    draws = np.interp(rng.random((shapers, n)), f, x)
    draws[:, 0] = MODEL.sample(rng, shapers)
    old = np.maximum.accumulate(anchors + draws, axis=1) - anchors  # the FIFO guard
    assert stats.kstest(old[:, n - 1], MODEL.cdf).statistic > 5 * bound


def test_models_fifo_cannot_keep_fall_back_to_independent_draws(tmp_path: Path,
                                                                caplog) -> None:
    trace = tmp_path / "rtt.csv"
    trace.write_text("0.02\n0.03\n0.05\n")
    for spec in (f"trace:{trace}", DEFAULT_DELAY_SPEC + ",quantum=0.01"):
        with caplog.at_level("WARNING", logger="netem"):
            shaper = Shaper(spec, keeps_order=True)
        assert shaper.config["downlink_process"] == "independent"
        assert "cannot be kept in order exactly" in caplog.text
        caplog.clear()
        with pytest.raises(ConfigError, match="continuous"):  # asked for by name: refused
            Shaper(spec, order="fifo", keeps_order=True)
    for spec in ("uniform:low=0.01,high=0.05", "lognormal:mean=0.03,std=0.02,loc=0.01",
                 "normal:mean=0.03,std=0.01"):
        assert Shaper(spec, keeps_order=True).config["downlink_process"] == "fifo"


def test_independent_draws_on_an_ordered_link_distort_the_round_trip() -> None:
    """What fifo avoids: independent draws behind each other at 2 kHz pile up."""
    shaper = Shaper(DEFAULT_DELAY_SPEC, order="independent", keeps_order=True, seed=3)
    rtt = rtt_mode_round_trips(shaper, 5000)
    assert rtt.mean() > 0.05  # the model's mean is 0.03 s
    assert stats.kstest(rtt, MODEL.cdf).statistic > 0.5


def test_rtt_mode_lead_and_uplink() -> None:
    shaper = Shaper("const:0.02", keeps_order=True, lead_s=0.00025)
    up = shaper.decide(UPLINK, state(1), T0)
    assert up.release_ns == T0 and up.delay_s == 0
    d = shaper.decide(DOWNLINK, command(1, 1, T0), T0 + 1_000_000)
    assert d.release_ns == T0 + 20_000_000 - 250_000 and d.anchor_ns == T0
    late = shaper.decide(DOWNLINK, command(2, 2, T0), T0 + 30_000_000)  # came after its time
    assert late.release_ns == T0 + 30_000_000
    # a command without an echo (or a frame that does not decode) is anchored on its arrival
    assert shaper.decide(DOWNLINK, command(3), T0 + 40_000_000).anchor_ns == T0 + 40_000_000


@pytest.mark.parametrize("latency_us", [150, 700])
def test_the_adaptive_lead_measures_what_lies_between_release_and_the_plant(
        latency_us: int) -> None:
    # A plant 0.5 ms tick that reads each command `latency_us` after netem releases it (the
    # hop and its receive path) and stamps its next STATE at the tick it read it: the lead
    # becomes that latency, so the plant's own RTT (read minus echo) is the draw on median.
    shaper = Shaper("gamma:shape=1.73,scale=0.01156,loc=0.01", keeps_order=False, seed=4,
                    lead_s=0.00025, adapt_lead=True)
    tick, lat = 500_000, latency_us * 1000
    reads: dict[int, int] = {}  # tick index -> seq read then
    errors = []
    applied = 0
    for k in range(1, 8001):
        now = T0 + k * tick
        if k in reads:
            applied = reads.pop(k)
        shaper.decide(UPLINK, wire.State(seq=k, stamp_ns=now, position_m=0.05, session=7,
                                         applied_seq=applied).encode(), now)
        d = shaper.decide(DOWNLINK, command(k, k, now), now + 300_000)
        read_at = d.release_ns + lat
        at_tick = -(-(read_at - T0) // tick)  # the plant sees it at its next tick
        reads[at_tick] = max(reads.get(at_tick, 0), k)  # the tick applies its newest
        if k > 4000:
            errors.append((T0 + at_tick * tick - now) / 1e9 - d.drawn_s)
    assert shaper.lead_samples > 1000
    # within a quarter tick of the latency plus the mean tick rounding
    assert abs(shaper.lead_ns - (lat + tick / 2)) < tick / 4
    assert abs(float(np.median(errors))) < tick / 4 / 1e9
    assert shaper.snapshot()["lead"] == "auto"


def test_a_fixed_lead_stays_fixed() -> None:
    shaper = Shaper("const:0.02", keeps_order=True, lead_s=0.0004)
    for k in range(1, 300):
        now = T0 + k * 500_000
        shaper.decide(UPLINK, wire.State(seq=k, stamp_ns=now, position_m=0.05, session=7,
                                         applied_seq=max(k - 40, 0)).encode(), now)
        shaper.decide(DOWNLINK, command(k, k, now), now + 300_000)
    assert shaper.lead_ns == 400_000 and shaper.snapshot()["lead_s"] == 0.0004


def test_split_mode_divides_the_round_trip() -> None:
    shaper = Shaper("const:0.04", split=0.25, keeps_order=True)
    assert shaper.config["uplink_delay"] == "const:0.01"
    assert shaper.decide(UPLINK, state(1), T0).delay_s == pytest.approx(0.01)
    assert shaper.decide(DOWNLINK, command(1, 1, T0 - 5_000_000), T0).delay_s == \
        pytest.approx(0.03)
    gamma = Shaper("gamma:shape=2,scale=0.01,loc=0.01", split=0.5, keeps_order=False)
    assert gamma.config["uplink_delay"] == "gamma:shape=1,scale=0.01,loc=0.005"
    with pytest.raises(ConfigError, match="split"):
        parse_split("1.5")
    with pytest.raises(ConfigError, match="order"):
        Shaper(order="sideways", keeps_order=True)


def test_loss_drops_the_right_fraction_and_is_recorded(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = Recorder(tmp_path / "n.mcap", node="netem", clock=clock).start()
    core = NetemCore(Shaper("const:0", loss="bernoulli:p=0.2", split=0.5, keeps_order=True,
                            seed=5), clock=clock, recorder=rec)
    n = 4000
    for k in range(n):
        core.on_frame(UPLINK, state(k + 1))
        clock.advance(500_000)
    sent: list[bytes] = []
    core.release_due(lambda d, f: sent.append(f) or True)
    rec.close()
    lost = core.counters["lost"]
    # binomial(4000, 0.2): sd 25; 8 sd either side cannot happen at this seed or any other
    assert abs(lost - 0.2 * n) < 200
    assert len(sent) == n - lost and core.counters["forwarded"] == n - lost
    table = read_tables(tmp_path / "n.mcap", "/netem/delay")["/netem/delay"]
    assert len(table) == n and int(table["dropped"].sum()) == lost
    assert set(table["reason"][table["dropped"]]) == {"loss"}
    kept = [wire.decode(f).seq for f in sent]
    assert kept == sorted(kept)
    assert sorted(set(range(1, n + 1)) - set(kept)) == sorted(
        table["frame_seq"][table["dropped"]].tolist())


def test_gilbert_loss_comes_in_bursts() -> None:
    core = NetemCore(Shaper("const:0", loss="gilbert:p=0.01,r=0.25", keeps_order=True, seed=2),
                     clock=FakeClock())
    lost = np.array([bool(core.on_frame(UPLINK, state(k + 1)).dropped) for k in range(20_000)])
    assert 0.025 < lost.mean() < 0.05  # stationary rate 0.038
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]
    assert runs.mean() > 2.5  # mean burst 1/r = 4 messages; independent loss would give ~1


def test_control_change_takes_effect_and_is_recorded(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = Recorder(tmp_path / "c.mcap", node="netem", clock=clock).start()
    core = NetemCore(Shaper("const:0.01", split=0.5, keeps_order=True), clock=clock,
                     recorder=rec)
    assert core.on_frame(UPLINK, state(1)).delay_s == pytest.approx(0.005)
    server = ControlServer(core, "127.0.0.1:0").start()
    try:
        reply = send_control(server.endpoint, {"delay": "const:0.05", "loss": "none"})
        assert reply["ok"] and reply["config"]["delay"] == "const:0.05"
        assert send_control(server.endpoint, {"get": True})["config"]["uplink_delay"] == \
            "const:0.025"
        bad = send_control(server.endpoint, {"delay": "warp:9"})
        assert not bad["ok"] and "warp" in bad["error"]
        assert not send_control(server.endpoint, "{not json")["ok"]
        assert "unknown control key" in send_control(server.endpoint, {"colour": 1})["error"]
    finally:
        server.close()
    d = core.on_frame(UPLINK, state(2))
    # FIFO across the switch: not before the frame ahead of it, else the new delay
    assert d.delay_s == pytest.approx(0.025)
    rec.close()
    events = read_tables(tmp_path / "c.mcap", "/events")["/events"]
    changes = [json.loads(x) for x, k in zip(events["detail"], events["kind"], strict=True)
               if k == "config_change"]
    assert len(changes) == 1 and changes[0]["change"] == {"delay": "const:0.05", "loss": "none"}
    with pytest.raises(ConfigError, match="localhost"):
        ControlServer(core, "0.0.0.0:0")


def test_partition_drops_everything_for_its_duration() -> None:
    clock = FakeClock()
    core = NetemCore(Shaper("const:0", keeps_order=True), clock=clock)
    config = core.apply({"partition_s": 2.0})
    assert config["partition_left_s"] == pytest.approx(2.0)
    fates = []
    for k in range(30):  # 3 s, both directions, every 0.1 s
        fates.append((clock.monotonic_ns(), core.on_frame(UPLINK, state(k + 1)).dropped,
                      core.on_frame(DOWNLINK, command(k + 1)).dropped))
        clock.advance(100_000_000)
    for t, up, down in fates:
        want = "partition" if t < 2_000_000_000 else ""
        assert up == want and down == want
    assert core.counters["partitioned"] == 40
    with pytest.raises(ConfigError):
        core.apply({"partition_s": -1})


# -- framing ------------------------------------------------------------------------------------

def test_tcp_framing_reassembles_and_skips_garbage() -> None:
    """(Was TcpProxy's `cut_frames`: the deframing now lives in `hil.link.tcp` only.)"""
    frames = [state(1), command(2), state(3)]
    stream = b"xyz" + frames[0] + b"HLgarbage!" + frames[1] + frames[2]
    with open_link("tcp", "plant", listen="127.0.0.1:0") as link, \
            socket.create_connection(("127.0.0.1",
                                      int(link.local_endpoint.rsplit(":")[1]))) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        out: list[bytes] = []
        for i in range(0, len(stream), 7):  # arbitrary read boundaries
            s.sendall(stream[i:i + 7])
            time.sleep(0.001)
            while (f := link.recv(0.005)) is not None:
                out.append(f)
        deadline = time.monotonic() + 5
        while len(out) < 3 and time.monotonic() < deadline:
            if (f := link.recv(0.01)) is not None:
                out.append(f)
        assert out == frames and link.counters.rejected >= 2


# -- the relay over TCP, real sockets ------------------------------------------------------------

@pytest.fixture
def tcp_shim(request) -> Iterator[tuple]:
    shaper = request.param if hasattr(request, "param") else Shaper("const:0", keeps_order=True)
    core = NetemCore(shaper)
    plant = open_link("tcp", "plant", listen="127.0.0.1:0")
    relay = Relay(core, "tcp", plant_side={"connect": plant.local_endpoint},
                  controller_side={"listen": "127.0.0.1:0"})
    thread = threading.Thread(target=relay.run, daemon=True)
    thread.start()
    ctrl = open_link("tcp", "controller", connect=relay.controller_side.local_endpoint)
    deadline = time.monotonic() + 10
    while not (plant.connected and ctrl.connected and relay.plant_connected
               and relay.controller_connected) and time.monotonic() < deadline:
        plant.recv(0.01)
        ctrl.recv(0.01)
    assert plant.connected and ctrl.connected
    yield plant, ctrl, relay, core
    relay.stop()
    thread.join(5)
    plant.close()
    ctrl.close()


def test_tcp_frames_pass_intact_and_in_order(tcp_shim) -> None:
    plant, ctrl, proxy, core = tcp_shim
    ups = [state(k + 1, T0 + k) for k in range(300)]
    for f in ups:
        plant.send(f)
    assert [f for f, _ in collect_frames(ctrl, 300)] == ups
    downs = [command(k + 1, k + 1, T0 + k) for k in range(300)]
    for f in downs:
        ctrl.send(f)
    assert [f for f, _ in collect_frames(plant, 300)] == downs
    deadline = time.monotonic() + 5.0  # the forwarding thread counts right after it sends
    while core.counters["forwarded"] < 600 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert core.counters["forwarded"] == 600


@pytest.mark.parametrize("tcp_shim", [Shaper("const:0.06", split=0.5, keeps_order=True)],
                         indirect=True)
def test_tcp_constant_delay_is_applied(tcp_shim) -> None:
    plant, ctrl, proxy, core = tcp_shim
    sent = {}
    for k in range(20):
        sent[k + 1] = time.time_ns()
        plant.send(state(k + 1, sent[k + 1]))
        time.sleep(0.002)
    got = collect_frames(ctrl, 20)
    delays = np.array([(t - sent[wire.decode(f).seq]) / 1e9 for f, t in got])
    assert len(delays) == 20
    assert delays.min() >= 0.03  # never early: half the round trip each way
    assert np.median(delays) < 0.03 + 0.02  # and not much later (a loaded host stalls)


@pytest.mark.parametrize("tcp_shim", [Shaper(DEFAULT_DELAY_SPEC, keeps_order=True, seed=11)],
                         indirect=True)
def test_tcp_round_trip_follows_the_model(tcp_shim) -> None:
    """1,500 round trips (one sample every 2 ms) over real sockets in rtt mode: the RTT the
    plant side measures has the model's distribution."""
    plant, ctrl, proxy, core = tcp_shim
    stamps: dict[int, int] = {}
    rtts: list[float] = []
    stop = threading.Event()

    def controller() -> None:
        while not stop.is_set():
            f = ctrl.recv(0.01)
            if f is not None:
                s = wire.decode(f)
                ctrl.send(command(s.seq, s.seq, s.stamp_ns))

    t = threading.Thread(target=controller, daemon=True)
    t.start()
    n = 1500
    next_ns = time.monotonic_ns()
    for k in range(1, n + 1):
        while time.monotonic_ns() < next_ns:
            f = plant.recv(0.0005)
            if f is not None:
                c = wire.decode(f)
                rtts.append((time.time_ns() - stamps[c.echo_seq]) / 1e9)
        stamps[k] = time.time_ns()
        plant.send(state(k, stamps[k]))
        next_ns += 2_000_000
    for f, arrived in collect_frames(plant, n - len(rtts), timeout_s=2.0):
        rtts.append((arrived - stamps[wire.decode(f).echo_seq]) / 1e9)
    stop.set()
    t.join(2)
    assert len(rtts) >= 0.95 * n
    # an in-order path of 1,500 messages 2 ms apart shows ~0.035 (fifo: the path descends at
    # most 2 ms per message); host stalls add some: 0.12 holds, while a model 20 ms off in its
    # mean is far beyond it
    assert stats.kstest(rtts, MODEL.cdf).statistic < 0.12
    assert stats.kstest(rtts, parse_delay("gamma:mean=0.05,min=0.01").cdf).statistic > 0.2


def test_tcp_garbage_is_rejected_without_killing_the_proxy(tcp_shim) -> None:
    plant, ctrl, proxy, core = tcp_shim
    ctrl._sock.sendall(b"\x00garbage HL\xff\xff nonsense" * 20)
    ctrl.send(command(1))
    assert [f for f, _ in collect_frames(plant, 1)] == [command(1)]
    assert core.counters["rejected"] >= 1
    endpoint = proxy.controller_side.local_endpoint
    with socket.create_connection(("127.0.0.1", int(endpoint.rsplit(":")[1]))) as s:
        s.settimeout(2)
        assert s.recv(10) == b""  # a second controller is refused while one is connected
    ctrl.close()  # the controller goes; the next one is accepted
    again = open_link("tcp", "controller", connect=proxy.controller_side.local_endpoint)
    try:
        deadline = time.monotonic() + 10
        while proxy.controller_side.peers < 2 and time.monotonic() < deadline:
            again.recv(0.01)
        plant.send(state(5))
        assert [f for f, _ in collect_frames(again, 1)] == [state(5)]
    finally:
        again.close()


def test_with_the_session_key_forged_frames_go_no_further_than_the_shim() -> None:
    key = bytes(range(32))
    core = NetemCore(Shaper("const:0", keeps_order=True), key=key)
    signed = wire.Command(1, 5, 0.5, 1, 1).encode(key)
    assert core.on_frame("downlink", wire.Command(2, 5, 0.5, 1, 1).encode()) is None
    assert core.on_frame("downlink", wire.Command(3, 5, 0.5, 1, 1).encode(bytes(32))) is None
    assert core.on_frame("downlink", signed) is not None
    sent = []
    core.release_due(lambda d, f: sent.append(f) or True)
    assert sent == [signed] and core.counters["forged"] == 2


def test_tcp_a_silent_controller_is_replaced_by_the_next_one(tcp_shim) -> None:
    plant, ctrl, proxy, core = tcp_shim
    proxy.controller_side._idle_s = 0.2  # the shim's default is 1 s
    time.sleep(0.3)  # ctrl sends nothing: it only holds the slot
    again = open_link("tcp", "controller", connect=proxy.controller_side.local_endpoint)
    try:
        deadline = time.monotonic() + 10
        while proxy.controller_side.peers < 2 and time.monotonic() < deadline:
            again.recv(0.01)
        assert proxy.controller_side.counters.refused == 0
        again.send(command(7))
        assert [f for f, _ in collect_frames(plant, 1)] == [command(7)]
    finally:
        again.close()


# -- zenoh ---------------------------------------------------------------------------------------

def test_zenoh_relay_delays_and_forwards() -> None:
    import argparse

    from hil.session.config import load_session
    from netem.cli import link_sides

    p_plant, p_netem = free_tcp_port(), free_tcp_port()
    tag = f"test/netem{p_plant}"
    plant = open_link("zenoh", "plant", listen=f"tcp/127.0.0.1:{p_plant}", prefix=f"{tag}/p")
    core = NetemCore(Shaper("const:0.04", split=0.5, keeps_order=False))
    bridge = Relay(core, "zenoh",
                   plant_side={"connect": f"tcp/127.0.0.1:{p_plant}", "prefix": f"{tag}/p"},
                   controller_side={"listen": f"tcp/127.0.0.1:{p_netem}", "prefix": f"{tag}/c"})
    thread = threading.Thread(target=bridge.run, daemon=True)
    thread.start()
    ctrl = open_link("zenoh", "controller", connect=f"tcp/127.0.0.1:{p_netem}",
                     prefix=f"{tag}/c")
    try:
        deadline = time.monotonic() + 10
        while not (plant.connected and ctrl.connected) and time.monotonic() < deadline:
            time.sleep(0.05)
        sent = {}
        for k in range(1, 21):
            sent[k] = time.time_ns()
            plant.send(state(k, sent[k]))
            ctrl.send(command(k))
            time.sleep(0.002)
        ups = collect_frames(ctrl, 20)
        downs = collect_frames(plant, 20)
        assert sorted(wire.decode(f).seq for f, _ in ups) == list(range(1, 21))
        assert sorted(wire.decode(f).seq for f, _ in downs) == list(range(1, 21))
        assert min((t - sent[wire.decode(f).seq]) / 1e9 for f, t in ups) >= 0.02
    finally:
        bridge.stop()
        thread.join(5)
        plant.close()
        ctrl.close()
    with pytest.raises(ConfigError, match="differ"):  # netem gives each side its prefix
        link_sides(load_session(overrides={"link.transport": "zenoh"}),
                   argparse.Namespace(plant_prefix="a", controller_prefix="a"))


# -- the command line ----------------------------------------------------------------------------

def test_export_tc_matches_hil_delay(tmp_path: Path) -> None:
    out = tmp_path / "hilgamma.dist"
    r = subprocess.run([sys.executable, "-m", "netem", "--export-tc", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    table = netem_table(DEFAULT_DELAY_SPEC)
    assert out.read_text() == table.text
    assert table.tc_args("hilgamma") in r.stdout
    assert "clips" in r.stderr and table.warning in r.stderr


def test_cli_status_control_and_clean_stop(tmp_path: Path) -> None:
    plant = open_link("tcp", "plant", listen="127.0.0.1:0")
    port, control = free_tcp_port(), free_tcp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "netem", "--transport", "tcp", "--listen", f"127.0.0.1:{port}",
         "--connect", plant.local_endpoint, "--duration", "0", "--status", "--rt-priority",
         "0", "--record", str(tmp_path / "netem.mcap"), "--control", f"127.0.0.1:{control}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        reply = None
        while reply is None and time.monotonic() < deadline:
            plant.recv(0.05)
            try:
                reply = send_control(f"127.0.0.1:{control}", {"loss": "bernoulli:p=0.5"})
            except Exception:
                time.sleep(0.1)
        assert reply is not None and reply["ok"]
        ctl = subprocess.run([sys.executable, "-m", "netem", "--send-control",
                              f"127.0.0.1:{control}", '{"get": true}'], capture_output=True,
                             text=True, timeout=60)
        assert json.loads(ctl.stdout)["config"]["loss"] == "bernoulli:p=0.5"
        time.sleep(0.6)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        plant.close()
    assert proc.returncode == 0, err
    lines = [json.loads(x) for x in out.strip().splitlines()]
    assert lines[0]["node"] == "netem" and "forwarded" in lines[0] and "in_flight" in lines[0]
    assert "final" in lines[-1] and lines[-1]["final"]["config_changes"] == 1
    events = read_tables(tmp_path / "netem.mcap", "/events")["/events"]
    assert list(events["kind"]).count("config_change") == 2  # the start, and the change

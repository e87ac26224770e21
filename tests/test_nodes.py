"""plant_node and controller_node on a fake clock over the in-memory loopback twin: the loop
logic without sockets or sleeping (the real processes are in tests/test_e2e.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller_node.node import ControllerNode
from hil.core.clock import FakeClock
from hil.core.errors import ConfigError
from hil.law.pid2dof import ControllerConfig
from hil.link import open_link
from hil.protocol import wire
from hil.session.config import load_session
from plant_node.driver import PlantDriver, Reading, load_driver
from plant_node.node import PlantNode
from plant_node.sim_driver import SimulatedCylinder

_channels = itertools.count()


def make_pair(**overrides: object):
    session = load_session(None, env={}, overrides={"link.transport": "loopback", **overrides})
    channel = f"nodes-{next(_channels)}"
    clock = FakeClock()
    plant_link = open_link("loopback", "plant", listen=channel)
    ctrl_link = open_link("loopback", "controller", connect=channel)
    plant = PlantNode(session, plant_link, SimulatedCylinder(session), clock)
    ctrl = ControllerNode(session, ctrl_link, ControllerConfig.load(None), clock)
    return session, clock, plant, ctrl, plant_link, ctrl_link


def run(plant: PlantNode, ctrl: ControllerNode | None, ticks: int, every: int = 20) -> None:
    for i in range(ticks):
        plant.tick()
        if ctrl is not None and i % every == 0:
            ctrl.receive(ctrl.link.recv_latest())
            ctrl.step()


def test_the_loop_tracks_the_reference_and_every_command_gives_an_rtt() -> None:
    session, clock, plant, ctrl, *_ = make_pair()
    run(plant, ctrl, 2 * 2000 * 3)  # 6 s: one pulse up and down
    x = plant.driver.cylinder.state.position
    assert x == pytest.approx(0.05, abs=2e-3)  # back at the low level after the pulse
    assert plant.stats.commands == ctrl.stats.commands
    assert plant.stats.rtt.count == ctrl.stats.commands
    # no network delay: the command sent after tick i is seen at tick i + 1, one tick later
    assert plant.stats.rtt.mean_ns == 500_000 and plant.stats.rtt.max_ns == 500_000
    assert plant.stats.watchdog_trips == 0 and not plant.tripped
    assert plant.stats.overruns == 0


def test_watchdog_closes_the_valve_and_the_owner_reopens_it_bumplessly() -> None:
    session, clock, plant, ctrl, *_ = make_pair()
    assert plant.limits["watchdog_s"] == 0.196  # derived from the default delay model
    run(plant, ctrl, 2000)  # 1 s: the pulse has started, the valve is open
    assert plant.valve != 0.0
    owner = plant.owner
    run(plant, None, int(plant.limits["watchdog_s"] / 5e-4) + 2)  # silent past the watchdog
    assert plant.tripped and plant.valve == 0.0 and plant.stats.watchdog_trips == 1
    assert plant.owner == owner  # the valve closed; the ownership lapses only much later
    first = None
    for _ in range(3):
        run(plant, ctrl, 20)
        if first is None and not plant.tripped:
            first = plant.valve
    assert not plant.tripped and plant.valve != 0.0
    assert plant.stats.rejected["early_claim"] == 0 and plant.stats.owners == 1
    # the controller tracked the closed valve: its first command reopens it from 0
    assert first is not None and abs(first) < 0.05 and ctrl.stats.tracked_closed >= 1


def test_the_owner_lapses_after_the_owner_lapse_time_and_a_new_claim_must_see_the_release(
) -> None:
    session, clock, plant, ctrl, *_ = make_pair()
    run(plant, ctrl, 2000)
    lapse_ticks = int(plant.limits["owner_lapse_s"] / 5e-4) + 2
    run(plant, None, lapse_ticks)
    assert plant.owner == 0 and plant.tripped
    seq = plant.gate.free_since - 5  # a sample sent before the release
    # A command that answers a sample from before the release is an early claim
    old = wire.Command(seq=ctrl.stats.commands + 50, stamp_ns=1, u=0.5, echo_seq=seq,
                       echo_stamp_ns=plant.gate.stamp_of(seq), session=plant.session_id,
                       controller_id=ctrl.controller_id)
    ctrl.link.send(old.encode())
    plant.tick()
    assert plant.stats.rejected["early_claim"] == 1, plant.stats.rejected
    assert plant.owner == 0 and plant.valve == 0.0
    run(plant, ctrl, 60)
    assert plant.owner == ctrl.controller_id and plant.stats.owners == 2


def _inject(link, frame_bytes: bytes) -> None:
    link.send(frame_bytes)


def test_malformed_stale_and_foreign_commands_never_reach_the_valve_nor_the_rtt() -> None:
    session, clock, plant, ctrl, plant_link, ctrl_link = make_pair()
    run(plant, ctrl, 2000)
    u_before = plant.valve
    rtt_before = plant.stats.rtt.count
    seq = plant.seq
    old = seq - int(plant.limits["echo_max_age_s"] / 5e-4) - 10  # older than the echo limit
    good_echo = dict(echo_seq=seq, echo_stamp_ns=plant.gate.stamp_of(seq),
                     controller_id=ctrl.controller_id)
    applied = plant.gate.applied_seq
    bad = [
        wire.Command(seq=10_000, stamp_ns=1, u=1.0, echo_seq=seq, echo_stamp_ns=123,
                     session=plant.session_id),  # echoes a stamp this plant never sent
        wire.Command(seq=10_004, stamp_ns=1, u=1.0, echo_seq=old,
                     echo_stamp_ns=plant.gate.stamp_of(old), session=plant.session_id,
                     controller_id=ctrl.controller_id),  # answers a sample too old
        wire.Command(seq=10_002, stamp_ns=1, u=1.0, **good_echo),  # no session id
        wire.Command(seq=10_001, stamp_ns=1, u=-1.0, session=plant.session_id ^ 1,
                     **good_echo),  # another session
        wire.Command(seq=1, stamp_ns=1, u=-1.0, session=plant.session_id,
                     **good_echo),  # older than the applied command
        wire.Command(seq=applied, stamp_ns=1, u=-1.0, session=plant.session_id,
                     **good_echo),  # the applied command's own seq again
        wire.Command(seq=10_003, stamp_ns=1, u=1.0, session=plant.session_id,
                     **(good_echo | {"controller_id": ctrl.controller_id ^ 1})),  # not the owner
    ]
    for frame in bad:
        ctrl_link.send(frame.encode())
    corrupt = bytearray(wire.Command(seq=20_000, stamp_ns=1, u=1.0, **good_echo).encode())
    corrupt[20] ^= 0xFF
    ctrl_link.send(bytes(corrupt))
    plant.tick()
    assert plant.valve == u_before
    assert plant.stats.rejected["unknown_echo"] == 1
    assert plant.stats.rejected["stale"] == 1
    assert plant.stats.rejected["session"] == 2
    assert plant.stats.rejected["out_of_order"] == 2
    assert plant.stats.rejected["not_owner"] == 1
    assert plant.stats.rejected["crc"] == 1
    assert plant.stats.rtt.count == rtt_before  # only accepted commands give a round trip


def test_an_overtaken_command_gives_its_round_trip_once_and_moves_no_valve() -> None:
    # A reordering link delivers its late draws after newer commands: they are refused
    # (P-21) but their round trips are real, and dropping them would censor the RTT.
    session, clock, plant, ctrl, plant_link, ctrl_link = make_pair()
    run(plant, ctrl, 200)
    seq = plant.seq
    echo = dict(echo_seq=seq, echo_stamp_ns=plant.gate.stamp_of(seq), session=plant.session_id,
                controller_id=ctrl.controller_id)
    base = plant.gate.applied_seq
    newer = wire.Command(seq=base + 10, stamp_ns=1, u=0.3, **echo).encode()
    older = wire.Command(seq=base + 5, stamp_ns=1, u=-0.9, **echo).encode()
    ctrl_link.send(newer)
    plant.tick()
    rtt, accepted = plant.stats.rtt.count, plant.stats.accepted
    clock.advance(0.0005)
    ctrl_link.send(older)
    plant.tick()
    assert plant.valve == 0.3 and plant.stats.accepted == accepted
    assert plant.stats.rejected["out_of_order"] == 1
    assert plant.stats.rtt.count == rtt + 1
    for _ in range(3):  # the same frame again is a replay: refused, and no round trip
        clock.advance(0.0005)
        ctrl_link.send(older)
        plant.tick()
    assert plant.stats.rejected["out_of_order"] == 4
    assert plant.stats.rtt.count == rtt + 1 and plant.valve == 0.3


def test_a_duplicate_within_one_tick_is_out_of_order_not_accepted() -> None:
    session, clock, plant, ctrl, plant_link, ctrl_link = make_pair()
    run(plant, ctrl, 200)
    accepted = plant.stats.accepted
    seq = plant.seq
    cmd = wire.Command(seq=plant.gate.applied_seq + 1, stamp_ns=1, u=0.2, echo_seq=seq,
                       echo_stamp_ns=plant.gate.stamp_of(seq), session=plant.session_id,
                       controller_id=ctrl.controller_id).encode()
    for _ in range(30):
        ctrl_link.send(cmd)
    plant.tick()
    assert plant.stats.accepted == accepted + 1
    assert plant.stats.rejected["out_of_order"] == 29
    assert plant.valve == 0.2


def test_the_last_applied_seq_is_not_applied_again_after_the_owner_lapses() -> None:
    session, clock, plant, ctrl, plant_link, ctrl_link = make_pair()
    run(plant, ctrl, 2000)
    applied = plant.gate.applied_seq
    run(plant, None, int(plant.limits["owner_lapse_s"] / 5e-4) + 50)
    assert plant.owner == 0
    seq = plant.seq  # a sample after the release: the claim itself would be in time
    again = wire.Command(seq=applied, stamp_ns=1, u=1.0, echo_seq=seq,
                         echo_stamp_ns=plant.gate.stamp_of(seq), session=plant.session_id,
                         controller_id=ctrl.controller_id)
    for _ in range(20):
        ctrl_link.send(again.encode())
        plant.tick()
    assert plant.valve == 0.0 and plant.owner == 0
    assert plant.stats.rejected["out_of_order"] == 20


def test_one_controller_drives_a_second_stands_by_and_takes_over_when_the_first_lapses() -> None:
    session, clock, plant, first, plant_link, ctrl_link = make_pair()
    run(plant, first, 2000)
    assert plant.owner == first.controller_id and plant.stats.owners == 1
    # A second controller on the same link: it sees the plant owned by the first
    second = ControllerNode(session, ctrl_link, ControllerConfig.load(None), clock)
    second.hello()
    u_owner = plant.valve
    for _ in range(4):  # both controllers answer the same samples
        for _ in range(20):
            plant.tick()
            clock.advance(0.0005)
        sample = ctrl_link.recv_latest()
        first.receive(sample)
        second.receive(sample)
        first.step()
        second.step()
    assert second._standby and second.stats.standby == 4
    assert plant.owner == first.controller_id
    assert plant.stats.rejected["not_owner"] >= 3
    assert plant.valve != 0.0 and abs(plant.valve - u_owner) < 0.2  # the first one still drives
    # The first goes silent: the watchdog closes the valve, its lapse releases the plant, and
    # the second takes it over
    first_u = None
    for _ in range(int(plant.limits["owner_lapse_s"] / 0.01) + 10):
        for _ in range(20):
            plant.tick()
            clock.advance(0.0005)
            if first_u is None and plant.owner == second.controller_id:
                first_u = plant.valve
        second.receive(ctrl_link.recv_latest())
        second.step()
    assert plant.stats.watchdog_trips == 1 and plant.stats.owners == 2
    assert plant.owner == second.controller_id and not second._standby
    assert not plant.tripped
    # bumpless: its law tracked the valve while standing by, and the valve was closed
    assert first_u is not None and abs(first_u) < 0.01


def test_controller_holds_when_samples_stop_and_restarts_bumplessly_on_a_new_plant() -> None:
    session, clock, plant, ctrl, plant_link, ctrl_link = make_pair()
    run(plant, ctrl, 2000)
    i_before = float(ctrl.law.state.integral)
    # no samples for longer than stale_s (the watchdog time): periods are held, nothing sent
    clock.advance(int(ctrl.stale_ns + 10_000_000))
    sent = ctrl.stats.commands
    for _ in range(20):
        clock.advance(10_000_000)
        ctrl.step()
    assert ctrl.stats.commands == sent and ctrl.stats.held == 20
    assert float(ctrl.law.state.integral) == i_before
    # a new plant session (a restarted plant): the law restarts from the reported valve state
    plant = PlantNode(session, plant_link, SimulatedCylinder(session), clock)
    run(plant, ctrl, 200)
    assert ctrl.stats.restarts == 2


def test_driver_loading_by_name_and_path_and_clear_errors() -> None:
    assert load_driver("sim") is SimulatedCylinder
    assert load_driver("plant_node.sim_driver:SimulatedCylinder") is SimulatedCylinder
    with pytest.raises(ConfigError, match="unknown plant driver"):
        load_driver("nope")
    with pytest.raises(ConfigError, match="cannot load"):
        load_driver("no.such.module:Driver")
    with pytest.raises(ConfigError, match="not a PlantDriver"):
        load_driver("hil.law.pid2dof:TwoDofPid")


class _Integrator(PlantDriver):
    """A minimal custom driver: x' = 0.2 u (a stand-in for a user's rig)."""

    name = "integrator"

    def __init__(self, session):
        super().__init__(session)
        self.x = 0.05

    def read(self, time_ns: int, period_ns: int) -> Reading:
        return Reading(self.x)

    def write(self, time_ns: int, period_ns: int, u: float) -> None:
        self.x += 0.2 * u * period_ns * 1e-9


def test_a_custom_driver_runs_the_loop_and_absent_channels_travel_as_absent() -> None:
    session = load_session(None, env={}, overrides={"link.transport": "loopback"})
    clock = FakeClock()
    channel = f"nodes-{next(_channels)}"
    p_link = open_link("loopback", "plant", listen=channel)
    c_link = open_link("loopback", "controller", connect=channel)
    plant = PlantNode(session, p_link, _Integrator(session), clock)
    ctrl = ControllerNode(session, c_link, ControllerConfig.load(None, overlap=0.0), clock)
    run(plant, ctrl, 2000 * 3)
    assert plant.driver.x > 0.1  # it followed the pulse up
    assert ctrl.sample.velocity_m_s is None and ctrl.sample.load_pressure_pa is None
    assert np.isfinite(ctrl.sample.position_m)


def test_session_start_hello_and_version_mismatch() -> None:
    session, clock, plant, ctrl, plant_link, ctrl_link = make_pair()
    plant.tick()  # the plant announces its session on start
    hello = wire.decode(ctrl_link.recv(0))
    assert isinstance(hello, wire.Hello) and hello.session == plant.session_id
    ctrl.hello()
    plant.tick()
    frames = [wire.decode(f) for f in iter(lambda: ctrl_link.recv(0), None)]
    assert any(isinstance(f, wire.Hello) for f in frames)  # answered
    # a frame of another protocol version: the plant logs it and keeps the valve closed
    alien = bytearray(wire.Command(seq=5, stamp_ns=1, u=1.0).encode())
    alien[2] = 9
    ctrl_link.send(bytes(alien))
    plant.tick()
    assert plant.stats.rejected["version"] == 1 and plant.valve == 0.0
    assert 9 in plant.versions_seen
    # the controller stops with a clear error on a plant of another version
    bad_state = bytearray(wire.State(seq=1, stamp_ns=1, position_m=0.05).encode())
    bad_state[2] = 9
    with pytest.raises(ConfigError, match="v9"):
        ctrl.receive(bytes(bad_state))


def test_the_controller_says_hello_on_every_connection_over_tcp() -> None:
    from hil.core.clock import SystemClock

    session = load_session(None, env={}, overrides={"link.transport": "tcp"})
    plant_link = open_link("tcp", "plant", listen="127.0.0.1:0")
    ctrl_link = open_link("tcp", "controller", connect=plant_link.local_endpoint,
                          backoff_initial_s=0.01, backoff_max_s=0.02)
    ctrl = ControllerNode(session, ctrl_link, ControllerConfig.load(None), SystemClock())
    hellos = []
    try:
        for _ in range(2):  # the first connection, then one after the plant side dropped it
            ctrl.run(0.3)
            while (data := plant_link.recv(0.2)) is not None:
                frame = wire.decode(data)
                if isinstance(frame, wire.Hello):
                    hellos.append(frame)
            plant_link._lost("test: drop the client")
    finally:
        ctrl_link.close()
        plant_link.close()
    assert len(hellos) == 2 and all(h.role == wire.ROLE_CONTROLLER for h in hellos)

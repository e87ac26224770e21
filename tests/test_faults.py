"""Faults with real processes and real sockets, asserted on the recordings (issue 8).

Each test injects one fault into a running session (kill -9, SIGSTOP/SIGCONT, netem killed or
partitioned, a second controller, the plant killed) and checks the plant's recording: the
valve closed and the piston stayed put, the plant kept ticking and recording without a gap,
control came back bumplessly, and no stale command reached the valve. The figures (detection
time, excursion, what is lost) are measured by bench/bench_faults.py.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import Node

from hil.analysis import watchdog_episodes
from hil.link import free_tcp_port
from hil.recording.read import read_tables
from hil.session import limits
from hil.session.config import load_session

pytestmark = pytest.mark.slow

STALE_S = limits.echo_max_age_s(load_session(env={}))  # the oldest echo a plant applies
# A moving reference, so that a fault finds the valve open and a bump would show.
MOVING = ["--profile", "sine:amplitude=0.04,offset=0.1,frequency=0.25"]


def plant(ep: str, record: Path, transport: str = "tcp", *extra: str) -> Node:
    """A plant that runs until stopped, ready (ticking) when this returns."""
    return Node(["plant_node", "--transport", transport, "--listen", ep, "--duration", "0",
                 "--record", str(record), "--rt-priority", "0", *extra]).ready()


def controller(ep: str, transport: str = "tcp", *extra: str) -> Node:
    """A controller that runs until stopped, once it receives the plant's samples."""
    return Node(["controller_node", "--transport", transport, "--connect", ep, "--duration",
                 "0", *MOVING, *extra]).until(lambda s: s.get("position_m") is not None)


def final(node: Node) -> dict:
    """Stop a node as compose or `hil lab` does (SIGTERM), and read its closing statistics."""
    node.signal(signal.SIGTERM)
    return node.final()


def kill(node: Node) -> int:
    return node.kill()


class Outcome:
    """The plant's recording around one fault that began at `t_fault` (wall ns): the first
    watchdog episode after it (`hil.analysis.watchdog_episodes`)."""

    def __init__(self, record: Path, t_fault: int) -> None:
        tables = read_tables(record)
        self.state, self.events = tables["/plant/state"], tables["/events"]
        after = [e for e in watchdog_episodes(self.state) if e["trip_ns"] > t_fault]
        assert after, "the watchdog never tripped after the fault"
        self.episode = e = after[0]
        assert e["clear_ns"] is not None, "control never came back"
        self.back = e["clear_ns"]
        self.detection_s = (e["trip_ns"] - t_fault) / 1e9
        self.lost = int((np.diff(self.state["seq"]) != 1).sum())

    def check(self, what: str, *, min_closed_s: float = 0.2) -> None:
        e = self.episode
        assert self.lost == 0  # the plant kept ticking and recording through the fault
        assert e["valve_max"] == 0.0 and e["closed_s"] >= min_closed_s
        # the valve closed: the piston stops where it is (its stiffness, not the load, holds it)
        assert e["excursion_m"] < 0.5e-3
        # bumpless: control resumes from the closed valve, not from the opening the fault
        # found (which the moving reference keeps well away from 0)
        assert e["u_before"] > 0.02 and abs(e["first_u"]) < 0.25 * e["u_before"]
        print(f"{what}: watchdog after {self.detection_s * 1e3:.0f} ms (coasting "
              f"{e['coast_m'] * 1e3:.2f} mm), then {e['excursion_m'] * 1e3:.3f} mm with the "
              f"valve closed for {e['closed_s']:.2f} s; first command {e['first_u']:+.4f}; "
              f"{len(self.state)} ticks, {self.lost} lost")

    def owners(self) -> list[str]:
        details = self.events["detail"][self.events["kind"] == "owner"]
        return [re.search(r"controller (\w{8})", str(d)).group(1) for d in details]


def no_stale_command_applied(record: Path, controller_record: Path) -> float:
    """The oldest sample any command answered, at the tick the valve took it up (s)."""
    state = read_tables(record)["/plant/state"]
    cmd = read_tables(controller_record)["/controller/command"]
    seq = state["applied_seq"]
    taken = np.flatnonzero((seq > 0) & (np.diff(seq, prepend=0) != 0))
    idx = np.searchsorted(cmd["seq"], seq[taken])
    assert np.all(cmd["seq"][idx] == seq[taken])
    age = (state["stamp_ns"][taken] - cmd["echo_stamp_ns"][idx]) / 1e9
    return float(age.max())


def test_controller_killed_the_valve_closes_and_a_new_controller_takes_over(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep, tmp_path / "plant.mcap")
    first = controller(ep)
    time.sleep(3.0)
    t_kill = kill(first)
    time.sleep(1.5)
    second = controller(ep)
    time.sleep(3.0)
    final(second)
    summary = final(p)
    out = Outcome(tmp_path / "plant.mcap", t_kill)
    out.check("controller killed")
    assert len(set(out.owners())) == 2  # the second controller drives the plant now
    # the start (valve closed, no controller yet) is not a trip: every trip came after the kill
    trips = out.events["stamp_ns"][out.events["kind"] == "watchdog_trip"]
    assert summary["watchdog_trips"] == len(trips) >= 1 and (trips > t_kill).all()


def test_controller_stopped_and_continued_takes_the_plant_back_bumplessly(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep, tmp_path / "plant.mcap")
    c = controller(ep, "tcp", "--record", str(tmp_path / "controller.mcap"))
    time.sleep(3.0)
    t_stop = c.signal(signal.SIGSTOP)
    time.sleep(1.5)  # longer than the owner lapse: the plant is released meanwhile
    t_cont = c.signal(signal.SIGCONT)
    time.sleep(2.5)
    summary = final(c)
    final(p)
    out = Outcome(tmp_path / "plant.mcap", t_stop)
    out.check("controller stopped 1.5 s")
    assert out.back > t_cont  # nothing it sent while stopped counted
    assert summary["standby"] > 0  # it saw the plant released and claimed it again
    oldest = no_stale_command_applied(tmp_path / "plant.mcap", tmp_path / "controller.mcap")
    assert oldest < STALE_S
    print(f"controller stopped: oldest sample an applied command answered {oldest * 1e3:.0f} ms")


def _netem(listen: str, connect: str, transport: str = "tcp", *extra: str) -> Node:
    return Node(["netem", "--transport", transport, "--listen", listen, "--connect", connect,
                 "--delay", "gamma:shape=2,scale=0.004,loc=0.004", "--duration", "0",
                 "--rt-priority", "0", *extra]).ready()


def test_netem_killed_the_plant_is_safe_and_control_resumes_when_it_is_back(
        tmp_path: Path) -> None:
    ep_p, ep_n = f"127.0.0.1:{free_tcp_port()}", f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep_p, tmp_path / "plant.mcap")
    n = _netem(ep_n, ep_p)
    c = controller(ep_n, "tcp", "--record", str(tmp_path / "controller.mcap"))
    time.sleep(3.5)
    t_kill = kill(n)
    time.sleep(1.0)
    n2 = _netem(ep_n, ep_p)
    time.sleep(3.0)
    summary = final(c)
    final(p)
    final(n2)
    out = Outcome(tmp_path / "plant.mcap", t_kill)
    out.check("netem killed")
    assert summary["link"]["reconnects"] >= 1 and summary["held"] > 10
    assert no_stale_command_applied(tmp_path / "plant.mcap",
                                    tmp_path / "controller.mcap") < STALE_S


def _send_control(ep: str, request: dict) -> dict:
    host, port = ep.rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall((json.dumps(request) + "\n").encode())
        return json.loads(s.makefile().readline())


@pytest.mark.parametrize("transport", ["tcp", "zenoh"])
def test_netem_partition_the_plant_is_safe_and_control_resumes(tmp_path: Path,
                                                               transport: str) -> None:
    z = "tcp/" if transport == "zenoh" else ""
    ep_p, ep_n = f"{z}127.0.0.1:{free_tcp_port()}", f"{z}127.0.0.1:{free_tcp_port()}"
    ctl = f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep_p, tmp_path / "plant.mcap", transport)
    n = _netem(ep_n, ep_p, transport, "--control", ctl)
    # on zenoh netem bridges the plant's prefix to its own (docs/netem.md)
    prefix = ["--prefix", "hil/session/netem"] if transport == "zenoh" else []
    c = controller(ep_n, transport, "--record", str(tmp_path / "controller.mcap"), *prefix)
    time.sleep(3.5)
    t_part = time.time_ns()
    reply = _send_control(ctl, {"partition_s": 1.0})
    assert reply["ok"], reply
    time.sleep(4.0)
    summary = final(c)
    final(p)
    netem_final = final(n)
    out = Outcome(tmp_path / "plant.mcap", t_part)
    out.check(f"netem partition 1 s ({transport})")
    assert summary["held"] > 10
    assert netem_final["partitioned"] > 0
    assert no_stale_command_applied(tmp_path / "plant.mcap",
                                    tmp_path / "controller.mcap") < STALE_S


def test_zenoh_a_second_controller_is_refused_then_takes_over_when_the_first_dies(
        tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    p = plant(ep, tmp_path / "plant.mcap", "zenoh")
    first = controller(ep, "zenoh")
    time.sleep(2.0)
    second = controller(ep, "zenoh")
    time.sleep(2.5)
    t_kill = kill(first)
    time.sleep(3.5)  # the owner lapses (0.98 s), then the standby drives
    summary = final(second)
    final(p)
    out = Outcome(tmp_path / "plant.mcap", t_kill)
    out.check("zenoh owner killed, standby took over", min_closed_s=0.0)
    refused = out.events["detail"][out.events["kind"] == "controller_refused"]
    owners = out.owners()
    assert len(owners) == 2 and owners[0] != owners[1]
    assert len(refused) == 1 and owners[1] in str(refused[0])  # logged with the refused id
    assert summary["standby"] > 100  # it stood by for seconds, then drove
    rejected = read_tables(tmp_path / "plant.mcap")["/events"]
    assert (rejected["kind"] == "frame_rejected").any()


def test_plant_killed_the_controller_holds_and_reconnects_and_the_file_is_finished(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep, tmp_path / "plant1.mcap")
    ctrl = controller(ep, "tcp", "--record", str(tmp_path / "controller.mcap"))
    time.sleep(3.0)
    first = ctrl.status()["plant_session"]
    t_kill = kill(p)
    time.sleep(1.0)
    p2 = plant(ep, tmp_path / "plant2.mcap")
    ctrl.until(lambda s: s.get("plant_session") is not None and s["plant_session"] != first)
    time.sleep(2.0)
    summary = final(ctrl)
    final(p2)
    assert summary["plant_sessions"] == 2       # it saw the new plant and started on it
    assert summary["held"] > 50                 # it held while the plant was gone
    assert summary["link"]["reconnects"] >= 1
    cmd = read_tables(tmp_path / "controller.mcap")["/controller/command"]
    gaps = np.diff(cmd["stamp_ns"]) / 1e9
    assert gaps.max() > 0.8                     # no commands while there was no plant
    assert np.all(np.isfinite(cmd["i_term"]))
    # The killed plant's recorder process saw it die, took what was in the ring and finished
    # the file: readable as it is, gap-free up to the plant's last tick, the loss recorded.
    tables = read_tables(tmp_path / "plant1.mcap")
    state = tables["/plant/state"]
    assert np.all(np.diff(state["seq"]) == 1) and state["seq"][0] == 1
    lost_s = (t_kill - int(state["stamp_ns"][-1])) / 1e9
    assert lost_s < 0.25  # what the plant had written when it died (its last ticks) is there
    assert "producer_lost" in set(tables["/events"]["kind"])
    print(f"plant killed: controller held {summary['held']} periods, "
          f"{summary['link']['reconnects']} reconnect(s), gap {gaps.max():.2f} s; its file "
          f"finished with {len(state)} ticks, {lost_s * 1e3:.0f} ms before the kill")

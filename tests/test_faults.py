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
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.recording.read import read_tables
from hil.replay import watchdog_episodes
from hil.transport import free_tcp_port

pytestmark = pytest.mark.slow

STALE_S = 0.5     # the plant's stale limit: 5 watchdog times
# A moving reference, so that a fault finds the valve open and a bump would show.
MOVING = ["--profile", "sine:amplitude=0.04,offset=0.1,frequency=0.25"]


def start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def plant(ep: str, seconds: float, record: Path, transport: str = "tcp",
          *extra: str) -> subprocess.Popen[str]:
    return start(["plant_node", "--transport", transport, "--listen", ep, "--duration",
                  str(seconds), "--record", str(record), "--rt-priority", "0", *extra])


def controller(ep: str, seconds: float, transport: str = "tcp",
               *extra: str) -> subprocess.Popen[str]:
    return start(["controller_node", "--transport", transport, "--connect", ep, "--duration",
                  str(seconds), *MOVING, *extra])


def final(proc: subprocess.Popen[str], timeout: float = 60) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])["final"]


def kill(proc: subprocess.Popen[str]) -> int:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return time.time_ns()


class Outcome:
    """The plant's recording around one fault that began at `t_fault` (wall ns): the first
    watchdog episode after it (`hil.replay.watchdog_episodes`)."""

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
    seq = state["command_seq"]
    taken = np.flatnonzero((seq > 0) & (np.diff(seq, prepend=-1) != 0))
    idx = np.searchsorted(cmd["seq"], seq[taken])
    assert np.all(cmd["seq"][idx] == seq[taken])
    age = (state["stamp_ns"][taken] - cmd["echo_stamp_ns"][idx]) / 1e9
    return float(age.max())


def test_controller_killed_the_valve_closes_and_a_new_controller_takes_over(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep, 10, tmp_path / "plant.mcap")
    time.sleep(1.0)
    first = controller(ep, 30)
    time.sleep(3.0)
    t_kill = kill(first)
    time.sleep(1.5)
    second = controller(ep, 3)
    final(second)
    summary = final(p)
    out = Outcome(tmp_path / "plant.mcap", t_kill)
    out.check("controller killed")
    assert len(set(out.owners())) == 2  # the second controller drives the plant now
    assert summary["watchdog_trips"] >= 2  # the first start (no controller yet) is not a trip


def test_controller_stopped_and_continued_takes_the_plant_back_bumplessly(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep, 9, tmp_path / "plant.mcap")
    time.sleep(1.0)
    c = controller(ep, 7, "tcp", "--record", str(tmp_path / "controller.mcap"))
    time.sleep(3.0)
    c.send_signal(signal.SIGSTOP)
    t_stop = time.time_ns()
    time.sleep(1.5)
    c.send_signal(signal.SIGCONT)
    t_cont = time.time_ns()
    summary = final(c)
    final(p)
    out = Outcome(tmp_path / "plant.mcap", t_stop)
    out.check("controller stopped 1.5 s")
    assert out.back > t_cont  # nothing it sent while stopped counted
    assert summary["standby"] > 0  # it saw the plant released and claimed it again
    oldest = no_stale_command_applied(tmp_path / "plant.mcap", tmp_path / "controller.mcap")
    assert oldest < STALE_S
    print(f"controller stopped: oldest sample an applied command answered {oldest * 1e3:.0f} ms")


def _netem(listen: str, connect: str, transport: str = "tcp", *extra: str):
    return start(["netem", "--transport", transport, "--listen", listen, "--connect", connect,
                  "--delay", "gamma:shape=2,scale=0.004,loc=0.004", "--duration", "30",
                  "--rt-priority", "0", *extra])


def test_netem_killed_the_plant_is_safe_and_control_resumes_when_it_is_back(
        tmp_path: Path) -> None:
    ep_p, ep_n = f"127.0.0.1:{free_tcp_port()}", f"127.0.0.1:{free_tcp_port()}"
    p = plant(ep_p, 11, tmp_path / "plant.mcap")
    n = _netem(ep_n, ep_p)
    time.sleep(1.0)
    c = controller(ep_n, 9, "tcp", "--record", str(tmp_path / "controller.mcap"))
    time.sleep(3.5)
    t_kill = kill(n)
    time.sleep(1.0)
    n2 = _netem(ep_n, ep_p)
    summary = final(c)
    final(p)
    n2.send_signal(signal.SIGTERM)
    n2.communicate(timeout=30)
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
    p = plant(ep_p, 10, tmp_path / "plant.mcap", transport)
    n = _netem(ep_n, ep_p, transport, "--control", ctl)
    time.sleep(1.5)
    # on zenoh netem bridges the plant's prefix to its own (docs/netem.md)
    prefix = ["--prefix", "hil/session/netem"] if transport == "zenoh" else []
    c = controller(ep_n, 8, transport, "--record", str(tmp_path / "controller.mcap"), *prefix)
    time.sleep(3.5)
    t_part = time.time_ns()
    reply = _send_control(ctl, {"partition_s": 1.0})
    assert reply["ok"], reply
    summary = final(c)
    final(p)
    n.send_signal(signal.SIGTERM)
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
    p = plant(ep, 10, tmp_path / "plant.mcap", "zenoh")
    time.sleep(1.0)
    first = controller(ep, 30, "zenoh")
    time.sleep(2.0)
    second = controller(ep, 6, "zenoh")
    time.sleep(2.5)
    t_kill = kill(first)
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


def test_plant_killed_the_controller_holds_and_reconnects_and_recover_restores_the_file(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    ctrl = controller(ep, 9, "tcp", "--record", str(tmp_path / "controller.mcap"))
    p = plant(ep, 30, tmp_path / "plant1.mcap")
    time.sleep(3.0)
    t_kill = kill(p)
    time.sleep(1.0)
    p2 = plant(ep, 4, tmp_path / "plant2.mcap")
    summary = final(ctrl)
    final(p2)
    assert summary["plant_sessions"] == 2       # it saw the new plant and started on it
    assert summary["held"] > 50                 # it held while the plant was gone
    assert summary["link"]["reconnects"] >= 1
    cmd = read_tables(tmp_path / "controller.mcap")["/controller/command"]
    gaps = np.diff(cmd["stamp_ns"]) / 1e9
    assert gaps.max() > 0.8                     # no commands while there was no plant
    assert np.all(np.isfinite(cmd["i_term"]))
    # The killed plant's recorder: `hil recover` rebuilds its file, gap-free to the last flush
    rec = subprocess.run([sys.executable, "-m", "hil.cli", "recover", "--json", "-o",
                          str(tmp_path / "plant1-fixed.mcap"), str(tmp_path / "plant1.mcap")],
                         capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0, rec.stderr
    state = read_tables(tmp_path / "plant1-fixed.mcap")["/plant/state"]
    assert np.all(np.diff(state["seq"]) == 1) and state["seq"][0] == 1
    lost_s = (t_kill - int(state["stamp_ns"][-1])) / 1e9
    assert lost_s < 1.0  # the recorder flushes every 0.25 s
    print(f"plant killed: controller held {summary['held']} periods, "
          f"{summary['link']['reconnects']} reconnect(s), gap {gaps.max():.2f} s; recovered "
          f"{len(state)} ticks, the last {lost_s * 1e3:.0f} ms before the kill lost")

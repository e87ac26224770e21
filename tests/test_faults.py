"""Faults with real processes over TCP: the controller killed (-9) and restarted, the plant
killed and restarted. Asserted on the plant's recording."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.recording.read import read_tables
from hil.transport import free_tcp_port


def start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for(proc: subprocess.Popen[str], seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)


@pytest.mark.slow
def test_controller_killed_the_valve_closes_and_a_new_controller_takes_over(
        tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    plant = start(["plant_node", "--transport", "tcp", "--listen", ep, "--duration", "9",
                   "--record", str(tmp_path / "plant.mcap"), "--rt-priority", "0"])
    time.sleep(1.0)
    hold = ["--profile", "const:0.1"]
    first = start(["controller_node", "--transport", "tcp", "--connect", ep, "--duration",
                   "30", *hold])
    time.sleep(3.0)
    first.send_signal(signal.SIGKILL)
    first.wait()
    t_kill = time.time_ns()
    time.sleep(1.5)
    second = start(["controller_node", "--transport", "tcp", "--connect", ep, "--duration",
                    "2.5", *hold])
    second.communicate(timeout=60)
    out, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err
    final = json.loads(out.strip().splitlines()[-1])["final"]
    state = read_tables(tmp_path / "plant.mcap")["/plant/state"]
    events = read_tables(tmp_path / "plant.mcap")["/events"]
    # the plant kept ticking and recording through the fault: no gap in its sequence
    assert np.all(np.diff(state["seq"]) == 1)
    trips = events["stamp_ns"][events["kind"] == "watchdog_trip"]
    clears = events["stamp_ns"][events["kind"] == "watchdog_clear"]
    trip = trips[trips > t_kill - 200_000_000][0]
    detection_s = (trip - t_kill) / 1e9
    assert detection_s < 0.1 + 0.4  # the watchdog time, plus a loaded CI box's scheduling
    after = state["stamp_ns"] > trip
    assert (clears > trip).any()  # the second controller took over
    clear = clears[clears > trip][0]
    tripped = after & (state["stamp_ns"] < clear - 1_000_000)  # the clearing tick applies u
    assert tripped.sum() > 1000 and np.all(state["valve_command"][tripped] == 0.0)
    x = state["position_m"]
    during = (state["stamp_ns"] > t_kill) & (state["stamp_ns"] < clear - 1_000_000)
    excursion = np.abs(x[during] - x[during][0]).max()
    assert excursion < 1e-3  # the valve closed: the piston stayed where the fault found it
    print(f"controller killed: watchdog after {detection_s * 1e3:.0f} ms, excursion "
          f"{excursion * 1e3:.2f} mm, {len(state)} ticks recorded without a gap")
    assert final["watchdog_trips"] >= 2  # the first start (no controller yet) is not a trip


@pytest.mark.slow
def test_plant_restarted_the_controller_holds_and_reconnects(tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    ctrl = start(["controller_node", "--transport", "tcp", "--connect", ep, "--duration", "9",
                  "--record", str(tmp_path / "controller.mcap")])
    plant = start(["plant_node", "--transport", "tcp", "--listen", ep, "--duration", "30",
                   "--rt-priority", "0"])
    time.sleep(3.0)
    plant.send_signal(signal.SIGKILL)
    plant.wait()
    time.sleep(1.0)
    plant2 = start(["plant_node", "--transport", "tcp", "--listen", ep, "--duration", "4",
                    "--rt-priority", "0"])
    out, err = ctrl.communicate(timeout=60)
    plant2.communicate(timeout=60)
    assert ctrl.returncode == 0, err
    final = json.loads(out.strip().splitlines()[-1])["final"]
    assert final["plant_sessions"] == 2       # it saw the new plant and started on it
    assert final["held"] > 50                 # it held while the plant was gone
    assert final["link"]["reconnects"] >= 1
    cmd = read_tables(tmp_path / "controller.mcap")["/controller/command"]
    gaps = np.diff(cmd["stamp_ns"]) / 1e9
    assert gaps.max() > 0.8                   # no commands while there was no plant
    assert np.all(np.isfinite(cmd["i_term"]))
    print(f"plant killed: controller held {final['held']} periods, "
          f"{final['link']['reconnects']} reconnect(s), gap {gaps.max():.2f} s")

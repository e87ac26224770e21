"""A user's own driver (examples/integrator_driver.py) in a real plant node process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import Node

from hil.link import free_tcp_port
from hil.recording.read import read_tables

ROOT = Path(__file__).resolve().parents[1]




@pytest.mark.slow
def test_example_driver_runs_in_a_plant_process(tmp_path: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "examples"))
    plant = Node(["plant_node", "--transport", "tcp", "--listen", ep, "--driver",
                  "integrator_driver:IntegratorDriver", "--duration", "0", "--record",
                  str(tmp_path / "plant.mcap"), "--rt-priority", "0"], env=env).ready()
    try:
        ctrl = subprocess.run([sys.executable, "-m", "controller_node", "--transport", "tcp",
                               "--connect", ep, "--duration", "2.5"], capture_output=True,
                              text=True, timeout=60)
        plant.signal(signal.SIGTERM)
        assert ctrl.returncode == 0, ctrl.stderr
        assert plant.final()["commands"] > 100
    finally:
        plant.stop()
    state = read_tables(tmp_path / "plant.mcap")["/plant/state"]
    assert state["position_m"].max() > 0.08            # it moved up with the pulse
    assert all(v != v for v in state["velocity_m_s"][:10])  # absent channels: recorded null


def test_a_driver_that_cannot_load_is_a_clear_start_up_error() -> None:
    p = subprocess.run([sys.executable, "-m", "plant_node", "--driver", "nowhere:Driver",
                        "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "nowhere" in p.stderr and "Traceback" not in p.stderr

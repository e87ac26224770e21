"""`docker-compose up` for real: a short two-node lab session in containers, then assertions on
the recordings in the mounted directory. Needs a Docker engine: ../shared/tools/docker-engine
brings one up where it exists (CI); elsewhere without Docker the test is skipped."""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hil.delay import parse_delay
from hil.recording.read import read_tables

ROOT = Path(__file__).resolve().parents[1]
ENGINE = ROOT.parent / "shared" / "tools" / "docker-engine"


def _compose() -> list[str]:
    if ENGINE.exists():
        subprocess.run([str(ENGINE)], check=True, capture_output=True, timeout=1500)
    if shutil.which("docker-compose"):
        cmd = ["docker-compose"]
    elif shutil.which("docker"):
        cmd = ["docker", "compose"]
    else:
        pytest.skip("no Docker engine here (no ../shared/tools/docker-engine, no docker)")
    if subprocess.run([*cmd, "version"], capture_output=True).returncode != 0:
        pytest.skip("docker compose is not usable here")
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        pytest.skip("no Docker engine answers here")
    return cmd


@pytest.mark.docker
@pytest.mark.slow
@pytest.mark.parametrize("transport", ["zenoh", "tcp"])
def test_compose_lab_session(tmp_path: Path, transport: str) -> None:
    compose = _compose()
    project = f"hiltest{uuid.uuid4().hex[:8]}"
    delay = "gamma:shape=2,scale=0.01,loc=0.01"
    env = dict(os.environ, HIL_TRANSPORT=transport, HIL_DURATION="14", HIL_DELAY=delay,
               HIL_SEED="3", HIL_SESSION="t", HIL_RECORDINGS=str(tmp_path))
    base = [*compose, "-p", project, "-f", str(ROOT / "docker-compose.yml")]
    if transport == "zenoh":  # and the optional bus recorder (a compose profile)
        base += ["--profile", "recorder"]
    try:
        # No abort flags: the session must end by itself (controller after HIL_DURATION, then
        # netem and the plant, which linger), and every node must exit cleanly.
        up = subprocess.run([*base, "up", "--build"], env=env, capture_output=True, text=True,
                            timeout=1200)
        assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
        ids = subprocess.run([*base, "ps", "-q"], env=env, capture_output=True, text=True,
                             check=True).stdout.split()
        assert len(ids) == (5 if transport == "zenoh" else 4)  # keygen, plant, netem, ctrl
        # both nodes hold the key keygen made (docs/protocol.md, Authentication)
        assert up.stdout.count("frames signed and verified with the session key") == 2
        codes = subprocess.run(["docker", "inspect", "--format", "{{.State.ExitCode}}", *ids],
                               capture_output=True, text=True, check=True).stdout.split()
        assert set(codes) == {"0"}, up.stdout[-3000:]
    finally:
        subprocess.run([*base, "down", "--volumes", "--remove-orphans"], env=env,
                       capture_output=True, timeout=300)
    out = tmp_path / "t"
    plant = read_tables(out / "plant.mcap")
    ctrl = read_tables(out / "controller.mcap")
    netem = read_tables(out / "netem.mcap")
    for topic in ("/plant/state", "/plant/timing", "/link/rtt"):
        assert len(plant[topic]) > 0, topic
    assert len(ctrl["/controller/command"]) > 500
    assert len(netem["/netem/delay"]) > 1000
    if transport == "zenoh":  # the bus recorder sees the states on both sides of netem
        keys = set(read_tables(out / "bus.mcap")["/bus/state"]["key"])
        assert keys == {"hil/plant/state", "hil/controller/state"}
    # measured RTT against the configured model
    rtt = plant["/link/rtt"]["rtt_s"]
    assert len(rtt) > 500
    # Containers get no real-time priority here and share 2 cores: the plant's late ticks
    # and the controller's late periods lengthen the tail (KS 0.04-0.12 seen on this host,
    # against about 0.03 for a perfect sampler at this count), so the bound is loose; the
    # median must sit on the model's.
    model = parse_delay(delay)
    ks = stats.kstest(rtt, model.cdf).statistic
    assert ks < 0.2, f"KS {ks:.3f} of the measured RTT against {delay}"
    assert np.median(rtt) == pytest.approx(float(model.ppf(0.5)), rel=0.25)
    # tracking: the pulse up to 0.15 m is followed
    x = plant["/plant/state"]["position_m"]
    assert x.max() == pytest.approx(0.15, abs=5e-3)
    assert np.isfinite(x).all()

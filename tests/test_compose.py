"""`docker-compose up` for real: a short two-node lab session in containers, then assertions on
the recordings in the mounted directory. Needs a Docker engine: ../shared/tools/docker-engine
brings one up where it exists (CI); elsewhere without Docker the test is skipped."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hil.channel import parse_delay
from hil.recording.read import read_metadata, read_tables

ROOT = Path(__file__).resolve().parents[1]
ENGINE = ROOT.parent / "shared" / "tools" / "docker-engine"
RT_BUDGET = Path("/sys/fs/cgroup/cpu/cpu.rt_runtime_us")  # cgroup v1 real-time groups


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
    env = dict(os.environ, HIL_TRANSPORT=transport, HIL_DURATION="8", HIL_DELAY=delay,
               HIL_SEED="3", HIL_SESSION="t", HIL_RECORDINGS=str(tmp_path))
    if transport == "tcp":  # no name given: a fresh dated folder, as `hil lab` makes
        del env["HIL_SESSION"]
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
        # plant, netem and controller hold the key keygen made (docs/protocol.md)
        assert up.stdout.count("frames signed and verified with the session key") == 3
        codes = subprocess.run(["docker", "inspect", "--format", "{{.State.ExitCode}}", *ids],
                               capture_output=True, text=True, check=True).stdout.split()
        assert set(codes) == {"0"}, up.stdout[-3000:]
    finally:
        subprocess.run([*base, "down", "--volumes", "--remove-orphans"], env=env,
                       capture_output=True, timeout=300)
    folders = [p.name for p in tmp_path.iterdir()]
    if transport == "tcp":
        assert len(folders) == 1 and re.fullmatch(r"compose-\d{8}-\d{6}", folders[0]), folders
        assert f"session {folders[0]}" in up.stdout  # keygen says which
    else:
        assert folders == ["t"]
    out = tmp_path / folders[0]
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
    # The RTT: netem draws it from the configured model and releases each command when the
    # model says; the plant measures the round trip each command made.
    rtt = plant["/link/rtt"]
    assert len(rtt) > 500
    model = parse_delay(delay)
    shim = netem["/netem/delay"]
    down = shim["direction"] == "downlink"
    drawn = dict(zip(shim["frame_seq"][down], shim["drawn_s"][down], strict=True))
    ks = stats.kstest(list(drawn.values()), model.cdf).statistic
    assert ks < 0.08, f"KS {ks:.3f} of netem's draws against {delay}"
    # Per command: measured minus drawn. Never early (the shim releases a quarter tick ahead of
    # the plant's tick, plus clock reads); mostly on time. A command the controller computed
    # after its due time leaves at once: that excess grows with the host's load (containers get
    # no real-time priority), so the measured RTT alone is a loose match to the model (KS
    # 0.04-0.30 seen here); netem's draws and this decomposition are what compose must get right.
    pairs = zip(rtt["rtt_s"], rtt["command_seq"], strict=True)
    excess = np.array([r - drawn[c] for r, c in pairs if c in drawn])
    assert len(excess) > 0.9 * len(rtt)
    # A plant tick stalled between its clock read and its receive (no real-time priority in a
    # container) dates a command early by the stall (up to 24 ms seen under load): rare. A
    # shim that released on arrival would put most commands 10-40 ms early.
    assert np.mean(excess < -1e-3) < 0.01, "commands reached the plant before their RTT"
    assert np.median(excess) < 0.010  # one controller period
    # tracking: the pulse up to 0.15 m is followed. How closely (overshoot) depends on the host:
    # containers on a loaded host answer late, and a late command is a longer round trip than
    # the design's; bench/ measures it, a test only that the loop closed.
    x = plant["/plant/state"]["position_m"]
    assert x.max() > 0.14 and np.isfinite(x).all()
    # real time inside the container: what the plant was granted is in its recording. Where the
    # engine has a real-time budget (docker-engine starts it so on a cgroup-v1 RT kernel), the
    # compose file's cpu_rt_runtime and SYS_NICE give the tick SCHED_FIFO on a CPU of its own.
    realtime = read_metadata(out / "plant.mcap")["realtime"]
    if RT_BUDGET.exists():
        assert realtime["scheduler"] == "SCHED_FIFO 50", realtime
        assert realtime["affinity"] == "CPU 1", realtime
        assert realtime["latency_target"].startswith("0 us"), realtime


@pytest.mark.docker
@pytest.mark.slow
def test_compose_router_clients(tmp_path: Path) -> None:
    """`--profile router` with HIL_ZENOH_ROUTER: the plant, netem, the controller and the bus
    recorder are zenoh clients of `hil zenoh-router` and of nothing else, so every frame goes
    through the router (and through netem: the two prefixes meet nowhere else)."""
    compose = _compose()
    project = f"hiltest{uuid.uuid4().hex[:8]}"
    env = dict(os.environ, HIL_TRANSPORT="zenoh", HIL_DURATION="8", HIL_SEED="5",
               HIL_SESSION="r", HIL_RECORDINGS=str(tmp_path),
               HIL_ZENOH_ROUTER="tcp/router:7447")
    base = [*compose, "-p", project, "-f", str(ROOT / "docker-compose.yml"),
            "--profile", "router", "--profile", "recorder"]
    try:
        up = subprocess.run([*base, "up", "--build"], env=env, capture_output=True, text=True,
                            timeout=1200)
        assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
        ids = subprocess.run([*base, "ps", "-q"], env=env, capture_output=True, text=True,
                             check=True).stdout.split()
        assert len(ids) == 6  # keygen, plant, netem, controller, router, bus-recorder
        assert up.stdout.count("frames signed and verified with the session key") == 3
        codes = subprocess.run(["docker", "inspect", "--format", "{{.State.ExitCode}}", *ids],
                               capture_output=True, text=True, check=True).stdout.split()
        assert set(codes) == {"0"}, up.stdout[-3000:]
    finally:
        subprocess.run([*base, "down", "--volumes", "--remove-orphans"], env=env,
                       capture_output=True, timeout=300)
    out = tmp_path / "r"
    for node in ("plant", "netem", "controller"):  # each a client of the router only
        link = json.loads(read_metadata(out / f"{node}.mcap")["session"]["link"])
        assert link["zenoh_mode"] == "client", (node, link)
    plant_link = json.loads(read_metadata(out / "plant.mcap")["session"]["link"])
    assert plant_link["plant_connect"] == "tcp/router:7447" and not plant_link["plant_listen"]
    plant = read_tables(out / "plant.mcap")
    ctrl = read_tables(out / "controller.mcap")
    netem = read_tables(out / "netem.mcap")
    assert len(ctrl["/controller/command"]) > 300
    rtt = plant["/link/rtt"]
    assert len(rtt) > 200
    shim = netem["/netem/delay"]
    down = shim["direction"] == "downlink"
    # each round trip went through netem's draw, and never ahead of it: measured minus drawn,
    # plus netem's lead (it releases a command early by the release-to-plant latency it
    # measures, a few ms through a loaded router), is netem's release to the plant's tick.
    # How late it came on top depends on the host: netem, the controller and the bus recorder
    # (which decodes and records every frame of both directions) share one CPU, the router
    # gets what the plant's tick leaves of the other, none with real-time priority: a median
    # 17-76 ms and a p90 of 0.24 s late were seen on a loaded host (peers, above: < 10 ms).
    seq = shim["frame_seq"][down]
    drawn = dict(zip(seq, shim["drawn_s"][down], strict=True))
    lead = dict(zip(seq, (shim["anchor_ns"][down] - shim["scheduled_ns"][down]) * 1e-9
                    + shim["drawn_s"][down], strict=True))
    pairs = [(r - drawn[c], lead[c]) for r, c in zip(rtt["rtt_s"], rtt["command_seq"],
                                                     strict=True) if c in drawn]
    assert len(pairs) > 0.9 * len(rtt)
    excess, leads = np.array(pairs).T
    assert np.mean(excess + leads < -1e-3) < 0.02, "commands reached the plant before their RTT"
    x = plant["/plant/state"]["position_m"]
    assert x.max() > 0.14 and np.isfinite(x).all()
    # a client of the router sees both directions on both sides of netem (peers that do not
    # relay for each other hid the commands from it)
    bus = read_tables(out / "bus.mcap")
    assert set(bus["/bus/state"]["key"]) == {"hil/plant/state", "hil/controller/state"}
    assert set(bus["/bus/command"]["key"]) == {"hil/plant/command", "hil/controller/command"}

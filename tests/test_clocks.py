"""`hil replay` across clocks: each node stamps with its own wall clock (`clock.offset_s`
moves a node's), and the replay estimates every file's offset from the frames (NTP-style,
`hil.analysis.clocks`) and aligns them before it computes anything. The sessions are real:
plant, netem and controller as three OS processes over zenoh, the controller started with its
clock 5 s ahead, against the same session with no offset."""

from __future__ import annotations

import os
import secrets
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import Node

from hil.analysis import analyse, load_recordings
from hil.analysis.clocks import apply_offset, hop_estimate, ntp_estimate
from hil.analysis.sections import tracking_section
from hil.link import free_tcp_port
from hil.recording.read import read_tables

OFFSET_S = 5.0
# the round trip; --split 0.5 gives each way loc 5 ms + Gamma(2, 2.5 ms)
DELAY = "gamma:shape=4,scale=0.0025,loc=0.01"


def test_ntp_estimate_is_within_half_the_round_trip() -> None:
    rng = np.random.default_rng(1)
    n, offset = 2000, 3_217_000_000  # the other clock is 3.217 s ahead
    t1 = 1_800_000_000_000_000_000 + np.arange(n) * 10_000_000
    up = rng.gamma(2.0, 2e6, n).astype(np.int64) + 200_000  # unequal ways: 4.2 ms vs 0.3 ms
    down = rng.gamma(1.0, 1e5, n).astype(np.int64) + 200_000
    t2 = t1 + up + offset
    t3 = t2 + 50_000
    t4 = t3 - offset + down
    est = ntp_estimate(t1, t2, t3, t4)
    assert est is not None and est["pairs"] == 100 and est["of"] == n
    assert abs(est["offset_s"] - offset / 1e9) <= est["uncertainty_s"]
    assert est["uncertainty_s"] < 1.5e-3  # the least delayed pairs, not the average ones
    # a naive mean over all pairs is off by half the mean asymmetry (2 ms)
    naive = float(np.mean((t2 - t1) + (t3 - t4))) / 2e9
    assert abs(naive - offset / 1e9) > 1.5e-3
    hop = hop_estimate(up + offset, down - offset)
    assert hop is not None and abs(hop["offset_s"] - offset / 1e9) <= hop["uncertainty_s"]
    assert ntp_estimate(t1[:3], t2[:3], t3[:3], t4[:3]) is None


def _session(out: Path, offset_s: float, seconds: float = 7.0) -> Path:
    """Plant, netem and controller as `hil lab` starts them (zenoh), the controller's clock
    `offset_s` ahead; the controller runs the loop for `seconds`."""
    out.mkdir()
    p_plant, p_netem = free_tcp_port(), free_tcp_port()
    prefix = f"test/clock{p_plant}"
    env = dict(os.environ, HIL_KEY=secrets.token_hex(32))
    common = ["--transport", "zenoh", "--duration", "0", "--seed", "5", "--delay", DELAY]
    nodes = []
    try:
        plant = Node(["plant_node", *common, "--listen", f"tcp/127.0.0.1:{p_plant}",
                      "--prefix", f"{prefix}/plant", "--rt-priority", "0",
                      "--record", str(out / "plant.mcap")], env=env)
        nodes.append(plant.ready())
        netem = Node(["netem", *common, "--split", "0.5", "--rt-priority", "0",
                      "--listen", f"tcp/127.0.0.1:{p_netem}",
                      "--connect", f"tcp/127.0.0.1:{p_plant}",
                      "--plant-prefix", f"{prefix}/plant",
                      "--controller-prefix", f"{prefix}/controller",
                      "--record", str(out / "netem.mcap")], env=env)
        nodes.append(netem.ready())
        ctrl = Node(["controller_node", *common, "--connect", f"tcp/127.0.0.1:{p_netem}",
                     "--prefix", f"{prefix}/controller",
                     "--record", str(out / "controller.mcap")],
                    env=env | {"HIL_CLOCK_OFFSET_S": repr(offset_s)})
        nodes.append(ctrl)
        ctrl.until(lambda s: s.get("position_m") is not None)
        time.sleep(seconds)
        ctrl.signal(signal.SIGTERM)
        ctrl.final()
        netem.end()
        plant.end()
    finally:
        for n in nodes:
            n.stop()
    return out


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("clocks")
    paths = {"offset": _session(base / "offset", OFFSET_S), "none": _session(base / "none", 0.0)}
    return {name: {"path": p, "report": analyse(p).to_dict()} for name, p in paths.items()}


@pytest.mark.slow
def test_the_offset_is_recorded_and_recovered(sessions: dict[str, Any]) -> None:
    path, d = sessions["offset"]["path"], sessions["offset"]["report"]
    # the controller's file really is 5 s ahead: its stamps against the plant's echoes
    cmd = read_tables(path / "controller.mcap")["/controller/command"]
    ahead = (cmd["stamp_ns"] - cmd["echo_stamp_ns"]) / 1e9
    assert np.median(ahead) == pytest.approx(OFFSET_S, abs=0.1)
    c = d["clocks"]
    print("clocks:", {k: c[k] for k in ("offset_s", "uncertainty_s", "pairs")},
          c["nodes"]["controller"]["method"])
    assert c["reference"] == str(path / "plant.mcap")
    ctrl = c["nodes"]["controller"]
    assert ctrl["file"] == str(path / "controller.mcap") and ctrl["applied"]
    assert abs(c["offset_s"] - OFFSET_S) < 1e-3  # within 1 ms
    assert abs(c["offset_s"] - OFFSET_S) <= c["uncertainty_s"] < 1e-3
    assert c["pairs"] >= 5
    # each estimate holds the true offset within its own bound; the end-to-end one is bounded
    # by half the round trip of its pairs (netem's 10 ms at least)
    for name, est in ctrl["estimates"].items():
        assert abs(est["offset_s"] - OFFSET_S) <= est["uncertainty_s"], name
    assert ctrl["estimates"]["end_to_end"]["uncertainty_s"] > 4e-3
    # netem shares the plant's host and clock: indistinguishable from 0, not applied
    assert abs(c["nodes"]["netem"]["offset_s"]) <= c["nodes"]["netem"]["uncertainty_s"]
    assert not c["nodes"]["netem"]["applied"]
    # the session without an offset: nothing to apply
    c0 = sessions["none"]["report"]["clocks"]
    assert abs(c0["offset_s"]) <= c0["uncertainty_s"] < 1e-3
    assert not c0["nodes"]["controller"]["applied"]


@pytest.mark.slow
def test_one_way_delays_match_netems_draws(sessions: dict[str, Any]) -> None:
    for name in ("offset", "none"):
        d = sessions[name]["report"]
        unc = max(d["clocks"]["uncertainty_s"], 0.0)
        for direction in ("uplink", "downlink"):
            w = d["clocks"]["one_way"][direction]
            ex = w["excess_over_netem"]
            assert ex["n"] > 300, (name, direction)
            # A frame's one-way delay is netem's draw for it plus the hops and the wait for
            # the receiver (the plant's next tick, the controller's next period; on a loaded
            # host more): never less than the draw (beyond the offset's uncertainty), and the
            # least delayed frames meet it. A wrong alignment moves all of them by its error.
            assert ex["min_s"] >= -unc, (name, direction, ex)
            assert ex["min_s"] < 0.05, (name, direction, ex)
            assert w["min_s"] > 0.004, (name, direction, w)  # netem's 5 ms minimum each way


@pytest.mark.slow
def test_tracking_and_rtt_equal_the_session_without_offset(sessions: dict[str, Any]) -> None:
    a, b = sessions["offset"]["report"], sessions["none"]["report"]
    path = sessions["offset"]["path"]
    # RTT: the plant's clock alone, so exactly what the plant's file says by itself
    assert a["rtt"] == analyse(path / "plant.mcap").to_dict()["rtt"]
    print("rtt:", {k: (a["rtt"][k], b["rtt"][k]) for k in ("n", "min_s", "p50_s", "p99_s")})
    # ... and the other session's: the floor is netem's (10 ms) plus the hops, whatever the
    # load; the body of the distribution is the host's load as much as netem's (run to run)
    assert a["rtt"]["min_s"] == pytest.approx(b["rtt"]["min_s"], abs=2e-3)
    assert a["rtt"]["p50_s"] == pytest.approx(b["rtt"]["p50_s"], rel=0.5)
    # tracking on the plant's clock: the same steps at the same times, the same response
    ta, tb = a["tracking"], b["tracking"]
    print("tracking:", {k: (ta[k], tb[k]) for k in ("steps", "overshoot", "rise_time_s",
                                                    "settling_time_5_s", "iae")})
    assert ta["steps"] == tb["steps"] == 2
    assert ta["rise_time_s"] == pytest.approx(tb["rise_time_s"], rel=0.25)
    assert ta["overshoot"] == pytest.approx(tb["overshoot"], abs=0.05)
    assert ta["iae"] == pytest.approx(tb["iae"], rel=0.25)
    # exactly: the same files aligned by the true offset give the same tracking, to within
    # what the estimate's error (< 1 ms) moves
    s = load_recordings(path)
    apply_offset(s, "controller", OFFSET_S)
    exact = tracking_section(s, [])
    assert exact is not None
    for key in ("rise_time_s", "settling_time_5_s"):
        assert (ta[key] is None) == (exact[key] is None), key
        if exact[key] is not None:
            assert ta[key] == pytest.approx(exact[key], abs=2e-3), key
    assert ta["iae"] == pytest.approx(exact["iae"], rel=0.01)
    assert ta["overshoot"] == pytest.approx(exact["overshoot"], abs=1e-3)
    # without the alignment the reference is 5 s off the positions
    raw = analyse(path, align_clocks=False).to_dict()
    assert not raw["clocks"]["nodes"]["controller"]["applied"]
    assert (raw["time_origin"]["t0_ns"] - a["time_origin"]["t0_ns"]) / 1e9 == pytest.approx(
        OFFSET_S, abs=1e-3)


def test_a_shifted_controller_file_is_found_and_moved_back(tmp_path: Path) -> None:
    """A `hil sim --record` file (one clock) with the controller's stamps moved 3 s ahead, as
    a controller host 3 s off would have written them: the estimate finds 3 s, and aligned,
    every figure is the unshifted file's."""
    from hil.analysis.clocks import clocks_section
    from hil.analysis.sections import netem_section, rtt_section
    from hil.commands.main import main

    path = tmp_path / "sim.mcap"
    assert main(["sim", "--seed", "2", "--duration", "4", "--record", str(path)]) == 0
    plain = analyse(path).to_dict()
    assert not plain["clocks"]["nodes"]["controller"]["applied"]  # one clock: left alone
    s = load_recordings(path)
    apply_offset(s, "controller", -3.0)  # its stamps 3 s later: a clock 3 s ahead
    warnings: list[str] = []
    c = clocks_section(s, warnings)
    ctrl = c["nodes"]["controller"]
    assert ctrl["applied"] and ctrl["method"] == "via_netem"
    assert abs(ctrl["offset_s"] - 3.0) <= ctrl["uncertainty_s"] + 1e-9  # (the sim: on it)
    assert ctrl["uncertainty_s"] < 1e-4
    # the end-to-end estimate is bounded by half the round trip (the sim's rtt split puts it
    # all on the commands), and holds the truth within that
    e2e = ctrl["estimates"]["end_to_end"]
    assert abs(e2e["offset_s"] - 3.0) <= e2e["uncertainty_s"]
    aligned = tracking_section(s, [])
    assert aligned is not None
    for key, value in plain["tracking"].items():
        if isinstance(value, float):  # the estimate is 9 µs off the truth: within a tick
            assert aligned[key] == pytest.approx(value, abs=1e-3), key
        elif key == "samples":  # one at the window's edge
            assert abs(aligned[key] - value) <= 1
        elif key != "per_step":
            assert aligned[key] == value, key
    assert rtt_section(s, [], 0.0)[0] == plain["rtt"]
    assert netem_section(s, []) == plain["netem"]

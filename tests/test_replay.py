"""`hil replay`: analysis of real MCAP files written by `hil sim --record` and by the Recorder,
read back with the official reader."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.analysis import HeldProfile, analyse, load_recordings, resimulate
from hil.commands.main import main
from hil.core.clock import FakeClock
from hil.recording.recorder import Recorder
from hil.sim.metrics import METRIC_NAMES

T0 = 1_800_000_000_000_000_000  # wall-clock ns of the synthetic sessions
TICK_NS = 500_000
PERIOD_NS = 10_000_000
SHAPE, SCALE, LOC = 2.0, 0.008, 0.012  # the synthetic RTT model


def _run(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    return code, out.getvalue()


def _get(d: dict[str, Any], dotted: str) -> Any:
    for key in dotted.split("."):
        assert isinstance(d, dict) and key in d, f"{dotted}: no {key!r} in {d!r}"
        d = d[key]
    return d


@pytest.fixture(scope="module")
def sim_gamma(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """`hil sim --record` over the paper's gamma RTT, and what `hil sim --json` printed: 7 s,
    so that the pulse's fall (at 3.5 s) is followed by as long a segment as its rise."""
    path = tmp_path_factory.mktemp("sim") / "gamma.mcap"
    code, out = _run(["sim", "--seed", "3", "--duration", "7", "--record", str(path),
                      "--json"])
    assert code == 0
    return path, json.loads(out)


@pytest.fixture(scope="module")
def sim_const(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    path = tmp_path_factory.mktemp("sim") / "const.mcap"
    code, out = _run(["sim", "--delay", "const:0.03", "--duration", "2", "--record", str(path),
                      "--json"])
    assert code == 0
    return path, json.loads(out)


def _recorder(path: Path, node: str) -> tuple[Recorder, FakeClock]:
    clock = FakeClock(0, wall_offset_ns=T0)
    return Recorder(path, node=node, clock=clock, queue_size=200_000), clock


@pytest.fixture(scope="module")
def node_session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A plant file and a controller file, written by the Recorder as the nodes do: 4 s at
    2 kHz with tick timing, RTTs from a known shifted gamma, watchdog and rejection events."""
    rng = np.random.default_rng(7)
    directory = tmp_path_factory.mktemp("nodes")
    n_ticks, ratio = 8000, PERIOD_NS // TICK_NS
    reference = np.where((np.arange(n_ticks // ratio) >= 50) & (np.arange(n_ticks // ratio)
                                                               < 200), 0.15, 0.05)
    # A first-order response to the reference, 0.2 s time constant.
    position = np.empty(n_ticks)
    x = 0.05
    for i in range(n_ticks):
        position[i] = x
        x += (reference[i // ratio] - x) * (TICK_NS * 1e-9 / 0.2)
    lateness = rng.gamma(2.0, 20e3, n_ticks).astype(np.int64)
    lateness[::1000] = 600_000  # 8 overruns
    rtt = LOC + rng.gamma(SHAPE, SCALE, 3000)
    truth: dict[str, Any] = {"lateness_p99_us": float(np.percentile(lateness / 1e3, 99)),
                             "overruns": 8, "ticks": n_ticks, "rtt_mean": float(rtt.mean())}

    plant, clock = _recorder(directory / "plant.mcap", "plant")
    with plant:
        plant.add_metadata("session", {"plant": {"tick_s": 5e-4}, "session": {"seed": 0}})
        overruns = 0
        for i in range(n_ticks):
            stamp = T0 + i * TICK_NS
            clock.sleep_until_ns(i * TICK_NS)
            plant.write("/plant/state", {
                "seq": i + 1, "stamp_ns": stamp, "position_m": float(position[i]),
                "velocity_m_s": 0.0, "load_pressure_pa": 0.0, "spool": 0.0,
                "valve_applied": 0.1, "status": 0, "applied_seq": i // ratio},
                publish_time_ns=stamp, sequence=i + 1)
            overruns += bool(lateness[i] > TICK_NS)
            plant.write("/plant/timing", {
                "seq": i + 1, "stamp_ns": stamp, "lateness_ns": int(lateness[i]),
                "compute_ns": 30_000, "overrun": bool(lateness[i] > TICK_NS),
                "overruns_total": overruns}, publish_time_ns=stamp, sequence=i + 1)
        for k, value in enumerate(rtt):
            stamp = T0 + k * 1_000_000
            plant.write("/link/rtt", {"seq": k + 1, "stamp_ns": stamp, "rtt_s": float(value),
                                      "command_seq": k + 1}, publish_time_ns=stamp,
                        sequence=k + 1)
        events = [("watchdog_trip", "no command for 0.1 s", 1),
                  ("watchdog_clear", "commands resumed", 1),
                  ("frame_rejected", "bad_crc", 1), ("frame_rejected", "bad_crc", 2),
                  ("frame_rejected", "bad_crc", 4), ("watchdog_trip", "no command", 2),
                  ("stats", json.dumps({"ticks": n_ticks, "rejected": {"bad_crc": 5,
                                                                       "stale": 1}}), 0)]
        for k, (kind, detail, count) in enumerate(events):
            stamp = T0 + (k + 1) * 400_000_000
            plant.write("/events", {"seq": k + 1, "stamp_ns": stamp, "source": "plant",
                                    "kind": kind, "detail": detail, "count": count},
                        publish_time_ns=stamp, sequence=k + 1)

    controller, clock = _recorder(directory / "controller.mcap", "controller")
    with controller:
        controller.add_metadata("design", {"kp": 12.0, "ki": 30.0, "kd": 0.15, "omega0": 43.0,
                                           "b": 0.0, "tau_sp": 0.5})
        for c, r in enumerate(reference):
            stamp = T0 + c * PERIOD_NS
            clock.sleep_until_ns(c * PERIOD_NS)
            controller.write("/controller/reference", {
                "seq": c + 1, "stamp_ns": stamp, "reference_m": float(r),
                "filtered_reference_m": float(r)}, publish_time_ns=stamp, sequence=c + 1)
            controller.write("/controller/command", {
                "seq": c + 1, "stamp_ns": stamp, "echo_seq": c * ratio, "echo_stamp_ns": stamp,
                "u": 0.1, "v": 0.1, "p_term": 0.0, "i_term": 0.0, "d_term": 0.0,
                "reference_m": float(r), "measured_m": float(position[c * ratio]),
                "saturated": False}, publish_time_ns=stamp, sequence=c + 1)
        for k, count in enumerate((1, 2)):
            stamp = T0 + (k + 1) * 1_000_000_000
            controller.write("/events", {"seq": k + 1, "stamp_ns": stamp,
                                         "source": "controller", "kind": "frame_rejected",
                                         "detail": "bad_mac", "count": count},
                             publish_time_ns=stamp, sequence=k + 1)
    return directory, truth


# ---- sim recordings ---------------------------------------------------------------------------

def test_tracking_equals_what_hil_sim_printed(sim_gamma: tuple[Path, dict[str, Any]]) -> None:
    path, printed = sim_gamma
    report = analyse(path).to_dict()
    for key in METRIC_NAMES:
        assert report["tracking"][key] == pytest.approx(printed[key], rel=1e-9, abs=1e-12), key
    assert report["tracking"]["unstable"] == printed["unstable"]
    assert report["rtt"]["n"] == printed["rtt"]["n"]
    assert report["rtt"]["mean_s"] == pytest.approx(printed["rtt"]["mean_s"], rel=1e-12)
    assert report["rtt"]["p99_s"] == pytest.approx(printed["rtt"]["p99_s"], rel=1e-12)
    # Per pulse: the square pulse's rise at 0.5 s and fall at 3.5 s; the worst of them is
    # the overall value.
    steps = report["tracking"]["per_step"]
    assert [s["start_s"] for s in steps] == pytest.approx([0.0, 3.0])  # from the first step
    assert report["time_origin"]["basis"] == "first reference step"
    assert [s["before_m"] for s in steps] == pytest.approx([0.05, 0.15])
    assert [s["after_m"] for s in steps] == pytest.approx([0.15, 0.05])
    assert max(s["settling_time_5_s"] for s in steps) == pytest.approx(
        printed["settling_time_5_s"])


def test_json_has_the_required_keys(sim_gamma: tuple[Path, dict[str, Any]]) -> None:
    code, out = _run(["replay", str(sim_gamma[0]), "--json"])
    assert code == 0
    d = json.loads(out)
    for key in ("tracking.overshoot", "tracking.settling_time_5_s", "tracking.iae", "rtt.n",
                "rtt.mean_s", "rtt.p50_s", "rtt.p99_s", "rtt.fit.shape", "rtt.fit.scale",
                "rtt.fit.loc", "rtt.fit.ks_statistic", "netem.n"):
        value = _get(d, key)
        assert isinstance(value, int | float) and np.isfinite(value), key
    assert 0 <= d["rtt"]["fit"]["ks_statistic"] < 0.1
    assert d["rtt"]["p50_s"] <= d["rtt"]["p99_s"]
    # every sample goes up, every command down
    assert d["netem"]["n"] == d["topics"]["/plant/state"] + d["topics"]["/controller/command"]
    assert d["netem"]["uplink"]["n"] == d["topics"]["/plant/state"]
    # a simulation has no tick timing and no events: left out, and said why
    assert d["timing"] is None and d["watchdog"] is None and d["rejected_frames"] is None
    assert any("/plant/timing" in w for w in d["warnings"])
    assert any("/events" in w for w in d["warnings"])


def test_const_rtt_recording(sim_const: tuple[Path, dict[str, Any]]) -> None:
    d = analyse(sim_const[0]).to_dict()
    assert d["rtt"]["mean_s"] == pytest.approx(0.03, abs=1e-9)
    assert d["rtt"]["p99_s"] == pytest.approx(0.03, abs=1e-9)
    # one-way delays: netem's split, the whole round trip on the command
    assert d["netem"]["uplink"]["mean_s"] == pytest.approx(0.0, abs=1e-12)
    assert d["netem"]["downlink"]["p99_s"] == pytest.approx(0.03)
    # a constant has no spread to fit a gamma to: no fit, a warning, no crash
    assert d["rtt"]["fit"] is None
    assert any("gamma" in w for w in d["warnings"])


def test_resimulation_reproduces_a_sim_recording(sim_gamma: tuple[Path, dict[str, Any]]) -> None:
    r = analyse(sim_gamma[0], resim=True).resimulation
    assert r is not None
    assert r["ticks"] == 14000
    assert r["position_error_max_m"] < 1e-6
    assert r["command_error_max"] < 1e-9


def test_resimulation_uses_the_recorded_delays(sim_gamma: tuple[Path, dict[str, Any]]) -> None:
    # The same session with every injected delay doubled cannot reproduce the recording.
    s = load_recordings(sim_gamma[0])
    net = s.tables["/netem/delay"]
    net.columns["delay_s"] = net.columns["delay_s"] * 2.0
    r = resimulate(s)
    assert r["position_error_max_m"] > 1e-4


def test_resimulation_starts_with_the_controller(
        sim_gamma: tuple[Path, dict[str, Any]]) -> None:
    # The same session with the plant started 0.5 s before the controller: 1000 idle samples
    # first, every later sample (and its uplink frame) numbered 1000 higher.
    from hil.recording.read import TopicTable

    s = load_recordings(sim_gamma[0])
    st, pad = s.tables["/plant/state"], 1000
    cols = {}
    for name, col in st.columns.items():
        first = col[:1].repeat(pad)
        cols[name] = np.concatenate([first, col])
    cols["seq"] = np.arange(1, len(st) + pad + 1)
    cols["position_m"][:pad] = st.columns["position_m"][0]
    stamps = np.concatenate([st.publish_time_ns[0] - np.arange(pad, 0, -1) * TICK_NS,
                             st.publish_time_ns])
    s.tables["/plant/state"] = TopicTable("/plant/state", stamps, stamps, cols["seq"], cols)
    net = s.tables["/netem/delay"]
    up = net.columns["direction"] == "uplink"
    net.columns["frame_seq"] = np.where(up, net.columns["frame_seq"] + pad,
                                        net.columns["frame_seq"])
    r = resimulate(s)
    # from the controller's first period: 0.5 s before the first step, 1000 plant samples in
    assert r["start_s"] == pytest.approx(-0.5)
    assert r["ticks"] == 14000
    assert r["position_error_max_m"] < 1e-6


def test_refit_design_prints_both_designs(sim_gamma: tuple[Path, dict[str, Any]]) -> None:
    code, out = _run(["replay", str(sim_gamma[0]), "--refit-design", "--json"])
    assert code == 0
    d = json.loads(out)
    refit, design = d["refit"], d["design"]
    assert refit["session"]["kp"] == pytest.approx(design["kp"])
    assert refit["session"]["ki"] == pytest.approx(design["ki"])
    fit = d["rtt"]["fit"]
    assert refit["tau_nom_s"] == pytest.approx(fit["loc"] + fit["shape"] * fit["scale"])
    assert refit["tau_max_s"] > refit["tau_nom_s"]
    for side in ("session", "redesigned"):
        assert refit[side]["ki"] > 0
        assert refit[side]["margins"]["delay_margin_s"] > refit["tau_nom_s"]
        assert refit[side]["ms"] == pytest.approx(1.1, abs=0.05)
    # The table prints the two side by side.
    from hil.commands.replay import _print_report

    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        _print_report(d)
    printed = text.getvalue()
    assert "session" in printed and "redesigned" in printed
    assert f"{design['kp']:.4g}" in printed and f"{refit['redesigned']['kp']:.4g}" in printed


# ---- recordings written by the Recorder -------------------------------------------------------

def test_node_files_merged_from_a_directory(node_session: tuple[Path, dict[str, Any]]) -> None:
    directory, truth = node_session
    code, out = _run(["replay", str(directory), "--json"])
    assert code == 0
    d = json.loads(out)
    assert len(d["files"]) == 2
    assert d["timing"]["ticks"] == truth["ticks"]
    assert d["timing"]["lateness_p99_us"] == pytest.approx(truth["lateness_p99_us"])
    assert d["timing"]["overruns"] == truth["overruns"]
    assert d["timing"]["missing_ticks"] == 0
    assert d["watchdog"]["trips"] == 2 and d["watchdog"]["clears"] == 1
    # plant: its final stats (bad_crc 5, stale 1), not the logged running counts (4);
    # controller: no stats event, so the largest running count (2)
    rf = d["rejected_frames"]
    assert rf["by_source"] == {"plant": {"bad_crc": 5, "stale": 1},
                               "controller": {"bad_mac": 2}}
    assert rf["total"] == 8
    assert d["recorder"]["dropped"] == 0 and set(d["recorder"]["nodes"]) == {"plant",
                                                                              "controller"}
    # the reference (controller file) is held onto the plant's stamps (plant file)
    tr = d["tracking"]
    assert tr["source"] == "/plant/state" and tr["steps"] == 2
    assert [s["start_s"] for s in tr["per_step"]] == pytest.approx([0.0, 1.5])
    assert d["time_origin"]["t0_ns"] == T0 + 50 * PERIOD_NS  # the first reference step
    assert tr["overshoot"] == 0.0
    # first order, 0.2 s: 5 % band after 3 time constants, 10-90 % rise 2.2 time constants
    assert tr["settling_time_5_s"] == pytest.approx(0.6, abs=0.002)
    assert tr["rise_time_s"] == pytest.approx(0.2 * np.log(9), abs=0.002)
    assert d["netem"] is None and any("/netem/delay" in w for w in d["warnings"])


def test_reader_processes_give_the_same_report(node_session: tuple[Path, dict[str, Any]],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import hil.analysis.load

    one = analyse(node_session[0], workers=1).to_dict()
    monkeypatch.setattr(hil.analysis.load, "PARALLEL_MIN_MESSAGES", 0)  # split even small files
    tasks, _ = hil.analysis.load._read_tasks(sorted(node_session[0].glob("*.mcap")), 2)
    assert len(tasks) == 4  # each file's topics in two groups
    assert analyse(node_session[0], workers=2).to_dict() == one


def test_gamma_fit_recovers_the_generating_model(
        node_session: tuple[Path, dict[str, Any]]) -> None:
    d = analyse(node_session[0] / "plant.mcap").to_dict()
    fit = d["rtt"]["fit"]
    assert d["rtt"]["n"] == 3000
    assert d["rtt"]["mean_s"] == pytest.approx(node_session[1]["rtt_mean"])
    assert fit["shape"] == pytest.approx(SHAPE, rel=0.1)
    assert fit["scale"] == pytest.approx(SCALE, rel=0.1)
    assert fit["loc"] == pytest.approx(LOC, abs=1e-3)
    assert fit["ks_statistic"] < 0.03 and fit["ks_pvalue"] > 0.01
    # only the plant file: no reference, so no tracking, and the warning says so
    assert d["tracking"] is None and any("reference" in w for w in d["warnings"])


def test_csv_and_plots_are_written(node_session: tuple[Path, dict[str, Any]],
                                   tmp_path: Path) -> None:
    directory = node_session[0]
    code, out = _run(["replay", str(directory / "plant.mcap"), str(directory /
                      "controller.mcap"), "--csv", str(tmp_path / "csv"), "--plot",
                      str(tmp_path / "png")])
    assert code == 0
    with open(tmp_path / "csv" / "plant_timing.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0][:8] == ["t_s", "log_time_ns", "publish_time_ns", "seq", "stamp_ns",
                           "lateness_ns", "compute_ns", "overrun"]
    assert len(rows) == 1 + node_session[1]["ticks"]
    # t = 0 at the first reference step (period 50 of the controller), as in every table
    assert float(rows[1][0]) == pytest.approx(-0.5) and int(rows[1][2]) == T0
    assert int(rows[1][3]) == 1
    origin = json.loads((tmp_path / "csv" / "time_origin.json").read_text())
    assert origin["t0_ns"] == T0 + 50 * PERIOD_NS and origin["basis"] == "first reference step"
    names = {p.name for p in (tmp_path / "csv").iterdir()}
    assert {"plant_state.csv", "controller_command.csv", "controller_reference.csv",
            "link_rtt.csv", "events.csv", "recorder_stats.csv"} <= names
    for png in ("rtt_histogram.png", "response.png", "lateness.png"):
        data = (tmp_path / "png" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, png
        assert f"wrote {tmp_path / 'png' / png}" in out


def test_replay_csv_feeds_the_design(node_session: tuple[Path, dict[str, Any]],
                                     tmp_path: Path) -> None:
    """`hil replay SESSION --csv DIR && hil design --rtt-samples DIR`, as the README shows: the
    design fits the same RTTs whether it reads the export, the folder or the recording."""
    directory = node_session[0]
    assert _run(["replay", str(directory), "--csv", str(tmp_path / "csv")])[0] == 0
    fits = []
    for source in (tmp_path / "csv", tmp_path / "csv" / "link_rtt.csv", directory,
                   directory / "plant.mcap"):
        code, out = _run(["design", "--rtt-samples", str(source), "--json"])
        assert code == 0, source
        d = json.loads(out)["delay"]
        assert d["n"] == 3000 and d["quantum"] == 0.0  # exact: the plant's clock
        fits.append((d["shape"], d["scale"], d["loc"]))
    assert all(f == pytest.approx(fits[0], rel=1e-9) for f in fits)
    assert fits[0] == pytest.approx((SHAPE, SCALE, LOC), rel=0.1)


def test_refit_design_gives_the_command_that_reproduces_it(
        node_session: tuple[Path, dict[str, Any]]) -> None:
    code, out = _run(["replay", str(node_session[0]), "--refit-design", "--json"])
    assert code == 0
    refit = json.loads(out)["refit"]
    words = refit["command"].split()
    assert words[:2] == ["hil", "design"] and words[-2:] == ["--out", "redesigned.toml"]
    code, out = _run(words[1:-2] + ["--json"])
    assert code == 0
    again = json.loads(out)
    assert again["pid"]["ki"] == pytest.approx(refit["redesigned"]["ki"], rel=1e-9)
    assert again["delay"]["tau_max"] == pytest.approx(refit["tau_max_s"], rel=1e-9)


def test_partial_file_gives_partial_results(tmp_path: Path) -> None:
    # Only the controller's commands: tracking from what the controller saw, nothing else.
    rec, clock = _recorder(tmp_path / "cmd.mcap", "controller")
    with rec:
        for c in range(300):
            stamp = T0 + c * PERIOD_NS
            clock.sleep_until_ns(c * PERIOD_NS)
            r = 0.15 if c >= 100 else 0.05
            rec.write("/controller/command", {
                "seq": c + 1, "stamp_ns": stamp, "echo_seq": c, "echo_stamp_ns": stamp,
                "u": 0.0, "v": 0.0, "p_term": 0.0, "i_term": 0.0, "d_term": 0.0,
                "reference_m": r, "measured_m": r, "saturated": False},
                publish_time_ns=stamp, sequence=c + 1)
    code, out = _run(["replay", str(tmp_path / "cmd.mcap"), "--json", "--resimulate",
                      "--refit-design"])
    assert code == 0
    d = json.loads(out)
    assert d["tracking"]["source"] == "/controller/command"
    assert d["tracking"]["overshoot"] == 0.0 and d["tracking"]["iae"] == pytest.approx(0.0)
    for key in ("rtt", "netem", "timing", "watchdog", "rejected_frames", "refit",
                "resimulation"):
        assert d[key] is None, key
    text = " ".join(d["warnings"])
    for needle in ("/plant/state", "/controller/reference", "/link/rtt", "/netem/delay",
                   "/plant/timing", "/events", "cannot resimulate", "design"):
        assert needle in text, needle
    # and the text report prints the same without crashing
    code, out = _run(["replay", str(tmp_path / "cmd.mcap")])
    assert code == 0 and "warning" in out


def test_unfinished_file_says_run_hil_recover(sim_const: tuple[Path, dict[str, Any]],
                                              tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    data = sim_const[0].read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])  # a writer killed mid-session: no footer
    assert main(["replay", str(cut), "--json"]) == 2
    err = capsys.readouterr().err
    assert "hil recover" in err and str(cut) in err
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err


def test_recorder_drops_are_reported(tmp_path: Path) -> None:
    # A queue of 8 and no pause: most of the burst is dropped, counted and recorded.
    rec = Recorder(tmp_path / "drops.mcap", node="plant", queue_size=8)
    with rec:
        for k in range(2000):
            rec.write("/link/rtt", {"seq": k + 1, "stamp_ns": T0 + k, "rtt_s": 0.03,
                                    "command_seq": k + 1}, publish_time_ns=T0 + k, sequence=k)
    dropped = rec.stats.total_dropped
    assert dropped > 0
    d = analyse(tmp_path / "drops.mcap").to_dict()
    assert d["recorder"]["dropped"] == dropped
    assert d["recorder"]["drop_events"] == dropped
    assert d["rtt"]["n"] == 2000 - dropped
    assert any("dropped" in w for w in d["warnings"])


def test_recovered_file_gives_partial_results_and_says_so(
        sim_const: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    from hil.recording import recover

    data = sim_const[0].read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) // 2])
    recover(cut, tmp_path / "fixed.mcap")
    d = analyse(tmp_path / "fixed.mcap").to_dict()
    assert any("hil recover" in w for w in d["warnings"])
    # what was flushed is analysed: a prefix of the session
    assert 0 < d["topics"]["/plant/state"] < 4000
    assert d["rtt"]["mean_s"] == pytest.approx(0.03, abs=1e-9)
    assert d["tracking"]["samples"] > 0


def test_files_open_with_the_official_reader(node_session: tuple[Path, dict[str, Any]]) -> None:
    # The replayed counts are the official reader's.
    directory = node_session[0]
    counts: dict[str, int] = {}
    for path in sorted(directory.glob("*.mcap")):
        with open(path, "rb") as f:
            for _schema, channel, _message in make_reader(f).iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert analyse(directory).topics == counts


def test_held_profile_is_a_zero_order_hold() -> None:
    p = HeldProfile(np.array([0.0, 1.0, 2.0]), np.array([0.1, 0.2, 0.3]))
    assert p(np.array([-1.0, 0.0, 0.5, 1.0, 1.999, 2.0, 5.0])).tolist() == [
        0.1, 0.1, 0.1, 0.2, 0.2, 0.3, 0.3]
    assert p.bounds() == (0.1, 0.3)

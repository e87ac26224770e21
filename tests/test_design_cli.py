"""`hil design`: JSON keys, the controller TOML, figures, config files and clean errors."""

from __future__ import annotations

import contextlib
import io
import json
import tomllib
from importlib import resources

import numpy as np
import pytest

from hil.cli import main

ISSUE_KEYS = """plant.b0 plant.a1 plant.a0 plant.dev_k plant.dev_wn plant.dev_zeta delay.shape
delay.scale delay.loc delay.tau_nom delay.tau_max pid.kp pid.ki pid.kd pid.ms pid.tangency_rad_s
margins.gain margins.phase_deg margins.crossover_rad_s margins.delay_margin_s
margins.delay_margin_worst_gain_s robust.peak_wu_t robust.holds filter.omega0
filter.ms_with_filter setpoint.b setpoint.tau_sp setpoint.overshoot""".split()


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("design")
    code, out, err = _run(["design", "--json", "--out", str(d / "ctl.toml"), "--plots",
                           str(d / "fig")])
    assert code == 0, err
    return json.loads(out), d


def test_json_has_every_key_of_the_issue(default_run):
    data, _ = default_run
    for dotted in ISSUE_KEYS:
        node = data
        for part in dotted.split("."):
            assert part in node, dotted
            node = node[part]
        assert node is not None, dotted
    assert 0 < data["plant"]["dev_k"] < 1          # fractions, not percent
    # The paper's gains, from the linearised default parameters (test_design_pid: from the
    # paper's rounded transfer function).
    assert data["pid"]["kp"] == pytest.approx(12.7534, rel=1e-3)
    assert data["pid"]["ki"] == pytest.approx(31.1783, rel=1e-3)
    assert data["pid"]["kd"] == pytest.approx(0.1472, rel=1e-3)
    assert data["plant"]["b0"] == pytest.approx(8.255e5, rel=1e-3)
    assert len(data["pid"]["tangency_rad_s"]) == 3
    assert 0 <= data["setpoint"]["overshoot"] <= 0.005
    assert data["robust"]["paper_claim"]["tau_max"] == 0.11


def test_controller_configuration_has_the_agreed_shape(default_run):
    data, d = default_run
    cfg = tomllib.loads((d / "ctl.toml").read_text())
    assert set(cfg) == {"pid", "setpoint", "filter", "deadzone", "design"}
    assert cfg["pid"] == pytest.approx({k: data["pid"][k] for k in ("kp", "ki", "kd")})
    assert cfg["setpoint"] == pytest.approx({"b": data["setpoint"]["b"],
                                             "tau_sp": data["setpoint"]["tau_sp"]})
    assert cfg["filter"]["n"] == 5
    assert cfg["filter"]["omega0"] == pytest.approx(data["filter"]["omega0"])
    assert cfg["deadzone"]["overlap"] == 0.36
    for key in ("ms", "tau_nom", "tau_max", "b0", "a1", "a0", "version"):
        assert key in cfg["design"]


def test_figures_are_written(default_run):
    _, d = default_run
    for name in ("nyquist.png", "robust.png", "rtt.png", "step.png"):
        png = (d / "fig" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10000, name


def test_transfer_function_plant_pi_summary():
    code, out, err = _run(["design", "--num", "8.255e5", "--den", "1", "948", "2.219e6", "0",
                           "--delay", "0.03", "--pi"])
    assert code == 0, err
    assert "kp, ki, kd" in out and "touches the circle" in out


def test_session_config_with_samples(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(resources.files("hil.data").joinpath("hydraulic_default.toml").read_text())
    rtt = np.round((0.01 + np.random.default_rng(2).gamma(2.0, 0.01, 3000)) / 0.01) * 0.01
    (tmp_path / "rtt.csv").write_text("rtt_s\n" + "\n".join(f"{v:.2f}" for v in rtt))
    cfg = tmp_path / "session.toml"
    cfg.write_text('[plant]\nparams = "rig.toml"\ntick_s = 0.0005\n\n'
                   '[design]\nms = 1.2\npi = true\nrtt_samples = "rtt.csv"\n'
                   'uncertainty_delay = "total"\n\n[netem]\nseed = 1\n')
    code, out, err = _run(["design", "--config", str(cfg), "--json"])
    assert code == 0, err
    data = json.loads(out)
    assert data["pid"]["ms_target"] == 1.2 and data["pid"]["kd"] == 0.0
    assert data["delay"]["n_samples"] == 3000
    assert data["delay"]["shape"] == pytest.approx(2.0, rel=0.15)
    assert data["robust"]["uncertainty_delay"] == "total"
    # A flag overrides the file.
    code, out, _ = _run(["design", "--config", str(cfg), "--json", "--ms", "1.3"])
    assert code == 0 and json.loads(out)["pid"]["ms_target"] == 1.3


@pytest.mark.parametrize("argv, needle", [
    (["--ms", "1.0"], "ms must be"),
    (["--num", "1"], "--num and --den"),
    (["--params", "/nonexistent/rig.toml"], "cannot read"),
    (["--rtt-samples", "/nonexistent/rtt.csv"], "cannot read"),
    (["--tau-max-quantile", "1.5"], "tau_max_quantile"),
    (["--num", "1", "2", "--den", "1", "1"], "strictly proper"),
    (["--gain-range", "1.2", "2.0"], "gain_range"),
])
def test_bad_input_is_a_clean_error(argv, needle):
    code, out, err = _run(["design", *argv])
    assert code == 2
    assert needle in err and "Traceback" not in err


def test_unknown_design_key_in_config(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("[design]\nmss = 1.1\n")
    code, _, err = _run(["design", "--config", str(cfg)])
    assert code == 2 and "design.mss" in err


def test_params_file_pi_and_overlap_reach_the_controller_file(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(resources.files("hil.data").joinpath("hydraulic_default.toml").read_text())
    out = tmp_path / "ctl.toml"
    code, _, err = _run(["design", "--params", str(rig), "--pi", "--overlap", "0.3", "--out",
                         str(out)])
    assert code == 0, err
    cfg = tomllib.loads(out.read_text())
    assert cfg["pid"]["kd"] == 0.0 and cfg["pid"]["ki"] > 0
    assert cfg["deadzone"]["overlap"] == 0.3

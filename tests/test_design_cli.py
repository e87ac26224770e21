"""`hil design`: JSON keys, the controller TOML, figures, config files and clean errors."""

from __future__ import annotations

import contextlib
import io
import json
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

from hil.commands.main import main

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
    assert data["delay"]["n"] == 3000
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


# -- the derivative filter --------------------------------------------------------------------
def test_papers_case_is_unchanged_by_the_filter_option(default_run):
    # Relative degree 3: the ideal derivative, as the paper; nothing filtered, nothing compared,
    # and the controller file has no derivative_tf (the law's default, 0).
    data, d = default_run
    assert data["pid"]["kp"] == pytest.approx(12.7524, rel=1e-5)
    assert data["pid"]["ki"] == pytest.approx(31.1795, rel=1e-5)
    assert data["pid"]["kd"] == pytest.approx(0.147198, rel=1e-5)
    assert data["pid"]["tf"] == 0.0
    assert data["derivative"]["filtered"] is False and "pi" not in data["derivative"]
    assert "derivative_tf" not in tomllib.loads((d / "ctl.toml").read_text())["pid"]


@pytest.mark.slow
def test_first_order_plus_dead_time_gets_a_filtered_pid(tmp_path):
    from hil.law.pid2dof import ControllerConfig

    ctl = tmp_path / "ctl.toml"
    code, out, err = _run(["design", "--num", "1", "--den", "2", "1", "--delay", "0.5",
                           "--ms", "1.4", "--json", "--out", str(ctl)])
    assert code == 0, err
    data = json.loads(out)
    pid, dv = data["pid"], data["derivative"]
    assert dv["filtered"] and dv["rule"] == "td_over_n" and dv["n"] == 10.0
    assert dv["reason"] == "relative degree 1"
    assert pid["kd"] > 0 and pid["tf"] == pytest.approx(pid["kd"] / (10 * pid["kp"]))
    assert pid["ms"] == pytest.approx(1.4, rel=1e-4)
    # The cost of the filter: no ideal-derivative PID exists here; the best PI has less ki.
    assert "relative degree 1" in dv["ideal"]["error"]
    assert dv["pi"]["kd"] == 0 and dv["pi"]["ki_ratio"] == pytest.approx(
        pid["ki"] / dv["pi"]["ki"]) and dv["pi"]["ki_ratio"] > 1.5
    # The law runs what was designed: T_f in the file, and the discrete loop's Ms near the
    # continuous one with Fn.
    cfg = ControllerConfig.load(ctl)
    assert cfg.derivative_tf == pytest.approx(pid["tf"]) and cfg.kd == pytest.approx(pid["kd"])
    assert data["discrete"]["ms"] == pytest.approx(data["filter"]["ms_with_filter"], rel=0.05)
    assert math.isfinite(data["margins"]["delay_margin_s"])
    # The summary table reports the filter and its cost.
    from hil.commands.design import _summary

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        _summary(data, None, [])
    assert "derivative filter T_f" in buf.getvalue() and "PI optimum" in buf.getvalue()


@pytest.mark.slow
def test_filter_asked_for_on_a_plant_that_does_not_need_it(tmp_path):
    # Relative degree 2: the filter only if asked (file or flag), then compared with the ideal.
    cfg = tmp_path / "s.toml"
    cfg.write_text("[plant]\nnum = [1.0]\nden = [1.0, 2.0, 1.0]\ndelay = 0.2\n\n"
                   "[design]\nms = 1.4\nderivative_tf = 0.05\n")
    code, out, err = _run(["design", "--config", str(cfg), "--json"])
    assert code == 0, err
    data = json.loads(out)
    dv = data["derivative"]
    assert dv["rule"] == "fixed" and dv["tf"] == 0.05 and dv["reason"] == "asked for"
    assert 0 < dv["ideal"]["ki_ratio"] < 1        # the filter costs integral action here
    assert data["pid"]["ki"] == pytest.approx(dv["ideal"]["ki_ratio"] * dv["ideal"]["ki"])
    assert dv["pi"]["ki_ratio"] > 1


def test_a_filter_flag_replaces_the_files(tmp_path, monkeypatch):
    import hil.design.run
    from hil.core.errors import DesignError

    seen = {}

    def capture(**kwargs):
        seen.update(kwargs)
        raise DesignError("captured")

    monkeypatch.setattr(hil.design.run, "run_design", capture)
    cfg = tmp_path / "s.toml"
    cfg.write_text("[design]\nderivative_tf = 0.05\n")
    assert _run(["design", "--config", str(cfg)])[0] == 2
    assert seen["derivative_tf"] == 0.05 and "derivative_n" not in seen
    seen.clear()
    assert _run(["design", "--config", str(cfg), "--derivative-n", "8"])[0] == 2
    assert seen["derivative_n"] == 8.0 and "derivative_tf" not in seen


@pytest.mark.parametrize("argv, needle", [
    (["--derivative-n", "0"], "derivative_n must be a finite number > 0"),
    (["--derivative-n", "-10"], "derivative_n must be"),
    (["--derivative-tf", "0"], "derivative_tf must be a finite number > 0"),
    (["--derivative-n", "10", "--derivative-tf", "0.01"], "not both"),
])
def test_an_unfilterable_request_is_a_clean_error(argv, needle):
    code, _, err = _run(["design", "--num", "1", "--den", "2", "1", "--delay", "0.5", *argv])
    assert code == 2
    assert needle in err and "Traceback" not in err


def test_filter_keys_of_the_session_file_are_checked(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[design]\nderivative_n = "ten"\n')
    code, _, err = _run(["design", "--config", str(cfg)])
    assert code == 2 and "design.derivative_n" in err

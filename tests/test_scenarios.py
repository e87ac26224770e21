"""The paper's three experiments by name: what each sets, that explicit settings win, and that
`hil sim` runs each one with its own delay model and set-point filter."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from hil.channel import parse_delay
from hil.commands.main import main
from hil.core.errors import ConfigError
from hil.session.config import load_session, setpoint_weight
from hil.session.scenarios import SCENARIOS


def test_every_scenario_sets_the_delay_fsp_b_and_profile_with_a_source() -> None:
    keys = {"netem.delay", "controller.setpoint_filter", "controller.b", "controller.profile"}
    for sc in SCENARIOS.values():
        assert set(sc.settings) == keys and set(sc.sources) == keys, sc.name
        parse_delay(sc.settings["netem.delay"])  # a valid spec
    assert SCENARIOS["paper-wifi-fsp"].settings["controller.setpoint_filter"] is True
    assert SCENARIOS["paper-wifi"].settings["controller.setpoint_filter"] is False
    # Ethernet is the tightest link, far WiFi the loosest: their 99.9 % round trips are ordered
    q = {n: parse_delay(s.settings["netem.delay"]).ppf(0.999) for n, s in SCENARIOS.items()}
    assert q["paper-ethernet"] < q["paper-wifi"] < q["paper-wifi-fsp"]
    assert q["paper-wifi"] == pytest.approx(0.11, abs=1e-3)  # the paper's tau_max


def test_a_scenario_is_a_layer_that_explicit_settings_win_over() -> None:
    s = load_session(env={"HIL_SCENARIO": "paper-ethernet"})
    assert s["netem.delay"] == SCENARIOS["paper-ethernet"].settings["netem.delay"]
    assert s["controller.setpoint_filter"] is False and setpoint_weight(s) == 0.0
    assert s.sources["netem.delay"] == "scenario paper-ethernet"
    mine = load_session(env={"HIL_SCENARIO": "paper-ethernet"},
                        overrides={"netem.delay": "const:0.02"})
    assert mine["netem.delay"] == "const:0.02" and mine.sources["netem.delay"] == "flag"
    assert setpoint_weight(load_session(env={})) is None  # the design's own b
    with pytest.raises(ConfigError, match="--scenario: unknown scenario 'paper-wif'"):
        load_session(env={}, overrides={"session.scenario": "paper-wif"})
    with pytest.raises(ConfigError, match=r"controller.b \(\$HIL_CONTROLLER_B\) must be"):
        setpoint_weight(load_session(env={"HIL_CONTROLLER_B": "2"}))


def _sim(*argv: str) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["sim", "--json", "--seed", "2", *argv]) == 0
    return json.loads(out.getvalue())


@pytest.mark.slow
def test_hil_sim_runs_each_scenario() -> None:
    runs = {name: _sim("--scenario", name, "--duration", "12.5") for name in SCENARIOS}
    for name, m in runs.items():
        assert m["unstable"] is False, name
        assert len(m["per_step"]) == 4 and m["per_step"][0]["start_s"] == 0.0, name
    # F_sp lags the reference: the far-WiFi experiment rises slower and does not overshoot
    assert runs["paper-wifi-fsp"]["rise_time_s"] > 1.5 * runs["paper-wifi"]["rise_time_s"]
    assert runs["paper-wifi-fsp"]["overshoot"] == 0.0
    assert runs["paper-ethernet"]["overshoot"] > 0.02  # no F_sp: the 2DOF loop overshoots
    assert runs["paper-ethernet"]["rtt"]["p99_s"] < runs["paper-wifi"]["rtt"]["p99_s"]

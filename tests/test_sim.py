"""The offline closed loop: timing, the paper's claims, an independent linear check, and the
vectorised Monte Carlo."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import control
import numpy as np
import pytest

from hil.law.pid2dof import ControllerConfig
from hil.plant.linearize import linearize
from hil.plant.params import HydraulicParams
from hil.sim.engine import SimSettings, latest_available, simulate

PARAMS = HydraulicParams.default()
DESIGN = ControllerConfig.load(None)  # the shipped design of the paper's case
PLANT = linearize(PARAMS)
TF = (PLANT.num, PLANT.den)


def test_latest_available_picks_the_newest_arrived_message() -> None:
    bins = np.array([[0, 3, 1, 1, 9]])  # message k becomes available at bins[k]
    got = latest_available(bins, 5)
    assert got.tolist() == [[0, 3, 3, 3, 3]]
    assert latest_available(np.array([[2, 2]]), 4).tolist() == [[-1, -1, 1, 1]]


def test_constant_delay_rtt_is_measured_exactly() -> None:
    r = simulate(DESIGN, SimSettings(duration_s=1.0, delay="const:0.03", split=0.5))
    rtt = r.rtt_s[0][np.isfinite(r.rtt_s[0])]
    np.testing.assert_allclose(rtt, 0.03, atol=1e-12)
    # each command echoes the newest sample that had arrived: 15 ms old at send time
    c = 50
    assert r.echo[0, c] == round((c * DESIGN.period_s - 0.015) / 5e-4)
    # netem's split (the default): no uplink delay, the whole round trip on the command
    r = simulate(DESIGN, SimSettings(duration_s=1.0, delay="const:0.03"))
    np.testing.assert_allclose(r.rtt_s[0][np.isfinite(r.rtt_s[0])], 0.03, atol=1e-12)
    assert r.echo[0, c] == round(c * DESIGN.period_s / 5e-4)


@pytest.mark.parametrize("plant", ["nonlinear", "linear"])
def test_design_gives_no_overshoot_at_the_nominal_delay(plant: str) -> None:
    long_pulse = "square:amplitude=0.1,offset=0.05,start=0.5,width=6.0,period=12.0"
    r = simulate(DESIGN, SimSettings(duration_s=12.0, delay="const:0.03", plant=plant,
                                     profile=long_pulse), linear_tf=TF)
    m = r.metrics()
    assert m["overshoot"] <= 0.005
    assert not m["unstable"]
    assert abs(m["steady_state_error_m"]) < 2e-4


def test_without_setpoint_filter_and_antiwindup_the_papers_gains_overshoot() -> None:
    # b = 1 and no F_sp: the linear loop itself overshoots (a set-point step excites the
    # PID's zeros); on the nonlinear plant the valve saturates at the top speed, and without
    # anti-windup the integrator winds up on the way and the piston runs into the end stop.
    with_all = simulate(DESIGN, SimSettings(delay="const:0.03")).metrics()["overshoot"]
    bare = DESIGN.with_(b=1.0, setpoint_filter=False, antiwindup=False)
    no_aw = simulate(bare, SimSettings(delay="const:0.03")).metrics()
    with_aw = simulate(bare.with_(antiwindup=True),
                       SimSettings(delay="const:0.03")).metrics()["overshoot"]
    lin = simulate(bare, SimSettings(delay="const:0.03", plant="linear", profile=(
        "square:amplitude=0.005,offset=0.05,start=0.5,width=3.0,period=6.0")),
        linear_tf=TF).metrics()["overshoot"]
    assert with_all <= 0.005
    assert lin > 0.1
    assert no_aw["overshoot"] > lin > with_aw > 0.005


def test_gamma_rtt_stays_stable_and_reports_rtt() -> None:
    m = simulate(DESIGN, SimSettings(duration_s=6.0, seed=3)).metrics()
    assert not m["unstable"]
    assert 0.01 <= m["rtt"]["mean_s"] <= 0.04
    assert m["rtt"]["p99_s"] > m["rtt"]["mean_s"]


def test_linear_loop_matches_an_independent_python_control_simulation() -> None:
    # One rate (controller at the plant tick) so python-control can build the loop as one
    # discrete system: ZOH plant, Tustin controller, the delays as z^-N, no saturation.
    dt, n_up, n_dn, amp = 5e-4, 20, 40, 0.002
    cfg = DESIGN.with_(period_s=dt)
    settings = SimSettings(duration_s=2.0, delay=f"const:{(n_up + n_dn) * dt}",
                           split=n_up / (n_up + n_dn), plant="linear",
                           profile=f"step:amplitude={amp},offset=0.05,start=0.1")
    r = simulate(cfg, settings, linear_tf=TF)
    s = control.tf("s")
    p_d = control.c2d(control.tf(*TF), dt, "zoh")
    tf_ = 1 / (2 * cfg.n * cfg.omega0)
    fn = 1 / (1 + tf_ * s) ** 2
    c_fb = control.c2d((cfg.kp + cfg.ki / s + cfg.kd * s) * fn, dt, "tustin")
    c_ff = control.c2d((cfg.b * cfg.kp + cfg.ki / s) / (1 + cfg.tau_sp * s), dt, "tustin")
    def delay(n: int) -> control.StateSpace:  # z^-n, as a state-space shift register
        return control.ss(control.tf([1.0], [1.0] + [0.0] * n, dt))

    # The downlink delays the command (both paths); the uplink only the measurement.
    forward = control.ss(p_d) * delay(n_dn)
    w = control.feedback(forward, delay(n_up) * control.ss(c_fb)) * control.ss(c_ff)
    t = r.t
    step = np.where(t >= 0.1, amp, 0.0)
    expected = control.forced_response(w, t, step).outputs + 0.05
    assert np.max(np.abs(r.position[0] - expected)) < 1e-3 * amp


def test_monte_carlo_runs_are_the_single_runs_they_contain() -> None:
    settings = SimSettings(duration_s=2.0, runs=3, seed=11)
    vec = simulate(DESIGN, settings)
    for k in range(3):
        one = simulate(DESIGN, replace(settings, runs=1),
                       channel=(vec.uplink_delay_s[k:k + 1], vec.downlink_delay_s[k:k + 1]))
        np.testing.assert_allclose(vec.position[k], one.position[0], atol=1e-9)
    m = vec.metrics()
    assert m["runs"] == 3 and 0 <= m["unstable_fraction"] <= 1
    assert set(m["overshoot"]) == {"mean", "p50", "p95", "max"}


def test_delay_far_past_the_margin_goes_unstable() -> None:
    m = simulate(DESIGN, SimSettings(duration_s=6.0, delay="const:0.03", delay_scale=8.0)
                 ).metrics()
    assert m["unstable"]


def test_cli_json_has_the_issue_keys() -> None:
    out = subprocess.run([sys.executable, "-m", "hil", "sim", "--duration", "2",
                          "--json", "--delay", "const:0.03"], capture_output=True, text=True,
                         check=True).stdout
    m = json.loads(out)
    for key in ("overshoot", "rise_time_s", "settling_time_2_s", "settling_time_5_s",
                "steady_state_error_m", "iae", "u_peak", "u_rms"):
        assert key in m
    assert {"mean_s", "p99_s"} <= set(m["rtt"])


def test_cli_bad_delay_spec_is_a_clean_error() -> None:
    p = subprocess.run([sys.executable, "-m", "hil", "sim", "--delay", "warp:9"],
                       capture_output=True, text=True)
    assert p.returncode == 2
    assert "warp" in p.stderr and "Traceback" not in p.stderr


def test_a_pulse_cut_short_by_the_end_of_the_run_is_not_instability() -> None:
    # 10 s of the 6 s-period pulse: the third step (at 6.5 s) ends with the record at 9.5 s +
    # 0.5 s; a stable loop must not be called unstable for it.
    m = simulate(DESIGN, SimSettings(duration_s=10.0, delay="const:0.03")).metrics()
    assert not m["unstable"]

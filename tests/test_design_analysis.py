"""Margins, the exact delay margin, the uncertainty weight W_U, the 2DOF parts and the step."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.core.errors import DesignError
from hil.design import run_design
from hil.design.freq import unstable_closed_loop_poles
from hil.design.loop import Loop, noise_filter
from hil.design.margins import compute_margins, delay_margin
from hil.design.plant import DelayedPlant
from hil.design.robust import (
    exact_robust_stability,
    fit_lead_weight,
    theta_range,
    uncertainty_bound,
)
from hil.design.twodof import default_omega0, setpoint_response, simulate_step


@pytest.fixture(scope="module")
def paper():
    return run_design()


def _loop(result, **kw):
    plant = DelayedPlant(result.plant.num, result.plant.den, result.plant.delay)
    return Loop(plant=plant, kp=result.pid.kp, ki=result.pid.ki, kd=result.pid.kd, **kw)


# -- Nyquist count ------------------------------------------------------------------------------
@pytest.mark.parametrize("k, unstable", [(2.0, 0), (0.5, 1)])
def test_nyquist_count_for_an_unstable_open_loop(k, unstable):
    w = np.logspace(-4, 4, 20000)
    assert unstable_closed_loop_poles(lambda v: k / (1j * v - 1), 0, 1, w) == unstable


@pytest.mark.parametrize("k, unstable", [(1.5, 0), (1.6, 2), (5.0, 2)])
def test_nyquist_count_for_an_integrator_with_delay(k, unstable):
    # k e^{-s}/s closes stably iff k < π/2.
    w = np.logspace(-4, 3, 40000)
    assert unstable_closed_loop_poles(lambda v: k * np.exp(-1j * v) / (1j * v), 1, 0, w) \
        == unstable


# -- margins ------------------------------------------------------------------------------------
def test_delay_margin_of_an_integrator_is_pi_over_2k():
    for k in (0.5, 2.0, 10.0):
        loop = Loop(plant=DelayedPlant((1.0,), (1.0, 0.0), 0.01), kp=k, ki=0.0, kd=0.0)
        assert delay_margin(loop) == pytest.approx(math.pi / (2 * k), rel=1e-9)


def test_gain_and_phase_margin_agree_with_python_control():
    loop = Loop(plant=DelayedPlant((1.0,), (1.0, 3.0, 3.0, 1.0), 0.0), kp=1.5, ki=0.4, kd=0.0)
    m = compute_margins(loop)
    sys = control.tf([1.5, 0.4], [1.0, 0.0]) * control.tf([1.0], [1.0, 3.0, 3.0, 1.0])
    gm, pm, wcg, wcp = control.margin(sys)
    assert m.gain == pytest.approx(gm, rel=1e-6)
    assert m.phase_deg == pytest.approx(pm, rel=1e-6)
    assert m.crossover_rad_s == pytest.approx(wcp, rel=1e-6)
    assert m.phase_crossover_rad_s == pytest.approx(wcg, rel=1e-6)


def test_paper_loop_delay_margins_are_exact(paper):
    loop = _loop(paper)
    m = paper.margins
    assert m.delay_margin_s > paper.tau_max
    assert loop.unstable_poles(delay=m.delay_margin_s * 0.999) == 0
    assert loop.unstable_poles(delay=m.delay_margin_s * 1.001) > 0
    worst = loop.with_gain(m.worst_gain)
    assert worst.unstable_poles(delay=m.delay_margin_worst_gain_s * 0.999) == 0
    assert worst.unstable_poles(delay=m.delay_margin_worst_gain_s * 1.001) > 0
    assert m.delay_margin_worst_gain_s <= m.delay_margin_s
    # The phase margin is the delay margin's phase: PM = ω_c · (τ* − τ_nom).
    assert math.radians(m.phase_deg) == pytest.approx(
        m.crossover_rad_s * m.delay_margin_excess_s, rel=1e-6)


# -- uncertainty weight -------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["excess", "total"])
def test_uncertainty_bound_is_the_maximum_over_the_box(mode):
    gains = (0.2, 1.5)
    thetas = theta_range(mode, 0.03, 0.01, 0.11)
    w = np.logspace(-1, 3, 300)
    ks = np.linspace(*gains, 41)
    ts = np.linspace(*thetas, 401)
    brute = np.abs(ks[:, None, None] * np.exp(-1j * w[None, None, :] * ts[None, :, None])
                   - 1).max(axis=(0, 1))
    exact = uncertainty_bound(w, gains, thetas)
    assert np.all(exact >= brute - 1e-12)
    np.testing.assert_allclose(exact, brute, rtol=2e-3)


@pytest.mark.parametrize("mode", ["excess", "total"])
def test_lead_weight_covers_the_uncertainty_on_a_dense_grid(mode):
    gains = (0.20875, 1.49772)
    thetas = theta_range(mode, 0.03, 0.01, 0.11)
    weight, scale = fit_lead_weight(gains, thetas)
    w = np.logspace(-4, 6, 400001)
    ratio = np.abs(weight.response(w)) / uncertainty_bound(w, gains, thetas)
    assert ratio.min() >= 1 - 1e-9
    # The least-squares fit alone under-covers: it had to be scaled up.
    assert scale > 1.0
    # Over the (k, θ) box itself, on a brute-force grid.
    ks, ts = np.linspace(*gains, 21), np.linspace(*thetas, 201)
    wb = np.logspace(-2, 4, 2000)
    box = np.abs(ks[:, None, None] * np.exp(-1j * wb * ts[None, :, None]) - 1).max(axis=(0, 1))
    assert np.all(np.abs(weight.response(wb)) >= box)


def test_bad_uncertainty_delay_reading():
    with pytest.raises(DesignError, match="uncertainty_delay"):
        theta_range("from-somewhere", 0.03, 0.01, 0.11)


def test_robust_peak_and_the_papers_claim(paper):
    r = paper.robust
    loop = _loop(paper)
    w = np.logspace(-3, 5, 200001)
    lw = loop.response(w)
    peak = np.max(np.abs(r.primary.weight.response(w) * lw / (1 + lw)))
    assert r.primary.peak_wu_t == pytest.approx(peak, rel=1e-4)
    assert r.primary.uncertainty_delay == "excess" and r.other.uncertainty_delay == "total"
    # The sufficient test fails for both readings (the 79 % gain range alone is too much at the
    # |T| peak), while the exact analysis shows stability up to τ_max = 0.11 s.
    assert not r.primary.holds and not r.other.holds
    assert r.peak_bound_t > 1.0
    assert r.exact_holds and r.paper_claim["exact_holds"]
    assert r.exact_worst_delay_margin_s == pytest.approx(paper.margins.delay_margin_worst_gain_s)
    holds, worst, gain = exact_robust_stability(loop, 0.11, paper.plant.gain_range)
    assert holds and worst == pytest.approx(r.exact_worst_delay_margin_s)
    assert gain == pytest.approx(paper.plant.gain_range[1])
    # ... and it is a real limit: at the worst gain the loop goes unstable just beyond it.
    assert loop.with_gain(gain).unstable_poles(delay=worst * 1.001) > 0


# -- 2DOF ----------------------------------------------------------------------------------------
def test_filter_and_setpoint_parts_meet_their_targets(paper):
    tw = paper.twodof
    assert tw.n == 5
    loop = _loop(paper, filter_omega0=tw.omega0, filter_n=tw.n)
    assert tw.omega0 == pytest.approx(default_omega0(loop.plant, loop.kp, loop.ki, loop.kd))
    w = np.logspace(-3, 5, 100001)
    assert tw.ms_with_filter == pytest.approx(1 / np.min(np.abs(1 + loop.response(w))),
                                              rel=1e-3)
    # The default ω0 spends 2.5 % of Ms on filtering, and not less: a lower ω0 would cost more.
    assert tw.ms_with_filter == pytest.approx(1.025 * paper.pid.ms_achieved, rel=1e-3)
    lower = _loop(paper, filter_omega0=0.9 * tw.omega0, filter_n=tw.n)
    assert 1 / np.min(np.abs(1 + lower.response(w))) > 1.025 * paper.pid.ms_achieved
    # Near the textbook T_f = T_d/N (ω0 = kp/(2 kd)) for the paper's PID.
    assert tw.omega0 == pytest.approx(paper.pid.kp / (2 * paper.pid.kd), rel=0.1)
    assert np.max(np.abs(setpoint_response(loop, tw.b, tw.tau_sp, w))) <= 1 + 1e-6
    assert tw.overshoot <= 0.005
    assert tw.mw_without_filter > 1 and tw.tau_sp > 0   # the paper's case needs F_sp
    assert tw.overshoot_without_filter > 0.005
    assert noise_filter(np.array([2 * 5 * tw.omega0]), tw.omega0, 5)[0] == pytest.approx(
        1 / (1 + 1j) ** 2)


def test_step_simulation_matches_a_continuous_reference_without_delay():
    plant = DelayedPlant((8.255e5,), (1.0, 948.0, 2.219e6, 0.0), 0.0)
    kp, ki, kd, b, tsp, w0 = 12.75, 31.18, 0.1472, 0.5, 0.2, 43.3
    step = simulate_step(plant, kp, ki, kd, b, tsp, w0, t_end=2.0, dt=1e-4)
    s = control.tf("s")
    p = plant.tf
    c = (kd * s**2 + kp * s + ki) / s / (1 + s / (10 * w0)) ** 2
    gff = (b * kp * s + ki) / s / (1 + tsp * s)
    wsys = control.minreal(gff * p / (1 + c * p), verbose=False)
    ref = control.forced_response(wsys, step.t, np.ones_like(step.t))
    np.testing.assert_allclose(step.y, ref.outputs, atol=2e-3)


def test_step_simulation_with_delay_matches_a_pade_reference():
    plant = DelayedPlant((8.255e5,), (1.0, 948.0, 2.219e6, 0.0), 0.03)
    kp, ki, kd, b, w0 = 12.75, 31.18, 0.1472, 0.0, 43.3
    step = simulate_step(plant, kp, ki, kd, b, 0.0, w0, t_end=2.0, dt=1e-4)
    s = control.tf("s")
    pade = control.ss(control.tf(*control.pade(0.03, 6)))
    p = control.ss(plant.tf) * pade
    c = control.ss((kd * s**2 + kp * s + ki) / s / (1 + s / (10 * w0)) ** 2)
    wsys = control.feedback(p, c) * control.ss(control.tf([ki], [1.0, 0.0]))
    ref = control.forced_response(wsys, step.t, np.ones_like(step.t))
    np.testing.assert_allclose(step.y, ref.outputs, atol=3e-3)


@settings(max_examples=40, deadline=None)
@given(k_lo=st.floats(0.05, 1.0), k_hi=st.floats(1.0, 3.0), t_lo=st.floats(-0.1, 0.0),
       t_hi=st.floats(0.0, 0.3), w=st.floats(0.1, 300.0))
def test_uncertainty_bound_dominates_every_point_of_the_box(k_lo, k_hi, t_lo, t_hi, w):
    bound = uncertainty_bound(np.array([w]), (k_lo, k_hi), (t_lo, t_hi))[0]
    ks = np.linspace(k_lo, k_hi, 9)[:, None]
    ts = np.linspace(t_lo, t_hi, 301)[None, :]
    values = np.abs(ks * np.exp(-1j * w * ts) - 1)
    assert values.max() <= bound + 1e-12
    assert bound <= values.max() + (k_hi * w * (t_hi - t_lo) / 300) + 1e-12

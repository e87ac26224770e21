"""The paper's gains by optimisation, the PI and bounded-kd variants, and the failure cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.errors import DesignError, InfeasibleDesignError
from hil.design.pid import design_pid
from hil.design.plant import DelayedPlant

PAPER = DelayedPlant((8.255e5,), (1.0, 948.0, 2.219e6, 0.0), 0.03)


@pytest.fixture(scope="module")
def paper_design():
    return design_pid(PAPER, 1.1)


def test_papers_gains_within_a_tenth_of_a_percent(paper_design):
    d = paper_design
    assert d.kp == pytest.approx(12.7534, rel=1e-3)
    assert d.ki == pytest.approx(31.1783, rel=1e-3)
    assert d.kd == pytest.approx(0.1472, rel=1e-3)
    assert d.ms_achieved == pytest.approx(1.1, rel=1e-4)
    # Three touching points, as in the paper's Fig. 5; each on the circle.
    assert len(d.tangency_rad_s) == 3
    w = np.array(d.tangency_rad_s)
    lw = (d.kp + 1j * (d.kd * w - d.ki / w)) * PAPER.freqresp(w)
    np.testing.assert_allclose(np.abs(1 + lw), 1 / 1.1, rtol=2e-5)


def test_pi_design_has_no_derivative_and_less_integral_action(paper_design):
    d = design_pid(PAPER, 1.1, pi_only=True)
    assert d.kd == 0.0
    assert 0 < d.ki < paper_design.ki
    assert d.ms_achieved == pytest.approx(1.1, rel=1e-4)


def test_kd_bound_is_respected(paper_design):
    d = design_pid(PAPER, 1.1, kd_max=0.05)
    assert d.kd <= 0.05 + 1e-12
    assert design_pid(PAPER, 1.1, pi_only=True).ki <= d.ki < paper_design.ki
    assert design_pid(PAPER, 1.1, kd_max=0.0).kd == 0.0


def test_a_looser_constraint_allows_more_integral_action(paper_design):
    assert design_pid(PAPER, 1.4).ki > paper_design.ki


@pytest.mark.parametrize("ms", [1.0, 0.9, math.nan, math.inf, -2.0])
def test_ms_must_exceed_one(ms):
    with pytest.raises(DesignError, match="ms must be"):
        design_pid(PAPER, ms)


def test_bad_kd_bound():
    with pytest.raises(DesignError, match="kd_max"):
        design_pid(PAPER, 1.1, kd_max=-1.0)


def test_double_integrator_cannot_be_stabilised_by_pi():
    with pytest.raises(InfeasibleDesignError):
        design_pid(DelayedPlant((1.0,), (1.0, 0.0, 0.0), 0.1), 1.4, pi_only=True)


def test_unstable_plant_with_too_much_delay_is_infeasible():
    # 1/(s − 1) with a 2.5 s delay: no PID stabilises it (the limit is 2 s).
    with pytest.raises(InfeasibleDesignError):
        design_pid(DelayedPlant((1.0,), (1.0, -1.0), 2.5), 1.4, pi_only=True)


def test_unstable_plant_within_reach_is_designed_and_stable():
    d = design_pid(DelayedPlant((1.0,), (1.0, -1.0), 0.1), 2.0, pi_only=True)
    assert d.kp > 1.0 and d.ki > 0


def test_pid_on_a_relative_degree_one_plant_is_refused():
    with pytest.raises(DesignError, match="relative degree 1"):
        design_pid(DelayedPlant((1.0,), (1.0, 1.0), 0.1), 1.4)


@pytest.mark.parametrize("num, den, delay, match", [
    ((1.0, 2.0), (1.0, 1.0), 0.0, "strictly proper"),
    ((1.0,), (), 0.0, "non-empty"),
    ((math.nan,), (1.0, 1.0), 0.0, "finite"),
    ((0.0,), (1.0, 1.0), 0.0, "all zero"),
    ((1.0,), (1.0, 0.0, 1.0), 0.0, "imaginary axis"),
    ((-1.0,), (1.0, 1.0), 0.0, "negative gain"),
    ((1.0,), (1.0, 1.0), -0.1, "delay"),
    ((1.0, 0.0), (1.0, 1.0, 1.0), 0.0, "zero at s = 0"),
    (("a",), (1.0, 1.0), 0.0, "numbers"),
])
def test_plants_the_method_cannot_handle(num, den, delay, match):
    with pytest.raises(DesignError, match=match):
        design_pid(DelayedPlant(num, den, delay), 1.4, pi_only=True)


@pytest.mark.parametrize("plant, pi_only", [
    (DelayedPlant((1.0,), (1.0, 1.0), 0.0), True),           # first order, no delay
    (DelayedPlant((1.0,), (1.0, 1.0, 0.0), 0.0), False),     # integrator + lag, no delay
])
def test_unbounded_problems_are_reported_not_answered(plant, pi_only):
    with pytest.raises(DesignError, match="without bound"):
        design_pid(plant, 1.4, pi_only=pi_only)

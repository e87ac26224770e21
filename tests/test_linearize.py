"""The linearisation (paper eqs. 2–13) against finite differences of the nonlinear model."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
from scipy.integrate import dblquad

from hil.core.errors import ConfigError
from hil.plant.linearize import (
    flow_gain,
    flow_pressure_coefficient,
    linearize,
    nominal_coefficients,
    orifice_flow,
    pole_pair,
)
from hil.plant.model import Cylinder
from hil.plant.params import HydraulicParams

P = HydraulicParams.default()
PS = P.supply_pressure


@pytest.mark.parametrize("z, pl", [(0.5, 0.0), (0.9, 0.6 * PS), (0.2, -0.8 * PS),
                                   (-0.4, 0.3 * PS), (-0.95, -0.9 * PS)])
def test_coefficients_are_the_partial_derivatives_of_the_orifice_equation(z, pl):
    hz, hp = 1e-6, 1e-3 * PS
    dq_dz = (orifice_flow(z + hz, pl, P) - orifice_flow(z - hz, pl, P)) / (2 * hz)
    dq_dp = (orifice_flow(z, pl + hp, P) - orifice_flow(z, pl - hp, P)) / (2 * hp)
    assert flow_gain(z, pl, P) == pytest.approx(dq_dz, rel=1e-6)
    assert flow_pressure_coefficient(z, pl, P) == pytest.approx(-dq_dp, rel=1e-5)


def test_nominal_coefficients_are_the_integral_means():
    a = 0.95 * PS
    area = 2 * 2 * a
    cq = dblquad(lambda p, z: float(flow_gain(z, p, P)), -1, 1, -a, a)[0] / area
    cqp = dblquad(lambda p, z: float(flow_pressure_coefficient(z, p, P)), -1, 1, -a, a)[0] / area
    got = nominal_coefficients(P)
    assert got[0] == pytest.approx(cq, rel=1e-9)
    assert got[1] == pytest.approx(cqp, rel=1e-9)


def test_nominal_plant_matches_the_paper_within_a_tenth_of_a_percent():
    lin = linearize(P)
    assert lin.b0 == pytest.approx(8.255e5, rel=1e-3)
    assert lin.a1 == pytest.approx(948.0, rel=1e-3)
    assert lin.a0 == pytest.approx(2.219e6, rel=1e-3)
    assert lin.num == [lin.b0] and lin.den == [1.0, lin.a1, lin.a0, 0.0]


def test_deviations_over_the_operating_region():
    lin = linearize(P)
    # ω_n and ξ as in the paper; k is 79 %, not 71.37 % (see docs/design.md).
    assert lin.dev_wn == pytest.approx(0.061, abs=5e-4)
    assert lin.dev_zeta == pytest.approx(0.251, abs=5e-4)
    assert lin.dev_k == pytest.approx(0.7912, abs=5e-4)
    # The smallest gain: fully open valve against 95 % load pressure (largest C_qp, smallest C_q).
    cq = flow_gain(1.0, 0.95 * PS, P)
    cqp = flow_pressure_coefficient(1.0, 0.95 * PS, P)
    k_corner = pole_pair(cq, cqp, P)[0]
    assert lin.k_ratio_min == pytest.approx(k_corner / lin.k, rel=1e-9)
    assert lin.dev_k == pytest.approx(1 - lin.k_ratio_min, rel=1e-12)
    # The largest: the closed valve (C_qp = 0) at −95 % load pressure.
    k_closed = pole_pair(flow_gain(1e-12, -0.95 * PS, P), 0.0, P)[0]
    assert lin.k_ratio_max == pytest.approx(k_closed / lin.k, rel=1e-6)


@pytest.mark.parametrize("xs, pl", [(0.7, 0.2 * PS), (-0.6, -0.4 * PS), (0.9, -0.5 * PS)])
def test_linear_plant_matches_the_jacobian_of_the_nonlinear_model(xs, pl):
    # Linear friction only (σ_v = σ_lin, Coulomb/Stribeck negligible), away from the end stops:
    # the Jacobian of the model's right-hand side gives the linear x/z transfer function.
    p = dataclasses.replace(P, coulomb_force=1e-9, static_force=1e-9, viscous_friction=P.sigma_lin)
    cyl = Cylinder(p, integrator="rk4")
    x0, v0 = 0.1, 0.05
    state = np.array([x0, v0, pl, xs])

    def rhs(y):  # the model's scalar back-end takes Python floats
        return np.array(cyl._derivatives(*(float(v) for v in y), float(xs)))

    f0 = rhs(state)
    jac = np.zeros((3, 3))
    for j, h in enumerate((1e-6, 1e-6, 1e-3 * PS)):
        e = np.zeros(4)
        e[j] = h
        jac[:, j] = ((rhs(state + e) - rhs(state - e)) / (2 * h))[:3]
    e = np.array([0, 0, 0, 1e-7])
    bz = ((rhs(state + e) - rhs(state - e)) / 2e-7)[:3]
    assert np.all(np.isfinite(f0))
    sys = control.ss(jac, bz.reshape(3, 1), [[1, 0, 0]], [[0]])
    tf = control.tf(sys)
    z = np.sign(xs) * (abs(xs) - p.overlap)
    k, wn, zeta = pole_pair(flow_gain(z, pl, p), flow_pressure_coefficient(z, pl, p), p)
    w = np.logspace(0, 4, 50)
    want = k * wn**2 / (1j * w * ((1j * w) ** 2 + 2 * zeta * wn * 1j * w + wn**2))
    got = np.array([complex(tf(1j * wi)) for wi in w])
    np.testing.assert_allclose(got, want, rtol=1e-4)


@pytest.mark.parametrize("kwargs", [{"pressure_fraction": 1.0}, {"pressure_fraction": 0.0},
                                    {"z_max": 0.0}, {"z_max": 1.5}, {"grid": 2}])
def test_bad_region_is_a_clear_error(kwargs):
    with pytest.raises(ConfigError):
        linearize(P, **kwargs)

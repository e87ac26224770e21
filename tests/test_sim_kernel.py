"""The compiled closed loop (hil.sim.kernel) against the vectorised numpy path (hil.sim.engine)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from hil.channel import parse_delay
from hil.law.pid2dof import ControllerConfig, TwoDofPid
from hil.plant.linearize import linearize
from hil.plant.params import HydraulicParams
from hil.sim import kernel as sim_kernel
from hil.sim.engine import (
    SimSettings,
    _setup,
    channel_tables,
    draw_channel,
    simulate,
    simulate_metrics,
    simulate_seeded,
)
from hil.sim.metrics import find_steps

pytestmark = [pytest.mark.skipif(not sim_kernel.available(), reason="numba is not installed"),
              pytest.mark.slow]

CONTROLLER = ControllerConfig.load(None)


def _compiled_trajectories(settings: SimSettings, channel: tuple, linear_tf=None):
    """Run the kernel with trajectories kept (what a test needs, campaigns never do)."""
    g = _setup(CONTROLLER, settings, channel, None)
    params = HydraulicParams.default()
    linear = settings.plant == "linear"
    controller = CONTROLLER.with_(overlap=0.0) if linear else CONTROLLER
    if linear:
        from hil.plant.linear import LinearCylinder

        lin = LinearCylinder(*linear_tf, tick_s=g.dt, initial_position=g.x0)
        lin_a, lin_b, lin_c, pp = lin.ad, lin.bd, lin.cd, np.zeros(14)
    else:
        from hil.plant.model import Cylinder

        pp = Cylinder(params, tick_s=g.dt, substeps=settings.substeps, compiled=False) \
            .kernel_params()
        lin_a, lin_b, lin_c = np.zeros((1, 1)), np.zeros(1), np.zeros(1)
    law, fsp, fn = TwoDofPid(controller).coefficients()
    seg = np.array([[x.start, x.stop, x.before, x.after] for x in find_steps(g.reference)],
                   dtype=float).reshape(-1, 4)
    runs = g.d_up.shape[0]
    x = np.zeros((runs, g.n_ticks))
    u = np.zeros((runs, g.n_ticks))
    cmd = np.zeros((runs, g.n_ctrl))
    metrics = np.zeros((runs, len(sim_kernel.METRICS)))
    sim_kernel._all(g.d_up, g.d_dn, g.dt, g.ts, g.ratio, g.ref_ctrl, g.reference, g.x0,
                    linear, pp, settings.substeps, 0.0 if linear else params.sensor_resolution,
                    lin_a, lin_b, lin_c, law, fsp, fn, seg, metrics, True, x, u, cmd)
    return x, u, cmd


@pytest.mark.parametrize("order", ["fifo", "independent"])
def test_the_kernel_gives_the_numpy_paths_trajectories(order: str) -> None:
    settings = SimSettings(runs=3, duration_s=4.0, seed=11, order=order)
    ref = simulate(CONTROLLER, settings)
    x, u, cmd = _compiled_trajectories(settings, (ref.uplink_delay_s, ref.downlink_delay_s))
    np.testing.assert_allclose(x, ref.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(u, ref.applied_u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cmd, ref.command_u, rtol=0, atol=1e-9)
    assert np.ptp(x) > 0.05  # the runs moved: the comparison compares something


def test_the_kernel_gives_the_numpy_paths_trajectories_for_the_linear_plant() -> None:
    lin = linearize(HydraulicParams.default())
    tf = (lin.num, lin.den)
    settings = SimSettings(runs=3, duration_s=4.0, seed=5, plant="linear")
    ref = simulate(CONTROLLER, settings, linear_tf=tf)
    x, u, cmd = _compiled_trajectories(settings, (ref.uplink_delay_s, ref.downlink_delay_s), tf)
    np.testing.assert_allclose(x, ref.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cmd, ref.command_u, rtol=0, atol=1e-9)


def test_the_kernels_metrics_are_hil_sims_metrics() -> None:
    settings = SimSettings(runs=4, duration_s=4.0, seed=2, delay="gamma:mean=0.08,min=0.01")
    g = _setup(CONTROLLER, settings, None, None)
    fast = simulate_metrics(CONTROLLER, settings, channel=(g.d_up, g.d_dn))
    ref = simulate_metrics(CONTROLLER, settings, channel=(g.d_up, g.d_dn), engine="numpy")
    assert set(fast) == set(ref)
    for name in fast:
        np.testing.assert_allclose(np.asarray(fast[name], float), np.asarray(ref[name], float),
                                   rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=name)


@pytest.mark.parametrize("order", ["fifo", "independent"])
def test_seeded_runs_draw_the_channel_the_numpy_reference_draws(order: str) -> None:
    settings = SimSettings(duration_s=3.0, order=order)
    seeds = np.array([7, 8, 9])
    fast = simulate_seeded(CONTROLLER, settings, seeds)
    tables = channel_tables(settings, CONTROLLER.period_s)
    channel = draw_channel(tables, seeds, 6000, 300, settings.tick_s, CONTROLLER.period_s)
    ref = simulate_metrics(CONTROLLER, SimSettings(runs=3, duration_s=3.0, order=order),
                           channel=channel, engine="numpy")
    for name in fast:
        np.testing.assert_allclose(np.asarray(fast[name], float), np.asarray(ref[name], float),
                                   rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=name)
    # a run's result depends on its seed only: the same seed alone gives the same run
    alone = simulate_seeded(CONTROLLER, settings, seeds[1:2])
    assert alone["iae"][0] == fast["iae"][1]


@pytest.mark.parametrize("order", ["fifo", "independent"])
def test_the_drawn_channel_has_the_models_law(order: str) -> None:
    """Each direction's delays, across runs at one message index, against the split model."""
    settings = SimSettings(delay="gamma:mean=0.03,min=0.01,shape=2", order=order, split=0.5)
    tables = channel_tables(settings, CONTROLLER.period_s)
    seeds = np.arange(4000)
    d_up, d_dn = draw_channel(tables, seeds, 400, 40, settings.tick_s, CONTROLLER.period_s)
    up, down = parse_delay(settings.delay).split(settings.uplink_fraction)
    n = len(seeds)
    bound = 1.95 / np.sqrt(n)  # the Kolmogorov distribution's 0.999 quantile
    for delays, model in ((d_up[:, 399], up), (d_dn[:, 39], down)):
        assert stats.kstest(delays, model.cdf).statistic < bound
    if order == "fifo":  # and the link keeps order: arrivals never overtake
        arrivals = np.arange(400) * settings.tick_s + d_up
        assert (np.diff(arrivals, axis=1) >= -1e-12).all()

"""The nonlinear cylinder: signs, steady states, end stops, limits, sensor, vectorisation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.errors import ConfigError
from hil.plant.model import (
    STATUS_END_STOP_HIGH,
    STATUS_END_STOP_LOW,
    STATUS_PRESSURE_LIMIT,
    Cylinder,
)
from hil.plant.params import HydraulicParams

P = HydraulicParams.default()


def run(u: float, ticks: int, **kw: object) -> Cylinder:
    c = Cylinder(P, **kw)  # type: ignore[arg-type]
    for _ in range(ticks):
        c.step(u)
    return c


def friction(v: float) -> float:
    s = math.copysign(1.0, v)
    return s * (P.coulomb_force + (P.static_force - P.coulomb_force)
                * math.exp(-abs(v / P.stribeck_velocity) ** P.stribeck_exponent)) \
        + P.viscous_friction * v


@pytest.mark.parametrize("integrator", ["semi-implicit", "rk4"])
@pytest.mark.parametrize("u", [1.0, -1.0, 0.7])
def test_open_valve_reaches_the_steady_speed_of_the_force_and_flow_balance(
        integrator: str, u: float) -> None:
    c = run(u, 300, integrator=integrator, substeps=10 if integrator == "semi-implicit" else 40,
            initial_position=0.1)
    s = c.state
    assert math.copysign(1, s.velocity) == math.copysign(1, u)
    z = math.copysign(abs(u) - P.overlap, u)
    # steady state: flow = A v and A P_L = F_f(v)
    q = z * P.flow_coefficient * math.sqrt(0.5 * (P.supply_pressure - math.copysign(1, z)
                                                  * s.load_pressure))
    assert s.velocity == pytest.approx(q / P.mean_area, rel=2e-3)
    assert P.mean_area * s.load_pressure == pytest.approx(friction(s.velocity), rel=2e-3)


def test_top_speed_at_full_command_is_the_papers_quarter_metre_per_second() -> None:
    assert run(1.0, 300, initial_position=0.02).state.velocity == pytest.approx(0.25, rel=0.02)


@pytest.mark.parametrize("u", [0.0, 0.2, -0.35])
def test_command_inside_the_overlap_does_not_move_the_piston(u: float) -> None:
    c = run(u, 2000, initial_position=0.1)
    assert c.state.position == 0.1
    assert c.state.velocity == 0.0
    assert c.state.load_pressure == 0.0


def test_static_friction_holds_the_piston_until_the_force_exceeds_it() -> None:
    c = Cylinder(P, initial_position=0.1)
    c.state.load_pressure = 0.95 * P.static_force / P.mean_area
    for _ in range(50):
        c.step(0.0)
    assert c.state.position == 0.1
    c.state.load_pressure = 1.2 * P.static_force / P.mean_area
    c.step(0.0)
    assert c.state.position > 0.1


@pytest.mark.parametrize(("u", "stop", "bit"), [(1.0, 0.2, STATUS_END_STOP_HIGH),
                                                (-1.0, 0.0, STATUS_END_STOP_LOW)])
def test_end_stops_hold_position_while_pressure_builds_up_to_supply(u: float, stop: float,
                                                                    bit: int) -> None:
    c = run(u, 4000, initial_position=0.1)
    assert c.state.position == stop
    assert c.state.velocity == 0.0
    assert abs(c.state.load_pressure) <= P.supply_pressure
    assert abs(c.state.load_pressure) > 0.99 * P.supply_pressure
    assert c.status() & bit
    assert c.status() & STATUS_PRESSURE_LIMIT
    # and it leaves the stop when commanded back
    for _ in range(400):
        c.step(-u)
    assert abs(c.state.position - stop) > 0.01


def test_nan_and_out_of_range_commands_are_safe() -> None:
    a = run(float("nan"), 200, initial_position=0.1)
    assert a.state.position == 0.1
    b, ref = run(5.0, 200, initial_position=0.05), run(1.0, 200, initial_position=0.05)
    assert b.state.position == ref.state.position


def test_vectorised_cylinders_match_scalar_ones() -> None:
    us = [1.0, -0.8, 0.5, 0.0]
    vec = Cylinder(P, n=len(us), initial_position=0.1)
    scal = [Cylinder(P, initial_position=0.1) for _ in us]
    for k in range(600):
        flip = 1.0 if k < 300 else -1.0
        vec.step(np.array(us) * flip)
        for c, u in zip(scal, us, strict=True):
            c.step(u * flip)
    for i, c in enumerate(scal):
        assert vec.state.position[i] == pytest.approx(c.state.position, abs=1e-12)
        assert vec.state.load_pressure[i] == pytest.approx(c.state.load_pressure, rel=1e-9,
                                                           abs=1e-6)


def test_sensor_quantises_and_seeded_noise_repeats() -> None:
    c = Cylinder(P, initial_position=0.0123456789)
    y = c.measure()
    assert y == pytest.approx(round(0.0123456789 / P.sensor_resolution) * P.sensor_resolution)
    noisy = HydraulicParams.from_toml_dict({**P.to_toml_dict(),
                                            "sensor": {"resolution_m": 0.0,
                                                       "noise_std_m": 1e-4}})
    a = [Cylinder(noisy, seed=7, initial_position=0.1).measure() for _ in range(2)]
    assert a[0] == a[1] != 0.1
    samples = np.array([Cylinder(noisy, seed=s, initial_position=0.1).measure()
                        for s in range(400)])
    assert samples.std() == pytest.approx(1e-4, rel=0.2)


def test_bad_construction_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="integrator"):
        Cylinder(P, integrator="euler")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="stroke"):
        Cylinder(P, initial_position=0.5)
    with pytest.raises(ConfigError, match="substeps"):
        Cylinder(P, substeps=0)


def test_the_compiled_tick_is_the_interpreted_tick() -> None:
    """hil.plant.kernel does the same arithmetic as the reference: equal to the bit over
    a run that crosses the dead-zone, sticks, and hits both end stops."""
    from hil.plant import kernel

    if not kernel.available():
        pytest.skip("numba is not installed: the model runs interpreted")
    params = HydraulicParams.load(None)
    fast, ref = Cylinder(params, compiled=True), Cylinder(params, compiled=False)
    assert fast.compiled and not ref.compiled
    rng = np.random.default_rng(7)
    commands = np.concatenate([np.repeat(rng.uniform(-1, 1, 300), 40), np.full(3000, 1.0),
                               np.full(3000, -1.0), np.zeros(500), [np.nan, 2.0, -3.0]])
    hit = set()
    for u in commands:
        a, b = fast.step(u), ref.step(u)
        assert (a.position, a.velocity, a.load_pressure, a.spool) == \
            (b.position, b.velocity, b.load_pressure, b.spool)
        hit.add(round(a.position, 6))
    assert 0.0 in hit and params.stroke in hit  # both end stops were exercised

"""The loop's Ms with the discrete law and ZOH, as `hil design` reports it."""

from __future__ import annotations

import pytest

from hil.design.discrete import discrete_loop_ms
from hil.design.loop import Loop
from hil.design.plant import DelayedPlant
from hil.law.pid2dof import ControllerConfig
from hil.plant.linearize import linearize
from hil.plant.params import HydraulicParams

LIN = linearize(HydraulicParams.default())
PLANT = DelayedPlant(tuple(LIN.num), tuple(LIN.den), 0.03)
CFG = ControllerConfig.load(None)


def continuous_ms() -> float:
    loop = Loop(PLANT, CFG.kp, CFG.ki, CFG.kd, filter_omega0=CFG.omega0, filter_n=int(CFG.n))
    w = loop.grid()
    return float(max(abs(1 / (1 + loop.response(w)))))


def test_discrete_ms_tends_to_the_continuous_one_as_the_period_shrinks() -> None:
    ms_c = continuous_ms()
    values = [discrete_loop_ms(PLANT, CFG.with_(period_s=t)).ms for t in (0.01, 0.002, 0.0005)]
    assert values[0] > values[1] > values[2] > ms_c * 0.999
    assert values[2] == pytest.approx(ms_c, rel=0.01)
    # sampling and the hold cost robustness at the paper's 10 ms: more than 1 %, less than 10 %
    assert 1.01 * ms_c < values[0] < 1.1 * ms_c

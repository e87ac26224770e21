"""The loop as the controller node really closes it: the discrete law at its period, the
valve command held between periods (ZOH), the plant sampled, and the delay.

    L_d(e^{iωT}) = C_d(e^{iωT}) F_n,d(e^{iωT}) · P_zoh(e^{iωT}) · e^{−iωτ}

C_d F_n,d is the frequency response of `hil.law.pid2dof.TwoDofPid` (Tustin); P_zoh is the plant's
ZOH-equivalent at T (python-control `c2d`); the delay is exact, e^{−iωτ} (a whole number of
periods is z^−N, the rest is the sub-period part, evaluated as the continuous factor it is).
Ms_d = max over 0 < ω < π/T of |1/(1 + L_d)|, to compare with the continuous design's Ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from hil.design.plant import DelayedPlant
from hil.law.pid2dof import ControllerConfig, TwoDofPid


@dataclass(frozen=True)
class DiscreteLoop:
    period_s: float
    ms: float
    peak_rad_s: float


def discrete_loop_ms(plant: DelayedPlant, config: ControllerConfig,
                     points: int = 20000) -> DiscreteLoop:
    t = config.period_s
    w = np.geomspace(1e-3, np.pi / t * (1 - 1e-6), points)
    z = np.exp(1j * w * t)
    p_zoh = control.c2d(control.tf(list(plant.num), list(plant.den)), t, "zoh")
    num, den = np.asarray(p_zoh.num[0][0], float), np.asarray(p_zoh.den[0][0], float)
    p = np.polyval(num, z) / np.polyval(den, z) * np.exp(-1j * w * plant.delay)
    c, _ = TwoDofPid(config).frequency_response(w)
    s = np.abs(1.0 / (1.0 + c * p))
    k = int(np.argmax(s))
    return DiscreteLoop(period_s=t, ms=float(s[k]), peak_rad_s=float(w[k]))

"""The linearised plant z → x (paper eq. 10 without its delay), as a drop-in for `Cylinder`.

Discretised exactly for a held input (ZOH) at the tick, so a simulation with it differs from
the continuous loop only by what the loop itself samples. The delay is not here: in `hil sim`
it is the channel's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import signal

from hil.core.errors import ConfigError
from hil.plant.model import CylinderState


class LinearCylinder:
    """x(s)/z(s) = num(s)/den(s) (highest power first), stepped one tick at a time.

    The input is the valve opening z (no dead-zone, no saturation); `measure()` returns the
    position without sensor effects.
    """

    def __init__(self, num: list[float], den: list[float], *, tick_s: float = 5e-4,
                 initial_position: float = 0.05, n: int | None = None) -> None:
        if len(den) < 2 or den[0] == 0:
            raise ConfigError(f"linear plant denominator {den!r} is not a proper polynomial")
        a, b, c, d = signal.tf2ss(num, den)
        if np.any(d != 0):
            raise ConfigError("linear plant must be strictly proper (x does not jump with z)")
        ad, bd, cd, _, _ = signal.cont2discrete((a, b, c, d), tick_s, method="zoh")
        self.ad, self.bd, self.cd = ad, bd[:, 0], cd[0]
        self.tick_s = tick_s
        self.n = n
        self.x0 = float(initial_position)
        shape = (len(ad),) if n is None else (len(ad), n)
        self._x = np.zeros(shape)
        self.state = CylinderState(self.x0 if n is None else np.full(n, self.x0), 0.0, 0.0, 0.0)

    def step(self, u: Any) -> CylinderState:
        u = np.nan_to_num(np.asarray(u, dtype=float), nan=0.0)
        self._x = self.ad @ self._x + np.multiply.outer(self.bd, u)
        pos = self.x0 + self.cd @ self._x
        self.state.position = float(pos) if self.n is None else pos
        return self.state

    def measure(self) -> Any:
        return self.state.position

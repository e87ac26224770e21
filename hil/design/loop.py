"""The feedback loop L(s) = g · C(s) · Fn(s) · P(s) of a PID design, evaluated exactly.

C(s) = kp + ki/s + kd s/(1 + s T_f) (`hil.design.controller`; T_f = 0: the ideal derivative).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hil.design.controller import pid_response
from hil.design.freq import frequency_grid, unstable_closed_loop_poles
from hil.design.plant import DelayedPlant

#: Points per decade of the grids the loop analyses use.
ANALYSIS_PER_DECADE = 3000


def noise_filter(omega: np.ndarray, omega0: float, n: int) -> np.ndarray:
    """Fn(iω) = 1 / (1 + iω/(2 N ω0))²  (paper eq. 22)."""
    return 1.0 / (1.0 + 1j * np.asarray(omega) / (2.0 * n * omega0)) ** 2


@dataclass(frozen=True)
class Loop:
    """L(s) = gain · (kp + ki/s + kd s/(1 + s T_f)) · Fn(s) · P(s), Fn only if `filter_omega0`
    is set.

    Attributes
    ----------
    plant : DelayedPlant
    kp, ki, kd : float
    filter_omega0 : float or None
        ω0 of the measurement filter Fn; None leaves it out.
    filter_n : int
        N of Fn.
    gain : float
        A gain factor (the uncertain plant gain k / k_nom).
    derivative_tf : float
        T_f of the derivative filter (s); 0 is the ideal derivative.
    """

    plant: DelayedPlant
    kp: float
    ki: float
    kd: float
    filter_omega0: float | None = None
    filter_n: int = 5
    gain: float = 1.0
    derivative_tf: float = 0.0

    @property
    def n_integrators(self) -> int:
        return self.plant.n_integrators + (1 if self.ki > 0 else 0)

    def controller(self, omega: np.ndarray) -> np.ndarray:
        """C(iω)."""
        return pid_response(self.kp, self.ki, self.kd, self.derivative_tf,
                            np.asarray(omega, dtype=float))

    def rational(self, omega: np.ndarray) -> np.ndarray:
        """L(iω) without the delay."""
        out = self.gain * self.controller(omega) * self.plant.rational(omega)
        if self.filter_omega0 is not None:
            out = out * noise_filter(omega, self.filter_omega0, self.filter_n)
        return out

    def response(self, omega: np.ndarray, delay: float | None = None) -> np.ndarray:
        """L(iω) with the exact delay (the plant's, unless `delay` is given)."""
        tau = self.plant.delay if delay is None else delay
        w = np.asarray(omega, dtype=float)
        return self.rational(w) * np.exp(-1j * w * tau)

    def grid(self, per_decade: int = ANALYSIS_PER_DECADE) -> np.ndarray:
        extra = [self.filter_omega0 * 2 * self.filter_n] if self.filter_omega0 else []
        if self.ki > 0 and self.kp > 0:
            extra.append(self.ki / self.kp)
        if self.kd > 0 and self.kp > 0:
            extra.append(self.kp / self.kd)
        if self.kd > 0 and self.derivative_tf > 0:
            extra.append(1.0 / self.derivative_tf)
        w = frequency_grid(self.plant, per_decade)
        if extra:
            lo, hi = min(w[0], min(extra) / 1e3), max(w[-1], max(extra) * 1e3)
            w = np.geomspace(lo, hi, int(np.log10(hi / lo) * per_decade) + 1)
        return w

    def unstable_poles(self, delay: float | None = None) -> int:
        """Closed-loop right-half-plane poles (Nyquist count with the exact delay)."""
        return unstable_closed_loop_poles(lambda w: self.response(w, delay), self.n_integrators,
                                          self.plant.n_unstable, self.grid())

    def with_gain(self, gain: float) -> Loop:
        return replace(self, gain=gain)

    def sensitivity_peak(self, omega: np.ndarray | None = None) -> tuple[float, float]:
        """(max |S(iω)|, the frequency of the peak)."""
        w = self.grid() if omega is None else omega
        d = np.abs(1.0 + self.response(w))
        i = int(np.argmin(d))
        return float(1.0 / d[i]), float(w[i])


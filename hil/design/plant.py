"""The plant the design works on: a rational transfer function times an exact delay."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import control
import numpy as np

from hil.core.errors import DesignError

# Poles closer than this (relative to the plant's frequency scale) to the imaginary axis count
# as on it: exactly at the origin they are integrators, elsewhere they are rejected.
_AXIS_TOL = 1e-9


@dataclass(frozen=True)
class DelayedPlant:
    """P(s) = num(s) / den(s) · e^{−s·delay}; coefficients highest power first.

    The delay is applied exactly, as e^{−iωτ}, on every frequency response.

    Raises
    ------
    DesignError
        Empty, non-finite or all-zero coefficients, an improper plant, a negative delay,
        poles on the imaginary axis other than at the origin, or a reversed sign (negative at
        both low and high frequency).
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float = 0.0
    n_integrators: int = field(init=False)
    n_unstable: int = field(init=False)
    relative_degree: int = field(init=False)

    def __post_init__(self) -> None:
        num = _coefficients(self.num, "numerator")
        den = _coefficients(self.den, "denominator")
        if not (math.isfinite(self.delay) and self.delay >= 0):
            raise DesignError(f"delay must be a finite number >= 0 s, got {self.delay!r}")
        rel = (len(den) - 1) - (len(num) - 1)
        if rel < 1:
            raise DesignError(
                f"the plant must be strictly proper (denominator degree > numerator degree); "
                f"got num degree {len(num) - 1}, den degree {len(den) - 1}")
        # Integrators: trailing zero coefficients of the denominator.
        n_int = 0
        while den[len(den) - 1 - n_int] == 0.0:
            n_int += 1
        if num[-1] == 0.0:
            raise DesignError("the plant has a zero at s = 0 (a differentiator): not supported")
        rest = den[: len(den) - n_int]
        poles = np.roots(rest) if len(rest) > 1 else np.array([])
        scale = max(1.0, float(np.max(np.abs(poles)))) if poles.size else 1.0
        on_axis = poles[np.abs(poles.real) <= _AXIS_TOL * scale]
        if on_axis.size:
            raise DesignError(
                f"the plant has pole(s) on the imaginary axis at {np.round(on_axis, 6).tolist()}"
                " (other than integrators at s = 0): not supported")
        # Sign: the design searches positive gains. Negative both at low frequency (num(0) over
        # den/s^n at 0) and at high frequency (leading coefficients) is a reversed plant.
        if num[-1] / rest[-1] < 0 and num[0] / den[0] < 0:
            raise DesignError(
                "the plant has a negative gain: flip the sign of the input so that a positive "
                "control action moves the output up")
        object.__setattr__(self, "num", tuple(float(c) for c in num))
        object.__setattr__(self, "den", tuple(float(c) for c in den))
        object.__setattr__(self, "delay", float(self.delay))
        object.__setattr__(self, "n_integrators", n_int)
        object.__setattr__(self, "n_unstable", int(np.sum(poles.real > 0)))
        object.__setattr__(self, "relative_degree", rel)

    @property
    def tf(self) -> control.TransferFunction:
        """The rational part as a python-control transfer function (delay not included)."""
        return control.tf(list(self.num), list(self.den))

    def rational(self, omega: np.ndarray) -> np.ndarray:
        """num(iω)/den(iω): the frequency response without the delay."""
        s = 1j * np.asarray(omega, dtype=float)
        return np.polyval(self.num, s) / np.polyval(self.den, s)

    def freqresp(self, omega: np.ndarray) -> np.ndarray:
        """P(iω) including the exact delay e^{−iωτ}."""
        omega = np.asarray(omega, dtype=float)
        return self.rational(omega) * np.exp(-1j * omega * self.delay)

    def with_delay(self, delay: float) -> DelayedPlant:
        return DelayedPlant(self.num, self.den, delay)

    def scaled(self, gain: float) -> DelayedPlant:
        return DelayedPlant(tuple(gain * c for c in self.num), self.den, self.delay)

    def corner_frequencies(self) -> np.ndarray:
        """Magnitudes of the non-zero poles and zeros, and 1/delay: the frequency scales."""
        rest = np.trim_zeros(np.asarray(self.den), "b")
        roots = [np.abs(np.roots(rest)), np.abs(np.roots(self.num))]
        out = np.concatenate([r[r > 0] for r in roots])
        if self.delay > 0:
            out = np.append(out, 1.0 / self.delay)
        return out

    def resonances(self, max_damping: float = 0.7) -> np.ndarray:
        """Magnitudes of the complex poles and zeros with damping below `max_damping`: where
        the frequency response turns fast and grids need more points."""
        rest = np.trim_zeros(np.asarray(self.den), "b")
        roots = np.concatenate([np.roots(rest), np.roots(self.num)])
        roots = roots[(roots.imag > 0) & (np.abs(roots) > 0)]
        damping = -roots.real / np.abs(roots)
        return np.abs(roots[damping < max_damping])

    def phase_crossover(self) -> float | None:
        """Lowest frequency where the phase of P(iω) reaches −180°, or None if it never does."""
        corners = self.corner_frequencies()
        lo = 1e-4 * (corners.min() if corners.size else 1.0)
        hi = 1e4 * (corners.max() if corners.size else 1.0)
        w = np.logspace(math.log10(lo), math.log10(hi), 20000)
        phase = np.unwrap(np.angle(self.freqresp(w)))
        # The first downward crossing of −180° (a double integrator starts on it: no crossing).
        idx = np.nonzero((phase[:-1] > -math.pi) & (phase[1:] <= -math.pi))[0]
        if not idx.size:
            return None
        return float(w[idx[0] + 1])


def _coefficients(values: Sequence[float], what: str) -> np.ndarray:
    try:
        arr = np.atleast_1d(np.asarray(values, dtype=float))
    except (TypeError, ValueError):
        raise DesignError(f"{what} coefficients must be numbers, got {values!r}") from None
    if arr.ndim != 1 or arr.size == 0:
        raise DesignError(f"{what} coefficients must be a non-empty list, got {values!r}")
    if not np.all(np.isfinite(arr)):
        raise DesignError(f"{what} coefficients must be finite, got {arr.tolist()}")
    arr = np.trim_zeros(arr, "f")
    if arr.size == 0:
        raise DesignError(f"{what} coefficients are all zero")
    return arr

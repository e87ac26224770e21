"""Frequency grids, local minima and the Nyquist stability count with an exact delay."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize_scalar

from hil.core.errors import DesignError
from hil.design.plant import DelayedPlant


def frequency_grid(plant: DelayedPlant, per_decade: int = 1000, extra: float | None = None,
                   span: float = 1e3) -> np.ndarray:
    """A log grid covering the plant's frequency scales `span` times above and below.

    Parameters
    ----------
    plant : DelayedPlant
    per_decade : int
        Points per decade.
    extra : float, optional
        Another frequency scale to cover (e.g. the phase crossover).
    span : float
        Factor below the lowest and above the highest scale.
    """
    scales = list(plant.corner_frequencies())
    if extra:
        scales.append(extra)
    if not scales:
        scales = [1.0]
    lo = math.log10(min(scales) / span)
    hi = math.log10(max(scales) * span)
    w = np.logspace(lo, hi, int(math.ceil((hi - lo) * per_decade)) + 1)
    # Ten times denser within a factor 1.5 of lightly damped poles and zeros.
    dense = [np.geomspace(f / 1.5, f * 1.5, int(math.log10(2.25) * per_decade * 10) + 1)
             for f in plant.resonances()]
    return np.unique(np.concatenate([w, *dense])) if dense else w


def local_minima(values: np.ndarray) -> np.ndarray:
    """Indices of interior local minima of a sampled curve (plateaus count once)."""
    v = np.asarray(values)
    inner = np.nonzero((v[1:-1] < v[:-2]) & (v[1:-1] <= v[2:]))[0] + 1
    return inner


def refine_minimum(f: Callable[[float], float], omega: np.ndarray, i: int) -> tuple[float, float]:
    """Minimise f(ω) between the grid neighbours of index i; returns (ω*, f(ω*))."""
    lo = math.log(omega[max(i - 1, 0)])
    hi = math.log(omega[min(i + 1, len(omega) - 1)])
    res = minimize_scalar(lambda x: f(math.exp(x)), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-12})
    best_w, best_f = math.exp(res.x), float(res.fun)
    grid_f = f(float(omega[i]))
    if grid_f < best_f:
        return float(omega[i]), grid_f
    return best_w, best_f


def winding_counts(g: np.ndarray, n_integrators: int, n_unstable_open: int) -> np.ndarray:
    """Closed-loop RHP pole counts for rows of 1 + L(iω) on one grid (no refinement).

    The fast form of `unstable_closed_loop_poles` for the search: it trusts the grid.
    """
    arg = np.unwrap(np.angle(g), axis=1)
    return np.rint(n_unstable_open - _winding(arg[:, 0], arg[:, -1], n_integrators)
                   / (2.0 * math.pi)).astype(int)


def _winding(start: np.ndarray | float, end: np.ndarray | float, n_integrators: int):
    """Winding of 1 + L round the origin along the whole contour, from the unwrapped phase at
    the first (ε) and last grid points.

    The negative half mirrors the positive one (conjugate symmetry), and the indentation turns
    the phase from −start to start, by 2·start + 2πk with k the integer that makes it ≈ −nπ
    (L ~ c/s^n there); so the total is 2·end + 2πk, whichever branch `start` landed on.
    """
    k = np.round((-n_integrators * math.pi - 2.0 * np.asarray(start)) / (2.0 * math.pi))
    return 2.0 * np.asarray(end) + 2.0 * math.pi * k


def unstable_closed_loop_poles(loop: Callable[[np.ndarray], np.ndarray], n_integrators: int,
                               n_unstable_open: int, omega: np.ndarray) -> int:
    """Closed-loop poles in the open right half-plane of 1 + L(s) = 0, by the Nyquist criterion.

    The contour runs up the imaginary axis, around the `n_integrators` poles at s = 0 by a small
    right-hand indentation (where L ~ c/s^n turns by −nπ), and closes through a large right
    half-circle where L → 0 (the loop must be strictly proper; a delay keeps |e^{−sτ}| <= 1
    there). By conjugate symmetry the winding is 2·Δarg(1 + L(iω)) over ω ∈ (ε, ∞) − nπ, and
    Z = P − winding / 2π (see `_winding` for the branch of the phase at ε).

    Parameters
    ----------
    loop : callable
        ω ↦ L(iω), exact delay included.
    n_integrators, n_unstable_open : int
        Poles of L at s = 0 and in the open right half-plane.
    omega : ndarray
        Increasing grid from ε (where |L| >> 1 if n_integrators > 0) to where |L| << 1.
    """
    w = np.asarray(omega, dtype=float)
    for _ in range(6):
        g = 1.0 + loop(w)
        if np.any(np.abs(g) == 0.0):
            raise DesignError("the loop passes through −1: the closed loop is marginally stable")
        arg = np.unwrap(np.angle(g))
        step = np.abs(np.diff(arg))
        if step.max() < 0.5:
            break
        # Refine where the phase of 1 + L moves fast (close passes by the origin).
        fast = np.nonzero(step >= 0.5)[0]
        mids = np.sqrt(w[fast] * w[fast + 1])
        extra = [np.geomspace(w[i], w[i + 1], 34)[1:-1] for i in fast]
        w = np.unique(np.concatenate([w, mids, *extra]))
    else:
        raise DesignError("the Nyquist curve could not be resolved (it passes too close to −1)")
    tail = np.abs(loop(w[-len(w) // 50:]))
    if tail.max() >= 0.5:
        raise DesignError("the loop gain does not roll off within the frequency grid")
    z = n_unstable_open - float(_winding(arg[0], arg[-1], n_integrators)) / (2.0 * math.pi)
    z_int = int(round(z))
    if abs(z - z_int) > 0.05:
        raise DesignError(f"the Nyquist count did not come out an integer ({z:.3f})")
    return z_int

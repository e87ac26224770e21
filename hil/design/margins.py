"""Classical margins of the loop with its exact delay, and the exact delay margin.

- Gain margin: 1/|L| at the phase crossovers (arg L = −180°) where |L| < 1: the factor by which
  the gain may grow (the smallest one). A loop whose phase never reaches −180° has none (inf).
- Phase margin: 180° + arg L at the gain crossovers (|L| = 1); the smallest one, and its
  crossover frequency.
- Delay margin: the largest total loop delay τ* such that the loop is stable for every delay in
  [0, τ*). |L| does not depend on the delay, so the closed loop can only reach the imaginary
  axis at a gain crossover ω_c, at the delays τ = (φ0 + 2πm)/ω_c, φ0 = π + arg L0(iω_c) in
  [0, 2π), L0 the delay-free loop. If L0 closes stably, τ* is the smallest of them; otherwise 0.
  Computed at the nominal gain and at every gain factor of the uncertainty range (a grid plus
  both ends); the smallest is reported with the gain that gives it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import brentq

from hil.design.loop import Loop


@dataclass(frozen=True)
class Margins:
    """Margins of one loop (gain factors are ratios, not dB; delays in s).

    Attributes
    ----------
    gain : float
        Upper gain margin (inf if the phase never crosses −180° with |L| < 1).
    gain_db : float
    gain_lower : float
        Lower gain margin (< 1) from crossings with |L| > 1, or 0 if there is none.
    phase_crossover_rad_s : float
        Frequency of the gain-margin crossing (nan if none).
    phase_deg : float
        Smallest phase margin, degrees.
    crossover_rad_s : float
        The gain crossover of that phase margin.
    crossovers_rad_s : tuple of float
        All gain crossovers.
    delay_margin_s : float
        Largest total loop delay stable at the nominal gain.
    delay_margin_excess_s : float
        delay_margin_s minus the plant's own delay.
    delay_margin_worst_gain_s : float
        Smallest delay margin over the gain range.
    worst_gain : float
        The gain factor k/k_nom where that happens.
    gain_range : tuple of float
        The gain factors searched (min, max).
    """

    gain: float
    gain_db: float
    gain_lower: float
    phase_crossover_rad_s: float
    phase_deg: float
    crossover_rad_s: float
    crossovers_rad_s: tuple[float, ...]
    delay_margin_s: float
    delay_margin_excess_s: float
    delay_margin_worst_gain_s: float
    worst_gain: float
    gain_range: tuple[float, float]

    def to_dict(self) -> dict:
        return asdict(self)


def gain_crossovers(loop: Loop, omega: np.ndarray) -> list[float]:
    """Frequencies where |L(iω)| = 1, refined by root finding on log|L|."""
    mag = np.log(np.abs(loop.rational(omega)))

    def f(logw: float) -> float:
        return float(np.log(np.abs(loop.rational(np.array([math.exp(logw)]))[0])))

    return _sign_changes(f, omega, mag)


def _sign_changes(f, omega: np.ndarray, values: np.ndarray) -> list[float]:
    """Roots of f(log ω) between grid points where `values` (= f on the grid) changes sign."""
    out = []
    for i in np.nonzero(values[:-1] * values[1:] <= 0)[0]:
        if values[i] == 0:
            if not out or out[-1] != omega[i]:
                out.append(float(omega[i]))
            continue
        if values[i + 1] == 0:
            continue  # taken as values[i] == 0 on the next step
        out.append(math.exp(brentq(f, math.log(omega[i]), math.log(omega[i + 1]), xtol=1e-14)))
    return out


def phase_crossovers(loop: Loop, omega: np.ndarray) -> list[float]:
    """Frequencies where arg L(iω) = −180° (mod 360°), with the delay."""
    val = loop.response(omega)

    def f(logw: float) -> float:
        v = loop.response(np.array([math.exp(logw)]))[0]
        return float(v.imag / abs(v))

    # Only sign changes of Im L with Re L < 0 at both ends (not the crossings of the +real axis).
    keep = (val.real < 0) & np.concatenate([val.real[1:] < 0, [False]])
    im = val.imag / np.abs(val)
    out = []
    for i in np.nonzero(keep)[0]:
        if im[i] == 0:
            out.append(float(omega[i]))
        elif im[i] * im[i + 1] < 0:
            out.append(math.exp(brentq(f, math.log(omega[i]), math.log(omega[i + 1]),
                                       xtol=1e-14)))
    return out


def delay_margin(loop: Loop, omega: np.ndarray | None = None) -> float:
    """Largest total delay τ* with the loop stable for all delays in [0, τ*) (s)."""
    w = loop.grid() if omega is None else omega
    if loop.unstable_poles(delay=0.0):
        return 0.0
    best = math.inf
    for wc in gain_crossovers(loop, w):
        phi0 = (math.pi + float(np.angle(loop.rational(np.array([wc]))[0]))) % (2 * math.pi)
        best = min(best, phi0 / wc)
    return best


def compute_margins(loop: Loop, gain_range: tuple[float, float] = (1.0, 1.0),
                    n_gains: int = 41) -> Margins:
    """Margins at the nominal gain, and the delay margin over `gain_range` (k / k_nom)."""
    w = loop.grid()
    pcs = phase_crossovers(loop, w)
    mags = [abs(loop.response(np.array([v]))[0]) for v in pcs]
    upper = [(1.0 / m, v) for m, v in zip(mags, pcs, strict=True) if m < 1.0]
    lower = [1.0 / m for m in mags if m > 1.0]
    gm, w_pc = (float(v) for v in min(upper)) if upper else (math.inf, math.nan)
    gcs = gain_crossovers(loop, w)
    pms = [(math.degrees((math.pi + float(np.angle(loop.response(np.array([v]))[0])))
                         % (2 * math.pi)), v) for v in gcs]
    pms = [(p - 360.0 if p > 180.0 else p, v) for p, v in pms]
    pm, w_c = min(pms) if pms else (math.inf, math.nan)
    dm = delay_margin(loop, w)
    lo, hi = min(gain_range), max(gain_range)
    gains = np.unique(np.concatenate([np.linspace(lo, hi, n_gains), [1.0]]))
    worst, worst_g = dm, 1.0
    for g in gains:
        d = delay_margin(loop.with_gain(float(g)), w)
        if d < worst:
            worst, worst_g = d, float(g)
    return Margins(
        gain=gm, gain_db=20 * math.log10(gm) if math.isfinite(gm) else math.inf,
        gain_lower=max(lower) if lower else 0.0, phase_crossover_rad_s=w_pc,
        phase_deg=pm, crossover_rad_s=w_c, crossovers_rad_s=tuple(gcs),
        delay_margin_s=dm, delay_margin_excess_s=dm - loop.plant.delay,
        delay_margin_worst_gain_s=worst, worst_gain=worst_g, gain_range=(lo, hi),
    )

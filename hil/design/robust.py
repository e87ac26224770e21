"""Robust stability under the multiplicative uncertainty of gain and delay (paper eqs. 16–20).

The perturbed plant is P = k e^{−sθ} P_nom, with the gain factor k in [k_lo, k_hi] (k / k_nom
over the operating region) and the delay change θ. Which delay the bound is measured from the
paper leaves open:

- ``excess`` (default): P_nom already holds τ_nom, so θ = τ − τ_nom ∈ [τ_min − τ_nom,
  τ_max − τ_nom]; the exact relation P_τ/P_nom = k e^{−iω(τ − τ_nom)}.
- ``total``: θ ∈ [0, τ_max], as the paper writes it (0 < τ < τ_max), i.e. measured from 0.

The bound ℓ(ω) = max over the box of |k e^{−iωθ} − 1| is computed exactly: |k e^{−iφ} − 1|² =
k² − 2k cos φ + 1 is convex in k (extremes at the ends) and decreasing in cos φ, and over
φ ∈ [ωθ_lo, ωθ_hi] cos φ is smallest at −1 if the interval holds an odd multiple of π, else at
an end.

W_U (eq. 20, a second-order lead) is fitted to ℓ by least squares on log-magnitudes around the
corner, then scaled up by the largest ratio ℓ/|W_U| on a dense grid (200,001 points over nine
decades, plus a relative 1e-6): a plain least-squares fit under-covers. ||W_U T||∞ < 1 is then
the sufficient condition of eq. 16.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from scipy.optimize import least_squares

from hil.core.errors import DesignError
from hil.design.loop import Loop

UncertaintyDelay = Literal["excess", "total"]
UNCERTAINTY_DELAYS: tuple[str, ...] = ("excess", "total")


@dataclass(frozen=True)
class LeadWeight:
    """W_U(s) = k_w (s²/ω_z² + 2ξ_z s/ω_z + 1) / (s²/ω_p² + 2ξ_p s/ω_p + 1)."""

    k_w: float
    omega_z: float
    xi_z: float
    omega_p: float
    xi_p: float

    def response(self, omega: np.ndarray) -> np.ndarray:
        s = 1j * np.asarray(omega, dtype=float)
        num = (s / self.omega_z) ** 2 + 2 * self.xi_z * s / self.omega_z + 1
        den = (s / self.omega_p) ** 2 + 2 * self.xi_p * s / self.omega_p + 1
        return self.k_w * num / den

    @property
    def num(self) -> list[float]:
        return [self.k_w / self.omega_z**2, 2 * self.k_w * self.xi_z / self.omega_z, self.k_w]

    @property
    def den(self) -> list[float]:
        return [1 / self.omega_p**2, 2 * self.xi_p / self.omega_p, 1.0]


@dataclass(frozen=True)
class RobustCheck:
    """The small-gain test for one reading of the delay bound.

    Attributes
    ----------
    uncertainty_delay : str
        "excess" or "total".
    theta_range : tuple of float
        The delay change θ covered (s).
    gain_range : tuple of float
        The gain factors k covered.
    weight : LeadWeight
        The covering W_U (after scaling).
    cover_scale : float
        Factor the least-squares fit had to be multiplied by to cover (>= 1 if it under-covered).
    peak_wu_t : float
        ||W_U T||∞.
    peak_frequency_rad_s : float
    holds : bool
        peak_wu_t < 1.
    """

    uncertainty_delay: str
    theta_range: tuple[float, float]
    gain_range: tuple[float, float]
    weight: LeadWeight
    cover_scale: float
    peak_wu_t: float
    peak_frequency_rad_s: float
    holds: bool

    def to_dict(self) -> dict:
        return asdict(self)


def theta_range(mode: str, tau_nom: float, tau_min: float, tau_max: float) -> tuple[float, float]:
    """The delay changes θ the weight must cover, for one reading of the paper's bound."""
    if mode == "excess":
        return (min(tau_min - tau_nom, 0.0), max(tau_max - tau_nom, 0.0))
    if mode == "total":
        return (0.0, tau_max)
    raise DesignError(f"uncertainty_delay must be one of {UNCERTAINTY_DELAYS}, got {mode!r}")


def uncertainty_bound(omega: np.ndarray, gain_range: tuple[float, float],
                      thetas: tuple[float, float]) -> np.ndarray:
    """ℓ(ω) = max |k e^{−iωθ} − 1| over k in gain_range, θ in thetas (exact)."""
    w = np.asarray(omega, dtype=float)
    a, b = w * thetas[0], w * thetas[1]
    # Does [a, b] contain an odd multiple of π?
    m = np.ceil((a - math.pi) / (2 * math.pi))
    hits = (2 * m + 1) * math.pi <= b
    cmin = np.where(hits, -1.0, np.minimum(np.cos(a), np.cos(b)))
    out = np.zeros_like(w)
    for k in gain_range:
        out = np.maximum(out, np.sqrt(np.maximum(k * k - 2 * k * cmin + 1, 0.0)))
    return out


def fit_lead_weight(gain_range: tuple[float, float], thetas: tuple[float, float],
                    omega: np.ndarray | None = None) -> tuple[LeadWeight, float]:
    """Least-squares W_U, scaled to cover ℓ on a dense grid; returns (weight, scale)."""
    span = max(abs(thetas[0]), abs(thetas[1]))
    if span <= 0:
        raise DesignError("the delay range is empty: nothing for W_U to cover")
    w_fit = np.geomspace(0.01 / span, 100 / span, 400)
    target = uncertainty_bound(w_fit, gain_range, thetas)
    low = float(target[0])
    high = float(np.max(target))
    if low <= 0:
        low = 1e-3

    def resid(x: np.ndarray) -> np.ndarray:
        wz, xz, wp, xp = np.exp(x)
        wu = LeadWeight(low, wz, xz, wp, xp)
        return np.log(np.abs(wu.response(w_fit))) - np.log(target)

    wz0 = 1.0 / span * low
    x0 = np.log([wz0, 0.7, wz0 * math.sqrt(high / low), 0.7])
    res = least_squares(resid, x0, bounds=(np.log([1e-6 / span, 0.05, 1e-6 / span, 0.05]),
                                           np.log([1e6 / span, 5.0, 1e6 / span, 5.0])))
    wz, xz, wp, xp = (float(v) for v in np.exp(res.x))
    fitted = LeadWeight(low, wz, xz, wp, xp)
    dense = np.geomspace(1e-4 / span, 1e5 / span, 200001) if omega is None else omega
    # A relative 1e-6 on top: coverage must not hinge on rounding between grid points.
    scale = float(np.max(uncertainty_bound(dense, gain_range, thetas)
                         / np.abs(fitted.response(dense)))) * (1.0 + 1e-6)
    return LeadWeight(low * scale, wz, xz, wp, xp), scale


def robust_check(loop: Loop, mode: str, tau_nom: float, tau_min: float, tau_max: float,
                 gain_range: tuple[float, float]) -> RobustCheck:
    """||W_U T||∞ for the loop, W_U covering the gain range and the delay range of `mode`."""
    thetas = theta_range(mode, tau_nom, tau_min, tau_max)
    weight, scale = fit_lead_weight(gain_range, thetas)
    w = loop.grid()
    lw = loop.response(w)
    t = lw / (1.0 + lw)
    mag = np.abs(weight.response(w) * t)
    i = int(np.argmax(mag))
    return RobustCheck(uncertainty_delay=mode, theta_range=thetas,
                       gain_range=(float(min(gain_range)), float(max(gain_range))),
                       weight=weight, cover_scale=scale, peak_wu_t=float(mag[i]),
                       peak_frequency_rad_s=float(w[i]), holds=bool(mag[i] < 1.0))


def exact_robust_stability(loop: Loop, tau_max: float, gain_range: tuple[float, float],
                           n_gains: int = 41) -> tuple[bool, float, float]:
    """Is the loop stable for every gain in the range and every total delay in [0, tau_max]?

    Returns (holds, smallest delay margin over the gains, the gain where it is smallest).
    """
    from hil.design.margins import delay_margin

    w = loop.grid()
    worst, worst_g = math.inf, 1.0
    for g in np.unique(np.concatenate([np.linspace(min(gain_range), max(gain_range), n_gains),
                                       [1.0]])):
        d = delay_margin(loop.with_gain(float(g)), w)
        if d < worst:
            worst, worst_g = d, float(g)
    return bool(worst > tau_max), worst, worst_g

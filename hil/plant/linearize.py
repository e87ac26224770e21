"""Linearisation of the valve–cylinder model (paper eqs. 2–8 and 11–13).

The orifice equation (paper eq. 1)

    Q_L = z K sqrt(½ (P_S − sign(z) P_L))

is linearised at an operating point (z, P_L) into Q_L ≈ C_q z − C_qp P_L with

    C_q  =  ∂Q_L/∂z  = K sqrt(½ (P_S − sign(z) P_L))                    (eq. 3)
    C_qp = −∂Q_L/∂P_L = |z| K / (4 sqrt(½ (P_S − sign(z) P_L)))        (eq. 4)

With linear friction σ_lin the transfer function from the opening z to the position x is

    x/z = k / (s (s²/ω_n² + 2ξ s/ω_n + 1)) = b0 / (s (s² + a1 s + a0))

    D = σ_lin C_qp + Ā²,  k = C_q Ā / D,  ω_n = sqrt(4 E D / (m V_t)),
    ξ = (C_qp m + σ_lin V_t / (4E)) / D · ω_n / 2                       (eqs. 11–13)

and b0 = k ω_n², a1 = 2ξω_n, a0 = ω_n² (eq. 8 with the delay left out: the design adds it).

The nominal coefficients are the integral means of C_q and C_qp over z ∈ (−1, 1) and
P_L ∈ (−0.95 P_S, 0.95 P_S) (paper Section II.B; C_qp grows without bound as P_L → P_S). Both
integrands are even under (z, P_L) → (−z, −P_L) and C_q does not depend on |z|, so the means
have closed forms (checked against a numerical double integral in the tests):

    mean C_q  = K/√2 · mean_u sqrt(u),         u = P_S − P_L ∈ ((1−a) P_S, (1+a) P_S)
    mean C_qp = K/(4/√2) · mean|z| · mean_u u^(-1/2),  mean|z| = z_max / 2

The deviations of k, ω_n and ξ from their nominal values are maxima over a dense (z, P_L) grid
of the same region.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from hil.core.errors import ConfigError
from hil.plant.params import HydraulicParams

#: The paper's load-pressure range: integrate and evaluate up to 95 % of P_S.
PRESSURE_FRACTION = 0.95


def orifice_flow(z: Any, load_pressure: Any, params: HydraulicParams) -> Any:
    """Q_L(z, P_L) of the orifice equation (m³/s); z normalised, P_L in Pa."""
    z = np.asarray(z, dtype=float)
    root = np.sqrt(np.maximum(0.5 * (params.supply_pressure - np.sign(z) * load_pressure), 0.0))
    return z * params.flow_coefficient * root


def flow_gain(z: Any, load_pressure: Any, params: HydraulicParams) -> Any:
    """C_q(z, P_L) = ∂Q_L/∂z (m³/s per unit opening), paper eq. 3."""
    z = np.asarray(z, dtype=float)
    return params.flow_coefficient * np.sqrt(
        0.5 * (params.supply_pressure - np.sign(z) * load_pressure))


def flow_pressure_coefficient(z: Any, load_pressure: Any, params: HydraulicParams) -> Any:
    """C_qp(z, P_L) = −∂Q_L/∂P_L (m³/(s Pa)), paper eq. 4."""
    z = np.asarray(z, dtype=float)
    root = np.sqrt(0.5 * (params.supply_pressure - np.sign(z) * load_pressure))
    return np.abs(z) * params.flow_coefficient / (4.0 * root)


def pole_pair(cq: Any, cqp: Any, params: HydraulicParams) -> tuple[Any, Any, Any]:
    """Gain k (steady velocity per unit opening, m/s), ω_n (rad/s) and ξ for given C_q, C_qp.

    Paper eqs. 11–13; accepts arrays.
    """
    p = params
    a = p.mean_area
    d = p.sigma_lin * np.asarray(cqp, dtype=float) + a * a
    k = np.asarray(cq, dtype=float) * a / d
    wn = np.sqrt(4.0 * p.bulk_modulus * d / (p.mass * p.total_volume))
    zeta = (cqp * p.mass + p.sigma_lin * p.total_volume / (4.0 * p.bulk_modulus)) / d * wn / 2.0
    return k, wn, zeta


@dataclass(frozen=True)
class Linearisation:
    """The nominal linear plant x/z = b0 / (s (s² + a1 s + a0)) and its spread.

    Attributes
    ----------
    cq_nom, cqp_nom : float
        Integral means of C_q and C_qp over the operating region.
    k, wn, zeta : float
        Nominal gain, natural frequency (rad/s) and damping of the pole pair.
    b0, a1, a0 : float
        Polynomial coefficients of P_nom without its delay.
    dev_k, dev_wn, dev_zeta : float
        Maximum relative deviation max |p − p_nom| / p_nom over the region (fractions).
    k_ratio_min, k_ratio_max : float
        Smallest and largest k / k_nom over the region: the gain-uncertainty range.
    wn_ratio_min, wn_ratio_max, zeta_ratio_min, zeta_ratio_max : float
        The same for ω_n and ξ.
    pressure_fraction, z_max : float
        The region: |P_L| < pressure_fraction · P_S, |z| < z_max.
    """

    cq_nom: float
    cqp_nom: float
    k: float
    wn: float
    zeta: float
    b0: float
    a1: float
    a0: float
    dev_k: float
    dev_wn: float
    dev_zeta: float
    k_ratio_min: float
    k_ratio_max: float
    wn_ratio_min: float
    wn_ratio_max: float
    zeta_ratio_min: float
    zeta_ratio_max: float
    pressure_fraction: float
    z_max: float

    @property
    def num(self) -> list[float]:
        """Numerator of x/z, highest power first."""
        return [self.b0]

    @property
    def den(self) -> list[float]:
        """Denominator of x/z, highest power first: s³ + a1 s² + a0 s."""
        return [1.0, self.a1, self.a0, 0.0]

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def nominal_coefficients(params: HydraulicParams, pressure_fraction: float = PRESSURE_FRACTION,
                         z_max: float = 1.0) -> tuple[float, float]:
    """Integral means (C_q,nom, C_qp,nom) over |z| < z_max, |P_L| < pressure_fraction · P_S."""
    _check_region(pressure_fraction, z_max)
    ps, kf = params.supply_pressure, params.flow_coefficient
    lo, hi = (1.0 - pressure_fraction) * ps, (1.0 + pressure_fraction) * ps
    width = hi - lo
    mean_sqrt_u = (2.0 / 3.0) * (hi**1.5 - lo**1.5) / width
    mean_inv_sqrt_u = 2.0 * (math.sqrt(hi) - math.sqrt(lo)) / width
    cq = kf / math.sqrt(2.0) * mean_sqrt_u
    cqp = kf * math.sqrt(2.0) / 4.0 * (z_max / 2.0) * mean_inv_sqrt_u
    return cq, cqp


def linearize(params: HydraulicParams, pressure_fraction: float = PRESSURE_FRACTION,
              z_max: float = 1.0, grid: int = 2001) -> Linearisation:
    """Nominal plant coefficients and the spread of k, ω_n, ξ over the operating region.

    Parameters
    ----------
    params : HydraulicParams
    pressure_fraction : float
        The load-pressure range is |P_L| < pressure_fraction · P_S (paper: 0.95).
    z_max : float
        The opening range is |z| < z_max (paper: 1).
    grid : int
        Points per axis of the (z, P_L) grid the deviations are maximised over.
    """
    _check_region(pressure_fraction, z_max)
    if int(grid) != grid or grid < 3:
        raise ConfigError(f"grid must be an integer >= 3, got {grid!r}")
    cq_nom, cqp_nom = nominal_coefficients(params, pressure_fraction, z_max)
    k0, wn0, zeta0 = (float(v) for v in pole_pair(cq_nom, cqp_nom, params))

    # The region is symmetric under (z, P_L) -> (-z, -P_L), with C_q, C_qp invariant: the half
    # z >= 0 gives the same extremes. z = 0 itself is included (C_qp = 0 there, the closed valve).
    z = np.linspace(0.0, z_max, (int(grid) + 1) // 2)
    pl = np.linspace(-pressure_fraction, pressure_fraction, int(grid)) * params.supply_pressure
    zz, pp = np.meshgrid(z, pl, indexing="ij")
    # sign(0) = 0 would evaluate C_q at P_L = 0 only; the closed valve is the limit z -> 0+.
    cq = params.flow_coefficient * np.sqrt(0.5 * (params.supply_pressure - pp))
    cqp = flow_pressure_coefficient(zz, pp, params)
    k, wn, zeta = pole_pair(cq, cqp, params)
    rk, rw, rz = k / k0, wn / wn0, zeta / zeta0

    def dev(r: np.ndarray) -> float:
        return float(np.max(np.abs(r - 1.0)))

    return Linearisation(
        cq_nom=cq_nom, cqp_nom=cqp_nom, k=k0, wn=wn0, zeta=zeta0,
        b0=k0 * wn0**2, a1=2.0 * zeta0 * wn0, a0=wn0**2,
        dev_k=dev(rk), dev_wn=dev(rw), dev_zeta=dev(rz),
        k_ratio_min=float(rk.min()), k_ratio_max=float(rk.max()),
        wn_ratio_min=float(rw.min()), wn_ratio_max=float(rw.max()),
        zeta_ratio_min=float(rz.min()), zeta_ratio_max=float(rz.max()),
        pressure_fraction=float(pressure_fraction), z_max=float(z_max),
    )


def _check_region(pressure_fraction: float, z_max: float) -> None:
    if not 0.0 < pressure_fraction < 1.0:
        raise ConfigError(f"pressure_fraction must be in (0, 1), got {pressure_fraction!r}")
    if not 0.0 < z_max <= 1.0:
        raise ConfigError(f"z_max must be in (0, 1], got {z_max!r}")

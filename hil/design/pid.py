"""Maximise the integral gain under the robustness constraint |1 + C(iω)P(iω)| >= 1/Ms.

Åström & Hägglund, *Advanced PID Control* (2006), and Panagopoulos, Åström & Hägglund, *Design of
PID controllers based on constrained optimisation* (IEE Proc. 2002); paper eq. 15.

For fixed (kp, kd), with C(iω) = kp + i(kd ω − ki/ω), A = 1 + (kp + i kd ω) P and B = −iP/ω,

    |1 + C P|² = |B|² ki² + 2 Re(A B̄) ki + |A|² − r²  >=  0,      r = 1/Ms,

is a convex quadratic in ki at each ω. If |A| >= r at every ω (the PD loop alone meets the
constraint), the admissible ki >= 0 that are connected to ki = 0 form [0, ki_max(kp, kd)] with
ki_max = min over ω of the smaller positive root (+∞ where there is none). Along that segment the
loop never crosses the r-circle, so it never passes through −1 and closed-loop stability cannot
change; the Nyquist count at the end confirms it.

ki_max(kp, kd) is maximised over (kp, kd): a coarse log grid over all candidates at once, then
Nelder–Mead from the best grid points, each evaluation taking the minimum over a fine grid with
parabolic interpolation at its local minima; the final gains are evaluated with the touching
frequencies refined by a bounded scalar minimisation, so they are not grid-limited.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from hil.design.freq import frequency_grid, local_minima, refine_minimum, unstable_closed_loop_poles
from hil.design.plant import DelayedPlant
from hil.errors import DesignError, InfeasibleDesignError

#: Points per decade of the grids of the coarse search, the local search and the final check.
COARSE_PER_DECADE = 150
FINE_PER_DECADE = 1000
CHECK_PER_DECADE = 4000


@dataclass(frozen=True)
class PidDesign:
    """Result of the ki maximisation.

    Attributes
    ----------
    kp, ki, kd : float
        Gains of C(s) = kp + ki/s + kd s.
    ms : float
        The Ms asked for.
    ms_achieved : float
        max |1/(1 + C P)| over frequency (≈ ms at the optimum, never above it by more than
        the optimiser's tolerance).
    tangency_rad_s : tuple of float
        Frequencies where the loop touches the r-circle (local minima of |1 + CP| within
        1e-3 of r), ascending.
    tangency_distance : tuple of float
        |1 + C P| at those frequencies.
    evaluations : int
        Evaluations of ki_max in the local search.
    """

    kp: float
    ki: float
    kd: float
    ms: float
    ms_achieved: float
    tangency_rad_s: tuple[float, ...]
    tangency_distance: tuple[float, ...]
    evaluations: int


def controller_response(kp: float, ki: float, kd: float, omega: np.ndarray) -> np.ndarray:
    """C(iω) = kp + ki/(iω) + i kd ω."""
    w = np.asarray(omega, dtype=float)
    return kp + 1j * (kd * w - ki / w)


def ki_limit(p: np.ndarray, omega: np.ndarray, kp: np.ndarray, kd: np.ndarray, r: float,
             refine: bool = False) -> np.ndarray:
    """ki_max(kp, kd) for arrays of candidates on the frequency grid (vectorised).

    Returns −1 where the PD loop alone violates the constraint (|A| < r at some ω) and +inf
    where no frequency limits ki. With `refine`, the minimum over ω is improved by parabolic
    interpolation (in log ω) through each grid minimum and its neighbours.
    """
    kp = np.atleast_1d(np.asarray(kp, dtype=float))[:, None]
    kd = np.atleast_1d(np.asarray(kd, dtype=float))[:, None]
    w = omega[None, :]
    a = 1.0 + (kp + 1j * kd * w) * p[None, :]
    b = -1j * p[None, :] / w
    bb = np.abs(b) ** 2
    ab = (a * np.conj(b)).real
    aa = np.abs(a) ** 2 - r * r
    disc = ab * ab - bb * aa
    ok = (disc >= 0.0) & (ab < 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        # Smaller root written as aa / (larger root · bb): no cancellation when aa → 0.
        root = np.where(ok, aa / (-ab + np.sqrt(np.where(ok, disc, 0.0))), np.inf)
    ki = root.min(axis=1)
    if refine:
        ki = np.array([_parabolic_min(np.log(omega), row, k) for row, k in zip(root, ki,
                                                                               strict=True)])
    infeasible = np.any(aa < 0.0, axis=1)
    return np.where(infeasible, -1.0, ki)


def _parabolic_min(x: np.ndarray, y: np.ndarray, ymin: float) -> float:
    if not math.isfinite(ymin):
        return ymin
    best = ymin
    for i in local_minima(y):
        if y[i] > ymin * 1.01:
            continue
        y0, y1, y2 = y[i - 1], y[i], y[i + 1]
        if not (math.isfinite(y0) and math.isfinite(y2)):
            continue
        c2, c1, c0 = np.polyfit(x[i - 1:i + 2] - x[i], [y0, y1, y2], 2)
        if c2 <= 0:
            continue
        best = min(best, c0 - c1 * c1 / (4.0 * c2))
    return best


def root_at(p_of_w, kp: float, kd: float, r: float, w: float) -> float:
    """The smaller positive root in ki at one frequency (+inf where there is none)."""
    p = complex(p_of_w(np.array([w]))[0])
    a = 1.0 + (kp + 1j * kd * w) * p
    b = -1j * p / w
    bb, ab, aa = abs(b) ** 2, (a * b.conjugate()).real, abs(a) ** 2 - r * r
    disc = ab * ab - bb * aa
    if disc < 0 or ab >= 0:
        return math.inf
    return aa / (-ab + math.sqrt(disc))


def design_pid(plant: DelayedPlant, ms: float = 1.1, *, pi_only: bool = False,
               kd_max: float | None = None) -> PidDesign:
    """Maximise ki subject to max |S(iω)| <= ms for C(s) = kp + ki/s + kd s.

    Parameters
    ----------
    plant : DelayedPlant
    ms : float
        Maximum sensitivity, > 1 (r = 1/ms).
    pi_only : bool
        Design a PI controller (kd = 0).
    kd_max : float, optional
        Upper bound on kd (>= 0; 0 is the same as `pi_only`).

    Raises
    ------
    DesignError
        ms <= 1, a plant the method cannot handle (relative degree 1 with derivative action), a
        negative kd_max, or an unbounded problem.
    InfeasibleDesignError
        No gains meet the constraint, or the best ones do not stabilise the loop.
    """
    if not (isinstance(ms, int | float) and math.isfinite(ms) and ms > 1.0):
        raise DesignError(f"ms must be a number > 1, got {ms!r}")
    if kd_max is not None:
        if not (math.isfinite(kd_max) and kd_max >= 0):
            raise DesignError(f"kd_max must be a number >= 0, got {kd_max!r}")
        if kd_max == 0:
            pi_only = True
    if not pi_only and plant.relative_degree < 2:
        raise DesignError(
            "a PID loop on a plant of relative degree 1 is not strictly proper (kd s · P does "
            "not roll off): use a PI controller (--pi) or add the actuator lag to the plant")
    r = 1.0 / ms

    w_ref = plant.phase_crossover()
    scales = plant.corner_frequencies()
    if w_ref is None:
        w_ref = float(np.exp(np.mean(np.log(scales)))) if scales.size else 1.0
    kp_scale = 1.0 / abs(complex(plant.freqresp(np.array([w_ref]))[0]))
    kd_scale = kp_scale / w_ref

    coarse = frequency_grid(plant, COARSE_PER_DECADE, extra=w_ref)
    fine = frequency_grid(plant, FINE_PER_DECADE, extra=w_ref)
    p_coarse, p_fine = plant.freqresp(coarse), plant.freqresp(fine)

    kp_grid = kp_scale * np.logspace(-4, 1, 61)
    if pi_only:
        kd_grid = np.array([0.0])
    else:
        kd_grid = np.concatenate([[0.0], kd_scale * np.logspace(-4, 1, 41)])
        if kd_max is not None:
            kd_grid = np.unique(np.append(kd_grid[kd_grid <= kd_max], kd_max))
    kp_mesh, kd_mesh = (m.ravel() for m in np.meshgrid(kp_grid, kd_grid, indexing="ij"))
    ki_mesh = np.concatenate([
        ki_limit(p_coarse, coarse, kp_mesh[i:i + 256], kd_mesh[i:i + 256], r)
        for i in range(0, kp_mesh.size, 256)])
    usable = np.isfinite(ki_mesh) & (ki_mesh > 0)
    if not usable.any():
        raise InfeasibleDesignError(
            f"no PI{'' if pi_only else 'D'} gains meet |1 + C P| >= 1/Ms = {r:.4g} with ki > 0 "
            f"for this plant and Ms = {ms}")

    kd_hi = kd_max if kd_max is not None else math.inf
    evaluations = 0

    def objective(x: np.ndarray) -> float:
        nonlocal evaluations
        evaluations += 1
        kp, kd = float(x[0]) * kp_scale, float(x[1]) * kd_scale if not pi_only else 0.0
        if kp <= 0 or kd < 0 or kd > kd_hi:
            return 1.0
        ki = float(ki_limit(p_fine, fine, np.array([kp]), np.array([kd]), r, refine=True)[0])
        return -ki / kp_scale if math.isfinite(ki) and ki > 0 else 1.0

    order = np.argsort(np.where(usable, -ki_mesh, np.inf))
    best_x, best_f = None, math.inf
    for idx in order[:3]:
        if not usable[idx]:
            break
        x0 = np.array([kp_mesh[idx] / kp_scale, kd_mesh[idx] / kd_scale])
        if pi_only:
            res = minimize_scalar(lambda v: objective(np.array([v, 0.0])),
                                  bounds=(x0[0] / 1.3, x0[0] * 1.3), method="bounded",
                                  options={"xatol": 1e-10 * x0[0]})
            x, f = np.array([res.x, 0.0]), float(res.fun)
        else:
            x, f = _nelder_mead(objective, x0)
        if f < best_f:
            best_x, best_f = x, f
    if best_x is None or best_f >= 0:
        raise InfeasibleDesignError(f"the local search found no admissible gains for Ms = {ms}")
    kp = float(best_x[0]) * kp_scale
    kd = 0.0 if pi_only else min(max(float(best_x[1]) * kd_scale, 0.0), kd_hi)
    if kp >= 0.95 * kp_grid[-1] or (not pi_only and kd_max is None
                                    and kd >= 0.95 * kd_grid[-1]):
        raise DesignError(
            f"ki grows without bound for this plant (kp = {kp:.4g}, kd = {kd:.4g} at the edge "
            "of the search): the constraint does not limit the gains; bound kd or model more "
            "of the loop (delay, actuator lag)")
    return _finish(plant, kp, kd, ms, evaluations)


def _nelder_mead(objective, x0: np.ndarray) -> tuple[np.ndarray, float]:
    # Max of a min of smooth branches: restart Nelder–Mead from its own result to leave ridges.
    x = x0.astype(float)
    step = 0.2
    f = objective(x)
    for _ in range(4):
        simplex = np.array([x, x * [1 + step, 1.0], x * [1.0, 1 + step]])
        if x[1] == 0:
            simplex[2, 1] = step * max(x[0], 1e-3)
        res = minimize(objective, x, method="Nelder-Mead",
                       options={"initial_simplex": simplex, "xatol": 1e-9, "fatol": 1e-12,
                                "maxiter": 4000, "maxfev": 4000})
        improved = res.fun < f - 1e-12 * abs(f)
        if res.fun <= f:
            x, f = res.x, float(res.fun)
        if not improved:
            break
        step = 0.02
    return x, f


def _finish(plant: DelayedPlant, kp: float, kd: float, ms: float,
            evaluations: int) -> PidDesign:
    r = 1.0 / ms
    w = frequency_grid(plant, CHECK_PER_DECADE)
    p = plant.freqresp(w)
    # ki from the exact per-frequency roots, minimised locally: not limited by the grid.
    a = 1.0 + (kp + 1j * kd * w) * p
    b = -1j * p / w
    bb, ab, aa = np.abs(b) ** 2, (a * np.conj(b)).real, np.abs(a) ** 2 - r * r
    disc = ab * ab - bb * aa
    ok = (disc >= 0) & (ab < 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        roots = np.where(ok, aa / (-ab + np.sqrt(np.where(ok, disc, 0.0))), np.inf)
    ki = float(roots.min())
    for i in local_minima(roots):
        if roots[i] <= 1.01 * ki:
            ki = min(ki, refine_minimum(lambda v: root_at(plant.freqresp, kp, kd, r, v), w,
                                        int(i))[1])
    if not (math.isfinite(ki) and ki > 0):
        raise InfeasibleDesignError(f"no admissible ki > 0 at kp = {kp:.6g}, kd = {kd:.6g}")

    def dist(v: float) -> float:
        return abs(1.0 + complex(controller_response(kp, ki, kd, np.array([v]))[0]
                                 * plant.freqresp(np.array([v]))[0]))

    d = np.abs(1.0 + controller_response(kp, ki, kd, w) * p)
    touch_w, touch_d = [], []
    for i in local_minima(d):
        if d[i] <= r * 1.01:
            wi, di = refine_minimum(dist, w, int(i))
            if di <= r * (1 + 1e-3):
                touch_w.append(wi)
                touch_d.append(di)
    dmin = min([float(d.min()), *touch_d])
    n_int = plant.n_integrators + 1
    z = unstable_closed_loop_poles(
        lambda v: controller_response(kp, ki, kd, v) * plant.freqresp(v), n_int,
        plant.n_unstable, w)
    if z:
        raise InfeasibleDesignError(
            f"the ki-maximising gains (kp = {kp:.6g}, ki = {ki:.6g}, kd = {kd:.6g}) leave {z} "
            "closed-loop pole(s) in the right half-plane: no stabilising controller of this form "
            f"meets Ms = {ms}")
    return PidDesign(kp=kp, ki=ki, kd=kd, ms=ms, ms_achieved=1.0 / dmin,
                     tangency_rad_s=tuple(touch_w), tangency_distance=tuple(touch_d),
                     evaluations=evaluations)

"""Maximise the integral gain under the robustness constraint |1 + C(iω)P(iω)| >= 1/Ms.

Åström & Hägglund, *Advanced PID Control* (2006), and Panagopoulos, Åström & Hägglund, *Design of
PID controllers based on constrained optimisation* (IEE Proc. 2002); paper eq. 15.

For fixed (kp, kd), with C(iω) = K(iω) + ki/(iω), K = kp + kd iω/(1 + iω T_f) the
ki-independent part (T_f = 0: the paper's ideal derivative, K = kp + i kd ω; T_f = kd/(N kp) is
fixed once kp and kd are: `hil.design.controller`), A = 1 + K P and B = −iP/ω,

    |1 + C P|² − r² = |B|² ki² + 2 Re(A B̄) ki + |A|² − r²  >=  0,      r = 1/Ms,

is a convex quadratic in ki at each ω, so each frequency forbids one open interval of ki
(between the roots, when they are real). The admissible ki >= 0 are what the union of these
intervals over ω leaves: a few bounded gaps and an unbounded tail. Inside one gap the loop never
crosses the r-circle, so it never passes through −1 and closed-loop stability is the same for
every ki of the gap: one Nyquist count (exact delay) at its midpoint classifies it. (The circle
alone is not enough: a loop can go round the whole circle, unstable; and the classical reading
"ki from 0 up to the first root" misses gaps above an infeasible stretch, where the optimum of
e.g. 1/(s+1)³ lies.) ki_max(kp, kd) is the top of the highest stable bounded gap. With a delay
the loop spirals and every turn that passes the circle can leave a bounded gap at a huge ki (an
unstable one): the 8 highest gaps are classified (3 used to be, and e.g. for 1/(s+1)³ with a
0.05 s delay three such gaps crowded out the stable one on every grid candidate).
The local search refines both ends of its gap between grid points: a sharply peaked upper root
the grid under-samples would otherwise show a gap that is not there.

ki_max(kp, kd) is maximised over (kp, kd): a coarse log grid over all candidates at once, then
Nelder–Mead from the best grid points, each evaluation on a fine grid with parabolic
interpolation at the binding minima; the final gains are evaluated with the touching frequencies
refined by a bounded scalar minimisation, so they are not grid-limited, and then checked: the
constraint on a dense grid, and stability by the Nyquist criterion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from hil.core.errors import DesignError, InfeasibleDesignError
from hil.design.controller import IDEAL, PidForm
from hil.design.freq import (
    frequency_grid,
    local_minima,
    refine_minimum,
    unstable_closed_loop_poles,
    winding_counts,
)
from hil.design.plant import DelayedPlant

#: Points per decade of the grids of the coarse search, the local search and the final check.
COARSE_PER_DECADE = 150
FINE_PER_DECADE = 500
CHECK_PER_DECADE = 4000
#: The search grids reach this factor beyond the plant's frequency scales (the check: 1000).
SEARCH_SPAN = 100.0
#: Relative slack of the final constraint check for grid-limited, ki-independent touch points.
GRID_TOLERANCE = 1e-4


@dataclass(frozen=True)
class PidDesign:
    """Result of the ki maximisation.

    Attributes
    ----------
    kp, ki, kd : float
        Gains of C(s) = kp + ki/s + kd s/(1 + s T_f).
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
    tf : float
        T_f of the derivative filter (s); 0 for the ideal derivative.
    form : PidForm
        The controller structure designed for (how T_f was set).
    """

    kp: float
    ki: float
    kd: float
    ms: float
    ms_achieved: float
    tangency_rad_s: tuple[float, ...]
    tangency_distance: tuple[float, ...]
    evaluations: int
    tf: float = 0.0
    form: PidForm = IDEAL

    def response(self, omega: np.ndarray) -> np.ndarray:
        """C(iω) of the designed controller."""
        return self.form.response(self.kp, self.ki, self.kd, omega)


def controller_response(kp: float, ki: float, kd: float, omega: np.ndarray,
                        form: PidForm = IDEAL) -> np.ndarray:
    """C(iω) = kp + ki/(iω) + kd iω/(1 + iω T_f) (T_f from `form`; ideal by default)."""
    return form.response(kp, ki, kd, np.asarray(omega, dtype=float))


def _roots(p: np.ndarray, omega: np.ndarray, kp: np.ndarray, kd: np.ndarray, r: float,
           form: PidForm = IDEAL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forbidden ki intervals (lo, hi) per candidate (rows) and frequency (columns).

    No interval: lo = +inf, hi = −inf. lo is clipped at 0 (ki < 0 is not searched). Also
    returns |A|² − r², the constraint at ki = 0 (the PD part alone). A = 1 + K P with K the
    ki-independent part of C (`PidForm.fixed_part`), B = −iP/ω.
    """
    # Huge trial gains overflow to inf/nan here; those candidates simply come out infeasible.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        w = omega[None, :]
        a = 1.0 + form.fixed_part(kp[:, None], kd[:, None], w) * p[None, :]
        b = -1j * p[None, :] / w
        bb = np.abs(b) ** 2
        ab = (a * np.conj(b)).real
        aa = np.abs(a) ** 2 - r * r
        disc = ab * ab - bb * aa
        real = disc >= 0.0
        sq = np.sqrt(np.where(real, disc, 0.0))
        hi = (-ab + sq) / bb
        # The smaller root as aa / (bb · larger root): no cancellation when aa → 0.
        lo = np.where(-ab + sq > 0, aa / (-ab + sq), (-ab - sq) / bb)
    has = real & (hi > 0.0)
    return np.where(has, np.maximum(lo, 0.0), np.inf), np.where(has, hi, -np.inf), aa


def _gaps(lo: np.ndarray, hi: np.ndarray, n_gaps: int) -> tuple[np.ndarray, np.ndarray]:
    """The (up to n_gaps highest) bounded admissible gaps [bottom, top] per row; NaN = none."""
    order = np.argsort(lo, axis=1)
    los = np.take_along_axis(lo, order, axis=1)
    his = np.take_along_axis(hi, order, axis=1)
    reach = np.maximum.accumulate(his, axis=1)
    prev = np.concatenate([np.zeros((lo.shape[0], 1)), np.maximum(reach[:, :-1], 0.0)], axis=1)
    is_gap = np.isfinite(los) & (los > prev)
    tops = np.where(is_gap, los, -np.inf)
    pick = np.argsort(-tops, axis=1)[:, :n_gaps]
    top = np.take_along_axis(tops, pick, axis=1)
    bottom = np.take_along_axis(prev, pick, axis=1)
    none = ~np.isfinite(top)
    return np.where(none, np.nan, bottom), np.where(none, np.nan, top)


def ki_max(plant: DelayedPlant, p: np.ndarray, omega: np.ndarray, kp: np.ndarray,
           kd: np.ndarray, r: float, refine: bool = False, n_gaps: int = 8,
           nyquist: tuple[np.ndarray, np.ndarray] | None = None,
           form: PidForm = IDEAL) -> np.ndarray:
    """ki_max(kp, kd) for arrays of candidates on a frequency grid (vectorised).

    The top of the highest bounded gap of admissible ki whose loop is stable; −1 where there is
    none. With `refine`, the top is improved by parabolic interpolation (in log ω) through the
    binding grid minimum and its neighbours. `nyquist` = (P(iω), ω) on a coarser grid for the
    stability counts (default: the same grid). `form` is the controller's derivative (ideal or
    filtered): it enters only through C's ki-independent part.
    """
    kp = np.atleast_1d(np.asarray(kp, dtype=float))
    kd = np.atleast_1d(np.asarray(kd, dtype=float))
    lo, hi, aa = _roots(p, omega, kp, kd, r, form)
    bottom, top = _gaps(lo, hi, n_gaps)
    m, g = top.shape
    # One Nyquist count per gap (at its midpoint), all at once.
    pn, wn = (p, omega) if nyquist is None else nyquist
    rows, cols = np.nonzero(np.isfinite(top))
    z = np.ones((m, g), dtype=int)
    if rows.size:
        mid = 0.5 * (bottom[rows, cols] + top[rows, cols])
        c = form.response(kp[rows][:, None], mid[:, None], kd[rows][:, None], wn[None, :])
        z[rows, cols] = winding_counts(1.0 + c * pn[None, :], plant.n_integrators + 1,
                                       plant.n_unstable)
    stable = (z == 0) & np.isfinite(top)
    if refine:
        # A gap from ki = 0 needs the PD part alone outside the circle at every frequency, also
        # between grid points (a ki-independent touch, e.g. at a resonance).
        x = np.log(omega)
        for row in range(m):
            if np.any(stable[row] & (bottom[row] == 0.0)):
                if _parabolic_min(x, aa[row], float(aa[row].min()), rel=None) < 0.0:
                    stable[row] &= bottom[row] > 0.0
    best = np.where(stable, top, -1.0)
    idx = np.argmax(best, axis=1)
    ki = best[np.arange(m), idx]
    if refine:
        x = np.log(omega)
        for row in range(m):
            ki[row] = _refined_top(x, lo[row], hi[row], bottom[row], best[row])
    return ki


def _refined_top(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, bottom: np.ndarray,
                 tops: np.ndarray) -> float:
    """The highest stable gap's top, both ends refined between grid points; −1 if none.

    The top is the smallest lower root above the bottom, the bottom the largest upper root
    below the top: a grid can miss a sharp extremum of either (e.g. where a delay's spiral
    passes the circle again at high frequency), and so see a gap that is not there.
    """
    for j in np.argsort(-tops):
        if not tops[j] > 0:
            break
        top = _parabolic_min(x, np.where(lo >= bottom[j], lo, np.inf), float(tops[j]))
        if bottom[j] > 0:
            under = np.where(np.isfinite(hi) & (lo < bottom[j]), -hi, np.inf)
            if -_parabolic_min(x, under, -float(bottom[j]), rel=0.99) >= top:
                continue
        return top
    return -1.0


def _parabolic_min(x: np.ndarray, y: np.ndarray, ymin: float,
                   rel: float | None = 1.01) -> float:
    """min(ymin, vertices of parabolas through local minima of y within `rel`·ymin).

    rel=None: the local minima below the smallest positive tenth of |y| (for y near 0).
    """
    best = ymin
    cut = ymin * rel if rel is not None else 0.1 * float(np.min(np.abs(y))) + abs(ymin)
    for i in local_minima(y):
        if y[i] > cut:
            continue
        y0, y1, y2 = y[i - 1], y[i], y[i + 1]
        if not (math.isfinite(y0) and math.isfinite(y2)):
            continue
        # Parabola through (−h0, y0), (0, y1), (h1, y2): vertex value y1 − c1²/(4 c2).
        h0, h1 = x[i] - x[i - 1], x[i + 1] - x[i]
        d0, d1 = (y1 - y0) / h0, (y2 - y1) / h1
        c2 = (d1 - d0) / (h0 + h1)
        if c2 <= 0:
            continue
        c1 = d0 + c2 * h0
        best = min(best, y1 - c1 * c1 / (4.0 * c2))
    return best


def lower_root(plant: DelayedPlant, kp: float, kd: float, r: float, w: float,
               form: PidForm = IDEAL) -> float:
    """The lower end of the ki interval frequency w forbids (+inf if it forbids none)."""
    lo, _, _ = _roots(plant.freqresp(np.array([w])), np.array([w]), np.array([kp]),
                      np.array([kd]), r, form)
    return float(lo[0, 0])


def design_pid(plant: DelayedPlant, ms: float = 1.1, *, pi_only: bool = False,
               kd_max: float | None = None, form: PidForm = IDEAL) -> PidDesign:
    """Maximise ki subject to max |S(iω)| <= ms for C(s) = kp + ki/s + kd s/(1 + s T_f).

    Parameters
    ----------
    plant : DelayedPlant
    ms : float
        Maximum sensitivity, > 1 (r = 1/ms).
    pi_only : bool
        Design a PI controller (kd = 0).
    kd_max : float, optional
        Upper bound on kd (>= 0; 0 is the same as `pi_only`).
    form : PidForm
        The derivative: ideal (default, T_f = 0, the paper's), T_f = kd/(N kp) or a fixed T_f.

    Raises
    ------
    DesignError
        ms <= 1, a plant the method cannot handle (relative degree 1 with an ideal derivative), a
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
    if pi_only:
        form = IDEAL  # no derivative: nothing to filter
    if not pi_only and plant.relative_degree < 2 and not form.filtered:
        raise DesignError(
            "a PID loop with an ideal derivative on a plant of relative degree 1 is not strictly "
            "proper (kd s · P does not roll off): filter the derivative (--derivative-n N or "
            "--derivative-tf S), use a PI controller (--pi) or add the actuator lag to the plant")
    r = 1.0 / ms

    w_ref = plant.phase_crossover()
    scales = plant.corner_frequencies()
    if w_ref is None:
        w_ref = float(np.exp(np.mean(np.log(scales)))) if scales.size else 1.0
    kp_scale = 1.0 / abs(complex(plant.freqresp(np.array([w_ref]))[0]))
    kd_scale = kp_scale / w_ref

    coarse = frequency_grid(plant, COARSE_PER_DECADE, extra=w_ref, span=SEARCH_SPAN)
    fine = frequency_grid(plant, FINE_PER_DECADE, extra=w_ref, span=SEARCH_SPAN)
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
        ki_max(plant, p_coarse, coarse, kp_mesh[i:i + 128], kd_mesh[i:i + 128], r, form=form)
        for i in range(0, kp_mesh.size, 128)])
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
        # Stay inside the searched box: leaving it means the problem is unbounded (below).
        if not (0 < kp <= kp_grid[-1] and 0 <= kd <= min(kd_hi, kd_grid[-1])):
            return 1.0
        ki = float(ki_max(plant, p_fine, fine, np.array([kp]), np.array([kd]), r,
                          refine=True, nyquist=(p_coarse, coarse), form=form)[0])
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
    return _finish(plant, kp, kd, ms, evaluations, form)


def _nelder_mead(objective, x0: np.ndarray) -> tuple[np.ndarray, float]:
    # Max of a min of smooth branches: restart Nelder–Mead from its own result to leave ridges.
    x = x0.astype(float)
    step = 0.2
    f = objective(x)
    for _ in range(3):
        simplex = np.array([x, x * [1 + step, 1.0], x * [1.0, 1 + step]])
        if x[1] == 0:
            simplex[2, 1] = step * max(x[0], 1e-3)
        res = minimize(objective, x, method="Nelder-Mead",
                       options={"initial_simplex": simplex, "xatol": 1e-8, "fatol": 1e-11,
                                "maxiter": 2000, "maxfev": 2000})
        improved = res.fun < f - 1e-12 * abs(f)
        if res.fun <= f:
            x, f = res.x, float(res.fun)
        if not improved:
            break
        step = 0.02
    return x, f


def _finish(plant: DelayedPlant, kp: float, kd: float, ms: float, evaluations: int,
            form: PidForm = IDEAL) -> PidDesign:
    r = 1.0 / ms
    tf = float(form.time_constant(kp, kd))
    # The check grid also spans the filter's corner 1/T_f (the ideal form: as it always was).
    w = frequency_grid(plant, CHECK_PER_DECADE, extra=1.0 / tf if tf > 0 else None)
    p = plant.freqresp(w)
    # The search ran on a coarser grid: a ki-independent touching point (the PD part alone on
    # the circle, e.g. at a resonance) may dip below r between its points by ~1e-5 relative.
    r_check = r * (1.0 - GRID_TOLERANCE)
    ki0 = float(ki_max(plant, p, w, np.array([kp]), np.array([kd]), r_check, form=form)[0])
    if not ki0 > 0:
        raise InfeasibleDesignError(f"no admissible, stabilising ki > 0 at kp = {kp:.6g}, "
                                    f"kd = {kd:.6g} for Ms = {ms}")
    # The binding frequencies, each refined by a scalar minimisation of the lower root: the
    # gains are not limited by the grid.
    lo, hi, _ = _roots(p, w, np.array([kp]), np.array([kd]), r_check, form)
    bottom, top = _gaps(lo, hi, 3)
    gap = int(np.nanargmin(np.abs(top[0] - ki0)))
    masked = np.where(lo[0] >= bottom[0, gap], lo[0], np.inf)
    ki = ki0
    for i in local_minima(masked):
        if masked[i] <= 1.01 * ki0:
            ki = min(ki, refine_minimum(lambda v: lower_root(plant, kp, kd, r, v, form), w,
                                        int(i))[1])

    def dist(v: float) -> float:
        return abs(1.0 + complex(form.response(kp, ki, kd, np.array([v]))[0]
                                 * plant.freqresp(np.array([v]))[0]))

    d = np.abs(1.0 + form.response(kp, ki, kd, w) * p)
    touch_w, touch_d = [], []
    for i in local_minima(d):
        if d[i] <= r * 1.01:
            wi, di = refine_minimum(dist, w, int(i))
            if di <= r * (1 + 1e-3):
                touch_w.append(wi)
                touch_d.append(di)
    dmin = min([float(d.min()), *touch_d])
    if dmin < r_check:
        raise InfeasibleDesignError(
            f"the gains kp = {kp:.6g}, ki = {ki:.6g}, kd = {kd:.6g} violate the constraint "
            f"(min |1 + CP| = {dmin:.6g} < r = {r:.6g})")
    z = unstable_closed_loop_poles(
        lambda v: form.response(kp, ki, kd, v) * plant.freqresp(v),
        plant.n_integrators + 1, plant.n_unstable, w)
    if z:
        raise InfeasibleDesignError(
            f"the ki-maximising gains (kp = {kp:.6g}, ki = {ki:.6g}, kd = {kd:.6g}) leave {z} "
            "closed-loop pole(s) in the right half-plane: no stabilising controller of this form "
            f"meets Ms = {ms}")
    return PidDesign(kp=kp, ki=ki, kd=kd, ms=ms, ms_achieved=1.0 / dmin,
                     tangency_rad_s=tuple(touch_w), tangency_distance=tuple(touch_d),
                     evaluations=evaluations, tf=tf, form=form)

"""`run_design`: the whole method of the paper's Sections II–III, from inputs to a result."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from hil.channel import PAPER_TAU_MAX_S
from hil.core.errors import DesignError
from hil.design.controller import DEFAULT_N, IDEAL, PidForm
from hil.design.discrete import discrete_loop_ms
from hil.design.loop import Loop
from hil.design.margins import compute_margins
from hil.design.pid import PidDesign, design_pid
from hil.design.plant import DelayedPlant
from hil.design.result import (
    DerivativeSummary,
    DesignResult,
    PlantSummary,
    PlotData,
    RobustSummary,
)
from hil.design.robust import (
    UNCERTAINTY_DELAYS,
    robust_check,
    theta_range,
    uncertainty_bound,
)
from hil.design.rtt import DEFAULT_QUANTILE, QUANTUM, GammaFit, default_model, fit_shifted_gamma
from hil.design.twodof import FILTER_N, design_two_dof
from hil.law.pid2dof import ControllerConfig
from hil.plant.linearize import linearize
from hil.plant.params import HydraulicParams

#: The paper's claim to check: robust stability up to τ_max = 0.11 s.
PAPER_TAU_MAX = PAPER_TAU_MAX_S
#: The paper's gain deviation (±71.37 %): the gain range of a plant given as a transfer function.
PAPER_DEV_K = 0.7137


def run_design(*, params: HydraulicParams | None = None,
               num: Sequence[float] | None = None, den: Sequence[float] | None = None,
               delay: float | None = None, ms: float = 1.1, pi_only: bool = False,
               kd_max: float | None = None, rtt_samples: np.ndarray | None = None,
               rtt_quantum: float = QUANTUM, rtt_model: GammaFit | None = None,
               tau_max_quantile: float = DEFAULT_QUANTILE,
               uncertainty_delay: str = "excess",
               gain_range: tuple[float, float] | None = None, omega0: float | None = None,
               filter_n: int = FILTER_N, b: float | None = None,
               overlap: float | None = None, period_s: float = 0.01,
               derivative_n: float | None = None,
               derivative_tf: float | None = None) -> DesignResult:
    """Design the robust 2DOF PID for a plant.

    Parameters
    ----------
    params : HydraulicParams, optional
        Physical parameters; linearised (paper eqs. 2–13). Default: the shipped set, unless
        `num`/`den` are given.
    num, den : sequence of float, optional
        A transfer-function plant instead (highest power first).
    delay : float, optional
        The plant's delay (s). Default: τ_nom, the mean of the RTT model.
    ms : float
        Maximum sensitivity of the ki maximisation.
    pi_only : bool
        PI instead of PID.
    kd_max : float, optional
        Upper bound on kd.
    rtt_samples : array, optional
        RTT samples (s) to fit the shifted gamma to; default the paper-like model
        (`hil.design.rtt.default_model`).
    rtt_quantum : float
        Quantisation of the samples (s).
    rtt_model : GammaFit, optional
        A ready RTT model (overrides `rtt_samples`).
    tau_max_quantile : float
        τ_max is this quantile of the RTT model.
    uncertainty_delay : {"excess", "total"}
        Which delay the uncertainty weight covers (see `hil.design.robust`).
    gain_range : (float, float), optional
        The plant-gain factors k/k_nom to be robust against. Default: from the linearisation,
        or 1 ± 0.7137 (the paper's figure) for a transfer-function plant.
    omega0 : float, optional
        ω0 of Fn (default `hil.design.twodof.default_omega0`).
    filter_n : int
        N of Fn.
    b : float, optional
        Fix the set-point weight instead of choosing it.
    overlap : float, optional
        δ of the inverse dead-zone for the controller (default: params.overlap, or the shipped
        set's for a transfer-function plant).
    period_s : float
        The controller period the discrete loop's Ms is reported for (`hil.design.discrete`).
    derivative_n, derivative_tf : float, optional
        Filter the derivative, kd s/(1 + s T_f), with T_f = kd/(N kp) or this T_f (s), whatever
        the plant. Neither given: the ideal derivative (the paper's), except on a plant of
        relative degree 1, where it is filtered with N = `hil.design.controller.DEFAULT_N`.
        The design is then compared with the unfiltered PID (relative degree >= 2) and with the
        best PI (`DesignResult.derivative`).

    Raises
    ------
    DesignError, InfeasibleDesignError
        Bad input or no admissible design (see `design_pid`).
    """
    start = time.perf_counter()
    if uncertainty_delay not in UNCERTAINTY_DELAYS:
        raise DesignError(
            f"uncertainty_delay must be one of {UNCERTAINTY_DELAYS}, got {uncertainty_delay!r}")
    if not 0.0 < tau_max_quantile < 1.0:
        raise DesignError(f"tau_max_quantile must be in (0, 1), got {tau_max_quantile!r}")
    if rtt_model is not None:
        rtt = rtt_model
    elif rtt_samples is not None:
        rtt = fit_shifted_gamma(np.asarray(rtt_samples, dtype=float), rtt_quantum)
    else:
        rtt = default_model()
    tau_nom = rtt.mean
    tau_max = rtt.ppf(tau_max_quantile)
    plant_delay = tau_nom if delay is None else float(delay)

    if (num is None) != (den is None):
        raise DesignError("give both num and den for a transfer-function plant")
    if num is not None and params is not None:
        raise DesignError("give either physical parameters or a transfer function, not both")
    if num is not None:
        plant = DelayedPlant(tuple(num), tuple(den), plant_delay)
        lin = None
        source = "transfer function"
        default_range = (1.0 - PAPER_DEV_K, 1.0 + PAPER_DEV_K)
        range_source = "paper (±71.37 %)"
        if overlap is None:
            overlap = HydraulicParams.default().overlap
    else:
        params = params or HydraulicParams.default()
        lin = linearize(params)
        plant = DelayedPlant(tuple(lin.num), tuple(lin.den), plant_delay)
        source = "linearised HydraulicParams"
        default_range = (lin.k_ratio_min, lin.k_ratio_max)
        range_source = "linearisation"
        if overlap is None:
            overlap = params.overlap
    if gain_range is None:
        gain_range = default_range
    else:
        range_source = "given"
    lo_g, hi_g = (float(v) for v in gain_range)
    if not (math.isfinite(lo_g) and math.isfinite(hi_g) and 0 < lo_g <= 1.0 <= hi_g):
        raise DesignError(f"gain_range must satisfy 0 < lo <= 1 <= hi, got {gain_range!r}")
    if not (math.isfinite(overlap) and 0 <= overlap < 1):
        raise DesignError(f"overlap must be in [0, 1), got {overlap!r}")

    form, reason = _derivative_form(plant, pi_only, kd_max, derivative_n, derivative_tf)
    pid = design_pid(plant, ms, pi_only=pi_only, kd_max=kd_max, form=form)
    derivative = _derivative_summary(plant, ms, kd_max, pid, reason)
    loop = Loop(plant=plant, kp=pid.kp, ki=pid.ki, kd=pid.kd, derivative_tf=pid.tf)
    margins = compute_margins(loop, (lo_g, hi_g))
    robust = _robust(loop, tau_nom, rtt.loc, tau_max, (lo_g, hi_g), uncertainty_delay,
                     margins.delay_margin_worst_gain_s, margins.worst_gain)
    twodof, step, step_raw = design_two_dof(plant, pid.kp, pid.ki, pid.kd, omega0=omega0,
                                            n=filter_n, b=b, derivative_tf=pid.tf)
    summary = PlantSummary(num=plant.num, den=plant.den, delay=plant.delay, source=source,
                           gain_range=(lo_g, hi_g), gain_range_source=range_source,
                           linearisation=lin)
    law = ControllerConfig(kp=pid.kp, ki=pid.ki, kd=pid.kd, omega0=twodof.omega0,
                           n=twodof.n, b=twodof.b, tau_sp=twodof.tau_sp, overlap=float(overlap),
                           period_s=period_s, derivative_tf=pid.tf)
    discrete = discrete_loop_ms(plant, law)
    return DesignResult(
        plant=summary, rtt=rtt, tau_nom=tau_nom, tau_max=tau_max, discrete=discrete,
        tau_max_quantile=tau_max_quantile, pid=pid, derivative=derivative, margins=margins,
        robust=robust,
        twodof=twodof, overlap=float(overlap), runtime_s=time.perf_counter() - start,
        plots=PlotData(rtt_samples=None if rtt_samples is None else np.asarray(rtt_samples),
                       step=step, step_without_filter=step_raw),
    )


def _derivative_form(plant: DelayedPlant, pi_only: bool, kd_max: float | None,
                     n: float | None, tf: float | None) -> tuple[PidForm, str]:
    """The derivative to design with, and why: asked for, needed (relative degree 1), or
    the ideal one (the paper's)."""
    # Validated even for a PI design: a bad value is an error, not silently unused.
    asked = PidForm(n=n, tf=tf)
    if pi_only or kd_max == 0:
        return IDEAL, "no derivative (PI)"
    if asked.filtered:
        return asked, "asked for"
    if plant.relative_degree < 2:
        # An ideal derivative on relative degree 1 leaves kd·K/T in the loop at high
        # frequency: the loop does not roll off. The textbook filter makes it proper.
        return PidForm(n=DEFAULT_N), "relative degree 1"
    return IDEAL, "ideal derivative (relative degree >= 2)"


def _derivative_summary(plant: DelayedPlant, ms: float, kd_max: float | None, pid: PidDesign,
                        reason: str) -> DerivativeSummary:
    """What the filter costs: the same design with the ideal derivative (where that exists)
    and as a PI, beside the filtered one. Only computed when the derivative is filtered."""
    if not pid.form.filtered:
        return DerivativeSummary(form=pid.form, tf=pid.tf, reason=reason)
    ideal: PidDesign | None = None
    pi: PidDesign | None = None
    ideal_error = pi_error = None
    if plant.relative_degree >= 2:
        try:
            ideal = design_pid(plant, ms, kd_max=kd_max)
        except DesignError as exc:  # infeasible or unbounded: reported, not fatal
            ideal_error = str(exc)
    else:
        ideal_error = "none: relative degree 1, an ideal derivative would not roll off"
    try:
        pi = design_pid(plant, ms, pi_only=True)
    except DesignError as exc:  # infeasible or unbounded: reported, not fatal
        pi_error = str(exc)
    return DerivativeSummary(form=pid.form, tf=pid.tf, reason=reason, ideal=ideal,
                             ideal_error=ideal_error, pi=pi, pi_error=pi_error)


def _robust(loop: Loop, tau_nom: float, tau_min: float, tau_max: float,
            gain_range: tuple[float, float], mode: str, worst: float,
            worst_g: float) -> RobustSummary:
    """The small-gain test for both readings; the exact verdict from the worst delay margin
    over the gain range (`compute_margins`): stable for all k and all τ in [0, τ_max] iff it
    exceeds τ_max."""
    other_mode = "total" if mode == "excess" else "excess"
    primary = robust_check(loop, mode, tau_nom, tau_min, tau_max, gain_range)
    other = robust_check(loop, other_mode, tau_nom, tau_min, tau_max, gain_range)
    w = loop.grid()
    lw = loop.response(w)
    t = np.abs(lw / (1.0 + lw))
    bound = uncertainty_bound(w, gain_range, theta_range(mode, tau_nom, tau_min, tau_max))
    holds = bool(worst > tau_max)
    claim: dict[str, object] = {"tau_max": PAPER_TAU_MAX}
    for m in UNCERTAINTY_DELAYS:
        c = robust_check(loop, m, tau_nom, min(tau_min, PAPER_TAU_MAX), PAPER_TAU_MAX,
                         gain_range)
        claim[f"peak_wu_t_{m}"] = c.peak_wu_t
        claim[f"holds_{m}"] = c.holds
    claim["exact_holds"] = bool(worst > PAPER_TAU_MAX)
    return RobustSummary(primary=primary, other=other, peak_bound_t=float(np.max(bound * t)),
                         exact_holds=holds, exact_worst_delay_margin_s=worst,
                         exact_worst_gain=worst_g, paper_claim=claim)

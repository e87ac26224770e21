"""The 2DOF parts: measurement filter Fn, set-point weight b, set-point filter F_sp.

    u = G_ff(s) F_sp(s) r − C(s) Fn(s) y,   G_ff = b kp + ki/s,   C = kp + ki/s + kd s/(1 + s T_f)

(proportional and derivative act on the filtered measurement; b weights the reference in the
proportional term only; T_f = 0 is the paper's ideal derivative, T_f > 0 the designed
derivative filter: the same C(s) as the ki maximisation and the robustness checks). The
reference-to-output transfer function is (paper eq. 25)

    W(s) = G_ff(s) F_sp(s) P(s) / (1 + C(s) Fn(s) P(s)).

- Fn(s) = 1/(1 + s/(2Nω0))², N = 5 (eq. 22). The paper does not define ω0. Default: the
  smallest ω0 (the most noise filtering) for which Ms with Fn in the loop stays within 2.5 % of
  the designed Ms. For the paper's PID this lands at ≈ 43 rad/s, i.e. filter time constant
  1/(2Nω0) ≈ T_d/N (T_d = kd/kp), the textbook derivative-filter choice; ω0 at the gain
  crossover (5.1 rad/s) would raise Ms to 1.37, and T_i/N for the PI design to 4.0. Ms with Fn
  is reported either way.
- b: the largest b in [0, 1] with max|W(iω)| <= 1 without F_sp (bisection); if even b = 0 peaks
  above 1, b = 0.
- F_sp (eq. 24): τ_sp = (2π/ω_sp) sqrt(M_w² − 1), ω_sp the frequency of the peak M_w of |W|,
  only if M_w > 1; then τ_sp is increased until max|W F_sp| <= 1 and the simulated step
  overshoots by at most 0.5 %.

The step is simulated in discrete time (fixed step dt dividing the delay, default ≈ 0.2 ms): the
plant's rational part discretised exactly for a held input (ZOH), the controller by Tustin, the
delay as an exact shift of whole samples.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import control
import numpy as np

from hil.core.errors import DesignError
from hil.design.loop import Loop, noise_filter
from hil.design.plant import DelayedPlant

FILTER_N = 5
MAX_OVERSHOOT = 0.005
#: The default ω0 lets Fn raise Ms by this fraction at most.
MS_INCREASE = 0.025


@dataclass(frozen=True)
class StepResponse:
    """A simulated unit set-point step."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray

    @property
    def overshoot(self) -> float:
        """(max y − 1) / 1, at least 0 (a fraction)."""
        return max(float(np.max(self.y)) - 1.0, 0.0)

    def settling_time(self, band: float = 0.02) -> float:
        outside = np.nonzero(np.abs(self.y - 1.0) > band)[0]
        return float(self.t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < self.t.size \
            else (math.nan if outside.size else 0.0)


@dataclass(frozen=True)
class TwoDof:
    """The chosen 2DOF parts and what they achieve.

    Attributes
    ----------
    omega0, n : float, int
        Fn's ω0 (rad/s) and N.
    ms_with_filter : float
        max |1/(1 + C Fn P)|.
    b : float
        Set-point weight.
    mw_without_filter : float
        max |W| with b and no F_sp.
    tau_sp : float
        F_sp time constant (s), 0 = no filter.
    omega_sp : float
        The ω_sp used in eq. 24 (nan if no filter).
    mw : float
        max |W F_sp|.
    overshoot, overshoot_without_filter : float
        Simulated step overshoot (fractions) with and without F_sp.
    settling_time_s : float
        2 % settling time of the step with F_sp.
    """

    omega0: float
    n: int
    ms_with_filter: float
    b: float
    mw_without_filter: float
    tau_sp: float
    omega_sp: float
    mw: float
    overshoot: float
    overshoot_without_filter: float
    settling_time_s: float

    def to_dict(self) -> dict:
        return asdict(self)


def default_omega0(plant: DelayedPlant, kp: float, ki: float, kd: float, n: int = FILTER_N,
                   ms_increase: float = MS_INCREASE, derivative_tf: float = 0.0) -> float:
    """The smallest ω0 (most filtering) that keeps Ms with Fn within `ms_increase` of Ms.

    Bisection in log ω0 (Ms with Fn falls as ω0 rises); a loop Fn would destabilise counts as
    failing. `derivative_tf` is C's derivative filter (0: ideal).
    """
    base = Loop(plant=plant, kp=kp, ki=ki, kd=kd, derivative_tf=derivative_tf)
    w = base.grid(1000)
    target = (1.0 + ms_increase) / float(np.min(np.abs(1.0 + base.response(w))))

    def ok(omega0: float) -> bool:
        loop = Loop(plant=plant, kp=kp, ki=ki, kd=kd, filter_omega0=omega0, filter_n=n,
                    derivative_tf=derivative_tf)
        ms_f = 1.0 / float(np.min(np.abs(1.0 + loop.response(w))))
        return ms_f <= target and loop.unstable_poles() == 0

    scale = max(kp / kd if kd > 0 else 0.0, ki / kp if kp > 0 else 0.0,
                float(np.max(plant.corner_frequencies(), initial=1.0)))
    lo, hi = math.log(scale * 1e-4), math.log(scale * 1e4)
    if not ok(math.exp(hi)):
        raise DesignError("no measurement filter keeps Ms within "
                          f"{100 * ms_increase:g} % of the unfiltered loop")
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(math.exp(mid)) else (mid, hi)
    return math.exp(hi)


def setpoint_response(loop: Loop, b: float, tau_sp: float, omega: np.ndarray) -> np.ndarray:
    """W(iω) F_sp(iω) for the loop (which should include Fn)."""
    w = np.asarray(omega, dtype=float)
    gff = b * loop.kp + loop.ki / (1j * w)
    p = loop.plant.freqresp(w)
    out = gff * p / (1.0 + loop.response(w))
    if tau_sp > 0:
        out = out / (1.0 + 1j * w * tau_sp)
    return out


def _peak(loop: Loop, b: float, tau_sp: float, w: np.ndarray) -> tuple[float, float]:
    mag = np.abs(setpoint_response(loop, b, tau_sp, w))
    i = int(np.argmax(mag))
    return float(mag[i]), float(w[i])


def simulate_step(plant: DelayedPlant, kp: float, ki: float, kd: float, b: float, tau_sp: float,
                  omega0: float, n: int = FILTER_N, t_end: float | None = None,
                  dt: float = 2e-4, derivative_tf: float = 0.0) -> StepResponse:
    """Linear closed-loop response to a unit set-point step (see the module notes);
    `derivative_tf` is C's derivative filter T_f (0: ideal)."""
    if plant.delay > 0:
        d = max(1, round(plant.delay / dt))
        dt = plant.delay / d
    else:
        d = 0
    if t_end is None:
        t_end = max(2.0, 12.0 * max(kp / ki if ki > 0 else 1.0, tau_sp, plant.delay))
    steps = int(math.ceil(t_end / dt))
    gp = control.c2d(control.ss(plant.tf), dt, method="zoh")
    s = control.tf("s")
    fn = 1 / (1 + s / (2 * n * omega0)) ** 2
    if derivative_tf > 0:
        c_y = ((kp * s + ki) * (derivative_tf * s + 1) + kd * s**2) \
            / (s * (derivative_tf * s + 1)) * fn
    else:
        c_y = (kd * s**2 + kp * s + ki) / s * fn
    fsp = 1 / (1 + tau_sp * s) if tau_sp > 0 else control.tf(1, 1)
    c_r = (b * kp * s + ki) / s * fsp
    # Two SISO parts side by side (u = c_r r − c_y y), discretised separately: python-control
    # converts MIMO transfer functions only with slycot.
    parts = [control.c2d(control.ss(c), dt, method="tustin") for c in (c_r, -c_y)]
    ac = _block_diag([np.asarray(g.A) for g in parts])
    bc = _block_diag([np.asarray(g.B) for g in parts])
    cc = np.hstack([np.asarray(g.C) for g in parts])
    dc = np.hstack([np.asarray(g.D) for g in parts])
    ap, bp, cp = (np.asarray(m) for m in (gp.A, gp.B, gp.C))
    if np.any(np.asarray(gp.D) != 0):
        raise DesignError("the plant must be strictly proper")
    xp = np.zeros(ap.shape[0])
    xc = np.zeros(ac.shape[0])
    buf = np.zeros(d + 1)
    ys, us = np.empty(steps), np.empty(steps)
    bp0, cp0 = bp[:, 0], cp[0]
    for k in range(steps):
        y = float(cp0 @ xp)
        inp = np.array([1.0, y])
        u = float(cc[0] @ xc + dc[0] @ inp)
        xc = ac @ xc + bc @ inp
        buf[k % (d + 1)] = u
        xp = ap @ xp + bp0 * buf[(k + 1) % (d + 1)] if d else ap @ xp + bp0 * u
        ys[k], us[k] = y, u
    return StepResponse(t=np.arange(steps) * dt, y=ys, u=us)


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    i = j = 0
    for blk in blocks:
        out[i:i + blk.shape[0], j:j + blk.shape[1]] = blk
        i, j = i + blk.shape[0], j + blk.shape[1]
    return out


def design_two_dof(plant: DelayedPlant, kp: float, ki: float, kd: float, *,
                   omega0: float | None = None, n: int = FILTER_N, b: float | None = None,
                   max_overshoot: float = MAX_OVERSHOOT,
                   derivative_tf: float = 0.0) -> tuple[TwoDof, StepResponse, StepResponse]:
    """Choose Fn, b and F_sp for C(s) with derivative filter `derivative_tf` (0: ideal);
    returns the parts and the steps with and without F_sp."""
    if omega0 is None:
        omega0 = default_omega0(plant, kp, ki, kd, n, derivative_tf=derivative_tf)
    if not (math.isfinite(omega0) and omega0 > 0):
        raise DesignError(f"omega0 must be > 0 rad/s, got {omega0!r}")
    if b is not None and not (math.isfinite(b) and 0 <= b <= 1):
        raise DesignError(f"b must be in [0, 1], got {b!r}")
    loop = Loop(plant=plant, kp=kp, ki=ki, kd=kd, filter_omega0=omega0, filter_n=n,
                derivative_tf=derivative_tf)
    w = loop.grid(1000)
    if loop.unstable_poles():
        raise DesignError(f"the loop with Fn (ω0 = {omega0:.4g} rad/s) is unstable: raise ω0")
    ms_f = float(1.0 / np.min(np.abs(1.0 + loop.response(w))))
    if b is None:
        if _peak(loop, 1.0, 0.0, w)[0] <= 1.0:
            b = 1.0
        elif _peak(loop, 0.0, 0.0, w)[0] > 1.0:
            b = 0.0
        else:
            lo, hi = 0.0, 1.0
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _peak(loop, mid, 0.0, w)[0] <= 1.0 else (lo, mid)
            b = lo
    mw0, w_sp = _peak(loop, b, 0.0, w)
    tau_sp, omega_sp = 0.0, math.nan
    if mw0 > 1.0:
        omega_sp = w_sp
        tau_sp = 2 * math.pi / w_sp * math.sqrt(mw0 * mw0 - 1.0)
    for _ in range(60):
        mw = _peak(loop, b, tau_sp, w)[0]
        step = simulate_step(plant, kp, ki, kd, b, tau_sp, omega0, n,
                             derivative_tf=derivative_tf)
        if mw <= 1.0 + 1e-9 and step.overshoot <= max_overshoot:
            break
        tau_sp = tau_sp * 1.25 if tau_sp > 0 else 0.05 * kp / max(ki, 1e-12)
    else:
        raise DesignError("no set-point filter up to a very slow one removes the overshoot")
    unfiltered = step if tau_sp == 0 else simulate_step(plant, kp, ki, kd, b, 0.0, omega0, n,
                                                        derivative_tf=derivative_tf)
    parts = TwoDof(omega0=float(omega0), n=int(n), ms_with_filter=ms_f, b=float(b),
                   mw_without_filter=mw0, tau_sp=float(tau_sp), omega_sp=omega_sp, mw=mw,
                   overshoot=step.overshoot, overshoot_without_filter=unfiltered.overshoot,
                   settling_time_s=step.settling_time())
    return parts, step, unfiltered


__all__ = ["FILTER_N", "StepResponse", "TwoDof", "default_omega0", "design_two_dof",
           "noise_filter", "setpoint_response", "simulate_step"]

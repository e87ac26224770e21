"""The derivative filter kd s/(1 + s T_f) in the ki maximisation: first order plus dead time.

The brute force is independent of the method's algebra: C(iω) and P(iω) are written out here,
the constraint is min |1 + C P| on a frequency grid, stability a Nyquist count of 1 + L coded
here (and, for the designs, the roots of the characteristic polynomial with a Padé delay).
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from hil.core.errors import DesignError
from hil.design.controller import DEFAULT_N, IDEAL, PidForm
from hil.design.freq import frequency_grid
from hil.design.pid import _roots, design_pid, ki_max
from hil.design.plant import DelayedPlant


def fopdt(delay: float, k: float = 1.0, t: float = 1.0) -> DelayedPlant:
    return DelayedPlant((k,), (t, 1.0), delay)


def _c(kp, ki, kd, tf, w):
    """C(iω) = kp + ki/(iω) + kd iω/(1 + iω T_f), rows of candidates by columns of ω."""
    s = 1j * w[None, :]
    return kp[:, None] + ki[:, None] / s + kd[:, None] * s / (1.0 + s * tf[:, None])


def _p(k, t, delay, w):
    return k * np.exp(-1j * w * delay) / (1j * w * t + 1.0)


def _unstable(g: np.ndarray) -> np.ndarray:
    """Closed-loop RHP poles of rows of 1 + L(iω) on an ε..∞ grid, L = C P with one pole at 0
    (the integral action) and a stable P: Z = −(winding of 1 + L)/2π over the contour, whose
    two halves each turn by Δarg(1 + L) over ε..∞ and whose indentation at 0 turns from −φ(ε)
    to φ(ε), by ≈ −π (L ~ c/s there): 2 (φ(ε) + π/2) on the branch nearest 0, minus π."""
    arg = np.unwrap(np.angle(g), axis=1)
    start = arg[:, 0] - np.round((arg[:, 0] + math.pi / 2) / (2 * math.pi)) * 2 * math.pi
    return np.rint((math.pi - 2 * (arg[:, -1] - arg[:, 0] + start + math.pi / 2))
                   / (2 * math.pi)).astype(int)


# -- the form ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    ({"n": 0.0}, "derivative_n must be a finite number > 0"),
    ({"n": -10.0}, "derivative_n must be"),
    ({"n": math.nan}, "derivative_n must be"),
    ({"n": math.inf}, "derivative_n must be"),
    ({"tf": 0.0}, "derivative_tf must be a finite number > 0 s"),
    ({"tf": -0.01}, "derivative_tf must be"),
    ({"n": 10.0, "tf": 0.01}, "not both"),
])
def test_an_unfilterable_request_fails_clearly(kwargs, match):
    with pytest.raises(DesignError, match=match):
        PidForm(**kwargs)


def test_the_filtered_controller_is_affine_in_ki_and_its_roots_are_on_the_circle():
    # For fixed (kp, kd) (and so fixed T_f = kd/(N kp)) |1 + C P|² − r² is a quadratic in ki:
    # at the two roots the loop is exactly on the r-circle, between them inside.
    plant = fopdt(0.5)
    w = np.geomspace(0.05, 50.0, 400)
    kp, kd, r, n = 1.2, 0.4, 1 / 1.4, 10.0
    form = PidForm(n=n)
    tf = kd / (n * kp)
    lo, hi, _ = _roots(plant.freqresp(w), w, np.array([kp]), np.array([kd]), r, form)
    has = np.isfinite(lo[0]) & (lo[0] > 0)
    assert has.sum() > 20
    wh = w[has]

    def distance(ki: np.ndarray) -> np.ndarray:
        s = 1j * wh
        return np.abs(1 + (kp + ki / s + kd * s / (1 + s * tf)) * _p(1.0, 1.0, 0.5, wh))

    np.testing.assert_allclose(distance(lo[0][has]), r, rtol=1e-9)
    np.testing.assert_allclose(distance(hi[0][has]), r, rtol=1e-9)
    assert np.all(distance(0.5 * (lo[0][has] + hi[0][has])) < r)
    # The form's response is the controller written out.
    np.testing.assert_allclose(form.response(kp, 0.7, kd, w),
                               _c(np.array([kp]), np.array([0.7]), np.array([kd]),
                                  np.array([tf]), w)[0], rtol=1e-13)
    assert PidForm(tf=0.05).time_constant(kp, kd) == 0.05
    assert IDEAL.time_constant(kp, kd) == 0.0


@pytest.mark.slow
def test_relative_degree_one_needs_the_filter():
    with pytest.raises(DesignError, match="relative degree 1"):
        design_pid(fopdt(0.5), 1.4)
    d = design_pid(fopdt(0.5), 1.4, form=PidForm(n=DEFAULT_N))
    assert d.tf == pytest.approx(d.kd / (DEFAULT_N * d.kp), rel=1e-12)
    assert d.form.n == DEFAULT_N and d.kd > 0


def test_a_gap_whose_bottom_the_grid_undersamples_is_not_taken():
    # At these gains a sharp peak of the upper roots (the delay's spiral passing the circle
    # again near 8.9 rad/s) closes the gap the 500-per-decade search grid sees at ki ≈ 1.4909;
    # the final 4000-per-decade check finds no admissible ki from it.
    plant, form = fopdt(1.0), PidForm(n=10.0)
    w_ref = plant.phase_crossover()
    fine = frequency_grid(plant, 500, extra=w_ref, span=100.0)
    coarse = frequency_grid(plant, 150, extra=w_ref, span=100.0)
    kp, kd = np.array([1.02803]), np.array([0.503254])
    lo, hi, _ = _roots(plant.freqresp(fine), fine, kp, kd, 0.5, form)
    from hil.design.pid import _gaps

    bottom, top = _gaps(lo, hi, 8)
    seen = (bottom > 1.49) & (top < 1.4910)
    assert seen.any()  # the grid does show the spurious gap
    ki = ki_max(plant, plant.freqresp(fine), fine, kp, kd, 0.5, refine=True,
                nyquist=(plant.freqresp(coarse), coarse), form=form)[0]
    assert ki < 1.49


# -- brute force ---------------------------------------------------------------------------------
#: (delay L, Ms, form) on K e^{-Ls}/(s + 1). L = 1, Ms = 2 binds at the spiral's second pass
#: (8.9 rad/s); L = 2, Ms = 2 has its optimum at a small kp with a long T_f (a lag-lead).
BRUTE = {
    "L 0.1, Ms 1.4": (0.1, 1.4, PidForm(n=10.0)),
    "L 0.5, Ms 1.4": (0.5, 1.4, PidForm(n=10.0)),
    "L 1, Ms 2": (1.0, 2.0, PidForm(n=10.0)),
    "L 2, Ms 2": (2.0, 2.0, PidForm(n=10.0)),
    "L 0.5, Ms 1.4, T_f 0.05 s": (0.5, 1.4, PidForm(tf=0.05)),
}
#: The frequency grid of the brute force: from ε (|L| >> 1) to where |L| << 1.
W = np.logspace(-2, 2.7, 1200)
#: The near grid's best must reach this fraction of the design's ki (it is offset from the
#: design by half a step in kp and kd, 2 %, and in ki, 0.2 %).
NEAR_FRACTION = 0.97
#: No grid point with ki this much above the design's may be feasible and stable.
ABOVE = 1.002


def _grid_best(delay, r, form, kps, kds, kis):
    """The largest ki of the (kp, kd, ki) grid with min |1 + C P| >= r and a stable loop."""
    kp, kd, ki = (m.ravel() for m in np.meshgrid(kps, kds, kis, indexing="ij"))
    tf = np.full(kp.shape, form.tf) if form.tf is not None else kd / (form.n * kp)
    best = -math.inf
    for i in range(0, kp.size, 1000):
        sl = slice(i, i + 1000)
        g = 1 + _c(kp[sl], ki[sl], kd[sl], tf[sl], W) * _p(1.0, 1.0, delay, W)[None, :]
        ok = np.abs(g).min(axis=1) >= r
        if ok.any():
            good = ki[sl][ok][_unstable(g[ok]) == 0]
            best = max(best, float(good.max(initial=-math.inf)))
    return best


def _pade_stable(delay, kp, ki, kd, tf):
    # C = ((kp s + ki)(tf s + 1) + kd s²) / (s (tf s + 1)), P = 1/(s + 1) · Padé(delay).
    pn, pd = control.pade(delay, 10)
    c_num = np.polyadd(np.polymul([kp, ki], [tf, 1.0]), [kd, 0.0, 0.0])
    c_den = np.polymul([1.0, 0.0], [tf, 1.0])
    char = np.polyadd(np.polymul(np.polymul(c_den, [1.0, 1.0]), pd), np.polymul(c_num, pn))
    return bool(np.max(np.roots(char).real) < 0)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(BRUTE))
def test_fopdt_design_is_the_brute_force_optimum(name):
    delay, ms, form = BRUTE[name]
    r = 1.0 / ms
    d = design_pid(fopdt(delay), ms, form=form)
    tf = form.tf if form.tf is not None else d.kd / (form.n * d.kp)
    assert d.tf == pytest.approx(tf, rel=1e-12) and d.kd > 0
    # The design meets the constraint on a dense grid, touches the circle, and is stable
    # (Nyquist here, and the Padé characteristic polynomial).
    w = np.logspace(-3, 4, 200001)
    g = 1 + _c(np.array([d.kp]), np.array([d.ki]), np.array([d.kd]), np.array([tf]),
               w) * _p(1.0, 1.0, delay, w)[None, :]
    assert np.abs(g).min() >= r * (1 - 1e-4)
    assert d.ms_achieved == pytest.approx(ms, rel=1e-4)
    assert _unstable(g)[0] == 0
    assert _pade_stable(delay, d.kp, d.ki, d.kd, tf)
    # Both stability checks do see an unstable loop: five times the gains.
    g5 = 1 + 5 * (g - 1)
    assert _unstable(g5)[0] > 0 and not _pade_stable(delay, 5 * d.kp, 5 * d.ki, 5 * d.kd, tf)
    # Near the design (offset by half a step, so the design itself is not on the grid): the
    # grid finds ki close to the design's, none above it.
    off = 1 + 0.04 * (np.arange(-7, 8) + 0.5)
    near = _grid_best(delay, r, form, d.kp * off, d.kd * off,
                      d.ki * (1 + 0.004 * (np.arange(-12, 4) + 0.5)))
    assert NEAR_FRACTION * d.ki <= near <= ABOVE * d.ki, near / d.ki
    assert _grid_best(delay, r, form, d.kp * off, d.kd * off,
                      d.ki * np.array([ABOVE, 1.01, 1.03, 1.1])) < d.ki
    # Far from it (a wide log grid, the PI line kd = 0 included): nothing better either.
    far = _grid_best(delay, r, form, d.kp * np.logspace(-1.5, 1, 12),
                     np.concatenate([[0.0], d.kd * np.logspace(-1.5, 1, 12)]),
                     d.ki * ABOVE * np.logspace(0, 0.5, 8))
    assert far < d.ki


@pytest.mark.slow
def test_filtered_pid_beats_the_best_pi_on_fopdt():
    for delay in (0.1, 1.0):
        pid = design_pid(fopdt(delay), 1.4, form=PidForm(n=DEFAULT_N))
        pi = design_pid(fopdt(delay), 1.4, pi_only=True)
        assert pid.ki > 1.5 * pi.ki


# -- the same C(s) in the analyses ---------------------------------------------------------------
def test_the_loop_rolls_off_only_with_the_filter():
    # An ideal derivative on relative degree 1: L → kd K/T at high frequency (the refusal).
    from hil.design.loop import Loop

    plant = fopdt(0.5, t=2.0)   # the 1/(2s + 1) e^{-0.5 s}, Ms 1.4, N = 10
    kp, ki, kd, tf = 1.8169, 2.0526, 0.46295, 0.025480
    # (L tends to kd K/T = 0.23: a count that does not come out an integer.)
    with pytest.raises(DesignError, match="roll off|integer"):
        Loop(plant=plant, kp=kp, ki=ki, kd=kd).unstable_poles()
    loop = Loop(plant=plant, kp=kp, ki=ki, kd=kd, derivative_tf=tf)
    w = loop.grid()
    np.testing.assert_allclose(
        loop.response(w), _c(np.array([kp]), np.array([ki]), np.array([kd]), np.array([tf]),
                             w)[0] * _p(1.0, 2.0, 0.5, w), rtol=1e-12)
    assert loop.unstable_poles() == 0
    assert abs(loop.response(w[-1:])[0]) < 1e-3


def test_step_simulation_with_the_derivative_filter_matches_a_pade_reference():
    from hil.design.twodof import simulate_step

    plant = fopdt(0.5, t=2.0)
    # A T_f 8 times the designed one, so that the filter visibly shapes the response.
    kp, ki, kd, tf, b, w0 = 1.8169, 2.0526, 0.46295, 0.2, 0.0, 10.86
    step = simulate_step(plant, kp, ki, kd, b, 0.0, w0, t_end=15.0, dt=1e-3, derivative_tf=tf)
    s = control.tf("s")
    p = control.ss(plant.tf) * control.ss(control.tf(*control.pade(0.5, 8)))
    c = control.ss((kp + ki / s + kd * s / (1 + tf * s)) / (1 + s / (10 * w0)) ** 2)
    wsys = control.feedback(p, c) * control.ss(control.tf([ki], [1.0, 0.0]))
    ref = control.forced_response(wsys, step.t, np.ones_like(step.t))
    np.testing.assert_allclose(step.y, ref.outputs, atol=3e-3)
    # ... and the ideal derivative would give another response (the filter is not a no-op).
    ideal = simulate_step(plant, kp, ki, kd, b, 0.0, w0,
                          t_end=15.0, dt=1e-3)
    assert np.max(np.abs(ideal.y - step.y)) > 1e-2, np.max(np.abs(ideal.y - step.y))

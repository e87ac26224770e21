"""The ki maximisation on other plants, checked on its own by a dense brute-force search.

Independent of the method's algebra: the constraint is evaluated directly as min |1 + C P| on a
dense frequency grid, and stability from the roots of the characteristic polynomial with the
delay replaced by a high-order Padé approximant.
"""

from __future__ import annotations

import control
import numpy as np
import pytest

from hil.design.pid import design_pid
from hil.design.plant import DelayedPlant

CASES = {
    # Three lags, no delay: the optimum lies above a ki range the circle forbids.
    "three lags, PID": (DelayedPlant((1.0,), (1.0, 3.0, 3.0, 1.0), 0.0), 1.4, False),
    "first order + delay, PI": (DelayedPlant((1.0,), (1.0, 1.0), 0.5), 1.4, True),
    "integrator + lag + delay, PID": (DelayedPlant((1.0,), (1.0, 1.0, 0.0), 0.1), 1.6, False),
}


def _min_distance(plant, kp, ki, kd, w):
    p = plant.freqresp(w)
    c = kp[:, None] + 1j * (kd[:, None] * w[None, :] - ki / w[None, :])
    return np.abs(1.0 + c * p[None, :]).min(axis=1)


def _stable(plant, kp, ki, kd):
    num, den = np.asarray(plant.num), np.asarray(plant.den)
    if plant.delay > 0:
        pn, pd = control.pade(plant.delay, 10)
        num, den = np.polymul(num, pn), np.polymul(den, pd)
    char = np.polyadd(np.polymul([1.0, 0.0], den), np.polymul([kd, kp, ki], num))
    return bool(np.max(np.roots(char).real) < 0)


def _feasible_stable(plant, r, ki, kps, kds, w):
    kp, kd = (m.ravel() for m in np.meshgrid(kps, kds, indexing="ij"))
    found = []
    for i in range(0, kp.size, 200):
        d = _min_distance(plant, kp[i:i + 200], ki, kd[i:i + 200], w)
        for j in np.nonzero(d >= r)[0]:
            if _stable(plant, kp[i + j], ki, kd[i + j]):
                found.append((kp[i + j], kd[i + j]))
    return found


@pytest.mark.parametrize("name", list(CASES))
def test_no_gains_with_larger_ki_meet_the_constraint(name):
    plant, ms, pi_only = CASES[name]
    r = 1.0 / ms
    d = design_pid(plant, ms, pi_only=pi_only)
    w = np.logspace(-3, 3, 8000)
    # The design itself meets the constraint and is stable.
    assert _min_distance(plant, np.array([d.kp]), d.ki, np.array([d.kd]), w)[0] >= r * (1 - 1e-4)
    assert _stable(plant, d.kp, d.ki, d.kd)
    assert d.ms_achieved == pytest.approx(ms, rel=1e-4)
    assert len(d.tangency_rad_s) >= 1
    # Dense around the optimum, coarse (log) far away.
    near_kp = d.kp * np.linspace(0.5, 1.5, 61)
    near_kd = np.array([0.0]) if pi_only else d.kd * np.linspace(0.5, 1.5, 61)
    far_kp = d.kp * np.logspace(-2, 1, 31)
    far_kd = np.array([0.0]) if pi_only else np.concatenate([[0.0], d.kd * np.logspace(-2, 1,
                                                                                       31)])
    if pi_only:
        near_kp = d.kp * np.linspace(0.5, 1.5, 2001)
    for kps, kds in ((near_kp, near_kd), (far_kp, far_kd)):
        assert not _feasible_stable(plant, r, d.ki * 1.002, kps, kds, w), name
    # The grid is fine enough to see the feasible region just below the optimum.
    assert _feasible_stable(plant, r, d.ki * 0.98, near_kp, near_kd, w)

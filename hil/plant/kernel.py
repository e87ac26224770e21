"""The semi-implicit tick of `hil.plant.model`, compiled (numba, cached on disk).

The same equations, in the same order of floating-point operations, as
`Cylinder._step_semi_implicit`'s scalar path: one tick costs about a microsecond instead of
11–35 µs of interpreted Python on the plant's 0.5 ms tick (bench/bench_plant_step.py). The
interpreted form stays the reference; tests/test_model.py holds the two to 1e-12.

Compilation happens once per machine (`cache=True` keeps the machine code beside this file, or
in numba's user cache directory where that is not writable) and the first call is made by
`warm()` when a cylinder is built, never inside a tick. Without numba the model falls back to
the interpreted step, and `available()` says so.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

log = logging.getLogger(__name__)

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency; an odd install may lack it
    njit = None

# Indices into the parameter vector `p` of `step`.
(P_H, P_DECAY, P_A, P_M, P_PS, P_BETA, P_K, P_DELTA, P_STROKE, P_FC, P_DFS, P_VS, P_DS,
 P_VISC) = range(14)
N_PARAMS = 14


def _step(s: np.ndarray, u: float, n: int, p: np.ndarray) -> None:
    """Advance state `s` = [x, v, p_L, x_s] one tick of `n` substeps under held command u."""
    h, spool_decay, a, m = p[P_H], p[P_DECAY], p[P_A], p[P_M]
    ps, beta, k, delta, stroke = p[P_PS], p[P_BETA], p[P_K], p[P_DELTA], p[P_STROKE]
    fc, dfs, vs, ds, visc = p[P_FC], p[P_DFS], p[P_VS], p[P_DS], p[P_VISC]
    x, v, pl, xs = s[0], s[1], s[2], s[3]
    for _ in range(n):
        xs = u + (xs - u) * spool_decay
        axs = abs(xs) - delta
        z = (1.0 if xs > 0 else -1.0 if xs < 0 else 0.0) * (axs if axs > 0.0 else 0.0)
        sz = 1.0 if z > 0 else -1.0 if z < 0 else 0.0
        dp = 0.5 * (ps - sz * pl)
        q = z * k * math.sqrt(dp if dp > 0.0 else 0.0)
        v_free = (v + h / m * a * pl) / visc
        r = abs(v / vs)
        e = r * r if ds == 2.0 else r ** ds
        bound = h / m * (fc + dfs * math.exp(-e)) / visc
        if abs(v_free) <= bound:
            v = 0.0
        else:
            v = v_free - (1.0 if v_free > 0 else -1.0 if v_free < 0 else 0.0) * bound
        x = x + h * v
        if x <= 0.0 or x >= stroke:
            v = 0.0
        x = 0.0 if x < 0.0 else stroke if x > stroke else x
        pl = pl + h * beta * (q - a * v)
        pl = -ps if pl < -ps else ps if pl > ps else pl
    s[0], s[1], s[2], s[3] = x, v, pl, xs


step = njit(cache=True, nogil=True)(_step) if njit is not None else None


def available() -> bool:
    return step is not None


def warm() -> float:
    """Compile (or load from the cache) and run once; returns the seconds it took."""
    if step is None:
        return 0.0
    t0 = time.perf_counter()
    step(np.zeros(4), 0.0, 1, np.ones(N_PARAMS))
    dt = time.perf_counter() - t0
    log.debug("hydraulics kernel ready in %.3f s", dt)
    return dt

"""The offline closed loop, compiled: `hil sim`'s loop and its metrics for many runs at once.

The same arithmetic as the vectorised numpy path of `hil.sim.engine.simulate` (which stays the
reference: tests/test_sim_kernel.py holds the two to 1e-9 on positions and commands), for the
nonlinear cylinder (`hil.plant.kernel.step`) or a linear plant (its ZOH state space):

- the channel: sample j is seen at period ceil((j dt + d_up_j)/T); the controller answers the
  newest sample seen; command c reaches the plant at tick ceil((c T + d_dn_c)/dt), and the plant
  applies the newest command that has arrived (the delays are given, drawn by the caller);
- the 2DOF law of `hil.law.pid2dof.TwoDofPid` (set-point filter, measurement filter with its
  derivative output, trapezoidal integrator with back-calculation, saturation, inverse
  dead-zone), its filters given as the same discrete state-space matrices;
- the metrics of `hil.sim.metrics.tracking_metrics`, computed as the run goes (no trajectory is
  kept unless asked), and the RTT the plant measures.

Runs are independent and spread over the CPU's cores (numba `prange`); each run is one
sequential loop over ticks, so a run's result does not depend on how runs are split.
"""

from __future__ import annotations

import math

import numpy as np

from hil.plant import kernel as plant_kernel

try:
    from numba import njit, prange
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None
    prange = range

# Columns of the metrics array, in this order (`hil.sim.metrics.METRIC_NAMES` + the rest).
METRICS = ("overshoot", "rise_time_s", "settling_time_2_s", "settling_time_5_s",
           "steady_state_error_m", "iae", "u_peak", "u_rms", "unstable", "undamped",
           "rtt_mean_s", "rtt_p99_s")
_EPS = 1e-9


def _run(r: int, up: np.ndarray, dn: np.ndarray, dt: float, ts: float, ratio: int,
         ref_ctrl: np.ndarray, ref_tick: np.ndarray, x0: float, linear: bool,
         pp: np.ndarray, substeps: int, resolution: float,
         lin_a: np.ndarray, lin_b: np.ndarray, lin_c: np.ndarray,
         law: np.ndarray, fsp: np.ndarray, fn: np.ndarray,
         seg: np.ndarray, metrics: np.ndarray, store: bool,
         out_x: np.ndarray, out_u: np.ndarray, out_cmd: np.ndarray) -> None:
    n_ticks = up.shape[0]
    n_ctrl = dn.shape[0]
    # -- channel: which sample each period sees, which command each tick applies ----------
    echo = np.full(n_ctrl, -1, dtype=np.int64)
    for j in range(n_ticks):
        p = int(math.ceil((j * dt + up[j]) / ts - _EPS))
        if p < n_ctrl and j > echo[p]:
            echo[p] = j
    for c in range(1, n_ctrl):
        if echo[c - 1] > echo[c]:
            echo[c] = echo[c - 1]
    newest = np.full(n_ticks, -1, dtype=np.int64)
    arrival = np.empty(n_ctrl, dtype=np.int64)
    for c in range(n_ctrl):
        a = int(math.ceil((c * ts + dn[c]) / dt - _EPS))
        arrival[c] = a
        if 0 <= a < n_ticks and c > newest[a]:
            newest[a] = c
    for i in range(1, n_ticks):
        if newest[i - 1] > newest[i]:
            newest[i] = newest[i - 1]
    # -- law coefficients (hil.law.pid2dof): kp, ki, kd, b, T, limit, antiwindup, Tt, overlap, band
    # --
    kp, ki, kd, b, period, limit = law[0], law[1], law[2], law[3], law[4], law[5]
    antiwindup, tt, overlap, band = law[6] != 0.0, law[7], law[8], law[9]
    has_fsp = fsp[0] != 0.0
    # fsp: [has, ad, bd, cd, dd, ss]; fn: ad(4), bd(2), cd(4), dd(2), ss(2)
    r0 = ref_ctrl[0]
    xsp = fsp[5] * r0
    xf0, xf1 = fn[12] * x0, fn[13] * x0
    s_int = 0.0 - kp * (b * r0 - x0) - 0.5 * period * ki * (r0 - x0)
    # -- plant ------------------------------------------------------------------------------
    state = np.zeros(4)
    state[0] = x0
    xl = np.zeros(lin_a.shape[0])
    cmd = np.zeros(n_ctrl)
    x_meas = np.empty(n_ticks)
    last_echo = -2
    for i in range(n_ticks):
        if linear:
            pos = x0
            for k in range(xl.shape[0]):
                pos += lin_c[k] * xl[k]
        else:
            pos = state[0]
            if resolution > 0:
                pos = np.round(pos / resolution) * resolution
        x_meas[i] = pos
        if i % ratio == 0:
            c = i // ratio
            j = echo[c]
            y = x_meas[j] if j >= 0 else x0
            ref = ref_ctrl[c]
            if has_fsp:
                r_f = fsp[3] * xsp + fsp[4] * ref
                xsp = fsp[1] * xsp + fsp[2] * ref
            else:
                r_f = ref
            y_f = fn[4] * xf0 + fn[5] * xf1 + fn[10] * y
            dy_f = fn[6] * xf0 + fn[7] * xf1 + fn[11] * y
            n0 = fn[0] * xf0 + fn[1] * xf1 + fn[8] * y
            n1 = fn[2] * xf0 + fn[3] * xf1 + fn[9] * y
            xf0, xf1 = n0, n1
            e = r_f - y_f
            pterm = kp * (b * r_f - y_f)
            dterm = -kd * dy_f
            iterm = s_int + 0.5 * period * ki * e
            v = pterm + iterm + dterm
            v_sat = -limit if v < -limit else limit if v > limit else v
            ds = ki * e
            if antiwindup:
                ds = ds + (v_sat - v) / tt
            if j != last_echo:
                s_int = s_int + period * ds
            last_echo = j
            if overlap == 0.0:
                u = v_sat
            else:
                sgn = 1.0 if v_sat > 0 else -1.0 if v_sat < 0 else 0.0
                if band > 0 and abs(v_sat) < band:
                    u = v_sat * (1.0 + overlap / band)
                else:
                    u = v_sat + overlap * sgn
            u = -1.0 if u < -1.0 else 1.0 if u > 1.0 else u
            cmd[c] = u
        a = newest[i]
        ua = cmd[a] if a >= 0 else 0.0
        if store:
            out_x[r, i] = pos
            out_u[r, i] = ua
        if linear:
            nxt = np.zeros(xl.shape[0])
            for k in range(xl.shape[0]):
                acc = lin_b[k] * ua
                for m in range(xl.shape[0]):
                    acc += lin_a[k, m] * xl[m]
                nxt[k] = acc
            xl = nxt
        else:
            uu = 0.0 if ua != ua else (-1.0 if ua < -1.0 else 1.0 if ua > 1.0 else ua)
            plant_kernel.step(state, uu, substeps, pp)
    if store:
        for c in range(n_ctrl):
            out_cmd[r, c] = cmd[c]
    # -- metrics (hil.sim.metrics.tracking_metrics, per segment, then the worst over them) -----
    nan = np.nan
    overshoot = 0.0
    any_seg = seg.shape[0] > 0
    if not any_seg:
        overshoot = nan
    rise_sum, rise_n = 0.0, 0
    settle2, settle5 = -math.inf, -math.inf
    settle2_nan, settle5_nan = False, False
    sse_best, sse_abs = nan, -1.0
    settled = True
    growing = False
    for s in range(seg.shape[0]):
        start, stop = int(seg[s, 0]), int(seg[s, 1])
        before, amp = seg[s, 2], seg[s, 3] - seg[s, 2]
        n = stop - start
        emax = -math.inf
        i10, i90 = -1, -1
        last2, last5 = -1, -1
        for k in range(n):
            e = (x_meas[start + k] - before) / amp
            if e > emax:
                emax = e
            if i10 < 0 and e >= 0.1:
                i10 = k
            if i90 < 0 and e >= 0.9:
                i90 = k
            if abs(e - 1.0) > 0.02:
                last2 = k
            if abs(e - 1.0) > 0.05:
                last5 = k
        ov = emax - 1.0 if emax - 1.0 > 0.0 else 0.0
        if ov > overshoot:
            overshoot = ov
        if i10 >= 0 and i90 >= 0:
            rise_sum += (i90 * dt) - (i10 * dt)
            rise_n += 1
        for bnd in range(2):
            last = last2 if bnd == 0 else last5
            if last == n - 1:  # the final sample is outside the band: it never settled
                if bnd == 0:
                    settle2_nan = True
                else:
                    settle5_nan = True
                    settled = False
            else:
                value = 0.0 if last < 0 else (last + 1) * dt
                if bnd == 0:
                    settle2 = max(settle2, value)
                else:
                    settle5 = max(settle5, value)
        if n >= 4:
            early, late = 0.0, 0.0
            for k in range(n // 4, n // 2):
                early = max(early, abs((x_meas[start + k] - before) / amp - 1.0))
            for k in range(3 * n // 4, n):
                late = max(late, abs((x_meas[start + k] - before) / amp - 1.0))
            if late > 0.05 and late >= 0.8 * early:  # hil.sim.metrics.UNDAMPED_RATIO
                growing = True
        tail = max(1, n // 10)
        acc = 0.0
        for k in range(n - tail, n):
            acc += x_meas[start + k] - seg[s, 3]
        sse = acc / tail
        if abs(sse) > sse_abs:
            sse_abs, sse_best = abs(sse), sse
    iae = 0.0
    for i in range(n_ticks):
        iae += abs(ref_tick[i] - x_meas[i]) * dt
    u_peak, u_sq = 0.0, 0.0
    for c in range(n_ctrl):
        u_peak = max(u_peak, abs(cmd[c]))
        u_sq += cmd[c] * cmd[c]
    rtt = np.empty(n_ctrl)
    nr = 0
    for c in range(n_ctrl):
        if echo[c] >= 0 and arrival[c] < n_ticks:
            rtt[nr] = (arrival[c] - echo[c]) * dt
            nr += 1
    metrics[r, 0] = overshoot
    metrics[r, 1] = rise_sum / rise_n if rise_n > 0 else nan
    metrics[r, 2] = nan if (settle2_nan or not any_seg) else settle2
    metrics[r, 3] = nan if (settle5_nan or not any_seg) else settle5
    metrics[r, 4] = sse_best
    metrics[r, 5] = iae
    metrics[r, 6] = u_peak
    metrics[r, 7] = math.sqrt(u_sq / n_ctrl) if n_ctrl > 0 else nan
    metrics[r, 8] = 0.0 if settled else 1.0
    metrics[r, 9] = 1.0 if growing else 0.0
    if nr > 0:
        part = np.sort(rtt[:nr])
        metrics[r, 10] = part.mean()
        metrics[r, 11] = np.percentile(part, 99.0)
    else:
        metrics[r, 10] = nan
        metrics[r, 11] = nan


def _all(d_up, d_dn, dt, ts, ratio, ref_ctrl, ref_tick, x0, linear, pp, substeps,
         resolution, lin_a, lin_b, lin_c, law, fsp, fn, seg, metrics, store, out_x, out_u,
         out_cmd):
    """Every run on the given channel delays (runs, ticks) and (runs, periods)."""
    for r in prange(d_up.shape[0]):
        _run(r, d_up[r], d_dn[r], dt, ts, ratio, ref_ctrl, ref_tick, x0, linear, pp,
             substeps, resolution, lin_a, lin_b, lin_c, law, fsp, fn, seg, metrics, store,
             out_x, out_u, out_cmd)


def _draw(u: float, x: np.ndarray, tail_u: np.ndarray, tail_x: np.ndarray, step: bool
          ) -> float:
    """The inverse CDF a table holds at probability u: `x` at the equal steps k/N of
    probability (an index, no search), `tail_x` at the log-spaced `tail_u` above 1 - 1/N.
    Linear between points, or, for a discrete law, the value at the first point at or above
    u."""
    n = x.shape[0] - 1
    f = u * n
    k = int(f)
    if k < n - 1:
        if step:
            return x[k + 1] if f > k else x[k]
        return x[k] + (f - k) * (x[k + 1] - x[k])
    if step:
        i = np.searchsorted(tail_u, u)
        return tail_x[min(i, tail_x.shape[0] - 1)]
    return np.interp(u, tail_u, tail_x)


def _path(n: int, gap: float, fifo: bool, step: bool, g_x: np.ndarray, g_u: np.ndarray,
          g_x_tail: np.ndarray, f_x: np.ndarray, f_u: np.ndarray, f_x_tail: np.ndarray
          ) -> np.ndarray:
    """One run's delays of n messages `gap` apart: independent draws from G, or the
    order-keeping link's e_k = max(e_{k-1} - gap, M_k), M_k ~ G(x)/G(x + gap) (hil.channel's
    FifoProcess on a regular grid), e_0 ~ G."""
    out = np.empty(n)
    e = 0.0
    for k in range(n):
        u = np.random.random()
        if fifo and k > 0:
            m = _draw(u, f_x, f_u, f_x_tail, False)
            e = max(e - gap, m)
        else:
            e = _draw(u, g_x, g_u, g_x_tail, step)
        out[k] = e
    return out


def _all_sampled(seeds, n_ticks, n_ctrl, up_tables, dn_tables, up_fifo, dn_fifo, step, dt, ts,
                 ratio, ref_ctrl, ref_tick, x0, linear, pp, substeps, resolution, lin_a, lin_b,
                 lin_c, law, fsp, fn, seg, metrics):
    """Every run with its own channel, drawn from its seed (tables: G's and F's inverse CDFs,
    uplink and downlink): the same results whatever the runs' split over threads, processes
    or machines."""
    dummy = np.zeros((1, 1))
    for r in prange(seeds.shape[0]):
        np.random.seed(seeds[r])
        up = _path(n_ticks, dt, up_fifo, step, up_tables[0], up_tables[1], up_tables[2],
                   up_tables[3], up_tables[4], up_tables[5])
        dn = _path(n_ctrl, ts, dn_fifo, step, dn_tables[0], dn_tables[1], dn_tables[2],
                   dn_tables[3], dn_tables[4], dn_tables[5])
        _run(r, up, dn, dt, ts, ratio, ref_ctrl, ref_tick, x0, linear, pp, substeps,
             resolution, lin_a, lin_b, lin_c, law, fsp, fn, seg, metrics, False, dummy,
             dummy, dummy)


if njit is not None:
    _run = njit(cache=True, nogil=True)(_run)
    _all = njit(cache=True, nogil=True, parallel=True)(_all)
    _draw = njit(cache=True, nogil=True)(_draw)
    _path = njit(cache=True, nogil=True)(_path)
    _all_sampled = njit(cache=True, nogil=True, parallel=True)(_all_sampled)


TABLE_STEPS = 20_000  # equal steps of probability in a table
TAIL_POINTS = 200     # log-spaced tail quantiles, from 1 - 1/TABLE_STEPS down to 1e-12


def delay_tables(model: object, gap: float, fifo: bool) -> tuple[np.ndarray, ...]:
    """Inverse-CDF tables of a delay model for `_path`: G^-1 and, for an order-keeping link
    with messages `gap` apart, F^-1 with F(x) = G(x)/G(x + gap); each as its values at
    k/TABLE_STEPS (k = 0..TABLE_STEPS) and at the tail probabilities: (g_x, tail_u, g_tail,
    f_x, tail_u, f_tail).

    F is evaluated on a fine grid near the minimum (20 points per gap over 400 gaps, where it
    rises on the scale of the gap) joined with G's quantiles, then inverted onto the same
    probabilities. Linear interpolation between the points moves a drawn delay's CDF by far
    less than a Monte Carlo run resolves."""
    from hil.channel import ConstDelay

    u = np.linspace(0.0, 1.0, TABLE_STEPS + 1)
    tail_u = 1.0 - np.logspace(math.log10(1.0 / TABLE_STEPS), -12, TAIL_POINTS)
    probs = np.concatenate([u[:-1], tail_u])
    gx = np.maximum.accumulate(np.asarray(model.ppf(probs), dtype=float))  # type: ignore
    g_x, g_tail = gx[:TABLE_STEPS], gx[TABLE_STEPS:]
    g_x = np.append(g_x, g_tail[0])  # the value at 1 - 1/N closes the equal steps
    if not fifo or isinstance(model, ConstDelay):
        return g_x, tail_u, g_tail, g_x, tail_u, g_tail
    lo, hi = float(gx[0]), float(gx[-1])
    fine = lo + np.arange(20 * 400 + 1) * (gap / 20)
    x = np.unique(np.concatenate([fine[fine < hi], gx]))
    g = np.asarray(model.cdf(x), dtype=float)  # type: ignore[attr-defined]
    g_next = np.asarray(model.cdf(x + gap), dtype=float)  # type: ignore[attr-defined]
    f = np.divide(g, g_next, out=np.zeros_like(g), where=g_next > 0)
    f = np.maximum.accumulate(np.clip(f, 0.0, 1.0))
    keep = np.concatenate([[True], np.diff(f) > 0])  # interp needs increasing abscissae
    f, x = f[keep], x[keep]
    f_all = np.interp(probs, f, x)
    f_x, f_tail = f_all[:TABLE_STEPS], f_all[TABLE_STEPS:]
    return g_x, tail_u, g_tail, np.append(f_x, f_tail[0]), tail_u, f_tail


def available() -> bool:
    """True when numba compiles the kernel (else `hil.sim.engine` runs the numpy path)."""
    return njit is not None

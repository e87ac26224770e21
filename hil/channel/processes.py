"""Delay processes: a model made a seeded, per-message delay sequence, in order or not.

`make_process` (or `parse_process` from ``independent``, ``ar1:tau=S``, ``hold:tau=S``,
``fifo``) turns a model into a seeded per-message delay sequence:

``independent``
    Independent draws; messages may overtake each other (fine for zenoh, which may reorder).
``ar1``
    A Gaussian copula over an Ornstein-Uhlenbeck/AR(1) latent process: every delay has the
    model's distribution, consecutive delays are correlated with correlation time ``tau``.
``hold``
    A draw held for exponentially distributed times of mean ``tau``.
``fifo``
    The delays an order-keeping link releases, with exactly the model's distribution at any
    message times: a continuous-time process in which each message's window of length ``dt``
    (its actual gap) contributes a draw from ``G(x)/G(x+dt)``, then FIFO; never reorders, and
    needs no message interval.

`ordered_release` applies FIFO order to any delay sequence (what a TCP link does to it).
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import special

from hil.channel.models import (
    ConstDelay,
    DelayModel,
    GammaDelay,
    LognormalDelay,
    NormalDelay,
    TraceDelay,
    UniformDelay,
    parse_delay,
)
from hil.core.errors import ConfigError
from hil.core.spec import (
    check_keys,
    require_keys,
    spec_number,
    split_spec,
)

log = logging.getLogger(__name__)


def _as_times(times_s: ArrayLike, runs: int | None) -> np.ndarray:
    t = np.asarray(times_s, dtype=float)
    if t.ndim not in (1, 2):
        raise ValueError(f"times must be 1-D or 2-D (runs, messages), got shape {t.shape}")
    if t.ndim == 2 and runs is not None and runs != t.shape[0]:
        raise ValueError(f"runs={runs} does not match times of shape {t.shape}")
    if np.any(np.diff(t, axis=-1) < 0):
        raise ValueError("message times must not decrease")
    if t.ndim == 1 and runs is not None:
        t = np.broadcast_to(t, (runs, t.size))
    return t


def _u_from_latent(x: np.ndarray) -> np.ndarray:
    # Phi(x) kept strictly inside (0, 1) so that ppf never returns inf.
    tiny = np.finfo(float).tiny
    return np.clip(special.ndtr(x), tiny, 1.0 - np.finfo(float).epsneg)


class DelayProcess(ABC):
    """A per-message delay sequence drawn from a `DelayModel`, seeded.

    ``next(t)`` continues one sequence for messages arriving at ``t`` (s, non-decreasing);
    ``sample_path(times)`` draws fresh, independent realisations for whole arrays of message
    times at once (it does not touch the state of ``next``).
    """

    mode: str = ""

    def __init__(self, model: DelayModel, seed: Any) -> None:
        self.model = model
        self.rng = np.random.default_rng(seed)
        self._last_t: float | None = None

    def _dt(self, t: float) -> float:
        if self._last_t is None:
            self._last_t = t
            return math.inf
        dt = t - self._last_t
        if dt < 0:
            raise ValueError(f"arrival time {t!r} s is before the previous one {self._last_t!r} s")
        self._last_t = t
        return dt

    @abstractmethod
    def next(self, arrival_time_s: float) -> float:
        """The delay in seconds for the next message, arriving at ``arrival_time_s``."""

    def sample_path(self, times_s: ArrayLike, runs: int | None = None) -> np.ndarray:
        """Delays for messages at ``times_s``: shape (n,), (runs, n) when ``runs`` is given,
        or the shape of a 2-D ``times_s`` (one row per run, each an independent path)."""
        t = _as_times(times_s, runs)
        if t.size == 0:
            return np.empty(t.shape)
        return self._path(t.reshape(-1, t.shape[-1])).reshape(t.shape)

    @abstractmethod
    def _path(self, rows: np.ndarray) -> np.ndarray:
        """Delays for a non-empty (runs, n) array of non-decreasing message times."""


class IndependentProcess(DelayProcess):
    """Independent draws (a cycling trace walks through its values in order)."""

    mode = "independent"
    _BATCH = 1024

    def __init__(self, model: DelayModel, seed: Any = None) -> None:
        super().__init__(model, seed)
        self._buffer = np.empty(0)
        self._pos = 0
        self._cycle = isinstance(model, TraceDelay) and model.mode == "cycle"
        if self._cycle:
            self._pos = int(self.rng.integers(0, model.values.size))  # type: ignore[union-attr]

    def next(self, arrival_time_s: float) -> float:
        self._dt(arrival_time_s)
        if self._cycle:
            tr: TraceDelay = self.model  # type: ignore[assignment]
            value = tr._quantise(np.asarray(tr.values[self._pos] * tr.factor))
            self._pos = (self._pos + 1) % tr.values.size
            return float(value)
        if self._pos >= self._buffer.size:
            self._buffer = self.model.sample(self.rng, self._BATCH)
            self._pos = 0
        value = self._buffer[self._pos]
        self._pos += 1
        return float(value)

    def _path(self, rows: np.ndarray) -> np.ndarray:
        return self.model.sample(self.rng, rows.shape)


class AR1Process(DelayProcess):
    """Gaussian copula over an AR(1) (sampled Ornstein-Uhlenbeck) latent process.

    ``x_k = rho_k x_{k-1} + sqrt(1 - rho_k**2) eps_k`` with ``rho_k = exp(-dt_k / tau)``, the
    latent starts stationary (``x_0 ~ N(0, 1)``), and ``delay_k = F^-1(Phi(x_k))`` with ``F``
    the model's CDF: every delay has exactly the model's distribution, and consecutive delays
    have the rank correlation ``(6/pi) asin(rho/2)`` of a Gaussian copula.

    For parametric models ``F^-1(Phi(x))`` is tabulated once on ``|x| <= 8.5`` in steps of
    0.001 (the upper half through the inverse survival function, so the tail keeps its
    precision) and interpolated linearly: several times faster than the special functions,
    with a relative error below 1e-5 (``|x| > 8.5`` has probability 1e-17). The quantum is
    applied after the table. Traces use their exact empirical quantiles.
    """

    mode = "ar1"
    _X_MAX = 8.5
    _X_STEP = 0.001

    def __init__(self, model: DelayModel, correlation_time_s: float, seed: Any = None) -> None:
        super().__init__(model, seed)
        self.correlation_time_s = float(correlation_time_s)
        self._x = 0.0

    def rho(self, dt_s: float) -> float:
        """Lag correlation of the latent process for messages ``dt_s`` apart."""
        return math.exp(-dt_s / self.correlation_time_s)

    def next(self, arrival_time_s: float) -> float:
        dt = self._dt(arrival_time_s)
        eps = float(self.rng.standard_normal())
        if math.isinf(dt):
            self._x = eps
        else:
            r = self.rho(dt)
            self._x = r * self._x + math.sqrt(1.0 - r * r) * eps
        return float(self.to_delay(np.asarray(self._x)))

    @cached_property
    def _table(self) -> tuple[np.ndarray, np.ndarray] | None:
        m = self.model
        if isinstance(m, TraceDelay):
            return None
        x = np.linspace(-self._X_MAX, self._X_MAX, int(round(2 * self._X_MAX / self._X_STEP)) + 1)
        lower = m._ppf_base(special.ndtr(np.minimum(x, 0.0)))
        upper = m._isf_base(special.ndtr(-np.maximum(x, 0.0)))  # keeps the tail's precision
        return x, np.where(x < 0, lower, upper) * m.factor

    def to_delay(self, x: np.ndarray) -> np.ndarray:
        """Map latent standard-normal values to delays with the model's distribution."""
        if self._table is None:
            return np.asarray(self.model.ppf(_u_from_latent(x)), dtype=float)
        grid, values = self._table
        # Uniform grid: the cell index is arithmetic, no search (np.interp bisects).
        pos = (np.clip(x, grid[0], grid[-1]) - grid[0]) / self._X_STEP
        i = np.minimum(pos.astype(np.intp), values.size - 2)
        frac = pos - i
        return self.model._quantise(values[i] + frac * (values[i + 1] - values[i]))

    def latent_path(self, times_s: ArrayLike, runs: int | None = None) -> np.ndarray:
        """The standard-normal latent AR(1) path behind `sample_path`."""
        t = _as_times(times_s, runs)
        if t.size == 0:
            return np.empty(t.shape)
        return self._latent(t.reshape(-1, t.shape[-1])).reshape(t.shape)

    def _latent(self, rows: np.ndarray) -> np.ndarray:
        eps = self.rng.standard_normal(rows.shape)
        if rows.shape[1] == 1:
            return eps
        dt = np.diff(rows, axis=1)
        rho = np.exp(-dt / self.correlation_time_s)
        if np.allclose(rho, rho[0, 0], rtol=0.0, atol=1e-12):
            # Regular message times: one IIR filter over all rows at once.
            r = float(rho[0, 0])
            x = np.empty_like(eps)
            x[:, 0] = eps[:, 0]
            from scipy.signal import lfilter  # lazily, see _stats

            x[:, 1:] = lfilter(
                [math.sqrt(1.0 - r * r)], [1.0, -r], eps[:, 1:], axis=1, zi=r * eps[:, :1]
            )[0]
        else:
            gain = np.sqrt(1.0 - rho * rho)
            x = np.empty_like(eps)
            x[:, 0] = eps[:, 0]
            for k in range(1, rows.shape[1]):
                x[:, k] = rho[:, k - 1] * x[:, k - 1] + gain[:, k - 1] * eps[:, k]
        return x

    def _path(self, rows: np.ndarray) -> np.ndarray:
        return self.to_delay(self._latent(rows))


class HoldProcess(DelayProcess):
    """A draw held until the next event of a Poisson process of rate 1/tau.

    Between messages ``dt`` apart the delay is redrawn with probability ``1 - exp(-dt/tau)``
    (always for the first message), so the delay's autocorrelation is ``exp(-dt/tau)``. A
    cycling trace advances to its next value at each redraw.
    """

    mode = "hold"

    def __init__(self, model: DelayModel, correlation_time_s: float, seed: Any = None) -> None:
        super().__init__(model, seed)
        self.correlation_time_s = float(correlation_time_s)
        self._inner = IndependentProcess(model, self.rng)
        self._value = 0.0

    def next(self, arrival_time_s: float) -> float:
        dt = self._dt(arrival_time_s)
        if math.isinf(dt) or self.rng.random() >= math.exp(-dt / self.correlation_time_s):
            self._value = self._inner.next(arrival_time_s)
        return self._value

    def _path(self, rows: np.ndarray) -> np.ndarray:
        stay = np.exp(-np.diff(rows, axis=1) / self.correlation_time_s)
        redraw = np.ones(rows.shape, dtype=bool)
        redraw[:, 1:] = self.rng.random(stay.shape) >= stay
        segment = np.cumsum(redraw, axis=1) - 1
        draws = self.model.sample(self.rng, rows.shape)
        return np.take_along_axis(draws, segment, axis=1)


class _ContinuousLaw:
    """Cdf, pdf and quantile function of a continuous model on ``[lo, inf)``, built from
    `scipy.special` and `math`: the fifo process evaluates them a few times per message, where
    the generic `DelayModel.cdf` costs 2-180 us a call (the truncated normal goes through
    scipy.stats). ``cdf``/``pdf``/``ppf`` take arrays, ``cdf1``/``pdf1``/``ppf1`` floats.
    Callers keep ``x >= lo`` (``x > lo`` for the pdf)."""

    lo: float
    cdf: Callable[[np.ndarray], np.ndarray]
    pdf: Callable[[np.ndarray], np.ndarray]
    ppf: Callable[[np.ndarray], np.ndarray]
    cdf1: Callable[[float], float]
    pdf1: Callable[[float], float]
    ppf1: Callable[[float], float]

    def __init__(self, model: DelayModel) -> None:
        f = model.factor
        self.lo = float(model.ppf(0.0))
        if isinstance(model, GammaDelay):
            k, theta, loc = model.shape, model.scale * f, model.loc * f
            inv, log_norm = 1.0 / theta, math.lgamma(k)
            self.cdf = lambda x: special.gammainc(k, (x - loc) * inv)
            self.cdf1 = lambda x: float(special.gammainc(k, (x - loc) * inv))
            self.pdf = lambda x: np.exp(
                special.xlogy(k - 1.0, (x - loc) * inv) - (x - loc) * inv - log_norm) * inv
            self.pdf1 = lambda x: math.exp(
                (k - 1.0) * math.log((x - loc) * inv) - (x - loc) * inv - log_norm) * inv
            self.ppf = lambda u: loc + theta * special.gammaincinv(k, u)
            self.ppf1 = lambda u: loc + theta * float(special.gammaincinv(k, u))
        elif isinstance(model, UniformDelay):
            a, b = model.low * f, model.high * f
            inv = 1.0 / (b - a)
            self.cdf = lambda x: np.minimum((x - a) * inv, 1.0)
            self.cdf1 = lambda x: min((x - a) * inv, 1.0)
            self.pdf = lambda x: np.where(x < b, inv, 0.0)
            self.pdf1 = lambda x: inv if x < b else 0.0
            self.ppf = lambda u: a + u * (b - a)
            self.ppf1 = lambda u: a + u * (b - a)
        elif isinstance(model, NormalDelay):
            mu, sd = model.mu * f, model.sd * f
            below = float(special.ndtr(-mu / sd))  # the mass the truncation at 0 removes
            kept = float(special.ndtr(mu / sd))
            dens = 1.0 / (sd * math.sqrt(2.0 * math.pi) * kept)
            self.cdf = lambda x: (special.ndtr((x - mu) / sd) - below) / kept
            self.cdf1 = lambda x: (float(special.ndtr((x - mu) / sd)) - below) / kept
            self.pdf = lambda x: np.exp(-0.5 * ((x - mu) / sd) ** 2) * dens
            self.pdf1 = lambda x: math.exp(-0.5 * ((x - mu) / sd) ** 2) * dens
            self.ppf = lambda u: mu + sd * special.ndtri(below + u * kept)
            self.ppf1 = lambda u: mu + sd * float(special.ndtri(below + u * kept))
        elif isinstance(model, LognormalDelay):
            loc, mu, sigma = model.loc * f, model.mu + math.log(f), model.sigma
            dens = 1.0 / (sigma * math.sqrt(2.0 * math.pi))

            def cdf(x: np.ndarray) -> np.ndarray:
                with np.errstate(divide="ignore"):  # x == loc: log 0 = -inf, cdf 0
                    return special.ndtr((np.log(x - loc) - mu) / sigma)

            self.cdf = cdf
            self.cdf1 = lambda x: float(special.ndtr((math.log(x - loc) - mu) / sigma)) \
                if x > loc else 0.0
            self.pdf = lambda x: np.exp(
                -0.5 * ((np.log(x - loc) - mu) / sigma) ** 2) * dens / (x - loc)
            self.pdf1 = lambda x: math.exp(
                -0.5 * ((math.log(x - loc) - mu) / sigma) ** 2) * dens / (x - loc)
            self.ppf = lambda u: loc + np.exp(mu + sigma * special.ndtri(u))
            self.ppf1 = lambda u: loc + math.exp(mu + sigma * float(special.ndtri(u)))
        else:
            raise ConfigError(f"fifo mode has no continuous law for {model.spec!r}")


class FifoProcess(DelayProcess):
    """The delays an order-keeping link releases, with exactly the model's law ``G`` at every
    message, for any message times.

    The link is a continuous-time process: marks ``(s, y)`` of a Poisson process with intensity
    ``ds nu(dy)``, ``nu((y, inf)) = N(y) = g(y)/G(y)`` (the reverse hazard; decreasing when
    ``G`` is log-concave, as for every parametric model here), and the delay a message sent at
    ``t`` gets is ``e(t) = sup over marks with s <= t of (y - (t - s))``: each mark is a draw
    that ages at slope -1 while it waits. Then ``P(e(t) <= x) = exp(-int_x^inf N) = G(x)`` at
    every ``t``, and ``t + e(t)`` never decreases, so messages leave in order. Between two
    messages ``gap`` apart, ``e_k = max(e_{k-1} - gap, M_k)`` with ``M_k`` the best mark of the
    window, independent of the past, ``P(M_k <= x) = F_gap(x) = G(x) / G(x + gap)``: the law
    is exact for the actual gap of every message, whatever the gaps (as long as they do not
    depend on the delays drawn); nothing about the message rate is configured.

    Per message, with ``U`` uniform: if ``U <= F_gap(c) = G(c) / G(e_{k-1})`` for
    ``c = e_{k-1} - gap``, no mark of the window beats the decayed delay and ``e_k = c`` (one
    evaluation of ``G``: ``G(e_{k-1})`` is kept from the step before); otherwise ``e_k`` is the
    root of ``log G(x) - log G(x + gap) = log U`` in ``(c, G^-1(U)]``, found by Newton's method
    in ``log(x - min)`` inside that bracket (a few evaluations). The root is located to a
    relative ``1e-10`` of ``x - min``; an error ``delta`` in a root moves every later delay by
    at most ``delta`` (``max`` is 1-Lipschitz: errors do not add up), so the law of each delay
    is ``G`` to within ``1e-10 * sup (x - min) g(x)`` (5e-11 for the default gamma). The
    first message gets ``G^-1(U)``. No tables: `next` needs nothing at start-up.

    ``next(t)`` with ``t`` at or before the latest time seen (the same anchor twice, or one
    that comes late) returns ``e - (t - t_latest)``: the message leaves with the latest one,
    so order is kept, and the process does not advance; such a delay is longer than ``G``
    says by the anchor's lateness. `sample_path` takes the same steps from the same uniforms
    on the actual gaps of each row, vectorised (`_path`).

    Traces and quantised models are refused (the queue's delays would fall off their values).
    There is no interval parameter: the former ``fifo:interval=S`` drew every window from
    ``F_S`` whatever the real gaps, which is exact only when the gaps are ``S``.
    """

    mode = "fifo"
    _TOL = 1e-10  # relative tolerance of the root in x - min
    _MAX_ITER = 200  # Newton with bisection always converges long before this
    # sample_path's brackets: tables of F^-1 at CELLS equal steps of probability, for gaps
    # GAP_MIN * GAP_RATIO**j (between two neighbouring grid gaps F lies between theirs)
    _CELLS = 1024
    _GAP_MIN = 1e-6
    _GAP_RATIO = 2.0**0.25

    def __init__(self, model: DelayModel, seed: Any = None) -> None:
        super().__init__(model, seed)
        if isinstance(model, TraceDelay) or model.quantum > 0:
            raise ConfigError(
                f"fifo mode needs a continuous delay model, not {model.spec!r} (its released "
                "delays fall off the trace's or the quantum's values); use ar1 or hold"
            )
        self._const = float(model.mean()) if isinstance(model, ConstDelay) else None
        self._law = None if self._const is not None else _ContinuousLaw(model)
        self._tables: dict[float, np.ndarray] = {}
        self._t: float | None = None  # the process's clock: the latest message time
        self._e = 0.0
        self._ge = 0.0  # G(e)

    # -- one sequence ---------------------------------------------------------------------------
    def _uniform(self) -> float:
        u = self.rng.random()
        return u if u > 0.0 else 2.0**-54  # (0, 1): log U and G^-1(U) stay finite

    def next(self, arrival_time_s: float) -> float:
        t = float(arrival_time_s)
        if self._const is not None:
            return self._const
        law = self._law
        assert law is not None
        if self._t is None:
            self._t = t
            self._e = law.ppf1(self._uniform())
            self._ge = law.cdf1(self._e)
            return self._e
        u = self._uniform()  # one per message, used or not, as in sample_path
        gap = t - self._t
        if gap <= 0.0:  # leaves with the latest message; the clock does not go back
            return self._e - gap
        self._t = t
        self._e, self._ge = self._step(self._e, self._ge, gap, u)
        return self._e

    def _step(self, e: float, ge: float, gap: float, u: float) -> tuple[float, float]:
        """``(e_k, G(e_k))`` from ``(e_{k-1}, G(e_{k-1}))``, a gap > 0 and a uniform."""
        law = self._law
        assert law is not None
        c = e - gap
        if c > law.lo:
            gc = law.cdf1(c)
            if u * ge <= gc:  # no mark of the window beats the decayed delay
                return c, gc
            if gc > 0.0:
                return self._root(c, gap, u, gc, ge)  # G(c + gap) = G(e) is known
        return self._root(max(c, law.lo), gap, u, None, None)

    def _root(self, a: float, gap: float, u: float, ga: float | None,
              gad: float | None) -> tuple[float, float]:
        """``(x, G(x))`` for the root of ``h(x) = log G(x) - log G(x + gap) - log u`` in
        ``(a, G^-1(u)]``: safeguarded Newton in ``y = log(x - min)``, where ``log G`` is close
        to linear near the minimum. Starts at ``a`` when ``G(a), G(a + gap)`` are given."""
        law = self._law
        assert law is not None
        lo = law.lo
        log_u = math.log(u)
        y_hi = math.log(max(law.ppf1(u) - lo, 1e-300))  # G <= u there: h >= 0
        y_lo = math.log(a - lo) if a > lo else -math.inf
        if ga is not None and gad is not None:
            y, x, gx, gxd = y_lo, a, ga, gad
        else:
            y = y_hi
            x = lo + math.exp(y)
            gx, gxd = law.cdf1(x), law.cdf1(x + gap)
        for _ in range(self._MAX_ITER):
            h = math.log(gx) - math.log(gxd) - log_u if gx > 0.0 else -math.inf
            if h < 0.0:
                y_lo = y
            elif h > 0.0:
                y_hi = y
            else:
                break
            y_new = math.nan
            if gx > 0.0 and math.isfinite(h):
                slope = (x - lo) * (law.pdf1(x) / gx - law.pdf1(x + gap) / gxd)
                if slope > 0.0:
                    y_new = y - h / slope
            if abs(y_new - y) <= self._TOL:  # converged (a step this small stays inside)
                y = min(max(y_new, y_lo), y_hi)
                break
            if not y_lo < y_new <= y_hi:  # Newton left the bracket: bisect (in log space)
                y_new = 0.5 * (y_lo + y_hi) if y_lo > -math.inf else y_hi - 2.0
            if y_hi - y_lo <= self._TOL:
                y = y_new
                break
            y = y_new
            x = lo + math.exp(y)
            gx, gxd = law.cdf1(x), law.cdf1(x + gap)
        x = max(lo + math.exp(y), a)
        return x, law.cdf1(x)

    # -- whole arrays ---------------------------------------------------------------------------
    def _path(self, rows: np.ndarray) -> np.ndarray:
        """The same steps, in release times ``r_k = t_k + e_k = max(r_{k-1}, t_k + M_k)``
        (``M_k = F_gap^-1(U_k)`` from the same uniforms as `next`), vectorised along the
        messages too: every ``M_k`` gets a bracket from tables of ``F`` at gaps on a grid
        around its own (``F_gap`` falls as the gap grows), and only the ``M_k`` whose bracket
        reaches above the running maximum of the brackets' lower ends can matter; those are
        solved exactly, the rest never reach the release."""
        if self._const is not None:
            return np.full(rows.shape, self._const)
        # Rows are independent: blocks of about 2**20 messages bound the memory, and the
        # uniforms come out of the generator in the same order as for the whole array.
        step = max(1, 2**20 // rows.shape[1])
        return np.concatenate([self._block(rows[i:i + step])
                               for i in range(0, rows.shape[0], step)])

    def _block(self, rows: np.ndarray) -> np.ndarray:
        law = self._law
        assert law is not None
        u = self.rng.random(rows.shape)
        u[u == 0.0] = 2.0**-54
        gaps = np.diff(rows, axis=1)
        w = u[:, 1:]
        m_lo, m_hi = self._brackets(gaps, w)
        first = rows[:, :1] + law.ppf(u[:, :1])
        floor = np.maximum.accumulate(np.concatenate([first, rows[:, 1:] + m_lo], axis=1),
                                      axis=1)
        maybe = np.flatnonzero(rows[:, 1:] + m_hi > floor[:, :-1])
        m = m_lo.ravel()
        if maybe.size:
            bottom, top, wm = m_lo.ravel()[maybe], m_hi.ravel()[maybe], w.ravel()[maybe]
            open_top = np.isinf(top)  # the last cell of a table: G^-1(U) bounds it
            top[open_top] = law.ppf(wm[open_top])
            within = wm * self._CELLS % 1.0  # where U lies in its cell: a first guess
            m[maybe] = self._solve(bottom, top, gaps.ravel()[maybe], wm,
                                   bottom + within * (top - bottom))
        release = np.maximum.accumulate(
            np.concatenate([first, rows[:, 1:] + m.reshape(gaps.shape)], axis=1), axis=1)
        return release - rows

    def _brackets(self, gaps: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of ``F_gap^-1(u)`` (-inf for a zero gap: no window)."""
        k = self._CELLS
        cell = np.minimum((u * k).astype(np.intp), k - 1)
        positive = gaps[gaps > 0.0]
        if not positive.size:
            return np.full(gaps.shape, -math.inf), np.full(gaps.shape, -math.inf)
        g_min, g_max = float(positive.min()), float(positive.max())
        if g_max - g_min <= 1e-9 * g_max:
            # Regular gaps (up to float noise): the tables of the smallest and the largest
            lo_, hi_ = self._table(g_min)[cell], self._table(g_max)[cell + 1]
        else:
            with np.errstate(divide="ignore"):
                j = np.floor(np.log(gaps / self._GAP_MIN) / math.log(self._GAP_RATIO))
            n_grid = self._grid_size()
            # grid gap `below` <= gap < grid gap `above`; -1: under the grid, n_grid: beyond
            below = np.clip(j, -1, n_grid - 1).astype(np.intp)
            above = below + 1
            needed = np.unique(np.concatenate([below.ravel(), above.ravel()]))
            table = np.stack([self._table(self._grid_gap(int(g))) for g in needed])
            lo_ = table[np.searchsorted(needed, below), cell]
            hi_ = table[np.searchsorted(needed, above), cell + 1]
        zero = ~(gaps > 0.0)
        lo_[zero] = -math.inf
        hi_[zero] = -math.inf
        return lo_, hi_

    def _grid_size(self) -> int:
        """Grid gaps ``GAP_MIN * GAP_RATIO**j`` for j below this reach the gap beyond which
        ``F_gap`` is ``G`` to 1e-12 (every mark older than that has aged below the minimum)."""
        law = self._law
        assert law is not None
        span = float(self.model._isf_base(np.asarray(1e-12))) * self.model.factor - law.lo
        return int(math.ceil(math.log(max(span, self._GAP_MIN) / self._GAP_MIN)
                             / math.log(self._GAP_RATIO))) + 1

    def _grid_gap(self, j: int) -> float:
        """Grid gap j; 0 under the grid (``F_0 = 1``: ``min`` bounds below), inf beyond it
        (``F_inf = G``: ``G^-1`` bounds above)."""
        if j < 0:
            return 0.0
        if j >= self._grid_size():
            return math.inf
        return self._GAP_MIN * self._GAP_RATIO**j

    def _table(self, gap: float) -> np.ndarray:
        """``F_gap^-1(i / CELLS)`` for i = 0..CELLS (``min`` ... inf), cached by gap."""
        cached = self._tables.get(gap)
        if cached is not None:
            return cached
        law = self._law
        assert law is not None
        k = self._CELLS
        q = np.arange(1, k) / k
        if gap <= 0.0:
            inner = np.full(k - 1, law.lo)
        elif math.isinf(gap):
            inner = np.asarray(law.ppf(q), dtype=float)
        else:
            inner = self._solve(np.full(k - 1, law.lo), np.asarray(law.ppf(q), dtype=float),
                                np.full(k - 1, gap), q)
        table = np.concatenate([[law.lo], inner, [math.inf]])
        if len(self._tables) >= 512:  # regular gaps of ever new values: do not grow forever
            self._tables.clear()
        self._tables[gap] = table
        return table

    def _solve(self, x_lo: np.ndarray, x_hi: np.ndarray, gap: np.ndarray, u: np.ndarray,
               start: np.ndarray | None = None) -> np.ndarray:
        """``F_gap^-1(u)`` inside ``[x_lo, x_hi]`` across arrays: safeguarded Newton in
        ``y = log(x - min)`` on ``h(x) = log G(x) - log G(x + gap) - log u``, from ``start``
        (default: the bracket's middle in y)."""
        law = self._law
        assert law is not None
        lo = law.lo
        log_u = np.log(u)
        with np.errstate(divide="ignore"):
            y_lo = np.log(np.maximum(x_lo - lo, 0.0))
            y_hi = np.log(np.maximum(x_hi - lo, 1e-300))
            y = np.where(np.isfinite(y_lo), 0.5 * (y_lo + y_hi), y_hi) if start is None \
                else np.clip(np.log(np.maximum(start - lo, 1e-300)), y_lo, y_hi)
        active = np.arange(u.size)
        for _ in range(self._MAX_ITER):
            ya, yb, yy, d = y_lo[active], y_hi[active], y[active], gap[active]
            z = np.exp(yy)
            x = lo + z
            g0 = np.asarray(law.cdf(x), dtype=float)
            g1 = np.asarray(law.cdf(x + d), dtype=float)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                h = np.where(g0 > 0.0, np.log(g0) - np.log(g1) - log_u[active], -np.inf)
                slope = z * (law.pdf(x) / g0 - law.pdf(x + d) / g1)
                y_new = yy - h / slope
            ya = np.where(h < 0.0, yy, ya)
            yb = np.where(h > 0.0, yy, yb)
            ok = (slope > 0.0) & np.isfinite(h) & np.isfinite(y_new)
            small = ok & (np.abs(y_new - yy) <= self._TOL)  # converged
            newton = ok & (ya < y_new) & (y_new <= yb)
            y_new = np.where(small, np.clip(y_new, ya, yb), np.where(
                newton, y_new, np.where(np.isfinite(ya), 0.5 * (ya + yb), yb - 2.0)))
            y_new = np.where(h == 0.0, yy, y_new)
            done = small | (h == 0.0) | (yb - ya <= self._TOL)
            y_lo[active], y_hi[active], y[active] = ya, yb, y_new
            active = active[~done]
            if not active.size:
                break
        return np.clip(lo + np.exp(y), x_lo, x_hi)


_MODES = ("independent", "ar1", "hold", "fifo")


def make_process(
    model: DelayModel | str,
    mode: str = "independent",
    correlation_time_s: float | None = None,
    seed: Any = None,
) -> DelayProcess:
    """A seeded per-message delay process.

    Parameters
    ----------
    model : DelayModel or str
        The marginal distribution (a spec string is parsed).
    mode : {"independent", "ar1", "hold", "fifo"}
        ``independent`` draws (messages may overtake each other), ``ar1`` (Gaussian copula
        over AR(1)), ``hold`` (draws held for exponential times), ``fifo`` (the delays of an
        order-keeping link with the model's law at any message times).
    correlation_time_s : float
        tau > 0, required for ``ar1`` and ``hold``: the latent's correlation between messages
        ``dt`` apart is ``exp(-dt/tau)``.
    seed
        Anything `numpy.random.default_rng` accepts.
    """
    if isinstance(model, str):
        model = parse_delay(model)
    if mode not in _MODES:
        raise ConfigError(f"unknown delay process mode {mode!r} (known: {', '.join(_MODES)})")
    if mode == "fifo":
        if correlation_time_s is not None:
            raise ConfigError("fifo mode takes no correlation time (it follows from the model)")
        return FifoProcess(model, seed)
    if mode == "independent":
        return IndependentProcess(model, seed)
    if correlation_time_s is None:
        raise ConfigError(f"delay process mode {mode!r} needs a correlation time")
    tau = float(correlation_time_s)
    if not (math.isfinite(tau) and tau > 0):
        raise ConfigError(
            f"correlation time must be a positive number of seconds, got {correlation_time_s!r}"
        )
    return (AR1Process if mode == "ar1" else HoldProcess)(model, tau, seed)


#: Correlation time of a bare "ar1" or "hold" order (s).
DEFAULT_ORDER_TAU_S = 0.1


def resolve_order(order: str, model: DelayModel, *, keeps_order: bool) -> str:
    """The process spec netem runs for an ``order`` setting: ``auto`` is ``fifo`` on a link
    that keeps order (TCP) and ``independent`` on one that does not (zenoh); fifo needs a
    continuous model, so a quantised or trace model gets independent draws (logged); a bare
    ``ar1``/``hold`` gets the default correlation time."""
    name = order.split(":", 1)[0].strip().lower()
    if name == "auto":
        name = order = "fifo" if keeps_order else "independent"
        if name == "fifo" and (model.quantum > 0 or isinstance(model, TraceDelay)):
            log.warning("netem: %s cannot be kept in order exactly (fifo needs a continuous "
                        "model); using independent draws in order", model.spec)
            name = order = "independent"
    if order.strip().lower() in ("ar1", "hold"):
        order = f"{name}:tau={DEFAULT_ORDER_TAU_S}"
    return order


def parse_split(value: str | float) -> str | float:
    """netem's split: ``"rtt"`` (the whole round trip on the downlink) or an uplink fraction
    in [0, 1]."""
    if isinstance(value, str) and value.strip().lower() == "rtt":
        return "rtt"
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"split {value!r} is neither 'rtt' nor an uplink fraction in "
                          f"[0, 1]") from None
    if not 0.0 <= f <= 1.0:
        raise ConfigError(f"split {value!r}: the uplink fraction must be in [0, 1]")
    return f


def parse_process(spec: str, model: DelayModel | str, seed: Any = None) -> DelayProcess:
    """A delay process from an order spec: ``independent``, ``ar1:tau=S``, ``hold:tau=S`` (S
    in seconds) or ``fifo``, e.g. for an ``--order`` flag."""
    name, bare, kw = split_spec(spec, "order")
    if bare:
        raise ConfigError(f"order spec {spec!r}: {name} takes key=value parameters")
    if name == "independent":
        check_keys(spec, kw, ())
        return make_process(model, "independent", seed=seed)
    if name in ("ar1", "hold"):
        check_keys(spec, kw, ("tau",))
        require_keys(spec, kw, ("tau",))
        tau = spec_number(spec, "tau", kw["tau"], minimum=0.0, strict=True)
        return make_process(model, name, tau, seed)
    if name == "fifo":
        if "interval" in kw:
            raise ConfigError(
                f"order spec {spec!r}: fifo takes no interval any more, it follows the message "
                "times (use plain 'fifo')"
            )
        check_keys(spec, kw, ())
        return make_process(model, "fifo", seed=seed)
    raise ConfigError(f"order spec {spec!r}: unknown mode {name!r} (known: {', '.join(_MODES)})")


def ordered_release(arrival_s: ArrayLike, delay_s: ArrayLike) -> np.ndarray:
    """Release times on a link that keeps order (FIFO, e.g. TCP).

    A message leaves at ``arrival + delay`` unless an earlier message is still held, in which
    case it leaves right after it: ``release_k = max(arrival_k + delay_k, release_{k-1})``.
    Works along the last axis.
    """
    target = np.asarray(arrival_s, dtype=float) + np.asarray(delay_s, dtype=float)
    return np.maximum.accumulate(target, axis=-1)

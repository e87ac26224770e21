"""Delay and loss models of the link, from spec strings shared by `hil sim` and the netem shim.

One implementation serves both: the offline simulator draws whole ``(runs, messages)`` arrays
at once, the netem shim draws one delay per forwarded message. ``docs/delay-models.md`` is the
user's reference; this docstring is the summary.

Delay specs
-----------
A spec is ``NAME:ARG,ARG,...``; each ``ARG`` is ``key=value``; ``const`` and ``trace`` take their
value or file as the first, bare argument. All values are in seconds.

``const:0.03``
    Always 0.03 s.
``gamma:shape=K,scale=THETA,loc=L``
    Shifted gamma: ``L + Gamma(K, THETA)``; mean ``L + K*THETA``, minimum ``L`` (``loc``
    defaults to 0).
``gamma:mean=M,min=L[,shape=K]``
    The same model given by its mean and minimum; ``shape`` defaults to the paper's 1.73
    (below). The canonical spec is the ``shape/scale/loc`` form.
``uniform:low=A,high=B``
    Uniform on ``[A, B)``.
``normal:mean=M,std=S``
    Normal truncated at 0 by conditioning (negative draws are redrawn, not clipped): the
    density is the normal one renormalised on ``[0, inf)``, so there is no point mass at 0, and
    the mean is slightly above ``M`` when ``S`` is not small against ``M``.
``lognormal:mu=MU,sigma=SIGMA[,loc=L]``
    ``L + exp(MU + SIGMA*Z)`` with ``Z`` standard normal (``MU``, ``SIGMA`` are those of the
    log of the delay above ``L``, in log-seconds).
``lognormal:mean=M,std=S[,loc=L]``
    The same model given by the mean and standard deviation of the delay itself (``M``
    includes ``L``); the canonical spec is the ``mu/sigma/loc`` form.
``trace:FILE.csv[,mode=cycle|resample]``
    An empirical trace: one column of delays in seconds, an optional non-numeric header line,
    ``#`` comments. ``cycle`` (default) plays the values back in order and wraps around;
    ``resample`` draws them independently with replacement (bootstrap). The path may not
    contain a comma; relative paths are resolved against the working directory.

Modifiers, allowed after any model:

``factor=F``
    Multiplies every delay by ``F`` (> 0): the knob of the delay-scale sweep. ``scaled(F)``
    does the same in code.
``quantum=Q``
    Quantises each delay to a multiple of ``Q`` after the factor. It rounds **up** (a message
    is noticed at the next tick of a ``Q``-periodic clock, as the paper's 0.01 s histogram
    columns come from the controller's 0.01 s period); ``round=nearest`` rounds to the nearest
    multiple instead (halves go up). Rounding up adds about ``Q/2`` to the mean.

`DEFAULT_DELAY_SPEC` is the paper's RTT, the one default of every command (the lab injects it,
`hil sim` simulates it, `hil design` designs for it): a shifted gamma with the paper's mean
``tau_nom = 0.03 s`` and minimum ``tau_min = 0.01 s`` (Section II.B), and shape 1.73 (scale
0.01156 s), the shape that puts the paper's ``tau_max = 0.11 s`` at the 99.9 % quantile the
design takes as tau_max (the paper gives no shape; its Fig. 4 shows the tail ending near 0.11 s).
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import special

from hil.core.errors import ConfigError
from hil.core.spec import (
    check_keys,
    fmt_number,
    read_csv_rows,
    require_keys,
    spec_number,
    split_spec,
    tidy,
)

#: The paper's RTT numbers (Section II.B) and the shape they give at the 99.9 % quantile
#: (`hil.design.rtt.shape_for`; tests/test_design_rtt.py checks the two agree).
PAPER_TAU_NOM_S = 0.03
PAPER_TAU_MIN_S = 0.01
PAPER_TAU_MAX_S = 0.11
PAPER_TAU_MAX_QUANTILE = 0.999
PAPER_GAMMA_SHAPE = 1.73
DEFAULT_DELAY_SPEC = (f"gamma:mean={PAPER_TAU_NOM_S},min={PAPER_TAU_MIN_S},"
                      f"shape={PAPER_GAMMA_SHAPE}")
log = logging.getLogger(__name__)


_MODIFIERS = ("factor", "quantum", "round")
_ROUNDINGS = ("up", "nearest")
# Tolerance (in quanta) so that a delay that is a multiple of the quantum up to float error
# (0.01 * 3 / 0.01 = 3.0000000000000004) is not pushed to the next quantum.
_QUANTUM_EPS = 1e-9
# Largest grid the exact mean/std of a quantised model sums over before falling back to the
# Sheppard approximation (error far below the quantum then).
_MAX_GRID = 2_000_000





def _stats() -> Any:
    # scipy.stats and scipy.signal take about a second to import; the netem shim and most
    # models never need them, so they are imported on first use.
    from scipy import stats

    return stats





@dataclass(frozen=True, eq=False)
class DelayModel(ABC):
    """A distribution of one-way or round-trip delays, in seconds.

    Build one with `parse_delay`. Models are immutable; two models are equal when their
    canonical specs are (and, for traces, their values).

    Attributes
    ----------
    factor : float
        Every delay is multiplied by this (1 = unscaled).
    quantum : float
        Quantisation step in seconds after the factor, 0 for none.
    rounding : str
        ``"up"`` or ``"nearest"``: how the quantum rounds.
    """

    factor: float = field(default=1.0, kw_only=True)
    quantum: float = field(default=0.0, kw_only=True)
    rounding: str = field(default="up", kw_only=True)

    # ---- what each model provides (at factor 1, before quantisation) ----

    @abstractmethod
    def _param_spec(self) -> str:
        """``name:params`` without the modifiers."""

    @abstractmethod
    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        """Independent draws (trace cycling: consecutive values along the last axis)."""

    @abstractmethod
    def _ppf_base(self, q: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _cdf_base(self, x: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _mean_base(self) -> float: ...

    @abstractmethod
    def _std_base(self) -> float: ...

    def _isf_base(self, p: np.ndarray) -> np.ndarray:
        """Inverse survival function; models override it where 1 - p loses the tail."""
        return self._ppf_base(1.0 - p)

    def _support_max_base(self) -> float:
        return math.inf

    def _split_base(self, fraction: float) -> tuple[DelayModel, DelayModel] | None:
        """An exact split of the unquantised model, or None when there is none."""
        return None

    # ---- public API ----

    @property
    def spec(self) -> str:
        """Canonical spec string; ``parse_delay(m.spec) == m``."""
        parts = [self._param_spec()]
        if self.factor != 1.0:
            parts.append(f"factor={fmt_number(self.factor)}")
        if self.quantum > 0.0:
            parts.append(f"quantum={fmt_number(self.quantum)}")
            if self.rounding != "up":
                parts.append(f"round={self.rounding}")
        return ",".join(parts)

    def __str__(self) -> str:
        return self.spec

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, DelayModel)
            and type(other) is type(self)
            and (other.spec == self.spec)
        )

    def __hash__(self) -> int:
        return hash(self.spec)

    @property
    def scipy_dist(self) -> Any:
        """The scipy.stats frozen distribution of the model including ``factor`` but before
        quantisation, or None where scipy has none (constant, trace)."""
        return None

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        """Draw delays in seconds (float64) of shape ``size``.

        Draws are independent, except for a cycling trace, which returns consecutive trace
        values along the last axis, each row starting at its own random offset.
        """
        shape = (size,) if isinstance(size, (int, np.integer)) else tuple(size)
        return self._quantise(self._sample_base(rng, shape) * self.factor)

    def ppf(self, q: ArrayLike) -> np.ndarray | float:
        """Quantile function (inverse CDF) in seconds."""
        qa = np.asarray(q, dtype=float)
        if np.any((qa < 0) | (qa > 1)):
            raise ValueError(f"quantiles must lie in [0, 1], got {q!r}")
        out = self._quantise(self._ppf_base(qa) * self.factor)
        return float(out) if out.ndim == 0 else out

    def cdf(self, x: ArrayLike) -> np.ndarray | float:
        """P(delay <= x)."""
        xa = np.asarray(x, dtype=float)
        if self.quantum > 0.0:
            q = self.quantum
            n = np.floor(xa / q + _QUANTUM_EPS)
            # The quantised delay is <= n*q exactly when the raw one is <= n*q (up) or
            # < (n + 1/2)*q (nearest).
            edge = n * q if self.rounding == "up" else (n + 0.5) * q
            out = np.where(n >= 0, self._cdf_base(edge / self.factor), 0.0)
        else:
            out = self._cdf_base(xa / self.factor)
        out = np.asarray(out, dtype=float)
        return float(out) if out.ndim == 0 else out

    def mean(self) -> float:
        """Mean delay in seconds (exact, including the quantisation)."""
        if self.quantum <= 0.0:
            return self._mean_base() * self.factor
        return self._quantised_moments()[0]

    def std(self) -> float:
        """Standard deviation of the delay in seconds (including the quantisation)."""
        if self.quantum <= 0.0:
            return self._std_base() * self.factor
        return self._quantised_moments()[1]

    def scaled(self, factor: float) -> DelayModel:
        """The same model with every delay multiplied by ``factor`` (quantum unchanged)."""
        if not (math.isfinite(factor) and factor > 0):
            raise ConfigError(f"delay scale factor must be positive, got {factor!r}")
        return replace(self, factor=tidy(self.factor * factor))

    def split(self, fraction_uplink: float) -> tuple[DelayModel, DelayModel]:
        """Split a round-trip model into (uplink, downlink) models whose sum is this model.

        Gamma: both parts keep the scale, the shapes are ``f*k`` and ``(1-f)*k`` and the
        shifts ``f*loc`` and ``(1-f)*loc``, so the sum of independent draws is exactly the
        round-trip gamma. Constant: ``f*c`` and ``(1-f)*c``. Every other model, and any model
        with a quantum (a sum of quantised parts is not the quantised sum), cannot be split
        exactly: the whole model goes to the side with the larger fraction (uplink on a tie)
        and the other side gets ``const:0``. ``f`` of 0 or 1 puts everything on one side.
        """
        f = float(fraction_uplink)
        if not (0.0 <= f <= 1.0):
            raise ConfigError(f"uplink fraction must lie in [0, 1], got {fraction_uplink!r}")
        zero = ConstDelay(0.0)
        if f in (0.0, 1.0) or self.quantum > 0.0:
            exact = None
        else:
            exact = self._split_base(f)
        if exact is None:
            return (self, zero) if f >= 0.5 else (zero, self)
        up, down = exact
        return replace(up, factor=self.factor), replace(down, factor=self.factor)

    # ---- helpers ----

    def _quantise(self, x: np.ndarray) -> np.ndarray:
        if self.quantum <= 0.0:
            return x
        q = self.quantum
        if self.rounding == "up":
            return np.ceil(x / q - _QUANTUM_EPS) * q
        return np.floor(x / q + 0.5) * q

    @cached_property
    def _moments_cache(self) -> tuple[float, float]:
        q = self.quantum
        top = self._support_max_base() * self.factor
        if not math.isfinite(top):
            top = float(self._isf_base(np.asarray(1e-15))) * self.factor
        n_max = int(math.ceil(top / q)) + 2
        if n_max > _MAX_GRID:
            # Far more quanta than the spread: the rounding error is then uniform on one
            # quantum and independent of the delay (Sheppard), to far below q.
            m, s = self._mean_base() * self.factor, self._std_base() * self.factor
            shift = q / 2 if self.rounding == "up" else 0.0
            return m + shift, math.sqrt(s * s + q * q / 12)
        n = np.arange(n_max + 1, dtype=float)
        cdf = np.asarray(self.cdf(n * q), dtype=float)
        pmf = np.diff(np.concatenate(([0.0], cdf)))
        grid = n * q
        mean = float(np.sum(pmf * grid))
        var = float(np.sum(pmf * (grid - mean) ** 2))
        return mean, math.sqrt(max(var, 0.0))

    def _quantised_moments(self) -> tuple[float, float]:
        return self._moments_cache


@dataclass(frozen=True, eq=False)
class ConstDelay(DelayModel):
    """Always the same delay ``value`` seconds."""

    value: float

    def _param_spec(self) -> str:
        return f"const:{fmt_number(self.value)}"

    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        return np.full(size, self.value, dtype=float)

    def _ppf_base(self, q: np.ndarray) -> np.ndarray:
        return np.full(q.shape, self.value, dtype=float)

    def _cdf_base(self, x: np.ndarray) -> np.ndarray:
        return (x >= self.value).astype(float)

    def _mean_base(self) -> float:
        return self.value

    def _std_base(self) -> float:
        return 0.0

    def _support_max_base(self) -> float:
        return self.value

    def _split_base(self, fraction: float) -> tuple[DelayModel, DelayModel]:
        return ConstDelay(tidy(fraction * self.value)), ConstDelay(
            tidy((1 - fraction) * self.value)
        )

    def mean(self) -> float:
        return float(self._quantise(np.asarray(self.value * self.factor)))

    def std(self) -> float:
        return 0.0


@dataclass(frozen=True, eq=False)
class GammaDelay(DelayModel):
    """Shifted gamma ``loc + Gamma(shape, scale)``."""

    shape: float
    scale: float
    loc: float = 0.0

    def _param_spec(self) -> str:
        return (f"gamma:shape={fmt_number(self.shape)},scale={fmt_number(self.scale)},"
                f"loc={fmt_number(self.loc)}")

    @property
    def scipy_dist(self) -> Any:
        f = self.factor
        return _stats().gamma(self.shape, loc=self.loc * f, scale=self.scale * f)

    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        return self.loc + rng.gamma(self.shape, self.scale, size)

    def _ppf_base(self, q: np.ndarray) -> np.ndarray:
        return self.loc + self.scale * special.gammaincinv(self.shape, q)

    def _isf_base(self, p: np.ndarray) -> np.ndarray:
        return self.loc + self.scale * special.gammainccinv(self.shape, p)

    def _cdf_base(self, x: np.ndarray) -> np.ndarray:
        return special.gammainc(self.shape, np.maximum((x - self.loc) / self.scale, 0.0))

    def _mean_base(self) -> float:
        return self.loc + self.shape * self.scale

    def _std_base(self) -> float:
        return math.sqrt(self.shape) * self.scale

    def _split_base(self, fraction: float) -> tuple[DelayModel, DelayModel]:
        g = 1.0 - fraction
        return (
            GammaDelay(tidy(fraction * self.shape), self.scale, tidy(fraction * self.loc)),
            GammaDelay(tidy(g * self.shape), self.scale, tidy(g * self.loc)),
        )


@dataclass(frozen=True, eq=False)
class UniformDelay(DelayModel):
    """Uniform on ``[low, high)``."""

    low: float
    high: float

    def _param_spec(self) -> str:
        return f"uniform:low={fmt_number(self.low)},high={fmt_number(self.high)}"

    @property
    def scipy_dist(self) -> Any:
        f = self.factor
        return _stats().uniform(loc=self.low * f, scale=(self.high - self.low) * f)

    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        return rng.uniform(self.low, self.high, size)

    def _ppf_base(self, q: np.ndarray) -> np.ndarray:
        return self.low + q * (self.high - self.low)

    def _cdf_base(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.low) / (self.high - self.low), 0.0, 1.0)

    def _mean_base(self) -> float:
        return 0.5 * (self.low + self.high)

    def _std_base(self) -> float:
        return (self.high - self.low) / math.sqrt(12.0)

    def _support_max_base(self) -> float:
        return self.high


@dataclass(frozen=True, eq=False)
class NormalDelay(DelayModel):
    """Normal ``N(mean, std**2)`` conditioned on being >= 0 (truncated, not clipped)."""

    mu: float
    sd: float

    def _param_spec(self) -> str:
        return f"normal:mean={fmt_number(self.mu)},std={fmt_number(self.sd)}"

    @cached_property
    def _frozen(self) -> Any:
        return _stats().truncnorm(-self.mu / self.sd, np.inf, loc=self.mu, scale=self.sd)

    @property
    def scipy_dist(self) -> Any:
        f = self.factor
        return _stats().truncnorm(-self.mu / self.sd, np.inf, loc=self.mu * f, scale=self.sd * f)

    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        out = rng.normal(self.mu, self.sd, size)
        bad = out < 0
        # Rejection keeps the exact truncated law; the loop ends fast unless mean << std.
        while np.any(bad):
            out[bad] = rng.normal(self.mu, self.sd, int(bad.sum()))
            bad = out < 0
        return out

    def _ppf_base(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(self._frozen.ppf(q), dtype=float)

    def _isf_base(self, p: np.ndarray) -> np.ndarray:
        return np.asarray(self._frozen.isf(p), dtype=float)

    def _cdf_base(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self._frozen.cdf(x), dtype=float)

    def _mean_base(self) -> float:
        return float(self._frozen.mean())

    def _std_base(self) -> float:
        return float(self._frozen.std())


@dataclass(frozen=True, eq=False)
class LognormalDelay(DelayModel):
    """``loc + exp(mu + sigma*Z)``, Z standard normal."""

    mu: float
    sigma: float
    loc: float = 0.0

    def _param_spec(self) -> str:
        return (f"lognormal:mu={fmt_number(self.mu)},sigma={fmt_number(self.sigma)},"
                f"loc={fmt_number(self.loc)}")

    @property
    def scipy_dist(self) -> Any:
        f = self.factor
        return _stats().lognorm(self.sigma, loc=self.loc * f, scale=math.exp(self.mu) * f)

    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        return self.loc + rng.lognormal(self.mu, self.sigma, size)

    def _ppf_base(self, q: np.ndarray) -> np.ndarray:
        return self.loc + np.exp(self.mu + self.sigma * special.ndtri(q))

    def _isf_base(self, p: np.ndarray) -> np.ndarray:
        return self.loc + np.exp(self.mu - self.sigma * special.ndtri(p))

    def _cdf_base(self, x: np.ndarray) -> np.ndarray:
        above = np.maximum(x - self.loc, 0.0)
        with np.errstate(divide="ignore"):
            z = (np.log(above) - self.mu) / self.sigma
        return special.ndtr(z)

    def _mean_base(self) -> float:
        return self.loc + math.exp(self.mu + 0.5 * self.sigma**2)

    def _std_base(self) -> float:
        s2 = self.sigma**2
        return math.sqrt(math.expm1(s2)) * math.exp(self.mu + 0.5 * s2)


@dataclass(frozen=True, eq=False)
class TraceDelay(DelayModel):
    """An empirical trace of delays read from a CSV file; its own empirical distribution."""

    path: str
    values: np.ndarray = field(repr=False)
    mode: str = "cycle"

    def _param_spec(self) -> str:
        return f"trace:{self.path}" + (",mode=resample" if self.mode == "resample" else "")

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, TraceDelay)
            and other.spec == self.spec
            and np.array_equal(other.values, self.values)
        )

    def __hash__(self) -> int:
        return hash(self.spec)

    @cached_property
    def _sorted(self) -> np.ndarray:
        return np.sort(self.values)

    def _sample_base(self, rng: np.random.Generator, size: tuple[int, ...]) -> np.ndarray:
        n = self.values.size
        if self.mode == "resample":
            return self.values[rng.integers(0, n, size)]
        if not size:
            return self.values[rng.integers(0, n, size)]
        start = rng.integers(0, n, size[:-1] + (1,))
        return self.values[(start + np.arange(size[-1])) % n]

    def _ppf_base(self, q: np.ndarray) -> np.ndarray:
        # Inverse of the right-continuous empirical CDF: the smallest x with ecdf(x) >= q.
        n = self._sorted.size
        idx = np.clip(np.ceil(q * n - 1e-9).astype(int) - 1, 0, n - 1)
        return self._sorted[idx]

    def _cdf_base(self, x: np.ndarray) -> np.ndarray:
        return np.searchsorted(self._sorted, x, side="right") / self._sorted.size

    def _mean_base(self) -> float:
        return float(np.mean(self.values))

    def _std_base(self) -> float:
        return float(np.std(self.values))

    def _support_max_base(self) -> float:
        return float(self._sorted[-1])

    def _quantised_moments(self) -> tuple[float, float]:
        q = self._quantise(self.values * self.factor)
        return float(np.mean(q)), float(np.std(q))


def _read_trace(spec: str, path: str) -> np.ndarray:
    values = read_csv_rows(spec, path, ("delay_s",), "trace")[:, 0]
    if (values < 0).any():
        row = int(np.argmax(values < 0))
        raise ConfigError(f"spec {spec!r}: trace file {path!r}: delay {float(values[row])!r} (row "
                          f"{row + 1}) must be >= 0")
    return values


_MODELS = ("const", "gamma", "uniform", "normal", "lognormal", "trace")


def parse_delay(spec: str) -> DelayModel:
    """Build a `DelayModel` from a spec string (see the module docstring).

    Raises
    ------
    ConfigError
        Unknown model, missing, unknown, non-numeric or out-of-range parameter, unreadable or
        malformed trace file. The message names the offending part.
    """
    name, bare, kw = split_spec(spec, "delay")
    if name not in _MODELS:
        raise ConfigError(
            f"delay spec {spec!r}: unknown model {name!r} (known: {', '.join(_MODELS)})"
        )
    mods: dict[str, Any] = {}
    if "factor" in kw:
        mods["factor"] = spec_number(spec, "factor", kw.pop("factor"), minimum=0.0, strict=True)
    if "quantum" in kw:
        mods["quantum"] = spec_number(spec, "quantum", kw.pop("quantum"), minimum=0.0, strict=True)
    if "round" in kw:
        rounding = kw.pop("round").lower()
        if rounding not in _ROUNDINGS:
            raise ConfigError(f"delay spec {spec!r}: round={rounding!r} must be up or nearest")
        if "quantum" not in mods:
            raise ConfigError(f"delay spec {spec!r}: round= needs a quantum=")
        mods["rounding"] = rounding
    if bare and name not in ("const", "trace"):
        raise ConfigError(
            f"delay spec {spec!r}: {name} takes key=value parameters, not {bare[0]!r}"
        )
    if len(bare) > 1:
        raise ConfigError(f"delay spec {spec!r}: {name} takes one bare argument, got {bare}")

    def num(key: str, **kwargs: Any) -> float:
        return spec_number(spec, key, kw[key], **{"minimum": 0.0, **kwargs})

    if name == "const":
        if bare and "value" in kw:
            raise ConfigError(f"delay spec {spec!r}: value given twice")
        if bare:
            kw["value"] = bare[0]
        check_keys(spec, kw, ("value",) + _MODIFIERS)
        require_keys(spec, kw, ("value",))
        return ConstDelay(num("value"), **mods)

    if name == "gamma":
        check_keys(spec, kw, ("shape", "scale", "loc", "mean", "min") + _MODIFIERS)
        if "mean" in kw or "min" in kw:
            clash = [k for k in ("scale", "loc") if k in kw]
            if clash:
                raise ConfigError(
                    f"delay spec {spec!r}: give either mean/min or scale/loc, not {clash[0]} "
                    "with mean/min"
                )
            require_keys(spec, kw, ("mean", "min"))
            shape = num("shape", strict=True) if "shape" in kw else PAPER_GAMMA_SHAPE
            mean, low = num("mean"), num("min")
            if mean <= low:
                raise ConfigError(
                    f"delay spec {spec!r}: mean={kw['mean']} must exceed min={kw['min']}"
                )
            return GammaDelay(shape, tidy((mean - low) / shape), low, **mods)
        require_keys(spec, kw, ("shape", "scale"))
        loc = num("loc") if "loc" in kw else 0.0
        return GammaDelay(num("shape", strict=True), num("scale", strict=True), loc, **mods)

    if name == "uniform":
        check_keys(spec, kw, ("low", "high") + _MODIFIERS)
        require_keys(spec, kw, ("low", "high"))
        low, high = num("low"), num("high")
        if high <= low:
            raise ConfigError(
                f"delay spec {spec!r}: high={kw['high']} must exceed low={kw['low']} "
                "(use const: for a fixed delay)"
            )
        return UniformDelay(low, high, **mods)

    if name == "normal":
        check_keys(spec, kw, ("mean", "std") + _MODIFIERS)
        require_keys(spec, kw, ("mean", "std"))
        return NormalDelay(num("mean"), num("std", strict=True), **mods)

    if name == "lognormal":
        check_keys(spec, kw, ("mu", "sigma", "mean", "std", "loc") + _MODIFIERS)
        loc = num("loc") if "loc" in kw else 0.0
        if "mean" in kw or "std" in kw:
            clash = [k for k in ("mu", "sigma") if k in kw]
            if clash:
                raise ConfigError(
                    f"delay spec {spec!r}: give either mean/std or mu/sigma, not both ({clash[0]})"
                )
            require_keys(spec, kw, ("mean", "std"))
            mean, std = num("mean"), num("std", strict=True)
            if mean <= loc:
                raise ConfigError(
                    f"delay spec {spec!r}: mean={kw['mean']} must exceed loc={fmt_number(loc)}"
                )
            m = mean - loc
            s2 = math.log1p((std / m) ** 2)
            return LognormalDelay(tidy(math.log(m) - 0.5 * s2), tidy(math.sqrt(s2)), loc, **mods)
        require_keys(spec, kw, ("mu", "sigma"))
        mu = spec_number(spec, "mu", kw["mu"])
        return LognormalDelay(mu, num("sigma", strict=True), loc, **mods)

    # trace
    check_keys(spec, kw, ("mode",) + _MODIFIERS)
    if not bare:
        raise ConfigError(f"delay spec {spec!r}: trace needs a file, e.g. trace:rtt.csv")
    mode = kw.get("mode", "cycle").lower()
    if mode not in ("cycle", "resample"):
        raise ConfigError(f"delay spec {spec!r}: mode={mode!r} must be cycle or resample")
    return TraceDelay(bare[0], _read_trace(spec, bare[0]), mode, **mods)

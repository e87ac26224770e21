"""The round-trip-time model: a shifted gamma distribution (paper Section II.B, Fig. 4).

    τ = loc + G,   G ~ Gamma(shape, scale),   loc = the minimum RTT

Measured RTTs are quantised (the paper's controller sees them in 0.01 s steps): a reported value
v stands for the interval [v − q/2, v + q/2) (rounding to the nearest step). The fit is then an
interval-censored maximum-likelihood fit: each distinct value contributes
count · log(F(v + q/2 − loc) − F(v − q/2 − loc)), F the gamma CDF (0 below 0). With q = 0 the
samples are exact and the ordinary gamma MLE is used on the samples above loc (the minimum itself
sits at G = 0, where the density is 0 or infinite).

Goodness of fit: the Kolmogorov–Smirnov statistic. For quantised data it is taken at the bin
edges (the empirical CDF only jumps there), and the p-value is the continuous one,
`scipy.stats.kstwo`: conservative for a discrete null and for parameters estimated from the same
data, so a small p-value is a real misfit, a large one is not proof.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, special, stats

from hil.errors import ConfigError, DesignError

#: The paper's RTT quantisation (the controller's communication period), s.
QUANTUM = 0.01
#: The default model when there are no samples: the paper's τ_nom = 0.03 s and τ_min = 0.01 s.
DEFAULT_MEAN = 0.03
DEFAULT_LOC = 0.01
#: ... and the shape that puts the 99.9 % quantile at the paper's τ_max = 0.11 s.
DEFAULT_TAU_MAX = 0.11
DEFAULT_QUANTILE = 0.999


@dataclass(frozen=True)
class GammaFit:
    """A shifted gamma RTT model and how well it fits.

    Attributes
    ----------
    shape, scale, loc : float
        τ = loc + Gamma(shape, scale); seconds for scale and loc.
    n : int
        Number of samples fitted (0 for the default model).
    quantum : float
        Quantisation step assumed for the samples (s); 0 for exact samples.
    ks_statistic, ks_pvalue : float
        Kolmogorov–Smirnov statistic and (conservative) p-value; NaN for the default model.
    source : str
        Where the model came from ("default" or a description of the samples).
    """

    shape: float
    scale: float
    loc: float
    n: int = 0
    quantum: float = 0.0
    ks_statistic: float = math.nan
    ks_pvalue: float = math.nan
    source: str = "default"

    @property
    def mean(self) -> float:
        """Mean RTT, loc + shape · scale (s): the paper's τ_nom."""
        return self.loc + self.shape * self.scale

    def ppf(self, q: float) -> float:
        """The q-quantile of the RTT (s)."""
        if not 0.0 < q < 1.0:
            raise DesignError(f"quantile must be in (0, 1), got {q!r}")
        return self.loc + float(stats.gamma.ppf(q, self.shape, scale=self.scale))

    def cdf(self, x: np.ndarray) -> np.ndarray:
        return stats.gamma.cdf(np.asarray(x) - self.loc, self.shape, scale=self.scale)

    def pdf(self, x: np.ndarray) -> np.ndarray:
        return stats.gamma.pdf(np.asarray(x) - self.loc, self.shape, scale=self.scale)

    def rvs(self, size: int, seed: int | None = None) -> np.ndarray:
        """Seeded draws (s), unquantised."""
        rng = np.random.default_rng(seed)
        return self.loc + rng.gamma(self.shape, self.scale, size)

    def to_dict(self) -> dict[str, float | int | str]:
        d = asdict(self)
        d["mean"] = self.mean
        return d


def default_model(mean: float = DEFAULT_MEAN, loc: float = DEFAULT_LOC,
                  tau_max: float = DEFAULT_TAU_MAX,
                  quantile: float = DEFAULT_QUANTILE) -> GammaFit:
    """The model used without samples: mean and minimum fixed, shape from a quantile.

    With the defaults (mean 0.03 s, minimum 0.01 s, 99.9 % quantile at 0.11 s, all from the
    paper) the shape is ≈ 1.730 and the scale ≈ 0.01156 s.
    """
    if not (0 <= loc < mean < tau_max):
        raise DesignError(f"need 0 <= loc < mean < tau_max, got {loc!r}, {mean!r}, {tau_max!r}")
    excess = mean - loc

    def gap(shape: float) -> float:
        return float(stats.gamma.ppf(quantile, shape, scale=excess / shape)) - (tau_max - loc)

    shape = optimize.brentq(gap, 1e-3, 1e4, xtol=1e-12)
    return GammaFit(shape=shape, scale=excess / shape, loc=loc,
                    source=f"default (mean {mean} s, min {loc} s, q{quantile} = {tau_max} s)")


def fit_shifted_gamma(samples: np.ndarray, quantum: float = QUANTUM,
                      loc: float | None = None) -> GammaFit:
    """Fit τ = loc + Gamma(shape, scale) to RTT samples by maximum likelihood.

    Parameters
    ----------
    samples : array_like
        RTTs in seconds.
    quantum : float
        Quantisation step of the samples (s); each value stands for [v − q/2, v + q/2).
        0 treats them as exact.
    loc : float, optional
        The location; default the smallest sample (the minimum RTT).

    Raises
    ------
    DesignError
        Fewer than 10 samples, non-finite or negative values, too few distinct values above
        loc, or a fit that does not converge.
    """
    x = np.asarray(samples, dtype=float).ravel()
    if x.size < 10:
        raise DesignError(f"need at least 10 RTT samples to fit, got {x.size}")
    if not np.all(np.isfinite(x)):
        raise DesignError("RTT samples must be finite numbers")
    if np.any(x < 0):
        raise DesignError(f"RTT samples must be >= 0 s, got minimum {x.min()!r}")
    if not (math.isfinite(quantum) and quantum >= 0):
        raise DesignError(f"quantum must be >= 0 s, got {quantum!r}")
    loc = float(x.min()) if loc is None else float(loc)
    if loc > x.min() + quantum / 2 + 1e-12:
        raise DesignError(f"loc {loc!r} s is above the smallest sample {x.min()!r} s")
    if quantum > 0:
        shape, scale = _fit_binned(x, quantum, loc)
        d, p = _ks_binned(x, quantum, loc, shape, scale)
    else:
        above = x[x > loc] - loc
        if above.size < 5 or np.ptp(above) == 0:
            raise DesignError("RTT samples have too little spread above their minimum to fit")
        shape, _, scale = stats.gamma.fit(above, floc=0.0)
        res = stats.kstest(x[x > loc], lambda v: stats.gamma.cdf(v - loc, shape, scale=scale))
        d, p = float(res.statistic), float(res.pvalue)
    return GammaFit(shape=float(shape), scale=float(scale), loc=loc, n=int(x.size),
                    quantum=float(quantum), ks_statistic=d, ks_pvalue=p,
                    source=f"{x.size} samples")


def _bins(x: np.ndarray, quantum: float) -> tuple[np.ndarray, np.ndarray]:
    steps = np.round(x / quantum).astype(np.int64)
    values, counts = np.unique(steps, return_counts=True)
    return values * quantum, counts


def _fit_binned(x: np.ndarray, quantum: float, loc: float) -> tuple[float, float]:
    values, counts = _bins(x, quantum)
    if values.size < 3:
        raise DesignError(
            f"RTT samples fall in only {values.size} quantisation step(s) of {quantum} s: "
            "too few to fit a gamma distribution")
    lo = np.maximum(values - quantum / 2 - loc, 0.0)
    hi = values + quantum / 2 - loc

    def nll(theta: np.ndarray) -> float:
        shape, scale = np.exp(theta)
        prob = special.gammainc(shape, hi / scale) - special.gammainc(shape, lo / scale)
        return -float(np.sum(counts * np.log(np.maximum(prob, 1e-300))))

    # Start from the method of moments on the bin centres.
    excess = np.maximum(values - loc, quantum / 4)
    mean = float(np.average(excess, weights=counts))
    var = float(np.average((excess - mean) ** 2, weights=counts)) + quantum**2 / 12
    theta0 = np.log([mean * mean / var, var / mean])
    res = optimize.minimize(nll, theta0, method="Nelder-Mead",
                            options={"xatol": 1e-10, "fatol": 1e-10, "maxiter": 5000})
    if not res.success:
        raise DesignError(f"the RTT gamma fit did not converge: {res.message}")
    shape, scale = np.exp(res.x)
    return float(shape), float(scale)


def _ks_binned(x: np.ndarray, quantum: float, loc: float, shape: float,
               scale: float) -> tuple[float, float]:
    values, counts = _bins(x, quantum)
    ecdf = np.cumsum(counts) / x.size
    upper = values + quantum / 2 - loc
    model = stats.gamma.cdf(upper, shape, scale=scale)
    d = float(np.max(np.abs(ecdf - model)))
    return d, float(stats.kstwo.sf(d, x.size))


def load_rtt_csv(path: str | Path) -> np.ndarray:
    """RTT samples from a CSV file: the first column, in seconds; a header line is optional."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read RTT samples {path}: {exc}") from None
    out: list[float] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not row[0].strip():
            continue
        try:
            out.append(float(row[0]))
        except ValueError:
            if lineno == 1 and not out:
                continue  # a header
            raise ConfigError(f"{path}:{lineno}: not a number of seconds: {row[0]!r}") from None
    if not out:
        raise ConfigError(f"{path}: no RTT samples")
    return np.asarray(out)

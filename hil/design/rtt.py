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

from hil.channel import (
    DEFAULT_DELAY_SPEC,
    PAPER_TAU_MAX_QUANTILE,
    PAPER_TAU_MAX_S,
    PAPER_TAU_MIN_S,
    PAPER_TAU_NOM_S,
    GammaDelay,
    parse_delay,
)
from hil.core.errors import ConfigError, DesignError

#: The paper's RTT quantisation (the controller's communication period), s.
QUANTUM = 0.01
DEFAULT_QUANTILE = PAPER_TAU_MAX_QUANTILE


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


def default_model() -> GammaFit:
    """The model used without samples: the session's default delay model
    (`hil.channel.DEFAULT_DELAY_SPEC`, the one every command shares)."""
    return model_of_spec(DEFAULT_DELAY_SPEC)


def model_of_spec(spec: str, *, draws: int = 20_000, seed: int = 0) -> GammaFit:
    """The RTT model of a delay spec (docs/delay-models.md): a shifted gamma as it is; any
    other model by the fit the paper makes to measured RTTs, on `draws` seeded draws from it
    (exact samples: quantum 0)."""
    model = parse_delay(spec)
    if isinstance(model, GammaDelay) and model.factor == 1.0 and not model.quantum:
        return GammaFit(shape=model.shape, scale=model.scale, loc=model.loc,
                        source=f"delay model {model.spec}")
    x = np.asarray(model.sample(np.random.default_rng(seed), draws), dtype=float)
    fit = fit_shifted_gamma(x, 0.0)
    return GammaFit(**{**asdict(fit), "source": f"fit to {draws} draws of {model.spec}"})


def shape_for(mean: float = PAPER_TAU_NOM_S, loc: float = PAPER_TAU_MIN_S,
              tau_max: float = PAPER_TAU_MAX_S, quantile: float = PAPER_TAU_MAX_QUANTILE
              ) -> float:
    """The shape of the shifted gamma with this mean and minimum whose `quantile` is
    `tau_max`: with the paper's numbers ≈ 1.7303 (the default model rounds it to 1.73)."""
    if not (0 <= loc < mean < tau_max):
        raise DesignError(f"need 0 <= loc < mean < tau_max, got {loc!r}, {mean!r}, {tau_max!r}")
    excess = mean - loc

    def gap(shape: float) -> float:
        return float(stats.gamma.ppf(quantile, shape, scale=excess / shape)) - (tau_max - loc)

    return float(optimize.brentq(gap, 1e-3, 1e4, xtol=1e-12))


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
            f"RTT samples fall in only {values.size} quantisation step(s) of {quantum} s "
            f"(from {x.min():.6g} to {x.max():.6g} s): too few to fit a gamma distribution; "
            "samples measured exactly (a recording's /link/rtt) take quantum 0")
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


@dataclass(frozen=True)
class RttSamples:
    """RTT samples read from a file, with what the file says about them.

    Attributes
    ----------
    values : ndarray
        RTTs in seconds.
    quantum : float or None
        Their quantisation when the source knows it: 0 for a recording's /link/rtt (the plant
        stamps both ends on its own clock, so they are exact), None for a plain CSV (the caller
        assumes the paper's 0.01 s).
    source : str
        Where they came from, for the design report.
    """

    values: np.ndarray
    quantum: float | None
    source: str


#: The CSV column `hil replay --csv` writes the RTTs into (link_rtt.csv).
RTT_COLUMN = "rtt_s"


def load_rtt_samples(path: str | Path) -> RttSamples:
    """RTT samples from a recording or a CSV file.

    - a ``.mcap`` recording, or a session directory holding some: the /link/rtt topic;
    - a directory of `hil replay --csv` output: its ``link_rtt.csv``;
    - a CSV file: the ``rtt_s`` column when the header names one (as `hil replay --csv`
      writes it), else the first column; a header line is optional. Only the export of a
      recording (``stamp_ns`` and ``rtt_s`` columns) says its samples are exact.

    Raises
    ------
    ConfigError
        A path that holds none of these, an unreadable file, no samples, or values that are
        not round-trip times in seconds.
    """
    p = Path(path)
    if p.is_dir():
        if sorted(p.glob("*.mcap")):
            return _from_recordings(sorted(p.glob("*.mcap")), f"recordings in {p}")
        if (p / "link_rtt.csv").is_file():
            return load_rtt_samples(p / "link_rtt.csv")
        raise ConfigError(f"{p}: neither MCAP recordings nor a link_rtt.csv (hil replay --csv)")
    if p.suffix == ".mcap":
        return _from_recordings([p], str(p))
    values, column, exported = _read_csv(p)
    return RttSamples(values, 0.0 if exported else None,
                      f"{values.size} samples from {p}" + (f" ({column})" if column else ""))


def _from_recordings(paths: list[Path], where: str) -> RttSamples:
    from hil.core.errors import RecordingError
    from hil.recording.read import read_tables

    parts = []
    try:
        for path in paths:
            tab = read_tables(path, "/link/rtt").get("/link/rtt")
            if tab is not None and "rtt_s" in tab.columns:  # only the plant records RTTs
                parts.append(np.asarray(tab["rtt_s"], dtype=float))
    except RecordingError as exc:
        raise ConfigError(str(exc)) from None
    values = np.concatenate(parts) if parts else np.empty(0)
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ConfigError(f"{where}: no /link/rtt samples (the plant records them)")
    return RttSamples(values, 0.0, f"{values.size} samples of /link/rtt from {where}")


def _read_csv(path: Path) -> tuple[np.ndarray, str, bool]:
    """The samples, the name of the column they came from ("" for the first, unnamed), and
    whether the file is `hil replay --csv`'s export of /link/rtt (its stamp_ns and rtt_s
    columns: the plant's exact RTTs)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read RTT samples {path}: {exc}") from None
    column, name, exported, out = 0, "", False, []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not row[0].strip():
            continue
        cell = row[column].strip() if column < len(row) else ""
        try:
            out.append(float(cell))
        except ValueError:
            if not out and not name and lineno == 1:  # a header
                header = [h.strip() for h in row]
                if RTT_COLUMN in header:
                    column, name = header.index(RTT_COLUMN), RTT_COLUMN
                    exported = "stamp_ns" in header
                continue
            raise ConfigError(f"{path}:{lineno}: not a number of seconds in column "
                              f"{column + 1}: {cell!r}") from None
    if not out:
        raise ConfigError(f"{path}: no RTT samples")
    values = np.asarray(out)
    if not np.all(np.isfinite(values)) or values.min() < 0 or values.max() > 60:
        raise ConfigError(
            f"{path}: column {column + 1} holds values from {values.min():.6g} to "
            f"{values.max():.6g}, not round-trip times in seconds (give a one-column CSV, or "
            f"one with an {RTT_COLUMN} column as `hil replay --csv` writes link_rtt.csv)")
    return values, name, exported

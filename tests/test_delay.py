"""Delay models, order-keeping delay processes, loss models and the tc netem table export.

Statistical checks run at fixed seeds (so they cannot fail by chance) against thresholds of
about the 0.1 % critical value of their statistic (so a wrong distribution cannot pass by
luck); where draws are correlated the threshold uses a lower bound on the effective sample
size, not the raw count.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import special, stats

from hil.channel import (
    DEFAULT_DELAY_SPEC,
    NETEM_DIST_SCALE,
    AR1Process,
    BernoulliLoss,
    ConstDelay,
    FifoProcess,
    GammaDelay,
    GilbertLoss,
    HoldProcess,
    IndependentProcess,
    NoLoss,
    TraceDelay,
    make_process,
    netem_table,
    ordered_release,
    parse_delay,
    parse_loss,
    parse_process,
)
from hil.core.errors import ConfigError

# Kolmogorov distribution: P(sqrt(n) * KS > 1.95) ~ 0.001.
KS_CRIT = 1.95


def ks(sample: np.ndarray, cdf) -> float:
    return float(stats.kstest(np.ravel(sample), cdf).statistic)


# ---------------------------------------------------------------------------------------------
# Parsing and canonical specs
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "canonical"),
    [
        ("const:0.03", "const:0.03"),
        ("const:value=0.03", "const:0.03"),
        ("gamma:shape=2,scale=0.01,loc=0.01", "gamma:shape=2,scale=0.01,loc=0.01"),
        ("gamma:shape=2,scale=0.01", "gamma:shape=2,scale=0.01,loc=0"),
        ("gamma:mean=0.03,min=0.01", "gamma:shape=1.73,scale=0.0115606936416185,loc=0.01"),
        ("gamma:mean=0.03,min=0.01,shape=4", "gamma:shape=4,scale=0.005,loc=0.01"),
        (" Gamma : shape=2 , scale=0.01 ", "gamma:shape=2,scale=0.01,loc=0"),
        ("uniform:low=0.01,high=0.05", "uniform:low=0.01,high=0.05"),
        ("normal:mean=0.03,std=0.005", "normal:mean=0.03,std=0.005"),
        ("lognormal:mu=-4,sigma=0.5", "lognormal:mu=-4,sigma=0.5,loc=0"),
        ("gamma:shape=2,scale=0.01,factor=1.5", "gamma:shape=2,scale=0.01,loc=0,factor=1.5"),
        ("const:0.03,quantum=0.01", "const:0.03,quantum=0.01"),
        ("const:0.03,quantum=0.01,round=up", "const:0.03,quantum=0.01"),
        ("const:0.03,round=nearest,quantum=0.01", "const:0.03,quantum=0.01,round=nearest"),
    ],
)
def test_canonical_spec_parses_back_to_an_equal_model(spec: str, canonical: str) -> None:
    model = parse_delay(spec)
    assert model.spec == canonical
    again = parse_delay(model.spec)
    assert again == model and hash(again) == hash(model)
    assert str(model) == canonical


positive = st.floats(min_value=1e-6, max_value=10.0, allow_nan=False, allow_infinity=False)
nonneg = st.one_of(st.just(0.0), positive)


@st.composite
def delay_specs(draw: st.DrawFn) -> str:
    kind = draw(st.sampled_from(["const", "gamma", "uniform", "normal", "lognormal"]))
    if kind == "const":
        spec = f"const:{draw(nonneg)!r}"
    elif kind == "gamma":
        spec = f"gamma:shape={draw(positive)!r},scale={draw(positive)!r},loc={draw(nonneg)!r}"
    elif kind == "uniform":
        low = draw(nonneg)
        spec = f"uniform:low={low!r},high={low + draw(positive)!r}"
    elif kind == "normal":
        spec = f"normal:mean={draw(nonneg)!r},std={draw(positive)!r}"
    else:
        mu = draw(st.floats(min_value=-10, max_value=1, allow_nan=False))
        spec = f"lognormal:mu={mu!r},sigma={draw(positive.filter(lambda s: s < 3))!r}"
    if draw(st.booleans()):
        spec += f",factor={draw(positive)!r}"
    if draw(st.booleans()):
        spec += f",quantum={draw(positive)!r}"
        if draw(st.booleans()):
            spec += ",round=nearest"
    return spec


@settings(max_examples=150, deadline=None)
@given(delay_specs())
def test_any_valid_spec_round_trips_and_samples_reproducibly(spec: str) -> None:
    model = parse_delay(spec)
    again = parse_delay(model.spec)
    assert again == model and again.spec == model.spec
    a = model.sample(np.random.default_rng(1), 20)
    b = again.sample(np.random.default_rng(1), 20)
    np.testing.assert_array_equal(a, b)
    assert np.all(a >= 0) and np.all(np.isfinite(a))


def test_default_is_the_papers_gamma() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    assert isinstance(model, GammaDelay)
    assert (model.shape, model.loc) == (1.73, 0.01)
    assert model.mean() == pytest.approx(0.03, rel=1e-12)
    assert model.ppf(0.0) == pytest.approx(0.01)
    # The paper's tau_max = 0.11 s sits at the 99.9 % quantile the design takes as tau_max.
    assert model.cdf(0.11) == pytest.approx(0.999, abs=2e-6)


def test_lognormal_mean_std_form_gives_that_mean_and_std() -> None:
    model = parse_delay("lognormal:mean=0.03,std=0.01,loc=0.01")
    assert model.spec.startswith("lognormal:mu=")
    assert model.mean() == pytest.approx(0.03, rel=1e-12)
    assert model.std() == pytest.approx(0.01, rel=1e-12)
    assert model.scipy_dist.mean() == pytest.approx(0.03, rel=1e-12)
    assert parse_delay(model.spec) == model


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("", "empty"),
        ("pareto:alpha=2", "unknown model 'pareto'"),
        ("gamma:shape=2", "missing parameter.*scale"),
        ("gamma:shape=2,scale=0.01,shift=1", "unknown parameter.*shift"),
        ("gamma:shape=two,scale=0.01", "shape='two' is not a number"),
        ("gamma:shape=2,scale=-0.01", "scale='-0.01' must be greater than 0"),
        ("gamma:shape=0,scale=0.01", "shape='0' must be greater than 0"),
        ("gamma:shape=2,scale=0.01,loc=-1", "loc='-1' must be at least 0"),
        ("gamma:shape=2,scale=nan", "not finite"),
        ("gamma:mean=0.01,min=0.03", "mean=0.01 must exceed min=0.03"),
        ("gamma:mean=0.03,min=0.01,scale=0.01", "either mean/min or scale/loc"),
        ("gamma:mean=0.03", "missing parameter.*min"),
        ("gamma:0.03", "key=value parameters"),
        ("const:", "missing parameter.*value"),
        ("const:-0.01", "value='-0.01' must be at least 0"),
        ("const:0.01,0.02", "one bare argument"),
        ("uniform:low=0.05,high=0.01", "high=0.01 must exceed low=0.05"),
        ("normal:mean=0.03,std=0", "std='0' must be greater than 0"),
        ("lognormal:mu=-4,sigma=0.5,mean=0.03,std=0.01", "either mean/std or mu/sigma"),
        ("lognormal:mean=0.01,std=0.01,loc=0.02", "must exceed loc"),
        ("const:0.03,factor=0", "factor='0' must be greater than 0"),
        ("const:0.03,quantum=-0.01", "quantum='-0.01'"),
        ("const:0.03,round=nearest", "round= needs a quantum"),
        ("const:0.03,quantum=0.01,round=down", "round='down'"),
        ("gamma:shape=2,shape=3,scale=1", "'shape' given twice"),
        ("gamma:shape=2,,scale=1", "empty argument"),
        ("trace:", "needs a file"),
        ("trace:/nonexistent/rtt.csv", "cannot read trace file '/nonexistent/rtt.csv'"),
    ],
)
def test_bad_specs_raise_config_error_naming_the_part(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_delay(spec)


def test_config_error_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        parse_delay("nope:1")


# ---------------------------------------------------------------------------------------------
# Distributions against scipy
# ---------------------------------------------------------------------------------------------

PARAMETRIC = [
    "gamma:shape=2,scale=0.01,loc=0.01",
    "gamma:shape=0.7,scale=0.02,loc=0,factor=1.5",
    "uniform:low=0.01,high=0.05",
    "normal:mean=0.03,std=0.005",
    "normal:mean=0.01,std=0.01",  # heavy truncation: 16 % of the normal lies below 0
    "lognormal:mu=-4,sigma=0.5,loc=0.005",
]


@pytest.mark.parametrize("spec", PARAMETRIC)
def test_ppf_cdf_mean_std_match_scipy(spec: str) -> None:
    model = parse_delay(spec)
    ref = model.scipy_dist
    q = np.linspace(0.001, 0.999, 101)
    np.testing.assert_allclose(model.ppf(q), ref.ppf(q), rtol=1e-9)
    x = ref.ppf(q)
    np.testing.assert_allclose(model.cdf(x), q, rtol=1e-8, atol=1e-12)
    assert model.mean() == pytest.approx(float(ref.mean()), rel=1e-9)
    assert model.std() == pytest.approx(float(ref.std()), rel=1e-9)


@pytest.mark.parametrize("spec", PARAMETRIC)
def test_samples_follow_the_distribution(spec: str) -> None:
    model = parse_delay(spec)
    draws = model.sample(np.random.default_rng(7), (40, 500))
    assert draws.shape == (40, 500) and draws.dtype == np.float64
    assert np.all(draws >= 0)
    assert ks(draws, model.scipy_dist.cdf) <= KS_CRIT / math.sqrt(draws.size)


def test_ks_check_has_power_against_a_nearby_gamma() -> None:
    # The sample test above would reject a shape-2.3 gamma of the same mean: it is not vacuous.
    wrong = GammaDelay(2.3, 0.02 / 2.3, 0.01).sample(np.random.default_rng(7), 20_000)
    target = parse_delay(DEFAULT_DELAY_SPEC)
    assert ks(wrong, target.cdf) > 1.5 * KS_CRIT / math.sqrt(20_000)


def test_sampling_is_seeded() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    a = model.sample(np.random.default_rng(3), 100)
    b = model.sample(np.random.default_rng(3), 100)
    c = model.sample(np.random.default_rng(4), 100)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_const() -> None:
    model = parse_delay("const:0.03")
    assert np.all(model.sample(np.random.default_rng(0), (3, 4)) == 0.03)
    assert model.mean() == 0.03 and model.std() == 0.0
    assert model.cdf(0.029) == 0.0 and model.cdf(0.03) == 1.0
    assert model.ppf(0.5) == 0.03
    assert model.scipy_dist is None


# ---------------------------------------------------------------------------------------------
# Factor, quantum, split
# ---------------------------------------------------------------------------------------------


def test_factor_multiplies_every_delay() -> None:
    base = parse_delay("gamma:mean=0.03,min=0.01,shape=2")
    big = base.scaled(1.5)
    assert big == parse_delay("gamma:mean=0.03,min=0.01,shape=2,factor=1.5")
    assert big.spec == "gamma:shape=2,scale=0.01,loc=0.01,factor=1.5"
    a = base.sample(np.random.default_rng(1), 1000)
    b = big.sample(np.random.default_rng(1), 1000)
    np.testing.assert_allclose(b, 1.5 * a, rtol=1e-15)
    assert big.mean() == pytest.approx(0.045)
    assert big.ppf(0.3) == pytest.approx(1.5 * base.ppf(0.3))
    assert big.cdf(1.5 * 0.04) == pytest.approx(base.cdf(0.04))
    assert big.scaled(2.0).factor == 3.0
    with pytest.raises(ConfigError, match="positive"):
        base.scaled(0.0)


def test_quantum_rounds_up_by_default() -> None:
    raw = parse_delay(DEFAULT_DELAY_SPEC)
    quant = parse_delay(DEFAULT_DELAY_SPEC + ",quantum=0.01")
    a = raw.sample(np.random.default_rng(2), 50_000)
    b = quant.sample(np.random.default_rng(2), 50_000)
    steps = b / 0.01
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert np.all(b >= a - 1e-12) and np.all(b - a < 0.01 + 1e-12)
    # The minimum 0.01 s stays 0.01 s (no float error pushes it to 0.02 s).
    assert parse_delay("const:0.03,quantum=0.01").sample(np.random.default_rng(0), 1)[0] == 0.03
    assert quant.ppf(0.0) == pytest.approx(0.01)
    # Exact discrete mean/std against the sample (SE ~ 6e-5 s).
    assert quant.mean() == pytest.approx(b.mean(), abs=3e-4)
    assert quant.std() == pytest.approx(b.std(), abs=3e-4)
    assert quant.mean() == pytest.approx(raw.mean() + 0.005, abs=3e-4)
    # cdf at the grid is the fraction of draws at or below it.
    for g in (0.01, 0.02, 0.03, 0.05, 0.08):
        assert quant.cdf(g) == pytest.approx(np.mean(b <= g + 1e-12), abs=0.01)
        assert quant.cdf(g + 0.004) == quant.cdf(g)


def test_quantum_nearest() -> None:
    quant = parse_delay("uniform:low=0,high=0.1,quantum=0.01,round=nearest")
    b = quant.sample(np.random.default_rng(5), 100_000)
    values, counts = np.unique(np.round(b, 9), return_counts=True)
    np.testing.assert_allclose(values, np.arange(11) * 0.01, atol=1e-12)
    # Half-width end cells, full-width inner cells.
    expected = np.r_[0.05, np.full(9, 0.1), 0.05]
    np.testing.assert_allclose(counts / b.size, expected, atol=0.004)
    assert quant.mean() == pytest.approx(0.05, abs=1e-12)
    assert quant.cdf(0.0) == pytest.approx(0.05)
    assert quant.ppf(0.5) == pytest.approx(0.05)


def test_huge_grid_falls_back_to_sheppard() -> None:
    model = parse_delay("gamma:shape=2,scale=1,quantum=1e-9")
    assert model.mean() == pytest.approx(2.0 + 0.5e-9, rel=1e-12)
    assert model.std() == pytest.approx(math.sqrt(2.0), rel=1e-12)


def test_gamma_split_sums_exactly_to_the_rtt_gamma() -> None:
    rtt = parse_delay("gamma:shape=2,scale=0.01,loc=0.01,factor=1.2")
    up, down = rtt.split(0.25)
    assert up.spec == "gamma:shape=0.5,scale=0.01,loc=0.0025,factor=1.2"
    assert down.spec == "gamma:shape=1.5,scale=0.01,loc=0.0075,factor=1.2"
    rng = np.random.default_rng(11)
    total = up.sample(rng, 30_000) + down.sample(rng, 30_000)
    assert ks(total, rtt.scipy_dist.cdf) <= KS_CRIT / math.sqrt(total.size)
    assert up.mean() + down.mean() == pytest.approx(rtt.mean(), rel=1e-12)


def test_const_split_and_one_sided_splits() -> None:
    up, down = parse_delay("const:0.03").split(0.5)
    assert (up.spec, down.spec) == ("const:0.015", "const:0.015")
    normal = parse_delay("normal:mean=0.03,std=0.005")
    assert normal.split(0.5) == (normal, ConstDelay(0.0))
    assert normal.split(0.2) == (ConstDelay(0.0), normal)
    quant = parse_delay(DEFAULT_DELAY_SPEC + ",quantum=0.01")
    assert quant.split(0.7) == (quant, ConstDelay(0.0))
    gamma = parse_delay(DEFAULT_DELAY_SPEC)
    assert gamma.split(1.0) == (gamma, ConstDelay(0.0))
    assert gamma.split(0.0) == (ConstDelay(0.0), gamma)
    with pytest.raises(ConfigError, match="fraction"):
        gamma.split(1.5)


# ---------------------------------------------------------------------------------------------
# Traces
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def trace_file(tmp_path: Path) -> Path:
    path = tmp_path / "rtt.csv"
    path.write_text("rtt_s\n0.01\n0.02\n# a comment\n0.03\n\n0.05\n0.04\n")
    return path


def test_trace_cycles_in_order_from_a_random_offset(trace_file: Path) -> None:
    model = parse_delay(f"trace:{trace_file}")
    assert isinstance(model, TraceDelay)
    assert model.spec == f"trace:{trace_file}"
    assert not model.values.flags.writeable
    values = np.array([0.01, 0.02, 0.03, 0.05, 0.04])
    np.testing.assert_array_equal(model.values, values)
    rows = model.sample(np.random.default_rng(0), (6, 12))
    starts = set()
    for row in rows:
        start = int(np.flatnonzero(values == row[0])[0])
        starts.add(start)
        np.testing.assert_array_equal(row, values[(start + np.arange(12)) % 5])
    assert len(starts) > 1  # Monte Carlo runs do not all replay the same stretch
    proc = make_process(model, "independent", seed=1)
    seq = [proc.next(0.001 * i) for i in range(10)]
    start = int(np.flatnonzero(values == seq[0])[0])
    np.testing.assert_array_equal(seq, values[(start + np.arange(10)) % 5])


def test_trace_resample_and_empirical_distribution(trace_file: Path) -> None:
    model = parse_delay(f"trace:{trace_file},mode=resample,factor=2")
    assert model.spec == f"trace:{trace_file},mode=resample,factor=2"
    assert parse_delay(model.spec) == model
    draws = model.sample(np.random.default_rng(0), 50_000)
    values, counts = np.unique(draws, return_counts=True)
    np.testing.assert_allclose(values, [0.02, 0.04, 0.06, 0.08, 0.10])
    np.testing.assert_allclose(counts / draws.size, 0.2, atol=0.01)
    assert model.mean() == pytest.approx(0.06)
    assert model.std() == pytest.approx(2 * np.std([0.01, 0.02, 0.03, 0.04, 0.05]))
    assert model.cdf(0.059) == pytest.approx(0.4) and model.cdf(0.06) == pytest.approx(0.6)
    assert model.ppf(0.4) == pytest.approx(0.04) and model.ppf(0.41) == pytest.approx(0.06)
    assert model.ppf(1.0) == pytest.approx(0.10) and model.ppf(0.0) == pytest.approx(0.02)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("", "holds no rows"),
        ("rtt\n", "holds no rows"),
        ("0.01\nabc\n", "line 2: not numbers: 'abc'"),
        ("0.01\n-0.02\n", r"delay -0.02 \(row 2\) must be >= 0"),
        ("0.01,0.02\n", r"line 1: expected 1 column\(s\) \(delay_s\)"),
    ],
)
def test_bad_trace_files(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(ConfigError, match=match):
        parse_delay(f"trace:{path}")


def test_bad_trace_mode(trace_file: Path) -> None:
    with pytest.raises(ConfigError, match="mode='shuffle'"):
        parse_delay(f"trace:{trace_file},mode=shuffle")


# ---------------------------------------------------------------------------------------------
# Delay processes
# ---------------------------------------------------------------------------------------------

DT = 0.0005  # the plant's 2 kHz uplink


def test_ar1_marginal_is_the_target() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    n, tau = 200_000, 0.001
    times = np.arange(n) * DT
    proc = make_process(model, "ar1", correlation_time_s=tau, seed=21)
    path = proc.sample_path(times)
    rho = math.exp(-DT / tau)
    # Indicators of a monotone function of a Gaussian AR(1) correlate at lag j by at most
    # rho**j (the maximal correlation of a bivariate normal is |rho|), so the empirical CDF
    # has the variance of at least n (1 - rho) / (1 + rho) independent draws.
    ess = n * (1 - rho) / (1 + rho)
    assert ess > 45_000
    threshold = KS_CRIT / math.sqrt(ess)
    assert ks(path, model.cdf) <= min(threshold, 0.03)
    # The same check rejects a latent of the wrong variance (forgetting sqrt(1 - rho**2)).
    latent = proc.latent_path(times) * math.sqrt(1.6)
    wrong = model.ppf(special.ndtr(latent))
    assert ks(wrong, model.cdf) > 3 * threshold


@pytest.mark.parametrize(
    "spec",
    [
        DEFAULT_DELAY_SPEC,
        "gamma:shape=0.5,scale=0.02,factor=2",
        "uniform:low=0.01,high=0.05",
        "normal:mean=0.01,std=0.01",
        "lognormal:mu=-4,sigma=1,loc=0.005",
    ],
)
def test_ar1_tabulated_inverse_cdf_matches_the_exact_one(spec: str) -> None:
    model = parse_delay(spec)
    proc = make_process(model, "ar1", correlation_time_s=0.01, seed=0)
    assert isinstance(proc, AR1Process)
    # From x = -8 to 6.5 (tail probabilities 1e-15 and 4e-11; scipy's truncnorm.isf, the
    # reference, gets noisy beyond 6.5).
    x = np.linspace(-8.0, 6.5, 100_003)
    ref = model.scipy_dist
    exact = np.where(x < 0, ref.ppf(special.ndtr(x)), ref.isf(special.ndtr(-x)))
    np.testing.assert_allclose(proc.to_delay(x), exact, rtol=1e-5, atol=1e-12)
    quant = make_process(spec + ",quantum=0.01", "ar1", correlation_time_s=0.01, seed=0)
    step = quant.to_delay(x) / 0.01
    np.testing.assert_allclose(step, np.round(step), atol=1e-9)


def test_ar1_lag_correlation_is_rho() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    n, tau = 200_000, 0.002
    rho = math.exp(-DT / tau)
    proc = make_process(model, "ar1", correlation_time_s=tau, seed=5)
    times = np.arange(n) * DT
    latent = proc.latent_path(times)
    assert np.corrcoef(latent[:-1], latent[1:])[0, 1] == pytest.approx(rho, abs=0.01)
    assert np.var(latent) == pytest.approx(1.0, abs=0.05)
    path = proc.sample_path(times)
    spearman = stats.spearmanr(path[:-1], path[1:]).statistic
    assert spearman == pytest.approx(6 / math.pi * math.asin(rho / 2), abs=0.01)


def test_ar1_irregular_times_use_exp_of_each_gap() -> None:
    # Alternating gaps of 0.5 ms and 5 ms exercise the per-step branch.
    tau = 0.004
    gaps = np.tile([0.0005, 0.005], 50_000)
    times = np.concatenate(([0.0], np.cumsum(gaps)))
    proc = make_process(DEFAULT_DELAY_SPEC, "ar1", correlation_time_s=tau, seed=8)
    x = proc.latent_path(times)
    short = np.corrcoef(x[0:-1:2], x[1::2])[0, 1]
    long = np.corrcoef(x[1:-1:2], x[2::2])[0, 1]
    assert short == pytest.approx(math.exp(-0.0005 / tau), abs=0.01)
    assert long == pytest.approx(math.exp(-0.005 / tau), abs=0.01)


def test_ar1_runs_are_independent_rows() -> None:
    proc = make_process(DEFAULT_DELAY_SPEC, "ar1", correlation_time_s=0.01, seed=2)
    paths = proc.sample_path(np.arange(2000) * DT, runs=50)
    assert paths.shape == (50, 2000)
    corr = np.corrcoef(paths[:, -1], paths[:, -2])[0, 1]  # within a run: strongly correlated
    across = np.corrcoef(paths[:-1, -1], paths[1:, -1])[0, 1]
    assert corr > 0.9 and abs(across) < 0.4


def test_ar1_next_follows_the_marginal_and_refuses_time_going_back() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    tau = 0.001
    proc = make_process(model, "ar1", correlation_time_s=tau, seed=4)
    n = 20_000
    seq = np.array([proc.next(k * DT) for k in range(n)])
    rho = math.exp(-DT / tau)
    assert ks(seq, model.cdf) <= KS_CRIT / math.sqrt(n * (1 - rho) / (1 + rho))
    assert stats.spearmanr(seq[:-1], seq[1:]).statistic == pytest.approx(
        6 / math.pi * math.asin(rho / 2), abs=0.03
    )
    with pytest.raises(ValueError, match="before the previous"):
        proc.next(0.0)


def test_hold_keeps_a_draw_for_exponential_times() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    n, tau = 200_000, 0.005
    stay = math.exp(-DT / tau)
    proc = make_process(model, "hold", correlation_time_s=tau, seed=9)
    path = proc.sample_path(np.arange(n) * DT)
    changed = np.mean(np.diff(path) != 0)
    assert changed == pytest.approx(1 - stay, abs=0.003)
    assert np.corrcoef(path[:-1], path[1:])[0, 1] == pytest.approx(stay, abs=0.01)
    # Marginal: the n / (mean hold in messages) independent draws behind the path.
    draws = n * (1 - stay)
    assert ks(path, model.cdf) <= KS_CRIT * math.sqrt((1 + stay) / (1 - stay)) / math.sqrt(n)
    assert draws > 9000
    seq = [proc.next(k * DT) for k in range(20_000)]
    assert np.mean(np.diff(seq) != 0) == pytest.approx(1 - stay, abs=0.01)


def test_correlated_modes_keep_order_far_more_often() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    times = np.arange(200_000) * DT

    def in_order(mode: str, tau: float | None) -> float:
        delays = make_process(model, mode, tau, seed=13).sample_path(times)
        return float(np.mean(np.diff(times + delays) >= 0))

    independent = in_order("independent", None)
    ar1 = in_order("ar1", 1.0)
    hold = in_order("hold", 0.1)
    fifo = make_process(model, "fifo", seed=13).sample_path(times)
    assert np.all(np.diff(times + fifo) >= -1e-15)
    assert independent < 0.55  # about half the messages would overtake their predecessor
    assert ar1 > 0.87
    assert hold > 0.99
    assert (1 - ar1) < (1 - independent) / 4


# -- fifo: the model's law at any message times ----------------------------------------------

FIFO_ROWS = 50_000  # independent paths: one message's delays across the rows are i.i.d.
FIFO_BOUND = KS_CRIT / math.sqrt(FIFO_ROWS)  # 0.0087
FIFO_SCENARIOS = ["periodic 10 ms", "periodic 0.5 ms", "10 ms +- 1 plant tick",
                  "exponential gaps", "10 ms then 0.5 ms"]


def _from_gaps(gaps: np.ndarray) -> np.ndarray:
    return np.concatenate([np.zeros((gaps.shape[0], 1)), np.cumsum(gaps, axis=1)], axis=1)


def _scenario(name: str, rows: int = FIFO_ROWS) -> tuple[np.ndarray, list[int], float]:
    """Message times (rows, n), the messages to test, and the interval a nominal-interval
    construction would wrongly assume (netem told the other controller mode)."""
    rng = np.random.default_rng(2024)
    if name == "periodic 10 ms":
        return _from_gaps(np.full((rows, 40), 0.01)), [1, 40], DT
    if name == "periodic 0.5 ms":
        return _from_gaps(np.full((rows, 150), DT)), [1, 150], 0.01
    if name == "10 ms +- 1 plant tick":  # the answered sample one tick early or late
        return np.arange(41) * 0.01 + rng.integers(-1, 2, (rows, 41)) * DT, [1, 40], DT
    if name == "exponential gaps":
        return _from_gaps(rng.exponential(0.002, (rows, 100))), [1, 50, 100], 0.01
    assert name == "10 ms then 0.5 ms"
    gaps = np.concatenate([np.full((rows, 30), 0.01), np.full((rows, 120), DT)], axis=1)
    return _from_gaps(gaps), [30, 31, 50, 150], 0.01


def nominal_interval_fifo(model, times: np.ndarray, interval: float, seed: int) -> np.ndarray:
    """The construction fifo had before: every window drawn from G(x)/G(x + interval) for a
    configured interval whatever the real gaps, then FIFO. Exact only when the gaps are the
    interval; kept to show that the tests catch it."""
    x = float(model.ppf(0.0)) + np.concatenate([[0.0], np.geomspace(1e-9, 1.0, 4000)])
    f = np.maximum.accumulate(np.nan_to_num(model.cdf(x) / model.cdf(x + interval)))
    rng = np.random.default_rng(seed)
    d = np.interp(rng.random(times.shape), f, x)
    d[:, 0] = model.sample(rng, times.shape[0])
    return np.maximum.accumulate(times + d, axis=1) - times


@pytest.mark.parametrize("name", FIFO_SCENARIOS)
def test_fifo_has_the_model_law_at_any_message_times(name: str) -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    times, check, wrong = _scenario(name)
    # one seeded draw; each check is at the 99.9 % level, so about 1 % of the seeds fail
    # one of the 14 by chance (17 did, at 1.98 against 1.95, when the default became 1.73)
    delays = make_process(model, "fifo", seed=18).sample_path(times)
    assert np.all(np.diff(times + delays, axis=1) >= -1e-12)  # never overtakes
    for k in check:
        assert ks(delays[:, k], model.cdf) <= FIFO_BOUND, k
    # The nominal-interval construction told the other mode's interval is 14-90x off.
    old = nominal_interval_fifo(model, times, wrong, seed=17)
    assert ks(old[:, check[-1]], model.cdf) > 5 * FIFO_BOUND
    if name == "exponential gaps":  # and random gaps are not its regular ones even at their
        mean = nominal_interval_fifo(model, times, 0.002, seed=17)  # mean (2x off)
        assert ks(mean[:, check[-1]], model.cdf) > FIFO_BOUND


@pytest.mark.parametrize(
    "spec",
    [
        "uniform:low=0.01,high=0.05,factor=2",
        "lognormal:mean=0.03,std=0.02,loc=0.01",
        "lognormal:mu=-4,sigma=1,loc=0.005",  # long tail: 1e-12 quantile at 25 s
        "normal:mean=0.03,std=0.01",  # truncated at 0 (mass 0.13 % removed)
        "normal:mean=0.01,std=0.01",  # truncated at 0 (16 % removed), density > 0 at 0
        "gamma:shape=0.6,scale=0.02",  # no shift, density infinite at 0
    ],
)
def test_fifo_has_the_law_of_every_continuous_model(spec: str) -> None:
    model = parse_delay(spec)
    rng = np.random.default_rng(5)
    times = _from_gaps(rng.exponential(0.002, (FIFO_ROWS, 60)))
    delays = make_process(model, "fifo", seed=23).sample_path(times)
    assert np.all(np.diff(times + delays, axis=1) >= -1e-12)
    for k in (1, 60):
        assert ks(delays[:, k], model.cdf) <= FIFO_BOUND
    # FIFO over independent draws of the target instead is far off.
    naive = ordered_release(times, model.sample(rng, times.shape)) - times
    assert ks(naive[:, -1], model.cdf) > 5 * FIFO_BOUND


def test_fifo_next_is_sample_path_one_message_at_a_time() -> None:
    """`next` and `sample_path` take the same steps from the same uniforms, so the law tests
    above hold for `next` too; rows of `sample_path` are paths on their own."""
    model = parse_delay(DEFAULT_DELAY_SPEC)
    times, _, _ = _scenario("10 ms then 0.5 ms", rows=8)
    times[:, 60:64] = times[:, 60:61]  # the same anchor four times: zero gaps
    paths = make_process(model, "fifo", seed=4).sample_path(times)
    shared = np.random.default_rng(4)  # per-row processes drawing from one stream, in turn
    for row, path in zip(times, paths, strict=True):
        proc = make_process(model, "fifo", seed=shared)
        np.testing.assert_allclose([proc.next(t) for t in row], path, rtol=0, atol=1e-12)
    assert np.all(paths[:, 61:64] == paths[:, 60:61])  # a zero gap: released together


@pytest.mark.parametrize("spec", [DEFAULT_DELAY_SPEC, "lognormal:mu=-4,sigma=1,loc=0.005"])
def test_fifo_sample_path_brackets_hold_for_extreme_gaps(spec: str) -> None:
    """Gaps from a nanosecond to an hour, beyond both ends of sample_path's grid of tables:
    its brackets must still hold, so it still takes next()'s steps."""
    model = parse_delay(spec)
    gaps = 10 ** np.random.default_rng(6).uniform(-9, 3.6, (20, 300))
    times = _from_gaps(gaps)
    paths = make_process(model, "fifo", seed=2).sample_path(times)
    shared = np.random.default_rng(2)
    for row, path in zip(times, paths, strict=True):
        proc = make_process(model, "fifo", seed=shared)
        np.testing.assert_allclose([proc.next(t) for t in row], path, rtol=1e-9, atol=1e-12)


def test_fifo_next_keeps_order_for_an_anchor_before_the_latest() -> None:
    proc = make_process(DEFAULT_DELAY_SPEC, "fifo", seed=8)
    t = [0.0, 0.010, 0.004, 0.010, 0.0105, 0.020]
    e = [proc.next(x) for x in t]
    release = np.add(t, e)
    assert release[2] == pytest.approx(release[1], abs=1e-15)  # late anchor: with the latest
    assert release[3] == pytest.approx(release[1], abs=1e-15)  # the same anchor again
    assert np.all(np.diff(release) >= -1e-15)
    # The late anchor does not move the clock back: the next step starts from 0.010.
    again = make_process(DEFAULT_DELAY_SPEC, "fifo", seed=8)
    same = [again.next(x) for x in [0.0, 0.010, 0.010, 0.010, 0.0105, 0.020]]
    np.testing.assert_allclose(e[4:], same[4:], rtol=0, atol=0)


@pytest.mark.parametrize("spec", [DEFAULT_DELAY_SPEC, "uniform:low=0.01,high=0.05,factor=2",
                                  "lognormal:mu=-4,sigma=1,loc=0.005", "normal:mean=0.01,std=0.01",
                                  "gamma:shape=0.6,scale=0.02,factor=1.5"])
def test_fifo_steps_solve_for_the_window_law(spec: str) -> None:
    """Each step is e = max(e_prev - gap, F_gap^-1(u)) with F_gap(x) = G(x) / G(x + gap),
    checked with the model's own (generic, scipy.stats where it has one) cdf."""
    model = parse_delay(spec)
    proc = make_process(model, "fifo", seed=0)
    assert isinstance(proc, FifoProcess)
    rng = np.random.default_rng(1)
    e_prev = model.sample(rng, 1000)
    gap = 10 ** rng.uniform(-6, 0, 1000)
    u = rng.uniform(0, 1, 1000)
    jumps = 0
    for e0, g, w in zip(e_prev, gap, u, strict=True):
        e, ge = proc._step(float(e0), float(model.cdf(e0)), float(g), float(w))
        assert ge == pytest.approx(float(model.cdf(e)), rel=1e-9, abs=1e-300)
        assert e >= e0 - g
        f = float(model.cdf(e)) / float(model.cdf(e + g))
        if e > e0 - g:  # a mark of the window beat the decayed delay: e is F_gap^-1(u)
            jumps += 1
            assert f == pytest.approx(w, rel=1e-9)
        else:  # none did: u <= F_gap(e0 - g)
            assert w <= f * (1 + 1e-12)
    assert 100 < jumps < 900  # both branches are exercised


def test_fifo_refuses_traces_and_quantised_models(tmp_path: Path) -> None:
    path = tmp_path / "rtt.csv"
    path.write_text("0.01\n0.02\n")
    for spec in (f"trace:{path}", DEFAULT_DELAY_SPEC + ",quantum=0.01"):
        with pytest.raises(ConfigError, match="fifo mode needs a continuous delay model"):
            make_process(spec, "fifo")
    with pytest.raises(ConfigError, match="no correlation time"):
        make_process(DEFAULT_DELAY_SPEC, "fifo", 0.1)
    const = make_process("const:0.02", "fifo", seed=0)
    np.testing.assert_allclose(const.sample_path(np.arange(10) * 0.001), 0.02)
    assert const.next(0.0) == const.next(0.001) == 0.02


def test_parse_process() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    assert isinstance(parse_process("independent", model), IndependentProcess)
    ar1 = parse_process("ar1:tau=0.5", model, seed=1)
    assert isinstance(ar1, AR1Process) and ar1.correlation_time_s == 0.5
    hold = parse_process("hold:tau=0.1", DEFAULT_DELAY_SPEC)
    assert isinstance(hold, HoldProcess) and hold.correlation_time_s == 0.1
    assert isinstance(parse_process("fifo", model), FifoProcess)
    for bad, match in [
        ("ar1", "missing parameter.*tau"),
        ("ar1:tau=0", "greater than 0"),
        ("fifo:tau=1", "unknown parameter.*tau"),
        ("fifo:interval=0.0005", "takes no interval"),
        ("smooth:tau=1", "unknown mode 'smooth'"),
    ]:
        with pytest.raises(ConfigError, match=match):
            parse_process(bad, model)


@pytest.mark.parametrize("mode", ["independent", "ar1", "hold", "fifo"])
def test_sample_path_shapes_including_empty_ones(mode: str) -> None:
    tau = 0.1 if mode in ("ar1", "hold") else None
    proc = make_process(DEFAULT_DELAY_SPEC, mode, tau, seed=0)
    times = np.arange(7) * 0.001
    assert proc.sample_path(times).shape == (7,)
    assert proc.sample_path(times, runs=3).shape == (3, 7)
    assert proc.sample_path(np.tile(times, (4, 1))).shape == (4, 7)
    assert proc.sample_path(times[:1]).shape == (1,)
    assert proc.sample_path(times[:0]).shape == (0,)
    assert proc.sample_path(times, runs=0).shape == (0, 7)
    assert proc.sample_path(np.zeros((3, 0))).shape == (3, 0)
    with pytest.raises(ValueError, match="runs=2 does not match"):
        proc.sample_path(np.tile(times, (4, 1)), runs=2)
    assert np.all(proc.sample_path(times, runs=3) >= 0.01)


def test_ordered_release_is_fifo() -> None:
    arrivals = np.array([0.0, 0.001, 0.002, 0.003])
    delays = np.array([0.010, 0.002, 0.020, 0.001])
    np.testing.assert_allclose(ordered_release(arrivals, delays), [0.010, 0.010, 0.022, 0.022])


def test_make_process_validation() -> None:
    with pytest.raises(ConfigError, match="unknown delay process mode 'ar2'"):
        make_process(DEFAULT_DELAY_SPEC, "ar2", 0.1)
    with pytest.raises(ConfigError, match="needs a correlation time"):
        make_process(DEFAULT_DELAY_SPEC, "ar1")
    with pytest.raises(ConfigError, match="positive"):
        make_process(DEFAULT_DELAY_SPEC, "hold", -1.0)
    proc = make_process(DEFAULT_DELAY_SPEC, "independent", seed=0)
    with pytest.raises(ValueError, match="must not decrease"):
        proc.sample_path([0.0, 0.002, 0.001])


# ---------------------------------------------------------------------------------------------
# Loss
# ---------------------------------------------------------------------------------------------


def _bursts(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_loss_specs() -> None:
    assert parse_loss("none") == NoLoss()
    assert parse_loss("bernoulli:p=0.01") == BernoulliLoss(0.01)
    model = parse_loss("gilbert:p=0.01,r=0.3")
    assert model == GilbertLoss(0.01, 0.3, 0.0, 1.0)
    assert model.spec == "gilbert:p=0.01,r=0.3,h=0,k=1"
    for m in (NoLoss(), BernoulliLoss(0.2), model, GilbertLoss(0.1, 0.2, 0.3, 0.9)):
        assert parse_loss(m.spec) == m


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("drop:p=0.1", "unknown model 'drop'"),
        ("bernoulli", "missing parameter.*p"),
        ("bernoulli:p=1.5", "must be <= 1"),
        ("bernoulli:p=-0.1", "must be at least 0"),
        ("gilbert:p=0.1", "missing parameter.*r"),
        ("gilbert:p=0,r=0", "cannot both be 0"),
        ("gilbert:p=0.1,r=0.2,q=3", "unknown parameter.*q"),
        ("none:p=0.1", "unknown parameter"),
        ("bernoulli:0.1", "key=value"),
    ],
)
def test_bad_loss_specs(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_loss(spec)


def test_bernoulli_rate_and_bursts() -> None:
    model = parse_loss("bernoulli:p=0.05")
    lost = model.sample(np.random.default_rng(1), 400_000)
    assert lost.dtype == bool
    assert lost.mean() == pytest.approx(0.05, abs=0.0015)
    assert _bursts(lost).mean() == pytest.approx(1 / 0.95, abs=0.02)
    proc = model.process(seed=2)
    assert np.mean([proc.next() for _ in range(40_000)]) == pytest.approx(0.05, abs=0.005)


def test_gilbert_stationary_rate_and_mean_burst_length() -> None:
    model = parse_loss("gilbert:p=0.01,r=0.3")
    assert model.loss_rate() == pytest.approx(0.01 / 0.31)
    lost = model.sample(np.random.default_rng(3), 1_000_000)
    assert lost.mean() == pytest.approx(model.loss_rate(), abs=0.003)
    bursts = _bursts(lost)
    assert bursts.size > 8000
    assert bursts.mean() == pytest.approx(1 / 0.3, abs=0.15)  # SE ~ 0.03
    # Vectorised over runs: every row is its own stationary chain.
    runs = model.sample(np.random.default_rng(4), (200, 5000))
    assert runs.shape == (200, 5000)
    assert runs.mean() == pytest.approx(model.loss_rate(), abs=0.004)
    assert runs[:, 0].mean() == pytest.approx(model.loss_rate(), abs=0.04)
    proc = model.process(seed=5)
    seq = np.array([proc.next() for _ in range(100_000)])
    assert seq.mean() == pytest.approx(model.loss_rate(), abs=0.008)
    assert _bursts(seq).mean() == pytest.approx(1 / 0.3, abs=0.4)


def test_gilbert_elliott_with_partial_loss_in_each_state() -> None:
    model = parse_loss("gilbert:p=0.05,r=0.2,h=0.4,k=0.98")
    expected = 0.2 * 0.6 + 0.8 * 0.02
    assert model.loss_rate() == pytest.approx(expected)
    lost = model.sample(np.random.default_rng(6), 1_000_000)
    assert lost.mean() == pytest.approx(expected, abs=0.004)
    assert parse_loss("gilbert:p=0,r=0.5").sample(np.random.default_rng(0), 100).sum() == 0
    assert model.sample(np.random.default_rng(0), (3, 0)).shape == (3, 0)
    assert model.sample(np.random.default_rng(0), (0, 5)).shape == (0, 5)
    assert parse_loss("gilbert:p=0.5,r=0").sample(np.random.default_rng(0), 100).all()


# ---------------------------------------------------------------------------------------------
# tc netem tables
# ---------------------------------------------------------------------------------------------


def _read_dist(text: str) -> np.ndarray:
    """Parse a .dist file the way iproute2's tc does (skip '#' lines, strtol every token)."""
    values = []
    for line in text.splitlines(keepends=True):
        if line.startswith("\n") or line.startswith("#"):
            continue
        values.extend(int(tok, 0) for tok in line.split())
    return np.asarray(values)


def test_netem_table_of_a_normal_reproduces_normal_quantiles() -> None:
    # mean >> std: the truncation at 0 is below 1e-300 here.
    model = parse_delay("normal:mean=1,std=0.01")
    table = netem_table(model)
    values = _read_dist(table.text)
    assert values.size == 4096
    np.testing.assert_array_equal(values, table.table)
    assert table.mean_s == pytest.approx(1.0) and table.jitter_s == pytest.approx(0.01)
    z = special.ndtri((np.arange(4096) + 0.5) / 4096)
    expected = np.clip(np.rint(z * NETEM_DIST_SCALE), -32768, 32767)
    assert np.max(np.abs(values - expected)) <= 1
    assert values.min() >= -32768 and values.max() <= 32767
    # Format: a comment line, then eight entries per line.
    lines = table.text.splitlines()
    assert lines[0].startswith("#")
    assert all(len(line.split()) == 8 for line in lines[1:]) and len(lines) == 513
    # A 4096-entry normal table reaches |z| = 3.5 only: nothing is clipped.
    assert table.clipped_fraction < 1e-3
    assert table.tc_args("hil") == "delay 1000000us 10000us distribution hil"


def test_netem_normal_table_agrees_with_iproute2s_normal_dist() -> None:
    shipped = next(
        (
            p
            for p in (
                Path("/usr/lib/x86_64-linux-gnu/tc/normal.dist"),
                Path("/usr/lib/tc/normal.dist"),
                Path("/usr/share/tc/normal.dist"),
            )
            if p.exists()
        ),
        None,
    )
    if shipped is None:
        pytest.skip("iproute2's normal.dist is not installed")
    theirs = _read_dist(shipped.read_text())
    ours = netem_table(parse_delay("normal:mean=1,std=0.01")).table.astype(int)
    assert theirs.size == ours.size == 4096
    # iproute2 samples the inverse CDF at (i + 1/8)/4096 instead of the cell midpoints, which
    # moves each entry by 3/8 of a cell: allow exactly that (plus rounding) and nothing more.
    i = np.arange(1, 4095)
    z_mid = special.ndtri((i + 0.5) / 4096)
    z_theirs = special.ndtri((i + 0.125) / 4096)
    allowed = np.abs(z_mid - z_theirs) * NETEM_DIST_SCALE + 3
    assert np.all(np.abs(ours[i] - theirs[i]) <= allowed)
    assert abs(np.mean(theirs) - np.mean(ours)) / NETEM_DIST_SCALE < 0.01


def test_netem_table_of_the_default_gamma_warns_about_the_clipped_tail() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    table = netem_table(model)
    top = 0.03 + model.std() * 32767 / NETEM_DIST_SCALE
    assert table.clipped_fraction == pytest.approx(float(model.scipy_dist.sf(top)), rel=1e-9)
    assert 0.003 < table.clipped_fraction < 0.005
    assert "clips" in table.warning and f"{top:.6g}" in table.warning
    assert table.table_max_s == pytest.approx(top, abs=2e-6)
    # What netem draws: mean + jitter * t / 8192 for a uniformly chosen entry t.
    draws = table.mean_s + table.jitter_s * table.table / NETEM_DIST_SCALE
    assert ks(draws, model.cdf) <= table.clipped_fraction + 1 / 4096 + 1e-4
    assert np.mean(draws) == pytest.approx(table.table_mean_s)
    assert table.table_mean_s < model.mean()  # clipping the tail lowers the mean
    # A wider jitter keeps more of the tail.
    wide = netem_table(model, jitter_s=3 * model.std())
    assert wide.clipped_fraction < 1e-6 < table.clipped_fraction
    assert np.mean(wide.mean_s + wide.jitter_s * wide.table / 8192) == pytest.approx(
        model.mean(), abs=5e-5
    )


def test_netem_table_without_tail_and_errors() -> None:
    table = netem_table("uniform:low=0.01,high=0.05")
    assert table.warning == "" and table.clipped_fraction == 0.0
    with pytest.raises(ConfigError, match="positive jitter"):
        netem_table("const:0.03")
    with pytest.raises(ConfigError, match="16384"):
        netem_table(DEFAULT_DELAY_SPEC, size=20_000)

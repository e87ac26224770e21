"""The shifted-gamma RTT model: recovery of known parameters, quantisation, KS, errors."""

from __future__ import annotations

import numpy as np
import pytest

from hil.channel import (
    DEFAULT_DELAY_SPEC,
    PAPER_TAU_MAX_QUANTILE,
    PAPER_TAU_MAX_S,
    parse_delay,
)
from hil.core.errors import ConfigError, DesignError
from hil.design.rtt import (
    GammaFit,
    default_model,
    fit_shifted_gamma,
    load_rtt_samples,
    model_of_spec,
    shape_for,
)


def _draws(shape, scale, loc, n, seed):
    return loc + np.random.default_rng(seed).gamma(shape, scale, n)


@pytest.mark.parametrize("shape, scale", [(2.0, 0.01), (1.5, 0.02), (4.0, 0.005)])
def test_recovers_parameters_from_quantised_samples(shape, scale):
    x = np.round(_draws(shape, scale, 0.01, 20000, seed=7) / 0.01) * 0.01
    fit = fit_shifted_gamma(x, quantum=0.01)
    assert fit.loc == pytest.approx(0.01)
    assert fit.shape == pytest.approx(shape, rel=0.06)
    assert fit.scale == pytest.approx(scale, rel=0.06)
    assert fit.mean == pytest.approx(0.01 + shape * scale, rel=0.01)
    assert fit.ks_pvalue > 0.01


def test_ignoring_the_quantisation_would_be_biased():
    # The same quantised data fitted as if exact: the interval-censored fit is what recovers it.
    x = np.round(_draws(2.0, 0.01, 0.01, 20000, seed=3) / 0.01) * 0.01
    naive = fit_shifted_gamma(x, quantum=0.0)
    good = fit_shifted_gamma(x, quantum=0.01)
    assert abs(good.shape - 2.0) < 0.1
    assert abs(naive.shape - 2.0) > 3 * abs(good.shape - 2.0)


def test_recovers_parameters_from_exact_samples():
    x = _draws(2.5, 0.008, 0.01, 20000, seed=11)
    fit = fit_shifted_gamma(x, quantum=0.0, loc=0.01)
    assert fit.shape == pytest.approx(2.5, rel=0.05)
    assert fit.scale == pytest.approx(0.008, rel=0.05)
    assert fit.ks_pvalue > 0.01
    # The quantile function is the shifted gamma's.
    assert fit.ppf(0.5) == pytest.approx(np.median(x), rel=0.02)


def test_ks_rejects_a_wrong_model():
    x = np.round(np.random.default_rng(5).uniform(0.01, 0.2, 5000) / 0.01) * 0.01
    assert fit_shifted_gamma(x).ks_pvalue < 1e-3


def test_default_model_has_the_papers_mean_minimum_and_tau_max():
    m = default_model()
    assert m.mean == pytest.approx(0.03)
    assert m.loc == 0.01
    # the shape rounded to 1.73 keeps tau_max within 0.1 ms of the paper's 0.11 s
    assert m.ppf(PAPER_TAU_MAX_QUANTILE) == pytest.approx(PAPER_TAU_MAX_S, abs=1e-4)
    assert m.shape == pytest.approx(shape_for(), abs=1e-3)
    # one default: the model the lab injects is the one the design assumes
    lab = parse_delay(DEFAULT_DELAY_SPEC)
    assert (lab.shape, lab.scale, lab.loc) == (m.shape, m.scale, m.loc)
    draws = m.rvs(200000, seed=1)
    assert draws.min() >= 0.01 and draws.mean() == pytest.approx(0.03, rel=0.01)


@pytest.mark.parametrize("samples, match", [
    (np.full(5, 0.03), "at least 10"),
    (np.array([0.02] * 9 + [np.nan]), "finite"),
    (np.array([0.02] * 9 + [-0.01]), ">= 0"),
    (np.array([0.02] * 10 + [0.03] * 10), "only 2 quantisation"),
])
def test_bad_samples_are_clear_errors(samples, match):
    with pytest.raises(DesignError, match=match):
        fit_shifted_gamma(samples)


def test_bad_quantile_is_an_error():
    with pytest.raises(DesignError):
        default_model().ppf(1.0)
    assert isinstance(default_model(), GammaFit)


def test_csv_with_and_without_header(tmp_path):
    a = tmp_path / "a.csv"
    a.write_text("rtt\n0.01\n0.02\n\n0.03\n")
    b = tmp_path / "b.csv"
    b.write_text("0.01,extra\n0.04,x\n")
    one = load_rtt_samples(a)
    np.testing.assert_allclose(one.values, [0.01, 0.02, 0.03])
    assert one.quantum is None  # a plain CSV: the caller assumes the paper's 0.01 s
    np.testing.assert_allclose(load_rtt_samples(b).values, [0.01, 0.04])
    # the rtt_s column of `hil replay --csv`, wherever it is: exact samples
    c = tmp_path / "link_rtt.csv"
    c.write_text("t_s,log_time_ns,publish_time_ns,seq,stamp_ns,rtt_s\n"
                 "0.5,1800000000500000000,1800000000500000000,1,1800000000500000000,0.021\n"
                 "0.6,1800000000600000000,1800000000600000000,2,1800000000600000000,0.034\n")
    rec = load_rtt_samples(c)
    np.testing.assert_allclose(rec.values, [0.021, 0.034])
    assert rec.quantum == 0.0
    np.testing.assert_allclose(load_rtt_samples(tmp_path).values, rec.values)  # the folder
    bad = tmp_path / "bad.csv"
    bad.write_text("0.01\nfast\n")
    with pytest.raises(ConfigError, match="bad.csv:2"):
        load_rtt_samples(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_rtt_samples(tmp_path / "missing.csv")
    empty = tmp_path / "empty.csv"
    empty.write_text("rtt\n")
    with pytest.raises(ConfigError, match="no RTT samples"):
        load_rtt_samples(empty)
    # a column of wall-clock stamps is not RTTs: said so, not a failed fit
    stamps = tmp_path / "stamps.csv"
    stamps.write_text("log_time_ns,x\n1800000000500000000,1\n1800000000600000000,2\n")
    with pytest.raises(ConfigError, match="not round-trip times in seconds"):
        load_rtt_samples(stamps)
    with pytest.raises(ConfigError, match="neither MCAP recordings nor a link_rtt.csv"):
        load_rtt_samples(tmp_path / "nothing_here" if (tmp_path / "nothing_here").mkdir()
                         is None else tmp_path)


def test_a_delay_spec_is_a_design_model():
    gamma = model_of_spec("gamma:shape=2,scale=0.01,loc=0.005")
    assert (gamma.shape, gamma.scale, gamma.loc) == (2.0, 0.01, 0.005)
    # any other model: the fit the paper makes to measured RTTs, on draws from it
    lognormal = model_of_spec("lognormal:mean=0.03,std=0.01,loc=0.01")
    assert lognormal.mean == pytest.approx(0.03, rel=0.02) and lognormal.n == 20_000

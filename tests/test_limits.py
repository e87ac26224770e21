"""The session's time limits derive from its delay model and hold in the paper's scenario."""

from __future__ import annotations

import numpy as np
import pytest

from hil.channel import parse_delay
from hil.core.errors import ConfigError
from hil.session import limits
from hil.session.config import load_session


def test_the_default_watchdog_is_derived_from_the_papers_link() -> None:
    s = load_session(env={})
    w = limits.watchdog_s(s)
    model = parse_delay(s["netem.delay"])
    # A gap between two commands' arrivals longer than the watchdog needs a round trip that
    # far above the minimum: at most once in a million commands.
    tail = 1.0 - float(model.cdf(w - s["controller.period_s"] - s["plant.tick_s"]
                                 + float(model.ppf(0.0))))
    assert tail <= limits.TAIL_P
    # ... and 100 ms, the old fixed value, fails in normal operation (the two trips
    # in 20 s at 100 commands/s)
    old_tail = 1.0 - float(model.cdf(0.1 - 0.01 + float(model.ppf(0.0))))
    assert old_tail * 100 * 20 > 1
    assert w == 0.196
    assert limits.owner_lapse_s(s) == pytest.approx(5 * w)
    assert limits.echo_max_age_s(s) == 0.555
    assert limits.controller_stale_s(s) == w


def test_no_two_arrivals_of_a_simulated_session_are_a_watchdog_apart() -> None:
    """The paper's link, in order (as netem on TCP keeps it): 10^6 commands at 100/s, the
    arrival of each its sample's stamp plus its round trip."""
    from hil.channel import make_process

    s = load_session(env={})
    w = limits.watchdog_s(s)
    proc = make_process(parse_delay(s["netem.delay"]), "fifo", seed=3)
    sent = np.arange(200_000) * 0.01
    rtt = proc.sample_path(sent, runs=5)  # 5 runs of 2000 s
    gaps = np.diff(sent + rtt, axis=1)
    assert gaps.max() < w
    assert (gaps > 0.1).sum() > 10  # where a 100 ms watchdog would have tripped


def test_loss_lengthens_the_watchdog_by_the_loss_runs_it_must_ride_through() -> None:
    base = limits.watchdog_s(load_session(env={}))
    lossy = limits.watchdog_s(load_session(env={"HIL_NETEM_LOSS": "bernoulli:p=0.05"}))
    # 0.05^4 = 6.25e-6 > 1e-6 > 0.05^5: runs of 4 losses are to be ridden through
    assert limits.loss_run(__import__("hil.channel", fromlist=["x"]).parse_loss(
        "bernoulli:p=0.05"), limits.TAIL_P) == 4
    assert lossy == pytest.approx(base + 4 * 0.01, abs=1.5e-3)


def test_a_number_overrides_auto_and_bad_values_are_clear_errors() -> None:
    s = load_session(env={"HIL_PLANT_WATCHDOG_S": "0.25"})
    assert limits.watchdog_s(s) == 0.25 and limits.owner_lapse_s(s) == 1.25
    for bad in ("soon", "-1", "0", "nan"):
        with pytest.raises(ConfigError, match="plant.watchdog_s"):
            limits.watchdog_s(load_session(env={"HIL_PLANT_WATCHDOG_S": bad}))
    with pytest.raises(ConfigError, match="unknown parameter"):
        limits.watchdog_s(load_session(env={"HIL_DELAY": "gamma:shap=2"}))

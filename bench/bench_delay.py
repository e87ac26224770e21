"""Delay sampling throughput and what each order mode does on a FIFO (TCP) link.

Run: ``.venv/bin/python bench/bench_delay.py``. Bounded (about half a minute on 2 busy cores).

Part 1 times (1000, 1000) draws of the default gamma: `DelayModel.sample` against the
baseline ``scipy.stats.gamma(...).rvs`` in the same run, and the correlated processes'
``sample_path`` for 1000 runs x 1000 messages. Medians of repeated runs. Then what netem pays
in fifo mode: building the process, and each ``next()`` (median, p90, p99 of 20,000 calls)
for messages every 0.5 ms, every 10 ms and at exponential gaps.

Part 2 replays 100 s of messages at 2 kHz (the uplink) and 100 Hz (the downlink) through each
order mode and reports: the fraction of messages that would not overtake their predecessor,
and, after FIFO release (`ordered_release`), the KS distance of the released delays from the
target and their mean and p99. These are the numbers quoted in docs/delay-models.md.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
from scipy import stats

from hil.channel import (
    DEFAULT_DELAY_SPEC,
    DelayModel,
    make_process,
    ordered_release,
    parse_delay,
    parse_loss,
)

SHAPE = (1000, 1000)


def median_time(fn: Callable[[], object], repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def part1() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    rng = np.random.default_rng(0)
    frozen = model.scipy_dist
    base = median_time(lambda: frozen.rvs(size=SHAPE, random_state=rng))
    print(f"(1000, 1000) draws of {model.spec}, median of 7")
    print(f"  scipy.stats.gamma(...).rvs (baseline)   {base * 1e3:8.1f} ms   1.00x")
    rows = [
        ("DelayModel.sample", lambda: model.sample(rng, SHAPE)),
        ("  + quantum=0.01", lambda: parse_delay(model.spec + ",quantum=0.01").sample(rng, SHAPE)),
    ]
    times = np.arange(SHAPE[1]) * 0.0005
    for mode, tau, kw in (
        ("independent", None, {}),
        ("ar1", 0.1, {}),
        ("hold", 0.1, {}),
        ("fifo", None, {}),
    ):
        proc = make_process(model, mode, tau, seed=1, **kw)
        rows.append(
            (f"{mode}.sample_path (runs=1000)", lambda p=proc: p.sample_path(times, runs=1000))
        )
    loss = parse_loss("gilbert:p=0.01,r=0.3")
    rows.append(("gilbert loss sample (1000, 1000)", lambda: loss.sample(rng, SHAPE)))
    for name, fn in rows:
        t = median_time(fn, repeats=5)
        print(f"  {name:38s} {t * 1e3:8.1f} ms   {base / t:5.2f}x")
    proc = make_process(model, "ar1", 0.1, seed=2)
    n = 20_000
    t0 = time.perf_counter()
    for k in range(n):
        proc.next(k * 0.0005)
    per = (time.perf_counter() - t0) / n
    print(f"  ar1 next() per message                 {per * 1e6:8.1f} us")
    fifo_costs(model)


def fifo_costs(model: DelayModel) -> None:
    """What netem pays per forwarded frame in fifo mode (`next`, one call per frame), and at
    start-up or a reconfiguration (building the process)."""
    t0 = time.perf_counter()
    for _ in range(100):
        make_process(model, "fifo", seed=0)
    print(f"  fifo process construction              {(time.perf_counter() - t0) * 1e4:8.1f} us"
          "   (no tables: next() needs none)")
    proc = make_process(model, "fifo", seed=0)
    t0 = time.perf_counter()
    proc._table(0.0005)  # type: ignore[attr-defined]
    print(f"  fifo sample_path table, one gap         {(time.perf_counter() - t0) * 1e3:8.1f} ms")
    rng = np.random.default_rng(0)
    for name, gaps in (("every 0.5 ms", np.full(20_000, 0.0005)),
                       ("every 10 ms", np.full(20_000, 0.01)),
                       ("exponential gaps, mean 2 ms", rng.exponential(0.002, 20_000))):
        proc = make_process(model, "fifo", seed=1)
        times = np.cumsum(gaps).tolist()
        cost = np.empty(len(times))
        clock = time.perf_counter_ns
        for k, t in enumerate(times):
            t0 = clock()
            proc.next(t)
            cost[k] = clock() - t0
        p50, p90, p99 = np.percentile(cost, [50, 90, 99]) / 1e3
        print(f"  fifo next() {name:28s} median {p50:5.1f} us, p90 {p90:5.1f} us, "
              f"p99 {p99:5.1f} us")


def part2() -> None:
    model = parse_delay(DEFAULT_DELAY_SPEC)
    cases = [("independent", None), ("ar1", 0.01), ("ar1", 0.1), ("ar1", 1.0), ("ar1", 5.0)]
    cases += [("hold", 0.01), ("hold", 0.1), ("hold", 1.0), ("fifo", None)]
    for interval in (0.0005, 0.01):
        n = int(100.0 / interval)
        times = np.arange(n) * interval
        print(f"\n100 s of messages every {interval * 1e3:g} ms ({n} messages), {model.spec}")
        print(
            "  mode         tau_s  in_order  KS(released)  mean_ms  p99_ms   (target "
            f"{model.mean() * 1e3:.1f} / {model.ppf(0.99) * 1e3:.1f})"
        )
        for mode, tau in cases:
            delays = make_process(model, mode, tau, seed=7).sample_path(times)
            in_order = float(np.mean(np.diff(times + delays) >= -1e-15))
            released = ordered_release(times, delays) - times
            ks = stats.kstest(released, model.cdf).statistic
            print(
                f"  {mode:11s} {tau if tau is not None else '-':>6} {in_order:9.4f} {ks:13.4f}"
                f" {released.mean() * 1e3:8.2f} {np.quantile(released, 0.99) * 1e3:7.1f}"
            )


if __name__ == "__main__":
    part1()
    part2()

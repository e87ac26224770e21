"""Monte Carlo speed of `hil sim` (issue 3).

1000 runs of 10 s at 2 kHz (the paper's design, the paper's gamma RTT), vectorised across
runs, against sequential single runs measured in the same process (a sample of them, the
total extrapolated to 1000), and the real-time factor of one run. Targets: <= 60 s for the
1000 runs, a single run >= 20x real time. Run: `python bench/bench_sim.py [--runs N]`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.law.pid2dof import ControllerConfig  # noqa: E402
from hil.sim.engine import SimSettings, simulate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--sequential", type=int, default=10, help="single runs to time")
    args = ap.parse_args()
    cfg = ControllerConfig.load(None)
    base = SimSettings(duration_s=args.duration, runs=1, seed=1)

    singles = []
    for k in range(args.sequential):
        t0 = time.perf_counter()
        simulate(cfg, replace(base, seed=k))
        singles.append(time.perf_counter() - t0)
    single = statistics.median(singles)

    t0 = time.perf_counter()
    result = simulate(cfg, replace(base, runs=args.runs))
    vectorised = time.perf_counter() - t0
    m = result.metrics()
    sequential_total = single * args.runs
    print(f"single run of {args.duration:g} s: median {single:.3f} s over {args.sequential} "
          f"runs -> real-time factor {args.duration / single:.1f}x (target >= 20x)")
    print(f"{args.runs} runs vectorised: {vectorised:.1f} s (target <= 60 s); sequential "
          f"{args.runs} runs (extrapolated from the median single run): "
          f"{sequential_total:.1f} s -> speed-up {sequential_total / vectorised:.1f}x")
    print(f"unstable fraction {m['unstable_fraction']:.3f}, overshoot p95 "
          f"{m['overshoot']['p95']:.4f}, RTT mean p50 {m['rtt']['mean_s']['p50'] * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())

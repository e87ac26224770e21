"""Benchmark: the paper's design end to end (`run_design()` with the shipped parameters).

Budget (issue 2): <= 30 s on this machine. Prints the median of a few runs, its ratio to the
budget, and the median cost of each stage measured in the same run (so the ratios hold on a
noisy, shared machine).

    .venv/bin/python bench/bench_design.py [--runs N]
"""

from __future__ import annotations

import argparse
import statistics
import time

from hil.design import run_design
from hil.design.loop import Loop
from hil.design.margins import compute_margins
from hil.design.pid import design_pid
from hil.design.plant import DelayedPlant
from hil.design.rtt import default_model
from hil.design.twodof import design_two_dof
from hil.plant.linearize import linearize
from hil.plant.params import HydraulicParams

BUDGET_S = 30.0


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    params = HydraulicParams.default()
    totals, stages = [], {k: [] for k in ("linearize", "rtt", "pid", "margins", "2dof")}
    result = None
    for _ in range(args.runs):
        t, result = _timed(run_design)
        totals.append(t)
        t, lin = _timed(lambda: linearize(params))
        stages["linearize"].append(t)
        t, rtt = _timed(default_model)
        stages["rtt"].append(t)
        plant = DelayedPlant(tuple(lin.num), tuple(lin.den), rtt.mean)
        t, pid = _timed(lambda plant=plant: design_pid(plant, 1.1))
        stages["pid"].append(t)
        loop = Loop(plant=plant, kp=pid.kp, ki=pid.ki, kd=pid.kd)
        gains = (lin.k_ratio_min, lin.k_ratio_max)
        t, _ = _timed(lambda loop=loop, gains=gains: compute_margins(loop, gains))
        stages["margins"].append(t)
        t, _ = _timed(lambda plant=plant, pid=pid: design_two_dof(plant, pid.kp, pid.ki,
                                                                  pid.kd))
        stages["2dof"].append(t)
    med = statistics.median(totals)
    print(f"run_design (paper's case), {args.runs} runs: median {med:.2f} s "
          f"(min {min(totals):.2f}, max {max(totals):.2f}); budget {BUDGET_S:.0f} s; "
          f"ratio {med / BUDGET_S:.3f}")
    for name, ts in stages.items():
        m = statistics.median(ts)
        print(f"  {name:<10} median {m:7.3f} s   {m / med:6.1%} of the end-to-end median")
    d = result.to_dict()
    p = d["pid"]
    print(f"gains kp={p['kp']:.6g} ki={p['ki']:.6g} kd={p['kd']:.6g} (paper 12.7534, 31.1783, "
          f"0.1472): deviations {p['kp'] / 12.7534 - 1:+.2e}, {p['ki'] / 31.1783 - 1:+.2e}, "
          f"{p['kd'] / 0.1472 - 1:+.2e}")
    print(f"Ms {p['ms']:.6g}; touching at {', '.join(f'{w:.5g}' for w in p['tangency_rad_s'])}"
          " rad/s")
    if med > BUDGET_S:
        raise SystemExit(f"over budget: {med:.1f} s > {BUDGET_S:.0f} s")


if __name__ == "__main__":
    main()

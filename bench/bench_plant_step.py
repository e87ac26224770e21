"""Cost and accuracy of the plant integrators (issue 2).

For each integrator choice: the median wall time of one 0.5 ms tick (the real-time budget is
500 µs; the target is <= 100 µs), and the max position error over a 6 s closed-loop 0.1 m
square pulse (the paper's gains, constant 0.03 s RTT) against fine-step references: RK4 at
2.5 µs with the friction sign regularised (v_reg = 1e-4 m/s), and the semi-implicit scheme at
0.5 µs. Cost is measured by replaying the closed loop's own command sequence through a bare
model, so every variant sees the same input. Run: `python bench/bench_plant_step.py`.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.hydraulics.model import Cylinder  # noqa: E402
from hil.hydraulics.params import HydraulicParams  # noqa: E402
from hil.law import ControllerConfig  # noqa: E402
from hil.sim import SimSettings, simulate  # noqa: E402

PAPER = ControllerConfig(kp=12.7534, ki=31.1783, kd=0.1472, omega0=4.7, b=1.0, tau_sp=0.0)
CANDIDATES = [("semi-implicit", 2), ("semi-implicit", 5), ("semi-implicit", 10),
              ("semi-implicit", 20), ("rk4", 10), ("rk4", 20), ("rk4", 50)]
REFERENCES = [("rk4", 200), ("semi-implicit", 1000)]


def closed_loop(integrator: str, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    r = simulate(PAPER, SimSettings(duration_s=6.0, delay="const:0.03", integrator=integrator,
                                    substeps=substeps))
    return r.position[0], r.applied_u[0]


def tick_cost_us(integrator: str, substeps: int, u: np.ndarray, repeats: int = 5) -> float:
    params = HydraulicParams.default()
    medians = []
    commands = [float(x) for x in u[:4000]]
    for _ in range(repeats):
        plant = Cylinder(params, integrator=integrator, substeps=substeps)  # type: ignore[arg-type]
        step, clock = plant.step, time.perf_counter_ns
        costs = []
        for cmd in commands:
            t0 = clock()
            step(cmd)
            costs.append(clock() - t0)
        medians.append(statistics.median(costs) / 1000)
    return statistics.median(medians)


def main() -> int:
    refs = {f"{i}@{n}": closed_loop(i, n)[0] for i, n in REFERENCES}
    ref_name = f"{REFERENCES[0][0]}@{REFERENCES[0][1]}"
    _, u_ref = closed_loop(*REFERENCES[0])
    print(f"{'integrator':<16}{'h (us)':>8}{'cost/tick us':>14}"
          + "".join(f"{'err vs ' + k + ' mm':>26}" for k in refs))
    rows = []
    for integrator, n in CANDIDATES + REFERENCES:
        pos, _ = closed_loop(integrator, n)
        cost = tick_cost_us(integrator, n, u_ref, repeats=3 if n > 100 else 5)
        errs = [float(np.max(np.abs(pos - ref))) * 1e3 for ref in refs.values()]
        rows.append((integrator, n, cost, errs))
        print(f"{integrator:<16}{500 / n:>8.2f}{cost:>14.1f}" + "".join(f"{e:>26.4f}"
                                                                        for e in errs))
    chosen = next(r for r in rows if r[0] == "semi-implicit" and r[1] == 10)
    print(f"\nchosen: semi-implicit, 10 substeps (50 us): {chosen[2]:.1f} us/tick "
          f"(target <= 100 us, {chosen[2] / 500:.1%} of the 500 us tick), max error "
          f"{chosen[3][0]:.4f} mm vs {ref_name} (target <= 0.5 mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

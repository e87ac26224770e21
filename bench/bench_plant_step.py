"""Cost and accuracy of the plant integrators (issue 2).

For each integrator choice: the median wall time of one 0.5 ms tick (the real-time budget is
500 µs; the target is <= 100 µs), and the max position error over a 6 s closed-loop 0.1 m
square pulse (the paper's gains, constant 0.03 s RTT) against fine-step references: RK4 at
2.5 µs with the friction sign regularised (v_reg = 1e-4 m/s), and the semi-implicit scheme at
0.5 µs. Cost is measured by replaying the closed loop's own command sequence through a bare
model, so every variant sees the same input. Run: `python bench/bench_plant_step.py`.

Then, in the same run, the plant node's per-tick driver cost (`read` + `write`, what the node
calls once per tick) of the native `sim` driver beside the `fmu` driver (docs/fmi.md) on the
same commands: the cylinder exported by `hil export-fmu` (pythonfmu: the same model behind FMI
and an embedded-Python call), and FMPy's FMI 3.0 C template compiled with gcc (no equations:
the floor of FMPy's and the FMI calls' own cost). Needs the fmi extra; skipped without it.
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.law.pid2dof import ControllerConfig  # noqa: E402
from hil.plant.model import Cylinder  # noqa: E402
from hil.plant.params import HydraulicParams  # noqa: E402
from hil.sim.engine import SimSettings, simulate  # noqa: E402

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


def driver_cost_us(make: Callable[[], Any], u: np.ndarray, repeats: int = 5
                   ) -> tuple[float, float]:
    """(median, p99) of one tick's read + write in µs, medians over `repeats` fresh drivers."""
    commands = [float(x) for x in u[:4000]]
    p50, p99 = [], []
    for _ in range(repeats):
        driver = make()
        read, write, clock = driver.read, driver.write, time.perf_counter_ns
        costs = []
        try:
            for cmd in commands:
                t0 = clock()
                read(0, 500_000)
                write(0, 500_000, cmd)
                costs.append(clock() - t0)
        finally:
            driver.close()
        p50.append(statistics.median(costs) / 1000)
        p99.append(float(np.percentile(costs, 99)) / 1000)
    return statistics.median(p50), statistics.median(p99)


def _template_fmu(d: Path) -> Path | None:
    """FMPy's FMI 3.0 co-simulation template, compiled with gcc (as tests/test_fmi.py)."""
    import fmpy
    from fmpy.template import create_fmu, generate_model_description
    from fmpy.util import create_zip_archive

    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    src, unz = d / "template.fmu", d / "template"
    create_fmu(generate_model_description(n_parameters=1, n_inputs=1, n_outputs=2,
                                          n_states=0), src)
    zipfile.ZipFile(src).extractall(unz)
    (unz / "binaries" / "x86_64-linux").mkdir(parents=True)
    subprocess.run([cc, "-shared", "-fPIC", "-O2", f"-I{Path(fmpy.__file__).parent / 'c-code'}",
                    "-o", str(unz / "binaries" / "x86_64-linux" / "model.so"),
                    str(unz / "sources" / "model.c")], check=True)
    out = d / "template_built.fmu"
    create_zip_archive(out, unz)
    (d / "template_map.toml").write_text('valve = "u0"\nposition = "y0"\nvelocity = "y1"\n'
                                         '[step]\nsize_s = 0.0005\n')
    return out


def driver_costs(u: np.ndarray) -> None:
    from hil.session.config import load_session
    from plant_node.driver import load_driver

    def session(**overrides: str) -> Any:
        return load_session(None, env={}, overrides=overrides)

    rows = [("sim (native, compiled kernel)",
             driver_cost_us(lambda: load_driver("sim")(session()), u))]
    try:
        from hil.plant.fmi.export import CYLINDER_MAP, export_cylinder
    except ImportError:
        print("fmu driver: the fmi extra is not installed; skipped")
        return
    with tempfile.TemporaryDirectory(prefix="bench-fmu-") as tmp:
        d = Path(tmp)
        cyl = export_cylinder(d / "cylinder.fmu")
        (d / "cylinder_map.toml").write_text(CYLINDER_MAP)
        fmu = load_driver("fmu")
        rows.append(("fmu: hil export-fmu cylinder (FMI 2.0, pythonfmu)", driver_cost_us(
            lambda: fmu(session(**{"plant.driver": "fmu", "plant.fmu": str(cyl),
                                   "plant.fmu_map": str(d / "cylinder_map.toml")})), u)))
        template = _template_fmu(d)
        if template is not None:
            rows.append(("fmu: FMPy's C template, no equations (FMI 3.0)", driver_cost_us(
                lambda: fmu(session(**{"plant.driver": "fmu", "plant.fmu": str(template),
                                       "plant.fmu_map": str(d / "template_map.toml")})), u)))
    print(f"\n{'plant driver, read + write per 0.5 ms tick':<52}{'p50 us':>9}{'p99 us':>9}"
          f"{'p50 of tick':>13}")
    for name, (p50, p99) in rows:
        print(f"{name:<52}{p50:>9.1f}{p99:>9.1f}{p50 / 500:>13.1%}")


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
    driver_costs(u_ref)
    return 0


if __name__ == "__main__":
    sys.exit(main())

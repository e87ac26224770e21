"""The project's servo-valve cylinder as a pythonfmu co-simulation slave (`hil export-fmu`).

This file is copied into the FMU's resources and runs inside the importing tool's Python: it
needs the `hil` package (this project, installed) importable there (docs/fmi.md). It runs
`hil.plant.model.Cylinder`, the same model and integrator as the built-in `sim` driver,
with the parameter set that `hil export-fmu --params` embedded as resources/hydraulic_params.toml
and the solver settings of resources/solver.json (the start values of the FMU's parameters).

Variables (SI units):

- input ``u``: valve command, normalised to [-1, 1] (clipped; NaN counts as 0);
- outputs ``position_m`` (measured: the sensor's resolution and noise applied, as the plant
  node publishes it), ``velocity_m_s``, ``load_pressure_pa``, ``spool`` (-1..1);
- parameters: every HydraulicParams key under its TOML name (``cylinder.moving_mass_kg``),
  and ``solver.tick_s`` (the model's fixed step), ``solver.substeps``,
  ``initial_position_m``, ``sensor_seed``.

`do_step` advances whole model ticks: a communication step that is not a multiple of
``solver.tick_s`` is refused (fmi2Error) rather than silently resampled.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from hil.plant import kernel as _kernel

# Compile (or load from its cache) the model's numba kernel when this module is imported:
# hil.plant.fmi.plant imports it in the host interpreter before the FMU's library instantiates the
# slave, and native initialisation from inside that library's call corrupts the heap when the
# instance is freed (docs/fmi.md).
_kernel.warm()

PARAMS_RESOURCE = "hydraulic_params.toml"
SOLVER_RESOURCE = "solver.json"  # start values of solver.tick_s, solver.substeps, x0


class HydraulicCylinder(Fmi2Slave):
    author = "hydraulic-hil"
    description = ("Servo-valve and single-rod cylinder (Checchin, Ruderman, Oboe, ICM 2023): "
                   "spool lag, overlap dead-zone, orifice flow, pressure build-up, Stribeck "
                   "friction, end stops; semi-implicit fixed step")

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        from hil.plant.params import _LAYOUT, HydraulicParams

        here = Path(self.resources or ".")
        resource = here / PARAMS_RESOURCE
        params = HydraulicParams.load(resource if resource.is_file() else None)
        solver = json.loads((here / SOLVER_RESOURCE).read_text()) \
            if (here / SOLVER_RESOURCE).is_file() else {}
        self._layout = _LAYOUT
        self._p: dict[str, float] = {f"{s}.{k}": float(getattr(params, name))
                                     for name, (s, k) in _LAYOUT.items()}
        self.tick_s = float(solver.get("tick_s", 5e-4))
        self.substeps = int(solver.get("substeps", 10))
        self.initial_position_m = float(solver.get("initial_position_m", 0.05))
        self.sensor_seed = 0
        self.u = 0.0
        self.position_m = self.initial_position_m
        self.velocity_m_s = 0.0
        self.load_pressure_pa = 0.0
        self.spool = 0.0
        self._cylinder: Any = None
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=self.tick_s)

        par, fixed = Fmi2Causality.parameter, Fmi2Variability.fixed
        self.register_variable(Real("u", causality=Fmi2Causality.input,
                                    variability=Fmi2Variability.continuous,
                                    description="valve command, normalised to [-1, 1]"))
        for name, what in (("position_m", "measured piston position from the retracted end "
                                          "stop (m)"),
                           ("velocity_m_s", "piston velocity (m/s)"),
                           ("load_pressure_pa", "load pressure P_L (Pa)"),
                           ("spool", "spool position, normalised to [-1, 1]")):
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.continuous,
                                        description=what))
        docs = {f"{s}.{k}": f"HydraulicParams {n} (hil/data/hydraulic_default.toml)"
                for n, (s, k) in _LAYOUT.items()}
        for key in self._p:
            self.register_variable(Real(key, causality=par, variability=fixed,
                                        description=docs[key],
                                        getter=lambda k=key: self._p[k],
                                        setter=lambda v, k=key: self._p.__setitem__(k, v)),
                                   nested=False)
        self.register_variable(Real("solver.tick_s", causality=par, variability=fixed,
                                    description="the model's fixed step (s); communication "
                                                "steps must be multiples of it",
                                    getter=lambda: self.tick_s,
                                    setter=lambda v: setattr(self, "tick_s", v)), nested=False)
        self.register_variable(Integer("solver.substeps", causality=par, variability=fixed,
                                       description="integration steps per model step",
                                       getter=lambda: self.substeps,
                                       setter=lambda v: setattr(self, "substeps", v)),
                               nested=False)
        self.register_variable(Real("initial_position_m", causality=par, variability=fixed,
                                    description="start position (m); at rest, P_L = 0"))
        self.register_variable(Integer("sensor_seed", causality=par, variability=fixed,
                                       description="seed of the sensor noise"))

    def exit_initialization_mode(self) -> None:
        from hil.plant.model import Cylinder
        from hil.plant.params import HydraulicParams

        data: dict[str, dict[str, float]] = {}
        for key, value in self._p.items():
            section, _, k = key.partition(".")
            data.setdefault(section, {})[k] = value
        params = HydraulicParams.from_toml_dict(data, "FMU parameters")
        self._cylinder = Cylinder(params, tick_s=self.tick_s, substeps=int(self.substeps),
                                  initial_position=self.initial_position_m,
                                  seed=int(self.sensor_seed))
        self._publish()

    def _publish(self) -> None:
        c = self._cylinder
        s = c.state
        self.position_m = float(c.measure())
        self.velocity_m_s, self.load_pressure_pa, self.spool = \
            float(s.velocity), float(s.load_pressure), float(s.spool)

    def do_step(self, current_time: float, step_size: float) -> bool:
        n = round(step_size / self.tick_s)
        if n < 1 or abs(n * self.tick_s - step_size) > 1e-9 * self.tick_s:
            self.log(f"communication step {step_size!r} s is not a multiple of solver.tick_s "
                     f"{self.tick_s!r} s", status=Fmi2Status.error)
            return False
        step, u = self._cylinder.step, self.u
        for _ in range(n):
            step(u)
        self._publish()
        return True

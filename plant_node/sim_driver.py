"""The default plant driver: the simulated servo-valve cylinder (hil.plant)."""

from __future__ import annotations

from hil.plant.model import Cylinder
from hil.plant.params import HydraulicParams
from hil.session.config import SessionConfig
from plant_node.driver import PlantDriver, Reading


class SimulatedCylinder(PlantDriver):
    """`read` samples the model; `write` holds the command and advances it one tick."""

    name = "sim"

    def __init__(self, session: SessionConfig) -> None:
        super().__init__(session)
        params = HydraulicParams.load(session.path("plant.params"))
        self.cylinder = Cylinder(params, tick_s=session["plant.tick_s"],
                                 substeps=session["plant.substeps"],
                                 integrator=session["plant.integrator"],
                                 initial_position=session["plant.initial_position_m"],
                                 seed=session["session.seed"])

    def read(self, time_ns: int, period_ns: int) -> Reading:
        c = self.cylinder
        s = c.state
        return Reading(c.measure(), c.status(), s.velocity, s.load_pressure, s.spool)

    def write(self, time_ns: int, period_ns: int, u: float) -> None:
        self.cylinder.step(u)

    def safe_state(self) -> None:
        # A simulated valve just closes; there is no tick to advance here.
        pass

"""An example plant driver: what a user's own package adds to drive another target.

Here the "target" is a plain integrator x' = gain·u with an end-stop clamp, so the example
runs anywhere; a real driver talks to its I/O (a fieldbus, a DAQ card, a Speedgoat over UDP)
in the same two methods. Run it without installing anything:

    PYTHONPATH=examples hil plant --driver integrator_driver:IntegratorDriver

or register it from your package's pyproject.toml and run `hil plant --driver integrator`:

    [project.entry-points."hil.plant_drivers"]
    integrator = "integrator_driver:IntegratorDriver"
"""

from __future__ import annotations

from hil.session.config import SessionConfig
from plant_node.driver import PlantDriver, Reading


class IntegratorDriver(PlantDriver):
    name = "integrator"

    def __init__(self, session: SessionConfig) -> None:
        super().__init__(session)
        self.gain = 0.25            # m/s at u = 1, like the cylinder's top speed
        self.x = session["plant.initial_position_m"]
        self.u = 0.0

    def read(self, time_ns: int, period_ns: int) -> Reading:
        # A real target reads its sensor here. Channels it cannot measure stay None.
        return Reading(position_m=self.x)

    def write(self, time_ns: int, period_ns: int, u: float) -> None:
        # A real target writes the valve command here; the node has already checked it.
        self.u = u
        self.x = min(max(self.x + self.gain * u * period_ns * 1e-9, 0.0), 0.2)

    def safe_state(self) -> None:
        self.u = 0.0

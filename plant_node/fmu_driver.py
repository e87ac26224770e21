"""The `fmu` plant driver: a co-simulation FMU as the plant (`hil.plant.fmi.plant.FmuPlant`).

    hil plant --driver fmu --fmu model.fmu --fmu-map map.toml

`read` gives the FMU's mapped outputs; `write` sets the valve input and steps the FMU one
tick. A failed doStep is the FmuPlant's to handle (valve closed, counted, logged, outputs
held); the driver reports it as STATUS_DRIVER_FAULT so the controller and the recording see
it, and the node keeps its schedule.
"""

from __future__ import annotations

import logging
from typing import Any

from hil.core.errors import ConfigError
from hil.plant.fmi.plant import FmuPlant
from hil.protocol.status import STATUS_DRIVER_FAULT
from hil.session.config import SessionConfig
from plant_node.driver import PlantDriver, Reading

log = logging.getLogger(__name__)


class FmuDriver(PlantDriver):
    name = "fmu"

    def __init__(self, session: SessionConfig) -> None:
        super().__init__(session)
        fmu, fmu_map = session.path("plant.fmu"), session.path("plant.fmu_map")
        if fmu is None or fmu_map is None:
            raise ConfigError("the fmu driver needs --fmu FILE.fmu and --fmu-map MAP.toml "
                              "(plant.fmu, plant.fmu_map; docs/fmi.md)")
        self.plant = FmuPlant(fmu, fmu_map, tick_s=session["plant.tick_s"])
        log.info("fmu driver: %s", self.plant.describe())

    def read(self, time_ns: int, period_ns: int) -> Reading:
        p = self.plant
        v = p.values()
        return Reading(v["position"], STATUS_DRIVER_FAULT if p.fault else 0,
                       v.get("velocity"), v.get("load_pressure"), v.get("spool"))

    def write(self, time_ns: int, period_ns: int, u: float) -> None:
        self.plant.step(u)

    def safe_state(self) -> None:
        self.plant.safe_state()

    def counters(self) -> dict[str, Any]:
        return self.plant.counters()

    def describe(self) -> dict[str, Any]:
        return self.plant.describe()

    def close(self) -> None:
        self.plant.close()

"""The plant driver interface: what stands behind the plant node's I/O.

Modelled on ros2_control's hardware_interface: once per tick the node calls `read(time,
period)` for the measured state and `write(time, period, u)` with the valve command to apply
until the next tick. The simulated cylinder (`sim`) is the default; a real target is another
driver, loaded by name from the entry-point group ``hil.plant_drivers`` or as
``package.module:Class``, so a user's package adds one without touching this repository::

    [project.entry-points."hil.plant_drivers"]
    my-rig = "my_package.rig:RigDriver"

`hil plant --driver my-rig` then runs it. docs/drivers.md has a complete example.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from hil.core import plugins
from hil.session.config import SessionConfig

ENTRY_POINT_GROUP = "hil.plant_drivers"
BUILTIN = {"sim": "plant_node.sim_driver:SimulatedCylinder",
           "fmu": "plant_node.fmu_driver:FmuDriver"}  # docs/fmi.md


@dataclass
class Reading:
    """One tick's measurement. Channels a target cannot measure stay None."""

    position_m: float
    status: int = 0                     # hil.protocol.wire STATUS_* bits the driver knows of
    velocity_m_s: float | None = None
    load_pressure_pa: float | None = None
    spool: float | None = None


class PlantDriver(ABC):
    """Base class of plant drivers. Construct with the session configuration."""

    name: ClassVar[str] = "abstract"

    def __init__(self, session: SessionConfig) -> None:
        self.session = session

    @abstractmethod
    def read(self, time_ns: int, period_ns: int) -> Reading:
        """The state at the start of this tick."""

    @abstractmethod
    def write(self, time_ns: int, period_ns: int, u: float) -> None:
        """Apply valve command `u` (already checked: finite, |u| <= 1) until the next tick."""

    def safe_state(self) -> None:
        """Put the actuator in its safe state (valve closed). Called on stop and on faults."""
        self.write(0, 0, 0.0)

    def close(self) -> None:  # noqa: B027 - optional hook: most drivers have nothing to release
        """Release the hardware."""

    def counters(self) -> dict[str, Any]:
        """The driver's own counts for the node's final statistics (e.g. failed FMU steps)."""
        return {}

    def describe(self) -> dict[str, Any]:
        """What stands behind the driver, for the recording's metadata."""
        return {"driver": self.name}


def load_driver(name: str) -> type[PlantDriver]:
    """A driver class by built-in name, entry-point name, or ``module:Class``."""
    cls: type[PlantDriver] = plugins.load_named(name, ENTRY_POINT_GROUP, BUILTIN,
                                                kind="plant driver", base=PlantDriver,
                                                paths=True)
    return cls

"""`HydraulicParams`: the physical parameter set, loaded and validated from TOML."""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError

# TOML section.key -> dataclass field; one table so loading, dumping and error messages agree.
_LAYOUT: dict[str, tuple[str, str]] = {
    "supply_pressure": ("supply", "pressure_pa"),
    "piston_diameter": ("cylinder", "piston_diameter_m"),
    "rod_diameter": ("cylinder", "rod_diameter_m"),
    "stroke": ("cylinder", "stroke_m"),
    "bulk_modulus": ("cylinder", "bulk_modulus_pa"),
    "total_volume": ("cylinder", "total_volume_m3"),
    "mass": ("cylinder", "moving_mass_kg"),
    "sigma_lin": ("cylinder", "sigma_lin_ns_per_m"),
    "flow_coefficient": ("valve", "flow_coefficient"),
    "valve_time_constant": ("valve", "time_constant_s"),
    "overlap": ("valve", "overlap"),
    "coulomb_force": ("friction", "coulomb_n"),
    "static_force": ("friction", "static_n"),
    "stribeck_velocity": ("friction", "stribeck_velocity_m_s"),
    "stribeck_exponent": ("friction", "stribeck_exponent"),
    "viscous_friction": ("friction", "viscous_ns_per_m"),
    "sensor_resolution": ("sensor", "resolution_m"),
    "sensor_noise_std": ("sensor", "noise_std_m"),
}

DEFAULT_FILE = "hydraulic_default.toml"


@dataclass(frozen=True)
class HydraulicParams:
    """Parameters of the servo-valve and cylinder (SI units)."""

    supply_pressure: float
    piston_diameter: float
    rod_diameter: float
    stroke: float
    bulk_modulus: float
    total_volume: float
    mass: float
    sigma_lin: float
    flow_coefficient: float
    valve_time_constant: float
    overlap: float
    coulomb_force: float
    static_force: float
    stribeck_velocity: float
    stribeck_exponent: float
    viscous_friction: float
    sensor_resolution: float
    sensor_noise_std: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ConfigError(f"{_key(f.name)} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"{_key(f.name)} must be finite, got {value!r}")
        positive = [f.name for f in fields(self) if f.name not in {"sensor_resolution",
                                                                    "sensor_noise_std"}]
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"{_key(name)} must be > 0, got {getattr(self, name)!r}")
        for name in ("sensor_resolution", "sensor_noise_std"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{_key(name)} must be >= 0, got {getattr(self, name)!r}")
        if self.rod_diameter >= self.piston_diameter:
            raise ConfigError(
                f"{_key('rod_diameter')} ({self.rod_diameter}) must be smaller than "
                f"{_key('piston_diameter')} ({self.piston_diameter})"
            )
        if not self.overlap < 1:
            raise ConfigError(f"{_key('overlap')} must be in (0, 1), got {self.overlap!r}")
        if self.static_force < self.coulomb_force:
            raise ConfigError(
                f"{_key('static_force')} ({self.static_force}) must be >= "
                f"{_key('coulomb_force')} ({self.coulomb_force})"
            )

    # Derived quantities: computed, never stored, so they cannot disagree with the inputs.
    @property
    def piston_area(self) -> float:
        return math.pi / 4 * self.piston_diameter**2

    @property
    def annulus_area(self) -> float:
        return self.piston_area - math.pi / 4 * self.rod_diameter**2

    @property
    def mean_area(self) -> float:
        """Ā: mean of the two working areas."""
        return 0.5 * (self.piston_area + self.annulus_area)

    @property
    def hydraulic_stiffness(self) -> float:
        """4E/V_t, the pressure build-up gain (Pa per m^3)."""
        return 4 * self.bulk_modulus / self.total_volume

    def to_toml_dict(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for name, value in asdict(self).items():
            section, key = _LAYOUT[name]
            out.setdefault(section, {})[key] = value
        return out

    @classmethod
    def from_toml_dict(cls, data: dict[str, Any], source: str = "<dict>") -> HydraulicParams:
        values: dict[str, Any] = {}
        missing = []
        for name, (section, key) in _LAYOUT.items():
            try:
                values[name] = data[section][key]
            except (KeyError, TypeError):
                missing.append(f"{section}.{key}")
        if missing:
            raise ConfigError(f"{source}: missing parameter(s) {', '.join(missing)}")
        known = {f"{s}.{k}" for s, k in _LAYOUT.values()}
        extra = sorted(
            f"{s}.{k}" for s, table in data.items() if isinstance(table, dict) for k in table
            if f"{s}.{k}" not in known
        )
        if extra:
            raise ConfigError(f"{source}: unknown parameter(s) {', '.join(extra)}")
        try:
            return cls(**values)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path | None = None) -> HydraulicParams:
        """Load from a TOML file; `None` loads the shipped default set."""
        if path is None:
            text = resources.files("hil.data").joinpath(DEFAULT_FILE).read_text()
            source = f"hil/data/{DEFAULT_FILE}"
        else:
            try:
                text = Path(path).read_text()
            except OSError as exc:
                raise ConfigError(f"cannot read parameter file {path}: {exc}") from None
            source = str(path)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{source}: not valid TOML: {exc}") from None
        return cls.from_toml_dict(data, source)

    @classmethod
    def default(cls) -> HydraulicParams:
        return cls.load(None)


def _key(name: str) -> str:
    section, key = _LAYOUT[name]
    return f"{section}.{key}"

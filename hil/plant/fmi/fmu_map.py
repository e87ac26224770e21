"""The FMU map: which FMU variable is the valve command and which give the measurements.

    valve = { name = "u", scale = 1.0, offset = 0.0 }   # required input: fmu = scale*u + offset
    position = "position_m"        # required output (a bare name: scale 1, offset 0)
    velocity = { name = "v", scale = 1e-3 }   # optional outputs: value = scale * fmu + offset
    load_pressure = "load_pressure_pa"
    spool = "spool"

    [parameters]                   # optional: FMU parameters set before initialisation
    "cylinder.moving_mass_kg" = 2.0

    [step]
    size_s = 0.0005                # optional: overrides the step size the FMU declares

(The signals come before the tables: in TOML a key after `[parameters]` belongs to it.)
Every key is checked: an unknown one, a wrong type or a missing signal is a ConfigError that
names the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError

OUTPUTS: tuple[str, ...] = ("position", "velocity", "load_pressure", "spool")
SIGNALS: tuple[str, ...] = ("valve", *OUTPUTS)
_SIGNAL_KEYS = {"name", "scale", "offset"}


@dataclass(frozen=True)
class Signal:
    """One mapped FMU variable with its linear conversion."""

    name: str
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class FmuMap:
    valve: Signal
    position: Signal
    velocity: Signal | None = None
    load_pressure: Signal | None = None
    spool: Signal | None = None
    parameters: dict[str, float | int | bool] = field(default_factory=dict)
    step_s: float | None = None  # None: the FMU's own step size (or the tick)
    source: str = "<map>"

    def outputs(self) -> dict[str, Signal]:
        """The mapped outputs by signal name, position first."""
        return {k: s for k in OUTPUTS if (s := getattr(self, k)) is not None}

    @classmethod
    def load(cls, path: str | Path) -> FmuMap:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read FMU map {path}: {exc}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        return cls.from_dict(data, str(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<map>") -> FmuMap:
        unknown = sorted(set(data) - set(SIGNALS) - {"parameters", "step"})
        if unknown:
            raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)}; a map has "
                              f"{', '.join(SIGNALS)}, [parameters] and [step]")
        for required in ("valve", "position"):
            if required not in data:
                raise ConfigError(f"{source}: missing {required!r}: the FMU variable "
                                  + ("that takes the valve command" if required == "valve"
                                     else "that gives the position (m)"))
        signals = {k: _signal(data[k], k, source) for k in SIGNALS if k in data}
        params = data.get("parameters", {})
        if not isinstance(params, dict):
            raise ConfigError(f"{source}: [parameters] must be a table of name = value")
        for name, value in params.items():
            if not isinstance(value, int | float | bool) or (
                    isinstance(value, float) and not math.isfinite(value)):
                raise ConfigError(f"{source}: parameters.{name} must be a finite number or a "
                                  f"boolean, got {value!r}")
        step = data.get("step", {})
        if not isinstance(step, dict) or set(step) - {"size_s"}:
            raise ConfigError(f"{source}: [step] takes only size_s (seconds), got {step!r}")
        size = step.get("size_s")
        if size is not None and (isinstance(size, bool) or not isinstance(size, int | float)
                                 or not (size > 0 and math.isfinite(size))):
            raise ConfigError(f"{source}: step.size_s must be a positive number of seconds, "
                              f"got {size!r}")
        return cls(**signals, parameters=dict(params),
                   step_s=None if size is None else float(size), source=source)


def _signal(value: Any, key: str, source: str) -> Signal:
    if isinstance(value, str):
        value = {"name": value}
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: {key} must be a variable name or a table "
                          f"{{ name, scale, offset }}, got {value!r}")
    extra = sorted(set(value) - _SIGNAL_KEYS)
    if extra:
        raise ConfigError(f"{source}: {key}: unknown key(s) {', '.join(extra)} "
                          f"(name, scale, offset)")
    name = value.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{source}: {key}.name must be the FMU variable's name")
    out = {}
    for k in ("scale", "offset"):
        v = value.get(k, 1.0 if k == "scale" else 0.0)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{source}: {key}.{k} must be a finite number, got {v!r}")
        out[k] = float(v)
    if out["scale"] == 0:
        raise ConfigError(f"{source}: {key}.scale must not be 0")
    return Signal(name, out["scale"], out["offset"])

"""Reading the design's part of a session TOML.

    [plant]
    params = "my_rig.toml"          # a HydraulicParams file, relative to this file; or
    num = [8.255e5]                 # a transfer function, highest power first
    den = [1, 948, 2.219e6, 0]
    delay = 0.03                    # s (default: the mean of the RTT model)

    [design]                        # every key optional; defaults reproduce the paper
    ms = 1.1
    pi = false
    kd_max = 0.5
    rtt_samples = "rtt.csv"         # relative to this file
    rtt_quantum = 0.01
    tau_max_quantile = 0.999
    uncertainty_delay = "excess"    # or "total"
    gain_range = [0.2, 1.5]
    omega0 = 43.3
    filter_n = 5                    # N of the measurement filter Fn
    derivative_n = 10               # filter the derivative, T_f = kd/(N kp); or
    derivative_tf = 0.02            # with a fixed T_f (s); neither: ideal unless rel. degree 1
    b = 0.0
    overlap = 0.36

Other sections (and other keys of [plant], which the plant node reads) are ignored; an unknown
key in [design] is an error.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError
from hil.design.rtt import load_rtt_samples
from hil.plant.params import HydraulicParams

_DESIGN_KEYS: dict[str, tuple[type, ...]] = {
    "ms": (int, float), "pi": (bool,), "kd_max": (int, float), "rtt_samples": (str,),
    "rtt_quantum": (int, float), "tau_max_quantile": (int, float),
    "uncertainty_delay": (str,), "gain_range": (list,), "omega0": (int, float),
    "filter_n": (int,), "b": (int, float), "overlap": (int, float),
    "derivative_n": (int, float), "derivative_tf": (int, float),
}


def load_design_config(path: str | Path) -> dict[str, Any]:
    """Keyword arguments of `run_design` from a session TOML (paths resolved, files read)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    base = path.parent
    out: dict[str, Any] = {}
    plant = data.get("plant", {})
    if not isinstance(plant, dict):
        raise ConfigError(f"{path}: [plant] must be a table")
    if "params" in plant:
        if not isinstance(plant["params"], str):
            raise ConfigError(f"{path}: plant.params must be a file name, got {plant['params']!r}")
        out["params"] = HydraulicParams.load(base / plant["params"])
    for key in ("num", "den"):
        if key in plant:
            value = plant[key]
            if not (isinstance(value, list) and value
                    and all(_is_number(v) for v in value)):
                raise ConfigError(f"{path}: plant.{key} must be a list of numbers, got {value!r}")
            out[key] = [float(v) for v in value]
    if "delay" in plant:
        if not _is_number(plant["delay"]):
            raise ConfigError(f"{path}: plant.delay must be a number, got {plant['delay']!r}")
        out["delay"] = float(plant["delay"])
    design = data.get("design", {})
    if not isinstance(design, dict):
        raise ConfigError(f"{path}: [design] must be a table")
    for key, value in design.items():
        if key not in _DESIGN_KEYS:
            raise ConfigError(f"{path}: unknown key design.{key} (known: "
                              f"{', '.join(sorted(_DESIGN_KEYS))})")
        types = _DESIGN_KEYS[key]
        if not isinstance(value, types) or (bool not in types and isinstance(value, bool)):
            raise ConfigError(f"{path}: design.{key} has the wrong type: {value!r}")
        if key == "pi":
            out["pi_only"] = value
        elif key == "rtt_samples":
            samples = load_rtt_samples(base / value)
            out["rtt_samples"] = samples.values
            if samples.quantum is not None and "rtt_quantum" not in design:
                out["rtt_quantum"] = samples.quantum
        elif key == "gain_range":
            if len(value) != 2 or not all(_is_number(v) for v in value):
                raise ConfigError(f"{path}: design.gain_range must be [lo, hi], got {value!r}")
            out["gain_range"] = (float(value[0]), float(value[1]))
        else:
            out[key] = value
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)

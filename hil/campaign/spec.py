"""A campaign's specification (`hil campaign SPEC.toml`), read and checked before anything runs.

```toml
[campaign]
name = "paper-robustness"
runs = 20                 # seeded delay realisations per cell
seed = 1
duration_s = 10.0
sample = "grid"           # every combination of the axes' values; or "random" with `cells`
# optional: profile, tick_s, substeps, order ("fifo" | "independent"), split ("rtt" | 0..1),
#           delay (the default delay model), plant ("nonlinear" | "linear"), chunk_runs

[axes]
"plant.flow_coefficient" = {from = 0.2863, to = 1.7137, n = 9, scale = true}
delay = {template = "const:{}", from = 0.0, to = 0.3, n = 16}
"controller.ms" = [1.1, 1.4]
"controller.setpoint_filter" = [true, false]
```

Axes (each a list of values, a range `{from, to, n[, log]}`, or for `sample = "random"` a
distribution `{uniform = [lo, hi]}`, `{loguniform = [lo, hi]}`, `{normal = [mean, std]}`):

- ``plant.<parameter>``: a field of the plant parameters (`hil/data/hydraulic_default.toml`);
  ``scale = true`` makes the values factors of the default value;
- ``linear.k``, ``linear.omega_n``, ``linear.xi``: factors of the linearised plant's gain,
  natural frequency and damping (the deviations `hil design` reports); they need
  ``plant = "linear"``;
- ``delay``: round-trip delay specs (docs/delay-models.md, `trace:` files included); or a
  ``template`` with ``{}`` for a number and a range or list; or ``spec`` with a ``factor``
  range or list (``factor=F`` appended to the spec);
- ``controller.ms``: maximum sensitivities: each value is designed (`hil design`'s method);
- ``controller.kp``, ``.ki``, ``.kd``: explicit gains; ``controller.b``, ``.tau_sp``: the
  set-point weight and filter; ``controller.setpoint_filter``, ``.antiwindup``: on or off;
- ``profile``: reference profile specs.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.errors import ConfigError
from hil.core.spec import fmt_number

CAMPAIGN_KEYS = {
    "name": str, "runs": int, "seed": int, "duration_s": float, "sample": str, "cells": int,
    "profile": str, "tick_s": float, "substeps": int, "order": str, "split": (str, float),
    "delay": str, "plant": str, "chunk_runs": int,
}
SAMPLES = ("grid", "random")
ORDERS = ("fifo", "independent")
PLANTS = ("nonlinear", "linear")
LINEAR_AXES = ("k", "omega_n", "xi")
CONTROLLER_AXES = {"ms": float, "kp": float, "ki": float, "kd": float, "b": float,
                   "tau_sp": float, "setpoint_filter": bool, "antiwindup": bool}
DISTRIBUTIONS = ("uniform", "loguniform", "normal")


@dataclass(frozen=True)
class Axis:
    """One axis: its name, kind and values (grid) or distribution (random)."""

    name: str
    kind: str                         # "plant", "linear", "delay", "controller", "profile"
    key: str                          # the parameter within its kind ("" for delay, profile)
    values: tuple[Any, ...] = ()      # the grid's values
    distribution: tuple[str, float, float] | None = None  # random: (name, a, b)
    scale: bool = False               # plant: values are factors of the default
    numeric: tuple[float, ...] = ()   # the number behind each value (delay templates, factors)

    def label(self, value: Any) -> Any:
        """What a results file's column holds for a value of this axis."""
        return value


@dataclass(frozen=True)
class CampaignSpec:
    runs: int
    duration_s: float
    axes: tuple[Axis, ...]
    name: str = "campaign"
    seed: int = 0
    sample: str = "grid"
    cells: int = 0                 # random sampling: how many cells
    profile: str | None = None
    tick_s: float = 5e-4
    substeps: int = 10
    order: str = "fifo"
    split: str | float = "rtt"
    delay: str | None = None
    plant: str = "nonlinear"
    chunk_runs: int = 64
    source: str = field(default="<dict>", compare=False)

    def to_dict(self) -> dict[str, Any]:
        """The canonical form: what the cache and the results file are keyed by."""
        out = {f.name: getattr(self, f.name) for f in fields(self)
               if f.name not in ("axes", "source")}
        out["axes"] = [{"name": a.name, "kind": a.kind, "key": a.key, "values": list(a.values),
                        "distribution": list(a.distribution) if a.distribution else None,
                        "scale": a.scale, "numeric": list(a.numeric)} for a in self.axes]
        return out

    @property
    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


def _err(where: str, message: str) -> ConfigError:
    return ConfigError(f"{where}: {message}")


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _err(where, f"must be a finite number, got {value!r}")
    return float(value)


def _range(where: str, table: dict[str, Any]) -> tuple[float, ...]:
    allowed = {"from", "to", "n", "log", "scale", "template", "spec", "factor"}
    unknown = set(table) - allowed
    if unknown:
        raise _err(where, f"unknown key(s) {sorted(unknown)} (allowed: from, to, n, log)")
    missing = [k for k in ("from", "to", "n") if k not in table]
    if missing:
        raise _err(where, f"a range needs from, to and n; missing {missing}")
    lo, hi = _number(f"{where}.from", table["from"]), _number(f"{where}.to", table["to"])
    n = table["n"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _err(f"{where}.n", f"must be an integer >= 1, got {n!r}")
    if table.get("log"):
        if lo <= 0 or hi <= 0:
            raise _err(where, "a log range needs from and to > 0")
        return tuple(float(x) for x in np.geomspace(lo, hi, n))
    return tuple(float(x) for x in np.linspace(lo, hi, n))


def _values(where: str, raw: Any, kind: type, sample: str) -> tuple[tuple[Any, ...],
                                                                     tuple[str, float, float] |
                                                                     None]:
    """(grid values, distribution) of an axis given as a list, a range or a distribution."""
    if isinstance(raw, list):
        if not raw:
            raise _err(where, "an empty list of values")
        out = []
        for i, v in enumerate(raw):
            if kind is bool:
                if not isinstance(v, bool):
                    raise _err(f"{where}[{i}]", f"must be true or false, got {v!r}")
                out.append(v)
            elif kind is float:
                out.append(_number(f"{where}[{i}]", v))
            else:
                if not isinstance(v, str):
                    raise _err(f"{where}[{i}]", f"must be a string, got {v!r}")
                out.append(v)
        return tuple(out), None
    if isinstance(raw, dict) and "values" in raw:
        extra = set(raw) - {"values"}
        if extra:
            raise _err(where, f"values takes no {sorted(extra)}")
        return _values(where, raw["values"], kind, sample)
    if isinstance(raw, dict):
        dists = [d for d in DISTRIBUTIONS if d in raw]
        if dists:
            if sample != "random":
                raise _err(where, f"a distribution ({dists[0]}) needs sample = \"random\"; a "
                                  f"grid takes a list or {{from, to, n}}")
            if kind is not float:
                raise _err(where, "only numeric axes take a distribution")
            a, b = raw[dists[0]] if isinstance(raw[dists[0]], list) and \
                len(raw[dists[0]]) == 2 else (None, None)
            if a is None:
                raise _err(f"{where}.{dists[0]}", "must be a list of two numbers")
            a, b = _number(where, a), _number(where, b)
            if dists[0] == "loguniform" and (a <= 0 or b <= 0):
                raise _err(where, "loguniform needs bounds > 0")
            if dists[0] != "normal" and not a < b:
                raise _err(where, f"needs lower < upper, got [{a}, {b}]")
            return (), (dists[0], a, b)
        if kind is not float:
            raise _err(where, "only numeric axes take a range; give a list")
        return _range(where, raw), None
    if kind is bool and isinstance(raw, bool) or kind is float and isinstance(raw, int | float) \
            or kind is str and isinstance(raw, str):
        return _values(where, [raw], kind, sample)
    raise _err(where, f"must be a list of values, a range {{from, to, n}} or a distribution, "
                      f"got {raw!r}")


def _axis(name: str, raw: Any, sample: str, plant: str) -> Axis:
    from hil.plant.params import HydraulicParams

    where = f"axes.{name}"
    kind, _, key = name.partition(".")
    if name == "delay":
        if isinstance(raw, dict) and "template" in raw:
            template = raw["template"]
            if not isinstance(template, str) or "{}" not in template:
                raise _err(f"{where}.template", f"must be a spec with {{}} for the number, "
                                                f"got {template!r}")
            rest = {k: v for k, v in raw.items() if k != "template"}
            nums = _range(where, rest) if "from" in rest else \
                _values(where, rest.get("values"), float, "grid")[0]
            specs = tuple(template.format(fmt_number(x)) for x in nums)
            _check_delays(where, specs)
            return Axis(name, "delay", "", specs, numeric=nums)
        if isinstance(raw, dict) and "spec" in raw:
            base = raw["spec"]
            factor = raw.get("factor")
            if not isinstance(base, str) or factor is None:
                raise _err(where, "a factor sweep needs spec = \"...\" and factor = a range "
                                  "or a list")
            nums = _range(f"{where}.factor", factor) if isinstance(factor, dict) else \
                _values(f"{where}.factor", factor, float, "grid")[0]
            specs = tuple(f"{base},factor={fmt_number(x)}" for x in nums)
            _check_delays(where, specs)
            return Axis(name, "delay", "", specs, numeric=nums)
        values, dist = _values(where, raw, str, "grid")
        _check_delays(where, values)
        return Axis(name, "delay", "", values)
    if name == "profile":
        from hil.law.profiles import parse_profile

        values, _ = _values(where, raw, str, "grid")
        for v in values:
            try:
                parse_profile(v)
            except ConfigError as exc:
                raise _err(where, str(exc)) from None
        return Axis(name, "profile", "", values)
    if kind == "plant":
        known = [f.name for f in fields(HydraulicParams)]
        if key not in known:
            raise _err(where, f"unknown plant parameter {key!r}; known: {', '.join(known)}")
        scale = bool(raw.pop("scale", False)) if isinstance(raw, dict) else False
        values, dist = _values(where, raw, float, sample)
        return Axis(name, "plant", key, values, dist, scale=scale)
    if kind == "linear":
        if key not in LINEAR_AXES:
            raise _err(where, f"unknown linear deviation {key!r}; known: "
                              f"{', '.join(LINEAR_AXES)}")
        if plant != "linear":
            raise _err(where, "linear.* axes need campaign.plant = \"linear\"")
        values, dist = _values(where, raw, float, sample)
        return Axis(name, "linear", key, values, dist, scale=True)
    if kind == "controller":
        if key not in CONTROLLER_AXES:
            raise _err(where, f"unknown controller setting {key!r}; known: "
                              f"{', '.join(CONTROLLER_AXES)}")
        values, dist = _values(where, raw, CONTROLLER_AXES[key], sample)
        return Axis(name, "controller", key, values, dist)
    raise _err(where, "unknown axis; an axis is plant.<parameter>, linear.k|omega_n|xi, delay, "
                      "controller.<setting> or profile")


def _check_delays(where: str, specs: tuple[Any, ...]) -> None:
    from hil.channel import parse_delay

    for s in specs:
        try:
            parse_delay(s)
        except ConfigError as exc:
            raise _err(where, f"{s!r}: {exc}") from None


def parse_spec(source: str | Path | dict[str, Any]) -> CampaignSpec:
    """Read and check a campaign: every error names the key and what it allows."""
    if isinstance(source, dict):
        data, where = source, "<dict>"
    else:
        path = Path(source)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read campaign {path}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        where = str(path)
    unknown = set(data) - {"campaign", "axes"}
    if unknown:
        raise ConfigError(f"{where}: unknown table(s) {sorted(unknown)} (allowed: campaign, "
                          f"axes)")
    head = data.get("campaign")
    if not isinstance(head, dict):
        raise ConfigError(f"{where}: needs a [campaign] table")
    values: dict[str, Any] = {}
    for key, value in head.items():
        if key not in CAMPAIGN_KEYS:
            raise ConfigError(f"{where}: campaign.{key} is unknown; allowed: "
                              f"{', '.join(CAMPAIGN_KEYS)}")
        want = CAMPAIGN_KEYS[key]
        if want is float:
            value = _number(f"campaign.{key}", value)
        elif want is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{where}: campaign.{key} must be an integer, got {value!r}")
        elif want == (str, float):
            from hil.channel import parse_split

            value = parse_split(value)
        elif want is str and not isinstance(value, str):
            raise ConfigError(f"{where}: campaign.{key} must be a string, got {value!r}")
        values[key] = value
    for key in ("runs", "duration_s"):
        if key not in values:
            raise ConfigError(f"{where}: campaign.{key} is required")
    for key, lo in (("runs", 1), ("chunk_runs", 1), ("substeps", 1)):
        if key in values and values[key] < lo:
            raise ConfigError(f"{where}: campaign.{key} must be >= {lo}, got {values[key]}")
    if not values["duration_s"] > 0:
        raise ConfigError(f"{where}: campaign.duration_s must be > 0")
    for key, allowed in (("sample", SAMPLES), ("order", ORDERS), ("plant", PLANTS)):
        if key in values and values[key] not in allowed:
            raise ConfigError(f"{where}: campaign.{key} must be one of {', '.join(allowed)}, "
                              f"got {values[key]!r}")
    sample = values.get("sample", "grid")
    if sample == "random" and values.get("cells", 0) < 1:
        raise ConfigError(f"{where}: sample = \"random\" needs campaign.cells >= 1")
    if "delay" in values:
        _check_delays("campaign.delay", (values["delay"],))
    if "profile" in values:
        from hil.law.profiles import parse_profile

        try:
            parse_profile(values["profile"])
        except ConfigError as exc:
            raise ConfigError(f"{where}: campaign.profile: {exc}") from None
    raw_axes = data.get("axes", {})
    if not isinstance(raw_axes, dict):
        raise ConfigError(f"{where}: [axes] must be a table")
    plant = values.get("plant", "nonlinear")
    try:
        axes = tuple(_axis(name, dict(raw) if isinstance(raw, dict) else raw, sample, plant)
                     for name, raw in raw_axes.items())
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if sample == "grid" and any(a.distribution for a in axes):
        raise ConfigError(f"{where}: a grid takes values, not distributions")
    gains = {"kp", "ki", "kd"} & {a.key for a in axes if a.kind == "controller"}
    if gains and "ms" in {a.key for a in axes if a.kind == "controller"}:
        raise ConfigError(f"{where}: give controller.ms (designed gains) or explicit "
                          f"controller.{'/'.join(sorted(gains))}, not both")
    return CampaignSpec(axes=axes, sample=sample, source=where, **values)


def spec_dict(spec: CampaignSpec) -> dict[str, Any]:
    """A campaign as plain data for a worker process (`parse_spec_dict` rebuilds it)."""
    return spec.to_dict() | {"source": spec.source}


def parse_spec_dict(data: dict[str, Any]) -> CampaignSpec:
    """The inverse of `spec_dict` (the values were checked when the spec was first read)."""
    data = dict(data)
    axes = tuple(Axis(a["name"], a["kind"], a["key"], tuple(a["values"]),
                      tuple(a["distribution"]) if a["distribution"] else None, a["scale"],
                      tuple(a["numeric"])) for a in data.pop("axes"))
    return CampaignSpec(axes=axes, **data)

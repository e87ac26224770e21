"""Reference position profiles for the controller, from spec strings.

Positions are in metres measured from the retracted end stop (the cylinder's stroke is 0.2 m);
times in seconds from the start of the session. A spec is ``NAME:ARG,ARG,...`` with
``key=value`` arguments (``const`` and ``csv`` take their value or file as a bare first
argument), the same grammar as the delay specs of `hil.channel`.

``square:amplitude=A,offset=O,start=T0,width=W[,period=P]``
    ``O`` until ``T0``; then ``O + A`` for ``W`` seconds and ``O`` for the rest of each period
    ``P`` (no ``period``: a single pulse). `DEFAULT_PROFILE_SPEC` is the paper's pulse:
    0.05 m -> 0.15 m at 0.5 s, back to 0.05 m at 3.5 s, repeating every 6 s.
``step:amplitude=A,offset=O,start=T0``
    ``O`` before ``T0``, ``O + A`` from ``T0`` on.
``trapezoid:amplitude=A,offset=O,start=T0,ramp=R,hold=H[,period=P]``
    From ``T0``: a linear ramp to ``O + A`` over ``R`` s, ``H`` s at the top, a ramp back
    over ``R`` s, then ``O`` until the period ends (``2R + H <= P``); no period: once.
``sine:amplitude=A,offset=O,frequency=F[,start=T0]``
    ``O + A sin(2 pi F (t - T0))`` from ``T0`` on, ``O`` before.
``csv:FILE``
    Two columns ``t_s, position_m`` (an optional header line, ``#`` comments), times
    strictly increasing; linear interpolation between rows, the first value before the first
    row and the last value after the last one.
``const:X``
    Always ``X``.

``offset`` and ``start`` default to 0. A negative amplitude moves towards the retracted stop.
`Profile.check_range` refuses a profile that leaves the stroke.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from hil.core.errors import ConfigError
from hil.core.spec import fmt_number, read_csv_rows, spec_number, split_spec

__all__ = [
    "DEFAULT_PROFILE_SPEC",
    "Profile",
    "ConstProfile",
    "StepProfile",
    "SquareProfile",
    "TrapezoidProfile",
    "SineProfile",
    "CsvProfile",
    "parse_profile",
]

DEFAULT_PROFILE_SPEC = "square:amplitude=0.1,offset=0.05,start=0.5,width=3.0,period=6.0"


class Profile(ABC):
    """A reference position r(t) in metres. Call it with seconds (float or array)."""

    @property
    @abstractmethod
    def spec(self) -> str:
        """Canonical spec; ``parse_profile(p.spec) == p``."""

    @abstractmethod
    def _eval(self, t: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def bounds(self) -> tuple[float, float]:
        """The smallest and largest position the profile ever takes, in metres."""

    def __call__(self, t: ArrayLike) -> Any:
        """Position in metres at time(s) ``t`` in seconds: a float for a scalar ``t``."""
        ta = np.asarray(t, dtype=float)
        out = self._eval(ta)
        return float(out) if out.ndim == 0 else out

    def check_range(self, low: float, high: float) -> Profile:
        """Raise ConfigError unless the profile stays within ``[low, high]`` m; returns self."""
        lo, hi = self.bounds()
        if lo < low or hi > high:
            raise ConfigError(
                f"profile {self.spec!r} spans [{lo:.6g}, {hi:.6g}] m, which leaves the allowed "
                f"range [{low:.6g}, {high:.6g}] m"
            )
        return self

    def __str__(self) -> str:
        return self.spec

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Profile) and type(other) is type(self) and other.spec == self.spec

    def __hash__(self) -> int:
        return hash(self.spec)


@dataclass(frozen=True, eq=False)
class ConstProfile(Profile):
    value: float

    @property
    def spec(self) -> str:
        return f"const:{fmt_number(self.value)}"

    def _eval(self, t: np.ndarray) -> np.ndarray:
        return np.full(t.shape, self.value)

    def bounds(self) -> tuple[float, float]:
        return self.value, self.value


@dataclass(frozen=True, eq=False)
class StepProfile(Profile):
    amplitude: float
    offset: float = 0.0
    start: float = 0.0

    @property
    def spec(self) -> str:
        return (
            f"step:amplitude={fmt_number(self.amplitude)},offset={fmt_number(self.offset)},"
            f"start={fmt_number(self.start)}"
        )

    def _eval(self, t: np.ndarray) -> np.ndarray:
        return np.where(t >= self.start, self.offset + self.amplitude, self.offset)

    def bounds(self) -> tuple[float, float]:
        ends = (self.offset, self.offset + self.amplitude)
        return min(ends), max(ends)


def _phase(t: np.ndarray, start: float, period: float) -> np.ndarray:
    """Time since the start of the current period (negative before ``start``)."""
    since = t - start
    if math.isinf(period):
        return since
    return np.where(since >= 0, np.mod(since, period), since)


@dataclass(frozen=True, eq=False)
class SquareProfile(Profile):
    amplitude: float
    width: float
    offset: float = 0.0
    start: float = 0.0
    period: float = math.inf

    @property
    def spec(self) -> str:
        text = (
            f"square:amplitude={fmt_number(self.amplitude)},offset={fmt_number(self.offset)},"
            f"start={fmt_number(self.start)},width={fmt_number(self.width)}"
        )
        return text if math.isinf(self.period) else text + f",period={fmt_number(self.period)}"

    def _eval(self, t: np.ndarray) -> np.ndarray:
        p = _phase(t, self.start, self.period)
        high = (p >= 0) & (p < self.width)
        return np.where(high, self.offset + self.amplitude, self.offset)

    def bounds(self) -> tuple[float, float]:
        ends = (self.offset, self.offset + self.amplitude)
        return min(ends), max(ends)


@dataclass(frozen=True, eq=False)
class TrapezoidProfile(Profile):
    amplitude: float
    ramp: float
    hold: float
    offset: float = 0.0
    start: float = 0.0
    period: float = math.inf

    @property
    def spec(self) -> str:
        text = (
            f"trapezoid:amplitude={fmt_number(self.amplitude)},offset={fmt_number(self.offset)},"
            f"start={fmt_number(self.start)},ramp={fmt_number(self.ramp)},hold={fmt_number(self.hold)}"
        )
        return text if math.isinf(self.period) else text + f",period={fmt_number(self.period)}"

    def _eval(self, t: np.ndarray) -> np.ndarray:
        p = _phase(t, self.start, self.period)
        r, h = self.ramp, self.hold
        # Fraction of the amplitude: 0 -> 1 on the rise, 1 on the hold, 1 -> 0 on the fall.
        frac = np.clip(np.minimum(p / r, (2 * r + h - p) / r), 0.0, 1.0)
        frac = np.where(p >= 0, frac, 0.0)
        return self.offset + self.amplitude * frac

    def bounds(self) -> tuple[float, float]:
        ends = (self.offset, self.offset + self.amplitude)
        return min(ends), max(ends)


@dataclass(frozen=True, eq=False)
class SineProfile(Profile):
    amplitude: float
    frequency: float
    offset: float = 0.0
    start: float = 0.0

    @property
    def spec(self) -> str:
        return (
            f"sine:amplitude={fmt_number(self.amplitude)},offset={fmt_number(self.offset)},"
            f"frequency={fmt_number(self.frequency)},start={fmt_number(self.start)}"
        )

    def _eval(self, t: np.ndarray) -> np.ndarray:
        since = t - self.start
        wave = self.offset + self.amplitude * np.sin(2 * math.pi * self.frequency * since)
        return np.where(since >= 0, wave, self.offset)

    def bounds(self) -> tuple[float, float]:
        a = abs(self.amplitude)
        return self.offset - a, self.offset + a


@dataclass(frozen=True, eq=False)
class CsvProfile(Profile):
    path: str
    times: np.ndarray = field(repr=False)
    positions: np.ndarray = field(repr=False)

    @property
    def spec(self) -> str:
        return f"csv:{self.path}"

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, CsvProfile)
            and other.path == self.path
            and np.array_equal(other.times, self.times)
            and np.array_equal(other.positions, self.positions)
        )

    def __hash__(self) -> int:
        return hash(self.spec)

    def _eval(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.times, self.positions)

    def bounds(self) -> tuple[float, float]:
        # Linear interpolation never leaves the range of the rows.
        return float(self.positions.min()), float(self.positions.max())


# ---- parsing -------------------------------------------------------------------------------

_PARAMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # name: (required, optional)
    "square": (("amplitude", "width"), ("offset", "start", "period")),
    "step": (("amplitude",), ("offset", "start")),
    "trapezoid": (("amplitude", "ramp", "hold"), ("offset", "start", "period")),
    "sine": (("amplitude", "frequency"), ("offset", "start")),
    "const": (("value",), ()),
}
# Parameters that must be >= 0 (the rest may be negative), and those that must be > 0.
_NONNEGATIVE = {"start", "hold"}
_POSITIVE = {"width", "period", "ramp", "frequency"}
_KNOWN = ", ".join([*_PARAMS, "csv"])


def _number(spec: str, key: str, text: str) -> float:
    minimum, strict = (0.0, True) if key in _POSITIVE else \
        (0.0, False) if key in _NONNEGATIVE else (-math.inf, False)
    return spec_number(spec, key, text, minimum=minimum, strict=strict, what="profile")


def _read_csv(spec: str, path: str) -> tuple[np.ndarray, np.ndarray]:
    data = read_csv_rows(spec, path, ("t_s", "position_m"), "profile")
    bad = np.flatnonzero(np.diff(data[:, 0]) <= 0)
    if bad.size:
        later, earlier = float(data[bad[0] + 1, 0]), float(data[bad[0], 0])
        raise ConfigError(
            f"profile file {path!r}: times must increase strictly, but t={later!r} "
            f"follows t={earlier!r}"
        )
    return data[:, 0].copy(), data[:, 1].copy()


def parse_profile(spec: str) -> Profile:
    """Build a `Profile` from a spec string (see the module docstring).

    Raises
    ------
    ConfigError
        Unknown profile, missing, unknown or non-numeric parameter, inconsistent durations,
        unreadable or malformed CSV file.
    """
    name, bare, kw = split_spec(spec, "profile")
    if len(bare) > 1:
        raise ConfigError(f"profile spec {spec!r}: unexpected bare argument {bare[1]!r}")
    if name == "csv":
        if kw:
            raise ConfigError(f"profile spec {spec!r}: csv takes only a file name")
        if not bare:
            raise ConfigError(f"profile spec {spec!r}: csv needs a file, e.g. csv:ref.csv")
        return CsvProfile(bare[0], *_read_csv(spec, bare[0]))
    if name not in _PARAMS:
        raise ConfigError(f"profile spec {spec!r}: unknown profile {name!r} (known: {_KNOWN})")
    required, optional = _PARAMS[name]
    if bare:
        if name != "const" or "value" in kw:
            raise ConfigError(
                f"profile spec {spec!r}: {name} takes key=value parameters, not {bare[0]!r}"
            )
        kw["value"] = bare[0]
    unknown = sorted(set(kw) - set(required) - set(optional))
    if unknown:
        raise ConfigError(
            f"profile spec {spec!r}: unknown parameter(s) {', '.join(unknown)} "
            f"(allowed: {', '.join(required + optional)})"
        )
    missing = [k for k in required if k not in kw]
    if missing:
        raise ConfigError(f"profile spec {spec!r}: missing parameter(s) {', '.join(missing)}")
    args = {k: _number(spec, k, v) for k, v in kw.items()}
    if name == "const":
        return ConstProfile(args["value"])
    if name == "step":
        return StepProfile(**args)
    if name == "sine":
        return SineProfile(**args)
    period = args.get("period", math.inf)
    if name == "square":
        if args["width"] > period:
            raise ConfigError(
                f"profile spec {spec!r}: width={kw['width']} is longer than period={kw['period']}"
            )
        return SquareProfile(**args)
    busy = 2 * args["ramp"] + args["hold"]
    if busy > period:
        raise ConfigError(
            f"profile spec {spec!r}: 2*ramp + hold = {busy:.6g} s is longer than "
            f"period={kw['period']}"
        )
    return TrapezoidProfile(**args)

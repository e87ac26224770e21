"""The spec-string grammar every model of the stack is named by: ``NAME[:a,...,k=v,...]``.

Delay, loss and process specs (`hil.channel`), reference profiles (`hil.law.profiles`) and the
campaign axes that sweep them share this one parser, its number checks and its CSV reader, so a
spec means the same thing everywhere. Pure Python: the controller, which parses profiles, must
not pay for scipy here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil.core.errors import ConfigError

__all__ = ["split_spec", "spec_number", "check_keys", "require_keys", "fmt_number", "tidy",
           "read_csv_rows"]


def split_spec(spec: str, what: str) -> tuple[str, list[str], dict[str, str]]:
    """Split ``NAME:a,k=v,...`` into the lower-case name, bare arguments and keyword arguments.

    Bare arguments come first; keys are case-insensitive and given once. `what` names the kind
    of spec in error messages ("delay", "profile", ...)."""
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"empty {what} spec {spec!r}")
    name, _, rest = spec.strip().partition(":")
    bare: list[str] = []
    kw: dict[str, str] = {}
    if rest.strip():
        for item in rest.split(","):
            item = item.strip()
            if not item:
                raise ConfigError(f"{what} spec {spec!r}: empty argument")
            key, eq, value = item.partition("=")
            if not eq:
                if kw:
                    raise ConfigError(
                        f"{what} spec {spec!r}: bare argument {item!r} after key=value ones")
                bare.append(item)
                continue
            key = key.strip().lower()
            if not key:
                raise ConfigError(f"{what} spec {spec!r}: argument {item!r} has no name")
            if key in kw:
                raise ConfigError(f"{what} spec {spec!r}: parameter {key!r} given twice")
            kw[key] = value.strip()
    return name.strip().lower(), bare, kw


def spec_number(spec: str, key: str, text: str, *, minimum: float = -math.inf,
                strict: bool = False, what: str = "") -> float:
    """``key=text`` of `spec` as a finite float, at least `minimum` (above it if `strict`)."""
    where = f"{what} spec {spec!r}" if what else f"spec {spec!r}"
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"{where}: {key}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise ConfigError(f"{where}: {key}={text!r} is not finite")
    if value < minimum or (strict and value == minimum):
        bound = "greater than" if strict else "at least"
        raise ConfigError(f"{where}: {key}={text!r} must be {bound} {fmt_number(minimum)}")
    return value


def check_keys(spec: str, kw: dict[str, str], allowed: tuple[str, ...]) -> None:
    unknown = sorted(set(kw) - set(allowed))
    if unknown:
        raise ConfigError(f"spec {spec!r}: unknown parameter(s) {', '.join(unknown)} "
                          f"(allowed: {', '.join(allowed)})")


def require_keys(spec: str, kw: dict[str, str], keys: tuple[str, ...]) -> None:
    missing = [k for k in keys if k not in kw]
    if missing:
        raise ConfigError(f"spec {spec!r}: missing parameter(s) {', '.join(missing)}")


def fmt_number(x: float) -> str:
    """Shortest text that parses back to exactly ``x`` (integers without a trailing .0): what a
    canonical spec writes, so ``parse(m.spec) == m``."""
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(float(x))


def tidy(x: float) -> float:
    """Round a derived parameter to 15 significant digits, so (0.03-0.01)/2 is 0.01."""
    return float(f"{x:.15g}")


def read_csv_rows(spec: str, path: str, columns: tuple[str, ...], kind: str) -> np.ndarray:
    """The numeric rows of a CSV file named by `spec`, as a read-only ``(n, len(columns))`` array.

    ``#`` starts a comment; one header line before the data is skipped; every value must be
    finite. `columns` name the expected columns and `kind` the file ("trace") in error
    messages."""
    name = f"{kind} file {path!r}"
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"spec {spec!r}: cannot read {name}: {exc}") from None
    rows: list[list[float]] = []
    seen_data = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != len(columns):
            raise ConfigError(f"{name} line {lineno}: expected {len(columns)} column(s) "
                              f"({', '.join(columns)}), got {len(cells)}")
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if not seen_data:  # a header line
                seen_data = True
                continue
            raise ConfigError(f"{name} line {lineno}: not numbers: {line!r}") from None
        seen_data = True
        if not all(math.isfinite(v) for v in values):
            raise ConfigError(f"{name} line {lineno}: values must be finite")
        rows.append(values)
    if not rows:
        raise ConfigError(f"spec {spec!r}: {name} holds no rows")
    out = np.asarray(rows, dtype=float).reshape(len(rows), len(columns))
    out.setflags(write=False)  # models are immutable
    return out

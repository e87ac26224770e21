"""Linux `tc netem` distribution tables for a delay model: the same delays from the kernel's
qdisc (docs/delay-models.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.channel.models import DelayModel, parse_delay
from hil.core.errors import ConfigError

#: iproute2/kernel: table entries are the normalised inverse CDF times this (NETEM_DIST_SCALE).
NETEM_DIST_SCALE = 8192
#: Number of entries iproute2's maketable and normal tables ship (any count up to 16384 works).
NETEM_TABLE_SIZE = 4096


@dataclass(frozen=True)
class NetemTable:
    """A model exported as a ``tc netem`` distribution table.

    The kernel draws ``mean + jitter * t / 8192`` with ``t`` a uniformly chosen table entry;
    install ``text`` as ``NAME.dist`` in tc's lib directory (e.g. /usr/lib/tc, or
    ``TC_LIB_DIR``) and run ``tc qdisc add dev DEV root netem`` + `tc_args`.

    Attributes
    ----------
    text : str
        The ``.dist`` file: a ``#`` comment line, then the entries eight to a line.
    table : numpy.ndarray
        The int16 entries.
    mean_s, jitter_s : float
        The ``delay MEAN JITTER`` to pass to tc (jitter is the normalising sigma).
    clipped_fraction : float
        Probability mass of the model outside the int16 range of the table.
    table_mean_s, table_max_s : float
        Mean and largest delay netem will actually draw from this table.
    warning : str
        What the table clips, or "" when it clips nothing.
    """

    text: str
    table: np.ndarray = field(repr=False)
    mean_s: float
    jitter_s: float
    clipped_fraction: float
    table_mean_s: float
    table_max_s: float
    warning: str

    def tc_args(self, name: str) -> str:
        """``delay MEANus JITTERus distribution NAME`` for ``tc qdisc ... netem``."""
        return f"delay {self.mean_s * 1e6:.0f}us {self.jitter_s * 1e6:.0f}us distribution {name}"

    def __str__(self) -> str:
        return self.text


def netem_table(
    model: DelayModel | str, jitter_s: float | None = None, size: int = NETEM_TABLE_SIZE
) -> NetemTable:
    """Export a delay model as an iproute2 ``.dist`` table for ``tc netem``.

    Entry ``i`` is ``round(8192 * (F^-1((i + 1/2) / size) - mean) / jitter)`` clipped to int16,
    with ``F^-1`` the model's quantile function: the table is the normalised inverse CDF at
    the midpoints of ``size`` equal-probability cells, so a uniformly drawn entry reproduces
    the model (iproute2's own normal.dist uses the same layout). ``jitter_s`` defaults to the
    model's standard deviation, which limits the table to about mean +/- 4 sigma; pass a larger
    one to keep more of a long tail at a coarser resolution (jitter/8192 per step).
    """
    if isinstance(model, str):
        model = parse_delay(model)
    if not (1 <= size <= 16384):
        raise ConfigError(f"netem tables hold 1..16384 entries, got {size}")
    mean = model.mean()
    sigma = model.std() if jitter_s is None else float(jitter_s)
    if not (math.isfinite(sigma) and sigma > 0):
        raise ConfigError(
            f"netem needs a positive jitter; model {model.spec} has sigma {sigma!r} "
            "(use plain 'delay MEAN' for a constant)"
        )
    q = (np.arange(size) + 0.5) / size
    z = (np.asarray(model.ppf(q)) - mean) / sigma * NETEM_DIST_SCALE
    lo, hi = np.iinfo(np.int16).min, np.iinfo(np.int16).max
    table = np.clip(np.rint(z), lo, hi).astype(np.int16)
    low_s = mean + sigma * lo / NETEM_DIST_SCALE
    high_s = mean + sigma * hi / NETEM_DIST_SCALE
    below = float(model.cdf(np.nextafter(low_s, -math.inf))) if low_s > 0 else 0.0
    above = 1.0 - float(model.cdf(high_s))
    clipped = below + above
    table_s = mean + sigma * table.astype(float) / NETEM_DIST_SCALE
    table_mean, table_max = float(np.mean(table_s)), float(np.max(table_s))
    warning = ""
    if clipped > 0:
        warning = (
            f"netem's int16 table spans mean {mean:.6g} s +/- {hi / NETEM_DIST_SCALE:.2f} x "
            f"jitter {sigma:.6g} s = [{max(low_s, 0.0):.6g}, {high_s:.6g}] s and clips "
            f"{clipped:.3g} of the model's probability ({above:.3g} above {high_s:.6g} s"
            + (f", {below:.3g} below {low_s:.6g} s" if below > 0 else "")
            + f"); netem's largest delay is {table_max:.6g} s and its mean {table_mean:.6g} s "
            f"(model {mean:.6g} s). A larger jitter_s widens the range."
        )
    lines = [f"# netem distribution table for {model.spec}: mean {mean!r} s, jitter {sigma!r} s"]
    for start in range(0, size, 8):
        lines.append(" " + " ".join(str(v) for v in table[start : start + 8]))
    return NetemTable(
        text="\n".join(lines) + "\n",
        table=table,
        mean_s=mean,
        jitter_s=sigma,
        clipped_fraction=clipped,
        table_mean_s=table_mean,
        table_max_s=table_max,
        warning=warning,
    )

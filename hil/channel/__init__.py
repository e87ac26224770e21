"""The delay channel between plant and controller, from spec strings shared by `hil sim` and
the netem shim (docs/delay-models.md is the user's reference).

One implementation serves both: the offline simulator draws whole ``(runs, messages)`` arrays
at once, netem draws one delay per forwarded message.

- `hil.channel.models`: the delay models (const, gamma, uniform, normal, lognormal, trace) and
  their modifiers; `DEFAULT_DELAY_SPEC`, the paper's RTT;
- `hil.channel.processes`: a model made a seeded per-message sequence, in order or not;
- `hil.channel.loss`: Bernoulli and Gilbert-Elliott loss;
- `hil.channel.tc`: the same delays as a Linux `tc netem` table.

This package's face names every public part; import them from here.
"""

from __future__ import annotations

from hil.channel.loss import (
    DEFAULT_LOSS_SPEC,
    BernoulliLoss,
    GilbertLoss,
    LossModel,
    LossProcess,
    NoLoss,
    parse_loss,
)
from hil.channel.models import (
    DEFAULT_DELAY_SPEC,
    PAPER_GAMMA_SHAPE,
    PAPER_TAU_MAX_QUANTILE,
    PAPER_TAU_MAX_S,
    PAPER_TAU_MIN_S,
    PAPER_TAU_NOM_S,
    ConstDelay,
    DelayModel,
    GammaDelay,
    LognormalDelay,
    NormalDelay,
    TraceDelay,
    UniformDelay,
    parse_delay,
)
from hil.channel.processes import (
    AR1Process,
    DelayProcess,
    FifoProcess,
    HoldProcess,
    IndependentProcess,
    make_process,
    ordered_release,
    parse_process,
    parse_split,
    resolve_order,
)
from hil.channel.tc import (
    NETEM_DIST_SCALE,
    NETEM_TABLE_SIZE,
    NetemTable,
    netem_table,
)

__all__ = [
    "PAPER_TAU_NOM_S",
    "PAPER_TAU_MIN_S",
    "PAPER_TAU_MAX_S",
    "PAPER_TAU_MAX_QUANTILE",
    "PAPER_GAMMA_SHAPE",
    "DEFAULT_DELAY_SPEC",
    "DelayModel",
    "ConstDelay",
    "GammaDelay",
    "UniformDelay",
    "NormalDelay",
    "LognormalDelay",
    "TraceDelay",
    "parse_delay",
    "DelayProcess",
    "IndependentProcess",
    "AR1Process",
    "HoldProcess",
    "FifoProcess",
    "make_process",
    "parse_process",
    "parse_split",
    "resolve_order",
    "ordered_release",
    "DEFAULT_LOSS_SPEC",
    "LossModel",
    "NoLoss",
    "BernoulliLoss",
    "GilbertLoss",
    "LossProcess",
    "parse_loss",
    "NETEM_DIST_SCALE",
    "NETEM_TABLE_SIZE",
    "NetemTable",
    "netem_table",
]

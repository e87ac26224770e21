"""Loss models of the link, from spec strings.

``none``; ``bernoulli:p=P`` (each message lost independently with probability ``P``);
``gilbert:p=P,r=R[,h=H][,k=K]``: Gilbert-Elliott, a two-state Markov chain advanced once per
message, ``P`` = P(good -> bad), ``R`` = P(bad -> good), ``H`` = probability that a message in
the bad state gets *through* (default 0), ``K`` = the same in the good state (default 1); the
same meaning as in the literature and in ``tc netem loss gemodel p r 1-h 1-k``. With the
defaults it is the simple Gilbert model: loss rate ``P/(P+R)``, mean burst length ``1/R``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core.errors import ConfigError
from hil.core.spec import (
    check_keys,
    fmt_number,
    require_keys,
    spec_number,
    split_spec,
)

DEFAULT_LOSS_SPEC = "none"


@dataclass(frozen=True)
class LossModel(ABC):
    """Which messages the link drops. Build one with `parse_loss`."""

    @property
    @abstractmethod
    def spec(self) -> str:
        """Canonical spec; ``parse_loss(m.spec) == m``."""

    @abstractmethod
    def loss_rate(self) -> float:
        """Stationary fraction of messages lost."""

    @abstractmethod
    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        """Boolean array, True = lost; each row along the last axis is one message sequence
        starting in the stationary state."""

    def process(self, seed: Any = None) -> LossProcess:
        """A stateful per-message loss sequence (`LossProcess.next`)."""
        return LossProcess(self, seed)

    def __str__(self) -> str:
        return self.spec


def _shape(size: int | tuple[int, ...]) -> tuple[int, ...]:
    return (size,) if isinstance(size, (int, np.integer)) else tuple(size)


@dataclass(frozen=True)
class NoLoss(LossModel):
    """Nothing is lost."""

    @property
    def spec(self) -> str:
        return "none"

    def loss_rate(self) -> float:
        return 0.0

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        return np.zeros(_shape(size), dtype=bool)


@dataclass(frozen=True)
class BernoulliLoss(LossModel):
    """Each message is lost independently with probability ``p``."""

    p: float

    @property
    def spec(self) -> str:
        return f"bernoulli:p={fmt_number(self.p)}"

    def loss_rate(self) -> float:
        return self.p

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        return rng.random(_shape(size)) < self.p


@dataclass(frozen=True)
class GilbertLoss(LossModel):
    """Gilbert-Elliott: good/bad Markov chain, one step per message.

    Attributes
    ----------
    p, r : float
        P(good -> bad) and P(bad -> good) per message.
    h, k : float
        Probability that a message gets through in the bad and in the good state.
    """

    p: float
    r: float
    h: float = 0.0
    k: float = 1.0

    @property
    def spec(self) -> str:
        return (f"gilbert:p={fmt_number(self.p)},r={fmt_number(self.r)},h={fmt_number(self.h)},"
                f"k={fmt_number(self.k)}")

    @property
    def bad_fraction(self) -> float:
        """Stationary probability of the bad state, p / (p + r)."""
        return self.p / (self.p + self.r)

    def loss_rate(self) -> float:
        b = self.bad_fraction
        return b * (1.0 - self.h) + (1.0 - b) * (1.0 - self.k)

    def states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """One chain of ``n`` states (True = bad), from the stationary distribution."""
        if n == 0:
            return np.zeros(0, dtype=bool)
        if self.p == 0.0:
            return np.zeros(n, dtype=bool)
        if self.r == 0.0:
            return np.ones(n, dtype=bool)
        bad = bool(rng.random() < self.bad_fraction)
        pieces: list[np.ndarray] = []
        total = 0
        # Sojourns are geometric; draw them in batches of pairs until n messages are covered.
        pairs = int(n * self.p * self.r / (self.p + self.r) * 1.2) + 8
        while total < n:
            first = rng.geometric(self.r if bad else self.p, pairs)
            second = rng.geometric(self.p if bad else self.r, pairs)
            lengths = np.column_stack((first, second)).ravel()
            flags = np.tile([bad, not bad], pairs)
            pieces.append(np.repeat(flags, lengths))
            total += int(lengths.sum())
        return np.concatenate(pieces)[:n]

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        shape = _shape(size)
        if not shape:
            return self.sample(rng, 1).reshape(())
        n = shape[-1]
        rows = int(np.prod(shape[:-1], dtype=int))
        bad = np.empty((rows, n), dtype=bool)
        for i in range(rows):
            bad[i] = self.states(rng, n)
        u = rng.random((rows, n))
        lost = np.where(bad, u >= self.h, u >= self.k)
        return lost.reshape(shape)


class LossProcess:
    """Per-message loss decisions from a `LossModel`, seeded."""

    def __init__(self, model: LossModel, seed: Any = None) -> None:
        self.model = model
        self.rng = np.random.default_rng(seed)
        self._bad: bool | None = None

    def next(self) -> bool:
        """True if the next message is lost."""
        m = self.model
        if isinstance(m, NoLoss):
            return False
        if isinstance(m, BernoulliLoss):
            return bool(self.rng.random() < m.p)
        assert isinstance(m, GilbertLoss)
        if self._bad is None:
            self._bad = bool(m.states(self.rng, 1)[0])
        else:
            switch = self.rng.random() < (m.r if self._bad else m.p)
            self._bad = self._bad != switch
        return bool(self.rng.random() >= (m.h if self._bad else m.k))


def parse_loss(spec: str) -> LossModel:
    """Build a `LossModel` from ``none``, ``bernoulli:p=P`` or ``gilbert:p=,r=[,h=][,k=]``."""
    name, bare, kw = split_spec(spec, "loss")
    if bare:
        raise ConfigError(f"loss spec {spec!r}: {name} takes key=value parameters, not {bare[0]!r}")

    def prob(key: str) -> float:
        value = spec_number(spec, key, kw[key], minimum=0.0)
        if value > 1.0:
            raise ConfigError(f"spec {spec!r}: {key}={kw[key]!r} is a probability, must be <= 1")
        return value

    if name == "none":
        check_keys(spec, kw, ())
        return NoLoss()
    if name == "bernoulli":
        check_keys(spec, kw, ("p",))
        require_keys(spec, kw, ("p",))
        return BernoulliLoss(prob("p"))
    if name == "gilbert":
        check_keys(spec, kw, ("p", "r", "h", "k"))
        require_keys(spec, kw, ("p", "r"))
        p, r = prob("p"), prob("r")
        if p == 0.0 and r == 0.0:
            raise ConfigError(f"loss spec {spec!r}: p and r cannot both be 0")
        h = prob("h") if "h" in kw else 0.0
        k = prob("k") if "k" in kw else 1.0
        return GilbertLoss(p, r, h, k)
    raise ConfigError(
        f"loss spec {spec!r}: unknown model {name!r} (known: none, bernoulli, gilbert)"
    )

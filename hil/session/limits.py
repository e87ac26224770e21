"""The time limits of a session, derived from its delay model (docs/protocol.md, P-20..P-22).

A fixed watchdog does not hold under the paper's own link: the default round trip (shifted
gamma, mean 30 ms, minimum 10 ms) passes 100 ms about once in 900 commands, so a 100 ms
watchdog closes the valve twice in a 20 s session with a healthy controller. Each limit below
is therefore `"auto"` by default and derived from the session's delay and loss models; a
number overrides it.

- **Watchdog** (`plant.watchdog_s`): the longest gap between two commands' arrivals at the
  plant that a healthy link produces, except with probability `TAIL_P` per command. A command
  leaves the controller every period T and arrives its round trip R after the sample it
  answers, so two consecutive arrivals lie at most T + R_k − R_min apart, and m lost commands
  in a row add m·T: ``W = Q(1 − p) − Q(0) + (m + 1)·T + tick``, with Q the round trip's
  quantile function and m the longest loss run with probability at least p, floored at 0.1 s
  and rounded up to the millisecond. For the default model and the paper's 10 ms period:
  0.196 s (at 100 commands/s a trip in normal operation once in about 3 hours).
- **Owner lapse** (`plant.owner_lapse_s`): 5 watchdogs. The watchdog closes the valve; only a
  silence this much longer gives the plant to another controller, so a transient silence of
  the owner costs a closed valve, never the ownership.
- **Echo age** (`plant.echo_max_age_s`): the oldest sample a command may answer: twice the
  round trip's 1 − 1e-9 quantile, at least 0.5 s.
- **Controller hold** (`controller.stale_s`): no new sample for a watchdog's time, the
  controller holds its integrator and stops sending.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.core.errors import ConfigError

TAIL_P = 1e-6          # per-command probability a limit may be exceeded in normal operation
ECHO_TAIL_P = 1e-9
WATCHDOG_FLOOR_S = 0.1
ECHO_FLOOR_S = 0.5
OWNER_LAPSE_WATCHDOGS = 5.0


def _given(session: Any, key: str) -> float | None:
    """The configured number, None for "auto"; a clear error for anything else."""
    value = session[key]
    if isinstance(value, str) and value.strip().lower() == "auto":
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must be 'auto' or a number of seconds, got {value!r}") \
            from None
    if not (math.isfinite(x) and x > 0):
        raise ConfigError(f"{key} must be > 0 s (or 'auto'), got {value!r}")
    return x


def command_period_s(session: Any) -> float:
    """How often the controller sends: its period, or the plant's publish interval when it
    answers every sample."""
    if session["controller.mode"] == "every-sample":
        return session["plant.tick_s"] * session["plant.publish_every"]
    return float(session["controller.period_s"])


def loss_run(loss: Any, p: float) -> int:
    """The longest run of consecutive losses that starts at a given message with probability
    at least `p` (0 without loss)."""
    from hil.channel import BernoulliLoss, GilbertLoss

    if isinstance(loss, BernoulliLoss):
        drop = np.array([loss.p])
        trans = np.ones((1, 1))
        start = np.ones(1)
    elif isinstance(loss, GilbertLoss):
        drop = np.array([1.0 - loss.k, 1.0 - loss.h])           # good, bad
        trans = np.array([[1 - loss.p, loss.p], [loss.r, 1 - loss.r]])
        b = loss.bad_fraction if loss.p + loss.r > 0 else 0.0
        start = np.array([1 - b, b])
    else:
        return 0
    run = start * drop  # P(state, the next m messages all lost) for m = 1
    for m in range(1, 10_000):
        if run.sum() < p:
            return m - 1
        run = (run @ trans) * drop
    raise ConfigError(f"loss model {loss.spec} loses runs of 10,000 messages too often for a "
                      f"watchdog to be derived; set plant.watchdog_s")


def _delay(session: Any) -> Any:
    from hil.channel import parse_delay, parse_loss

    return parse_delay(session["netem.delay"]), parse_loss(session["netem.loss"])


def _ceil_ms(x: float) -> float:
    return math.ceil(x * 1000.0 - 1e-9) / 1000.0


def watchdog_s(session: Any) -> float:
    """`plant.watchdog_s`, derived when "auto" (module docstring)."""
    given = _given(session, "plant.watchdog_s")
    if given is not None:
        return given
    model, loss = _delay(session)
    period = command_period_s(session)
    spread = float(model.ppf(1.0 - TAIL_P)) - float(model.ppf(0.0))
    gap = spread + (loss_run(loss, TAIL_P) + 1) * period + session["plant.tick_s"]
    return max(WATCHDOG_FLOOR_S, _ceil_ms(gap))


def owner_lapse_s(session: Any) -> float:
    given = _given(session, "plant.owner_lapse_s")
    return given if given is not None else _ceil_ms(OWNER_LAPSE_WATCHDOGS * watchdog_s(session))


def echo_max_age_s(session: Any) -> float:
    given = _given(session, "plant.echo_max_age_s")
    if given is not None:
        return given
    model, _ = _delay(session)
    return max(ECHO_FLOOR_S, _ceil_ms(2.0 * float(model.ppf(1.0 - ECHO_TAIL_P))))


def controller_stale_s(session: Any) -> float:
    given = _given(session, "controller.stale_s")
    return given if given is not None else watchdog_s(session)


def describe(session: Any) -> dict[str, float]:
    """Every derived limit (for the start-up log, session.json and the docs)."""
    return {"watchdog_s": watchdog_s(session), "owner_lapse_s": owner_lapse_s(session),
            "echo_max_age_s": echo_max_age_s(session),
            "controller_stale_s": controller_stale_s(session)}

"""The paper's three experiments (Section IV, Figs. 8-10) as named session presets.

Each scenario sets the round-trip delay model, the set-point filter F_sp, the set-point weight
b and the reference profile. A scenario is a layer just above the defaults: whatever a file,
the environment or a flag sets explicitly wins over it (`hil.session.config.load_session`).

Where each value comes from (docs/scenarios.md has the figures and what they show):

- profile: the paper's series of 0.1 m square pulses (Section IV: "square-pulse-shaped (with
  0.1 m amplitude) positioning experiments"), 0.05 <-> 0.15 m, 3 s each way (the amplitude is
  the paper's; the levels and the width are a choice, the paper's text gives neither);
- b: the design's set-point weight, 0 for the paper's plant (`hil design`: the largest b in
  [0, 1] with max|W| <= 1 without F_sp; there is none, so b = 0). The paper's G_ff = b kp + ki/s
  carries b in all three experiments and does not report its value;
- F_sp: off in Figs. 8 and 9 ("the smoothing set-point filter is not applied at that stage"),
  on in Fig. 10 ("when additionally applying the set-point filter");
- the delay: the paper gives the WiFi link's numbers only (tau_nom = 0.03 s mean, tau_min =
  0.01 s, tau_max = 0.11 s, Fig. 4), the session default. For the other two it describes the
  link in words, read here as:
  * Ethernet (Fig. 8): the 0.01 s floor stays (the controller's communication period, Section
    IV), point-to-point Ethernet adds little above it and spreads little: mean 0.015 s, shape 4
    (99.9 % of round trips under 0.026 s);
  * WiFi at a larger distance (Fig. 10): "larger tau-variations ... with more frequent values
    closer to tau_max": the same wireless shape with the mean a third higher, 0.04 s (6 % of
    round trips above 0.08 s against 1 % at the paper's WiFi; 99.9 % under 0.16 s, still inside
    the design's exact robust-stability bound of 0.18 s at the worst plant gain).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hil.core.errors import ConfigError

__all__ = ["SCENARIOS", "Scenario", "scenario"]

PULSES = "square:amplitude=0.1,offset=0.05,start=0.5,width=3.0,period=6.0"


@dataclass(frozen=True)
class Scenario:
    """A named preset: configuration keys and why each has its value."""

    name: str
    figure: str
    description: str
    settings: dict[str, Any]
    sources: dict[str, str] = field(default_factory=dict)


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario(
        "paper-ethernet", "Fig. 8", "point-to-point Ethernet, no set-point filter",
        {"netem.delay": "gamma:mean=0.015,min=0.01,shape=4",
         "controller.setpoint_filter": False, "controller.b": "0",
         "controller.profile": PULSES},
        {"netem.delay": "reading: the 0.01 s communication floor plus a tight Ethernet spread",
         "controller.setpoint_filter": "paper: not applied at that stage",
         "controller.b": "design: b = 0 for the paper's plant",
         "controller.profile": "paper: 0.1 m pulses; levels, 3 s width: a choice"}),
    Scenario(
        "paper-wifi", "Fig. 9", "WiFi, no set-point filter",
        {"netem.delay": "gamma:mean=0.03,min=0.01,shape=1.73",
         "controller.setpoint_filter": False, "controller.b": "0",
         "controller.profile": PULSES},
        {"netem.delay": "paper: tau_nom 0.03 s, tau_min 0.01 s, tau_max 0.11 s at q0.999",
         "controller.setpoint_filter": "paper: not applied",
         "controller.b": "design: b = 0 for the paper's plant",
         "controller.profile": "paper: 0.1 m pulses; levels, 3 s width: a choice"}),
    Scenario(
        "paper-wifi-fsp", "Fig. 10", "WiFi at a larger distance, with the set-point filter",
        {"netem.delay": "gamma:mean=0.04,min=0.01,shape=1.73",
         "controller.setpoint_filter": True, "controller.b": "0",
         "controller.profile": PULSES},
        {"netem.delay": "reading: larger variations, more values near tau_max (mean 0.04 s)",
         "controller.setpoint_filter": "paper: additionally applying F_sp",
         "controller.b": "design: b = 0 for the paper's plant",
         "controller.profile": "paper: 0.1 m pulses; levels, 3 s width: a choice"}),
)}


def scenario(name: str) -> Scenario:
    """The scenario of that name; ConfigError listing the known ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ConfigError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})") from None

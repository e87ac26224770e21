"""Session configuration: one TOML file per session, overridden by environment variables
(what docker-compose sets) and then by CLI flags. Defaults reproduce the paper.

Layers, later wins: built-in defaults < `--config FILE` < environment < flags. Every key is
`section.key` (see `DEFAULTS`); the environment names a key as `HIL_SECTION_KEY`
(`HIL_PLANT_TICK_S`), and a few short aliases exist for compose (`ENV_ALIASES`). Values from
the environment are parsed as TOML values when they look like numbers or booleans.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil.channel import DEFAULT_DELAY_SPEC
from hil.core.clock import SystemClock
from hil.core.errors import ConfigError
from hil.law.profiles import DEFAULT_PROFILE_SPEC

log = logging.getLogger(__name__)

DEFAULTS: dict[str, dict[str, Any]] = {
    "session": {
        "name": "lab",
        "scenario": "",         # a paper experiment by name (docs/scenarios.md): paper-ethernet,
                                # paper-wifi, paper-wifi-fsp; "" = none
        "duration_s": 30.0,     # 0: run until stopped
        "seed": 0,
        "out": "recordings",
        "key": "",              # pre-shared session key (hex) for command authentication
        "key_file": "",         # or a file holding it (docker-compose: a keygen volume)
        "insecure": False,      # allow no key on an endpoint beyond localhost
    },
    "plant": {
        "params": "",           # HydraulicParams TOML; "" = the shipped default set
        "driver": "sim",        # plant driver by name or entry point (hil.plant_drivers)
        "fmu": "",              # the fmu driver's co-simulation FMU (docs/fmi.md)
        "fmu_map": "",          # ... and its map TOML: valve, position, ... variables
        "tick_s": 0.0005,
        "integrator": "semi-implicit",
        "substeps": 10,
        "initial_position_m": 0.05,
        # "auto" or seconds; "auto" derives each from the delay model (hil/session/limits.py)
        "watchdog_s": "auto",   # no accepted command for this long: valve to its safe state
        "owner_lapse_s": "auto",  # ... for this long: the plant is free for another controller
        "echo_max_age_s": "auto",  # the oldest sample a command may answer
        "cpu": "auto",          # the tick's CPU: auto (its own CPU), a number, or none
        "rt_priority": 50,      # SCHED_FIFO priority of the tick when permitted (0: do not ask)
        "link_process": "auto",  # the link in a helper process (hil/link/process.py):
                                 # auto (every transport but the in-memory twin), yes, no
        "publish_every": 1,     # publish every n-th tick
        "max_overruns": 0,      # stop after this many overruns; 0 = never stop, count and warn
    },
    "controller": {
        "design": "",           # `hil design --out` file; "" = the shipped default design
        "period_s": 0.01,
        "mode": "periodic",     # "periodic": newest sample at its period; "every-sample"
        "profile": DEFAULT_PROFILE_SPEC,
        "setpoint_filter": True,
        "b": "design",          # set-point weight: "design" (the design file's) or a number
        "antiwindup": True,
        "stale_s": "auto",      # no new sample for this long: hold the integrator ("auto":
                                # the watchdog time, hil/session/limits.py)
    },
    "link": {
        "transport": "zenoh",   # tcp | zenoh
        # Either role can take either side of the connection: the plant listens and the
        # controller connects by default ("" = the transport's default endpoint), and a target
        # that can only be a TCP client makes the other node listen instead.
        "plant_listen": "",
        "plant_connect": "",
        "controller_listen": "",
        "controller_connect": "",
        "prefix": "hil/session",
        "zenoh_mode": "peer",   # peer (no router needed) | client (to a router at connect)
        # "drop" (default: a stale sample is worth less than a late one) or "block": zenoh-pico
        # peers need block, a dropped sample wedges zenoh 1.x's single-lane queue to them for
        # good (docs/zenoh-targets.md). Block is safe in a node: its link runs in a helper.
        "zenoh_congestion": "drop",
        "zenoh_config": "",     # a zenoh JSON5 config file for the node's session ("" = none)
        # TLS on zenoh links (PEM files; "" = off): the session CA, this node's certificate
        # and key. With TLS on every endpoint is tls/HOST:PORT. mTLS: each side shows a
        # certificate the CA signed, so an unauthenticated zenoh session is refused at the
        # transport (docs/protocol.md, "Authentication"; `hil lab --tls` makes a CA per session)
        "zenoh_tls_ca": "",
        "zenoh_tls_cert": "",
        "zenoh_tls_key": "",
        "zenoh_tls_mtls": True,
    },
    "netem": {
        "delay": DEFAULT_DELAY_SPEC,  # round-trip delay model (docs/delay-models.md)
        "loss": "none",
        "split": "rtt",         # "rtt" (round trip on the downlink, against the echo stamp)
                                # or an uplink fraction in [0, 1]; netem and `hil sim` alike
        "order": "auto",        # netem: fifo on TCP, independent on zenoh, or a process spec
        "rt_priority": 40,      # SCHED_FIFO priority of its forwarding thread (0: do not ask)
        "listen": "",
        "connect": "",
    },
    "clock": {
        "offset_s": 0.0,        # added to the node's wall clock (every stamp it sends and
                                # records; loop timing untouched): a host whose clock is off,
                                # for tests of `hil replay`'s clock alignment (docs/recording.md)
    },
}

ENV_ALIASES: dict[str, str] = {
    "HIL_TRANSPORT": "link.transport",
    "HIL_DURATION": "session.duration_s",
    "HIL_DELAY": "netem.delay",
    "HIL_SEED": "session.seed",
    "HIL_PREFIX": "link.prefix",
    "HIL_KEY": "session.key",
    "HIL_KEY_FILE": "session.key_file",
    "HIL_INSECURE": "session.insecure",
    "HIL_OUT": "session.out",
    "HIL_SCENARIO": "session.scenario",
}


def _coerce(key: str, value: Any, like: Any) -> Any:
    """Give `value` the type of the default `like`, or fail naming the key."""
    if isinstance(like, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in {"true", "1", "yes", "on", "false", "0",
                                                        "no", "off"}:
            return value.lower() in {"true", "1", "yes", "on"}
        raise ConfigError(f"{key} must be true or false, got {value!r}")
    if isinstance(like, int):
        try:
            if isinstance(value, bool) or float(value) != int(float(value)):
                raise ValueError
            return int(float(value))
        except (TypeError, ValueError):
            raise ConfigError(f"{key} must be an integer, got {value!r}") from None
    if isinstance(like, float):
        try:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key} must be a number, got {value!r}") from None
    if isinstance(value, int | float) and not isinstance(value, bool):
        return repr(value)  # a number where "auto" is the default (the limits, the CPU)
    if not isinstance(value, str):
        raise ConfigError(f"{key} must be a string, got {value!r}")
    return value


#: The command-line flag of the keys that have one (the same flag on every command).
FLAGS = {"session.duration_s": "--duration", "session.seed": "--seed",
         "netem.delay": "--delay", "netem.loss": "--loss", "netem.order": "--order",
         "netem.split": "--split", "controller.profile": "--profile",
         "controller.design": "--design", "controller.period_s": "--period",
         "plant.cpu": "--cpu", "link.transport": "--transport", "link.prefix": "--prefix",
         "session.scenario": "--scenario", "controller.b": "--b", "plant.driver": "--driver",
         "plant.fmu": "--fmu", "plant.fmu_map": "--fmu-map"}


def describe_source(dotted: str, source: str) -> str:
    """How an error names a key: by its flag when the value came from one, else by the key
    and where it was set ("netem.delay ($HIL_DELAY)")."""
    if source == "flag":
        return FLAGS.get(dotted, dotted)
    return dotted if source == "default" else f"{dotted} ({source})"


class SessionConfig:
    """A resolved session configuration: `cfg["plant.tick_s"]` or `cfg.section("plant")`."""

    def __init__(self, data: dict[str, dict[str, Any]], sources: dict[str, str]) -> None:
        self._data = data
        self.sources = sources  # key -> where its value came from (default, file, env, flag)

    def __getitem__(self, dotted: str) -> Any:
        section, _, key = dotted.partition(".")
        try:
            return self._data[section][key]
        except KeyError:
            raise ConfigError(f"unknown configuration key {dotted!r}") from None

    def section(self, name: str) -> dict[str, Any]:
        return dict(self._data[name])

    def where(self, dotted: str) -> str:
        """The key as an error message names it (`describe_source`)."""
        return describe_source(dotted, self.sources.get(dotted, "default"))

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Every value, the session key redacted: this goes into recordings and session.json."""
        data = copy.deepcopy(self._data)
        if data["session"]["key"]:
            data["session"]["key"] = "(redacted)"
        return data

    def path(self, dotted: str) -> Path | None:
        """A path-valued key, None when empty."""
        value = self[dotted]
        return Path(value) if value else None


def load_session(path: str | Path | None = None, *, env: Mapping[str, str] | None = None,
                 overrides: Mapping[str, Any] | None = None) -> SessionConfig:
    """Resolve the layers. `overrides` maps `section.key` to flag values (None = not given)."""
    data = copy.deepcopy(DEFAULTS)
    sources = {f"{s}.{k}": "default" for s, t in DEFAULTS.items() for k in t}

    def put(dotted: str, value: Any, source: str) -> None:
        section, _, key = dotted.partition(".")
        if section not in data or key not in data[section]:
            raise ConfigError(f"{source}: unknown configuration key {dotted!r}")
        try:
            data[section][key] = _coerce(dotted, value, DEFAULTS[section][key])
        except ConfigError as exc:
            if source == "flag" and dotted in FLAGS:
                raise ConfigError(f"{FLAGS[dotted]}: {str(exc).removeprefix(dotted + ' ')}"
                                  ) from None
            raise ConfigError(f"{source}: {exc}") from None
        sources[dotted] = source

    if path is not None:
        try:
            file_data = tomllib.loads(Path(path).read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read session configuration {path}: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        for section, table in file_data.items():
            if not isinstance(table, dict):
                raise ConfigError(f"{path}: top-level key {section!r} must be a [section]")
            for key, value in table.items():
                put(f"{section}.{key}", value, str(path))
    environ = os.environ if env is None else env
    for name, value in environ.items():
        if value == "":
            continue  # set but empty is not set (compose passes ${HIL_DELAY:-} through)
        if name in ENV_ALIASES:
            put(ENV_ALIASES[name], value, f"${name}")
        elif name.startswith("HIL_"):
            rest = name[4:].lower()
            for section in data:
                if rest.startswith(section + "_") and rest[len(section) + 1:] in data[section]:
                    put(f"{section}.{rest[len(section) + 1:]}", value, f"${name}")
                    break
    for dotted, value in (overrides or {}).items():
        if value is not None:
            put(dotted, value, "flag")
    if data["session"]["scenario"]:
        from hil.session.scenarios import scenario

        try:
            preset = scenario(data["session"]["scenario"])
        except ConfigError as exc:
            raise ConfigError(f"{describe_source('session.scenario', sources['session.scenario'])}"
                              f": {exc}") from None
        for dotted, value in preset.settings.items():
            if sources[dotted] == "default":  # anything set explicitly wins over the scenario
                put(dotted, value, f"scenario {preset.name}")
    if data["session"]["duration_s"] < 0:
        raise ConfigError(f"{describe_source('session.duration_s', sources['session.duration_s'])}"
                          f" must be >= 0 s, got {data['session']['duration_s']:g}")
    from hil.link import available

    if data["link"]["transport"] not in available():
        raise ConfigError(f"{describe_source('link.transport', sources['link.transport'])}: "
                          f"unknown transport {data['link']['transport']!r} (available: "
                          f"{', '.join(available())})")
    if data["link"]["zenoh_mode"] not in {"peer", "client"}:
        raise ConfigError(f"link.zenoh_mode must be 'peer' or 'client', got "
                          f"{data['link']['zenoh_mode']!r}")
    if data["link"]["zenoh_congestion"] not in {"drop", "block"}:
        raise ConfigError(f"link.zenoh_congestion must be 'drop' or 'block', got "
                          f"{data['link']['zenoh_congestion']!r}")
    if data["controller"]["mode"] not in {"periodic", "every-sample"}:
        raise ConfigError(f"controller.mode must be 'periodic' or 'every-sample', got "
                          f"{data['controller']['mode']!r}")
    return SessionConfig(data, sources)


def setpoint_weight(session: SessionConfig) -> float | None:
    """`controller.b` as a number, None for the design file's own ("design")."""
    text = str(session["controller.b"]).strip()
    if text == "design":
        return None
    try:
        b = float(text)
    except ValueError:
        b = math.nan
    if not 0.0 <= b <= 1.0:
        raise ConfigError(f"{session.where('controller.b')} must be 'design' or a number in "
                          f"[0, 1], got {text!r}")
    return b


def node_clock(session: SessionConfig) -> SystemClock:
    """The clock a node stamps with: the host's, its wall clock moved by `clock.offset_s`."""
    return SystemClock(offset_ns=int(round(session["clock.offset_s"] * 1e9)))


def link_endpoints(session: SessionConfig, role: str) -> dict[str, str | None]:
    """`listen=` and `connect=` of `hil.link.open_link` for a node of `role`."""
    return {"listen": session[f"link.{role}_listen"] or None,
            "connect": session[f"link.{role}_connect"] or None}


def link_options(session: SessionConfig) -> dict[str, Any]:
    """Back-end options of `hil.link.open_link` that come from the session: each transport
    reads its own keys of [link] (`Link.session_options`)."""
    from hil.link import get_link_class

    return get_link_class(session["link.transport"]).session_options(session.section("link"))

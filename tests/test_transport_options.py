"""The shared transport flags: flags over environment over defaults, with clear errors."""

from __future__ import annotations

import argparse

import pytest

from hil.errors import ConfigError
from hil.transport.options import add_link_arguments, link_settings, open_link_from_args


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_link_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_are_tcp_with_the_transport_defaults() -> None:
    assert link_settings(parse([]), env={}) == ("tcp", {})


def test_environment_supplies_what_flags_leave_out() -> None:
    env = {"HIL_TRANSPORT": "zenoh", "HIL_CONNECT": "tcp/plant:7447, tcp/backup:7447",
           "HIL_PREFIX": "lab/rig1", "HIL_ZENOH_MODE": "client"}
    assert link_settings(parse([]), env) == ("zenoh", {
        "connect": ["tcp/plant:7447", "tcp/backup:7447"], "mode": "client",
        "prefix": "lab/rig1"})


def test_flags_win_over_the_environment() -> None:
    env = {"HIL_TRANSPORT": "zenoh", "HIL_LISTEN": "tcp/0.0.0.0:7447"}
    args = parse(["--transport", "tcp", "--listen", "0.0.0.0:7600"])
    assert link_settings(args, env) == ("tcp", {"listen": "0.0.0.0:7600"})


def test_zenoh_endpoints_repeat() -> None:
    args = parse(["--transport", "zenoh", "--listen", "tcp/a:1", "--listen", "tcp/b:2"])
    assert link_settings(args, {})[1] == {"listen": ["tcp/a:1", "tcp/b:2"]}


def test_errors_name_the_bad_setting() -> None:
    with pytest.raises(ConfigError, match="'pigeon'.*HIL_TRANSPORT"):
        link_settings(parse([]), {"HIL_TRANSPORT": "pigeon"})
    with pytest.raises(ConfigError, match="apply to the zenoh transport"):
        link_settings(parse(["--prefix", "x"]), {})


def test_opens_the_link_the_flags_describe() -> None:
    args = parse(["--transport", "loopback", "--listen", "opts"])
    with open_link_from_args(args, "plant", env={}) as plant, \
            open_link_from_args(parse(["--transport", "loopback", "--connect", "opts"]),
                                "controller", env={}) as controller:
        assert plant.connected and controller.connected

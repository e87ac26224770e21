"""The transport registry: names, lazy imports, plug-ins, and clear errors for bad settings."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from hil.core import plugins as plugin_loader
from hil.core.errors import ConfigError, TransportError
from hil.link import available, get_link_class, open_link, parse_host_port
from hil.link.loopback import LoopbackLink
from hil.link.tcp import TcpLink


class FakeEntryPoint:
    def __init__(self, name: str, target: object, value: str = "pkg.mod:Cls"):
        self.name, self.value, self._target = name, value, target

    def load(self) -> object:
        if isinstance(self._target, Exception):
            raise self._target
        return self._target


class PluginLink(LoopbackLink):
    name = "plugin"


@pytest.fixture
def plugins(monkeypatch):
    eps = [FakeEntryPoint("plugin", PluginLink), FakeEntryPoint("broken", ImportError("nope")),
           FakeEntryPoint("notalink", dict)]
    monkeypatch.setattr(plugin_loader, "entry_points",
                        lambda group: eps if group == "hil.transports" else [])
    return eps


def test_builtin_names() -> None:
    assert {"loopback", "tcp", "zenoh"} <= set(available())
    assert get_link_class("tcp") is TcpLink
    assert get_link_class("loopback") is LoopbackLink


def test_unknown_transport_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="unknown transport 'carrier-pigeon'.*loopback.*tcp"):
        open_link("carrier-pigeon", "plant")


def test_plugin_through_entry_point(plugins) -> None:
    assert {"plugin", "broken", "notalink"} <= set(available())
    with open_link("plugin", "plant", listen="plug") as p, \
            open_link("plugin", "controller", connect="plug") as c:
        assert isinstance(p, PluginLink) and p.connected and c.connected
    with pytest.raises(ConfigError, match="plug-in 'broken'.*failed to load: nope"):
        open_link("broken", "plant")
    with pytest.raises(ConfigError, match="not a Link"):
        open_link("notalink", "plant")


def test_tcp_does_not_import_zenoh() -> None:
    code = ("import sys\nfrom hil.link import open_link\n"
            "with open_link('tcp', 'plant', listen='127.0.0.1:0'): pass\n"
            "print('zenoh' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60).stdout.strip()
    assert out == "False"


@pytest.mark.parametrize("name", ["loopback", "tcp", "zenoh"])
def test_bad_role_and_unknown_options_are_config_errors(name: str) -> None:
    with pytest.raises(ConfigError, match="role 'pilot'"):
        open_link(name, "pilot")
    with pytest.raises(ConfigError, match="unknown option.*'colour'"):
        open_link(name, "plant", colour="red")


@pytest.mark.parametrize(("endpoint", "match"), [
    ("localhost", "not HOST:PORT"), ("host:http", "not a number"), (":80", "not HOST:PORT"),
    ("host:70000", "0..65535"), (None, "not HOST:PORT")])
def test_host_port_parsing(endpoint, match) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_host_port(endpoint)


def test_host_port_accepts_ipv6_brackets() -> None:
    assert parse_host_port("[::1]:7600") == ("::1", 7600)
    assert parse_host_port("10.0.0.2:1") == ("10.0.0.2", 1)


def test_tcp_settings_errors() -> None:
    with pytest.raises(ConfigError, match="not both"):
        open_link("tcp", "plant", listen="127.0.0.1:0", connect="127.0.0.1:1")
    with pytest.raises(ConfigError, match="one listen endpoint"):
        open_link("tcp", "plant", listen=["127.0.0.1:0", "127.0.0.1:1"])
    with pytest.raises(ConfigError, match="backoff"):
        open_link("tcp", "controller", connect="127.0.0.1:1", backoff_initial_s=0)
    with pytest.raises(ConfigError, match="cannot resolve"):
        open_link("tcp", "controller", connect="no-such-host.invalid:1")


def test_tcp_port_in_use_is_a_transport_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(TransportError, match=f"cannot listen on 127.0.0.1:{port}"):
            open_link("tcp", "plant", listen=f"127.0.0.1:{port}")


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"listen": "127.0.0.1:7447"}, "not PROTO/ADDRESS"),
    ({"connect": ["tcp/127.0.0.1:1", "nope"]}, "not PROTO/ADDRESS"),
    ({"mode": "router"}, "'peer' or 'client'"),
    ({"mode": "client", "listen": "tcp/127.0.0.1:0"}, "needs a router endpoint"),
    ({"prefix": "hil/*"}, "plain key"),
    ({"prefix": "/hil"}, "plain key"),
    ({"congestion_control": "wait"}, "'drop' or 'block'"),
    ({"queue_size": 0}, "capacity"),
])
def test_zenoh_settings_errors(kwargs, match) -> None:
    with pytest.raises(ConfigError, match=match):
        open_link("zenoh", "plant", **kwargs)


def test_loopback_settings_errors() -> None:
    with pytest.raises(ConfigError, match="two channels"):
        open_link("loopback", "plant", listen="a", connect="b")
    with open_link("loopback", "plant", listen="dup"):
        with pytest.raises(TransportError, match="already has a plant end"):
            open_link("loopback", "plant", listen="dup")

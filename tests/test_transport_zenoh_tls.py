"""TLS on zenoh links: certificates of one session CA, and a peer without one refused at the
transport (before any frame of it reaches a link, let alone the frame HMAC)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh
from test_transport_contract import command, state, wait_until

from hil.core.errors import ConfigError
from hil.link import free_tcp_port, open_link
from hil.protocol import wire
from hil.session.tls import SessionCA, make_session_ca

PREFIX = "hil/tls"


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> SessionCA:
    return make_session_ca(tmp_path_factory.mktemp("ca"), ["plant", "controller"])


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> SessionCA:
    return make_session_ca(tmp_path_factory.mktemp("other"), ["controller"])


def tls(ca: SessionCA, node: str) -> dict[str, str]:
    return {"tls_ca": str(ca.ca), "tls_cert": str(ca.nodes[node].cert),
            "tls_key": str(ca.nodes[node].key)}


def tls_ep() -> str:
    return f"tls/127.0.0.1:{free_tcp_port()}"


def raw_config(ep: str, mode: str, tls_keys: dict[str, str]) -> zenoh.Config:
    """A plain zenoh session (not a ZenohLink) connecting to `ep`."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("connect/timeout_ms", "1500")
    conf.insert_json5("connect/exit_on_failure", "true" if mode == "client" else "false")
    for key, value in tls_keys.items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return conf


def test_links_with_certificates_of_the_session_ca_exchange_frames(ca: SessionCA) -> None:
    ep = tls_ep()
    with open_link("zenoh", "plant", listen=ep, prefix=PREFIX, **tls(ca, "plant")) as plant, \
            open_link("zenoh", "controller", connect=ep, prefix=PREFIX,
                      **tls(ca, "controller")) as controller:
        assert plant.tls and controller.tls
        assert wait_until(lambda: plant.connected and controller.connected)
        plant.send(state(1))
        assert controller.recv(5.0) == state(1)
        controller.send(command(1))
        assert wire.decode(plant.recv(5.0)).seq == 1


def stranger_keys(ca: SessionCA, other_ca: SessionCA, who: str) -> dict[str, str]:
    if who == "no certificate":  # trusts the plant's CA, but has nothing to show
        return {"root_ca_certificate": str(ca.ca)}
    if who == "another CA's certificate":
        files = other_ca.nodes["controller"]
        return {"root_ca_certificate": str(ca.ca), "connect_certificate": str(files.cert),
                "connect_private_key": str(files.key), "enable_mtls": True}
    assert who == "the session CA's certificate"  # the control: the same session is let in
    files = ca.nodes["controller"]
    return {"root_ca_certificate": str(ca.ca), "connect_certificate": str(files.cert),
            "connect_private_key": str(files.key), "enable_mtls": True}


@pytest.mark.parametrize("who", ["no certificate", "another CA's certificate",
                                 "the session CA's certificate"])
def test_a_client_session_is_refused_at_the_transport_without_the_ca_certificate(
        ca: SessionCA, other_ca: SessionCA, who: str) -> None:
    # zenoh's client mode gives up opening when no link comes up: the verdict of the TLS
    # handshake itself, with no frame sent
    ep = tls_ep()
    with open_link("zenoh", "plant", listen=ep, prefix=PREFIX, **tls(ca, "plant")) as plant:
        conf = raw_config(ep, "client", stranger_keys(ca, other_ca, who))
        if who == "the session CA's certificate":
            zenoh.open(conf).close()
        else:
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf)
        assert plant.counters.received == 0 and plant.counters.rejected == 0


def test_without_mtls_only_the_listener_is_authenticated(ca: SessionCA,
                                                         other_ca: SessionCA) -> None:
    # the same stranger as above is let in when the plant does not ask for a certificate:
    # what refused it was mTLS
    ep = tls_ep()
    with open_link("zenoh", "plant", listen=ep, prefix=PREFIX, tls_mtls=False,
                   **tls(ca, "plant")):
        zenoh.open(raw_config(ep, "client", stranger_keys(ca, other_ca, "no certificate"))
                   ).close()


@pytest.mark.parametrize("who", ["no certificate", "another CA's certificate"])
def test_a_peer_without_the_ca_certificate_never_reaches_the_plant(
        ca: SessionCA, other_ca: SessionCA, who: str) -> None:
    """The stranger keeps retrying and keeps putting well-formed commands on the plant's key
    while an authenticated controller comes and exchanges frames: only the controller's
    arrive, and the stranger never matches the plant's subscriber."""
    ep = tls_ep()
    with open_link("zenoh", "plant", listen=ep, prefix=PREFIX, **tls(ca, "plant")) as plant:
        stranger = zenoh.open(raw_config(ep, "peer", stranger_keys(ca, other_ca, who)))
        try:
            pub = stranger.declare_publisher(f"{PREFIX}/command")
            for i in range(1, 51):  # before the controller: the stranger had every chance
                pub.put(command(10_000 + i))
            with open_link("zenoh", "controller", connect=ep, prefix=PREFIX,
                           **tls(ca, "controller")) as controller:
                assert wait_until(lambda: controller.connected and plant.connected)
                got = []
                for i in range(1, 21):
                    pub.put(command(10_000 + 50 + i))
                    controller.send(command(i))
                    frame = plant.recv(5.0)
                    assert frame is not None
                    got.append(wire.decode(frame).seq)
                while (frame := plant.recv(0.5)) is not None:
                    got.append(wire.decode(frame).seq)
                assert got == list(range(1, 21))  # the controller's, none of the stranger's
                assert not pub.matching_status.matching
            assert plant.counters.received == 20 and plant.counters.rejected == 0
        finally:
            stranger.close()


@pytest.mark.parametrize(("kw", "message"), [
    ({"listen": "tcp/127.0.0.1:7999"}, "with TLS on: use tls/127.0.0.1:7999"),
    ({"listen": "tls/127.0.0.1:7999", "tls_ca": None, "tls_cert": None, "tls_key": None},
     "with TLS off"),
    ({"listen": "tls/127.0.0.1:7999", "tls_key": None}, "go together"),
    ({"listen": "tls/127.0.0.1:7999", "tls_ca": "/nonexistent/ca.pem"}, "no such file"),
    ({"connect": "tls/127.0.0.1:7999", "tls_cert": None, "tls_key": None}, "mTLS needs"),
    ({"listen": "tls/127.0.0.1:7999", "tls_cert": None, "tls_key": None, "tls_mtls": False},
     "a listening node needs its certificate"),
])
def test_tls_settings_that_cannot_work_are_config_errors(ca: SessionCA, kw: dict,
                                                          message: str) -> None:
    options = tls(ca, "plant") | kw
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        open_link("zenoh", "plant", prefix=PREFIX, **options)


def test_session_keys_reach_the_link(ca: SessionCA, tmp_path: Path) -> None:
    from hil.session.config import link_options, load_session

    env = {"HIL_LINK_ZENOH_TLS_CA": str(ca.ca),
           "HIL_LINK_ZENOH_TLS_CERT": str(ca.nodes["plant"].cert),
           "HIL_LINK_ZENOH_TLS_KEY": str(ca.nodes["plant"].key),
           "HIL_LINK_ZENOH_TLS_MTLS": "false"}
    options = link_options(load_session(env=env))
    assert options["tls_ca"] == str(ca.ca) and options["tls_mtls"] is False
    assert "tls_ca" not in link_options(load_session(env={}))


def test_certificates_name_the_local_host_and_given_hosts(tmp_path: Path) -> None:
    from cryptography import x509

    made = make_session_ca(tmp_path, ["plant"], hosts=["rig.lab", "10.0.0.7"])
    cert = x509.load_pem_x509_certificate(made.nodes["plant"].cert.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {
        "127.0.0.1", "::1", "10.0.0.7"}
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "plant", "rig.lab"}
    assert made.nodes["plant"].key.stat().st_mode & 0o077 == 0
    assert not list(tmp_path.glob("ca*.key"))  # the CA's key is never written

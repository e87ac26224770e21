"""A throwaway certificate authority for one session's zenoh TLS links (`hil lab --tls`).

`make_session_ca(directory, nodes)` makes a CA and, for each node, a certificate and private
key signed by it, and writes them as PEM files:

    DIR/ca.pem                the CA's certificate (every node's `link.zenoh_tls_ca`)
    DIR/NODE.pem, NODE.key    the node's certificate and key (`zenoh_tls_cert`, `zenoh_tls_key`)

The CA's private key is never written: it lives only while the certificates are signed, so
nobody can mint another certificate for the session afterwards. Node certificates carry the
subject alternative names 127.0.0.1, ::1 and localhost, the node's own name and any extra
host names or IP addresses given, and are good both as a TLS server (a listening node) and a
TLS client (a connecting node, which with mTLS shows its certificate too). Keys are ECDSA
P-256, files mode 0600. docs/protocol.md ("Authentication") says what TLS protects and what
the frame HMAC protects.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from hil.core.errors import ConfigError

__all__ = ["NodeCert", "SessionCA", "make_session_ca"]

DEFAULT_HOSTS = ("127.0.0.1", "::1", "localhost")


@dataclass(frozen=True)
class NodeCert:
    """One node's files: its certificate and private key (PEM)."""

    cert: Path
    key: Path


@dataclass(frozen=True)
class SessionCA:
    """What `make_session_ca` wrote: the CA certificate and a `NodeCert` per node."""

    ca: Path
    nodes: dict[str, NodeCert]

    def link_settings(self, node: str, *, mtls: bool = True) -> dict[str, str]:
        """The [link] keys of `node`'s zenoh TLS, as environment variables for a child."""
        files = self.nodes[node]
        return {"HIL_LINK_ZENOH_TLS_CA": str(self.ca), "HIL_LINK_ZENOH_TLS_CERT": str(files.cert),
                "HIL_LINK_ZENOH_TLS_KEY": str(files.key),
                "HIL_LINK_ZENOH_TLS_MTLS": "true" if mtls else "false"}


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


def _names(hosts: Iterable[str]):
    from cryptography import x509

    seen: list[x509.GeneralName] = []
    for host in hosts:
        try:
            name: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
        except ValueError:
            name = x509.DNSName(host)
        if name not in seen:
            seen.append(name)
    return seen


def make_session_ca(directory: str | Path, nodes: Iterable[str], *,
                    hosts: Iterable[str] = (), days: float = 2.0,
                    name: str = "hil session CA") -> SessionCA:
    """Make a fresh CA and one certificate per node in `directory` (created; mode 0700).

    `hosts` are extra subject alternative names (host names or IP addresses) every node
    certificate carries, for nodes on other machines; 127.0.0.1, ::1 and localhost always.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as exc:  # a dependency of the project; a broken install
        raise ConfigError(f"TLS certificates need the 'cryptography' package ({exc})") from None
    nodes = list(nodes)
    if not nodes or len(set(nodes)) != len(nodes) or any(
            not n or not n.replace("-", "").replace("_", "").isalnum() for n in nodes):
        raise ConfigError(f"session CA: node names must be distinct plain words, got {nodes}")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                       critical=False)
        .sign(ca_key, hashes.SHA256()))
    ca_path = out / "ca.pem"
    _write(ca_path, ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)

    extra = list(hosts)
    written: dict[str, NodeCert] = {}
    for node in nodes:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, node)]))
            .issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(
                _names([*DEFAULT_HOSTS, node, *extra])), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
        files = NodeCert(out / f"{node}.pem", out / f"{node}.key")
        _write(files.cert, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(files.key, key.private_bytes(serialization.Encoding.PEM,
                                            serialization.PrivateFormat.PKCS8,
                                            serialization.NoEncryption()), 0o600)
        written[node] = files
    return SessionCA(ca_path, written)

"""The fleet's X.509 certificates, made with `cryptography.x509` (no ``openssl`` command).

A fleet CA (``ca.crt``, ``ca.key``) signs one leaf per identity
(``cert.pem``, ``key.pem``) with CN = the identity's name; routers' leaves
also serve TLS (serverAuth) for their addresses (subjectAltName). Keys are
EC P-256, PEM, unencrypted (zenoh reads them as files) and written 0600.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from whyte.core.errors import WhyteError

PRIVATE = 0o600
BACKDATE = datetime.timedelta(minutes=5)  # clocks of the machines differ a little


class FleetError(WhyteError, RuntimeError):
    """An output file of the fleet cannot be written, or its CA cannot be used."""


def make_ca(ca_dir: Path, common_name: str, days: int) -> None:
    """A self-signed CA certificate and its key in `ca_dir` (``ca.crt``, ``ca.key``)."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(common_name)
    usage = _key_usage(key_cert_sign=True, crl_sign=True)
    cert = (
        _builder(name, name, key.public_key(), days)
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_key(ca_dir / "ca.key", key)
    (ca_dir / "ca.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_leaf(
    directory: Path, ca_dir: Path, name: str, server_hosts: Sequence[str], days: int
) -> None:
    """cert.pem/key.pem with CN = name; routers also get serverAuth and their addresses."""
    ca_cert, ca_key = _load_ca(ca_dir)
    key = ec.generate_private_key(ec.SECP256R1())
    purposes = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if server_hosts:
        purposes.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    builder = (
        _builder(_name(name), ca_cert.subject, key.public_key(), days)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(digital_signature=True), critical=True)
        .add_extension(x509.ExtendedKeyUsage(purposes), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_cert.public_key()),
            critical=False,
        )
    )
    if server_hosts:
        builder = builder.add_extension(san_of(server_hosts), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    _write_key(directory / "key.pem", key)
    (directory / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def san_of(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    """subjectAltName entries for a router's addresses (IP or DNS), each once."""
    entries: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            entries.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(entries)


def _load_ca(ca_dir: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The fleet CA kept in OUT (a file there may be damaged or foreign: checked)."""
    try:
        cert = x509.load_pem_x509_certificate((ca_dir / "ca.crt").read_bytes())
        key = serialization.load_pem_private_key((ca_dir / "ca.key").read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise FleetError(f"{ca_dir}: the fleet CA cannot be read ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or key.public_key() != cert.public_key():
        raise FleetError(f"{ca_dir}: ca.key is not the EC key of ca.crt")
    return cert, key


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _builder(
    subject: x509.Name, issuer: x509.Name, public_key: ec.EllipticCurvePublicKey, days: int
) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE)
        .not_valid_after(now + datetime.timedelta(days=days))
    )


def _key_usage(**granted: bool) -> x509.KeyUsage:
    flags = dict.fromkeys(
        (
            "digital_signature",
            "content_commitment",
            "key_encipherment",
            "data_encipherment",
            "key_agreement",
            "key_cert_sign",
            "crl_sign",
            "encipher_only",
            "decipher_only",
        ),
        False,
    )
    return x509.KeyUsage(**{**flags, **granted})


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """The key as unencrypted PKCS#8 PEM, created 0600 (never readable by others)."""
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE)
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
    os.chmod(path, PRIVATE)

"""A small private PKI for the zenoh fabric: one CA, one certificate per router and service.

Every link of the fabric is TLS with both ends authenticated (mutual TLS):
routers present a server certificate for their addresses, every service a
client certificate whose common name is its *role* (``ingest``,
``deconflict``, ``station-<id>``, ``link-<drone>``, ...). The routers' access
control (:mod:`services.common.acl`) matches those names, so the certificate
is what decides what a process may publish.

Keys are EC P-256; certificates carry both serverAuth and clientAuth (a
router is a server to its clients and a client of the routers it links to).
``dacm certs`` (and ``deploy/tls/make-certs.sh``) call :func:`make_fabric`.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_NAME = "dacm-fabric-ca"


@dataclass(frozen=True)
class Issued:
    """Where one certificate and its key were written."""

    name: str
    cert: Path
    key: Path


def _name(common: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "dacm"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # private keys: owner only
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _load(out: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), password=None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    return cert, key


def make_ca(out: Path, days: int = 3650, name: str = CA_NAME) -> Issued:
    """A new CA in ``out/ca.pem`` and ``out/ca.key`` (kept off the hosts in production)."""
    out.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(_name(name))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / "ca.key", key)
    return Issued(name, out / "ca.pem", out / "ca.key")


def issue(out: Path, common_name: str, hosts: list[str] | None = None, days: int = 825,
          ca: tuple[x509.Certificate, ec.EllipticCurvePrivateKey] | None = None) -> Issued:
    """A certificate for ``common_name`` signed by the CA in ``out``: ``out/<cn>.pem``, ``out/<cn>.key``.

    ``hosts``: DNS names and IP addresses it may serve (routers); the common
    name is always among the DNS names, so a client may verify it too.
    """
    ca_cert, ca_key = ca or _load(out)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    alt: list[x509.GeneralName] = [x509.DNSName(common_name)]
    for h in hosts or []:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    cert_path, key_path = out / f"{common_name}.pem", out / f"{common_name}.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(key_path, key)
    return Issued(common_name, cert_path, key_path)


def make_fabric(out: Path, routers: dict[str, list[str]], services: list[str]) -> list[Issued]:
    """A CA (made when ``out`` has none), a certificate per router (``router-<site>`` with its
    addresses) and per service role."""
    if not (out / "ca.pem").exists():
        make_ca(out)
    ca = _load(out)
    issued = [issue(out, f"router-{site}", hosts, ca=ca) for site, hosts in routers.items()]
    issued += [issue(out, role, ca=ca) for role in services]
    return issued


def common_name(cert_path: Path) -> str:
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)

"""Create a deployment's certificates: a small CA and one certificate per identity.

Every inter-host link runs Zenoh's TLS with mutual authentication; the router's
access-control rules are keyed by each certificate's common name (CN), which is
the service's identity: ``station``, ``robot``, ``policy``, ``recorder``, ``ui``
and ``router`` (docs/deploy.md, "Security")::

    tripilot certs --out /etc/tripilot/certs                        # CA + the six default identities
    tripilot certs --out certs --name router=router.lab,10.0.0.2     # a router reachable by those names
    tripilot certs --out certs --name router-ops=ops.example.org     # add an identity later (reuses the CA)

Files: ``ca.pem`` (give it to every host), ``ca.key`` (keep it off the hosts),
and ``<name>.pem`` + ``<name>.key`` per identity (copy only to the host that
runs it). Keys are written 0600. A router's certificate must name the host
names or addresses clients connect to (after ``=``); clients check it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tripilot.shared.errors import ConfigError

if TYPE_CHECKING:  # cryptography is imported where used: only this command needs it (the `security` extra)
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

log = logging.getLogger(__name__)

DEFAULT_NAMES = ("router", "robot", "station", "policy", "recorder", "ui")
CA_DAYS = 3650  # the CA outlives its host certificates; rotating it means re-issuing everything
HOST_DAYS = 397  # host certificates: about a year (the CA/Browser forum's ceiling), renewed with this command


@dataclass(frozen=True)
class Identity:
    """One certificate to issue: its CN and the DNS names / IP addresses it is valid for."""

    name: str
    hosts: tuple[str, ...] = ()

    @staticmethod
    def parse(text: str) -> Identity:
        name, _, rest = text.partition("=")
        name = name.strip()
        if not name or not all(c.isalnum() or c in "-_." for c in name):
            raise ConfigError(f"identity {text!r}: the name must be letters, digits, '-', '_' or '.'")
        hosts = tuple(h.strip() for h in rest.split(",") if h.strip())
        return Identity(name, hosts)


def _write_private(path: Path, data: bytes) -> None:
    """Create a file readable by its owner only (0600), whatever the umask."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def _write_public(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    path.chmod(0o644)


def _new_key() -> ec.EllipticCurvePrivateKey:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def load_or_create_ca(
    out: Path, *, days: int = CA_DAYS, org: str = "TriPilot-FF deployment"
) -> tuple[x509.Certificate, Any]:
    """The CA in ``out`` (ca.pem + ca.key), created if absent."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import NameOID

    cert_path, key_path = out / "ca.pem", out / "ca.key"
    if cert_path.exists() != key_path.exists():
        raise ConfigError(f"{out}: found only one of ca.pem and ca.key; restore the other or remove both")
    if cert_path.exists():
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        log.info("certs: using the existing CA %s", cert_path)
        return cert, key
    key = _new_key()
    name = x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, org), x509.NameAttribute(NameOID.COMMON_NAME, "tripilot-ca")]
    )
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    out.mkdir(parents=True, exist_ok=True)
    _write_private(key_path, _pem_key(key))
    _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    log.info("certs: created CA %s (valid %d days); keep ca.key off the hosts", cert_path, days)
    return cert, key


def issue(out: Path, ident: Identity, ca_cert: x509.Certificate, ca_key: Any, *, days: int = HOST_DAYS) -> Path:
    """Write ``<name>.pem`` and ``<name>.key`` for one identity; returns the certificate path."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _new_key()
    sans: list[x509.GeneralName] = [x509.DNSName(ident.name)]
    for host in ident.hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ident.name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_private(out / f"{ident.name}.key", _pem_key(key))
    cert_path = out / f"{ident.name}.pem"
    _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    return cert_path


def create(
    out: Path, names: list[Identity], *, days: int = HOST_DAYS, ca_days: int = CA_DAYS, force: bool = False
) -> list[Path]:
    """Create (or reuse) the CA in ``out`` and issue every identity; refuses to overwrite unless ``force``."""
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    existing = [i.name for i in names if (out / f"{i.name}.pem").exists() or (out / f"{i.name}.key").exists()]
    if existing and not force:
        raise ConfigError(f"{out}: certificates for {', '.join(existing)} exist already; pass --force to re-issue them")
    ca_cert, ca_key = load_or_create_ca(out, days=ca_days)
    paths = []
    for ident in names:
        paths.append(issue(out, ident, ca_cert, ca_key, days=days))
        log.info(
            "certs: issued %s (CN=%s%s, valid %d days)",
            paths[-1],
            ident.name,
            f", hosts {', '.join(ident.hosts)}" if ident.hosts else "",
            days,
        )
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="DIR", required=True, help="directory for ca.pem/ca.key and the certificates")
    p.add_argument(
        "--name",
        metavar="CN[=HOST,...]",
        action="append",
        default=None,
        help="an identity to issue, with the DNS names/IPs it serves on (repeatable; "
        f"default: {', '.join(DEFAULT_NAMES)})",
    )
    p.add_argument("--days", type=int, default=HOST_DAYS, help=f"lifetime of each certificate (default {HOST_DAYS})")
    p.add_argument("--ca-days", type=int, default=CA_DAYS, help=f"lifetime of a new CA (default {CA_DAYS})")
    p.add_argument("--force", action="store_true", help="re-issue identities whose files exist already")


def run(args: argparse.Namespace) -> int:
    from tripilot.shared.runtime import setup_logging

    setup_logging("INFO")
    try:
        import cryptography  # noqa: F401
    except ImportError:
        raise ConfigError(
            "tripilot certs needs the cryptography package: pip install 'tripilot-ff[security]'"
        ) from None
    if args.days < 1 or args.ca_days < args.days:
        raise ConfigError("--days must be at least 1 and --ca-days at least --days")
    names = [Identity.parse(t) for t in (args.name or DEFAULT_NAMES)]
    create(Path(args.out), names, days=args.days, ca_days=args.ca_days, force=args.force)
    print(f"wrote {len(names)} certificate(s) to {args.out}; copy ca.pem and each host's own <name>.pem/.key to it")
    return 0

"""Certificates for mutual TLS on the robot's Zenoh network: a CA, the service, operators, viewers.

``vscbf certs init DIR`` writes (PEM, keys mode 0600):

- ``ca.pem`` / ``ca.key``: the certificate authority (keep ``ca.key`` off the robot PC);
- ``service.pem`` / ``service.key``: the service (common name ``vscbf-service``, also
  valid as a TLS server for the addresses given with ``--san``);
- ``operator-<name>.pem`` / ``.key``: one per operator (common name ``operator-<name>``):
  may command (``telemetry.operator_identities``);
- ``viewer-<name>.pem`` / ``.key``: read-only dashboards (common name ``viewer-<name>``).

Every peer presents its certificate (mutual TLS); the service's Zenoh access control
admits each by the certificate's common name, an identity a peer cannot choose.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Sequence
from pathlib import Path

__all__ = ["SERVICE_CN", "common_name", "init_certs", "issue", "peer_zenoh_config"]

#: the common name of the service's certificate
SERVICE_CN = "vscbf-service"
_DAYS = 825


def _key():  # type: ignore[no-untyped-def]
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _write(path: Path, data: bytes, private: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def _pem_key(key) -> bytes:  # type: ignore[no-untyped-def]
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _ca(directory: Path):  # type: ignore[no-untyped-def]
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import NameOID

    cert_path, key_path = directory / "ca.pem", directory / "ca.key"
    if cert_path.exists() and key_path.exists():
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), None)
        return cert, key
    key = _key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "vscbf-ca")])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=3650))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .sign(key, hashes.SHA256())
    )
    _write(key_path, _pem_key(key), True)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), False)
    return cert, key


def issue(directory: str | Path, stem: str, cn: str, sans: Sequence[str] = (), *,
          server: bool = False) -> tuple[Path, Path]:
    """A certificate ``<stem>.pem`` and key ``<stem>.key`` for common name ``cn``, signed by DIR's CA.

    ``server``: also a TLS server (the service), valid for ``sans`` (DNS names or IP
    addresses) and localhost; otherwise a client certificate only (operators, viewers):
    no peer can pose as the service to a dashboard that verifies the name. The CA is
    made first if DIR has none.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory = Path(directory)
    ca_cert, ca_key = _ca(directory)
    key = _key()
    alt: list[x509.GeneralName] = []
    for san in ((*sans, "localhost", "127.0.0.1") if server else ()):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(san)))
        except ValueError:
            alt.append(x509.DNSName(san))
    alt = list(dict.fromkeys(alt))
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
    )
    if alt:
        builder = builder.add_extension(x509.SubjectAlternativeName(alt), critical=False)
    usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if server \
        else [ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False).sign(ca_key, hashes.SHA256())
    key_path, cert_path = directory / f"{stem}.key", directory / f"{stem}.pem"
    _write(key_path, _pem_key(key), True)
    _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), False)
    return cert_path, key_path


def peer_zenoh_config(directory: str | Path, stem: str, connect: Sequence[str] = ("tls/localhost:7447",),
                      *, mode: str = "client") -> dict[str, object]:
    """A dashboard's Zenoh configuration with ``<stem>``'s certificate (mutual TLS, no listening).

    ``connect``: the service's endpoints (``tls/<robot PC's address>:7447``; the address
    must be one the service's certificate is valid for, ``--san``).
    """
    directory = Path(directory).resolve()
    return {
        "mode": mode,
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(directory / "ca.pem"),
            "enable_mtls": True,
            "connect_certificate": str(directory / f"{stem}.pem"),
            "connect_private_key": str(directory / f"{stem}.key"),
            "verify_name_on_connect": True,
        }}},
    }


def init_certs(directory: str | Path, *, operators: Sequence[str] = ("operator",),
               viewers: Sequence[str] = ("viewer",), sans: Sequence[str] = (),
               connect: Sequence[str] = ("tls/localhost:7447",)) -> dict[str, Path]:
    """The CA, the service's certificate and one per operator and viewer; the files by role.

    Each operator and viewer also gets ``zenoh-<stem>.json5``, a dashboard configuration
    (``vscbf dashboard --zenoh-config``) that connects to ``connect`` with that certificate.
    """
    directory = Path(directory)
    out: dict[str, Path] = {"ca": directory / "ca.pem"}
    out["service"], _ = issue(directory, "service", SERVICE_CN, sans, server=True)
    stems = [f"operator-{name}" for name in operators] + [f"viewer-{name}" for name in viewers]
    for stem in stems:
        out[stem], _ = issue(directory, stem, stem)
        conf = directory / f"zenoh-{stem}.json5"
        text = json.dumps(peer_zenoh_config(directory, stem, connect), indent=2) + "\n"
        _write(conf, text.encode(), False)
        out[f"zenoh-{stem}"] = conf
    return out


def common_name(cert_file: str | Path) -> str:
    """The common name of a PEM certificate (ValueError if it has none)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise ValueError(f"{cert_file}: the certificate has no common name")
    return str(names[0].value)

"""Mutual TLS for tests: certificates by ``vscbf certs init`` and sessions that use them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import zenoh

from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.telemetry.certs import init_certs

__all__ = ["OPERATOR", "make_certs", "tls_session", "tls_telemetry"]

#: the operator's identity (certificate common name) in every test's certificates
OPERATOR = "operator-alice"


def make_certs(directory: Path) -> Path:
    """A CA, the service, operator-alice, viewer-bob and viewer-eve in ``directory``."""
    init_certs(directory, operators=("alice",), viewers=("bob", "eve"))
    return directory


def tls_telemetry(certs: Path, port: int, **overrides: Any) -> TelemetryConfig:
    """The service's telemetry on tls/127.0.0.1:``port`` with the service's certificate."""
    return TelemetryConfig(listen=(f"tls/127.0.0.1:{port}",), tls_root_ca=str(certs / "ca.pem"),
                           tls_certificate=str(certs / "service.pem"),
                           tls_private_key=str(certs / "service.key"), **overrides)


def tls_conf(certs: Path, port: int, stem: str | None, *, zid: str | None = None,
             mode: str = "client") -> dict[str, Any]:
    """A Zenoh configuration connecting with ``stem``'s certificate (None: no client certificate)."""
    tls: dict[str, Any] = {"root_ca_certificate": str(certs / "ca.pem"), "verify_name_on_connect": True}
    if stem is not None:
        tls.update(enable_mtls=True, connect_certificate=str(certs / f"{stem}.pem"),
                   connect_private_key=str(certs / f"{stem}.key"))
    conf: dict[str, Any] = {"mode": mode, "connect": {"endpoints": [f"tls/localhost:{port}"]},
                            "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
                            "transport": {"link": {"tls": tls}}}
    if zid is not None:
        conf["id"] = zid
    return conf


def tls_session(certs: Path, port: int, stem: str | None, *, zid: str | None = None,
                mode: str = "client") -> zenoh.Session:
    """A session connecting with ``stem``'s certificate (see :func:`tls_conf`)."""
    return zenoh.open(zenoh.Config.from_json5(json.dumps(tls_conf(certs, port, stem, zid=zid, mode=mode))))


_SHARED: list[Path] = []


def shared_certs() -> Path:
    """One set of certificates for the whole test session (made on first use)."""
    if not _SHARED:
        import atexit
        import shutil
        import tempfile

        directory = Path(tempfile.mkdtemp(prefix="vscbf-certs-"))
        atexit.register(shutil.rmtree, directory, True)
        _SHARED.append(make_certs(directory))
    return _SHARED[0]


def dashboard_zenoh_file(certs: Path, stem: str) -> Path:
    """The dashboard configuration ``vscbf certs init`` wrote for ``stem`` (zenoh-<stem>.json5)."""
    return certs / f"zenoh-{stem}.json5"

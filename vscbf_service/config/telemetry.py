"""The ``[telemetry]`` section: the Zenoh session, the streams and the commands.

The schema only; :mod:`vscbf_service.telemetry` turns it into a Zenoh configuration
(:func:`vscbf_service.telemetry.access.zenoh_config`) and a session.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from vscbf_service.errors import ConfigError
from vscbf_service.jsonable import jsonable

__all__ = ["TelemetryConfig", "endpoint_host", "is_loopback_endpoint", "valid_identity"]

_MODES = ("peer", "client", "router")
_OVERFLOW = ("drop_oldest", "drop_newest")
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
#: an identity: a certificate common name or a user name, and one key-expression chunk
#: (its command key is vscbf/<robot>/cmd/<identity>): no wildcards, no spaces, no "/",
#: not starting with "@" (a verbatim chunk, which the service's cmd/* would not match)
_IDENTITY = re.compile(r"^[A-Za-z0-9_.-][A-Za-z0-9_.@-]{0,63}$")
#: link protocols that authenticate and encrypt (with certificates)
_TLS_PROTOCOLS = ("tls", "quic")
_TLS_KEYS = ("tls_root_ca", "tls_certificate", "tls_private_key")


def endpoint_host(endpoint: str) -> tuple[str, str]:
    """The protocol and the host of a Zenoh endpoint (``tcp/[::1]:7447#iface=lo`` -> tcp, ::1)."""
    proto, _, rest = endpoint.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return proto, rest[1:].split("]", 1)[0]
    return proto, rest.rsplit(":", 1)[0] if ":" in rest else rest


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether an endpoint only listens on this machine (loopback, or a Unix socket)."""
    proto, host = endpoint_host(endpoint)
    if proto.startswith("unixsock") or proto in ("unixpipe", "vsock"):
        return proto != "vsock"
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name, an interface wildcard: assume it reaches the network
        return False



def valid_identity(identity: str) -> bool:
    """Whether ``identity`` can be an operator's: one key-expression chunk.

    1 to 64 of letters, digits, ``_ . @ -``, not starting with ``@``: its commands go on
    ``vscbf/<robot>/cmd/<identity>``.
    """
    return bool(_IDENTITY.match(identity))


def _problem(v: Mapping[str, Any]) -> tuple[str, str] | None:
    """The first invalid field of a telemetry section and why, or None (values well typed)."""
    if not _CHUNK.match(v["robot"]):
        return "robot", f"must be one key-expression chunk (letters, digits, _ . -), got {v['robot']!r}"
    if v["mode"] not in _MODES:
        return "mode", f"must be one of {', '.join(_MODES)}, got {v['mode']!r}"
    for name in ("listen", "connect"):
        for endpoint in v[name]:
            if not _ENDPOINT.match(endpoint):
                return name, f"endpoint must look like tcp/127.0.0.1:7447, got {endpoint!r}"
    if v["mode"] == "client" and not v["connect"]:
        return "connect", "client mode needs at least one endpoint to connect to"
    if v["mode"] != "client" and not v["listen"] and not v["connect"]:
        return "listen", "needs an endpoint to listen on (or one to connect to)"
    if not (math.isfinite(v["image_max_hz"]) and v["image_max_hz"] > 0):
        return "image_max_hz", f"must be finite and > 0 Hz, got {v['image_max_hz']}"
    if v["queue_size"] < 1:
        return "queue_size", f"must be >= 1, got {v['queue_size']}"
    if v["overflow"] not in _OVERFLOW:
        return "overflow", f"must be one of {', '.join(_OVERFLOW)}, got {v['overflow']!r}"
    for identity in v["operator_identities"]:
        if not valid_identity(identity):
            return ("operator_identities", "an identity is a certificate common name or a user name, "
                    "and one key-expression chunk (its commands go on vscbf/<robot>/cmd/<identity>): "
                    f"1 to 64 of letters, digits, _ . @ -, not starting with @, got {identity!r}")
    tls_given = [k for k in _TLS_KEYS if v[k]]
    if tls_given and len(tls_given) != len(_TLS_KEYS):
        missing = next(k for k in _TLS_KEYS if not v[k])
        return missing, f"mutual TLS needs all of {', '.join('telemetry.' + k for k in _TLS_KEYS)}"
    tls = bool(tls_given) or bool(v["zenoh_config"])
    if tls_given:
        for name in ("listen", "connect"):
            for endpoint in v[name]:
                if endpoint_host(endpoint)[0] not in _TLS_PROTOCOLS:
                    return name, f"with telemetry.tls_* every endpoint is tls/..., got {endpoint!r}"
    if v["mode"] != "client":
        for endpoint in v["listen"]:
            if is_loopback_endpoint(endpoint):
                continue
            if endpoint_host(endpoint)[0] not in _TLS_PROTOCOLS or not tls:
                return ("listen", f"{endpoint!r} listens beyond this machine without TLS: use "
                        "tls/<address>:<port> with telemetry.tls_root_ca, tls_certificate and "
                        "tls_private_key (vscbf certs init), or listen on 127.0.0.1")
    if v["commands_enabled"]:
        if not v["operator_identities"]:
            return ("operator_identities", "commands_enabled needs the identities (certificate common "
                    "names or user names) of the operators allowed to command")
        if not tls:
            return ("commands_enabled", "commands need authenticated operators: set telemetry.tls_* "
                    "(mutual TLS, vscbf certs init) or telemetry.zenoh_config (TLS or user/password)")
    if not (math.isfinite(v["close_timeout_s"]) and v["close_timeout_s"] > 0):
        return "close_timeout_s", f"must be finite and > 0 s, got {v['close_timeout_s']}"
    return None


@dataclass(frozen=True)
class TelemetryConfig:
    """The ``[telemetry]`` section: the Zenoh session, the streams and the commands."""

    #: robot name, the second chunk of every key expression (vscbf/<robot>/...)
    robot: str = "ur3"
    #: Zenoh mode of the service's session: peer (monitors connect to it), client or router
    mode: Literal["peer", "client", "router"] = "peer"
    #: endpoints to listen on, "<proto>/<address>" (not used in client mode)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    #: endpoints to connect to (routers or peers)
    connect: tuple[str, ...] = ()
    #: UDP multicast scouting; off by default (it fails in containers and leaks onto LANs)
    multicast_scouting: bool = False
    #: highest rate of the image stream [Hz]
    image_max_hz: float = 5.0
    #: capacity of the state and the event queues [messages]
    queue_size: int = 64
    #: which message a full queue gives up: the oldest (keeps the stream fresh) or the newest
    overflow: Literal["drop_oldest", "drop_newest"] = "drop_oldest"
    #: subscribe to vscbf/<robot>/cmd/<identity> (pause, resume, stop, start), and record
    #: puts on the plain vscbf/<robot>/cmd as refused (unauthenticated)
    commands_enabled: bool = False
    #: the operators: certificate common names (mutual TLS) or user names (user/password);
    #: each may put on vscbf/<robot>/cmd/<its identity> only, enforced by Zenoh access
    #: control; never served to peers
    operator_identities: tuple[str, ...] = ()
    #: the CA certificate (PEM) that signed every peer's certificate: mutual TLS on; a
    #: relative path is relative to the configuration file
    tls_root_ca: str = ""
    #: the service's certificate (PEM, common name vscbf-service), as TLS server and client
    tls_certificate: str = ""
    #: the service's private key (PEM)
    tls_private_key: str = ""
    #: a Zenoh JSON5 configuration file for what this table does not set (e.g. transport:
    #: TLS, user/password); mode, endpoints, scouting and access control stay this table's
    zenoh_config: str = ""
    #: how long close() waits for the session to be undeclared and closed [s]
    close_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        problem = _problem({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})
        if problem is not None:
            raise ConfigError(problem[1], key=f"telemetry.{problem[0]}")

    @classmethod
    def from_mapping(
        cls, data: Mapping[str, Any], *, file: str | Path | None = None, section: str = "telemetry"
    ) -> TelemetryConfig:
        """Validate a parsed ``[telemetry]`` table; errors name ``<section>.<key>`` and ``file``.

        Lists may be given as lists or tuples; unknown keys are refused.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"must be a table, got {type(data).__name__}", file=file, key=section)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if "allowed_command_peers" in data:
            raise ConfigError("Zenoh IDs are not identities (any peer can claim one) and are no longer "
                              "accepted: list certificate common names or user names in "
                              "telemetry.operator_identities",
                              file=file, key=f"{section}.allowed_command_peers")
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(
                f"unknown key(s) {', '.join(unknown)}; known: {', '.join(fields)}",
                file=file, key=f"{section}.{unknown[0]}",
            )
        values: dict[str, Any] = {}
        for name, value in data.items():
            key = f"{section}.{name}"
            default = fields[name].default
            if isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ConfigError(f"must be true or false, got {value!r}", file=file, key=key)
            elif isinstance(default, float):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ConfigError(f"must be a number, got {value!r}", file=file, key=key)
                value = float(value)
            elif isinstance(default, int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(f"must be an integer, got {value!r}", file=file, key=key)
            elif isinstance(default, tuple):
                if (isinstance(value, str) or not isinstance(value, Sequence)
                        or not all(isinstance(v, str) for v in value)):
                    raise ConfigError(f"must be a list of strings, got {value!r}", file=file, key=key)
                value = tuple(value)
            elif not isinstance(value, str):
                raise ConfigError(f"must be a string, got {value!r}", file=file, key=key)
            values[name] = value
        base = Path(file).parent if file is not None else None
        for name in (*_TLS_KEYS, "zenoh_config"):
            if values.get(name) and base is not None and not Path(values[name]).is_absolute():
                values[name] = str(base / values[name])
        problem = _problem({name: values.get(name, f.default) for name, f in fields.items()})
        if problem is not None:
            raise ConfigError(problem[1], file=file, key=f"{section}.{problem[0]}")
        return cls(**values)

    def key(self, leaf: str) -> str:
        """The key expression ``vscbf/<robot>/<leaf>``."""
        return f"vscbf/{self.robot}/{leaf}"

    @property
    def tls(self) -> bool:
        """Whether the session uses mutual TLS from this table's tls_* keys."""
        return bool(self.tls_root_ca)

    def files(self) -> dict[str, str]:
        """The files this table names, by key (``telemetry.tls_root_ca``: path)."""
        return {f"telemetry.{k}": getattr(self, k) for k in (*_TLS_KEYS, "zenoh_config") if getattr(self, k)}

    def as_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON-able values."""
        return {f.name: jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def public_dict(self) -> dict[str, Any]:
        """What peers may be told: everything but the operators and the file paths."""
        hidden = {"operator_identities", *_TLS_KEYS, "zenoh_config"}
        return {k: v for k, v in self.as_dict().items() if k not in hidden}

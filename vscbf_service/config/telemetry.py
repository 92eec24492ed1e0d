"""The ``[telemetry]`` section: the Zenoh session, the streams and the commands.

The schema only; :mod:`vscbf_service.telemetry` turns it into a Zenoh configuration
(:func:`vscbf_service.telemetry.access.zenoh_config`) and a session.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from vscbf_service.errors import ConfigError
from vscbf_service.jsonable import jsonable

__all__ = ["TelemetryConfig"]

_MODES = ("peer", "client", "router")
_OVERFLOW = ("drop_oldest", "drop_newest")
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
# Zenoh IDs: lowercase hex, at most 128 bits, no leading zero (zenoh refuses it).
_ZID = re.compile(r"^[1-9a-f][0-9a-f]{0,31}$")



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
    for zid in v["allowed_command_peers"]:
        if not _ZID.match(zid):
            return ("allowed_command_peers",
                    f"a Zenoh ID is 1 to 32 lowercase hex digits without a leading 0, got {zid!r}")
    if v["commands_enabled"] and not v["allowed_command_peers"]:
        return "allowed_command_peers", "commands_enabled needs the Zenoh IDs of the peers allowed to command"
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
    #: subscribe to vscbf/<robot>/cmd (pause, resume, stop)
    commands_enabled: bool = False
    #: Zenoh IDs (hex) of the peers allowed to put commands, enforced by Zenoh access control
    allowed_command_peers: tuple[str, ...] = ()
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
        problem = _problem({name: values.get(name, f.default) for name, f in fields.items()})
        if problem is not None:
            raise ConfigError(problem[1], file=file, key=f"{section}.{problem[0]}")
        return cls(**values)

    def key(self, leaf: str) -> str:
        """The key expression ``vscbf/<robot>/<leaf>``."""
        return f"vscbf/{self.robot}/{leaf}"

    def as_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON-able values."""
        return {f.name: jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

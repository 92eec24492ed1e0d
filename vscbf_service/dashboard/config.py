"""The dashboard's settings: how it joins the robot's Zenoh network and what it serves."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from vscbf_service.dashboard.fleet import FleetLimits
from vscbf_service.dashboard.messages import valid_robot_name
from vscbf_service.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

__all__ = ["DEFAULT_CONNECT", "DashboardConfig"]

#: where the service listens by default (TelemetryConfig.listen)
DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
# Zenoh IDs: lowercase hex, <= 128 bits, no leading 0 (a name, never an identity).
_ZID = re.compile(r"^[1-9a-f][0-9a-f]{0,31}$")


@dataclass(frozen=True)
class DashboardConfig:
    """How the dashboard joins Zenoh (``mode``, ``connect``, ``listen``, ``zid``) and serves HTTP."""

    #: endpoints to connect to (the robot PC's service, or a router); None: those of
    #: ``zenoh_config_file``, or :data:`DEFAULT_CONNECT` without a file
    connect: tuple[str, ...] | None = None
    #: endpoints to listen on (peer mode only)
    listen: tuple[str, ...] = ()
    #: Zenoh mode of the dashboard's session. A peer also discovers robots whose access
    #: control is on (their liveliness tokens reach peers); a client finds those only
    #: when they are named in ``robots``. None: the file's (``zenoh_config_file``)
    mode: Literal["client", "peer"] | None = "peer"
    #: robots to watch from the start, besides those discovered (vscbf/<robot>/...)
    robots: tuple[str, ...] = ()
    #: the session's Zenoh ID (lowercase hex); None: random. Not an identity: commands are
    #: admitted by the certificate's common name or the user name (the service's operator_identities)
    zid: str | None = None
    #: a Zenoh json5 config to start from (e.g. deploy/zenoh-dashboard.json5)
    zenoh_config_file: Path | None = None
    #: address the web page is served on (keep it on loopback: the page can send commands)
    host: str = "127.0.0.1"
    #: HTTP port; 0 picks a free one
    port: int = 8080
    #: never send commands, whatever the service allows
    read_only: bool = False
    #: how often the page asks for news [s] (0.04 s: 25 Hz)
    poll_period_s: float = 0.04
    #: how often each robot's status queryable is asked [s]
    status_period_s: float = 1.0
    #: how long one attempt to open the Zenoh session may take before it is retried [s]
    open_timeout_s: float = 1.0
    #: histories and staleness
    limits: FleetLimits = field(default_factory=FleetLimits)

    def __post_init__(self) -> None:
        for name in ("connect", "listen"):
            for endpoint in getattr(self, name) or ():
                if not _ENDPOINT.match(endpoint):
                    raise ConfigError(f"endpoint must look like tcp/127.0.0.1:7447, got {endpoint!r}",
                                      key=f"dashboard.{name}")
        for robot in self.robots:
            if not valid_robot_name(robot):
                raise ConfigError(f"a robot name is one key-expression chunk (letters, digits, _ . -), "
                                  f"got {robot!r}", key="dashboard.robots")
        if self.mode not in ("client", "peer", None):
            raise ConfigError(f"must be client or peer, got {self.mode!r}", key="dashboard.mode")
        if self.mode == "client" and self.listen:
            raise ConfigError("a client does not listen; use mode peer", key="dashboard.listen")
        if self.zid is not None and not _ZID.match(self.zid):
            raise ConfigError(f"a Zenoh ID is 1 to 32 lowercase hex digits without a leading 0, "
                              f"got {self.zid!r}", key="dashboard.zid")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"must be 0 to 65535, got {self.port}", key="dashboard.port")
        for name in ("poll_period_s", "status_period_s", "open_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"must be finite and > 0 s, got {value}", key=f"dashboard.{name}")
        if self.poll_period_s > 0.1:
            raise ConfigError(f"the page must update at >= 10 Hz: at most 0.1 s, got {self.poll_period_s}",
                              key="dashboard.poll_period_s")
        if self.zenoh_config_file is not None and not Path(self.zenoh_config_file).is_file():
            raise ConfigError("no such file", file=self.zenoh_config_file, key="dashboard.zenoh_config_file")

    @property
    def endpoints(self) -> tuple[str, ...]:
        """The endpoints the session connects to (as overridden; the file's are not read here)."""
        if self.connect is not None:
            return self.connect
        return () if self.zenoh_config_file is not None else DEFAULT_CONNECT

    def zenoh_overrides(self) -> dict[str, Any]:
        """The Zenoh config paths this configuration sets, over the file's (json5 values)."""
        out: dict[str, Any] = {} if self.mode is None else {"mode": self.mode}
        if self.connect is not None or self.zenoh_config_file is None:
            out["connect/endpoints"] = list(self.endpoints)
        if self.zenoh_config_file is None:
            out["scouting/multicast/enabled"] = False
        if self.mode == "client":
            # A client's open waits for its first connection: bounded here, retried by the link.
            out["connect/timeout_ms"] = round(self.open_timeout_s * 1000)
            out["connect/exit_on_failure"] = True
        if self.mode == "peer" and (self.listen or self.zenoh_config_file is None):
            # Zenoh's default for a peer is to listen on every interface: only if asked.
            out["listen/endpoints"] = list(self.listen)
        if self.zid is not None:
            out["id"] = self.zid
        return out

    def zenoh_config(self) -> zenoh.Config:
        """The dashboard session's :class:`zenoh.Config` (``ConfigError`` if it cannot be built).

        The dashboard listens only where it is told (``listen``, or the file's
        ``listen/endpoints``): a file without them, in peer mode, gets none, not Zenoh's
        default of every interface.
        """
        import zenoh

        try:
            conf = (zenoh.Config.from_file(str(self.zenoh_config_file)) if self.zenoh_config_file
                    else zenoh.Config())
            for path, value in self.zenoh_overrides().items():
                conf.insert_json5(path, json.dumps(value))
            if self.mode is None and json.loads(conf.get_json("mode")) == "client":
                conf.insert_json5("connect/timeout_ms", json.dumps(round(self.open_timeout_s * 1000)))
                conf.insert_json5("connect/exit_on_failure", "true")
            if not self.listen and not isinstance(json.loads(conf.get_json("listen/endpoints")), list):
                conf.insert_json5("listen/endpoints", "[]")  # Zenoh's per-mode default: every interface
        except Exception as error:  # zenoh's own error type
            raise ConfigError(f"cannot build the Zenoh config: {error}",
                              file=self.zenoh_config_file, key="dashboard") from error
        return conf

    def identity(self) -> str:
        """Who this dashboard is to the service: its certificate's common name, or its user name.

        Read from ``zenoh_config_file`` (``transport/link/tls/connect_certificate`` or
        ``transport/auth/usrpwd/user``); empty without one. Sent with each command for the
        service's audit; what admits the command is the service's access control.
        """
        if self.zenoh_config_file is None:
            return ""
        import zenoh

        try:
            conf = zenoh.Config.from_file(str(self.zenoh_config_file))
            cert = json.loads(conf.get_json("transport/link/tls/connect_certificate"))
            user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
        except Exception:  # zenoh's own error type; zenoh_config() reports it
            return ""
        if cert:
            from vscbf_service.telemetry.certs import common_name

            try:
                return common_name(cert)
            except (OSError, ValueError):
                return ""
        return str(user or "")

    def as_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON-able values (what the page is told)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, FleetLimits):
                value = dataclasses.asdict(value)
            elif isinstance(value, tuple):
                value = list(value)
            elif isinstance(value, Path):
                value = str(value)
            out[f.name] = value
        return out

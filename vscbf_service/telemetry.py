"""Telemetry over Zenoh: state, image and event streams, liveliness, queryables, commands.

Key expressions, with ``<robot>`` = :attr:`TelemetryConfig.robot`:

==========================  ==========================================================
``vscbf/<robot>/state``     JSON ``vscbf.state/1``, every control cycle
``vscbf/<robot>/image``     a JPEG thumbnail; JSON ``vscbf.image/1`` in the attachment;
                            at most :attr:`TelemetryConfig.image_max_hz`
``vscbf/<robot>/event``     JSON ``vscbf.event/1``
``vscbf/<robot>/alive``     liveliness token, present while the session is open
``vscbf/<robot>/status``    queryable, JSON ``vscbf.status/1`` (latest snapshot)
``vscbf/<robot>/config``    queryable, JSON ``vscbf.config/1``
``vscbf/<robot>/cmd``       subscriber, only with ``commands_enabled``: ``pause``,
                            ``resume``, ``stop`` (plain text or JSON ``vscbf.cmd/1``)
==========================  ==========================================================

Every field of every message is listed, with its unit, in :data:`STATE_FIELDS`,
:data:`CONSTRAINT_FIELDS`, :data:`ESTIMATOR_FIELDS`, :data:`EVENT_FIELDS`,
:data:`IMAGE_FIELDS`, :data:`STATUS_FIELDS`, :data:`CONFIG_FIELDS` and
:data:`COMMAND_FIELDS`; deploy/README.md shows the same tables. A schema string is
``vscbf.<message>/<version>``: the version changes when a field changes meaning or
goes away; added fields keep it. Numbers that are not finite (an infinite condition
number) are ``null``: the JSON is strict.

Threading. The control loop only calls :meth:`TelemetryPublisher.publish_state`,
:meth:`~TelemetryPublisher.publish_event`, :meth:`~TelemetryPublisher.publish_image`,
:meth:`~TelemetryPublisher.set_status` and :meth:`~TelemetryPublisher.poll_command`:
each takes one lock for a few microseconds and never waits for the network. Messages
go into bounded queues (overflow drops the oldest or the newest, and is counted). A
background thread owns the Zenoh session: it opens it, declares everything, encodes
and puts with ``CongestionControl.DROP``, answers the queryables from the latest
snapshot, and on :meth:`~TelemetryPublisher.close` undeclares in reverse order and
closes the session. A monitor that joins late, reads slowly or never reads changes
nothing in the loop; a session that cannot open is logged and reported, and
publishing then only counts drops.

Commands are off by default. When on, the service's Zenoh config carries an access
control list (:meth:`TelemetryConfig.access_control`) that admits ``put`` on
``vscbf/<robot>/cmd`` only from the Zenoh IDs in ``allowed_command_peers``; every
peer may still subscribe and query within ``vscbf/<robot>/**``.
"""

from __future__ import annotations

import atexit
import dataclasses
import enum
import json
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np

from vscbf_service.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

    from vscbf_service.core import ControlStep
    from vscbf_service.estimator import EstimatorStatus

log = logging.getLogger(__name__)

__all__ = [
    "COMMAND_FIELDS",
    "CONFIG_FIELDS",
    "CONSTRAINT_FIELDS",
    "ESTIMATOR_FIELDS",
    "EVENT_FIELDS",
    "IMAGE_FIELDS",
    "SCHEMA_CMD",
    "SCHEMA_CONFIG",
    "SCHEMA_EVENT",
    "SCHEMA_IMAGE",
    "SCHEMA_STATE",
    "SCHEMA_STATUS",
    "STATE_FIELDS",
    "STATUS_FIELDS",
    "Command",
    "CommandInbox",
    "CycleContext",
    "TelemetryConfig",
    "TelemetryCounters",
    "TelemetryPublisher",
    "event_message",
    "jpeg_thumbnail",
    "parse_command",
    "state_message",
]

SCHEMA_STATE = "vscbf.state/1"
SCHEMA_EVENT = "vscbf.event/1"
SCHEMA_IMAGE = "vscbf.image/1"
SCHEMA_STATUS = "vscbf.status/1"
SCHEMA_CONFIG = "vscbf.config/1"
SCHEMA_CMD = "vscbf.cmd/1"

# --------------------------------------------------------------------------- schemas

#: ``vscbf.state/1``: one control cycle.
STATE_FIELDS: Mapping[str, str] = {
    "schema": '"vscbf.state/1"',
    "seq": "number of this publish_state call since the publisher started (gaps are drops)",
    "t_s": "service time of the cycle [s], monotonic",
    "unix_time_s": "wall-clock time when the cycle was published [s since 1970], or null",
    "task_state": "the task's state machine state (e.g. approach, servo, grasp)",
    "phase": "the control core's phase (servo, excitation, ...)",
    "ok": "whether the cycle produced a command; false means u is zero",
    "reason": "why ok is false (empty when ok)",
    "q_rad": "joint angles [rad], 6 numbers",
    "y_px": "tracked target pixel [px], [u, v], or null when not seen",
    "y_d_px": "desired target pixel [px], [u, v], or null",
    "dy_px": "pixel error y - y_d [px], [u, v], or null",
    "u_nom_rad_s": "nominal joint-velocity command [rad/s], 6 numbers",
    "u_rad_s": "filtered joint-velocity command sent to the robot [rad/s], 6 numbers",
    "filter_mode": "safety filter mode (exact, paper, off)",
    "constraints": "one object per visible obstacle (see the constraint fields)",
    "h_m": "barrier h_i per obstacle name [m]",
    "active_constraints": "names of the obstacles whose constraint binds",
    "slack_m_s": "total slack used by the filter [m/s]",
    "scaled_by": "factor the command was scaled by to respect the speed limits [1]",
    "solver_status": "the QP solver's status",
    "solver_iterations": "the QP solver's iterations",
    "solve_time_s": "QP solve time [s]",
    "loop_latency_s": "time from the camera frame to the command [s]",
    "target": "the target estimator (see the estimator fields), or null",
    "obstacles": "the obstacle estimators by name (see the estimator fields)",
}

#: ``constraints[i]`` of ``vscbf.state/1``.
CONSTRAINT_FIELDS: Mapping[str, str] = {
    "name": "obstacle name",
    "h_m": "barrier h_i [m]",
    "margin_m_s": "row left side minus right side at the sent u [m/s] (>= 0 when met)",
    "active": "whether the row binds",
    "slack_m_s": "slack used by this row [m/s]",
    "bound_m_s": "the row's right-hand side [m/s]",
}

#: ``target`` and ``obstacles[name]`` of ``vscbf.state/1``.
ESTIMATOR_FIELDS: Mapping[str, str] = {
    "samples": "samples in the estimator's memory",
    "residual_px": "RMS pixel residual over the memory [px]",
    "condition_number": "condition number of the regressor stack [1], null when rank-deficient",
    "accepted": "whether this cycle's sample entered the memory",
}

#: ``vscbf.event/1``: something happened (a state change, a fault, a command).
EVENT_FIELDS: Mapping[str, str] = {
    "schema": '"vscbf.event/1"',
    "seq": "number of this publish_event call since the publisher started",
    "t_s": "service time [s], monotonic, or null",
    "unix_time_s": "wall-clock time [s since 1970]",
    "level": "debug, info, warning, error or critical",
    "kind": "machine-readable event name (e.g. task_state, fault, command)",
    "message": "human-readable text",
    "data": "event-specific JSON object",
}

#: ``vscbf.image/1``: the attachment of each ``image`` sample (the payload is the JPEG).
IMAGE_FIELDS: Mapping[str, str] = {
    "schema": '"vscbf.image/1"',
    "seq": "number of this image since the publisher started",
    "t_s": "service time of the frame [s], monotonic, or null",
    "unix_time_s": "wall-clock time when the image was published [s since 1970]",
    "width_px": "image width [px], or null if the caller did not say",
    "height_px": "image height [px], or null if the caller did not say",
    "bytes": "JPEG size [bytes]",
}

#: ``vscbf.status/1``: the reply of the ``status`` queryable.
STATUS_FIELDS: Mapping[str, str] = {
    "schema": '"vscbf.status/1"',
    "robot": "robot name (the key expression's second chunk)",
    "unix_time_s": "wall-clock time of the reply [s since 1970]",
    "uptime_s": "time since the telemetry session opened [s]",
    "zid": "the service's Zenoh ID",
    "peers": "Zenoh IDs of the connected peers",
    "commands_enabled": "whether vscbf/<robot>/cmd is subscribed",
    "service": "the service's own status fields (set_status)",
    "telemetry": "the publisher's counters (TelemetryCounters)",
    "last_state": "the latest vscbf.state/1 message, or null",
}

#: ``vscbf.config/1``: the reply of the ``config`` queryable.
CONFIG_FIELDS: Mapping[str, str] = {
    "schema": '"vscbf.config/1"',
    "robot": "robot name",
    "config": "the service configuration, as loaded (set_config)",
    "telemetry": "the telemetry configuration (TelemetryConfig)",
}

#: ``vscbf.cmd/1``: a command put on ``vscbf/<robot>/cmd`` (or just the word as text).
COMMAND_FIELDS: Mapping[str, str] = {
    "schema": '"vscbf.cmd/1" (optional)',
    "command": "pause, resume or stop",
}

# --------------------------------------------------------------------------- config

_MODES = ("peer", "client", "router")
_OVERFLOW = ("drop_oldest", "drop_newest")
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
# Zenoh IDs: lowercase hex, at most 128 bits, no leading zero (zenoh refuses it).
_ZID = re.compile(r"^[1-9a-f][0-9a-f]{0,31}$")

#: message kinds the robot may send (egress) within vscbf/<robot>/**
_EGRESS_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)
#: message kinds any peer may send in (ingress): subscribe and query, nothing else
_MONITOR_INGRESS_MESSAGES = (
    "declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query",
)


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

    # -- loading --------------------------------------------------------------------------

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

    # -- Zenoh ----------------------------------------------------------------------------

    def key(self, leaf: str) -> str:
        """The key expression ``vscbf/<robot>/<leaf>``."""
        return f"vscbf/{self.robot}/{leaf}"

    def access_control(self) -> dict[str, Any] | None:
        """The Zenoh 1.x ``access_control`` section, or None when commands are off.

        Default deny, then three allow rules:

        - ``vscbf-egress``: everything the service sends within ``vscbf/<robot>/**``;
        - ``vscbf-monitor-ingress``: any peer may subscribe (also to liveliness) and query
          within ``vscbf/<robot>/**``;
        - ``vscbf-command-ingress``: ``put`` on ``vscbf/<robot>/cmd``, only for the subject
          ``vscbf-command-peers``, the Zenoh IDs in ``allowed_command_peers``.

        Zenoh IDs are not authenticated: anyone who can reach the endpoint can claim an ID.
        Combine with ``listen`` on a trusted interface, or add TLS/user-password
        authentication and subjects on ``cert_common_names``/``usernames`` in a Zenoh
        config of your own.
        """
        if not self.commands_enabled:
            return None
        scope = [self.key("**")]
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {"id": "vscbf-egress", "permission": "allow", "flows": ["egress"],
                 "messages": list(_EGRESS_MESSAGES), "key_exprs": scope},
                {"id": "vscbf-monitor-ingress", "permission": "allow", "flows": ["ingress"],
                 "messages": list(_MONITOR_INGRESS_MESSAGES), "key_exprs": scope},
                {"id": "vscbf-command-ingress", "permission": "allow", "flows": ["ingress"],
                 "messages": ["put"], "key_exprs": [self.key("cmd")]},
            ],
            "subjects": [
                {"id": "vscbf-anyone"},
                {"id": "vscbf-command-peers", "zids": list(self.allowed_command_peers)},
            ],
            "policies": [
                {"id": "vscbf-monitors", "rules": ["vscbf-egress", "vscbf-monitor-ingress"],
                 "subjects": ["vscbf-anyone"]},
                {"id": "vscbf-commands", "rules": ["vscbf-command-ingress"],
                 "subjects": ["vscbf-command-peers"]},
            ],
        }

    def zenoh_config_dict(self) -> dict[str, Any]:
        """The service's Zenoh configuration as a JSON-able dict (what :meth:`zenoh_config` loads)."""
        conf: dict[str, Any] = {
            "mode": self.mode,
            "connect": {"endpoints": list(self.connect)},
            "scouting": {"multicast": {"enabled": self.multicast_scouting}},
        }
        if self.mode != "client":
            conf["listen"] = {"endpoints": list(self.listen)}
        acl = self.access_control()
        if acl is not None:
            conf["access_control"] = acl
        return conf

    def zenoh_config(self) -> zenoh.Config:
        """A :class:`zenoh.Config` for the service's session."""
        import zenoh

        return zenoh.Config.from_json5(json.dumps(self.zenoh_config_dict()))

    def as_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON-able values."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}


# --------------------------------------------------------------------------- messages


def _num(x: Any) -> float | None:
    value = float(x)
    return value if math.isfinite(value) else None


def _vec(x: Any) -> list[float | None] | None:
    if x is None:
        return None
    return [_num(v) for v in np.asarray(x, dtype=float).ravel()]


def _jsonable(obj: Any) -> Any:
    """``obj`` as strict-JSON values: arrays to lists, non-finite floats to None."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, enum.Enum):
        return _jsonable(obj.value)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _num(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return _jsonable(obj._asdict())
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, Iterable) and not isinstance(obj, bytes | bytearray):
        return [_jsonable(v) for v in obj]
    return str(obj)


def _estimator(status: EstimatorStatus | None) -> dict[str, Any] | None:
    if status is None:
        return None
    return {
        "samples": int(status.samples),
        "residual_px": _num(status.residual_px),
        "condition_number": _num(status.condition_number),
        "accepted": bool(status.accepted),
    }


def state_message(
    step: ControlStep,
    *,
    t_s: float,
    task_state: str,
    q: np.ndarray | Sequence[float],
    y: np.ndarray | Sequence[float] | None,
    y_d: np.ndarray | Sequence[float] | None,
    loop_latency_s: float,
    seq: int = 0,
    unix_time_s: float | None = None,
) -> dict[str, Any]:
    """The ``vscbf.state/1`` message of one cycle (pure; see :data:`STATE_FIELDS`).

    ``t_s``: service time [s]; ``q``: joint angles [rad]; ``y``, ``y_d``: target and
    desired pixels [px] (None when absent); ``loop_latency_s``: frame to command [s].
    """
    constraints = [
        {
            "name": c.name,
            "h_m": _num(c.h),
            "margin_m_s": _num(c.margin),
            "active": bool(c.active),
            "slack_m_s": _num(c.slack),
            "bound_m_s": _num(c.bound),
        }
        for c in step.constraints
    ]
    return {
        "schema": SCHEMA_STATE,
        "seq": int(seq),
        "t_s": _num(t_s),
        "unix_time_s": None if unix_time_s is None else _num(unix_time_s),
        "task_state": str(task_state),
        "phase": str(step.phase),
        "ok": bool(step.ok),
        "reason": str(step.reason),
        "q_rad": _vec(q),
        "y_px": _vec(y),
        "y_d_px": _vec(y_d),
        "dy_px": _vec(step.dy_px),
        "u_nom_rad_s": _vec(step.u_nom),
        "u_rad_s": _vec(step.u),
        "filter_mode": str(step.mode),
        "constraints": constraints,
        "h_m": {c["name"]: c["h_m"] for c in constraints},
        "active_constraints": [c["name"] for c in constraints if c["active"]],
        "slack_m_s": _num(step.slack),
        "scaled_by": _num(step.scaled_by),
        "solver_status": str(step.solver_status),
        "solver_iterations": int(step.solver_iterations),
        "solve_time_s": _num(step.solve_time_s),
        "loop_latency_s": _num(loop_latency_s),
        "target": _estimator(step.target),
        "obstacles": {str(name): _estimator(s) for name, s in step.obstacles.items()},
    }


_LEVELS = ("debug", "info", "warning", "error", "critical")


def event_message(
    kind: str,
    message: str = "",
    *,
    level: str = "info",
    t_s: float | None = None,
    data: Mapping[str, Any] | None = None,
    seq: int = 0,
    unix_time_s: float | None = None,
) -> dict[str, Any]:
    """The ``vscbf.event/1`` message (pure; see :data:`EVENT_FIELDS`). ``t_s``: service time [s]."""
    if level not in _LEVELS:
        raise ValueError(f"event level must be one of {', '.join(_LEVELS)}, got {level!r}")
    return {
        "schema": SCHEMA_EVENT,
        "seq": int(seq),
        "t_s": None if t_s is None else _num(t_s),
        "unix_time_s": None if unix_time_s is None else _num(unix_time_s),
        "level": level,
        "kind": str(kind),
        "message": str(message),
        "data": _jsonable(dict(data or {})),
    }


def jpeg_thumbnail(image: np.ndarray, *, width_px: int = 320, quality: int = 70) -> bytes:
    """``image`` (H x W x 3 BGR or H x W grey, uint8) as a JPEG at most ``width_px`` wide [px].

    For the image stream: draw the overlays on the full frame, then call this only when
    :meth:`TelemetryPublisher.image_due` says so (encoding costs milliseconds).
    """
    import cv2

    if image.ndim not in (2, 3) or image.dtype != np.uint8:
        raise ValueError(f"expected an H x W (x 3) uint8 image, got {image.dtype} {image.shape}")
    h, w = image.shape[:2]
    if w > width_px:
        image = cv2.resize(image, (width_px, max(1, round(h * width_px / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("JPEG encoding failed")
    return bytes(buf.tobytes())


class CycleContext(NamedTuple):
    """What a state message needs besides the :class:`ControlStep` (see :func:`state_message`)."""

    t_s: float
    task_state: str
    q: np.ndarray
    y: np.ndarray | None
    y_d: np.ndarray | None
    loop_latency_s: float


# --------------------------------------------------------------------------- commands


class Command(enum.StrEnum):
    """What a peer may ask on ``vscbf/<robot>/cmd``."""

    PAUSE = "pause"
    RESUME = "resume"
    STOP = "stop"


def parse_command(payload: bytes) -> Command | None:
    """A command from a ``cmd`` payload (``stop`` or ``{"command": "stop"}``), None if invalid."""
    if len(payload) > 1024:
        return None
    try:
        text = payload.decode("utf-8").strip()
    except UnicodeDecodeError:
        return None
    if text.startswith("{"):
        try:
            obj = json.loads(text)
        except ValueError:
            return None
        if not isinstance(obj, dict) or obj.get("schema", SCHEMA_CMD) != SCHEMA_CMD:
            return None
        word = obj.get("command")
        if not isinstance(word, str):
            return None
        text = word
    try:
        return Command(text.strip().lower())
    except ValueError:
        return None


class CommandInbox:
    """Commands received from Zenoh, for the control loop to poll (thread-safe).

    Stop always wins: a ``stop`` among the commands of one poll is what that poll
    returns, and every later poll returns ``stop`` too. Otherwise a poll returns the
    last of the pause/resume commands since the previous poll, or None.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[Command] = []
        self._stopped = False

    def push(self, command: Command) -> None:
        """Record a command (any thread)."""
        with self._lock:
            if command is Command.STOP:
                self._stopped = True
            self._pending.append(command)

    def poll(self) -> Command | None:
        """The command to act on now, or None (see the class docstring)."""
        with self._lock:
            pending, self._pending = self._pending, []
            if self._stopped:
                return Command.STOP
        return pending[-1] if pending else None

    @property
    def stop_requested(self) -> bool:
        """Whether a stop has been received."""
        with self._lock:
            return self._stopped


# --------------------------------------------------------------------------- publisher


class TelemetryCounters(NamedTuple):
    """What the publisher did since it started (each a count)."""

    states_published: int = 0
    states_dropped: int = 0
    events_published: int = 0
    events_dropped: int = 0
    images_published: int = 0
    images_dropped: int = 0
    images_rate_limited: int = 0
    send_errors: int = 0
    queries_answered: int = 0
    commands_received: int = 0
    commands_rejected: int = 0


class _Lane:
    """A bounded FIFO that drops on overflow; guarded by the publisher's lock."""

    def __init__(self, capacity: int, drop_oldest: bool):
        self.items: deque[Any] = deque()
        self.capacity = capacity
        self.drop_oldest = drop_oldest
        self.dropped = 0

    def offer(self, item: Any) -> bool:
        """Append; True if ``item`` was queued (with drop-oldest, an older one made room)."""
        if len(self.items) >= self.capacity:
            self.dropped += 1
            if not self.drop_oldest:
                return False
            self.items.popleft()
        self.items.append(item)
        return True

    def take(self) -> list[Any]:
        out = list(self.items)
        self.items.clear()
        return out


_POLL_S = 0.02  # how often the worker looks at the queryables when nothing is published [s]
_IMAGE_QUEUE = 2


class TelemetryPublisher:
    """The service's Zenoh face; see the module docstring for the threading rules.

    ``config_snapshot``: the service configuration served by the ``config`` queryable
    (any JSON-able value, dataclasses included). ``clock`` [s, monotonic] paces the
    image stream and the uptime; ``wall_clock`` [s since 1970] stamps messages.
    Nothing touches the network before :meth:`start`.
    """

    def __init__(
        self,
        cfg: TelemetryConfig,
        *,
        config_snapshot: Any = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ):
        self.cfg = cfg
        self._clock = clock
        self._wall_clock = wall_clock
        self._cv = threading.Condition(threading.Lock())
        drop_oldest = cfg.overflow == "drop_oldest"
        self._states = _Lane(cfg.queue_size, drop_oldest)
        self._events = _Lane(cfg.queue_size, drop_oldest)
        self._images = _Lane(_IMAGE_QUEUE, True)
        self._state_seq = 0
        self._event_seq = 0
        self._image_seq = 0
        self._image_period_s = 1.0 / cfg.image_max_hz
        self._last_image_s = -math.inf
        self._n = dict.fromkeys(TelemetryCounters._fields, 0)
        self._config_snapshot = _jsonable(config_snapshot)
        self._service_status: dict[str, Any] = {}
        self._last_state: dict[str, Any] | None = None
        self._commands = CommandInbox()
        self._in_flight = 0
        self._closing = False
        self._closed = False
        self._failed = False
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._zid: str | None = None
        self._opened_s = math.nan
        self._logged: set[str] = set()

    # -- life cycle -----------------------------------------------------------------------

    def start(self) -> TelemetryPublisher:
        """Start the worker, which opens the session (returns at once; see :meth:`wait_ready`)."""
        with self._cv:
            if self._thread is not None or self._closing:
                return self
            self._thread = threading.Thread(target=self._run, name=f"vscbf-telemetry-{self.cfg.robot}",
                                            daemon=True)
        # Daemon, and closed at exit: a Zenoh session must not keep the interpreter alive.
        atexit.register(self._close_at_exit)
        self._thread.start()
        return self

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for the session; True if it is open and declared."""
        return self._ready.wait(timeout_s) and self._error is None

    def close(self, timeout_s: float | None = None) -> bool:
        """Flush what is queued, undeclare everything, close the session (idempotent).

        Waits at most ``timeout_s`` [s] (default ``close_timeout_s``); False if the worker
        had not finished by then (it is a daemon thread and cannot block the exit).
        """
        with self._cv:
            self._closing = True
            self._cv.notify_all()
            thread = self._thread
            if thread is None:  # never started: what is queued will never be sent
                self._drop_queued_locked()
        if thread is None or thread is threading.current_thread():
            self._closed = True
            return True
        thread.join(self.cfg.close_timeout_s if timeout_s is None else timeout_s)
        if thread.is_alive():
            log.warning("telemetry session of %s did not close within %.1f s", self.cfg.robot,
                        self.cfg.close_timeout_s if timeout_s is None else timeout_s)
            return False
        self._closed = True
        atexit.unregister(self._close_at_exit)
        return True

    def _drop_queued_locked(self) -> None:
        for lane, key in ((self._states, "states_dropped"), (self._events, "events_dropped"),
                          (self._images, "images_dropped")):
            self._n[key] += len(lane.take())

    def _close_at_exit(self) -> None:
        self.close(min(self.cfg.close_timeout_s, 1.0))

    def __enter__(self) -> TelemetryPublisher:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- properties -----------------------------------------------------------------------

    @property
    def error(self) -> BaseException | None:
        """Why the session could not be opened or declared, or None."""
        return self._error

    @property
    def zid(self) -> str | None:
        """The session's Zenoh ID (hex), once open."""
        return self._zid

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has completed."""
        return self._closed

    @property
    def counters(self) -> TelemetryCounters:
        """A consistent snapshot of the counters."""
        with self._cv:
            return self._counters_locked()

    def _counters_locked(self) -> TelemetryCounters:
        n = dict(self._n)
        n["states_dropped"] += self._states.dropped
        n["events_dropped"] += self._events.dropped
        n["images_dropped"] += self._images.dropped
        return TelemetryCounters(**n)

    @property
    def pending(self) -> int:
        """Messages queued or being sent: 0 once everything published so far is counted."""
        with self._cv:
            queued = len(self._states.items) + len(self._events.items) + len(self._images.items)
            return self._in_flight + queued

    # -- the control loop's side (never blocks) -------------------------------------------

    def _offer(self, lane: _Lane, item: Any, dropped_key: str) -> bool:
        # Called with self._cv held.
        if self._closing or self._failed:
            self._n[dropped_key] += 1
            return False
        ok = lane.offer(item)
        self._cv.notify()
        return ok

    def publish_state(self, step: ControlStep, extra: CycleContext) -> bool:
        """Queue the cycle's ``vscbf.state/1`` message (built and encoded by the worker).

        Arrays are copied here, so the caller may reuse its buffers. Returns False if
        the message was dropped (full queue with drop-newest, closing, no session).
        """
        step = step._replace(
            u=np.array(step.u, dtype=float),
            u_nom=np.array(step.u_nom, dtype=float),
            dy_px=None if step.dy_px is None else np.array(step.dy_px, dtype=float),
            obstacles=dict(step.obstacles),
        )
        extra = extra._replace(
            q=np.array(extra.q, dtype=float),
            y=None if extra.y is None else np.array(extra.y, dtype=float),
            y_d=None if extra.y_d is None else np.array(extra.y_d, dtype=float),
        )
        unix_time_s = self._wall_clock()
        with self._cv:
            seq = self._state_seq
            self._state_seq += 1
            return self._offer(self._states, (step, extra, seq, unix_time_s), "states_dropped")

    def publish_event(
        self,
        kind: str,
        message: str = "",
        *,
        level: str = "info",
        t_s: float | None = None,
        data: Mapping[str, Any] | None = None,
    ) -> bool:
        """Queue a ``vscbf.event/1`` message (see :func:`event_message`). False if dropped."""
        unix_time_s = self._wall_clock()
        with self._cv:
            seq = self._event_seq
            self._event_seq += 1
        msg = event_message(kind, message, level=level, t_s=t_s, data=data, seq=seq,
                            unix_time_s=unix_time_s)
        with self._cv:
            return self._offer(self._events, msg, "events_dropped")

    def image_due(self) -> bool:
        """Whether :meth:`publish_image` would take an image now (skip drawing it otherwise)."""
        return self._clock() - self._last_image_s >= self._image_period_s

    def publish_image(
        self,
        jpeg: bytes,
        *,
        t_s: float | None = None,
        width_px: int | None = None,
        height_px: int | None = None,
    ) -> bool:
        """Queue a JPEG thumbnail, at most ``image_max_hz``; False if rate-limited or dropped.

        The image queue holds the two newest images: a stalled worker never piles up frames.
        """
        now = self._clock()
        with self._cv:
            if now - self._last_image_s < self._image_period_s:
                self._n["images_rate_limited"] += 1
                return False
            self._last_image_s = now
            seq = self._image_seq
            self._image_seq += 1
            meta = {
                "schema": SCHEMA_IMAGE,
                "seq": seq,
                "t_s": None if t_s is None else _num(t_s),
                "unix_time_s": _num(self._wall_clock()),
                "width_px": width_px,
                "height_px": height_px,
                "bytes": len(jpeg),
            }
            return self._offer(self._images, (bytes(jpeg), meta), "images_dropped")

    def set_status(self, **fields: Any) -> None:
        """Update the service's fields of the ``status`` reply (merged; JSON-able values)."""
        clean = {k: _jsonable(v) for k, v in fields.items()}
        with self._cv:
            self._service_status.update(clean)

    def set_config(self, config_snapshot: Any) -> None:
        """Replace the configuration served by the ``config`` queryable."""
        clean = _jsonable(config_snapshot)
        with self._cv:
            self._config_snapshot = clean

    def poll_command(self) -> Command | None:
        """The command to act on now (stop always wins), or None; see :class:`CommandInbox`."""
        return self._commands.poll()

    @property
    def stop_requested(self) -> bool:
        """Whether a ``stop`` command has been received."""
        return self._commands.stop_requested

    # -- replies --------------------------------------------------------------------------

    def status_message(self, peers: Sequence[str] = ()) -> dict[str, Any]:
        """The ``vscbf.status/1`` reply from the latest snapshot (see :data:`STATUS_FIELDS`)."""
        with self._cv:
            service = dict(self._service_status)
            last_state = self._last_state
            counters = self._counters_locked()
        return {
            "schema": SCHEMA_STATUS,
            "robot": self.cfg.robot,
            "unix_time_s": _num(self._wall_clock()),
            "uptime_s": _num(self._clock() - self._opened_s) if math.isfinite(self._opened_s) else None,
            "zid": self._zid,
            "peers": list(peers),
            "commands_enabled": self.cfg.commands_enabled,
            "service": service,
            "telemetry": counters._asdict(),
            "last_state": last_state,
        }

    def config_message(self) -> dict[str, Any]:
        """The ``vscbf.config/1`` reply (see :data:`CONFIG_FIELDS`)."""
        with self._cv:
            config = self._config_snapshot
        return {"schema": SCHEMA_CONFIG, "robot": self.cfg.robot, "config": config,
                "telemetry": self.cfg.as_dict()}

    # -- the worker -----------------------------------------------------------------------

    def _log_once(self, what: str, error: BaseException) -> None:
        level = logging.DEBUG if what in self._logged else logging.WARNING
        self._logged.add(what)
        log.log(level, "telemetry %s failed: %s", what, error)

    def _on_command(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: decode and queue only (no Zenoh calls, no waiting).
        command = parse_command(sample.payload.to_bytes())
        if command is not None:
            self._commands.push(command)  # before it is counted: a counted command can be polled
        with self._cv:
            self._n["commands_received" if command is not None else "commands_rejected"] += 1
        if command is None:
            self.publish_event("command_rejected", "not a command (pause, resume, stop)", level="warning")
        else:
            self.publish_event("command", f"received {command.value}", data={"command": command.value})

    def _run(self) -> None:
        import zenoh

        declared: list[Any] = []
        session: zenoh.Session | None = None
        try:
            session = zenoh.open(self.cfg.zenoh_config())
            self._zid = str(session.info.zid())
            self._opened_s = self._clock()
            json_enc = zenoh.Encoding.APPLICATION_JSON
            drop = zenoh.CongestionControl.DROP
            pubs = {}
            for leaf, encoding, priority in (
                ("state", json_enc, zenoh.Priority.DATA),
                ("event", json_enc, zenoh.Priority.DATA_HIGH),
                ("image", zenoh.Encoding("image/jpeg"), zenoh.Priority.DATA_LOW),
            ):
                pubs[leaf] = session.declare_publisher(
                    self.cfg.key(leaf), encoding=encoding, congestion_control=drop, priority=priority)
                declared.append(pubs[leaf])
            declared.append(session.liveliness().declare_token(self.cfg.key("alive")))
            # Channels, not callbacks: this thread answers, so no Zenoh call runs in a callback.
            status_q = session.declare_queryable(self.cfg.key("status"), zenoh.handlers.RingChannel(16))
            declared.append(status_q)
            config_q = session.declare_queryable(self.cfg.key("config"), zenoh.handlers.RingChannel(16))
            declared.append(config_q)
            if self.cfg.commands_enabled:
                # A callback, for latency: it only parses and queues (see _on_command).
                declared.append(session.declare_subscriber(self.cfg.key("cmd"), self._on_command))
        except Exception as error:  # a Zenoh failure must never reach the control loop
            self._error = error
            log.error("telemetry for %s is off: cannot open the Zenoh session: %s", self.cfg.robot, error)
            with self._cv:
                self._failed = True
                self._drop_queued_locked()
            self._ready.set()
            self._shutdown(session, declared)
            return
        self._ready.set()
        try:
            self._serve(session, pubs, status_q, config_q)
        except Exception as error:  # pragma: no cover - defensive: keep the loop unaffected
            self._error = error
            log.exception("telemetry worker for %s stopped", self.cfg.robot)
            with self._cv:
                self._failed = True
        finally:
            self._shutdown(session, declared)

    def _serve(self, session: zenoh.Session, pubs: Mapping[str, zenoh.Publisher],
               status_q: zenoh.Queryable[Any], config_q: zenoh.Queryable[Any]) -> None:
        while True:
            with self._cv:
                if not (self._closing or self._states.items or self._events.items or self._images.items):
                    self._cv.wait(_POLL_S)
                events = self._events.take()
                states = self._states.take()
                images = self._images.take()
                self._in_flight = len(events) + len(states) + len(images)
                closing = self._closing
            for msg in events:
                self._put(pubs["event"], json.dumps(msg, separators=(",", ":"), allow_nan=False),
                          "events_published")
            for step, extra, seq, unix_time_s in states:
                try:
                    msg = state_message(step, t_s=extra.t_s, task_state=extra.task_state, q=extra.q,
                                        y=extra.y, y_d=extra.y_d, loop_latency_s=extra.loop_latency_s,
                                        seq=seq, unix_time_s=unix_time_s)
                    payload = json.dumps(msg, separators=(",", ":"), allow_nan=False)
                except Exception as error:
                    self._log_once("state encoding", error)
                    with self._cv:
                        self._n["send_errors"] += 1
                    continue
                with self._cv:
                    self._last_state = msg
                self._put(pubs["state"], payload, "states_published")
            for jpeg, meta in images:
                self._put(pubs["image"], jpeg, "images_published",
                          attachment=json.dumps(meta, separators=(",", ":")))
            with self._cv:
                self._in_flight = 0
            self._answer(session, status_q, config_q)
            if closing:
                return

    def _put(self, pub: zenoh.Publisher, payload: str | bytes, counter: str,
             attachment: str | None = None) -> None:
        try:
            if attachment is None:
                pub.put(payload)
            else:
                pub.put(payload, attachment=attachment)
        except Exception as error:
            self._log_once(f"put on {pub.key_expr}", error)
            with self._cv:
                self._n["send_errors"] += 1
            return
        with self._cv:
            self._n[counter] += 1

    def _answer(self, session: zenoh.Session, status_q: zenoh.Queryable[Any],
                config_q: zenoh.Queryable[Any]) -> None:
        import zenoh

        for queryable, key, build in (
            (status_q, self.cfg.key("status"),
             lambda: self.status_message([str(z) for z in session.info.peers_zid()])),
            (config_q, self.cfg.key("config"), self.config_message),
        ):
            while (query := queryable.try_recv()) is not None:
                try:
                    with query:  # leaving the block finalises the query (no more replies)
                        payload = json.dumps(build(), separators=(",", ":"), allow_nan=False)
                        query.reply(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)
                except Exception as error:
                    self._log_once(f"reply on {key}", error)
                    with self._cv:
                        self._n["send_errors"] += 1
                    continue
                with self._cv:
                    self._n["queries_answered"] += 1

    def _shutdown(self, session: zenoh.Session | None, declared: list[Any]) -> None:
        # Reverse order of declaration: the command subscriber first, the publishers last.
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as error:
                self._log_once("undeclare", error)
        if session is not None:
            try:
                session.close()
            except Exception as error:
                self._log_once("session close", error)

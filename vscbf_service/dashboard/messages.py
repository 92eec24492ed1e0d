"""What the dashboard reads off Zenoh: key expressions and the telemetry messages, parsed.

The schemas are those of :mod:`vscbf_service.telemetry` (tables in deploy/README.md).
A reader ignores fields it does not know and refuses a message whose schema is not
the one it reads (another major version) with :class:`~vscbf_service.errors.ProtocolError`.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from vscbf_service.errors import ProtocolError
from vscbf_service.telemetry import SCHEMA_CONFIG, SCHEMA_EVENT, SCHEMA_IMAGE, SCHEMA_STATE, SCHEMA_STATUS

__all__ = [
    "LEAVES",
    "EventRecord",
    "ImageMeta",
    "StateSample",
    "merge_samples",
    "parse_config",
    "parse_event",
    "parse_image_meta",
    "parse_json",
    "parse_state",
    "parse_status",
    "split_key",
    "valid_robot_name",
]

#: the leaves under vscbf/<robot>/ that the dashboard reads
LEAVES = ("state", "image", "event", "alive", "status", "config")
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")
_MAX_PAYLOAD_BYTES = 1 << 20  # a state message is ~2 kB; anything near this is not one


def valid_robot_name(name: str) -> bool:
    """Whether ``name`` is one key-expression chunk (letters, digits, ``_ . -``), as telemetry allows."""
    return bool(_CHUNK.match(name)) and len(name) <= 64


def split_key(key: str) -> tuple[str, str] | None:
    """``(robot, leaf)`` of ``vscbf/<robot>/<leaf>``, or None for any other key."""
    parts = key.split("/")
    if len(parts) != 3 or parts[0] != "vscbf" or parts[2] not in LEAVES or not valid_robot_name(parts[1]):
        return None
    return parts[1], parts[2]


def parse_json(payload: bytes, schema: str) -> dict[str, Any]:
    """A JSON object whose ``schema`` is ``schema``; :class:`ProtocolError` otherwise."""
    if len(payload) > _MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"{schema}: payload of {len(payload)} bytes is too large")
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as error:
        raise ProtocolError(f"{schema}: not JSON: {error}") from error
    if not isinstance(obj, dict):
        raise ProtocolError(f"{schema}: expected a JSON object, got {type(obj).__name__}")
    if obj.get("schema") != schema:
        raise ProtocolError(f"expected schema {schema!r}, got {obj.get('schema')!r}")
    return obj


def _float(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _floats(value: Any) -> tuple[float | None, ...]:
    if not isinstance(value, list):
        return ()
    return tuple(_float(v) for v in value[:16])


class StateSample(NamedTuple):
    """The plotted numbers of one ``vscbf.state/1`` message (units in the names)."""

    #: service time of the cycle [s]
    t_s: float
    seq: int
    #: ‖y − y_d‖ [px], None when the target is not seen
    dy_norm_px: float | None
    #: barrier h_i per obstacle name [m], in the message's order
    h_m: tuple[tuple[str, float | None], ...]
    u_nom_rad_s: tuple[float | None, ...]
    u_rad_s: tuple[float | None, ...]
    slack_m_s: float | None
    solve_time_s: float | None

    def as_json(self) -> dict[str, Any]:
        """The sample as the HTTP API sends it."""
        return {
            "t_s": self.t_s, "seq": self.seq, "dy_norm_px": self.dy_norm_px, "h_m": dict(self.h_m),
            "u_nom_rad_s": list(self.u_nom_rad_s), "u_rad_s": list(self.u_rad_s),
            "slack_m_s": self.slack_m_s, "solve_time_s": self.solve_time_s,
        }


def parse_state(payload: bytes) -> tuple[StateSample, dict[str, Any]]:
    """The sample and the whole message of a ``vscbf.state/1`` payload.

    :class:`ProtocolError` if it is not one, or has no finite ``t_s`` (the plots' time axis).
    """
    msg = parse_json(payload, SCHEMA_STATE)
    t_s = _float(msg.get("t_s"))
    if t_s is None:
        raise ProtocolError(f"{SCHEMA_STATE}: t_s must be a finite number, got {msg.get('t_s')!r}")
    seq = msg.get("seq")
    dy = _floats(msg.get("dy_px"))
    dy_norm = None
    if len(dy) == 2 and dy[0] is not None and dy[1] is not None:
        dy_norm = math.hypot(dy[0], dy[1])
    h = msg.get("h_m")
    h_m = tuple((str(k), _float(v)) for k, v in h.items()) if isinstance(h, dict) else ()
    sample = StateSample(
        t_s=t_s,
        seq=seq if isinstance(seq, int) and not isinstance(seq, bool) else -1,
        dy_norm_px=dy_norm,
        h_m=h_m,
        u_nom_rad_s=_floats(msg.get("u_nom_rad_s")),
        u_rad_s=_floats(msg.get("u_rad_s")),
        slack_m_s=_float(msg.get("slack_m_s")),
        solve_time_s=_float(msg.get("solve_time_s")),
    )
    return sample, msg


def _worst(values: Sequence[float | None], pick: Any) -> float | None:
    finite = [v for v in values if v is not None]
    return pick(finite) if finite else None


def merge_samples(samples: Sequence[StateSample]) -> StateSample:
    """One sample for a run of samples, keeping the worst: least h_i, most ‖Δy‖, slack, solve time.

    Time, seq and the commands are the last sample's. Associative, so it can fold a
    bucket as it fills (:class:`~vscbf_service.dashboard.ring.BucketRing`).
    """
    if not samples:
        raise ValueError("merge_samples needs at least one sample")
    last = samples[-1]
    if len(samples) == 1:
        return last
    names: dict[str, list[float | None]] = {}
    for s in samples:
        for name, value in s.h_m:
            names.setdefault(name, []).append(value)
    return last._replace(
        dy_norm_px=_worst([s.dy_norm_px for s in samples], max),
        h_m=tuple((name, _worst(values, min)) for name, values in names.items()),
        slack_m_s=_worst([s.slack_m_s for s in samples], max),
        solve_time_s=_worst([s.solve_time_s for s in samples], max),
    )


class EventRecord(NamedTuple):
    """One entry of the event log: a ``vscbf.event/1`` message or the dashboard's own note."""

    #: wall-clock time [s since 1970]: the event's, or when the dashboard received it
    unix_time_s: float
    level: str
    kind: str
    message: str
    #: "robot" for the service's events, "dashboard" for what the dashboard noticed
    source: str = "robot"
    #: service time [s], or None
    t_s: float | None = None
    data: Mapping[str, Any] | None = None

    def as_json(self) -> dict[str, Any]:
        """The record as the HTTP API sends it."""
        return {"unix_time_s": self.unix_time_s, "level": self.level, "kind": self.kind,
                "message": self.message, "source": self.source, "t_s": self.t_s,
                "data": dict(self.data) if self.data else {}}


_LEVELS = ("debug", "info", "warning", "error", "critical")


def parse_event(payload: bytes, received_unix_s: float) -> EventRecord:
    """A ``vscbf.event/1`` payload as a record; ``received_unix_s`` stands in for a missing time."""
    msg = parse_json(payload, SCHEMA_EVENT)
    level = msg.get("level")
    data = msg.get("data")
    return EventRecord(
        unix_time_s=_float(msg.get("unix_time_s")) or received_unix_s,
        level=level if level in _LEVELS else "info",
        kind=str(msg.get("kind", ""))[:200],
        message=str(msg.get("message", ""))[:2000],
        t_s=_float(msg.get("t_s")),
        data=data if isinstance(data, dict) else None,
    )


class ImageMeta(NamedTuple):
    """The ``vscbf.image/1`` attachment of a thumbnail (all optional)."""

    seq: int = -1
    t_s: float | None = None
    unix_time_s: float | None = None
    width_px: int | None = None
    height_px: int | None = None


def parse_image_meta(attachment: bytes | None) -> ImageMeta:
    """The thumbnail's metadata; an absent or unreadable attachment gives the defaults."""
    if not attachment:
        return ImageMeta()
    try:
        obj = parse_json(attachment, SCHEMA_IMAGE)
    except ProtocolError:
        return ImageMeta()

    def _int(v: Any) -> int | None:
        return v if isinstance(v, int) and not isinstance(v, bool) else None

    seq = _int(obj.get("seq"))
    return ImageMeta(seq=-1 if seq is None else seq, t_s=_float(obj.get("t_s")),
                     unix_time_s=_float(obj.get("unix_time_s")), width_px=_int(obj.get("width_px")),
                     height_px=_int(obj.get("height_px")))


def parse_status(payload: bytes) -> dict[str, Any]:
    """A ``vscbf.status/1`` reply (the whole object); :class:`ProtocolError` if it is not one."""
    return parse_json(payload, SCHEMA_STATUS)


def parse_config(payload: bytes) -> dict[str, Any]:
    """A ``vscbf.config/1`` reply (the whole object); :class:`ProtocolError` if it is not one."""
    return parse_json(payload, SCHEMA_CONFIG)

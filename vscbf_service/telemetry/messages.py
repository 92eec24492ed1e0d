"""The telemetry's messages: schema strings, every field with its unit, and the encoders.

Every field of every message is listed, with its unit, in :data:`STATE_FIELDS`,
:data:`CONSTRAINT_FIELDS`, :data:`ESTIMATOR_FIELDS`, :data:`EVENT_FIELDS`,
:data:`IMAGE_FIELDS`, :data:`STATUS_FIELDS`, :data:`CONFIG_FIELDS` and
:data:`COMMAND_FIELDS`; deploy/README.md shows the same tables. A schema string is
``vscbf.<message>/<version>``: the version changes when a field changes meaning or
goes away; added fields keep it. Numbers that are not finite (an infinite condition
number) are ``null``: the JSON is strict.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from vscbf_service.control.core import ControlStep
    from vscbf_service.control.estimator import EstimatorStatus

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
    "CycleContext",
    "event_message",
    "finite_or_none",
    "state_message",
    "strict_jsonable",
]

SCHEMA_STATE = "vscbf.state/1"
SCHEMA_EVENT = "vscbf.event/1"
SCHEMA_IMAGE = "vscbf.image/1"
SCHEMA_STATUS = "vscbf.status/1"
SCHEMA_CONFIG = "vscbf.config/1"
SCHEMA_CMD = "vscbf.cmd/1"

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
    "fov_h_px": "the field-of-view barriers (fov_left, fov_right, fov_top, fov_bottom) of a servo "
    "cycle in exact mode: the target's distance beyond filter.fov_margin_px [px]; empty otherwise",
    "active_fov": "names of the field-of-view rows that bind",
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


def finite_or_none(x: Any) -> float | None:
    """``x`` as a float, or None when it is not finite (strict JSON has no inf or NaN)."""
    value = float(x)
    return value if math.isfinite(value) else None


def _vec(x: Any) -> list[float | None] | None:
    if x is None:
        return None
    return [finite_or_none(v) for v in np.asarray(x, dtype=float).ravel()]


def strict_jsonable(obj: Any) -> Any:
    """``obj`` as strict-JSON values: arrays to lists, non-finite floats to None."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, enum.Enum):
        return strict_jsonable(obj.value)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return finite_or_none(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return strict_jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: strict_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return strict_jsonable(obj._asdict())
    if isinstance(obj, Mapping):
        return {str(k): strict_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, Iterable) and not isinstance(obj, bytes | bytearray):
        return [strict_jsonable(v) for v in obj]
    return str(obj)


def _estimator(status: EstimatorStatus | None) -> dict[str, Any] | None:
    if status is None:
        return None
    return {
        "samples": int(status.samples),
        "residual_px": finite_or_none(status.residual_px),
        "condition_number": finite_or_none(status.condition_number),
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
            "h_m": finite_or_none(c.h),
            "margin_m_s": finite_or_none(c.margin),
            "active": bool(c.active),
            "slack_m_s": finite_or_none(c.slack),
            "bound_m_s": finite_or_none(c.bound),
        }
        for c in step.constraints
    ]
    return {
        "schema": SCHEMA_STATE,
        "seq": int(seq),
        "t_s": finite_or_none(t_s),
        "unix_time_s": None if unix_time_s is None else finite_or_none(unix_time_s),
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
        "fov_h_px": {c.name: finite_or_none(c.h) for c in step.fov},
        "active_fov": [c.name for c in step.fov if c.active],
        "slack_m_s": finite_or_none(step.slack),
        "scaled_by": finite_or_none(step.scaled_by),
        "solver_status": str(step.solver_status),
        "solver_iterations": int(step.solver_iterations),
        "solve_time_s": finite_or_none(step.solve_time_s),
        "loop_latency_s": finite_or_none(loop_latency_s),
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
        "t_s": None if t_s is None else finite_or_none(t_s),
        "unix_time_s": None if unix_time_s is None else finite_or_none(unix_time_s),
        "level": level,
        "kind": str(kind),
        "message": str(message),
        "data": strict_jsonable(dict(data or {})),
    }


class CycleContext(NamedTuple):
    """What a state message needs besides the :class:`ControlStep` (see :func:`state_message`)."""

    t_s: float
    task_state: str
    q: np.ndarray
    y: np.ndarray | None
    y_d: np.ndarray | None
    loop_latency_s: float

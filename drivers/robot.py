"""The robot interface that every backend implements (RTDE client, simulation).

The service talks to a :class:`RobotInterface` and never to a backend directly, so a
configuration switch picks the real UR3 (``drivers.rtde.RTDEClient``) or the
simulation's direct backend. What a backend reports is a :class:`RobotState`, a frozen
value object. Whatever can move the arm goes through :meth:`RobotInterface.speedj`,
whose refusal rules (non-finite values, speeds over the limits, a robot that is not
running normally, a state that is too old) live once in :func:`check_speedj` and are
applied by the base class before any backend sees the command.

Standard library only: a backend may run where numpy is not wanted.
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from types import TracebackType

from vscbf_service.errors import RobotConnectionError

#: UR3 hardware joint speed limits [rad/s]: 180 deg/s base to elbow, 360 deg/s wrists
UR3_SPEED_LIMITS_RAD_S: tuple[float, ...] = (
    math.pi,
    math.pi,
    math.pi,
    2 * math.pi,
    2 * math.pi,
    2 * math.pi,
)
#: the largest joint acceleration a command may ask for [rad/s²]
DEFAULT_MAX_ACCEL_RAD_S2 = 15.0
#: the longest a single speedj may run before it expires [s]
DEFAULT_MAX_COMMAND_TIME_S = 0.5
N_JOINTS = 6


class CommandRefusedError(RobotConnectionError):
    """A motion command was refused before it reached the robot.

    ``reason`` is a short machine-readable cause: ``"non_finite"``, ``"over_limit"``,
    ``"not_running"``, ``"stale_state"``, ``"no_state"``, ``"bad_shape"``,
    ``"bad_argument"``, ``"not_connected"``, ``"program_not_running"``.
    """

    def __init__(self, message: str, *, reason: str):
        self.reason = reason
        super().__init__(f"command refused ({reason}): {message}")


class RobotMode(IntEnum):
    """``robot_mode`` as the UR controller reports it."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """``safety_mode`` as the UR controller reports it."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class RuntimeState(IntEnum):
    """``runtime_state``: the state of the controller's program."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class SafetyStatusBit(IntEnum):
    """Bit positions in ``safety_status_bits``."""

    NORMAL_MODE = 0
    REDUCED_MODE = 1
    PROTECTIVE_STOPPED = 2
    RECOVERY_MODE = 3
    SAFEGUARD_STOPPED = 4
    SYSTEM_EMERGENCY_STOPPED = 5
    ROBOT_EMERGENCY_STOPPED = 6
    EMERGENCY_STOPPED = 7
    VIOLATION = 8
    FAULT = 9
    STOPPED_DUE_TO_SAFETY = 10


#: safety modes in which the arm may be commanded
_MOVABLE_SAFETY_MODES = frozenset({SafetyMode.NORMAL, SafetyMode.REDUCED})


@dataclass(frozen=True)
class RobotState:
    """One sample of the robot's state.

    Joint vectors are 6-tuples in base-to-wrist order. ``tcp_pose`` is
    ``(x, y, z, rx, ry, rz)``: position [m] and rotation vector [rad] in the base frame.
    ``timestamp_s`` is the controller's clock [s since controller start];
    ``received_monotonic_s`` is the host's ``time.monotonic()`` when the sample arrived
    [s]. ``command_seq`` is the last command sequence number that the robot reports
    as applied (0 before any), ``program_running`` whether the control program that
    carries out the commands reports itself ready.
    """

    timestamp_s: float
    q_rad: tuple[float, ...]
    qd_rad_s: tuple[float, ...]
    tcp_pose: tuple[float, ...]
    target_q_rad: tuple[float, ...]
    robot_mode: int
    safety_mode: int
    safety_status_bits: int
    runtime_state: int
    speed_scaling: float
    command_seq: int
    program_running: bool
    received_monotonic_s: float

    def age_s(self, now_monotonic_s: float | None = None) -> float:
        """Time since the sample arrived [s]."""
        now = time.monotonic() if now_monotonic_s is None else now_monotonic_s
        return now - self.received_monotonic_s

    def is_running_normally(self) -> bool:
        """Tell whether the arm is powered, unbraked, safety-normal and our program runs."""
        return (
            self.robot_mode == RobotMode.RUNNING
            and self.safety_mode in _MOVABLE_SAFETY_MODES
            and self.runtime_state == RuntimeState.PLAYING
            and self.program_running
        )

    def why_not_running(self) -> str:
        """Explain why :meth:`is_running_normally` is false ('' if it is not)."""
        reasons = []
        if self.robot_mode != RobotMode.RUNNING:
            reasons.append(f"robot_mode is {_name(RobotMode, self.robot_mode)}, not RUNNING")
        if self.safety_mode not in _MOVABLE_SAFETY_MODES:
            reasons.append(f"safety_mode is {_name(SafetyMode, self.safety_mode)}")
        if self.runtime_state != RuntimeState.PLAYING:
            reasons.append(f"runtime_state is {_name(RuntimeState, self.runtime_state)}, not PLAYING")
        if not self.program_running:
            reasons.append("the control program does not report ready")
        return "; ".join(reasons)


def _name(enum: type[IntEnum], value: int) -> str:
    try:
        return enum(value).name
    except ValueError:
        return f"unknown ({value})"


@dataclass(frozen=True)
class CommandLimits:
    """What a motion command may ask for.

    ``speed_limits_rad_s`` per joint [rad/s], ``max_accel_rad_s2`` [rad/s²],
    ``max_time_s`` the longest a speedj may last before it expires [s], and
    ``max_state_age_s`` the oldest state that a command may be based on [s].
    """

    speed_limits_rad_s: tuple[float, ...] = UR3_SPEED_LIMITS_RAD_S
    max_accel_rad_s2: float = DEFAULT_MAX_ACCEL_RAD_S2
    max_time_s: float = DEFAULT_MAX_COMMAND_TIME_S
    max_state_age_s: float = 0.1

    def __post_init__(self) -> None:
        if len(self.speed_limits_rad_s) != N_JOINTS:
            raise ValueError(f"speed_limits_rad_s needs {N_JOINTS} values")
        for value in (*self.speed_limits_rad_s, self.max_accel_rad_s2, self.max_time_s):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"command limits must be finite and > 0, got {value}")
        if not self.max_state_age_s > 0:
            raise ValueError(f"max_state_age_s must be > 0, got {self.max_state_age_s}")


def _positive_finite(name: str, value: float, upper: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError) as error:
        raise CommandRefusedError(f"{name} is not a number: {value!r}", reason="bad_argument") from error
    if not math.isfinite(value):
        raise CommandRefusedError(f"{name} is {value}", reason="non_finite")
    if not 0 < value <= upper:
        raise CommandRefusedError(f"{name} = {value:g} is outside (0, {upper:g}]", reason="over_limit")
    return value


def check_speedj(
    qd_rad_s: Sequence[float],
    accel_rad_s2: float,
    time_s: float,
    state: RobotState | None,
    limits: CommandLimits,
    now_monotonic_s: float | None = None,
) -> tuple[tuple[float, ...], float, float]:
    """Validate a speedj command; return it as ``(qd, accel, time)`` or raise.

    The one place where the refusal rules live. Raises :class:`CommandRefusedError`
    when a value is not finite, a speed exceeds its limit [rad/s], the acceleration
    [rad/s²] or time [s] is not in (0, limit], there is no state, the state is older
    than ``limits.max_state_age_s`` [s], or the robot is not running normally.
    """
    try:
        qd = tuple(float(v) for v in qd_rad_s)
    except (TypeError, ValueError) as error:
        raise CommandRefusedError(
            f"qd is not a vector of numbers: {qd_rad_s!r}", reason="bad_shape"
        ) from error
    if len(qd) != N_JOINTS:
        raise CommandRefusedError(f"qd has {len(qd)} values, need {N_JOINTS}", reason="bad_shape")
    if not all(math.isfinite(v) for v in qd):
        raise CommandRefusedError(f"qd has non-finite values: {qd}", reason="non_finite")
    over = [
        f"joint {i}: |{v:g}| > {lim:g} rad/s"
        for i, (v, lim) in enumerate(zip(qd, limits.speed_limits_rad_s, strict=True))
        if abs(v) > lim
    ]
    if over:
        raise CommandRefusedError("; ".join(over), reason="over_limit")
    accel = _positive_finite("acceleration [rad/s²]", accel_rad_s2, limits.max_accel_rad_s2)
    duration = _positive_finite("time [s]", time_s, limits.max_time_s)
    check_robot_ready(state, limits, now_monotonic_s)
    return qd, accel, duration


def check_robot_ready(
    state: RobotState | None, limits: CommandLimits, now_monotonic_s: float | None = None
) -> RobotState:
    """Raise :class:`CommandRefusedError` unless ``state`` is fresh and running normally."""
    if state is None:
        raise CommandRefusedError("no robot state received yet", reason="no_state")
    age = state.age_s(now_monotonic_s)
    if age > limits.max_state_age_s:
        raise CommandRefusedError(
            f"the latest robot state is {age * 1e3:.1f} ms old (limit {limits.max_state_age_s * 1e3:.1f} ms)",
            reason="stale_state",
        )
    if not state.is_running_normally():
        raise CommandRefusedError(state.why_not_running(), reason="not_running")
    return state


def check_decel(decel_rad_s2: float, limits: CommandLimits) -> float:
    """Validate a stop's deceleration [rad/s²]; non-finite or non-positive is refused.

    Values above the acceleration limit are clamped, not refused: a stop must not be
    refused for being too eager.
    """
    try:
        value = float(decel_rad_s2)
    except (TypeError, ValueError) as error:
        raise CommandRefusedError(
            f"deceleration is not a number: {decel_rad_s2!r}", reason="bad_argument"
        ) from error
    if not math.isfinite(value) or value <= 0:
        raise CommandRefusedError(f"deceleration must be finite and > 0, got {value}", reason="bad_argument")
    return min(value, limits.max_accel_rad_s2)


class RobotInterface(abc.ABC):
    """A UR3 that the service can read and command.

    Subclasses implement the ``_send_*`` hooks; the public commands validate first
    (:func:`check_speedj`), so no backend can forget a refusal rule. Stops are never
    refused for the robot's mode: stopping is always allowed.
    """

    def __init__(self, limits: CommandLimits | None = None):
        self.limits = limits if limits is not None else CommandLimits()

    # -- lifecycle
    @abc.abstractmethod
    def connect(self) -> None:
        """Connect (or reconnect) and wait for the first state; raise RobotConnectionError."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the arm if possible and release every resource. Idempotent."""

    def __enter__(self) -> RobotInterface:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- state
    @abc.abstractmethod
    def latest_state(self) -> RobotState | None:
        """Return the newest state, or None before the first one. Never raises."""

    def state(self) -> RobotState:
        """Return the newest state; raise RobotConnectionError if there is none."""
        state = self.latest_state()
        if state is None:
            raise RobotConnectionError("no robot state received yet")
        return state

    def state_age_s(self) -> float:
        """Age of the newest state [s]; ``inf`` if there is none."""
        state = self.latest_state()
        return math.inf if state is None else state.age_s()

    def is_running_normally(self) -> bool:
        """Tell whether the newest state is fresh and the robot may be commanded."""
        try:
            check_robot_ready(self.latest_state(), self.limits)
        except CommandRefusedError:
            return False
        return True

    # -- commands
    def speedj(self, qd_rad_s: Sequence[float], accel_rad_s2: float, time_s: float) -> int:
        """Command joint speeds ``qd`` [rad/s], reached with ``accel`` [rad/s²], for ``time`` [s].

        After ``time_s`` without a new command the arm decelerates to rest by itself.
        Returns the command's sequence number. Raises :class:`CommandRefusedError`.
        """
        qd, accel, duration = check_speedj(qd_rad_s, accel_rad_s2, time_s, self.latest_state(), self.limits)
        return self._send_speedj(qd, accel, duration)

    def speed_stop(self, decel_rad_s2: float) -> int:
        """Decelerate every joint to rest at ``decel`` [rad/s²]; returns the sequence number."""
        return self._send_speed_stop(check_decel(decel_rad_s2, self.limits))

    def stopj(self, decel_rad_s2: float) -> int:
        """Stop joint motion at ``decel`` [rad/s²] (URScript stopj); returns the sequence number."""
        return self._send_stopj(check_decel(decel_rad_s2, self.limits))

    def set_gripper(self, closed: bool) -> int:
        """Close (True) or open (False) the gripper; returns the sequence number."""
        return self._send_gripper(bool(closed))

    @abc.abstractmethod
    def _send_speedj(self, qd_rad_s: tuple[float, ...], accel_rad_s2: float, time_s: float) -> int:
        """Send a validated speedj."""

    @abc.abstractmethod
    def _send_speed_stop(self, decel_rad_s2: float) -> int:
        """Send a validated speed stop."""

    @abc.abstractmethod
    def _send_stopj(self, decel_rad_s2: float) -> int:
        """Send a validated stopj."""

    @abc.abstractmethod
    def _send_gripper(self, closed: bool) -> int:
        """Send a gripper command."""

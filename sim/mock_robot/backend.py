"""The robot backend behind the mock controller: what moves when the program commands.

A backend is a joint-space plant stepped by the controller at its motion rate. The
controller owns modes, safety and the program; the backend owns the joints. Two
implement it: the kinematic backend (``sim.mock_robot.kinematic``, the in-process
default: light, for tests) and the MuJoCo backend (``sim.mock_robot.mujoco_backend``,
the scene's UR3 and gripper; the command line's default).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BackendState:
    """The joints after a step.

    ``q_rad`` [rad], ``qd_rad_s`` [rad/s], ``target_q_rad`` / ``target_qd_rad_s`` what
    the motion controller aims at, ``tcp_pose`` flange ``(x, y, z, rx, ry, rz)`` [m,
    rad], ``limit_violation`` a message when a joint reached a position limit in the
    last step (the controller makes it a protective stop), else ''.
    """

    q_rad: tuple[float, ...]
    qd_rad_s: tuple[float, ...]
    target_q_rad: tuple[float, ...]
    target_qd_rad_s: tuple[float, ...]
    tcp_pose: tuple[float, ...]
    limit_violation: str = ""


class RobotBackend(abc.ABC):
    """A UR3 plant: velocity targets in, joint state out."""

    @abc.abstractmethod
    def set_velocity_target(self, qd_rad_s: Sequence[float] | np.ndarray, accel_rad_s2: float) -> None:
        """Accelerate towards joint speeds ``qd`` [rad/s], leading axis at ``accel`` [rad/s²].

        The same semantics as URScript ``speedj``: every joint arrives at once.
        """

    @abc.abstractmethod
    def set_position_target(self, q_rad: Sequence[float] | np.ndarray, dt_s: float) -> None:
        """Move the joint position reference to ``q`` [rad] over the next step of ``dt_s`` [s].

        What ``movej``, ``movel`` and ``servoj`` command each step; the joint speeds
        this takes are clamped to the speed limits (the reference then lags).
        """

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop the reference where it is (a finished position motion): zero speed, no ramp."""

    @abc.abstractmethod
    def halt(self) -> None:
        """Stop at once (protective stop): speeds and targets become zero."""

    @abc.abstractmethod
    def step(self, dt_s: float) -> BackendState:
        """Advance by ``dt_s`` [s]; return the new state."""

    @abc.abstractmethod
    def state(self) -> BackendState:
        """Return the current state without stepping."""

    def set_tool_digital_output(self, index: int, value: bool) -> None:  # noqa: B027
        """Drive tool digital output ``index`` (the gripper). Default: nothing to drive."""


def velocity_target(
    qd_rad_s: Sequence[float] | np.ndarray,
    accel_rad_s2: float,
    speed_limits_rad_s: np.ndarray,
    max_accel_rad_s2: float,
) -> tuple[np.ndarray, float]:
    """A commanded joint velocity made safe for a backend: (target [rad/s], accel [rad/s²]).

    A malformed or non-finite velocity becomes zero (fail closed); the velocity is clamped
    to the speed limits and the acceleration to (0, max], a bad one taking the maximum.
    """
    target = np.array(qd_rad_s, dtype=float)
    if target.shape != (6,) or not np.all(np.isfinite(target)):
        target = np.zeros(6)
    accel = float(accel_rad_s2)
    if not math.isfinite(accel) or accel <= 0:
        accel = max_accel_rad_s2
    return np.clip(target, -speed_limits_rad_s, speed_limits_rad_s), min(accel, max_accel_rad_s2)

"""A kinematic UR3: joints integrate a speedj velocity under an acceleration limit."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivers.robot import UR3_SPEED_LIMITS_RAD_S
from sim.mock_robot.backend import BackendState, RobotBackend, velocity_target
from sim.mock_robot.pose import TCPPoseModel

#: a UR3 home pose [rad]: upright arm, tool pointing down
HOME_Q_RAD: tuple[float, ...] = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
#: UR3 joint position limits [rad] (±360°)
UR3_POSITION_LIMITS_RAD: tuple[tuple[float, float], ...] = ((-2 * math.pi, 2 * math.pi),) * 6


class KinematicBackend(RobotBackend):
    """Joint positions integrate velocities; velocities slew at the commanded acceleration.

    ``speed_limits_rad_s`` clamp every target [rad/s], ``max_accel_rad_s2`` clamps the
    commanded acceleration [rad/s²], ``position_limits_rad`` stop a joint at its bound
    and report a violation. ``gripper_closed`` follows tool digital output 0.
    ``actual_TCP_pose`` comes from ``tcp_pose`` (Pinocchio's UR3 by default).
    """

    def __init__(
        self,
        q0_rad: Sequence[float] = HOME_Q_RAD,
        speed_limits_rad_s: Sequence[float] = UR3_SPEED_LIMITS_RAD_S,
        max_accel_rad_s2: float = 40.0,
        position_limits_rad: Sequence[tuple[float, float]] = UR3_POSITION_LIMITS_RAD,
        tcp_pose: TCPPoseModel | None = None,
    ):
        self._tcp_pose = tcp_pose if tcp_pose is not None else TCPPoseModel()
        self._q = np.array(q0_rad, dtype=float)
        self._qd = np.zeros(6)
        self._target_qd = np.zeros(6)
        self._accel = 1.0
        self._speed_limits = np.array(speed_limits_rad_s, dtype=float)
        self._max_accel = float(max_accel_rad_s2)
        limits = np.array(position_limits_rad, dtype=float)
        self._q_min, self._q_max = limits[:, 0], limits[:, 1]
        self.tool_outputs = [False, False]
        self._position_qd: np.ndarray | None = None
        self._state = self._make_state("")

    @property
    def gripper_closed(self) -> bool:
        """Tool digital output 0, which drives the gripper."""
        return self.tool_outputs[0]

    def set_velocity_target(self, qd_rad_s: Sequence[float] | np.ndarray, accel_rad_s2: float) -> None:
        """Aim at ``qd`` [rad/s], clamped to the speed limits, slewing at ``accel`` [rad/s²]."""
        self._position_qd = None
        self._target_qd, self._accel = velocity_target(
            qd_rad_s, accel_rad_s2, self._speed_limits, self._max_accel
        )

    def set_position_target(self, q_rad: Sequence[float] | np.ndarray, dt_s: float) -> None:
        """Reach ``q`` [rad] at the end of the next step (speeds clamped to the limits)."""
        target = np.array(q_rad, dtype=float)
        if target.shape != (6,) or not np.all(np.isfinite(target)) or dt_s <= 0:
            self.hold()
            return
        qd = np.clip((target - self._q) / dt_s, -self._speed_limits, self._speed_limits)
        self._position_qd = qd

    def hold(self) -> None:
        """Stand still where the joints are."""
        self._qd = np.zeros(6)
        self._target_qd = np.zeros(6)
        self._position_qd = None

    def halt(self) -> None:
        """Stop at once."""
        self._position_qd = None
        self._qd = np.zeros(6)
        self._target_qd = np.zeros(6)
        self._state = self._make_state("")

    def step(self, dt_s: float) -> BackendState:
        """Slew the speeds (leading axis), integrate the positions, enforce the limits.

        A position target (:meth:`set_position_target`) is reached exactly in the step.
        """
        if self._position_qd is not None:
            qd_new = self._position_qd
            self._target_qd = qd_new
            self._position_qd = None
            q_new = self._q + qd_new * dt_s
        else:
            dv = self._target_qd - self._qd
            largest = float(np.max(np.abs(dv)))
            max_dv = self._accel * dt_s
            if largest > max_dv:
                dv *= max_dv / largest
            qd_new = self._qd + dv
            q_new = self._q + 0.5 * (self._qd + qd_new) * dt_s
        violation = ""
        below, above = q_new < self._q_min, q_new > self._q_max
        if np.any(below | above):
            joint = int(np.argmax(below | above))
            violation = f"joint {joint} reached its position limit ({q_new[joint]:+.3f} rad)"
            q_new = np.clip(q_new, self._q_min, self._q_max)
            qd_new = np.zeros(6)
            self._target_qd = np.zeros(6)
        self._q, self._qd = q_new, qd_new
        self._state = self._make_state(violation)
        return self._state

    def state(self) -> BackendState:
        """Return the state after the last step."""
        return self._state

    def set_tool_digital_output(self, index: int, value: bool) -> None:
        """Set tool output ``index`` (0 or 1)."""
        if index in (0, 1):
            self.tool_outputs[index] = bool(value)

    def _make_state(self, violation: str) -> BackendState:
        q = tuple(float(v) for v in self._q)
        return BackendState(
            q_rad=q,
            qd_rad_s=tuple(float(v) for v in self._qd),
            target_q_rad=q,
            target_qd_rad_s=tuple(float(v) for v in self._target_qd),
            tcp_pose=self._tcp_pose(q),
            limit_violation=violation,
        )

"""The direct, in-process simulated robot: :class:`SimRobot` behind :class:`RobotInterface`.

The service and the experiments talk to a :class:`~drivers.robot.RobotInterface`; this
backend carries its commands out on a :class:`~sim.scene.Simulation` without any
socket. Physics runs in lockstep with the caller: nothing moves between calls, and
:meth:`SimRobot.advance` steps the physics by a given duration. Because the simulated
world is frozen between calls, the state is always exactly current, so each state is
stamped with the host clock when it is read (its age is zero, whatever the caller
spent computing); the simulated controller clock is ``timestamp_s``.

URScript semantics that matter for a control loop are kept: ``speedj(qd, a, t)``
accelerates the leading axis at ``a`` [rad/s²] and, after ``t`` [s] without a new
command, decelerates to rest by itself at the same ``a`` (the UR watchdog-like expiry);
``stopj``/``speed_stop`` decelerate to rest; a protective stop (emulated with
:meth:`SimRobot.protective_stop`) stops the arm, and every speedj is refused until
:meth:`SimRobot.unlock_protective_stop`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import mujoco
import numpy as np

from drivers.robot import CommandLimits, RobotInterface, RobotMode, RobotState, RuntimeState, SafetyMode
from sim.scene import Simulation
from vscbf_service.errors import RobotConnectionError

#: called after every physics step of :meth:`SimRobot.advance` with the simulation's data
StepHook = Callable[[mujoco.MjData], None]


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis · angle) [rad] of a rotation matrix, as UR's TCP pose uses."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, dtype=float).reshape(-1))
    w, xyz = quat[0], quat[1:]
    s = float(np.linalg.norm(xyz))
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * math.atan2(s, w)
    if angle > math.pi:  # the shorter way round
        angle -= 2.0 * math.pi
    return xyz / s * angle


class SimRobot(RobotInterface):
    """A UR3 in a MuJoCo :class:`Simulation`, commanded through the robot interface.

    ``gripper_open_m`` is the finger opening of an open gripper [m] (default: the
    scene's start opening); a closed gripper is commanded to 0 m and stops on what it
    holds.
    """

    def __init__(
        self,
        sim: Simulation,
        limits: CommandLimits | None = None,
        *,
        gripper_open_m: float | None = None,
    ):
        super().__init__(limits)
        self.sim = sim
        self.gripper_open_m = (
            sim.scene.robot.gripper_opening_m if gripper_open_m is None else float(gripper_open_m)
        )
        self._connected = False
        self._seq = 0
        self._expires_at_s = math.inf
        self._expiry_decel = 1.0
        self._safety_mode = SafetyMode.NORMAL
        self._gripper_closed = False

    # -- lifecycle
    def connect(self) -> None:
        """Connect: the arm is powered and running, the control program plays."""
        self._connected = True

    def close(self) -> None:
        """Stop the arm (at the acceleration limit) and disconnect. Idempotent."""
        if self._connected:
            self.sim.stopj(self.limits.max_accel_rad_s2)
            self._expires_at_s = math.inf
        self._connected = False

    @property
    def connected(self) -> bool:
        """Whether :meth:`connect` was called (and not :meth:`close`)."""
        return self._connected

    # -- state
    def latest_state(self) -> RobotState | None:
        """The current simulated state (None before :meth:`connect`)."""
        if not self._connected:
            return None
        sim = self.sim
        R, p = sim.flange_pose()
        q = tuple(float(v) for v in sim.q)
        running = self._safety_mode == SafetyMode.NORMAL
        return RobotState(
            timestamp_s=sim.time_s,
            q_rad=q,
            qd_rad_s=tuple(float(v) for v in sim.qd),
            tcp_pose=(*(float(v) for v in p), *(float(v) for v in rotation_vector(R))),
            target_q_rad=q,
            robot_mode=RobotMode.RUNNING,
            safety_mode=self._safety_mode,
            safety_status_bits=1 << (0 if running else 2),
            runtime_state=RuntimeState.PLAYING,
            speed_scaling=1.0,
            command_seq=self._seq,
            program_running=True,
            received_monotonic_s=time.monotonic(),
        )

    @property
    def gripper_closed(self) -> bool:
        """Whether the last gripper command was to close."""
        return self._gripper_closed

    # -- lockstep physics
    def advance(self, duration_s: float, on_step: StepHook | None = None) -> None:
        """Step the physics by ``duration_s`` [s] (a whole number of physics steps).

        A speedj whose time runs out during the interval decelerates to rest from
        then on. ``on_step`` is called after every physics step (e.g. a contact check).
        """
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"advance needs a finite duration > 0 s, got {duration_s}")
        sim = self.sim
        n = max(1, round(duration_s / sim.dt))
        for _ in range(n):
            if sim.time_s + 0.5 * sim.dt >= self._expires_at_s:
                sim.stopj(self._expiry_decel)
                self._expires_at_s = math.inf
            sim.step()
            if on_step is not None:
                on_step(sim.data)

    # -- fault emulation
    def protective_stop(self) -> None:
        """Emulate a protective stop: the arm stops, speedj is refused until unlocked."""
        self._safety_mode = SafetyMode.PROTECTIVE_STOP
        self.sim.stopj(self.limits.max_accel_rad_s2)
        self._expires_at_s = math.inf

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop (the dashboard's ``unlock protective stop``)."""
        self._safety_mode = SafetyMode.NORMAL

    # -- command hooks (validated by the base class)
    def _require_connection(self) -> None:
        if not self._connected:
            raise RobotConnectionError("the simulated robot is not connected (call connect())")

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _send_speedj(self, qd_rad_s: tuple[float, ...], accel_rad_s2: float, time_s: float) -> int:
        self._require_connection()
        self.sim.speedj(qd_rad_s, accel_rad_s2)
        self._expires_at_s = self.sim.time_s + time_s
        self._expiry_decel = accel_rad_s2
        return self._next_seq()

    def _send_speed_stop(self, decel_rad_s2: float) -> int:
        self._require_connection()
        self.sim.stopj(decel_rad_s2)
        self._expires_at_s = math.inf
        return self._next_seq()

    def _send_stopj(self, decel_rad_s2: float) -> int:
        return self._send_speed_stop(decel_rad_s2)

    def _send_gripper(self, closed: bool) -> int:
        self._require_connection()
        self.sim.set_gripper(0.0 if closed else self.gripper_open_m)
        self._gripper_closed = closed
        return self._next_seq()

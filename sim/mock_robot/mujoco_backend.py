"""The mock robot's MuJoCo backend: the scene's UR3 (``sim.scene.Simulation``) as the plant.

The controller steps it at its motion rate (one 2 ms physics step per 500 Hz tick, four
per 125 Hz CB3 tick). A speedj becomes :meth:`Simulation.speedj`: the scene's
``intvelocity`` servos follow the commanded velocity, which ramps at the commanded
acceleration of the leading axis, so what the mock reports is physics, not an
integrator: servo lag, gravity-compensated dynamics, a gripper that stops on what
it holds.

Safety, like the real controller's joint limits: the *position limits* are the model's joint
ranges less ``limit_margin_rad`` (MuJoCo's own limits and the servo's ``actrange``
would otherwise hold the joint softly at the range and nothing would be noticed). A
joint past its limit and still commanded or moving outwards is a violation; the
controller turns it into a protective stop, the arm halts where it is, and commands
back inside the range are accepted after the stop is unlocked.

The tool digital output ``gripper_output`` drives the gripper: on closes the fingers
(to 0 m, they stop on an object), off opens them to ``gripper_open_m``. The control
program sets it (``set_tool_digital_out``), and so does an RTDE client that writes
``tool_digital_output`` with its mask.

:attr:`MuJoCoBackend.simulation` is the live physics, for a renderer that draws the
camera from the same state; read it under :attr:`MuJoCoBackend.lock` when the mock
runs in real time on its own thread.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from drivers.robot import UR3_SPEED_LIMITS_RAD_S
from sim.mock_robot.backend import BackendState, RobotBackend, velocity_target
from sim.mock_robot.pose import TCPPoseModel
from sim.scene import ARM_JOINTS, SceneSpec, Simulation, load_scene

#: how far inside the model's joint ranges the safety position limits lie [rad]
DEFAULT_LIMIT_MARGIN_RAD = 0.01
#: a joint moving slower than this does not count as moving outwards [rad/s]
_MOVING_RAD_S = 1e-3
#: an acceleration that reaches any commanded speed within one physics step [rad/s²]
_INSTANT_RAD_S2 = 1e9
#: MuJoCo's warnings that mean it found the state unusable and reset it
_DIVERGENCE_WARNINGS = np.array(
    [
        int(mujoco.mjtWarning.mjWARN_BADQACC),
        int(mujoco.mjtWarning.mjWARN_BADQPOS),
        int(mujoco.mjtWarning.mjWARN_BADQVEL),
    ]
)


class MuJoCoBackend(RobotBackend):
    """The UR3 of a MuJoCo scene, commanded like URScript ``speedj``.

    ``scene`` is a :class:`SceneSpec` or a scene name/path for :func:`load_scene`;
    ``model`` a compiled model of it (built if None). ``q0_rad`` the start pose [rad]
    (default the scene's). ``speed_limits_rad_s`` clamp every target [rad/s],
    ``max_accel_rad_s2`` clamps the commanded acceleration [rad/s²].
    ``position_limits_rad`` ``(lo, hi)`` per joint [rad] (default: the model's joint
    ranges shrunk by ``limit_margin_rad``). ``gripper_output`` is the tool digital
    output that drives the gripper; ``gripper_open_m`` the opening when it is off [m]
    (default the scene's start opening).
    """

    def __init__(
        self,
        scene: SceneSpec | str | Path = "paper",
        *,
        model: mujoco.MjModel | None = None,
        q0_rad: Sequence[float] | None = None,
        speed_limits_rad_s: Sequence[float] = UR3_SPEED_LIMITS_RAD_S,
        max_accel_rad_s2: float = 40.0,
        position_limits_rad: Sequence[tuple[float, float]] | None = None,
        limit_margin_rad: float = DEFAULT_LIMIT_MARGIN_RAD,
        gripper_output: int = 0,
        gripper_open_m: float | None = None,
        tcp_pose: TCPPoseModel | None = None,
    ):
        spec = scene if isinstance(scene, SceneSpec) else load_scene(scene)
        self.lock = threading.RLock()
        self._sim = Simulation(spec, model)
        m = self._sim.model
        joint_ids = [m.joint(j).id for j in ARM_JOINTS]
        actuator_ids = [m.actuator(j.removesuffix("_joint")).id for j in ARM_JOINTS]
        self._qadr = np.array([m.jnt_qposadr[j] for j in joint_ids])
        self._dadr = np.array([m.jnt_dofadr[j] for j in joint_ids])
        self._act_ids = np.array(actuator_ids)
        self._actadr = np.array([m.actuator_actadr[a] for a in actuator_ids])
        if position_limits_rad is None:
            ranges = np.array([m.jnt_range[j] for j in joint_ids], dtype=float)
            limits = np.column_stack((ranges[:, 0] + limit_margin_rad, ranges[:, 1] - limit_margin_rad))
        else:
            limits = np.array(position_limits_rad, dtype=float)
        if limits.shape != (6, 2) or not np.all(limits[:, 0] < limits[:, 1]):
            raise ValueError(f"position limits must be 6 (lo, hi) pairs with lo < hi, got {limits.tolist()}")
        self._q_min, self._q_max = limits[:, 0].copy(), limits[:, 1].copy()
        self._speed_limits = np.array(speed_limits_rad_s, dtype=float)
        self._max_accel = float(max_accel_rad_s2)
        self._target_qd = np.zeros(6)
        if gripper_output not in (0, 1):
            raise ValueError(f"gripper_output must be 0 or 1, got {gripper_output}")
        self.gripper_output = gripper_output
        open_m = spec.robot.gripper_opening_m if gripper_open_m is None else gripper_open_m
        self.gripper_open_m = float(open_m)
        self.tool_outputs = [False, False]
        self._tcp_pose = tcp_pose if tcp_pose is not None else TCPPoseModel()
        self.reset(q0_rad)

    # ------------------------------------------------------------------ the physics

    @property
    def simulation(self) -> Simulation:
        """The live simulation (hold :attr:`lock` while reading it from another thread)."""
        return self._sim

    @property
    def position_limits_rad(self) -> tuple[tuple[float, float], ...]:
        """The safety position limits ``(lo, hi)`` per joint [rad]."""
        return tuple((float(lo), float(hi)) for lo, hi in zip(self._q_min, self._q_max, strict=True))

    @property
    def gripper_closed(self) -> bool:
        """Whether the gripper's tool output is on (the fingers are closing or closed)."""
        return self.tool_outputs[self.gripper_output]

    @property
    def gripper_opening_m(self) -> float:
        """The measured distance between the finger pads [m]."""
        with self.lock:
            return self._sim.gripper_opening_m

    def reset(self, q0_rad: Sequence[float] | None = None) -> None:
        """Back to the scene's start (or ``q0`` [rad]) at rest, gripper output off."""
        with self.lock:
            self._sim.reset(q0_rad)
            self._target_qd = np.zeros(6)
            self.tool_outputs = [False, False]
            self._sim.set_gripper(self.gripper_open_m)
            self._state = self._make_state("")

    # ------------------------------------------------------------------ RobotBackend

    def set_velocity_target(self, qd_rad_s: Sequence[float] | np.ndarray, accel_rad_s2: float) -> None:
        """Aim at ``qd`` [rad/s], clamped to the speed limits, ramping at ``accel`` [rad/s²]."""
        target, accel = velocity_target(qd_rad_s, accel_rad_s2, self._speed_limits, self._max_accel)
        with self.lock:
            self._target_qd = target
            self._sim.speedj(target, accel)

    def set_position_target(self, q_rad: Sequence[float] | np.ndarray, dt_s: float) -> None:
        """Move the servos' position reference to ``q`` [rad] over the next ``dt_s`` [s].

        The reference (the actuators' activation) integrates the velocity command, so a
        command of (q − reference) / dt, set at once, lands it on ``q`` after the step.
        """
        target = np.array(q_rad, dtype=float)
        if target.shape != (6,) or not np.all(np.isfinite(target)) or dt_s <= 0:
            self.hold()
            return
        with self.lock:
            reference = self._sim.data.act[self._actadr]
            qd = np.clip((target - reference) / dt_s, -self._speed_limits, self._speed_limits)
            self._target_qd = qd
            self._sim.speedj(qd, _INSTANT_RAD_S2)

    def hold(self) -> None:
        """Stop the reference where it is: zero velocity command at once."""
        with self.lock:
            self._target_qd = np.zeros(6)
            self._sim.speedj(self._target_qd, _INSTANT_RAD_S2)

    def halt(self) -> None:
        """Stop at once where the arm is: no velocity, no command, the servo holds this pose."""
        with self.lock:
            data = self._sim.data
            self._target_qd = np.zeros(6)
            self._sim.speedj(self._target_qd)
            data.ctrl[self._act_ids] = 0.0
            data.act[self._actadr] = data.qpos[self._qadr]
            data.qvel[self._dadr] = 0.0
            mujoco.mj_forward(self._sim.model, data)
            self._state = self._make_state("")

    def step(self, dt_s: float) -> BackendState:
        """Advance the physics by ``dt_s`` [s]; report a position-limit violation.

        ``dt_s`` must be a whole number of physics steps, so that the controller's clock
        stays the physics clock; raises ValueError otherwise.
        """
        steps = dt_s / self._sim.dt
        if round(steps) < 1 or abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"the motion period {dt_s} s is not a whole number of physics steps ({self._sim.dt} s)"
            )
        with self.lock:
            resets = self._divergences()
            self._sim.step(dt_s)
            q, qd = self._sim.q, self._sim.qd
            violation = ""
            if self._divergences() != resets or not np.isfinite(q.sum() + qd.sum()):
                # MuJoCo resets diverged data itself (the arm jumps): a protective stop
                violation = "the simulation diverged (MuJoCo reset its state)"
                self.halt()
            else:
                outward = (q > self._q_max).astype(float) - (q < self._q_min)
                pushing = np.maximum(self._target_qd * outward, qd * outward - _MOVING_RAD_S) > 0
                if pushing.any():
                    joint = int(np.argmax(pushing))
                    lo, hi = self._q_min[joint], self._q_max[joint]
                    violation = (
                        f"joint {joint} reached its position limit ({q[joint]:+.3f} rad,"
                        f" limits [{lo:+.3f}, {hi:+.3f}])"
                    )
                    self.halt()
            self._state = self._make_state(violation)
            return self._state

    def state(self) -> BackendState:
        """Return the state after the last step."""
        return self._state

    def set_tool_digital_output(self, index: int, value: bool) -> None:
        """Set tool output ``index`` (0 or 1); the gripper's output closes or opens it."""
        if index not in (0, 1):
            return
        with self.lock:
            self.tool_outputs[index] = bool(value)
            if index == self.gripper_output:
                self._sim.set_gripper(0.0 if value else self.gripper_open_m)

    # ------------------------------------------------------------------ helpers

    def _divergences(self) -> int:
        return int(self._sim.data.warning.number[_DIVERGENCE_WARNINGS].sum())

    def _make_state(self, violation: str) -> BackendState:
        data = self._sim.data
        q = data.qpos[self._qadr]
        return BackendState(
            q_rad=tuple(q.tolist()),
            qd_rad_s=tuple(data.qvel[self._dadr].tolist()),
            # the servo's position reference and the ramped velocity command: what
            # the motion controller aims at now
            target_q_rad=tuple(data.act[self._actadr].tolist()),
            target_qd_rad_s=tuple(data.ctrl[self._act_ids].tolist()),
            tcp_pose=self._tcp_pose(q),
            limit_violation=violation,
        )

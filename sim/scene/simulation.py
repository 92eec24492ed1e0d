"""The running scene: MuJoCo stepping with ``speedj`` emulated as the UR controller does."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from sim.scene.mjcf import build_model
from sim.scene.spec import SceneSpec
from sim.scene.ur3 import ARM_JOINTS, GRIPPER_MAX_OPENING_M

# --------------------------------------------------------------------------- simulation


class Simulation:
    """A running scene: speedj-like arm commands, a gripper, and the physics clock.

    ``speedj(qd, a)`` sets the target joint velocity [rad/s]; every physics step the
    commanded velocity moves towards it with the leading axis accelerating at
    ``a`` [rad/s²] (the other joints scaled to arrive together), as URScript does.
    """

    def __init__(self, scene: SceneSpec, model: mujoco.MjModel | None = None):
        self.scene = scene
        self.model = model if model is not None else build_model(scene)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_act = np.array([m.actuator(j.removesuffix("_joint")).id for j in ARM_JOINTS])
        self._finger_act = np.array([m.actuator(f"finger_{s}").id for s in ("left", "right")])
        self._finger_q = np.array([m.jnt_qposadr[m.joint(f"finger_{s}_joint").id] for s in ("left", "right")])
        self._tool0 = m.body("tool0").id
        self.reset()

    @property
    def dt(self) -> float:
        """Physics time step [s]."""
        return float(self.model.opt.timestep)

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        """Arm joint positions [rad]."""
        return self.data.qpos[self._qadr].copy()

    @property
    def qd(self) -> np.ndarray:
        """Arm joint velocities [rad/s]."""
        return self.data.qvel[self._dadr].copy()

    @property
    def commanded_qd(self) -> np.ndarray:
        """The ramped velocity command that the servos follow now [rad/s]."""
        return self.data.ctrl[self._arm_act].copy()

    def reset(self, q: Sequence[float] | None = None) -> None:
        """Back to the scene's start (or to joint pose ``q`` [rad]), at rest."""
        mujoco.mj_resetData(self.model, self.data)
        q0 = np.asarray(self.scene.robot.start_q_rad if q is None else q, dtype=float)
        self.data.qpos[self._qadr] = q0
        self.data.act[self.model.actuator_actadr[self._arm_act]] = q0
        self._target_qd = np.zeros(6)
        self._ramping = True
        self._acceleration = self.scene.robot.acceleration_rad_s2
        self.set_gripper(self.scene.robot.gripper_opening_m)
        s = (GRIPPER_MAX_OPENING_M - self.scene.robot.gripper_opening_m) / 2
        self.data.qpos[self._finger_q] = s
        mujoco.mj_forward(self.model, self.data)

    def speedj(self, qd: Sequence[float] | np.ndarray, acceleration_rad_s2: float | None = None) -> None:
        """Accelerate to joint velocities ``qd`` [rad/s] and keep them (URScript speedj)."""
        qd_arr = np.asarray(qd, dtype=float)
        if qd_arr.shape != (6,) or not np.all(np.isfinite(qd_arr)):
            raise ValueError(f"speedj needs 6 finite joint velocities, got {qd}")
        self._target_qd = qd_arr
        self._ramping = True
        if acceleration_rad_s2 is not None:
            if acceleration_rad_s2 <= 0:
                raise ValueError(f"speedj acceleration must be > 0, got {acceleration_rad_s2}")
            self._acceleration = float(acceleration_rad_s2)

    def stopj(self, acceleration_rad_s2: float | None = None) -> None:
        """Decelerate to rest."""
        self.speedj(np.zeros(6), acceleration_rad_s2)

    def set_gripper(self, opening_m: float) -> None:
        """Command the distance between the finger pads [m] (0 closes fully)."""
        opening = min(max(opening_m, 0.0), GRIPPER_MAX_OPENING_M)
        self.data.ctrl[self._finger_act] = (GRIPPER_MAX_OPENING_M - opening) / 2

    @property
    def gripper_opening_m(self) -> float:
        """Measured distance between the finger pads [m]."""
        return float(GRIPPER_MAX_OPENING_M - self.data.qpos[self._finger_q].sum())

    def step(self, duration_s: float | None = None) -> None:
        """Advance the physics by ``duration_s`` [s] (one step if None).

        The arm's velocity commands ramp to the speedj target at the acceleration limit;
        once there they stay (the ramp is skipped until the next :meth:`speedj`).
        """
        n = 1 if duration_s is None else max(1, round(duration_s / self.dt))
        ctrl = self.data.ctrl
        step_dv = self._acceleration * self.dt
        model, data = self.model, self.data
        for _ in range(n):
            if self._ramping:
                current = ctrl[self._arm_act]
                delta = self._target_qd - current
                lead = float(np.max(np.abs(delta)))
                if lead <= step_dv:
                    ctrl[self._arm_act] = self._target_qd
                    self._ramping = False
                else:
                    ctrl[self._arm_act] = current + delta * (step_dv / lead)
            mujoco.mj_step(model, data)

    def flange_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (3x3) and position (3,) [m] of ``tool0`` in the base frame."""
        return self.data.xmat[self._tool0].reshape(3, 3).copy(), self.data.xpos[self._tool0].copy()

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Rotation and position [m] of a body in the base frame."""
        b = self.model.body(name).id
        return self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy()

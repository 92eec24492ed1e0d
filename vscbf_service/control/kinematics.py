"""UR3 kinematics from Pinocchio and example-robot-data's ``ur3_robot.urdf``.

Nothing here is hand-derived: poses and Jacobians come from Pinocchio. The base
frame is the URDF's ``base`` frame (the UR DH base), the flange is ``tool0``.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from vscbf_service.errors import KinematicsError

_UR3_URDF = "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur3_robot.urdf"


def ur3_urdf_path() -> Path:
    """Path of example-robot-data's ``ur3_robot.urdf``."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as error:
        raise KinematicsError("example-robot-data is not installed") from error
    path = Path(str(dist.locate_file(_UR3_URDF)))
    if not path.is_file():
        raise KinematicsError(f"example-robot-data has no UR3 model at {path}")
    return path


class FlangeState(NamedTuple):
    """Flange pose and Jacobian at one joint vector.

    ``R`` (3x3) and ``xi`` (3,) [m] give T_e = [R xi; 0 1], the flange in the base
    frame. ``J_local`` (6xn) is the flange Jacobian in the flange (LOCAL) frame, rows
    [v; ω]: linear velocity [m/s] and angular velocity [rad/s] per joint rate [rad/s].
    """

    q: np.ndarray
    R: np.ndarray
    xi: np.ndarray
    J_local: np.ndarray

    @property
    def J_v(self) -> np.ndarray:
        """Linear part of the LOCAL Jacobian (3xn)."""
        return self.J_local[:3]

    @property
    def J_w(self) -> np.ndarray:
        """Angular part of the LOCAL Jacobian (3xn)."""
        return self.J_local[3:]


class UR3Kinematics:
    """Forward kinematics and the LOCAL flange Jacobian of a UR3."""

    def __init__(self, flange_frame: str = "tool0", base_frame: str = "base"):
        self.model = pin.buildModelFromUrdf(str(ur3_urdf_path()))
        self.data = self.model.createData()
        names = [f.name for f in self.model.frames]
        for frame in (flange_frame, base_frame):
            if not self.model.existFrame(frame):
                raise KinematicsError(f"UR3 model has no frame {frame!r} (frames: {', '.join(names)})")
        self._flange_id = self.model.getFrameId(flange_frame)
        self._base_id = self.model.getFrameId(base_frame)
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        # The URDF's world is base_link; the UR "base" frame is fixed to it. Poses are
        # reported in "base", so compose with its inverse (a constant).
        self._world_to_base = self.data.oMf[self._base_id].inverse()
        self.nq = self.model.nq
        self.lower_limits_rad = np.array(self.model.lowerPositionLimit)
        self.upper_limits_rad = np.array(self.model.upperPositionLimit)

    def _checked(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise KinematicsError(f"joint vector must have shape ({self.nq},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise KinematicsError(f"joint vector has non-finite entries: {q}")
        return q

    def flange_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation R (3x3) and position ξ (3,) [m] of the flange in the base frame."""
        q = self._checked(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        pose = self._world_to_base * self.data.oMf[self._flange_id]
        return np.array(pose.rotation), np.array(pose.translation)

    def state(self, q: np.ndarray) -> FlangeState:
        """Pose and LOCAL Jacobian at ``q`` [rad]."""
        q = self._checked(q)
        pin.computeJointJacobians(self.model, self.data, q)  # also forward kinematics
        oMf = pin.updateFramePlacement(self.model, self.data, self._flange_id)
        J = pin.getFrameJacobian(self.model, self.data, self._flange_id, pin.LOCAL)
        pose = self._world_to_base * oMf
        return FlangeState(q.copy(), np.array(pose.rotation), np.array(pose.translation), np.array(J))

"""``actual_TCP_pose`` as the UR controller reports it, from Pinocchio's UR3 model.

The controller reports the TCP in its base frame as ``(x, y, z, rx, ry, rz)``:
position [m] and rotation vector (axis × angle, angle in [0, π]) [rad]. With no TCP
offset configured, the TCP is the flange, ``tool0`` of ``ur3_robot.urdf``; the pose
comes from :class:`vscbf_service.control.kinematics.UR3Kinematics`, never from hand-written
kinematics.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from vscbf_service.control.kinematics import UR3Kinematics


class TCPPoseModel:
    """Map joint angles [rad] to the controller's ``actual_TCP_pose`` (flange, no offset).

    One instance per thread: it owns Pinocchio data that every call overwrites.
    """

    def __init__(self, kinematics: UR3Kinematics | None = None):
        self.kinematics = kinematics if kinematics is not None else UR3Kinematics()

    def __call__(self, q_rad: Sequence[float] | np.ndarray) -> tuple[float, ...]:
        """Return ``(x, y, z, rx, ry, rz)`` [m, rad] of the flange at ``q`` [rad]."""
        R, p = self.kinematics.flange_pose(np.asarray(q_rad, dtype=float))
        return (*p.tolist(), *pin.log3(R).tolist())

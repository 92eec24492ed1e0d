"""The UR3 as the scene builds it: joints, links (``ur3_robot.urdf``), servo gains, gripper size."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from vscbf_service.control.camera_model import rpy_matrix
from vscbf_service.control.kinematics import ur3_urdf_path

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
#: bodies whose distance to the obstacles is the true clearance
ROBOT_CLEARANCE_BODIES = (
    "tool0",
    "gripper",
    "finger_left",
    "finger_right",
    "camera",
    "wrist_3_link",
)
CAMERA_NAME = "d435i"


# --------------------------------------------------------------------------- UR3 data

# (body, parent, xyz, rpy, axis, range, mass, com, diag inertia, mesh) from ur3_robot.urdf
_LINKS: tuple[
    tuple[
        str,
        str,
        tuple[float, ...],
        tuple[float, ...],
        tuple[float, ...],
        tuple[float, float],
        float,
        tuple[float, ...],
        tuple[float, ...],
        str,
    ],
    ...,
] = (
    (
        "shoulder_link",
        "shoulder_pan_joint",
        (0, 0, 0.1519),
        (0, 0, 0),
        (0, 0, 1),
        (-2 * math.pi, 2 * math.pi),
        2.0,
        (0, 0, 0),
        (0.0080931634294, 0.0080931634294, 0.005625),
        "shoulder",
    ),
    (
        "upper_arm_link",
        "shoulder_lift_joint",
        (0, 0.1198, 0),
        (0, math.pi / 2, 0),
        (0, 1, 0),
        (-2 * math.pi, 2 * math.pi),
        3.42,
        (0, 0, 0.121825),
        (0.0217284832211, 0.0217284832211, 0.00961875),
        "upperarm",
    ),
    (
        "forearm_link",
        "elbow_joint",
        (0, -0.0925, 0.24365),
        (0, 0, 0),
        (0, 1, 0),
        (-math.pi, math.pi),
        1.26,
        (0, 0, 0.106625),
        (0.00654680644378, 0.00654680644378, 0.00354375),
        "forearm",
    ),
    (
        "wrist_1_link",
        "wrist_1_joint",
        (0, 0, 0.21325),
        (0, math.pi / 2, 0),
        (0, 1, 0),
        (-2 * math.pi, 2 * math.pi),
        0.8,
        (0, 0, 0),
        (0.002084999166, 0.002084999166, 0.00225),
        "wrist1",
    ),
    (
        "wrist_2_link",
        "wrist_2_joint",
        (0, 0.08505, 0),
        (0, 0, 0),
        (0, 0, 1),
        (-2 * math.pi, 2 * math.pi),
        0.8,
        (0, 0, 0),
        (0.002084999166, 0.002084999166, 0.00225),
        "wrist2",
    ),
    (
        "wrist_3_link",
        "wrist_3_joint",
        (0, 0, 0.08535),
        (0, 0, 0),
        (0, 1, 0),
        (-2 * math.pi, 2 * math.pi),
        0.35,
        (0, 0, 0),
        (0.000912187135125, 0.000912187135125, 0.000984375),
        "wrist3",
    ),
)
_JOINT_LIMITS_RAD = tuple(link[5] for link in _LINKS)
#: servo stiffness [N·m/rad] and damping [N·m·s/rad] of the speedj emulation, per joint
_SERVO_KP = (4000.0, 4000.0, 2000.0, 500.0, 500.0, 500.0)
_SERVO_KV = (80.0, 80.0, 40.0, 10.0, 10.0, 10.0)
_ARMATURE = (0.2, 0.2, 0.1, 0.02, 0.02, 0.02)

GRIPPER_MAX_OPENING_M = 0.09
_PALM_LENGTH_M = 0.04
_FINGER_LENGTH_M = 0.06
_FINGER_THICKNESS_M = 0.008
#: the tool centre point in the flange frame [m]: between the fingertips, 1 cm inside their
#: ends (the grasp point); y_ξ is its image (MATH.md §10)
TCP_IN_FLANGE_M = (0.0, 0.0, _PALM_LENGTH_M + _FINGER_LENGTH_M - 0.01)


def _fmt(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.10g}" for v in values)


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(-1))
    return q


def _rpy_quat(rpy: Sequence[float]) -> str:
    return _fmt(_quat(rpy_matrix(np.asarray(rpy, dtype=float))))


def _yaw_quat(yaw: float) -> str:
    return _fmt((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))


def _mesh_dir() -> Path:
    return ur3_urdf_path().parent.parent / "meshes" / "ur3" / "collision"

"""UR3 forward kinematics from its DH parameters, for the mock's ``actual_TCP_pose``.

DH values as FACTS.md lists them (robotics-toolbox-python ``models/DH/UR3.py``):
the controller reports the flange (no TCP offset) in its base frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

D_M = (0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819)
A_M = (0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0)
ALPHA_RAD = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


def flange_transform(q_rad: Sequence[float]) -> np.ndarray:
    """Return the 4x4 flange pose in the base frame at joint angles ``q`` [rad]."""
    T = np.eye(4)
    for theta, d, a, alpha in zip(q_rad, D_M, A_M, ALPHA_RAD, strict=True):
        ct, st = math.cos(theta), math.sin(theta)
        ca, sa = math.cos(alpha), math.sin(alpha)
        T = T @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return T


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Return the rotation vector (axis × angle [rad]) of a rotation matrix."""
    cos_angle = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    angle = math.acos(cos_angle)
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:
        # near π the skew part vanishes: take the axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        for j in range(3):
            if j != i and R[i, j] + R[j, i] < 0:
                axis[j] = -axis[j]
        return axis / np.linalg.norm(axis) * angle
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return skew / (2.0 * math.sin(angle)) * angle


def tcp_pose(q_rad: Sequence[float]) -> tuple[float, ...]:
    """Return ``(x, y, z, rx, ry, rz)``: flange position [m] and rotation vector [rad]."""
    T = flange_transform(q_rad)
    return (*(float(v) for v in T[:3, 3]), *(float(v) for v in rotation_vector(T[:3, :3])))

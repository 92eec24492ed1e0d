"""Scripted Cartesian motions of the flange: resolved-rate velocities and their goals.

The task's approach, lift, lower and retreat moves (``vscbf_service.task.sequencer``): a capped
proportional twist mapped through the flange Jacobian's pseudo-inverse, passed to the
safety filter as a reference velocity. Goals come from the measurements back-projected
with the *nominal* camera (the controller's belief, no ground truth).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from vscbf_service.config import VscbfConfig
from vscbf_service.control import camera_model as cm
from vscbf_service.control.core import PointMeasurement
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.perception import PointResult


class MotionGains(Protocol):
    """The speed caps and gain of a scripted motion ([m/s], [rad/s], [1/s])."""

    @property
    def max_speed_m_s(self) -> float:
        """The flange's speed cap [m/s]."""

    @property
    def max_rate_rad_s(self) -> float:
        """The flange's turn-rate cap [rad/s]."""

    @property
    def move_gain_per_s(self) -> float:
        """The proportional gain [1/s]."""


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """The axis-angle vector [rad] of the rotation matrix ``R`` (its matrix logarithm)."""
    import cv2

    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=float))
    return np.asarray(rvec, dtype=float).reshape(3)


def down_rotation(yaw_rad: float) -> np.ndarray:
    """Flange orientation with the tool z axis pointing straight down, turned by ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def cartesian_velocity(
    kin: UR3Kinematics, q: np.ndarray, p_goal: np.ndarray, R_goal: np.ndarray, s: MotionGains
) -> tuple[np.ndarray, float]:
    """Joint velocities [rad/s] that move the flange towards (p_goal, R_goal); the position error [m].

    Resolved rate: a capped proportional twist in the base frame, mapped through the
    pseudo-inverse of the flange Jacobian (LOCAL frame, so rotated into it first).
    """
    st = kin.state(q)
    dp = p_goal - st.xi
    err = float(np.linalg.norm(dp))
    v = s.move_gain_per_s * dp
    speed = float(np.linalg.norm(v))
    if speed > s.max_speed_m_s:
        v *= s.max_speed_m_s / speed
    w = s.move_gain_per_s * rotation_vector(R_goal @ st.R.T)
    rate = float(np.linalg.norm(w))
    if rate > s.max_rate_rad_s:
        w *= s.max_rate_rad_s / rate
    twist_local = np.concatenate([st.R.T @ v, st.R.T @ w])
    return np.linalg.pinv(st.J_local, rcond=1e-3) @ twist_local, err


def back_project(cfg: VscbfConfig, kin: UR3Kinematics, q: np.ndarray, meas: PointMeasurement) -> np.ndarray:
    """The point [m] (base frame) at pixel y and depth ᶜz, as the nominal camera believes."""
    cam = cm.CameraTruth.from_config(cfg.camera.nominal)
    ray = np.linalg.solve(cam.K, np.array([meas.y_px[0], meas.y_px[1], 1.0])) * meas.depth_m
    R_c, t_c = cam.extrinsic
    R, xi = kin.flange_pose(q)
    return np.asarray(R @ (R_c.T @ (ray - t_c)) + xi)


def marker_yaw_in_tool(point: PointResult) -> float:
    """Rotation about the tool axis [rad] that aligns the fingers with the marker's edges.

    The image axes are taken as the tool's x and y (nominal mounting); the result is
    reduced to [−π/4, π/4] (a square object grips the same every quarter turn).
    """
    det = point.detection
    if det is None:
        return 0.0
    d = det.corners[1] - det.corners[0]
    angle = math.atan2(float(d[1]), float(d[0]))
    return (angle + math.pi / 4) % (math.pi / 2) - math.pi / 4


def flange_yaw(R: np.ndarray) -> float:
    """Yaw [rad] of the flange's x axis projected on the table."""
    return math.atan2(float(R[1, 0]), float(R[0, 0]))




def rz(angle: float) -> np.ndarray:
    """The rotation by ``angle`` [rad] about z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

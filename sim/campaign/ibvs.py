"""The classical IBVS baseline: the calibrated camera, the point interaction matrix's pseudo-inverse."""

from __future__ import annotations

import numpy as np

from vscbf_service.control import camera_model as cm
from vscbf_service.control.controller import limit_speed
from vscbf_service.control.core import PointMeasurement
from vscbf_service.control.kinematics import UR3Kinematics

# --------------------------------------------------------------------------- IBVS baseline


def ibvs_command(
    camera: cm.CameraTruth, kin: UR3Kinematics, q: np.ndarray, target: PointMeasurement | None,
    y_d_px: np.ndarray, gain_per_s: float, limits_rad_s: np.ndarray,
) -> np.ndarray:
    """Classical calibrated IBVS: u = −λ (L J_c)⁺ (s − s*), no safety filter [rad/s].

    s = ((u − c_x)/f_x, (v − c_y)/f_y) with the *true* intrinsics, L the point's 2x6
    interaction matrix at the measured depth Z (Chaumette & Hutchinson 2006), J_c the
    camera's 6x6 twist Jacobian from the flange Jacobian and the true mounting.
    """
    if target is None:
        return np.zeros(kin.nq)
    x = (target.y_px[0] - camera.cx_px) / camera.fx_px
    y = (target.y_px[1] - camera.cy_px) / camera.fy_px
    xd = (y_d_px[0] - camera.cx_px) / camera.fx_px
    yd = (y_d_px[1] - camera.cy_px) / camera.fy_px
    Z = target.depth_m
    L = np.array([
        [-1 / Z, 0.0, x / Z, x * y, -(1 + x * x), y],
        [0.0, -1 / Z, y / Z, 1 + y * y, -x * y, -x],
    ])
    R_c, _ = camera.extrinsic  # camera-from-flange rotation
    p_fc = camera.mount_xyz_m
    sk = cm.sk(p_fc)
    # camera twist (camera frame) from the flange twist (flange frame): v_c = R_c (v_f − p × ω_f)
    Ad = np.block([[R_c, -R_c @ sk], [np.zeros((3, 3)), R_c]])
    J_c = Ad @ kin.state(q).J_local
    e = np.array([x - xd, y - yd])
    u = -gain_per_s * np.linalg.pinv(L @ J_c, rcond=1e-4) @ e
    return limit_speed(u, limits_rad_s)[0]

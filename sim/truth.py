"""The simulated world's ground truth, which the controller never sees: the camera, marker points."""

from __future__ import annotations

import numpy as np

from sim.scene import SceneSpec, Simulation
from vscbf_service.control import camera_model as cm

# --------------------------------------------------------------------------- truth


def true_camera(spec: SceneSpec) -> cm.CameraTruth:
    """The scene's real camera as a :class:`CameraTruth` (principal point at the image centre)."""
    c = spec.camera
    return cm.CameraTruth(
        c.fy_px, c.fy_px, (c.width_px - 1) / 2.0, (c.height_px - 1) / 2.0,
        np.array(c.mount_xyz_m), np.array(c.mount_rpy_rad),
    )


def marker_point(sim: Simulation, which: str) -> np.ndarray:
    """Centre of the object's (``"object"``) or the place's (``"place"``) marker [m], base frame."""
    spec = sim.scene
    if which == "object":
        R, p = sim.body_pose("object")
        return p + R @ np.array([0.0, 0.0, spec.object.size_m[2] / 2 + 0.001])
    R, p = sim.body_pose("place")
    return p + R @ np.array([0.0, 0.0, 0.003])

"""Scenes: a TOML description, its validation, and the MuJoCo model built from it.

A module per concept: :mod:`~sim.scene.spec` (the scene as data), :mod:`~sim.scene.loading`
(TOML files), :mod:`~sim.scene.ur3` (the arm and gripper as built), :mod:`~sim.scene.markers`
(tag textures), :mod:`~sim.scene.mjcf` (the model) and :mod:`~sim.scene.simulation` (stepping).

A scene file (``sim/scenes/<name>.toml``) gives the table, the object to grasp, the
place location, 2–4 obstacles, the camera's truth (intrinsics and mounting, which the
controller does not know) and the start joint pose. :func:`load_scene` validates it
with errors that name the file and the dotted key; :func:`build_mjcf` turns it into
MJCF text (assembled with ElementTree), and :class:`Simulation` runs it.

Frames and conventions:

- The MuJoCo world frame **is the UR ``base`` frame** of ``ur3_robot.urdf`` (the frame
  in which :class:`vscbf_service.control.kinematics.UR3Kinematics` reports poses). The URDF's
  ``base_link`` is rotated by π about z from it; the body ``tool0`` is the flange.
  Link frames, joint axes, limits and inertias are copied from the URDF, so
  ``tool0``'s pose equals ``UR3Kinematics().flange_pose(q)``.
- Visuals are example-robot-data's UR3 STL meshes (its ``.dae`` visuals are not
  readable by MuJoCo); the arm links do not collide. The flange (a cylinder on
  ``wrist_3_link``), the gripper (palm and two fingers) and the camera housing do.
- The camera: the scene gives the optical frame's pose in the flange frame (x right,
  y down, z along the optical axis, as OpenCV/librealsense). A MuJoCo camera looks
  along its −z with +y up, so its frame is the optical frame rotated by π about x:
  ``R_mujoco = R_optical · Rx(π)``. Intrinsics: MuJoCo's ``fovy`` with
  ``fy = (h/2)/tan(fovy/2)``, fx = fy and the principal point at the image centre,
  ``((w−1)/2, (h−1)/2)`` in pixel-centre coordinates (see :mod:`sim.render`).
- Actuation emulates URScript ``speedj(qd, a)``: each arm joint has an
  ``intvelocity`` actuator (its activation integrates the velocity command into a
  position reference that a stiff PD servo tracks; gravity is compensated), and
  :class:`Simulation` ramps the command towards the target at the acceleration
  ``a`` of the leading axis, as the UR controller does.
- Markers are AprilTag 36h11 (``cv2.aruco.DICT_APRILTAG_36h11``); PNG textures are
  generated with OpenCV into a cache directory when a model is built.
"""

from sim.scene.loading import load_scene, scene_from_mapping, scenes_dir
from sim.scene.markers import MARKER_DICTIONARY, marker_cache_dir, marker_image, marker_texture
from sim.scene.mjcf import build_mjcf, build_model
from sim.scene.simulation import Simulation
from sim.scene.spec import (
    CameraTruthSpec,
    MarkerSpec,
    ObjectSpec,
    ObstacleSpec,
    PlaceSpec,
    RobotSpec,
    SceneSpec,
    TableSpec,
)
from sim.scene.ur3 import ARM_JOINTS, CAMERA_NAME, GRIPPER_MAX_OPENING_M, ROBOT_CLEARANCE_BODIES

__all__ = [
    "ARM_JOINTS",
    "CAMERA_NAME",
    "GRIPPER_MAX_OPENING_M",
    "MARKER_DICTIONARY",
    "ROBOT_CLEARANCE_BODIES",
    "CameraTruthSpec",
    "MarkerSpec",
    "ObjectSpec",
    "ObstacleSpec",
    "PlaceSpec",
    "RobotSpec",
    "SceneSpec",
    "Simulation",
    "TableSpec",
    "build_mjcf",
    "build_model",
    "load_scene",
    "marker_cache_dir",
    "marker_image",
    "marker_texture",
    "scene_from_mapping",
    "scenes_dir",
]

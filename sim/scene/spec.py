"""A scene as data: the table, the object, the place, the obstacles, the camera's truth, the robot."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from sim.scene.markers import _PLATE_CELLS, _TAG_CELLS

# --------------------------------------------------------------------------- scene data


@dataclass(frozen=True)
class TableSpec:
    """The table: its top surface at ``top_z_m`` [m] in the base frame."""

    size_m: tuple[float, float, float] = (1.2, 0.9, 0.04)
    centre_xy_m: tuple[float, float] = (0.0, -0.2)
    top_z_m: float = 0.0
    #: height of the table top above the floor [m]
    height_m: float = 0.75


@dataclass(frozen=True)
class CameraTruthSpec:
    """The eye-in-hand camera as it really is (unknown to the controller).

    ``mount_xyz_m`` is the optical centre in the flange frame [m];
    ``mount_rpy_rad`` the optical frame's orientation, R = Rz(yaw) Ry(pitch) Rx(roll).
    """

    width_px: int = 640
    height_px: int = 480
    fy_px: float = 615.0
    mount_xyz_m: tuple[float, float, float] = (0.0, -0.07, 0.02)
    mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: depths outside [near, far] are invalid (NaN), like a D435i's range [m]
    depth_range_m: tuple[float, float] = (0.07, 3.0)

    @property
    def fovy_deg(self) -> float:
        """MuJoCo's vertical field of view [deg] for ``fy_px`` at ``height_px``."""
        return math.degrees(2.0 * math.atan(0.5 * self.height_px / self.fy_px))


@dataclass(frozen=True)
class MarkerSpec:
    """An AprilTag 36h11 marker: id and the side of its black square [m]."""

    marker_id: int
    size_m: float

    @property
    def plate_m(self) -> float:
        """Side of the printed plate, white quiet zone included [m]."""
        return self.size_m * _PLATE_CELLS / _TAG_CELLS


@dataclass(frozen=True)
class ObjectSpec:
    """The object to grasp: a box standing on the table with a marker on top."""

    marker: MarkerSpec
    xy_m: tuple[float, float]
    size_m: tuple[float, float, float] = (0.04, 0.04, 0.05)
    yaw_rad: float = 0.0
    mass_kg: float = 0.05


@dataclass(frozen=True)
class PlaceSpec:
    """The place location: a thin pad with a marker."""

    marker: MarkerSpec
    xy_m: tuple[float, float]
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class ObstacleSpec:
    """An obstacle standing on the table with a marker on its top face.

    ``size_m`` is ``[sx, sy, height]`` for a box, ``[radius, height]`` for a cylinder.
    """

    name: str
    shape: Literal["box", "cylinder"]
    marker: MarkerSpec
    xy_m: tuple[float, float]
    size_m: tuple[float, ...]
    yaw_rad: float = 0.0

    @property
    def height_m(self) -> float:
        """Height above the table [m]."""
        return self.size_m[-1]


@dataclass(frozen=True)
class GripperSpec:
    """The gripper's fiducial: a small tag on a thin tab between the fingertips.

    Its centre is the tool centre point (:data:`sim.scene.ur3.TCP_IN_FLANGE_M`) and it faces
    the camera, so the image of its centre is y_ξ (MATH.md §10), found from the image
    (:mod:`vscbf_service.perception.end_effector`). ``fiducial_marker_id`` None: no fiducial.
    The tab is visual only (it never touches anything).
    """

    fiducial: MarkerSpec | None = MarkerSpec(9, 0.004)


@dataclass(frozen=True)
class RobotSpec:
    """Start pose and the speedj acceleration of the arm."""

    start_q_rad: tuple[float, ...] = (
        0.0,
        -math.pi / 2,
        math.pi / 2,
        -math.pi / 2,
        -math.pi / 2,
        0.0,
    )
    #: speedj's acceleration of the leading axis [rad/s²]
    acceleration_rad_s2: float = 1.4
    #: gripper opening at the start [m] (distance between the fingers' inner faces)
    gripper_opening_m: float = 0.08


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene, validated."""

    name: str
    table: TableSpec
    camera: CameraTruthSpec
    robot: RobotSpec
    object: ObjectSpec
    place: PlaceSpec
    obstacles: tuple[ObstacleSpec, ...]
    description: str = ""
    file: str | None = field(default=None, compare=False)
    gripper: GripperSpec = GripperSpec()

    @property
    def obstacle_ids(self) -> tuple[int, ...]:
        """Marker ids of the obstacles, in scene order."""
        return tuple(o.marker.marker_id for o in self.obstacles)

"""Scenes: a TOML description, its validation, and the MuJoCo model built from it.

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

from __future__ import annotations

import math
import os
import tempfile
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import mujoco
import numpy as np

from vscbf_service.control.camera_model import rpy_matrix
from vscbf_service.control.kinematics import ur3_urdf_path
from vscbf_service.errors import ConfigError

#: the fiducial dictionary of every scene (cv2.aruco.DICT_APRILTAG_36h11)
MARKER_DICTIONARY = cv2.aruco.DICT_APRILTAG_36h11
#: cells across a 36h11 tag including its black border; the texture adds one white cell a side
_TAG_CELLS = 8
_PLATE_CELLS = _TAG_CELLS + 2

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

    @property
    def obstacle_ids(self) -> tuple[int, ...]:
        """Marker ids of the obstacles, in scene order."""
        return tuple(o.marker.marker_id for o in self.obstacles)


# --------------------------------------------------------------------------- loading


def scenes_dir() -> Path:
    """Return the directory of the bundled scene files."""
    return Path(__file__).resolve().parent / "scenes"


def load_scene(name_or_path: str | Path = "paper") -> SceneSpec:
    """Load and validate a scene: a bundled name (``"paper"``) or a path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = scenes_dir() / f"{name_or_path}.toml"
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as error:
        known = ", ".join(sorted(p.stem for p in scenes_dir().glob("*.toml")))
        raise ConfigError(f"no such scene file (bundled scenes: {known})", file=path) from error
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"not valid TOML: {error}", file=path) from error
    return scene_from_mapping(data, file=path)


class _Reader:
    """Typed access to parsed TOML with errors that name the file and dotted key."""

    def __init__(self, file: str | Path | None):
        self.file = file

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(message, file=self.file, key=key)

    def table(
        self, data: Any, key: str, known: Sequence[str], required: Sequence[str] = ()
    ) -> Mapping[str, Any]:
        if not isinstance(data, Mapping):
            raise self.error(key, f"must be a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise self.error(
                f"{key}.{unknown[0]}" if key else unknown[0],
                f"unknown key (known keys here: {', '.join(sorted(known))})",
            )
        for name in required:
            if name not in data:
                raise self.error(f"{key}.{name}" if key else name, "missing required key")
        return data

    def number(
        self,
        data: Mapping[str, Any],
        key: str,
        name: str,
        default: float | None = None,
        *,
        positive: bool = False,
    ) -> float:
        full = f"{key}.{name}"
        value = data.get(name, default)
        if value is None:
            raise self.error(full, "missing required key")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise self.error(full, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.error(full, f"must be > 0, got {value}")
        return float(value)

    def integer(
        self,
        data: Mapping[str, Any],
        key: str,
        name: str,
        default: int | None = None,
        *,
        lo: int = 0,
    ) -> int:
        full = f"{key}.{name}"
        value = data.get(name, default)
        if value is None:
            raise self.error(full, "missing required key")
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(full, f"must be an integer, got {value!r}")
        if value < lo:
            raise self.error(full, f"must be >= {lo}, got {value}")
        return value

    def vector(
        self,
        data: Mapping[str, Any],
        key: str,
        name: str,
        n: int,
        default: Sequence[float] | None = None,
        *,
        positive: bool = False,
    ) -> tuple[float, ...]:
        full = f"{key}.{name}"
        value = data.get(name, default)
        if value is None:
            raise self.error(full, "missing required key")
        if not isinstance(value, list | tuple) or len(value) != n:
            raise self.error(full, f"must be a list of {n} numbers, got {value!r}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.error(f"{full}[{i}]", f"must be a finite number, got {v!r}")
            if positive and v <= 0:
                raise self.error(f"{full}[{i}]", f"must be > 0, got {v}")
            out.append(float(v))
        return tuple(out)

    def marker(self, data: Mapping[str, Any], key: str) -> MarkerSpec:
        marker_id = self.integer(data, key, "marker_id")
        if marker_id >= 587:
            raise self.error(f"{key}.marker_id", f"AprilTag 36h11 has ids 0..586, got {marker_id}")
        return MarkerSpec(marker_id, self.number(data, key, "marker_size_m", positive=True))


def scene_from_mapping(data: Mapping[str, Any], *, file: str | Path | None = None) -> SceneSpec:
    """Build a validated :class:`SceneSpec` from parsed TOML."""
    r = _Reader(file)
    top = r.table(
        data,
        "",
        ("scene", "table", "camera", "robot", "object", "place", "obstacles"),
        ("scene", "object", "place", "obstacles"),
    )
    scene = r.table(top["scene"], "scene", ("name", "description"), ("name",))
    if not isinstance(scene["name"], str) or not scene["name"]:
        raise r.error("scene.name", f"must be a non-empty string, got {scene['name']!r}")
    description = scene.get("description", "")
    if not isinstance(description, str):
        raise r.error("scene.description", "must be a string")

    t = r.table(top.get("table", {}), "table", ("size_m", "centre_xy_m", "top_z_m", "height_m"))
    d = TableSpec()
    table = TableSpec(
        size_m=r.vector(t, "table", "size_m", 3, d.size_m, positive=True),  # type: ignore[arg-type]
        centre_xy_m=r.vector(t, "table", "centre_xy_m", 2, d.centre_xy_m),  # type: ignore[arg-type]
        top_z_m=r.number(t, "table", "top_z_m", d.top_z_m),
        height_m=r.number(t, "table", "height_m", d.height_m, positive=True),
    )

    c = r.table(
        top.get("camera", {}),
        "camera",
        ("width_px", "height_px", "fy_px", "mount_xyz_m", "mount_rpy_rad", "depth_range_m"),
    )
    dc = CameraTruthSpec()
    depth_range = r.vector(c, "camera", "depth_range_m", 2, dc.depth_range_m, positive=True)
    if depth_range[0] >= depth_range[1]:
        raise r.error("camera.depth_range_m", f"needs near < far, got {list(depth_range)}")
    camera = CameraTruthSpec(
        width_px=r.integer(c, "camera", "width_px", dc.width_px, lo=16),
        height_px=r.integer(c, "camera", "height_px", dc.height_px, lo=16),
        fy_px=r.number(c, "camera", "fy_px", dc.fy_px, positive=True),
        mount_xyz_m=r.vector(c, "camera", "mount_xyz_m", 3, dc.mount_xyz_m),  # type: ignore[arg-type]
        mount_rpy_rad=r.vector(c, "camera", "mount_rpy_rad", 3, dc.mount_rpy_rad),  # type: ignore[arg-type]
        depth_range_m=depth_range,  # type: ignore[arg-type]
    )

    rb = r.table(top.get("robot", {}), "robot", ("start_q_rad", "acceleration_rad_s2", "gripper_opening_m"))
    dr = RobotSpec()
    robot = RobotSpec(
        start_q_rad=r.vector(rb, "robot", "start_q_rad", 6, dr.start_q_rad),
        acceleration_rad_s2=r.number(
            rb, "robot", "acceleration_rad_s2", dr.acceleration_rad_s2, positive=True
        ),
        gripper_opening_m=r.number(rb, "robot", "gripper_opening_m", dr.gripper_opening_m),
    )
    if not 0.0 <= robot.gripper_opening_m <= GRIPPER_MAX_OPENING_M:
        raise r.error(
            "robot.gripper_opening_m",
            f"must be in [0, {GRIPPER_MAX_OPENING_M}], got {robot.gripper_opening_m}",
        )
    limits = _JOINT_LIMITS_RAD
    for i, (q, (lo, hi)) in enumerate(zip(robot.start_q_rad, limits, strict=True)):
        if not lo <= q <= hi:
            raise r.error(f"robot.start_q_rad[{i}]", f"{q} is outside the joint range [{lo:.4f}, {hi:.4f}]")

    o = r.table(
        top["object"],
        "object",
        ("marker_id", "marker_size_m", "xy_m", "size_m", "yaw_rad", "mass_kg"),
        ("marker_id", "marker_size_m", "xy_m"),
    )
    obj = ObjectSpec(
        marker=r.marker(o, "object"),
        xy_m=r.vector(o, "object", "xy_m", 2),  # type: ignore[arg-type]
        size_m=r.vector(o, "object", "size_m", 3, ObjectSpec.size_m, positive=True),  # type: ignore[arg-type]
        yaw_rad=r.number(o, "object", "yaw_rad", 0.0),
        mass_kg=r.number(o, "object", "mass_kg", ObjectSpec.mass_kg, positive=True),
    )
    if obj.marker.plate_m > min(obj.size_m[:2]) + 1e-9:
        raise r.error(
            "object.marker_size_m",
            f"plate {obj.marker.plate_m:.4f} m is larger than the object's top",
        )

    p = r.table(
        top["place"],
        "place",
        ("marker_id", "marker_size_m", "xy_m", "yaw_rad"),
        ("marker_id", "marker_size_m", "xy_m"),
    )
    place = PlaceSpec(
        r.marker(p, "place"),
        r.vector(p, "place", "xy_m", 2),  # type: ignore[arg-type]
        r.number(p, "place", "yaw_rad", 0.0),
    )

    raw_obstacles = top["obstacles"]
    if not isinstance(raw_obstacles, list) or not 1 <= len(raw_obstacles) <= 8:
        raise r.error("obstacles", "must be an array of 1 to 8 tables ([[obstacles]])")
    obstacles = []
    for i, raw in enumerate(raw_obstacles):
        key = f"obstacles[{i}]"
        ob = r.table(
            raw,
            key,
            ("name", "shape", "marker_id", "marker_size_m", "xy_m", "size_m", "yaw_rad"),
            ("shape", "marker_id", "marker_size_m", "xy_m", "size_m"),
        )
        shape = ob["shape"]
        if shape not in ("box", "cylinder"):
            raise r.error(f"{key}.shape", f"must be 'box' or 'cylinder', got {shape!r}")
        size = r.vector(ob, key, "size_m", 3 if shape == "box" else 2, positive=True)
        marker = r.marker(ob, key)
        top_side = min(size[:2]) if shape == "box" else size[0] * math.sqrt(2)
        if marker.plate_m > top_side + 1e-9:
            raise r.error(
                f"{key}.marker_size_m", f"plate {marker.plate_m:.4f} m does not fit on the top face"
            )
        name = ob.get("name", f"obstacle_{i}")
        if not isinstance(name, str) or not name.isidentifier():
            raise r.error(f"{key}.name", f"must be an identifier, got {name!r}")
        obstacles.append(
            ObstacleSpec(
                name,
                shape,
                marker,
                r.vector(ob, key, "xy_m", 2),  # type: ignore[arg-type]
                size,
                r.number(ob, key, "yaw_rad", 0.0),
            )
        )
    ids = [obj.marker.marker_id, place.marker.marker_id, *(x.marker.marker_id for x in obstacles)]
    for i, marker_id in enumerate(ids):
        if marker_id in ids[:i]:
            where = "object" if i == 0 else "place" if i == 1 else f"obstacles[{i - 2}]"
            raise r.error(f"{where}.marker_id", f"marker id {marker_id} is used twice")
    names = [x.name for x in obstacles]
    if len(set(names)) != len(names):
        raise r.error("obstacles", f"obstacle names must be unique, got {names}")
    return SceneSpec(
        scene["name"],
        table,
        camera,
        robot,
        obj,
        place,
        tuple(obstacles),
        description,
        str(file) if file is not None else None,
    )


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


# --------------------------------------------------------------------------- markers


def marker_cache_dir() -> Path:
    """Where marker textures are written (``$VSCBF_CACHE`` or the system temp dir)."""
    root = Path(os.environ.get("VSCBF_CACHE", Path(tempfile.gettempdir()) / "vscbf-cache"))
    path = root / "markers"
    path.mkdir(parents=True, exist_ok=True)
    return path


def marker_image(marker_id: int, cell_px: int = 24) -> np.ndarray:
    """Draw a 36h11 tag with a one-cell white quiet zone, grey uint8 (10 cells a side)."""
    dictionary = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY)
    tag = cv2.aruco.generateImageMarker(dictionary, marker_id, _TAG_CELLS * cell_px, borderBits=1)
    return cv2.copyMakeBorder(tag, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255)


def marker_texture(marker_id: int, directory: Path | None = None) -> Path:
    """PNG texture of a marker (written once into the cache)."""
    directory = directory or marker_cache_dir()
    path = directory / f"tag36h11_{marker_id:03d}.png"
    if not path.is_file():
        image = cv2.cvtColor(marker_image(marker_id), cv2.COLOR_GRAY2BGR)
        tmp = path.with_suffix(f".{os.getpid()}.png")
        cv2.imwrite(str(tmp), image)
        os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- MJCF


def build_mjcf(scene: SceneSpec, *, texture_dir: Path | None = None) -> str:
    """Build the scene's MJCF as text (meshes and textures referenced by absolute path)."""
    root = ET.Element("mujoco", model=f"vscbf_{scene.name}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true", meshdir=str(_mesh_dir()))
    ET.SubElement(root, "option", timestep="0.002", integrator="implicitfast", cone="elliptic", impratio="10")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(
        visual,
        "global",
        offwidth=str(max(scene.camera.width_px, 640)),
        offheight=str(max(scene.camera.height_px, 480)),
    )
    ET.SubElement(visual, "quality", shadowsize="0", offsamples="0")
    # clip planes are relative to the extent (2 m): near 0.01 m, far 10 m
    ET.SubElement(visual, "map", znear="0.005", zfar="5")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.45 0.45 0.45")
    ET.SubElement(root, "statistic", extent="2", center="0 -0.2 0.2")

    asset = ET.SubElement(root, "asset")
    for link in ("base", *(x[9] for x in _LINKS)):
        ET.SubElement(asset, "mesh", name=link, file=f"{link}.stl")
    ET.SubElement(asset, "material", name="ur_grey", rgba="0.72 0.74 0.78 1")
    ET.SubElement(asset, "material", name="ur_blue", rgba="0.35 0.55 0.75 1")
    ET.SubElement(asset, "material", name="dark", rgba="0.15 0.15 0.17 1")
    ET.SubElement(asset, "material", name="table", rgba="0.62 0.5 0.38 1")
    ET.SubElement(asset, "material", name="floor", rgba="0.3 0.3 0.32 1")
    markers = [scene.object.marker, scene.place.marker, *(o.marker for o in scene.obstacles)]
    for m in markers:
        ET.SubElement(
            asset,
            "texture",
            name=f"tag{m.marker_id}",
            type="2d",
            file=str(marker_texture(m.marker_id, texture_dir)),
        )
        ET.SubElement(
            asset,
            "material",
            name=f"tag{m.marker_id}",
            texture=f"tag{m.marker_id}",
            texrepeat="1 1",
            specular="0",
            shininess="0",
            rgba="1 1 1 1",
        )

    default = ET.SubElement(root, "default")
    vis = ET.SubElement(default, "default", {"class": "visual"})
    ET.SubElement(vis, "geom", contype="0", conaffinity="0", group="2", density="0")
    col = ET.SubElement(default, "default", {"class": "collision"})
    ET.SubElement(
        col,
        "geom",
        contype="1",
        conaffinity="1",
        group="3",
        friction="1.2 0.02 0.001",
        condim="4",
        solref="0.004 1",
    )

    world = ET.SubElement(root, "worldbody")
    ET.SubElement(
        world,
        "light",
        name="sun",
        directional="true",
        pos="0 -0.2 2",
        dir="0 0 -1",
        diffuse="0.5 0.5 0.5",
        castshadow="false",
    )
    tb = scene.table
    floor_z = tb.top_z_m - tb.height_m
    ET.SubElement(
        world,
        "geom",
        name="floor",
        type="plane",
        size="3 3 0.1",
        pos=f"0 0 {floor_z}",
        material="floor",
        contype="1",
        conaffinity="1",
    )
    ET.SubElement(
        world,
        "geom",
        {
            "name": "table",
            "type": "box",
            "class": "collision",
            "material": "table",
            "group": "1",
            "size": _fmt(np.array(tb.size_m) / 2),
            "pos": _fmt((*tb.centre_xy_m, tb.top_z_m - tb.size_m[2] / 2)),
        },
    )
    _add_arm(world, scene)
    _add_object(world, scene)
    _add_place(world, scene)
    for obstacle in scene.obstacles:
        _add_obstacle(world, obstacle, tb.top_z_m)
    _add_actuators(root)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")


def _geom(parent: ET.Element, cls: str, **attrs: str) -> ET.Element:
    return ET.SubElement(parent, "geom", {"class": cls, **attrs})


def _add_arm(world: ET.Element, scene: SceneSpec) -> None:
    # base_link = base · Rz(π) (the URDF's base_link-base_fixed_joint is Rz(−π))
    body = ET.SubElement(world, "body", name="base_link", quat="0 0 0 1")
    ET.SubElement(
        body,
        "inertial",
        pos="0 0 0",
        mass="2",
        diaginertia="0.0030531654454 0.0030531654454 0.005625",
    )
    _geom(body, "visual", type="mesh", mesh="base", material="ur_grey")
    for i, (name, joint, xyz, rpy, axis, (lo, hi), mass, com, inertia, mesh) in enumerate(_LINKS):
        body = ET.SubElement(body, "body", name=name, pos=_fmt(xyz), quat=_rpy_quat(rpy), gravcomp="1")
        ET.SubElement(body, "inertial", pos=_fmt(com), mass=str(mass), diaginertia=_fmt(inertia))
        ET.SubElement(
            body,
            "joint",
            name=joint,
            axis=_fmt(axis),
            range=f"{lo} {hi}",
            armature=str(_ARMATURE[i]),
            actuatorgravcomp="true",
        )
        _geom(body, "visual", type="mesh", mesh=mesh, material="ur_blue" if i % 2 else "ur_grey")
    # the flange: wrist_3's disc, axis along the link's y
    _geom(
        body,
        "collision",
        name="flange",
        type="cylinder",
        size="0.032 0.012",
        pos="0 0.068 0",
        quat=_rpy_quat((math.pi / 2, 0, 0)),
        material="dark",
        group="1",
    )
    tool0 = ET.SubElement(
        body,
        "body",
        name="tool0",
        pos="0 0.0819 0",
        quat=_rpy_quat((-math.pi / 2, 0, 0)),
        gravcomp="1",
    )
    _add_gripper(tool0)
    _add_camera(tool0, scene.camera)


def _add_gripper(tool0: ET.Element) -> None:
    gripper = ET.SubElement(tool0, "body", name="gripper", gravcomp="1")
    _geom(
        gripper,
        "collision",
        name="palm",
        type="box",
        size=f"0.055 0.016 {_PALM_LENGTH_M / 2}",
        pos=f"0 0 {_PALM_LENGTH_M / 2}",
        material="dark",
        group="1",
        mass="0.3",
    )
    half_open = GRIPPER_MAX_OPENING_M / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = ET.SubElement(
            gripper,
            "body",
            name=f"finger_{side}",
            gravcomp="1",
            pos=f"{sign * (half_open + _FINGER_THICKNESS_M / 2)} 0 {_PALM_LENGTH_M}",
        )
        # joint value s = how far the finger has closed from fully open [m]
        ET.SubElement(
            finger,
            "joint",
            name=f"finger_{side}_joint",
            type="slide",
            axis=_fmt((-sign, 0, 0)),
            range=f"0 {half_open}",
            damping="5",
            armature="0.01",
        )
        _geom(
            finger,
            "collision",
            name=f"finger_{side}_pad",
            type="box",
            size=f"{_FINGER_THICKNESS_M / 2} 0.012 {_FINGER_LENGTH_M / 2}",
            pos=f"0 0 {_FINGER_LENGTH_M / 2}",
            material="ur_grey",
            group="1",
            mass="0.05",
            friction="2 0.05 0.002",
        )


def _add_camera(tool0: ET.Element, cam: CameraTruthSpec) -> None:
    R_optical = rpy_matrix(np.asarray(cam.mount_rpy_rad, dtype=float))
    body = ET.SubElement(
        tool0,
        "body",
        name="camera",
        pos=_fmt(cam.mount_xyz_m),
        quat=_fmt(_quat(R_optical)),
        gravcomp="1",
    )
    # D435i housing 90 x 25 x 25 mm, behind the lens (optical z < 0) so it never occludes the view
    _geom(
        body,
        "collision",
        name="camera_housing",
        type="box",
        size="0.045 0.0125 0.0125",
        pos="0.0 0 -0.0135",
        material="dark",
        group="1",
        mass="0.072",
    )
    ET.SubElement(body, "site", name="camera_optical", size="0.003", rgba="1 0 0 1", group="4")
    # MuJoCo cameras look along −z with +y up: R_mujoco = R_optical · Rx(π)
    ET.SubElement(body, "camera", name=CAMERA_NAME, quat="0 1 0 0", fovy=f"{cam.fovy_deg:.10g}")


def _add_marker_plate(body: ET.Element, marker: MarkerSpec, z: float, name: str) -> None:
    half = marker.plate_m / 2
    _geom(
        body,
        "visual",
        name=f"{name}_marker",
        type="box",
        size=f"{half} {half} 0.0005",
        pos=f"0 0 {z + 0.0005}",
        material=f"tag{marker.marker_id}",
        group="1",
    )


def _add_object(world: ET.Element, scene: SceneSpec) -> None:
    o = scene.object
    sx, sy, sz = o.size_m
    body = ET.SubElement(
        world,
        "body",
        name="object",
        pos=_fmt((*o.xy_m, scene.table.top_z_m + sz / 2)),
        quat=_yaw_quat(o.yaw_rad),
    )
    ET.SubElement(body, "freejoint", name="object_free")
    _geom(
        body,
        "collision",
        name="object_box",
        type="box",
        size=_fmt((sx / 2, sy / 2, sz / 2)),
        rgba="0.8 0.2 0.15 1",
        group="1",
        mass=str(o.mass_kg),
    )
    _add_marker_plate(body, o.marker, sz / 2, "object")


def _add_place(world: ET.Element, scene: SceneSpec) -> None:
    p = scene.place
    body = ET.SubElement(
        world,
        "body",
        name="place",
        pos=_fmt((*p.xy_m, scene.table.top_z_m)),
        quat=_yaw_quat(p.yaw_rad),
    )
    side = p.marker.plate_m * 1.6
    _geom(
        body,
        "collision",
        name="place_pad",
        type="box",
        size=f"{side / 2} {side / 2} 0.001",
        pos="0 0 0.001",
        rgba="0.2 0.6 0.25 1",
        group="1",
    )
    _add_marker_plate(body, p.marker, 0.002, "place")


def _add_obstacle(world: ET.Element, o: ObstacleSpec, table_z: float) -> None:
    h = o.height_m
    body = ET.SubElement(world, "body", name=o.name, pos=_fmt((*o.xy_m, table_z)), quat=_yaw_quat(o.yaw_rad))
    size = f"{o.size_m[0] / 2} {o.size_m[1] / 2} {h / 2}" if o.shape == "box" else f"{o.size_m[0]} {h / 2}"
    _geom(
        body,
        "collision",
        name=f"{o.name}_geom",
        type=o.shape,
        size=size,
        pos=f"0 0 {h / 2}",
        rgba="0.85 0.75 0.2 1",
        group="1",
    )
    _add_marker_plate(body, o.marker, h, o.name)


def _add_actuators(root: ET.Element) -> None:
    act = ET.SubElement(root, "actuator")
    for i, (joint, (lo, hi)) in enumerate(zip(ARM_JOINTS, _JOINT_LIMITS_RAD, strict=True)):
        ET.SubElement(
            act,
            "intvelocity",
            name=joint.removesuffix("_joint"),
            joint=joint,
            kp=str(_SERVO_KP[i]),
            kv=str(_SERVO_KV[i]),
            actrange=f"{lo} {hi}",
        )
    for side in ("left", "right"):
        ET.SubElement(
            act,
            "position",
            name=f"finger_{side}",
            joint=f"finger_{side}_joint",
            kp="400",
            kv="20",
            ctrlrange=f"0 {GRIPPER_MAX_OPENING_M / 2}",
            forcerange="-15 15",
        )


def build_model(scene: SceneSpec) -> mujoco.MjModel:
    """Compile the scene's MuJoCo model."""
    try:
        return mujoco.MjModel.from_xml_string(build_mjcf(scene))
    except ValueError as error:
        raise ConfigError(f"MuJoCo refused the scene's model: {error}", file=scene.file) from error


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

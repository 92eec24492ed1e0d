"""The robot's own geometry: one source of truth for the controller and the MuJoCo scene.

Each part is a :class:`RobotShape`, a capsule, box, cylinder or sphere fixed to a frame
of ``ur3_robot.urdf`` (the Pinocchio frames of
:class:`~vscbf_service.control.kinematics.UR3Kinematics`; the MuJoCo scene's bodies
of the same names have the same frames). Sizes follow MuJoCo's convention, so the
scene builder writes them as they are: capsule and cylinder ``(radius, half-length)``
along the shape's local z, box ``(half-x, half-y, half-z)``, sphere ``(radius,)``.

The parts:

- the links ``forearm_link``, ``wrist_1_link``, ``wrist_2_link``, ``wrist_3_link``:
  capsules that contain every vertex of example-robot-data's collision meshes
  (checked by ``tests/test_robot_geometry.py``); the flange disc on ``wrist_3_link``;
- the gripper on ``tool0``: the palm and the two finger pads. The pads slide
  (``closure_m``, 0 = fully open); :func:`robot_shapes` without a closure gives each
  pad's swept box over its whole travel, which contains the pad at every opening;
- the camera housing, a box behind the optical centre in the optical frame, placed by
  the camera's mounting on ``tool0``. For the controller the mounting is only known
  to lie in a box (Assumption 1): :func:`camera_mount_margin_m` bounds how far any
  housing point can move over that box, and the housing is grown by it.

:func:`coal_geometry` turns a shape into a coal collision geometry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import coal
import numpy as np

from vscbf_service.control.camera_model import rpy_matrix
from vscbf_service.errors import KinematicsError

ShapeKind = Literal["capsule", "box", "cylinder", "sphere"]

#: the gripper [m]
GRIPPER_MAX_OPENING_M = 0.09
PALM_LENGTH_M = 0.04
PALM_HALF_EXTENTS_M = (0.055, 0.016, PALM_LENGTH_M / 2)
FINGER_LENGTH_M = 0.06
FINGER_THICKNESS_M = 0.008
FINGER_HALF_WIDTH_M = 0.012
#: the D435i housing (90 x 25 x 25 mm) in the optical frame, behind the lens (optical z < 0)
CAMERA_HOUSING_HALF_EXTENTS_M = (0.045, 0.0125, 0.0125)
CAMERA_HOUSING_CENTRE_M = (0.0, 0.0, -0.0135)


@dataclass(frozen=True)
class RobotShape:
    """One part of the robot, fixed to the URDF/Pinocchio frame ``frame``.

    ``xyz`` [m] and ``rpy`` [rad] (R = Rz(yaw) Ry(pitch) Rx(roll)) place the shape's
    centre and axes in the frame; ``size`` is MuJoCo's (see the module doc).
    ``sim_collides``: the scene makes it a colliding geom (else it is drawn only, in a
    hidden group, so that it neither renders in the camera nor changes the physics).
    """

    name: str
    frame: str
    kind: ShapeKind
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sim_collides: bool = True

    @property
    def rotation(self) -> np.ndarray:
        """The shape's axes in its frame (3x3)."""
        return rpy_matrix(np.asarray(self.rpy, dtype=float))

    @property
    def bounding_radius_m(self) -> float:
        """Radius of a sphere about the centre that contains the shape [m]."""
        s = self.size
        if self.kind == "box":
            return float(np.linalg.norm(s))
        if self.kind == "sphere":
            return float(s[0])
        if self.kind == "capsule":
            return float(s[0] + s[1])
        return float(math.hypot(s[0], s[1]))  # cylinder


_HALF_PI = math.pi / 2

#: the links and the flange (fixed parts of the arm)
ARM_SHAPES: tuple[RobotShape, ...] = (
    RobotShape(
        "forearm", "forearm_link", "capsule", (0.0605, 0.1025), (0.0, 0.0021, 0.1004), sim_collides=False
    ),
    RobotShape(
        "wrist_1",
        "wrist_1_link",
        "capsule",
        (0.0555, 0.0010),
        (0.0, 0.0837, -0.002),
        (_HALF_PI, 0.0, 0.0),
        sim_collides=False,
    ),
    RobotShape(
        "wrist_2", "wrist_2_link", "capsule", (0.0555, 0.0010), (0.0, -0.0037, 0.0838), sim_collides=False
    ),
    RobotShape(
        "wrist_3",
        "wrist_3_link",
        "capsule",
        (0.0408, 0.0005),
        (0.0, 0.0601, 0.001),
        (_HALF_PI, 0.0, 0.0),
        sim_collides=False,
    ),
    RobotShape("flange", "wrist_3_link", "cylinder", (0.032, 0.012), (0.0, 0.068, 0.0), (_HALF_PI, 0.0, 0.0)),
)

PALM = RobotShape("palm", "tool0", "box", PALM_HALF_EXTENTS_M, (0.0, 0.0, PALM_LENGTH_M / 2))

#: the fingers: the pad's half extents, and its centre relative to its finger body
FINGER_PAD_HALF_EXTENTS_M = (FINGER_THICKNESS_M / 2, FINGER_HALF_WIDTH_M, FINGER_LENGTH_M / 2)
FINGER_PAD_IN_BODY_M = (0.0, 0.0, FINGER_LENGTH_M / 2)
FINGER_SIDES = (("left", 1.0), ("right", -1.0))


def finger_body_xyz(sign: float) -> tuple[float, float, float]:
    """The finger body's origin in ``tool0`` when fully open [m] (it slides along −sign·x)."""
    return (sign * (GRIPPER_MAX_OPENING_M / 2 + FINGER_THICKNESS_M / 2), 0.0, PALM_LENGTH_M)


def finger_pad(side: str, closure_m: float | None = None) -> RobotShape:
    """A finger pad in ``tool0``: at ``closure_m`` [m] from fully open, or swept over its travel."""
    signs = dict(FINGER_SIDES)
    if side not in signs:
        raise KinematicsError(f"no finger {side!r} (fingers: {', '.join(signs)})")
    sign = signs[side]
    bx, _, bz = finger_body_xyz(sign)
    hx, hy, hz = FINGER_PAD_HALF_EXTENTS_M
    z = bz + FINGER_PAD_IN_BODY_M[2]
    travel = GRIPPER_MAX_OPENING_M / 2
    if closure_m is None:
        # from fully closed (s = travel) to fully open (s = 0), along x
        inner, outer = bx - sign * travel, bx
        return RobotShape(
            f"finger_{side}", "tool0", "box", (hx + travel / 2, hy, hz), (0.5 * (inner + outer), 0.0, z)
        )
    if not 0.0 <= closure_m <= travel:
        raise KinematicsError(f"finger closure must be in [0, {travel}] m, got {closure_m}")
    return RobotShape(f"finger_{side}", "tool0", "box", (hx, hy, hz), (bx - sign * closure_m, 0.0, z))


def camera_housing(
    mount_xyz_m: Sequence[float], mount_rpy_rad: Sequence[float], grow_m: float = 0.0
) -> RobotShape:
    """The camera housing in ``tool0`` for an optical frame mounted at (xyz, rpy), grown by ``grow_m``."""
    R = rpy_matrix(np.asarray(mount_rpy_rad, dtype=float))
    centre = R @ np.asarray(CAMERA_HOUSING_CENTRE_M) + np.asarray(mount_xyz_m, dtype=float)
    size = tuple(float(h + grow_m) for h in CAMERA_HOUSING_HALF_EXTENTS_M)
    # the shape's axes are the optical frame's: its rpy is the mounting's
    return RobotShape(
        "camera_housing",
        "tool0",
        "box",
        size,
        (float(centre[0]), float(centre[1]), float(centre[2])),
        (float(mount_rpy_rad[0]), float(mount_rpy_rad[1]), float(mount_rpy_rad[2])),
    )


def camera_mount_margin_m(
    nominal_xyz_m: Sequence[float],
    nominal_rpy_rad: Sequence[float],
    bounds_xyz_m: Sequence[Sequence[float]],
    bounds_rpy_rad: Sequence[Sequence[float]],
) -> float:
    """How far a housing point can be from where the nominal mounting puts it [m].

    For a point p of the housing (optical frame, ‖p‖ <= ρ) its place R p + t moves by at
    most ‖t − t₀‖ + ‖R − R₀‖ ρ, and with R = Rz Ry Rx,
    ‖R − R₀‖ <= Σ ‖R_k(a_k) − R_k(a₀,k)‖ = Σ 2 sin(|Δa_k| / 2) <= Σ |Δa_k|.
    """
    t0 = np.asarray(nominal_xyz_m, dtype=float)
    a0 = np.asarray(nominal_rpy_rad, dtype=float)
    bx = np.asarray(bounds_xyz_m, dtype=float)
    ba = np.asarray(bounds_rpy_rad, dtype=float)
    dt = np.maximum(np.abs(bx[:, 0] - t0), np.abs(bx[:, 1] - t0))
    da = np.maximum(np.abs(ba[:, 0] - a0), np.abs(ba[:, 1] - a0))
    rho = float(np.linalg.norm(CAMERA_HOUSING_CENTRE_M) + np.linalg.norm(CAMERA_HOUSING_HALF_EXTENTS_M))
    return float(np.linalg.norm(dt) + da.sum() * rho)


def robot_shapes(
    mount_xyz_m: Sequence[float],
    mount_rpy_rad: Sequence[float],
    *,
    finger_closure_m: float | None = None,
    camera_grow_m: float = 0.0,
) -> tuple[RobotShape, ...]:
    """Every part of the robot: the arm's, the palm, both fingers and the camera housing.

    Without ``finger_closure_m`` the fingers are swept over their travel (the
    controller's view: it does not track the gripper's opening).
    """
    fingers = tuple(finger_pad(side, finger_closure_m) for side, _ in FINGER_SIDES)
    return (*ARM_SHAPES, PALM, *fingers, camera_housing(mount_xyz_m, mount_rpy_rad, camera_grow_m))


def coal_geometry(shape: RobotShape) -> coal.ShapeBase:
    """The shape as a coal collision geometry (centred, its axis along local z)."""
    s = shape.size
    if shape.kind == "capsule":
        return coal.Capsule(s[0], 2.0 * s[1])
    if shape.kind == "cylinder":
        return coal.Cylinder(s[0], 2.0 * s[1])
    if shape.kind == "box":
        return coal.Box(2.0 * s[0], 2.0 * s[1], 2.0 * s[2])
    if shape.kind == "sphere":
        return coal.Sphere(s[0])
    raise KinematicsError(f"shape {shape.name!r} has an unknown kind {shape.kind!r}")  # pragma: no cover

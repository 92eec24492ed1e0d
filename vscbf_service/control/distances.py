"""Distances from the robot's geometry to obstacles, with coal, and their joint-space gradients.

An :class:`Obstacle` is a plane (a half-space: the side opposite its normal, the local
+z, is solid), box, cylinder or sphere in the robot's ``base`` frame, optionally grown
by ``inflate_m`` (a remembered obstacle's box inflated by its radius: its distance is
the box's minus the radius, exact for the Minkowski sum of a convex set and a ball).
:class:`RobotDistances` places every :class:`~vscbf_service.control.robot_geometry.RobotShape`
with Pinocchio at a joint vector and asks coal for the distance to each obstacle, with
the witness points and the normal; nothing here computes a distance by hand.

For a pair at distance d with witness point p on the robot (fixed to frame f) and unit
normal n pointing from the obstacle to the robot, a static obstacle gives
ḋ = nᵀ J_p(q) q̇ with J_p = R_bw (J_v − [p − o_f]× J_ω), the linear Jacobian of the
point p (Pinocchio's LOCAL_WORLD_ALIGNED frame Jacobian, moved to p, in ``base``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import coal
import numpy as np
import pinocchio as pin

from vscbf_service.config import WorkcellObstacleConfig
from vscbf_service.control.camera_model import rpy_matrix
from vscbf_service.control.kinematics import UR3Kinematics
from vscbf_service.control.robot_geometry import RobotShape, coal_geometry
from vscbf_service.errors import KinematicsError

ObstacleKind = Literal["plane", "box", "cylinder", "sphere"]
_GJK_TOLERANCE = 1e-10
_SIZES = {"plane": 0, "box": 3, "cylinder": 2, "sphere": 1}


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle in the ``base`` frame.

    ``size`` is MuJoCo's convention: box half extents, cylinder (radius, half-length)
    along the local z, sphere (radius,), plane () (its normal is the local +z, the solid
    side below). ``xyz`` [m] and ``rpy`` [rad] place it; ``inflate_m`` grows it by a ball.
    """

    name: str
    kind: ObstacleKind
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inflate_m: float = 0.0

    @staticmethod
    def from_box(
        name: str, lo: Sequence[float] | np.ndarray, hi: Sequence[float] | np.ndarray, inflate_m: float = 0.0
    ) -> Obstacle:
        """An axis-aligned box [lo, hi] (base frame) [m], grown by ``inflate_m``."""
        lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if lo_a.shape != (3,) or hi_a.shape != (3,) or not (hi_a >= lo_a).all():
            raise KinematicsError(f"obstacle {name!r}: box needs lo <= hi in 3 axes, got {lo_a}, {hi_a}")
        c, h = 0.5 * (lo_a + hi_a), 0.5 * (hi_a - lo_a)
        return Obstacle(
            name,
            "box",
            tuple(float(x) for x in h),
            (float(c[0]), float(c[1]), float(c[2])),
            inflate_m=inflate_m,
        )

    @staticmethod
    def from_config(cfg: WorkcellObstacleConfig) -> Obstacle:
        """A ``[[workcell.obstacles]]`` entry (full box sides, cylinder length) as an obstacle."""
        s = cfg.size_m
        size: tuple[float, ...] = tuple(s)  # a sphere's radius; a plane's ()
        if cfg.shape == "box":
            size = tuple(0.5 * x for x in s)
        elif cfg.shape == "cylinder" and len(s) == 2:
            size = (s[0], 0.5 * s[1])
        x, y, z = cfg.xyz_m
        roll, pitch, yaw = cfg.rpy_rad
        return Obstacle(cfg.name, cfg.shape, size, (x, y, z), (roll, pitch, yaw))

    def __post_init__(self) -> None:
        expected = _SIZES.get(self.kind)
        if expected is None:
            raise KinematicsError(
                f"obstacle {self.name!r}: unknown shape {self.kind!r} (shapes: {', '.join(_SIZES)})"
            )
        s = self.size
        if len(s) != expected or any(not (math.isfinite(x) and x > 0) for x in s):
            raise KinematicsError(
                f"obstacle {self.name!r}: a {self.kind} needs {expected} sizes > 0, got {s}"
            )
        if not (np.isfinite(self.xyz).all() and np.isfinite(self.rpy).all()):
            raise KinematicsError(f"obstacle {self.name!r}: pose must be finite, got {self.xyz}, {self.rpy}")
        if not (math.isfinite(self.inflate_m) and self.inflate_m >= 0):
            raise KinematicsError(f"obstacle {self.name!r}: inflate_m must be >= 0, got {self.inflate_m}")

    @functools.cached_property
    def geometry(self) -> coal.ShapeBase:
        """The obstacle as a coal geometry in its own frame (without the inflation)."""
        s = self.size
        if self.kind == "plane":
            return coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0)
        if self.kind == "box":
            return coal.Box(2.0 * s[0], 2.0 * s[1], 2.0 * s[2])
        if self.kind == "cylinder":
            return coal.Cylinder(s[0], 2.0 * s[1])
        return coal.Sphere(s[0])

    @functools.cached_property
    def transform(self) -> coal.Transform3s:
        """The obstacle's pose in ``base``."""
        return coal.Transform3s(
            rpy_matrix(np.asarray(self.rpy, dtype=float)), np.asarray(self.xyz, dtype=float)
        )

    @functools.cached_property
    def bounding_radius_m(self) -> float:
        """Radius of a sphere about ``xyz`` containing the obstacle [m] (inf for a plane)."""
        s = self.size
        if self.kind == "plane":
            return math.inf
        if self.kind == "box":
            r = float(np.linalg.norm(s))
        elif self.kind == "cylinder":
            r = math.hypot(s[0], s[1])
        else:
            r = s[0]
        return r + self.inflate_m


class Proximity(NamedTuple):
    """One robot shape against one obstacle, in ``base`` [m].

    ``distance_m`` is signed (negative: penetration depth); ``normal`` is a unit vector
    from the obstacle towards the robot; ``gradient`` is ∂d/∂q = nᵀ J_p (n,) [m/rad].
    """

    shape: str
    obstacle: str
    distance_m: float
    point_robot: np.ndarray
    point_obstacle: np.ndarray
    normal: np.ndarray
    gradient: np.ndarray

    @property
    def name(self) -> str:
        """``<robot shape>/<obstacle>``."""
        return f"{self.shape}/{self.obstacle}"


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class RobotDistances:
    """The robot's shapes on a UR3 model, and their coal distances to obstacles."""

    def __init__(self, shapes: Sequence[RobotShape], kinematics: UR3Kinematics | None = None):
        self.kin = kinematics if kinematics is not None else UR3Kinematics()
        model = self.kin.model
        self.data = model.createData()
        self.shapes = tuple(shapes)
        names = [s.name for s in self.shapes]
        if len(set(names)) != len(names):
            raise KinematicsError(f"robot shapes need distinct names, got {names}")
        self._frame_ids = []
        for s in self.shapes:
            if not model.existFrame(s.frame):
                raise KinematicsError(f"robot shape {s.name!r}: the UR3 model has no frame {s.frame!r}")
            self._frame_ids.append(model.getFrameId(s.frame))
        self._geoms = [coal_geometry(s) for s in self.shapes]
        self._placements = [pin.SE3(s.rotation, np.asarray(s.xyz, dtype=float)) for s in self.shapes]
        self._bounds = np.array([s.bounding_radius_m for s in self.shapes])
        self._base_from_world = self.kin.base_from_world
        self._R_bw = np.array(self._base_from_world.rotation)
        self._request = coal.DistanceRequest()
        self._request.enable_signed_distance = True
        # GJK/EPA to far below a millimetre: the rows' bounds are in millimetres, and a
        # distance accurate to 1e-10 m keeps its gradient consistent with its change
        self._request.gjk_tolerance = _GJK_TOLERANCE
        self._request.epa_tolerance = _GJK_TOLERANCE
        self._result = coal.DistanceResult()

    def shape_poses(self, q: np.ndarray) -> list[pin.SE3]:
        """Each shape's pose in ``base`` at ``q`` [rad]."""
        q = self.kin.checked(q)
        pin.framesForwardKinematics(self.kin.model, self.data, q)
        return [
            self._base_from_world * self.data.oMf[f] * p
            for f, p in zip(self._frame_ids, self._placements, strict=True)
        ]

    def distances(
        self, q: np.ndarray, obstacles: Sequence[Obstacle], activation_m: float = math.inf
    ) -> list[Proximity]:
        """Every (shape, obstacle) pair closer than ``activation_m`` [m], with its gradient.

        Pairs whose bounding spheres are already further apart than ``activation_m`` are
        skipped without asking coal (their distance is at least the spheres' gap).
        """
        q = self.kin.checked(q)
        model, data = self.kin.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        poses = [
            self._base_from_world * data.oMf[f] * p
            for f, p in zip(self._frame_ids, self._placements, strict=True)
        ]
        centres = np.array([p.translation for p in poses])
        jacobians: dict[int, np.ndarray] = {}
        out: list[Proximity] = []
        req, res = self._request, self._result
        for obstacle in obstacles:
            o_geom = obstacle.geometry
            o_tf = obstacle.transform
            reach = obstacle.bounding_radius_m
            if math.isfinite(reach):
                gaps = np.linalg.norm(centres - np.asarray(obstacle.xyz), axis=1) - self._bounds - reach
            else:
                gaps = np.full(len(poses), -math.inf)
            for i in np.flatnonzero(gaps < activation_m):
                pose = poses[i]
                res.clear()
                d_raw = coal.distance(
                    self._geoms[i], coal.Transform3s(pose.rotation, pose.translation), o_geom, o_tf, req, res
                )
                d = float(d_raw) - obstacle.inflate_m
                if not math.isfinite(d):
                    raise KinematicsError(
                        f"coal returned a non-finite distance for {self.shapes[i].name}/{obstacle.name}"
                    )
                if d >= activation_m:
                    continue
                p_r = np.array(res.getNearestPoint1())
                p_o = np.array(res.getNearestPoint2())
                n = -np.array(res.normal)  # coal's normal points from the robot (o1) to the obstacle
                norm = float(np.linalg.norm(n))
                if not norm > 0.5:
                    raise KinematicsError(
                        f"coal returned no normal for {self.shapes[i].name}/{obstacle.name}"
                    )
                n = n / norm
                p_o = p_o + obstacle.inflate_m * n
                fid = self._frame_ids[i]
                J = jacobians.get(fid)
                if J is None:
                    J = jacobians[fid] = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
                o_f = (self._base_from_world * data.oMf[fid]).translation
                J_p = self._R_bw @ J[:3] - _skew(p_r - o_f) @ (self._R_bw @ J[3:])
                out.append(Proximity(self.shapes[i].name, obstacle.name, d, p_r, p_o, n, n @ J_p))
        return out

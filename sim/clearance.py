"""True clearance: the distance from the robot's end to every obstacle (MuJoCo geometry).

This is the ground truth that the VS-CBF's h is meant to protect (MATH.md §7): the
minimum over the collision geoms of the gripper, camera and flange bodies and the
geoms of each obstacle body of ``mj_geomDistance`` (signed: negative in penetration).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.scene import ROBOT_CLEARANCE_BODIES, SceneSpec


@dataclass(frozen=True)
class Clearance:
    """Minimum distances [m]: overall, per obstacle (scene order), and the closest pair."""

    min_m: float
    per_obstacle_m: tuple[float, ...]
    robot_geom: str
    obstacle_geom: str
    #: closest points (from robot geom to obstacle geom) in the base frame [m], (2, 3)
    fromto_m: np.ndarray


class ClearanceMonitor:
    """Computes :class:`Clearance` for a compiled scene; ``distmax_m`` caps the search [m]."""

    def __init__(
        self,
        model: mujoco.MjModel,
        scene: SceneSpec,
        distmax_m: float = 2.0,
        robot_bodies: Sequence[str] = ROBOT_CLEARANCE_BODIES,
    ):
        self.model = model
        self.distmax_m = distmax_m
        self._robot = [g for b in robot_bodies for g in self._collision_geoms(b)]
        self._obstacles = [self._collision_geoms(o.name) for o in scene.obstacles]
        self._fromto = np.zeros(6)

    def _collision_geoms(self, body: str) -> list[int]:
        b = self.model.body(body).id
        m = self.model
        return [
            g
            for g in range(m.ngeom)
            if m.geom_bodyid[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g])
        ]

    def __call__(self, data: mujoco.MjData) -> Clearance:
        """Measure the clearance at ``data``'s current state (kinematics must be up to date)."""
        best = (np.inf, -1, -1, np.zeros(6))
        per = []
        for geoms in self._obstacles:
            lowest = np.inf
            for go in geoms:
                for gr in self._robot:
                    d = mujoco.mj_geomDistance(self.model, data, gr, go, self.distmax_m, self._fromto)
                    if d < lowest:
                        lowest = d
                    if d < best[0]:
                        best = (d, gr, go, self._fromto.copy())
            per.append(float(lowest))
        name = self.model.geom
        return Clearance(
            float(best[0]),
            tuple(per),
            name(best[1]).name if best[1] >= 0 else "",
            name(best[2]).name if best[2] >= 0 else "",
            best[3].reshape(2, 3),
        )

"""A URSim-like mock UR3 controller: RTDE, script interfaces, dashboard, pluggable backend.

``MuJoCoBackend`` is imported on first use (it loads MuJoCo and the scene code).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sim.mock_robot.backend import BackendState, RobotBackend
from sim.mock_robot.controller import MockController, Snapshot
from sim.mock_robot.kinematic import KinematicBackend
from sim.mock_robot.pose import TCPPoseModel
from sim.mock_robot.server import MockRobot, MockRobotConfig

if TYPE_CHECKING:
    from sim.mock_robot.mujoco_backend import MuJoCoBackend

__all__ = [
    "BackendState",
    "KinematicBackend",
    "MockController",
    "MockRobot",
    "MockRobotConfig",
    "MuJoCoBackend",
    "RobotBackend",
    "Snapshot",
    "TCPPoseModel",
]


def __getattr__(name: str) -> Any:
    if name == "MuJoCoBackend":
        from sim.mock_robot.mujoco_backend import MuJoCoBackend

        return MuJoCoBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

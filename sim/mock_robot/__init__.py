"""A URSim-like mock UR3 controller: RTDE, script interfaces, dashboard, pluggable backend."""

from sim.mock_robot.backend import BackendState, RobotBackend
from sim.mock_robot.controller import MockController, Snapshot
from sim.mock_robot.kinematic import KinematicBackend
from sim.mock_robot.server import MockRobot, MockRobotConfig

__all__ = [
    "BackendState",
    "KinematicBackend",
    "MockController",
    "MockRobot",
    "MockRobotConfig",
    "RobotBackend",
    "Snapshot",
]

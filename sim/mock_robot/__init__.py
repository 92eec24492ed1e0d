"""A URSim-like mock UR3 controller: RTDE, script interfaces, dashboard, pluggable backend.

The names below are imported on first use, so that ``sim.mock_robot.cli`` (which the
``vscbf`` command line loads to build its parser) costs no Pinocchio or MuJoCo import.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim.mock_robot.backend import BackendState, RobotBackend
    from sim.mock_robot.controller import MockController, Snapshot
    from sim.mock_robot.kinematic import KinematicBackend
    from sim.mock_robot.mujoco_backend import MuJoCoBackend
    from sim.mock_robot.pose import TCPPoseModel
    from sim.mock_robot.server import MockRobot, MockRobotConfig

_MODULES = {
    "BackendState": "backend",
    "RobotBackend": "backend",
    "MockController": "controller",
    "Snapshot": "controller",
    "KinematicBackend": "kinematic",
    "MuJoCoBackend": "mujoco_backend",
    "TCPPoseModel": "pose",
    "MockRobot": "server",
    "MockRobotConfig": "server",
}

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
    module = _MODULES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"sim.mock_robot.{module}"), name)
    globals()[name] = value  # once imported, an ordinary attribute
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])

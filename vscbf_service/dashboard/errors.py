"""The dashboard's exceptions, under the project's root :class:`~vscbf_service.errors.VscbfError`."""

from __future__ import annotations

from vscbf_service.errors import VscbfError


class DashboardError(VscbfError):
    """The dashboard cannot do what was asked (boundary: the dashboard's HTTP and Zenoh faces)."""


class UnknownRobotError(DashboardError):
    """No robot of that name has been seen; the message lists the robots that have."""

    def __init__(self, robot: str, known: list[str]):
        self.robot = robot
        self.known = known
        super().__init__(f"unknown robot {robot!r}; seen: {', '.join(known) if known else 'none yet'}")


class CommandRefusedError(DashboardError):
    """A command was not sent: the robot's command channel is off, or this dashboard may not use it."""

    def __init__(self, robot: str, command: str, reason: str):
        self.robot = robot
        self.command = command
        self.reason = reason
        super().__init__(f"{command} not sent to {robot}: {reason}")

"""The mock controller's dashboard server (port 29999): a line-based text protocol.

The commands that deployment scripts use, answered with the real controller's words
so that the same script runs against the mock and the robot.
"""

from __future__ import annotations

import logging
import socket

from drivers.robot import RobotMode, SafetyMode
from sim.mock_robot.controller import MockController
from sim.mock_robot.tcp import ThreadedTCPServer

_log = logging.getLogger(__name__)
GREETING = "Connected: Universal Robots Dashboard Server"
_POLYSCOPE = {
    3: "URSoftware 3.15.7.106331 (Sep 08 2021)",
    5: "URSoftware 5.11.0.108249 (Mar 02 2022)",
}


class DashboardServer(ThreadedTCPServer):
    """Answer dashboard commands for one :class:`MockController`."""

    name = "dashboard"

    def __init__(self, controller: MockController, host: str = "127.0.0.1", port: int = 0):
        super().__init__(host, port)
        self.controller = controller

    def serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        """Greet, then answer one line per command line."""
        sock.sendall((GREETING + "\n").encode())
        pending = b""
        while not self.stopping:
            data = self.recv(sock)
            if data is None:
                continue
            if not data:
                return
            pending += data
            *lines, pending = pending.split(b"\n")
            for raw in lines:
                command = raw.decode("utf-8", "replace").strip()
                if not command:
                    continue
                reply = self.answer(command)
                sock.sendall((reply + "\n").encode())
                if command == "quit":
                    return

    def answer(self, command: str) -> str:
        """Return the reply to one command line."""
        c = self.controller
        key = command.strip()
        lower = key.lower()
        if lower == "robotmode":
            return f"Robotmode: {RobotMode(c.robot_mode).name}"
        if lower == "safetymode":
            return f"Safetymode: {SafetyMode(c.safety_mode).name}"
        if lower == "safetystatus":
            return f"Safetystatus: {SafetyMode(c.safety_mode).name}"
        if lower == "programstate":
            return c.program_state()
        if lower == "running":
            return f"Program running: {str(c.program is not None and c.runtime_state == 2).lower()}"
        if lower == "polyscopeversion":
            return _POLYSCOPE[5 if c.version.major >= 5 else 3]
        if lower == "power on":
            c.power_on()
            return "Powering on"
        if lower == "power off":
            c.power_off()
            return "Powering off"
        if lower == "brake release":
            c.brake_release()
            return "Brake releasing"
        if lower == "play":
            return "Starting program" if c.play() else "Failed to execute: play"
        if lower == "stop":
            return "Stopped" if c.stop() else "Failed to execute: stop"
        if lower == "unlock protective stop":
            if c.unlock_protective_stop():
                return "Protective stop releasing"
            return "Cannot unlock protective stop until 5s after occurrence. Always inspect cause"
        if lower == "close safety popup":
            return "closing safety popup"
        if lower == "close popup":
            return "closing popup"
        if lower == "is in remote control":
            return "true"
        if lower == "quit":
            return "Disconnected"
        _log.warning("dashboard: unsupported command %r", key)
        c.unsupported.append(f"dashboard command not supported: {key!r}")
        return f"could not understand: '{key}'"

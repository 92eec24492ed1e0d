"""The mock controller's dashboard server (port 29999): a line-based text protocol.

The commands of UR's dashboard server documentation (e-Series 5.x and CB3 3.x),
answered with the controller's reply texts, so that deployment scripts and ur_rtde's
``DashboardClient`` run against the mock as against the robot. A command the
controller's software version does not have (``setUserRole`` on e-Series,
``is in remote control`` on CB3, ...) gets the controller's ``could not understand``.

The mock has no program or installation files: ``load`` answers ``File not found``,
``get loaded program`` ``No program loaded`` (a script from a script port is not a
loaded program). A line longer than :data:`MAX_LINE_BYTES` closes the connection
after a ``could not understand`` reply, so that no client can make the server buffer
without bound.
"""

from __future__ import annotations

import logging
import socket

from drivers.robot import RobotMode, SafetyMode
from sim.mock_robot.controller import MockController
from sim.mock_robot.tcp import ThreadedTCPServer

_log = logging.getLogger(__name__)
GREETING = "Connected: Universal Robots Dashboard Server"
#: the longest command line the server reads [bytes]
MAX_LINE_BYTES = 4096
SERIAL_NUMBER = "20235500001"
ROBOT_MODEL = "UR3"
_POLYSCOPE = {
    3: "URSoftware 3.15.7.106331 (Sep 08 2021)",
    5: "URSoftware 5.11.0.108249 (Mar 02 2022)",
}
_USER_ROLES = ("programmer", "operator", "none", "locked", "restricted")
_OPERATIONAL_MODES = ("manual", "automatic")


class DashboardServer(ThreadedTCPServer):
    """Answer dashboard commands for one :class:`MockController`."""

    name = "dashboard"

    def __init__(self, controller: MockController, host: str = "127.0.0.1", port: int = 0):
        super().__init__(host, port)
        self.controller = controller
        self.user_role = "programmer"
        self.operational_mode: str | None = None
        self.log: list[str] = []

    def serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        """Greet, then answer one line per command line."""
        sock.sendall((GREETING + "\n").encode())
        pending = bytearray()
        while not self.stopping:
            data = self.recv(sock)
            if data is None:
                continue
            if not data:
                return
            pending += data
            while True:
                end = pending.find(b"\n")
                if end < 0:
                    break
                raw = bytes(pending[:end])
                del pending[: end + 1]
                if len(raw) > MAX_LINE_BYTES:
                    self._too_long(sock, addr, raw)
                    return
                command = raw.decode("utf-8", "replace").strip()
                if not command:
                    continue
                reply = self.answer(command)
                sock.sendall((reply + "\n").encode())
                if command.lower() == "quit":
                    return
            if len(pending) > MAX_LINE_BYTES:
                self._too_long(sock, addr, bytes(pending))
                return

    def _too_long(self, sock: socket.socket, addr: tuple[str, int], raw: bytes) -> None:
        head = raw[:40].decode("utf-8", "replace")
        message = f"dashboard: a line from {addr[0]}:{addr[1]} exceeds {MAX_LINE_BYTES} bytes; closed"
        _log.warning(message)
        self.controller.unsupported.append(message)
        reply = f"could not understand: '{head}...' (line longer than {MAX_LINE_BYTES} bytes)\n"
        sock.sendall(reply.encode())

    def answer(self, command: str) -> str:
        """Return the reply to one command line: one line, whatever the command held."""
        reply = self._answer(command)
        return reply.replace("\r", " ").replace("\n", " ")

    def _answer(self, command: str) -> str:
        c = self.controller
        key = command.strip()
        lower = key.lower()
        word, _, arg = key.partition(" ")
        e_series = c.version.major >= 5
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
            return _POLYSCOPE[5 if e_series else 3]
        if lower == "version" and e_series:
            return _POLYSCOPE[5].split()[1]
        if lower == "get serial number":
            return SERIAL_NUMBER
        if lower == "get robot model":
            return ROBOT_MODEL
        if lower == "get loaded program":
            return "No program loaded"
        if word.lower() == "load" and arg and not arg.lower().startswith("installation"):
            return f"File not found: {arg}"
        if lower.startswith("load installation"):
            name = key[len("load installation"):].strip()
            return f"File not found: {name}"
        if lower == "isprogramsaved":
            return f"true {c.loaded_name or '<unnamed>'}"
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
            # a stopped program stops again ("Stopped"): ur_rtde's reconnect stops its script
            # and then the program through here, and throws on any other reply
            if c.stop() or c.loaded_script is not None:
                return "Stopped"
            return "Failed to execute: stop"
        if lower == "pause":
            return "Pausing program" if c.pause() else "Failed to execute: pause"
        if lower == "unlock protective stop":
            if c.unlock_protective_stop():
                return "Protective stop releasing"
            return "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop before unlocking"  # noqa: E501
        if lower == "close safety popup":
            return "closing safety popup"
        if word.lower() == "popup":
            c.program_message("popup", f"dashboard popup: {arg}")
            return "showing popup"
        if lower == "close popup":
            c.close_popup()
            return "closing popup"
        if word.lower() == "addtolog":
            if not arg.strip():
                return "No log message to add"
            self.log.append(arg)
            _log.info("dashboard log: %s", arg)
            return "Added log message"
        if lower == "restart safety":
            c.restart_safety()
            return "Restarting safety"
        if lower == "shutdown":
            c.power_off()
            return "Shutting down"
        if lower == "quit":
            return "Disconnected"
        reply = self._e_series(lower, arg) if e_series else self._cb3(word, arg)
        if reply is not None:
            return reply
        _log.warning("dashboard: unsupported command %r", key)
        c.unsupported.append(f"dashboard command not understood: {key!r}")
        return f"could not understand: '{key}'"

    def _e_series(self, lower: str, arg: str) -> str | None:
        if lower == "is in remote control":
            return "true"
        if lower.startswith("setoperationalmode"):
            mode = arg.strip().lower()
            if mode not in _OPERATIONAL_MODES:
                return f"Failed setting operational mode: {arg.strip()}"
            self.operational_mode = mode
            return f"Operational mode '{mode}' is set"
        if lower == "getoperationalmode":
            return (self.operational_mode or "none").upper()
        if lower == "clearoperationalmode":
            self.operational_mode = None
            return "No longer controlling the operational mode. Current operational mode: 'automatic'."
        if lower.startswith("generate flight report") or lower.startswith("generate support file"):
            return "Error: the mock controller writes no reports"
        return None

    def _cb3(self, word: str, arg: str) -> str | None:
        if word == "setUserRole":
            role = arg.strip().lower()
            if role not in _USER_ROLES:
                return f"Failed setting user role: {arg.strip()}"
            self.user_role = role
            return f"Setting user role: {role}"
        if word == "getUserRole":
            return self.user_role
        return None


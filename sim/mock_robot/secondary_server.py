"""The mock controller's secondary (30002) and real-time (30003) script interfaces.

A client sends URScript text. A top-level ``def name(): ... end`` block is one
program; it goes to :meth:`MockController.load_program`, which runs it only if it is
the project's control program and logs anything else as unsupported. Lines outside a
program (single commands) are logged as unsupported too: the mock never pretends to
have run them. The real interfaces also stream robot-state messages; this one sends
nothing back.
"""

from __future__ import annotations

import logging
import re
import socket

from sim.mock_robot.controller import MockController
from sim.mock_robot.tcp import ThreadedTCPServer

_log = logging.getLogger(__name__)
_DEF_RE = re.compile(r"^(def|sec)\s+\w+\s*\(.*\)\s*:\s*$")
_END_RE = re.compile(r"^end\s*$")


class ScriptServer(ThreadedTCPServer):
    """Receive URScript on one port and hand programs to the controller."""

    name = "secondary"

    def __init__(self, controller: MockController, host: str = "127.0.0.1", port: int = 0):
        super().__init__(host, port)
        self.controller = controller

    def serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        """Collect text; dispatch every complete program or stray line."""
        source = f"{self.name} port {self.port}"
        pending = ""
        program: list[str] | None = None
        while not self.stopping:
            data = self.recv(sock)
            if data is None:
                continue
            if not data:
                break
            pending += data.decode("utf-8", "replace")
            *lines, pending = pending.split("\n")
            for line in lines:
                if program is None:
                    if _DEF_RE.match(line):
                        program = [line]
                    elif line.strip() and not line.lstrip().startswith("#"):
                        self.controller.load_program(line, source)
                else:
                    program.append(line)
                    if _END_RE.match(line):  # a top-level end closes the program
                        self.controller.load_program("\n".join(program) + "\n", source)
                        program = None
        rest = "\n".join([*(program or []), pending]).strip()
        if rest:
            self.controller.load_program(rest, f"{source} (incomplete at disconnect)")

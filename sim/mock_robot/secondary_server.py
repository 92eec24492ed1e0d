"""The mock controller's secondary (30002) and real-time (30003) script interfaces.

A client sends URScript text. A top-level ``def name(): ... end`` block is one
program, and a line outside a program (a single command, as python-urx sends) is a
program of its own; each goes to :meth:`MockController.load_program`, which compiles
it with the mock's URScript interpreter and runs it (or reports its syntax or compile
error, as the controller does, and runs nothing).

**No state stream.** A real controller streams robot-state messages to every client
of these ports (the secondary interface a version message and then robot-state
packages at 10 Hz; the real-time interface its state package at the controller's
rate). This mock sends nothing back, ever: a client that waits for those messages
(python-urx, a URScript monitor) waits forever; read the state over RTDE instead.
``drivers.rtde.secondary.send_script`` only sends (it drains whatever comes, which
here is nothing).

Because the server only reads, a client that only reads, or never sends, blocks
neither the server nor other clients; it holds one of the server's client slots
until it disconnects, the mock stops, or a new client needs the slot (the quietest
connection is closed then). A client that sends an endless line or
program is cut off (:data:`MAX_LINE_CHARS`, :data:`MAX_PROGRAM_LINES`) and logged,
so that it cannot exhaust memory.
"""

from __future__ import annotations

import codecs
import logging
import re
import socket

from sim.mock_robot.controller import MockController
from sim.mock_robot.tcp import ThreadedTCPServer

_log = logging.getLogger(__name__)
_DEF_RE = re.compile(r"^(def|sec)\s+\w+\s*\(.*\)\s*:\s*$")
_END_RE = re.compile(r"^end\s*$")
#: the longest line the server buffers before it drops the client [characters]
MAX_LINE_CHARS = 1_000_000
#: the longest program the server buffers before it drops the client [lines]
MAX_PROGRAM_LINES = 100_000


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
        # a character split across two packets must not become two replacement marks
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        while not self.stopping:
            data = self.recv(sock)
            if data is None:
                continue
            if not data:
                break
            pending += decoder.decode(data)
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
            if len(pending) > MAX_LINE_CHARS or (program is not None and len(program) > MAX_PROGRAM_LINES):
                self._cut_off(source, addr, "a line" if len(pending) > MAX_LINE_CHARS else "a program")
                return
        rest = "\n".join([*(program or []), pending]).strip()
        if rest:
            self.controller.load_program(rest, f"{source} (incomplete at disconnect)")

    def _cut_off(self, source: str, addr: tuple[str, int], what: str) -> None:
        message = (
            f"{source}: {what} from {addr[0]}:{addr[1]} exceeds {MAX_LINE_CHARS} characters"
            f" / {MAX_PROGRAM_LINES} lines; client dropped, nothing run"
        )
        _log.warning("mock controller: %s", message)
        self.controller.unsupported.append(message)

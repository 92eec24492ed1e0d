"""Send a URScript program to the controller's secondary interface (port 30002).

The controller runs a ``def ... end`` program as soon as its text has arrived and
replaces whatever program was running. The interface also streams robot-state
messages to every client; they are not needed here and are discarded.
"""

from __future__ import annotations

import logging
import socket
import time

from vscbf_service.errors import RobotConnectionError

SECONDARY_PORT = 30002
REALTIME_PORT = 30003
_log = logging.getLogger(__name__)


def send_script(host: str, script: str, port: int = SECONDARY_PORT, timeout_s: float = 2.0) -> None:
    """Send ``script`` to ``host:port`` and close; raise RobotConnectionError on failure.

    ``timeout_s`` bounds the connect and the send [s].
    """
    data = script.encode("utf-8")
    if not data.endswith(b"\n"):
        data += b"\n"
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            sock.sendall(data)
            sock.shutdown(socket.SHUT_WR)
            _drain(sock)
    except OSError as error:
        raise RobotConnectionError(f"cannot send the control program to {host}:{port}: {error}") from error
    _log.info("sent a %d-byte URScript program to %s:%d", len(data), host, port)


def _drain(sock: socket.socket) -> None:
    # Read what the controller already sent (state messages) before closing, so the
    # close is a clean FIN rather than a reset that could cut the program short.
    deadline = time.monotonic() + 0.2
    try:
        while (left := deadline - time.monotonic()) > 0:
            sock.settimeout(left)
            if not sock.recv(65536):
                break
    except OSError:
        pass

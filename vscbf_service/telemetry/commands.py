"""Commands on ``vscbf/<robot>/cmd``: parsing, and the inbox the control loop polls."""

from __future__ import annotations

import enum
import json
import threading

from vscbf_service.telemetry.messages import SCHEMA_CMD

__all__ = ["Command", "CommandInbox", "parse_command"]

class Command(enum.StrEnum):
    """What a peer may ask on ``vscbf/<robot>/cmd``."""

    PAUSE = "pause"
    RESUME = "resume"
    STOP = "stop"


def parse_command(payload: bytes) -> Command | None:
    """A command from a ``cmd`` payload (``stop`` or ``{"command": "stop"}``), None if invalid."""
    if len(payload) > 1024:
        return None
    try:
        text = payload.decode("utf-8").strip()
    except UnicodeDecodeError:
        return None
    if text.startswith("{"):
        try:
            obj = json.loads(text)
        except ValueError:
            return None
        if not isinstance(obj, dict) or obj.get("schema", SCHEMA_CMD) != SCHEMA_CMD:
            return None
        word = obj.get("command")
        if not isinstance(word, str):
            return None
        text = word
    try:
        return Command(text.strip().lower())
    except ValueError:
        return None


class CommandInbox:
    """Commands received from Zenoh, for the control loop to poll (thread-safe).

    Stop always wins: a ``stop`` among the commands of one poll is what that poll
    returns, and every later poll returns ``stop`` too. Otherwise a poll returns the
    last of the pause/resume commands since the previous poll, or None.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[Command] = []
        self._stopped = False

    def push(self, command: Command) -> None:
        """Record a command (any thread)."""
        with self._lock:
            if command is Command.STOP:
                self._stopped = True
            self._pending.append(command)

    def poll(self) -> Command | None:
        """The command to act on now, or None (see the class docstring)."""
        with self._lock:
            pending, self._pending = self._pending, []
            if self._stopped:
                return Command.STOP
        return pending[-1] if pending else None

    @property
    def stop_requested(self) -> bool:
        """Whether a stop has been received."""
        with self._lock:
            return self._stopped

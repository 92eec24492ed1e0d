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
    #: ends a hold (a service that came up after an abnormal exit); nothing else
    START = "start"


def command_sender(payload: bytes) -> str:
    """The identity a ``vscbf.cmd/1`` payload names as its sender (``sender``), or ``unnamed``.

    Only operator-role peers get a command through the access control, so this is one
    of ``telemetry.operator_identities``' peers; which one, the peer itself says.
    """
    try:
        obj = json.loads(payload[:1024].decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return "unnamed"
    sender = obj.get("sender") if isinstance(obj, dict) else None
    if isinstance(sender, str) and 0 < len(sender) <= 64 and sender.isprintable():
        return sender
    return "unnamed"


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
    returns, and every later poll returns ``stop`` too. Then a ``start`` received since
    the previous poll; otherwise a poll returns the last of the pause/resume commands
    since the previous poll, or None.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[Command] = []
        self._stopped = False
        self._start = False

    def push(self, command: Command) -> None:
        """Record a command (any thread)."""
        with self._lock:
            if command is Command.STOP:
                self._stopped = True
            if command is Command.START:  # kept apart: a later pause/resume must not hide it
                self._start = True
                return
            self._pending.append(command)

    def poll(self) -> Command | None:
        """The command to act on now, or None (see the class docstring)."""
        with self._lock:
            if self._stopped:
                self._pending = []
                return Command.STOP
            if self._start:
                self._start = False
                return Command.START
            pending, self._pending = self._pending, []
        return pending[-1] if pending else None

    @property
    def stop_requested(self) -> bool:
        """Whether a stop has been received."""
        with self._lock:
            return self._stopped

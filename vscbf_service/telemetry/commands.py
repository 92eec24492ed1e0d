"""Commands on ``vscbf/<robot>/cmd/<identity>``: parsing, refusals, and the inbox the loop polls.

The sender of a command is the last chunk of its key expression, which the access
control admits only from that identity (:mod:`vscbf_service.telemetry.access`); a
payload's ``sender`` is never read.
"""

from __future__ import annotations

import enum
import json
import threading

from vscbf_service.telemetry.messages import SCHEMA_CMD

__all__ = [
    "NOT_AN_OPERATOR",
    "NOT_A_COMMAND",
    "Command",
    "CommandInbox",
    "parse_command",
    "refusal_message",
    "unauthenticated_reason",
]

#: why a command from an operator is refused: its payload is none of the commands
NOT_A_COMMAND = "not pause, resume, stop, start or clear_memory"
#: why a put on vscbf/<robot>/cmd/<x> is refused when <x> is no operator identity (the
#: access control admits none: e.g. a wildcard key)
NOT_AN_OPERATOR = "not on an operator's key"


def unauthenticated_reason(robot: str) -> str:
    """Why a put on the plain ``vscbf/<robot>/cmd`` is refused (its sender is unknown)."""
    return f"unauthenticated: commands go on vscbf/{robot}/cmd/<identity>"


def refusal_message(count: int, reasons: dict[str, int]) -> str:
    """``"3 command(s) refused: 2 unauthenticated: ...; 1 not pause, ..."``."""
    return f"{count} command(s) refused: " + "; ".join(f"{n} {why}" for why, n in reasons.items())


class Command(enum.StrEnum):
    """What an operator may ask on ``vscbf/<robot>/cmd/<identity>``."""

    PAUSE = "pause"
    RESUME = "resume"
    STOP = "stop"
    #: ends a hold (a service that came up after an abnormal exit); nothing else
    START = "start"
    #: forget the remembered obstacles (control.memory)
    CLEAR_MEMORY = "clear_memory"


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
    since the previous poll, or None. A ``clear_memory`` is neither (it does not pause,
    resume or end a hold): it is kept apart until :meth:`take_clear_memory`.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[Command] = []
        self._stopped = False
        self._clear_memory = False
        self._start = False

    def push(self, command: Command) -> None:
        """Record a command (any thread)."""
        with self._lock:
            if command is Command.CLEAR_MEMORY:
                self._clear_memory = True
                return
            if command is Command.STOP:
                self._stopped = True
            if command is Command.START:  # kept apart: a later pause/resume must not hide it
                self._start = True
                return
            self._pending.append(command)

    def take_clear_memory(self) -> bool:
        """Whether a ``clear_memory`` came since the last call (any number of them: one clear)."""
        with self._lock:
            asked, self._clear_memory = self._clear_memory, False
        return asked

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

"""A tiny sd_notify client (standard library only) for a ``Type=notify`` systemd unit.

systemd passes ``$NOTIFY_SOCKET``: the path of an ``AF_UNIX``/``SOCK_DGRAM`` socket,
or, with a leading ``@``, the name of an abstract one. Each notification is one
datagram of newline-separated ``KEY=VALUE`` assignments (``READY=1``,
``WATCHDOG=1``, ``STOPPING=1``, ``STATUS=...``). Without ``$NOTIFY_SOCKET`` (run by
hand, in tests, in a container) every call is a no-op.

With ``WatchdogSec=`` systemd also passes ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``);
the service should ping at half that period, and only while it is healthy:
:meth:`SystemdNotifier.watchdog_if_due` does the rate limiting.

Sending never raises into the caller: a control loop must not die because the
service manager is gone. A failure is logged (once per distinct error, then at debug
level), counted in :attr:`SystemdNotifier.failures` and kept in
:attr:`SystemdNotifier.last_error`; the call returns ``False``.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)

__all__ = [
    "SystemdNotifier",
    "default_notifier",
    "ready",
    "status",
    "stopping",
    "watchdog",
    "watchdog_interval_s",
]


def _socket_address(value: str) -> str | bytes:
    """The ``sendto`` address of a ``$NOTIFY_SOCKET`` value (``@name`` is abstract)."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


def _one_line(text: str) -> str:
    # A newline would start a new assignment inside the datagram.
    return " ".join(text.splitlines()).strip()


class SystemdNotifier:
    """Sends sd_notify datagrams to ``socket_path`` (by default ``$NOTIFY_SOCKET``).

    ``environ`` is read once, at construction: ``NOTIFY_SOCKET``, ``WATCHDOG_USEC``
    and ``WATCHDOG_PID``. Thread-safe: each datagram is a single ``sendto``.
    """

    def __init__(self, socket_path: str | None = None, *, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        path = socket_path if socket_path is not None else env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = _socket_address(path) if path else None
        self._socket_path = path or None
        self._sock: socket.socket | None = None
        self._watchdog_interval_s = self._parse_watchdog(env)
        self._last_watchdog_s = -math.inf
        #: datagrams that could not be sent
        self.failures = 0
        #: the last send error, or None
        self.last_error: OSError | None = None
        self._logged_errors: set[tuple[type[OSError], int | None]] = set()

    @staticmethod
    def _parse_watchdog(env: Mapping[str, str]) -> float | None:
        usec = env.get("WATCHDOG_USEC", "")
        if not usec:
            return None
        pid = env.get("WATCHDOG_PID", "")
        # systemd names the process meant to ping; a child that inherited the variables must not.
        if pid and pid.strip() != str(os.getpid()):
            return None
        try:
            value = int(usec)
        except ValueError:
            log.warning("ignoring WATCHDOG_USEC=%r: not an integer number of microseconds", usec)
            return None
        if value <= 0:
            return None
        return value / 2e6

    # -- properties -----------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """Whether a notification socket is configured."""
        return self._address is not None

    @property
    def socket_path(self) -> str | None:
        """The ``$NOTIFY_SOCKET`` value in use (``@name`` for an abstract socket), or None."""
        return self._socket_path

    def watchdog_interval_s(self) -> float | None:
        """How often to send ``WATCHDOG=1`` [s]: half of ``WATCHDOG_USEC``; None if no watchdog."""
        return self._watchdog_interval_s

    # -- sending --------------------------------------------------------------------------

    def notify(self, *assignments: str) -> bool:
        """Send ``assignments`` (``"KEY=VALUE"`` each) as one datagram.

        Returns True if sent, False if there is no socket or the send failed (logged).
        """
        if self._address is None or not assignments:
            return False
        payload = "\n".join(assignments).encode()
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # A full socket buffer must cost the loop a failed send, not a stall.
                sock.setblocking(False)
                self._sock = sock
            self._sock.sendto(payload, self._address)
        except OSError as error:
            self._report(error, payload)
            return False
        return True

    def _report(self, error: OSError, payload: bytes) -> None:
        self.failures += 1
        self.last_error = error
        key = (type(error), error.errno)
        level = logging.DEBUG if key in self._logged_errors else logging.WARNING
        self._logged_errors.add(key)
        log.log(level, "sd_notify to %s failed (%s): %r not delivered", self._socket_path, error, payload)

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up is complete (optionally with a ``STATUS=`` line)."""
        if status is None:
            return self.notify("READY=1")
        return self.notify("READY=1", f"STATUS={_one_line(status)}")

    def status(self, text: str) -> bool:
        """``STATUS=text``: a one-line state shown by ``systemctl status`` (newlines flattened)."""
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: keep the watchdog from firing. Call only while healthy."""
        return self.notify("WATCHDOG=1")

    def watchdog_if_due(self, now_s: float) -> bool:
        """``WATCHDOG=1`` if a watchdog is configured and ``now_s`` [s, monotonic] is an interval on.

        Returns True when a ping was sent.
        """
        interval = self._watchdog_interval_s
        if interval is None or now_s - self._last_watchdog_s < interval:
            return False
        self._last_watchdog_s = now_s
        return self.watchdog()

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC=``: ask for ``seconds`` [s] more before a start/stop timeout."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(0, round(seconds * 1e6))}")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun (optionally with a ``STATUS=`` line)."""
        if status is None:
            return self.notify("STOPPING=1")
        return self.notify("STOPPING=1", f"STATUS={_one_line(status)}")

    def close(self) -> None:
        """Close the client socket (a later notification reopens it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


_default: SystemdNotifier | None = None


def default_notifier() -> SystemdNotifier:
    """The process-wide notifier, built from the environment on first use."""
    global _default
    if _default is None:
        _default = SystemdNotifier()
    return _default


def ready(status: str | None = None) -> bool:
    """``READY=1`` through :func:`default_notifier`."""
    return default_notifier().ready(status)


def status(text: str) -> bool:
    """``STATUS=text`` through :func:`default_notifier`."""
    return default_notifier().status(text)


def watchdog() -> bool:
    """``WATCHDOG=1`` through :func:`default_notifier`."""
    return default_notifier().watchdog()


def stopping(status: str | None = None) -> bool:
    """``STOPPING=1`` through :func:`default_notifier`."""
    return default_notifier().stopping(status)


def watchdog_interval_s() -> float | None:
    """The watchdog ping period [s] (half of ``WATCHDOG_USEC``), or None without a watchdog."""
    return default_notifier().watchdog_interval_s()

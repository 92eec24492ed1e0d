"""sd_notify client: exact datagrams on a fake NOTIFY_SOCKET (a path and an abstract name)."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from vscbf_service.runtime import sdnotify
from vscbf_service.runtime.sdnotify import SystemdNotifier

ROOT = Path(__file__).resolve().parent.parent


class FakeNotifySocket:
    """What systemd binds: an AF_UNIX datagram socket; ``value`` is what goes in NOTIFY_SOCKET."""

    def __init__(self, address: str | bytes, value: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(5.0)
        self.value = value

    def recv(self) -> bytes:
        return self.sock.recv(4096)

    def pending(self) -> list[bytes]:
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                out.append(self.sock.recv(4096))
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(5.0)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[FakeNotifySocket]:
    path = tmp_path / "notify"
    fake = FakeNotifySocket(str(path), str(path))
    yield fake
    fake.close()


@pytest.fixture
def abstract_socket() -> Iterator[FakeNotifySocket]:
    name = f"vscbf-test-{uuid.uuid4().hex}"
    fake = FakeNotifySocket(b"\0" + name.encode(), "@" + name)
    yield fake
    fake.close()


@pytest.fixture(params=["path", "abstract"])
def fake_socket(request: pytest.FixtureRequest, path_socket, abstract_socket) -> FakeNotifySocket:
    return path_socket if request.param == "path" else abstract_socket


def test_exact_datagrams(fake_socket: FakeNotifySocket):
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": fake_socket.value})
    assert n.enabled and n.socket_path == fake_socket.value
    assert n.ready()
    assert fake_socket.recv() == b"READY=1"
    assert n.status("tracking: 3 obstacles")
    assert fake_socket.recv() == b"STATUS=tracking: 3 obstacles"
    assert n.watchdog()
    assert fake_socket.recv() == b"WATCHDOG=1"
    assert n.stopping()
    assert fake_socket.recv() == b"STOPPING=1"
    assert n.ready("up")
    assert fake_socket.recv() == b"READY=1\nSTATUS=up"
    assert n.stopping("signal 15")
    assert fake_socket.recv() == b"STOPPING=1\nSTATUS=signal 15"
    assert n.extend_timeout(2.5)
    assert fake_socket.recv() == b"EXTEND_TIMEOUT_USEC=2500000"
    assert n.failures == 0 and n.last_error is None
    n.close()


def test_status_newlines_do_not_start_new_assignments(path_socket: FakeNotifySocket):
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": path_socket.value})
    n.status("line one\nWATCHDOG=1\n")
    assert path_socket.recv() == b"STATUS=line one WATCHDOG=1"


def test_no_socket_is_a_no_op():
    n = SystemdNotifier(environ={})
    assert not n.enabled
    assert n.socket_path is None
    assert not n.ready() and not n.status("x") and not n.watchdog() and not n.stopping()
    assert n.failures == 0
    assert n.watchdog_interval_s() is None


def test_send_failure_is_reported_not_raised(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    with caplog.at_level(logging.DEBUG, logger="vscbf_service.runtime.sdnotify"):
        assert n.ready() is False
        assert n.watchdog() is False
    assert n.failures == 2
    assert isinstance(n.last_error, OSError)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1, "the same error is warned about once"
    assert "nobody-listens" in warnings[0].getMessage()


def test_send_recovers_when_the_socket_appears(tmp_path: Path):
    path = tmp_path / "late"
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": str(path)})
    assert not n.ready()
    fake = FakeNotifySocket(str(path), str(path))
    try:
        assert n.ready()
        assert fake.recv() == b"READY=1"
    finally:
        fake.close()


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "2000000"}, 1.0),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}, 0.25),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_is_half_of_watchdog_usec(env, expected):
    assert SystemdNotifier(environ=env).watchdog_interval_s() == expected


def test_watchdog_if_due_pings_at_the_interval(path_socket: FakeNotifySocket):
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": path_socket.value, "WATCHDOG_USEC": "1000000"})
    sent = [t for t in (0.0, 0.1, 0.49, 0.5, 0.7, 1.0, 1.01) if n.watchdog_if_due(t)]
    assert sent == [0.0, 0.5, 1.0]
    assert path_socket.pending() == [b"WATCHDOG=1"] * 3


def test_watchdog_if_due_without_watchdog_sends_nothing(path_socket: FakeNotifySocket):
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": path_socket.value})
    assert not n.watchdog_if_due(0.0)
    assert path_socket.pending() == []


def test_module_functions_read_the_environment_in_a_fresh_process(fake_socket: FakeNotifySocket):
    code = (
        "from vscbf_service.runtime import sdnotify as s\n"
        "assert s.watchdog_interval_s() == 1.5\n"
        "s.ready(); s.status('running'); s.watchdog(); s.stopping()\n"
    )
    env = {**os.environ, "NOTIFY_SOCKET": fake_socket.value, "WATCHDOG_USEC": "3000000"}
    env.pop("WATCHDOG_PID", None)
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    got = [fake_socket.recv() for _ in range(4)]
    assert got == [b"READY=1", b"STATUS=running", b"WATCHDOG=1", b"STOPPING=1"]


def test_default_notifier_is_shared(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(sdnotify, "_default", None)
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.default_notifier() is sdnotify.default_notifier()
    assert sdnotify.ready() is False

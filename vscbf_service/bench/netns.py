"""A private network namespace for the calling thread: its own loopback, no other interface.

ur_rtde connects to the controller's standard ports (30004, 30003, 29999) and lets none
of them be chosen; tests that drive the mock with it run inside a namespace of their
own (we are root in the test container), so that nothing on the machine's standard
ports is reached or disturbed. A network namespace belongs to a thread: sockets and
threads created while the thread is inside stay in the namespace after it leaves.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import socket
import struct
from collections.abc import Iterator

CLONE_NEWNET = 0x40000000
_SIOCGIFFLAGS, _SIOCSIFFLAGS, _IFF_UP = 0x8913, 0x8914, 0x1
_libc = ctypes.CDLL(None, use_errno=True)


def _check(result: int, what: str) -> None:
    if result != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"{what}: {os.strerror(err)}")


def _loopback_up() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        request = struct.pack("16sH14s", b"lo", 0, b"\0" * 14)
        flags = struct.unpack("16sH", fcntl.ioctl(s, _SIOCGIFFLAGS, request)[:18])[1]
        fcntl.ioctl(s, _SIOCSIFFLAGS, struct.pack("16sH14s", b"lo", flags | _IFF_UP, b"\0" * 14))


class PrivateNetwork:
    """A new network namespace; :meth:`inside` runs the calling thread in it."""

    def __init__(self) -> None:
        home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        try:
            _check(_libc.unshare(CLONE_NEWNET), "unshare(CLONE_NEWNET)")
            self.fd = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
            _loopback_up()
        finally:
            _check(_libc.setns(home, CLONE_NEWNET), "setns(home)")
            os.close(home)

    @contextlib.contextmanager
    def inside(self) -> Iterator[None]:
        """Enter the namespace for the block; come back to the one we were in."""
        home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        try:
            _check(_libc.setns(self.fd, CLONE_NEWNET), "setns(private)")
            try:
                yield
            finally:
                _check(_libc.setns(home, CLONE_NEWNET), "setns(home)")
        finally:
            os.close(home)

    def close(self) -> None:
        """Release the namespace (it goes when its last socket does)."""
        os.close(self.fd)


def available() -> str:
    """'' when a private network can be made here, else why not."""
    try:
        PrivateNetwork().close()
    except OSError as error:
        return str(error)
    return ""

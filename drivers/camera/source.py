"""The camera-source interface that every frame producer implements.

A :class:`CameraSource` is opened (device or file acquired), started (streaming),
read (:meth:`~CameraSource.read` the next frame in order, :meth:`~CameraSource.latest`
the newest one, :meth:`~CameraSource.frames` an iterator), stopped and closed. ``with
source:`` opens and starts it and stops and closes it on the way out. Frames are
:class:`~vscbf_service.frame.Frame` objects whatever the source (live RealSense,
RealSense recording, MuJoCo), so perception never knows which.

A finite source (a recording, a joint trajectory) raises :class:`EndOfStream` after
its last frame. Sources that know the robot's joints at a frame report them in
:attr:`CameraSource.joint_positions_rad` (the recorder writes them alongside).
"""

from __future__ import annotations

import abc
from collections.abc import Iterator
from enum import Enum
from types import TracebackType

from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame

#: how long a read waits for a frame by default [s]
DEFAULT_TIMEOUT_S = 5.0


class EndOfStream(CameraError):  # noqa: N818 - an end, not a fault
    """A finite source (recording, trajectory) has delivered its last frame."""


class SourceState(Enum):
    """Life cycle of a source."""

    CLOSED = "closed"
    OPEN = "open"
    STREAMING = "streaming"


class CameraSource(abc.ABC):
    """A producer of RGB-D :class:`Frame` objects (colour RGB, depth in metres aligned to colour).

    Subclasses implement ``_open``, ``_start``, ``_read``, ``_stop`` and ``_close``; the
    base class keeps the life cycle (calls out of order raise :class:`CameraError`,
    ``stop``/``close`` are idempotent).
    """

    #: short name for messages and recordings ("realsense", "sim", a file name)
    name: str = "camera"

    def __init__(self) -> None:
        self._state = SourceState.CLOSED
        self._joints: tuple[float, ...] | None = None

    @property
    def state(self) -> SourceState:
        """Where the source is in its life cycle."""
        return self._state

    @property
    def joint_positions_rad(self) -> tuple[float, ...] | None:
        """Robot joint positions [rad] at the last frame read, when the source knows them."""
        return self._joints

    def open(self) -> None:
        """Acquire the device or file (idempotent)."""
        if self._state is SourceState.CLOSED:
            self._open()
            self._state = SourceState.OPEN

    def start(self) -> None:
        """Start streaming (opens first if needed; idempotent)."""
        self.open()
        if self._state is SourceState.OPEN:
            self._start()
            self._state = SourceState.STREAMING

    def read(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        """The next frame in order, waiting up to ``timeout_s`` [s].

        Raises :class:`EndOfStream` after the last frame of a finite source and
        :class:`CameraError` when no frame comes in time or a frame is corrupt.
        """
        if self._state is not SourceState.STREAMING:
            raise CameraError(f"{self.name}: read() needs a started source (state: {self._state.value})")
        return self._read(timeout_s)

    def latest(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        """The newest frame available (older queued ones are dropped); a live source's default read."""
        return self.read(timeout_s)

    def frames(self, max_frames: int | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> Iterator[Frame]:
        """Frames in order until the source ends or ``max_frames`` were delivered."""
        self.start()
        count = 0
        while max_frames is None or count < max_frames:
            try:
                frame = self.read(timeout_s)
            except EndOfStream:
                return
            count += 1
            yield frame

    def warm_up(self) -> None:  # noqa: B027 - optional hook
        """Do the slow first-frame work now, in the thread that will read (default: nothing).

        A reader thread calls it after :meth:`start`, before the robot connects: e.g. the
        MuJoCo source makes its GL context (bound to the calling thread) and renders once,
        which would otherwise hold the interpreter long enough to starve the robot link.
        """

    def stop(self) -> None:
        """Stop streaming (idempotent)."""
        if self._state is SourceState.STREAMING:
            self._state = SourceState.OPEN
            self._stop()

    def close(self) -> None:
        """Stop and release the device or file (idempotent)."""
        self.stop()
        if self._state is SourceState.OPEN:
            self._state = SourceState.CLOSED
            self._close()

    def __enter__(self) -> CameraSource:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _start(self) -> None: ...

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> Frame: ...

    def _stop(self) -> None:  # noqa: B027 - optional hook
        """Stop streaming (nothing to do by default)."""

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (nothing to do by default)."""

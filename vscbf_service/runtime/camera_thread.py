"""The camera driver's side of the service: a thread that reads a source into a newest-frame slot.

:class:`CameraThread` opens, starts and warms up its :class:`~drivers.camera.source.CameraSource`
in its own thread (a source's resources, a GL context or a USB pipeline, belong to the
thread that uses them), waits until the control loop is ready, then reads frames, paced
for an on-demand source, into a :class:`FrameSlot`. The slot keeps only the newest frame,
with its host arrival time and the joint angles it was taken at when the source knows
them; a frame that the loop never took counts as dropped.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from drivers.camera.source import CameraSource, EndOfStream, SourceState
from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame

log = logging.getLogger("vscbf.camera")


class FrameSlot:
    """The newest frame and when it arrived (host monotonic [s]); older untaken ones are dropped."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._frame: Frame | None = None
        self._joints: tuple[float, ...] | None = None
        self._arrival_s = math.nan
        self._seq = 0
        self._taken_seq = 0
        self.dropped = 0
        self.received = 0
        self.error: str = ""
        self.ended = False
        self._wakeups = 0

    def put(self, frame: Frame, arrival_s: float, joints_rad: tuple[float, ...] | None = None) -> None:
        """Keep ``frame`` (and the joint angles [rad] it was taken at, if known) and wake the loop."""
        with self._cv:
            if self._seq > self._taken_seq:
                self.dropped += 1
            self._frame, self._arrival_s, self._joints = frame, arrival_s, joints_rad
            self._seq += 1
            self.received += 1
            self.error = ""
            self._cv.notify_all()

    def fail(self, message: str) -> None:
        """The camera reported a fault (kept until the next frame)."""
        with self._cv:
            self.error = message
            self._cv.notify_all()

    def end(self) -> None:
        """A finite source delivered its last frame."""
        with self._cv:
            self.ended = True
            self._cv.notify_all()

    def wake(self) -> None:
        """Wake the loop without a frame (signals, commands)."""
        with self._cv:
            self._wakeups += 1
            self._cv.notify_all()

    def take(self, timeout_s: float) -> tuple[Frame, float, tuple[float, ...] | None] | None:
        """The newest frame not yet taken, its arrival time and joints; waits at most ``timeout_s``."""
        with self._cv:
            if self._seq == self._taken_seq:
                wakeups = self._wakeups
                self._cv.wait_for(lambda: self._seq != self._taken_seq or self._wakeups != wakeups, timeout_s)
            if self._seq == self._taken_seq or self._frame is None:
                return None
            self._taken_seq = self._seq
            return self._frame, self._arrival_s, self._joints

    @property
    def last_arrival_s(self) -> float:
        """When the newest frame arrived (NaN before the first)."""
        return self._arrival_s


class CameraThread:
    """Reads ``source`` into a :class:`FrameSlot` in a thread; ``pace_hz`` paces an on-demand source."""

    def __init__(self, source: CameraSource, slot: FrameSlot, *, pace_hz: float | None = None,
                 clock: Callable[[], float] = time.monotonic, read_timeout_s: float = 1.0):
        self.source = source
        self.slot = slot
        self.pace_hz = pace_hz
        self.clock = clock
        self.read_timeout_s = read_timeout_s
        self._stop = threading.Event()
        #: set when the source is open, streaming and warmed up (or failed to be)
        self.ready = threading.Event()
        self._go = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)

    def start(self) -> None:
        """Start the thread: it opens and starts the source if needed, warms it up, then reads."""
        if not self._thread.is_alive() and not self.ready.is_set():
            self._thread.start()

    def start_reading(self) -> None:
        """Let the thread read frames (after its warm-up; :meth:`start` first)."""
        self.start()
        self._go.set()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until the source is open, started and warmed up (or failed: see :attr:`slot`)."""
        return self.ready.wait(timeout_s)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop reading; the thread stops and closes the source on its way out."""
        self._stop.set()
        self._go.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            try:
                if self.source.state is SourceState.CLOSED:
                    self.source.open()
                if self.source.state is SourceState.OPEN:
                    self.source.start()
                self.source.warm_up()
            except Exception as error:
                self.slot.fail(f"camera {self.source.name} did not start: {type(error).__name__}: {error}")
                self.slot.end()
                return
            finally:
                self.ready.set()
            self._go.wait()  # no reads before the loop runs (the robot may not be connected yet)
            self._read_loop()
        finally:  # a source's resources (a GL context, a USB pipeline) belong to this thread
            try:
                self.source.stop()
                self.source.close()
            except Exception:
                log.debug("camera close failed", exc_info=True)

    def _read_loop(self) -> None:
        period = 1.0 / self.pace_hz if self.pace_hz else 0.0
        next_s = self.clock()
        while not self._stop.is_set():
            if period:
                wait = next_s - self.clock()
                if wait > 0 and self._stop.wait(wait):
                    break
                next_s = max(next_s + period, self.clock() - period)
            try:
                frame = self.source.read(self.read_timeout_s)
            except EndOfStream:
                self.slot.end()
                return
            except CameraError as error:
                self.slot.fail(str(error))
                self._stop.wait(0.05)
                continue
            except Exception as error:  # a driver bug must not kill the thread silently
                self.slot.fail(f"{type(error).__name__}: {error}")
                self._stop.wait(0.05)
                continue
            self.slot.put(frame, self.clock(), self.source.joint_positions_rad)

"""RealSense recordings (ROS1 .bag, rosbag2 .db3) as a :class:`CameraSource`.

Plays the file through :mod:`drivers.camera.rsbag` (no librealsense) and turns each
frameset into a :class:`Frame`: colour to RGB, depth to metres (NaN where the sensor
had no return) aligned to colour (in software when the depth stream's geometry
differs from colour's, with :class:`rsbag.align`), device timestamp in seconds. Framesets without both a depth
and a colour frame are skipped. Joint states recorded by :mod:`.recorder` are
reported in :attr:`joint_positions_rad` (the latest at or before each frame).
"""

from __future__ import annotations

import bisect
import time
from pathlib import Path

import numpy as np

from drivers.camera import rsbag
from drivers.camera._align import to_intrinsics
from drivers.camera._recording import Recording
from drivers.camera.recorder import JOINT_STATES_TOPIC
from drivers.camera.source import CameraSource, EndOfStream
from vscbf_service.errors import CameraError
from vscbf_service.frame import Frame, depth_from_raw


class RecordingSource(CameraSource):
    """Frames of a RealSense recording at ``path``.

    ``real_time`` keeps the recording's pace (False: as fast as read), ``repeat`` loops
    at the end instead of raising :class:`EndOfStream`.
    """

    def __init__(self, path: str | Path, *, real_time: bool = False, repeat: bool = False):
        super().__init__()
        self.path = Path(path)
        self.name = self.path.name
        self.real_time = real_time
        self.repeat = repeat
        self._pipe: rsbag.pipeline | None = None
        self._align = rsbag.align(rsbag.stream.color)
        self._joint_times: list[int] = []
        self._joint_q: list[tuple[float, ...]] = []

    def _open(self) -> None:
        rsbag.open_recording(self.path).close()  # fail early, with the file's problem

    def _start(self) -> None:
        cfg = rsbag.config()
        cfg.enable_device_from_file(self.path, repeat_playback=self.repeat)
        pipe = rsbag.pipeline()
        profile = pipe.start(cfg)
        profile.get_device().set_real_time(self.real_time)
        rec: Recording = pipe.recording
        if not any(s.kind.value == "Depth" for s in rec.streams) or not any(
            s.kind.value == "Color" for s in rec.streams
        ):
            pipe.stop()
            names = [s.name for s in rec.streams]
            raise CameraError(f"{self.path}: needs a depth and a colour stream, has {names}")
        states = rec.joint_states(JOINT_STATES_TOPIC)
        self._joint_times = [t for t, _q in states]
        self._joint_q = [q for _t, q in states]
        self._pipe = pipe

    def _read(self, timeout_s: float) -> Frame:
        assert self._pipe is not None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fs = self._pipe.wait_for_frames(max(0, round((deadline - time.monotonic()) * 1e3)))
            except rsbag.EndOfRecording as error:
                raise EndOfStream(f"{self.path}: end of recording") from error
            except rsbag.RecordingError:
                raise
            except RuntimeError as error:
                raise CameraError(f"{self.path}: no frame within {timeout_s:.3f} s") from error
            fs = self._align.process(fs)
            depth, color = fs.get_depth_frame(), fs.get_color_frame()
            if depth is not None and color is not None:
                return self._frame(depth, color)
            if time.monotonic() > deadline:
                raise CameraError(f"{self.path}: no complete depth+colour frameset within {timeout_s:.3f} s")

    def _frame(self, depth: rsbag.depth_frame, color: rsbag.video_frame) -> Frame:
        units = depth.get_units()
        color_k = to_intrinsics(color.profile.spec.intrinsics)
        raw = depth.get_data()
        pixels = color.get_data()
        fmt = color.profile.format()
        if fmt in (rsbag.format.bgr8, rsbag.format.bgra8):
            pixels = pixels[..., 2::-1]
        elif fmt is rsbag.format.rgba8:
            pixels = pixels[..., :3]
        elif fmt is not rsbag.format.rgb8:
            raise CameraError(f"{self.path}: colour format {fmt.name} is not supported")
        t_ns = color.raw.time_ns
        i = bisect.bisect_right(self._joint_times, t_ns) - 1
        self._joints = self._joint_q[i] if i >= 0 else None
        return Frame(
            np.ascontiguousarray(pixels),
            depth_from_raw(raw, units),
            color_k,
            color_k,
            units,
            color.get_timestamp() * 1e-3,
            time.monotonic(),
            color.get_frame_number(),
        )

    def _stop(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None

"""Live Intel RealSense D435i through pyrealsense2 (optional: ``pip install 'vscbf[realsense]'``).

Streams colour (RGB8) and depth (Z16), aligns depth to colour with librealsense's
``rs.align``, and takes the colour intrinsics and the depth units [m/unit] from the
device. Defaults to 640x480 at 30 fps; the D435i streams both up to 848x480 at 90 fps
(colour above 60 fps only at lower resolutions, which the device refuses with a
clear error).

USB drop: when a wait for frames fails (RuntimeError from librealsense: device
disconnected, frame timeout), the pipeline is stopped and restarted, up to
``max_recoveries`` times in a row with ``recovery_wait_s`` [s] between attempts, before
a :class:`CameraError` is raised; a successful frame resets the count.

``playback_file`` plays a recording through the same code path (pyrealsense2's own
player; no camera needed), which is how this driver is tested without hardware.
``rs_module`` injects the pyrealsense2 module (or a compatible one, such as
:mod:`drivers.camera.rsbag`), ``context`` a ``rs.context`` (e.g. one holding a
``rs.software_device``, how the live path is tested without hardware).
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera.source import CameraSource, EndOfStream
from vscbf_service.errors import CameraError
from vscbf_service.frame import DistortionModel, Frame, Intrinsics, depth_from_raw

log = logging.getLogger(__name__)

#: frame rates the D435i offers [Hz]
D435I_FPS = (6, 15, 30, 60, 90)
#: the largest depth stream at 90 fps [px]
D435I_MAX_90FPS = (848, 480)

_MODEL_NAMES = {
    "none": DistortionModel.NONE,
    "brown_conrady": DistortionModel.BROWN_CONRADY,
    "inverse_brown_conrady": DistortionModel.INVERSE_BROWN_CONRADY,
    "modified_brown_conrady": DistortionModel.MODIFIED_BROWN_CONRADY,
    "kannala_brandt4": DistortionModel.KANNALA_BRANDT4,
}


def import_pyrealsense2() -> Any:
    """The pyrealsense2 module, or a :class:`CameraError` saying how to install it."""
    try:
        import pyrealsense2  # type: ignore[import-not-found, unused-ignore]
    except ImportError as error:
        raise CameraError(
            f"pyrealsense2 is not installed ({error}); install the extra: pip install 'vscbf[realsense]'"
        ) from error
    return pyrealsense2


def intrinsics_from_rs(k: Any) -> Intrinsics:
    """The project's :class:`Intrinsics` from pyrealsense2 intrinsics."""
    name = str(getattr(k.model, "name", k.model)).split(".")[-1].lower()
    model = _MODEL_NAMES.get(name)
    if model is None:
        raise CameraError(f"realsense: distortion model {k.model} is not supported")
    c = [float(x) for x in k.coeffs][:5]
    return Intrinsics(
        int(k.width),
        int(k.height),
        float(k.fx),
        float(k.fy),
        float(k.ppx),
        float(k.ppy),
        model,
        (c[0], c[1], c[2], c[3], c[4]),
    )


class RealSenseSource(CameraSource):
    """A live D435i (or a recording played by pyrealsense2) as a :class:`CameraSource`.

    ``width`` x ``height`` [px] at ``fps`` [Hz] for both streams; ``serial`` picks a
    device when several are connected.
    """

    name = "realsense"

    def __init__(
        self,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        *,
        serial: str | None = None,
        playback_file: str | Path | None = None,
        max_recoveries: int = 5,
        recovery_wait_s: float = 1.0,
        rs_module: Any = None,
        context: Any = None,
    ):
        super().__init__()
        if fps not in D435I_FPS:
            raise CameraError(f"realsense: {fps} fps is not a D435i rate (one of {D435I_FPS})")
        if width <= 0 or height <= 0 or width > 1280 or height > 800:
            raise CameraError(f"realsense: {width}x{height} is not a D435i stream size")
        if fps == 90 and (width > D435I_MAX_90FPS[0] or height > D435I_MAX_90FPS[1]):
            raise CameraError(f"realsense: 90 fps goes up to {D435I_MAX_90FPS[0]}x{D435I_MAX_90FPS[1]}")
        self.width, self.height, self.fps = width, height, fps
        self.serial = serial
        self.playback_file = Path(playback_file) if playback_file is not None else None
        if self.playback_file is not None:
            self.name = self.playback_file.name
        self.max_recoveries = max_recoveries
        self.recovery_wait_s = recovery_wait_s
        self._rs: Any = rs_module
        self._context: Any = context
        self._pipe: Any = None
        self._align: Any = None
        self.depth_scale_m = 0.001
        self.color_intrinsics: Intrinsics | None = None
        #: restarts in a row since the last good frame, and over the source's life
        self.recoveries = 0
        self.restarts_total = 0

    def _open(self) -> None:
        if self._rs is None:
            self._rs = import_pyrealsense2()
        if self.playback_file is None and self._context is None:  # a given context may hold software devices
            devices = list(self._rs.context().query_devices())
            if not devices:
                raise CameraError("realsense: no RealSense device connected (USB 3 cable? udev rules?)")
        elif self.playback_file is not None and not self.playback_file.exists():
            raise CameraError(f"{self.playback_file}: no such recording")

    def _config(self) -> Any:
        rs = self._rs
        cfg = rs.config()
        if self.playback_file is not None:
            cfg.enable_device_from_file(str(self.playback_file), repeat_playback=False)
            cfg.enable_stream(rs.stream.depth)
            cfg.enable_stream(rs.stream.color)
            return cfg
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        return cfg

    def _start(self) -> None:
        rs = self._rs
        pipe = rs.pipeline(self._context) if self._context is not None else rs.pipeline()
        try:
            profile = pipe.start(self._config())
            if self.playback_file is not None:
                profile.get_device().as_playback().set_real_time(False)
            self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
            color_profile = profile.get_stream(rs.stream.color).as_video_stream_profile()
            self.color_intrinsics = intrinsics_from_rs(color_profile.get_intrinsics())
        except RuntimeError as error:
            with contextlib.suppress(RuntimeError):
                pipe.stop()
            raise CameraError(f"{self.name}: cannot start streaming ({error})") from error
        self._align = rs.align(rs.stream.color)
        self._pipe = pipe

    def _recover(self, error: Exception) -> None:
        """Restart the pipeline after a failed wait, or raise when recoveries are used up."""
        if self.playback_file is not None:
            raise EndOfStream(f"{self.name}: end of recording ({error})") from error
        if self.recoveries >= self.max_recoveries:
            raise CameraError(
                f"realsense: no frames after {self.recoveries} restarts (last error: {error}); "
                "is the camera connected?"
            ) from error
        self.recoveries += 1
        self.restarts_total += 1
        log.warning(
            "realsense: %s; restarting the pipeline (%d/%d)", error, self.recoveries, self.max_recoveries
        )
        with contextlib.suppress(Exception):
            self._pipe.stop()
        self._pipe = None
        time.sleep(self.recovery_wait_s)
        try:
            self._start()
        except CameraError as restart_error:
            log.warning("realsense: restart failed: %s", restart_error)

    def _wait(self, timeout_s: float) -> Any:
        for _attempt in range(self.max_recoveries + 1):
            if self._pipe is None:
                self._recover(RuntimeError("pipeline not running"))
                continue
            try:
                frames = self._pipe.wait_for_frames(max(1, round(timeout_s * 1e3)))
            except RuntimeError as error:
                self._recover(error)
                continue
            self.recoveries = 0
            return frames
        raise CameraError(f"realsense: no frames after {self.max_recoveries} restarts")

    def _read(self, timeout_s: float) -> Frame:
        return self._to_frame(self._wait(timeout_s))

    def latest(self, timeout_s: float = 5.0) -> Frame:
        """The newest frameset: waits for one, then drains whatever queued behind it."""
        if self.playback_file is not None:
            return self.read(timeout_s)
        frames = self._wait(timeout_s)
        for _ in range(64):  # bounded: a queue holds a few framesets at most
            newer = self._pipe.poll_for_frames()
            if not newer:
                break
            frames = newer
        return self._to_frame(frames)

    def _to_frame(self, frames: Any) -> Frame:
        aligned = self._align.process(frames)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not color:
            raise CameraError(f"{self.name}: frameset without depth or colour")
        k = intrinsics_from_rs(color.profile.as_video_stream_profile().get_intrinsics())
        raw = np.asanyarray(depth.get_data()).copy()
        pixels = np.asanyarray(color.get_data()).copy()
        fmt = str(color.profile.format()).split(".")[-1]
        if fmt == "bgr8":
            pixels = np.ascontiguousarray(pixels[..., ::-1])
        elif fmt != "rgb8":
            raise CameraError(f"{self.name}: colour format {fmt} is not supported (need rgb8 or bgr8)")
        return Frame(
            pixels,
            depth_from_raw(raw, self.depth_scale_m),
            k,
            k,
            self.depth_scale_m,
            float(color.get_timestamp()) * 1e-3,
            time.monotonic(),
            int(color.get_frame_number()),
        )

    def _stop(self) -> None:
        if self._pipe is not None:
            with contextlib.suppress(RuntimeError):
                self._pipe.stop()
            self._pipe = None

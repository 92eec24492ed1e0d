"""RealSense recordings played back without librealsense, behind a pyrealsense2-like surface.

Code written for pyrealsense2 runs on a recording by changing one import::

    from drivers.camera import rsbag as rs

    config = rs.config()
    config.enable_device_from_file("run.bag", repeat_playback=False)
    pipeline = rs.pipeline()
    profile = pipeline.start(config)
    profile.get_device().as_playback().set_real_time(False)
    while True:
        try:
            frames = pipeline.wait_for_frames(5000)
        except RuntimeError:  # end of file, as in pyrealsense2
            break
        depth = frames.get_depth_frame()
        z = np.asanyarray(depth.get_data()) * depth.get_units()  # [m]

Both RealSense layouts are read: ROS1 ``.bag`` (librealsense up to 2.57; via
:mod:`._ros1`) and rosbag2 ``.db3`` (2.58 and newer; via :mod:`._rosbag2`). Only depth
and colour video streams are played; IMU, infrared and metadata other than the frame
number, timestamp and timestamp domain are skipped.

Framesets: frames are grouped in recording order; a set is delivered once every
enabled stream has a frame, or as a partial set when a stream delivers its next frame
before the others caught up (so no frame is dropped; ``get_color_frame()`` of a
partial set is None). Real-time playback (the default, as in pyrealsense2) waits until
a set is due by the recording's clock; ``set_real_time(False)`` delivers as fast as
the caller reads.

Lower-case class names are pyrealsense2's, kept so that code ports by import.
"""

from __future__ import annotations

import datetime
import stat
import time
from collections.abc import Iterator
from enum import Enum
from pathlib import Path

import numpy as np

from drivers.camera._recording import (
    Distortion,
    EndOfRecording,
    RawFrame,
    Recording,
    RecordingError,
    StreamKind,
    StreamSpec,
    stream_to_stream,
)

__all__ = [
    "EndOfRecording",
    "RecordingError",
    "align",
    "composite_frame",
    "config",
    "depth_frame",
    "depth_sensor",
    "distortion",
    "format",
    "frame",
    "intrinsics",
    "open_recording",
    "pipeline",
    "pipeline_profile",
    "playback",
    "stream",
    "stream_profile",
    "video_frame",
    "video_stream_profile",
]

distortion = Distortion


class stream(Enum):  # noqa: N801 - pyrealsense2's name
    """Stream types (``rs.stream``)."""

    any = 0
    depth = 1
    color = 2


class format(Enum):  # noqa: N801 - pyrealsense2's name
    """Pixel formats (``rs.format``)."""

    any = "any"
    z16 = "z16"
    rgb8 = "rgb8"
    bgr8 = "bgr8"
    rgba8 = "rgba8"
    bgra8 = "bgra8"
    y8 = "y8"


_STREAM_OF_KIND = {StreamKind.DEPTH: stream.depth, StreamKind.COLOR: stream.color}
_DEFAULT_TIMEOUT_MS = 5000


def _file_kind(mode: int) -> str:
    """What a non-regular file is, in words."""
    for test, name in (
        (stat.S_ISFIFO, "FIFO"),
        (stat.S_ISDIR, "directory"),
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISSOCK, "socket"),
    ):
        if test(mode):
            return name
    return "special file"


def open_recording(path: str | Path) -> Recording:
    """Open a RealSense recording, picking the reader by the file's first bytes.

    Raises :class:`RecordingError` (a CameraError and a RuntimeError) naming the file
    and the problem: missing, not a regular file (a FIFO would block), empty, not a
    recording, truncated or corrupt, or a recorded stream without frames.
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except FileNotFoundError as error:
        raise RecordingError(p, "no such file") from error
    except OSError as error:
        raise RecordingError(p, f"cannot read ({error.strerror})") from error
    if not stat.S_ISREG(mode):
        # opening a FIFO blocks until a writer appears: refuse before open()
        kind = _file_kind(mode)
        raise RecordingError(p, f"not a regular file (a {kind}): a recording is a .bag or .db3 file")
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
    except OSError as error:
        raise RecordingError(p, f"cannot read ({error.strerror})") from error
    if not head:
        raise RecordingError(p, "the file is empty (0 bytes)")
    if head.startswith(b"#ROSBAG V2.0"):
        from drivers.camera._ros1 import Ros1Recording

        return Ros1Recording(p)
    if head.startswith(b"SQLite format 3\x00"):
        from drivers.camera._rosbag2 import Rosbag2Recording

        return Rosbag2Recording(p)
    raise RecordingError(
        p, f"not a RealSense recording (starts with {head[:12]!r}; expected a ROS1 bag or a SQLite .db3)"
    )


class intrinsics:  # noqa: N801
    """Stream intrinsics (``rs.intrinsics``): size [px], focal lengths [px], principal point [px]."""

    def __init__(self) -> None:
        self.width = 0
        self.height = 0
        self.fx = 0.0
        self.fy = 0.0
        self.ppx = 0.0
        self.ppy = 0.0
        self.model = Distortion.none
        self.coeffs = [0.0] * 5

    def __repr__(self) -> str:
        return (
            f"[ {self.width}x{self.height}  p[{self.ppx} {self.ppy}]  f[{self.fx} {self.fy}]  "
            f"{self.model.value} [{' '.join(str(c) for c in self.coeffs)}] ]"
        )


class stream_profile:  # noqa: N801
    """A recorded stream (``rs.stream_profile``)."""

    def __init__(self, spec: StreamSpec, uid: int):
        self._spec = spec
        self._uid = uid

    def stream_type(self) -> stream:
        """``stream.depth`` or ``stream.color``."""
        return _STREAM_OF_KIND[self._spec.kind]

    def stream_index(self) -> int:
        """Index of the stream among streams of its type."""
        return self._spec.index

    def stream_name(self) -> str:
        """Name as in pyrealsense2 (``"Depth"``, ``"Color"``)."""
        return self._spec.kind.value

    def unique_id(self) -> int:
        """A number unique to the stream in this playback."""
        return self._uid

    def format(self) -> format:
        """Pixel format of the recorded frames."""
        return format(self._spec.format)

    def fps(self) -> int:
        """Nominal frame rate [Hz]."""
        return self._spec.fps

    def is_video_stream_profile(self) -> bool:
        """Always True (only video streams are played)."""
        return True

    @property
    def spec(self) -> StreamSpec:
        """The recorded stream's description (a vscbf extension)."""
        return self._spec

    def as_video_stream_profile(self) -> video_stream_profile:
        """The same profile as a video stream profile."""
        return video_stream_profile(self._spec, self._uid)

    def __repr__(self) -> str:
        s = self._spec
        return f"<rsbag.stream_profile: {s.kind.value}({s.index}) {s.format} @ {s.fps}>"


class video_stream_profile(stream_profile):  # noqa: N801
    """A recorded video stream with its intrinsics (``rs.video_stream_profile``)."""

    def width(self) -> int:
        """Image width [px]."""
        return self._spec.intrinsics.width

    def height(self) -> int:
        """Image height [px]."""
        return self._spec.intrinsics.height

    def get_intrinsics(self) -> intrinsics:
        """A fresh copy of the recorded intrinsics."""
        src = self._spec.intrinsics
        out = intrinsics()
        out.width, out.height = src.width, src.height
        out.fx, out.fy, out.ppx, out.ppy = src.fx, src.fy, src.ppx, src.ppy
        out.model = src.model
        out.coeffs = list(src.coeffs)
        return out

    @property
    def intrinsics(self) -> intrinsics:
        """The recorded intrinsics (as pyrealsense2's property)."""
        return self.get_intrinsics()


class frame:  # noqa: N801
    """One recorded frame (``rs.frame``)."""

    def __init__(self, raw: RawFrame, profile: video_stream_profile, depth_units_m: float | None):
        self._raw = raw
        self._profile = profile
        self._units = depth_units_m

    @property
    def raw(self) -> RawFrame:
        """The decoded frame with its time in the recording (a vscbf extension)."""
        return self._raw

    def get_data(self) -> np.ndarray:
        """The pixels, read-only: (h, w) uint16 raw depth or (h, w, c) uint8 in the recorded format."""
        return self._raw.data

    def get_frame_number(self) -> int:
        """The frame counter that the device stamped."""
        return self._raw.frame_number

    def get_timestamp(self) -> float:
        """Device timestamp [ms]."""
        return self._raw.timestamp_ms

    def get_frame_timestamp_domain(self) -> str:
        """The clock of the timestamp, as recorded (``"Hardware Clock"``, ``"System Time"``...)."""
        return self._raw.timestamp_domain

    def get_profile(self) -> video_stream_profile:
        """The stream this frame belongs to."""
        return self._profile

    @property
    def profile(self) -> video_stream_profile:
        """The stream this frame belongs to (as pyrealsense2's property)."""
        return self._profile

    def get_data_size(self) -> int:
        """Size of the pixel buffer [bytes]."""
        return int(self._raw.data.nbytes)

    def is_depth_frame(self) -> bool:
        """True for a depth frame."""
        return self._raw.stream.kind is StreamKind.DEPTH

    def is_video_frame(self) -> bool:
        """Always True."""
        return True

    def as_video_frame(self) -> video_frame:
        """The same frame as a video frame."""
        return video_frame(self._raw, self._profile, self._units)

    def as_depth_frame(self) -> depth_frame:
        """The same frame as a depth frame (raises RuntimeError for colour)."""
        if not self.is_depth_frame():
            raise RuntimeError("not a depth frame")
        return depth_frame(self._raw, self._profile, self._units)

    def __bool__(self) -> bool:
        return True


class video_frame(frame):  # noqa: N801
    """A frame with an image (``rs.video_frame``)."""

    def get_width(self) -> int:
        """Image width [px]."""
        return int(self._raw.data.shape[1])

    def get_height(self) -> int:
        """Image height [px]."""
        return int(self._raw.data.shape[0])

    def get_bytes_per_pixel(self) -> int:
        """Bytes of one pixel."""
        d = self._raw.data
        return int(d.itemsize * (d.shape[2] if d.ndim == 3 else 1))

    def get_stride_in_bytes(self) -> int:
        """Bytes of one row."""
        return self.get_width() * self.get_bytes_per_pixel()


class depth_frame(video_frame):  # noqa: N801
    """A depth frame (``rs.depth_frame``): raw Z16 units and their size."""

    def get_units(self) -> float:
        """Size of one depth unit [m] (0.001 when the recording names none)."""
        return 0.001 if self._units is None else self._units

    def get_distance(self, x: int, y: int) -> float:
        """Depth [m] at column ``x``, row ``y`` (0 where the sensor had no return)."""
        return float(self._raw.data[y, x]) * self.get_units()


class composite_frame:  # noqa: N801
    """A set of frames delivered together (``rs.composite_frame``, a frameset)."""

    def __init__(self, frames: list[video_frame]):
        self._frames = frames

    def size(self) -> int:
        """Number of frames in the set."""
        return len(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[video_frame]:
        return iter(self._frames)

    def __getitem__(self, i: int) -> video_frame:
        return self._frames[i]

    def __bool__(self) -> bool:
        return bool(self._frames)

    def first_or_default(self, s: stream, f: format = format.any) -> video_frame | None:
        """The first frame of stream type ``s`` (and format ``f``), or None."""
        for fr in self._frames:
            if fr.profile.stream_type() is s and f in (format.any, fr.profile.format()):
                return fr
        return None

    def first(self, s: stream, f: format = format.any) -> video_frame:
        """The first frame of stream type ``s``; RuntimeError if there is none."""
        fr = self.first_or_default(s, f)
        if fr is None:
            raise RuntimeError(f"frameset has no {s.name} frame")
        return fr

    def get_depth_frame(self) -> depth_frame | None:
        """The depth frame, or None if this set has none."""
        fr = self.first_or_default(stream.depth)
        return None if fr is None else fr.as_depth_frame()

    def get_color_frame(self) -> video_frame | None:
        """The colour frame, or None if this set has none."""
        return self.first_or_default(stream.color)

    def get_frame_number(self) -> int:
        """Frame number of the set's first frame."""
        return self._frames[0].get_frame_number()

    def get_timestamp(self) -> float:
        """Timestamp of the set's first frame [ms]."""
        return self._frames[0].get_timestamp()


class align:  # noqa: N801
    """Depth aligned to another stream (``rs.align``), in software; see :mod:`._align`.

    Only alignment to colour is supported. The depth-to-colour extrinsics are the
    recorded ones (``tf`` topics); identity when the file relates the streams by none.
    The pixels equal those of pyrealsense2 2.57's ``rs.align`` on x86 (its SSE path);
    2.59's scalar path rounds footprints differently (at most a pixel apart).
    """

    def __init__(self, align_to: stream):
        if align_to is not stream.color:
            raise RuntimeError(f"rsbag.align supports aligning to colour only, not {align_to.name}")
        self._to = align_to

    def process(self, frames: composite_frame) -> composite_frame:
        """The same set with its depth frame re-projected into the colour frame's pixels."""
        from dataclasses import replace

        from drivers.camera._align import align_depth_to_color, same_geometry, to_intrinsics

        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if depth is None or color is None:
            return frames
        d_spec, c_spec = depth.profile.spec, color.profile.spec
        depth_k, color_k = to_intrinsics(d_spec.intrinsics), to_intrinsics(c_spec.intrinsics)
        extrinsics = stream_to_stream(d_spec, c_spec)
        R, t = extrinsics if extrinsics is not None else (np.eye(3), np.zeros(3))
        rigid_identity = np.allclose(R, np.eye(3), atol=1e-9) and np.allclose(t, 0, atol=1e-9)
        if rigid_identity and same_geometry(depth_k, color_k):
            return frames
        data = align_depth_to_color(depth.get_data(), depth.get_units(), depth_k, color_k, R, t)
        data.flags.writeable = False
        spec = replace(d_spec, intrinsics=c_spec.intrinsics)
        raw = replace(depth.raw, stream=spec, data=data)
        aligned = video_frame(raw, video_stream_profile(spec, depth.profile.unique_id()), depth._units)
        return composite_frame([aligned if f.is_depth_frame() else f for f in frames])


class depth_sensor:  # noqa: N801
    """The recorded depth sensor (``rs.depth_sensor``)."""

    def __init__(self, depth_units_m: float | None):
        self._units = depth_units_m

    def get_depth_scale(self) -> float:
        """Size of one depth unit [m]."""
        return 0.001 if self._units is None else self._units


class playback:  # noqa: N801
    """The playback device of a started pipeline (``rs.playback``)."""

    def __init__(self, pipe: pipeline):
        self._pipe = pipe

    def as_playback(self) -> playback:
        """Itself (pyrealsense2's devices are cast to playback)."""
        return self

    def set_real_time(self, real_time: bool) -> None:
        """Deliver at the recording's pace (True) or as fast as read (False)."""
        self._pipe._set_real_time(real_time)

    def is_real_time(self) -> bool:
        """Whether playback keeps the recording's pace."""
        return self._pipe._real_time

    def file_name(self) -> str:
        """Path of the recording."""
        return str(self._pipe._recording_or_raise().path)

    def get_duration(self) -> datetime.timedelta:
        """Length of the recording."""
        return datetime.timedelta(microseconds=self._pipe._recording_or_raise().duration_ns / 1e3)

    def first_depth_sensor(self) -> depth_sensor:
        """The depth sensor, for its depth scale."""
        return depth_sensor(self._pipe._recording_or_raise().depth_units_m)

    def pause(self) -> None:
        """Stop the real-time clock until :meth:`resume`."""
        self._pipe._pause()

    def resume(self) -> None:
        """Restart the real-time clock."""
        self._pipe._resume()


class pipeline_profile:  # noqa: N801
    """What a started pipeline plays (``rs.pipeline_profile``)."""

    def __init__(self, pipe: pipeline, profiles: list[video_stream_profile]):
        self._pipe = pipe
        self._profiles = profiles

    def get_device(self) -> playback:
        """The playback device."""
        return playback(self._pipe)

    def get_streams(self) -> list[video_stream_profile]:
        """The enabled streams."""
        return list(self._profiles)

    def get_stream(self, s: stream, index: int = -1) -> video_stream_profile:
        """The enabled stream of type ``s`` (and ``index``); RuntimeError if absent."""
        for p in self._profiles:
            if p.stream_type() is s and index in (-1, p.stream_index()):
                return p
        raise RuntimeError(f"profile does not contain the requested stream {s.name}")


class config:  # noqa: N801
    """What to play (``rs.config``)."""

    def __init__(self) -> None:
        self._file: Path | None = None
        self._repeat = True
        self._wanted: list[tuple[stream, int]] = []

    def enable_device_from_file(self, file_name: str | Path, repeat_playback: bool = True) -> None:
        """Play ``file_name``; loop forever when ``repeat_playback`` (pyrealsense2's default)."""
        self._file = Path(file_name)
        self._repeat = bool(repeat_playback)

    def enable_stream(self, stream_type: stream, *args: object, **kwargs: object) -> None:
        """Play stream type ``stream_type`` (an int after it is the stream index; sizes are ignored)."""
        index = args[0] if len(args) in (1, 4, 5) and isinstance(args[0], int) else -1
        self._wanted.append((stream_type, int(kwargs.get("stream_index", index))))  # type: ignore[call-overload]

    def enable_all_streams(self) -> None:
        """Play every recorded stream (the default)."""
        self._wanted.clear()

    def disable_all_streams(self) -> None:
        """Forget enabled streams (then every recorded one is played)."""
        self._wanted.clear()


class pipeline:  # noqa: N801
    """Plays a recording as framesets (``rs.pipeline``)."""

    def __init__(self, ctx: object | None = None) -> None:
        self._recording: Recording | None = None
        self._real_time = True
        self._paused_at: float | None = None
        self._held: composite_frame | None = None

    def start(self, cfg: config | None = None) -> pipeline_profile:
        """Open the configured file and start playback; :class:`RecordingError` if it is unusable."""
        if self._recording is not None:
            raise RuntimeError("pipeline already started")
        if cfg is None or cfg._file is None:
            raise RecordingError(
                "<no file>", "rsbag plays recordings only: call config.enable_device_from_file"
            )
        rec = open_recording(cfg._file)
        chosen = [
            s
            for s in rec.streams
            if not cfg._wanted
            or any(w in (stream.any, _STREAM_OF_KIND[s.kind]) and i in (-1, s.index) for w, i in cfg._wanted)
        ]
        if not chosen:
            rec.close()
            raise RecordingError(
                rec.path, f"none of the requested streams is recorded ({[s.name for s in rec.streams]})"
            )
        self._recording = rec
        self._repeat = cfg._repeat
        self._profiles = {s.name: video_stream_profile(s, uid) for uid, s in enumerate(chosen, start=1)}
        self._rewind()
        return pipeline_profile(self, list(self._profiles.values()))

    @property
    def recording(self) -> Recording:
        """The open recording (a vscbf extension); RuntimeError before start()."""
        return self._recording_or_raise()

    def get_active_profile(self) -> pipeline_profile:
        """The profile of the running playback."""
        self._recording_or_raise()
        return pipeline_profile(self, list(self._profiles.values()))

    def _recording_or_raise(self) -> Recording:
        if self._recording is None:
            raise RuntimeError("pipeline is not started")
        return self._recording

    def _rewind(self) -> None:
        rec = self._recording_or_raise()
        self._frames = rec.frames()
        self._pending: dict[str, video_frame] = {}
        self._ready: list[composite_frame] = []
        self._first_ns: int | None = None
        self._clock0 = time.monotonic()
        self._delivered = 0

    def _set_real_time(self, real_time: bool) -> None:
        self._real_time = bool(real_time)
        self._first_ns = None  # re-anchor the clock at the next set

    def _pause(self) -> None:
        if self._paused_at is None:
            self._paused_at = time.monotonic()

    def _resume(self) -> None:
        if self._paused_at is not None:
            self._clock0 += time.monotonic() - self._paused_at
            self._paused_at = None

    def _flush_pending(self) -> None:
        if self._pending:
            order = list(self._profiles)
            self._ready.append(
                composite_frame(sorted(self._pending.values(), key=lambda f: order.index(f._raw.stream.name)))
            )
            self._pending = {}

    def _next_set(self) -> composite_frame | None:
        """The next frameset in recording order, or None at the end of the file."""
        rec = self._recording_or_raise()
        while not self._ready:
            raw = next(self._frames, None)
            if raw is None:
                self._flush_pending()
                if self._ready:
                    break
                if self._repeat and self._delivered:
                    self._frames = rec.frames()
                    self._first_ns = None
                    self._delivered = 0
                    continue
                return None
            profile = self._profiles.get(raw.stream.name)
            if profile is None:
                continue
            if raw.stream.name in self._pending:
                self._flush_pending()
            self._pending[raw.stream.name] = video_frame(raw, profile, rec.depth_units_m)
            if len(self._pending) == len(self._profiles):
                self._flush_pending()
        self._delivered += 1
        return self._ready.pop(0)

    def _due_s(self, fs: composite_frame) -> float:
        """Seconds until ``fs`` is due in real-time playback (0 when not real time)."""
        t_ns = max(f._raw.time_ns for f in fs)
        if not self._real_time:
            return 0.0
        if self._first_ns is None:
            self._first_ns, self._clock0 = t_ns, time.monotonic()
            return 0.0
        if self._paused_at is not None:
            return float("inf")
        return self._clock0 + (t_ns - self._first_ns) * 1e-9 - time.monotonic()

    def try_wait_for_frames(self, timeout_ms: int = _DEFAULT_TIMEOUT_MS) -> tuple[bool, composite_frame]:
        """``(True, frameset)``, or ``(False, empty set)`` at the end or when none is due in time."""
        try:
            return True, self.wait_for_frames(timeout_ms)
        except RuntimeError:
            return False, composite_frame([])

    def poll_for_frames(self) -> composite_frame:
        """The next frameset if it is due now, else an empty (falsy) set."""
        ok, fs = self.try_wait_for_frames(0)
        return fs if ok else composite_frame([])

    def wait_for_frames(self, timeout_ms: int = _DEFAULT_TIMEOUT_MS) -> composite_frame:
        """The next frameset, waiting in real-time playback until it is due.

        Raises :class:`EndOfRecording` (a RuntimeError, as pyrealsense2's "Frame didn't
        arrive") at the end of a file that does not repeat, or RuntimeError when the next
        set is not due within ``timeout_ms`` [ms]; a :class:`RecordingError` for a corrupt file.
        """
        rec = self._recording_or_raise()
        fs: composite_frame | None
        if self._held is not None:
            fs, self._held = self._held, None
        else:
            fs = self._next_set()
        if fs is None:
            raise EndOfRecording(rec.path, f"end of recording: frame didn't arrive within {timeout_ms}")
        due = self._due_s(fs)
        if due > timeout_ms / 1e3:
            if timeout_ms > 0:
                time.sleep(timeout_ms / 1e3)
            self._held = fs
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        if due > 0:
            time.sleep(due)
        return fs

    def stop(self) -> None:
        """Stop playback and close the file."""
        if self._recording is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._recording.close()
        self._recording = None
        self._held = None

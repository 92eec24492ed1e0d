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
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from drivers.camera import _rsutil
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
from vscbf_service.errors import CameraError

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


class camera_info(Enum):  # noqa: N801 - pyrealsense2's name
    """Device and sensor information keys (``rs.camera_info``), valued by their names in recordings."""

    name = "Name"
    serial_number = "Serial Number"
    firmware_version = "Firmware Version"
    recommended_firmware_version = "Recommended Firmware Version"
    physical_port = "Physical Port"
    debug_op_code = "Debug Op Code"
    advanced_mode = "Advanced Mode"
    product_id = "Product Id"
    camera_locked = "Camera Locked"
    usb_type_descriptor = "Usb Type Descriptor"
    product_line = "Product Line"
    asic_serial_number = "Asic Serial Number"
    firmware_update_id = "Firmware Update Id"
    ip_address = "IP Address"
    dfu_device_path = "DFU Device Path"


class playback_status(Enum):  # noqa: N801 - pyrealsense2's name
    """State of a playback (``rs.playback_status``)."""

    unknown = 0
    playing = 1
    paused = 2
    stopped = 3


class option(Enum):  # noqa: N801 - pyrealsense2's name
    """The options that rsbag's processing blocks report (``rs.option``; a subset)."""

    color_scheme = "Color Scheme"
    histogram_equalization_enabled = "Histogram Equalization Enabled"
    min_distance = "Min Distance"
    max_distance = "Max Distance"
    visual_preset = "Visual Preset"
    filter_magnitude = "Filter Magnitude"


class UnsupportedFeature(CameraError, NotImplementedError):  # noqa: N818 - what it is
    """A part of pyrealsense2 that rsbag does not offer (a NotImplementedError, named)."""


_STREAM_OF_KIND = {StreamKind.DEPTH: stream.depth, StreamKind.COLOR: stream.color}
_DEFAULT_TIMEOUT_MS = 5000
_WHAT_RSBAG_IS = "rsbag plays recorded depth and colour streams only"


def _not_offered(what: str) -> UnsupportedFeature:
    return UnsupportedFeature(f"rsbag does not offer pyrealsense2's {what} ({_WHAT_RSBAG_IS})")


def __getattr__(name: str) -> object:
    """pyrealsense2 names that rsbag lacks raise :class:`UnsupportedFeature` naming them."""
    from drivers.camera._pyrealsense2_names import MODULE

    if name in MODULE:
        raise _not_offered(f"rs.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _Surface:
    """Mixin: a pyrealsense2 attribute that the class lacks raises :class:`UnsupportedFeature`.

    ``_pyrealsense2_class`` names the pyrealsense2 class whose attributes count.
    """

    _pyrealsense2_class = ""

    def __getattr__(self, name: str) -> object:
        from drivers.camera._pyrealsense2_names import CLASSES

        if not name.startswith("_") and name in CLASSES.get(self._pyrealsense2_class, ()):
            raise _not_offered(f"{self._pyrealsense2_class}.{name}()")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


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


class intrinsics(_Surface):  # noqa: N801
    """Stream intrinsics (``rs.intrinsics``): size [px], focal lengths [px], principal point [px]."""

    _pyrealsense2_class = "intrinsics"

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


class extrinsics(_Surface):  # noqa: N801
    """A rigid transform between two streams (``rs.extrinsics``).

    ``rotation``: 9 numbers, column-major as librealsense stores them; ``translation``
    [m]. A point moves as ``p_to = R p_from + t``.
    """

    _pyrealsense2_class = "extrinsics"

    def __init__(self) -> None:
        self.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        self.translation = [0.0, 0.0, 0.0]

    @classmethod
    def from_matrix(cls, R: np.ndarray, t: np.ndarray) -> extrinsics:
        """From a row-major (3, 3) rotation and a (3,) translation [m], rounded to float32 as librealsense."""
        out = cls()
        out.rotation = [float(np.float32(x)) for x in np.asarray(R, dtype=float).T.ravel()]
        out.translation = [float(np.float32(x)) for x in np.asarray(t, dtype=float).ravel()]
        return out

    def __repr__(self) -> str:
        return f"rotation: {self.rotation}\ntranslation: {self.translation}"


def _intrinsics_args(intrin: intrinsics) -> tuple[Distortion, list[float], float, float, float, float]:
    model = intrin.model
    if not isinstance(model, Distortion):
        model = Distortion[str(model).split(".")[-1]]
    return model, list(intrin.coeffs), intrin.fx, intrin.fy, intrin.ppx, intrin.ppy


def rs2_project_point_to_pixel(intrin: intrinsics, point: list[float]) -> list[float]:
    """Pixel ``[u, v]`` [px] of a camera point [m], with the stream's distortion model (as librealsense)."""
    u, v = _rsutil.project(*_intrinsics_args(intrin), (point[0], point[1], point[2]))
    return [float(u), float(v)]


def rs2_deproject_pixel_to_point(intrin: intrinsics, pixel: list[float], depth: float) -> list[float]:
    """Camera point ``[x, y, z]`` [m] of pixel ``[u, v]`` at ``depth`` [m] (as librealsense)."""
    x, y, z = _rsutil.deproject(*_intrinsics_args(intrin), (pixel[0], pixel[1]), depth)
    return [float(x), float(y), float(z)]


def rs2_transform_point_to_point(extrin: extrinsics, from_point: list[float]) -> list[float]:
    """A point [m] moved by ``extrin`` (``R p + t``)."""
    p = _rsutil.transform(extrin.rotation, extrin.translation, (from_point[0], from_point[1], from_point[2]))
    return [float(c) for c in p]


def rs2_fov(intrin: intrinsics) -> list[float]:
    """Horizontal and vertical field of view [deg]."""
    return list(_rsutil.fov(intrin.width, intrin.height, intrin.fx, intrin.fy, intrin.ppx, intrin.ppy))


class stream_profile(_Surface):  # noqa: N801
    """A recorded stream (``rs.stream_profile``)."""

    _pyrealsense2_class = "stream_profile"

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

    def is_default(self) -> bool:
        """Whether this is the stream's default profile (a recording's streams are its only ones)."""
        return True

    def get_extrinsics_to(self, to: stream_profile) -> extrinsics:
        """The recorded transform from this stream to ``to``.

        RuntimeError "Requested extrinsics are not available!" (pyrealsense2's) when the
        recording relates the two streams by none.
        """
        if to.spec.name == self._spec.name:
            return extrinsics()
        found = stream_to_stream(self._spec, to.spec)
        if found is None:
            raise RuntimeError("Requested extrinsics are not available!")
        return extrinsics.from_matrix(*found)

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

    _pyrealsense2_class = "video_stream_profile"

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


class frame(_Surface):  # noqa: N801
    """One recorded frame (``rs.frame``)."""

    _pyrealsense2_class = "frame"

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
        """True for a depth frame (raw Z16 depth; a colorized depth image is not one)."""
        return self._raw.stream.kind is StreamKind.DEPTH and self._raw.stream.format == "z16"

    def is_frameset(self) -> bool:
        """False: a single frame."""
        return False

    def is_points(self) -> bool:
        """False: an image (see :class:`points`)."""
        return False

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

    _pyrealsense2_class = "video_frame"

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

    _pyrealsense2_class = "depth_frame"

    def get_units(self) -> float:
        """Size of one depth unit [m] (0.001 when the recording names none)."""
        return 0.001 if self._units is None else self._units

    def get_distance(self, x: int, y: int) -> float:
        """Depth [m] at column ``x``, row ``y`` (0 where the sensor had no return)."""
        return float(self._raw.data[y, x]) * self.get_units()


class composite_frame(_Surface):  # noqa: N801
    """A set of frames delivered together (``rs.composite_frame``, a frameset)."""

    _pyrealsense2_class = "composite_frame"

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

    def is_frameset(self) -> bool:
        """True: a set of frames."""
        return True

    def as_frameset(self) -> composite_frame:
        """Itself."""
        return self

    def get_frame_number(self) -> int:
        """Frame number of the set's first frame."""
        return self._frames[0].get_frame_number()

    def get_timestamp(self) -> float:
        """Timestamp of the set's first frame [ms]."""
        return self._frames[0].get_timestamp()


class align(_Surface):  # noqa: N801
    """Depth aligned to another stream (``rs.align``), in software; see :mod:`._align`.

    Only alignment to colour is supported. The depth-to-colour extrinsics are the
    recorded ones (``tf`` topics); identity when the file relates the streams by none.
    The pixels equal those of pyrealsense2 2.57's ``rs.align`` on x86 (its SSE path);
    2.59's scalar path rounds footprints differently (at most a pixel apart).
    """

    _pyrealsense2_class = "align"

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


_VERTEX = np.dtype([("f0", "<f4"), ("f1", "<f4"), ("f2", "<f4")])
_TEXCOORD = np.dtype([("f0", "<f4"), ("f1", "<f4")])


class points(frame):  # noqa: N801
    """A point cloud (``rs.points``): one vertex [m] and texture coordinate per depth pixel."""

    _pyrealsense2_class = "points"

    def __init__(self, depth: depth_frame, vertices: np.ndarray, texture: np.ndarray):
        super().__init__(depth.raw, depth.profile, depth._units)
        vertices.flags.writeable = False
        texture.flags.writeable = False
        self._vertices = vertices
        self._texture = texture

    def is_points(self) -> bool:
        """True."""
        return True

    def as_points(self) -> points:
        """Itself."""
        return self

    def size(self) -> int:
        """Number of points (the depth image's pixels)."""
        return len(self._vertices)

    def get_vertices(self, dims: int = 1) -> np.ndarray:
        """Vertices [m]: (n,) of three float32 fields (``dims=1``, pyrealsense2's buffer) or (n, 3)."""
        return self._vertices.view(_VERTEX).reshape(-1) if dims == 1 else self._vertices

    def get_texture_coordinates(self, dims: int = 1) -> np.ndarray:
        """Texture coordinates (u, v) in [0, 1] of the mapped stream: (n,) of two fields or (n, 2)."""
        return self._texture.view(_TEXCOORD).reshape(-1) if dims == 1 else self._texture


class pointcloud(_Surface):  # noqa: N801
    """Depth to points (``rs.pointcloud``), as librealsense's x86 wheels compute it.

    ``map_to(frame)`` chooses the stream that texture coordinates refer to; they are
    (0, 0) until then, and when the recording relates that stream to depth by no
    extrinsics. With non-identity extrinsics, librealsense's occlusion filter (its
    default, a monotonic scan along rows) zeroes the points that the mapped camera
    cannot see. Its vertical scan (for a colour camera above or below depth) is not
    offered.
    """

    _pyrealsense2_class = "pointcloud"

    def __init__(self, *args: object) -> None:
        self._mapped: video_stream_profile | None = None

    def map_to(self, mapped: frame) -> None:
        """Texture coordinates refer to ``mapped``'s stream from now on."""
        self._mapped = mapped.get_profile()

    def calculate(self, depth: frame) -> points:
        """The point cloud of a depth frame."""
        if not isinstance(depth, frame) or not depth.is_depth_frame():
            raise RuntimeError("pointcloud.calculate needs a depth frame")
        d = depth.as_depth_frame()
        k = d.profile.spec.intrinsics
        raw = d.get_data()
        verts = _rsutil.vertices(raw, d.get_units(), k.model, k.coeffs, k.fx, k.fy, k.ppx, k.ppy)
        tex = np.zeros((len(verts), 2), dtype=np.float32)
        found = None if self._mapped is None else stream_to_stream(d.profile.spec, self._mapped.spec)
        if self._mapped is not None and found is not None:
            ex = extrinsics.from_matrix(*found)
            m = self._mapped.spec.intrinsics
            pix = _rsutil.texture_pixels(
                verts, m.model, m.coeffs, m.fx, m.fy, m.ppx, m.ppy, ex.rotation, ex.translation
            )
            tex = (pix / np.array([m.width, m.height], dtype=np.float32)).astype(np.float32)
            identity = ex.rotation == extrinsics().rotation and ex.translation == [0.0, 0.0, 0.0]
            if not identity:
                if _rsutil.texture_is_vertical(ex.translation):
                    raise _not_offered("pointcloud occlusion filter's vertical scan (colour above depth)")
                _rsutil.occlusion_invalidate(verts, pix, k.width, k.height)
        return points(d, verts, tex)

    def process(self, f: frame | composite_frame) -> points:
        """``calculate`` on a depth frame, or on a frameset's depth after mapping to its colour."""
        if isinstance(f, composite_frame):
            color, depth = f.get_color_frame(), f.get_depth_frame()
            if depth is None:
                raise RuntimeError("pointcloud.process: the frameset has no depth frame")
            if color is not None and self._mapped is None:
                self.map_to(color)
            return self.calculate(depth)
        return self.calculate(f)


class colorizer(_Surface):  # noqa: N801
    """Depth as a colour image (``rs.colorizer``) at librealsense's default settings.

    Histogram equalisation and the Jet map (colour scheme 0, visual preset "Dynamic");
    pixels without depth are black. Other settings are not offered.
    """

    _pyrealsense2_class = "colorizer"

    _DEFAULTS = {  # noqa: RUF012 - read-only table
        option.color_scheme: 0.0,
        option.histogram_equalization_enabled: 1.0,
        option.min_distance: 0.0,
        option.max_distance: 6.0,
        option.visual_preset: 0.0,
    }

    def __init__(self, color_scheme: float = 0.0) -> None:
        if color_scheme != 0:
            raise _not_offered(f"colorizer colour scheme {color_scheme} (rsbag's has the default, Jet)")

    def colorize(self, depth: frame) -> video_frame:
        """An RGB8 video frame of the depth frame's colours."""
        from dataclasses import replace

        if not isinstance(depth, frame) or not depth.is_depth_frame():
            raise RuntimeError("colorizer needs a depth frame (Z16)")
        rgb = _rsutil.colorize_equalized(depth.get_data())
        rgb.flags.writeable = False
        spec = replace(depth.profile.spec, format="rgb8")
        raw = replace(depth.raw, stream=spec, data=rgb)
        return video_frame(raw, video_stream_profile(spec, depth.profile.unique_id()), None)

    def process(self, f: frame) -> video_frame:
        """``colorize``."""
        return self.colorize(f)

    def supports(self, opt: option) -> bool:
        """Whether the colorizer reports ``opt``."""
        return opt in self._DEFAULTS

    def get_option(self, opt: option) -> float:
        """The value of one of the colorizer's options (librealsense's defaults)."""
        if opt not in self._DEFAULTS:
            raise RuntimeError(f"object doesn't support option #{opt}")
        return self._DEFAULTS[opt]

    def set_option(self, opt: option, value: float) -> None:
        """Only the default values are accepted: rsbag's colorizer has no other settings."""
        if self._DEFAULTS.get(opt) != float(value):
            raise _not_offered(f"colorizer.set_option({opt}, {value}) (rsbag's colorizer keeps the defaults)")


class sensor(_Surface):  # noqa: N801
    """A recorded sensor (``rs.sensor``): its camera info and streams."""

    _pyrealsense2_class = "sensor"

    def __init__(self, index: int, info: dict[str, str], profiles: list[video_stream_profile]):
        self._index = index
        self._info = info
        self._profiles = profiles

    def supports(self, info: camera_info | option) -> bool:
        """Whether the recording gives this camera info."""
        return isinstance(info, camera_info) and info.value in self._info

    def get_info(self, info: camera_info) -> str:
        """A recorded camera info value; RuntimeError (pyrealsense2's) when it was not recorded."""
        if not self.supports(info):
            raise RuntimeError(f"info {info.value} not supported by the sensor!")
        return self._info[info.value]

    @property
    def name(self) -> str:
        """The sensor's name ("Stereo Module", "RGB Camera"), or "" when not recorded."""
        return self._info.get(camera_info.name.value, "")

    def get_stream_profiles(self) -> list[video_stream_profile]:
        """The sensor's recorded streams."""
        return list(self._profiles)

    @property
    def profiles(self) -> list[video_stream_profile]:
        """As :meth:`get_stream_profiles`."""
        return self.get_stream_profiles()

    def is_depth_sensor(self) -> bool:
        """Whether the sensor records depth."""
        return any(p.stream_type() is stream.depth for p in self._profiles)

    def as_depth_sensor(self) -> depth_sensor:
        """The sensor as a depth sensor."""
        if not self.is_depth_sensor():
            raise RuntimeError("sensor is not a depth sensor")
        return self  # type: ignore[return-value]  # a depth_sensor is built for depth sensors


class depth_sensor(sensor):  # noqa: N801
    """The recorded depth sensor (``rs.depth_sensor``)."""

    _pyrealsense2_class = "depth_sensor"

    def __init__(
        self,
        depth_units_m: float | None,
        index: int = 0,
        info: dict[str, str] | None = None,
        profiles: list[video_stream_profile] | None = None,
    ):
        super().__init__(index, info or {}, profiles or [])
        self._units = depth_units_m

    def get_depth_scale(self) -> float:
        """Size of one depth unit [m]."""
        return 0.001 if self._units is None else self._units


class playback(_Surface):  # noqa: N801
    """The device of a recording (``rs.playback``; also what ``rs.device`` methods reach)."""

    _pyrealsense2_class = "playback"

    def __init__(self, pipe: pipeline):
        self._pipe = pipe

    def as_playback(self) -> playback:
        """Itself (pyrealsense2's devices are cast to playback)."""
        return self

    def is_playback(self) -> bool:
        """True."""
        return True

    def supports(self, info: camera_info) -> bool:
        """Whether the recording gives this camera info for the device."""
        return isinstance(info, camera_info) and info.value in self._pipe._recording_or_raise().device_info

    def get_info(self, info: camera_info) -> str:
        """A recorded camera info value; RuntimeError (pyrealsense2's) when it was not recorded."""
        if not self.supports(info):
            raise RuntimeError(f"info {info.value} not supported by the device!")
        return self._pipe._recording_or_raise().device_info[info.value]

    def query_sensors(self) -> list[sensor]:
        """The recorded sensors, in sensor order."""
        rec = self._pipe._recording_or_raise()
        by_sensor: dict[int, list[video_stream_profile]] = {}
        for uid, spec in enumerate(rec.streams, start=1):
            by_sensor.setdefault(spec.sensor, []).append(video_stream_profile(spec, uid))
        for index in rec.sensor_info:
            by_sensor.setdefault(index, [])
        out: list[sensor] = []
        for index in sorted(by_sensor):
            info = rec.sensor_info.get(index, {})
            profiles = by_sensor[index]
            if any(p.stream_type() is stream.depth for p in profiles):
                out.append(depth_sensor(rec.depth_units_m, index, info, profiles))
            else:
                out.append(sensor(index, info, profiles))
        return out

    @property
    def sensors(self) -> list[sensor]:
        """As :meth:`query_sensors`."""
        return self.query_sensors()

    def first_depth_sensor(self) -> depth_sensor:
        """The depth sensor, for its depth scale."""
        for s in self.query_sensors():
            if isinstance(s, depth_sensor):
                return s
        return depth_sensor(self._pipe._recording_or_raise().depth_units_m)

    def first_color_sensor(self) -> sensor:
        """The sensor that records colour."""
        for s in self.query_sensors():
            if any(p.stream_type() is stream.color for p in s.get_stream_profiles()):
                return s
        raise RuntimeError("the recording has no colour sensor")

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

    def get_position(self) -> int:
        """Where playback is [ns since the start]: the time of the last frameset delivered, or of a seek."""
        self._pipe._recording_or_raise()
        return self._pipe._position_ns

    def seek(self, time: datetime.timedelta) -> None:
        """Continue playback at ``time`` after the start: the next frames are the first at or after it.

        As librealsense does, a paused playback first delivers each stream's last frame
        at or before ``time`` (the picture at that time); past the end, nothing follows.
        """
        self._pipe._seek(time)

    def current_status(self) -> playback_status:
        """``playing``, ``paused``, or ``stopped`` (before start, after stop or at the end)."""
        return self._pipe._status()

    def pause(self) -> None:
        """Stop the real-time clock until :meth:`resume`."""
        self._pipe._pause()

    def resume(self) -> None:
        """Restart the real-time clock."""
        self._pipe._resume()


class pipeline_profile(_Surface):  # noqa: N801
    """What a started pipeline plays (``rs.pipeline_profile``)."""

    _pyrealsense2_class = "pipeline_profile"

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


@dataclass(frozen=True)
class _StreamRequest:
    """One ``config.enable_stream`` call: 0 and ``format.any`` match anything."""

    kind: stream
    index: int = -1
    width: int = 0
    height: int = 0
    fmt: format = format.any
    fps: int = 0

    def matches(self, spec: StreamSpec) -> bool:
        return (
            self.kind in (stream.any, _STREAM_OF_KIND[spec.kind])
            and self.index in (-1, spec.index)
            and self.width in (0, spec.intrinsics.width)
            and self.height in (0, spec.intrinsics.height)
            and self.fmt in (format.any, format(spec.format))
            and self.fps in (0, spec.fps)
        )

    def __str__(self) -> str:
        parts = [self.kind.name] + ([str(self.index)] if self.index >= 0 else [])
        if self.width or self.height:
            parts.append(f"{self.width}x{self.height}")
        parts += [self.fmt.name] + ([f"{self.fps} fps"] if self.fps else [])
        return " ".join(parts)


class config(_Surface):  # noqa: N801
    """What to play (``rs.config``)."""

    _pyrealsense2_class = "config"

    def __init__(self) -> None:
        self._file: Path | None = None
        self._repeat = True
        self._wanted: list[_StreamRequest] = []

    def enable_device_from_file(self, file_name: str | Path, repeat_playback: bool = True) -> None:
        """Play ``file_name``; loop forever when ``repeat_playback`` (pyrealsense2's default)."""
        self._file = Path(file_name)
        self._repeat = bool(repeat_playback)

    def enable_stream(self, stream_type: stream, *args: object, **kwargs: object) -> None:
        """Play a stream: pyrealsense2's forms ``(type[, index][, width, height][, format, fps])``.

        The recording must hold a stream that matches, or :meth:`pipeline.start` raises
        (as pyrealsense2's "Couldn't resolve requests").
        """
        names = {
            0: (),
            1: ("index",),
            2: ("fmt", "fps"),
            3: ("index", "fmt", "fps"),
            4: ("width", "height", "fmt", "fps"),
            5: ("index", "width", "height", "fmt", "fps"),
        }.get(len(args))
        if names is None:
            raise TypeError(f"enable_stream(): {len(args) + 1} arguments do not match pyrealsense2's forms")
        fields: dict[str, object] = dict(zip(names, args, strict=True))
        keys = {"stream_index": "index", "format": "fmt", "framerate": "fps"}
        keys.update(width="width", height="height")
        for key, value in kwargs.items():
            if key not in keys:
                raise TypeError(f"enable_stream() got an unexpected keyword argument {key!r}")
            fields[keys[key]] = value
        if not isinstance(stream_type, stream):
            raise TypeError(f"enable_stream(): {stream_type!r} is not an rsbag.stream")
        if not isinstance(fields.get("fmt", format.any), format):
            raise TypeError(f"enable_stream(): {fields['fmt']!r} is not an rsbag.format")
        request = _StreamRequest(
            stream_type,
            int(fields.get("index", -1)),  # type: ignore[call-overload]
            int(fields.get("width", 0)),  # type: ignore[call-overload]
            int(fields.get("height", 0)),  # type: ignore[call-overload]
            fields.get("fmt", format.any),  # type: ignore[arg-type]
            int(fields.get("fps", 0)),  # type: ignore[call-overload]
        )
        self._wanted.append(request)

    def enable_all_streams(self) -> None:
        """Play every recorded stream (the default)."""
        self._wanted.clear()

    def disable_all_streams(self) -> None:
        """Forget enabled streams (then every recorded one is played)."""
        self._wanted.clear()

    def resolve(self, p: pipeline_wrapper | pipeline) -> pipeline_profile:
        """The profile that starting would play, without starting (the file is opened)."""
        pipe = pipeline()
        pipe._open(self)
        return pipeline_profile(pipe, list(pipe._profiles.values()))

    def can_resolve(self, p: pipeline_wrapper | pipeline) -> bool:
        """Whether :meth:`resolve` would succeed."""
        try:
            self.resolve(p).get_device()._pipe._close()
        except RuntimeError:
            return False
        return True


class pipeline_wrapper(_Surface):  # noqa: N801
    """A pipeline as ``config.resolve`` takes it (``rs.pipeline_wrapper``)."""

    _pyrealsense2_class = "pipeline_wrapper"

    def __init__(self, pipe: pipeline):
        self.pipeline = pipe


class pipeline(_Surface):  # noqa: N801
    """Plays a recording as framesets (``rs.pipeline``)."""

    _pyrealsense2_class = "pipeline"

    def __init__(self, ctx: object | None = None) -> None:
        self._recording: Recording | None = None
        self._started = False
        self._ended = False
        self._real_time = True
        self._paused_at: float | None = None
        self._held: composite_frame | None = None
        self._position_ns = 0

    def _open(self, cfg: config | None) -> None:
        """Open the configured file and choose its streams (``config.resolve`` stops here)."""
        if cfg is None or cfg._file is None:
            raise RecordingError(
                "<no file>", "rsbag plays recordings only: call config.enable_device_from_file"
            )
        rec = open_recording(cfg._file)
        for request in cfg._wanted:
            if not any(request.matches(s) for s in rec.streams):
                rec.close()
                recorded = ", ".join(
                    f"{s.name} {s.intrinsics.width}x{s.intrinsics.height} {s.format} {s.fps} fps"
                    for s in rec.streams
                )
                raise RecordingError(
                    rec.path, f"Couldn't resolve requests: no recorded stream is {request} ({recorded})"
                )
        chosen = [s for s in rec.streams if not cfg._wanted or any(w.matches(s) for w in cfg._wanted)]
        self._recording = rec
        self._repeat = cfg._repeat
        self._profiles = {s.name: video_stream_profile(s, uid) for uid, s in enumerate(chosen, start=1)}

    def _close(self) -> None:
        if self._recording is not None:
            self._recording.close()
            self._recording = None

    def start(self, cfg: config | None = None) -> pipeline_profile:
        """Open the configured file and start playback; :class:`RecordingError` if it is unusable."""
        if self._started:
            raise RuntimeError("pipeline already started")
        self._open(cfg)
        self._started = True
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

    def _rewind(self, start_ns: int = 0) -> None:
        rec = self._recording_or_raise()
        self._frames = rec.frames(start_ns)
        self._pending: dict[str, video_frame] = {}
        self._ready: list[composite_frame] = []
        self._first_ns: int | None = None
        self._clock0 = time.monotonic()
        self._delivered = 0
        self._held = None
        self._ended = False
        self._position_ns = start_ns

    def _seek(self, at: datetime.timedelta) -> None:
        rec = self._recording_or_raise()
        t_ns = round(at.total_seconds() * 1e9)
        if t_ns < 0:
            raise RuntimeError(f"seek to {at}: before the start of the recording")
        last: dict[str, video_frame] = {}
        if self._paused_at is not None:
            # librealsense shows a paused playback's picture at T: each stream's last frame at or before T
            for raw in rec.frames():
                if raw.time_ns > t_ns:
                    break
                profile = self._profiles.get(raw.stream.name)
                if profile is not None:
                    last[raw.stream.name] = video_frame(raw, profile, rec.depth_units_m)
        self._rewind(min(t_ns, rec.duration_ns + 1))  # past the end: no more frames, as pyrealsense2
        self._position_ns = min(t_ns, rec.duration_ns)
        if last:
            self._pending = last
            self._flush_pending()

    def _status(self) -> playback_status:
        if self._recording is None or not self._started or self._ended:
            return playback_status.stopped
        return playback_status.paused if self._paused_at is not None else playback_status.playing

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
        """``(True, frameset)``, or ``(False, empty set)`` at the end or when none is due in time.

        A corrupt file still raises its :class:`RecordingError`: it is not an end.
        """
        try:
            return True, self.wait_for_frames(timeout_ms)
        except EndOfRecording:
            return False, composite_frame([])
        except RecordingError:
            raise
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
        set is not due within ``timeout_ms`` [ms]; a :class:`RecordingError` (a
        RuntimeError too) for a corrupt file.
        """
        rec = self._recording_or_raise()
        fs: composite_frame | None
        if self._held is not None:
            fs, self._held = self._held, None
        else:
            fs = self._next_set()
        if fs is None:
            self._ended = True
            raise EndOfRecording(rec.path, f"end of recording: frame didn't arrive within {timeout_ms}")
        due = self._due_s(fs)
        if due > timeout_ms / 1e3:
            if timeout_ms > 0:
                time.sleep(timeout_ms / 1e3)
            self._held = fs
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        if due > 0:
            time.sleep(due)
        self._position_ns = max(f._raw.time_ns for f in fs)
        return fs

    def stop(self) -> None:
        """Stop playback and close the file."""
        if self._recording is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._close()
        self._started = False
        self._held = None


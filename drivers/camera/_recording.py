"""What a RealSense recording holds, independent of its container (ROS1 .bag, rosbag2 .db3).

The two container readers (:mod:`._ros1`, :mod:`._rosbag2`) turn a file into a
:class:`Recording`: the video streams it has (:class:`StreamSpec`), the depth units, and
a generator of decoded frames (:class:`RawFrame`) in recording order. The
pyrealsense2-like surface (:mod:`.rsbag`) and the camera source are built on that.

Every problem with a file is a :class:`RecordingError` naming the file: a
:class:`CameraError` (the project's hierarchy) and a ``RuntimeError``, which is what
pyrealsense2 raises for a file it cannot play, so code written for pyrealsense2
catches it where it caught pyrealsense2's. The end of a file is
:class:`EndOfRecording`, a RecordingError too (pyrealsense2 raises ``RuntimeError``
"Frame didn't arrive"); code that must tell a corrupt file from its end catches
EndOfRecording first.
"""

from __future__ import annotations

import abc
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from vscbf_service.errors import CameraError


class RecordingError(CameraError, RuntimeError):
    """A recording is missing, empty, truncated, corrupt, or in a layout that is not supported.

    A ``RuntimeError`` as well, as pyrealsense2's errors for such files are.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class EndOfRecording(RecordingError):  # noqa: N818 - an end, not an error
    """Playback reached the end of the file (pyrealsense2 raises ``RuntimeError`` here too)."""


class StreamKind(Enum):
    """The video streams that playback delivers."""

    DEPTH = "Depth"
    COLOR = "Color"


class Distortion(Enum):
    """Distortion models with librealsense's names (``rs.distortion``) and file spellings."""

    none = "None"
    modified_brown_conrady = "Modified Brown Conrady"
    inverse_brown_conrady = "Inverse Brown Conrady"
    ftheta = "Ftheta"
    brown_conrady = "Brown Conrady"
    kannala_brandt4 = "Kannala Brandt4"

    @classmethod
    def from_file(cls, text: str) -> Distortion:
        """The model a recording names (``"Brown Conrady"``; case and spacing are ignored)."""
        key = re.sub(r"[\s_]+", "", text).lower()
        for member in cls:
            if re.sub(r"[\s_]+", "", member.value).lower() == key:
                return member
        raise ValueError(f"unknown distortion model {text!r} (known: {', '.join(m.value for m in cls)})")


@dataclass(frozen=True)
class StreamIntrinsics:
    """Intrinsics as recorded: size [px], focal lengths and principal point [px], model, 5 coeffs."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: Distortion
    coeffs: tuple[float, ...]


#: pixel formats: librealsense name -> (numpy dtype, channels)
PIXEL_FORMATS: dict[str, tuple[type[np.generic], int]] = {
    "z16": (np.uint16, 1),
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4),
    "y8": (np.uint8, 1),
}

#: ROS image encodings -> librealsense pixel formats
ROS_ENCODINGS = {
    "mono16": "z16",
    "16uc1": "z16",
    "rgb8": "rgb8",
    "bgr8": "bgr8",
    "rgba8": "rgba8",
    "bgra8": "bgra8",
    "mono8": "y8",
    "8uc1": "y8",
}


@dataclass(frozen=True)
class Extrinsics:
    """A rigid transform from the stream group's reference to a stream: p_stream = R p_ref + t.

    ``group`` is the extrinsics group (the ``tf/<n>`` topic suffix); ``rotation`` is
    row-major (3, 3), ``translation_m`` (3,) [m]. Only streams of one group are related.
    """

    group: int
    rotation: tuple[float, ...]
    translation_m: tuple[float, float, float]

    @property
    def R(self) -> np.ndarray:
        """Rotation matrix (3, 3)."""
        return np.array(self.rotation, dtype=float).reshape(3, 3)

    @property
    def t(self) -> np.ndarray:
        """Translation (3,) [m]."""
        return np.array(self.translation_m, dtype=float)


def quaternion_matrix(x: float, y: float, z: float, w: float) -> tuple[float, ...]:
    """Row-major rotation matrix of a (normalised) quaternion."""
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )  # fmt: skip


@dataclass(frozen=True)
class StreamSpec:
    """One recorded video stream: ``sensor`` index, stream ``index``, nominal ``fps`` [Hz]."""

    kind: StreamKind
    index: int
    sensor: int
    fps: int
    format: str
    intrinsics: StreamIntrinsics
    #: transform from the stream's extrinsics group reference; None when not recorded
    extrinsics: Extrinsics | None = None

    @property
    def name(self) -> str:
        """The stream's name in topics, e.g. ``Depth_0``."""
        return f"{self.kind.value}_{self.index}"


@dataclass(frozen=True)
class RawFrame:
    """One decoded frame: ``data`` (h, w) uint16 raw depth units or (h, w, c) uint8 pixels.

    ``timestamp_ms`` is the device timestamp [ms], ``time_ns`` the time since the start
    of the recording [ns] (what real-time playback waits for).
    """

    stream: StreamSpec
    data: np.ndarray
    frame_number: int
    timestamp_ms: float
    time_ns: int
    timestamp_domain: str = "Hardware Clock"


class Recording(abc.ABC):
    """An open recording: streams, depth units, and frames in recording order."""

    path: Path
    streams: tuple[StreamSpec, ...]
    #: size of one raw depth unit [m]; None when the file names none
    depth_units_m: float | None
    #: time of the last message since the start [ns]
    duration_ns: int
    #: the device's camera info as recorded (``{"Name": "Intel RealSense D435I", ...}``)
    device_info: dict[str, str] = {}  # noqa: RUF012 - replaced per instance by the readers
    #: each sensor's camera info by sensor index (``{0: {"Name": "Stereo Module"}, ...}``)
    sensor_info: dict[int, dict[str, str]] = {}  # noqa: RUF012 - as above

    @abc.abstractmethod
    def frames(self, start_ns: int = 0) -> Iterator[RawFrame]:
        """Decoded video frames of every stream in recording order, from ``start_ns`` after the start [ns]."""

    def joint_states(self, topic: str) -> list[tuple[int, tuple[float, ...]]]:
        """``(time_ns since the start, joint positions [rad])`` recorded on ``topic`` (none by default)."""
        return []

    @abc.abstractmethod
    def close(self) -> None:
        """Release the file."""

    def error(self, problem: str) -> RecordingError:
        """A :class:`RecordingError` for this file."""
        return RecordingError(self.path, problem)


def stream_to_stream(source: StreamSpec, target: StreamSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """Rotation (3, 3) and translation (3,) [m] taking ``source``-camera points into ``target``'s.

    None when the recording relates the two streams by no common extrinsics group.
    """
    a, b = source.extrinsics, target.extrinsics
    if a is None or b is None or a.group != b.group:
        return None
    R = b.R @ a.R.T
    return R, b.t - R @ a.t


def check_image(path: Path, spec: StreamSpec, data: np.ndarray, where: str) -> np.ndarray:
    """Refuse decoded pixels whose size or type disagree with the stream's description."""
    dtype, channels = PIXEL_FORMATS[spec.format]
    shape = (spec.intrinsics.height, spec.intrinsics.width) + ((channels,) if channels > 1 else ())
    if data.shape != shape or data.dtype != dtype:
        raise RecordingError(
            path,
            f"{where}: {spec.name} frame is {data.dtype} {data.shape}, the stream says "
            f"{np.dtype(dtype)} {shape} ({spec.format})",
        )
    data.flags.writeable = False
    return data


def unpack_rows(
    path: Path, spec: StreamSpec, buffer: bytes | np.ndarray, step: int, big_endian: bool, where: str
) -> np.ndarray:
    """Pixels (h, w[, c]) from a raw image buffer with ``step`` bytes per row."""
    dtype, channels = PIXEL_FORMATS[spec.format]
    w, h = spec.intrinsics.width, spec.intrinsics.height
    item = np.dtype(dtype).itemsize
    row = w * channels * item
    raw = np.frombuffer(buffer, dtype=np.uint8)
    if step < row or raw.size < step * (h - 1) + row:
        raise RecordingError(
            path, f"{where}: {spec.name} frame has {raw.size} bytes, {w}x{h} {spec.format} needs {step * h}"
        )
    if raw.size < step * h:
        raw = np.concatenate([raw, np.zeros(step * h - raw.size, np.uint8)])
    rows = raw[: step * h].reshape(h, step)[:, :row]
    wire = np.dtype(dtype).newbyteorder(">" if big_endian else "<")
    pixels = np.ascontiguousarray(rows).view(wire)
    pixels = pixels.astype(dtype, copy=False).reshape((h, w, channels) if channels > 1 else (h, w))
    if not pixels.flags.aligned:  # a view of the message at an odd offset: copy, as numpy prefers
        pixels = pixels.copy()
    # otherwise a read-only view of the decoded message (the buffer stays alive with it)
    return check_image(path, spec, pixels, where)


def parse_key_values(text: str) -> dict[str, str]:
    """``"a=1;b=2;"`` -> ``{"a": "1", "b": "2"}`` (the rosbag2 layout's string messages)."""
    out: dict[str, str] = {}
    for part in text.split(";"):
        if "=" in part:
            key, value = part.split("=", 1)
            out[key.strip()] = value.strip()
    return out


def f32(value: float) -> float:
    """``value`` rounded to float32, as librealsense stores intrinsics and options."""
    return float(np.float32(value))


#: stream topics: /device_<d>/sensor_<s>/<Kind>_<i>/...
STREAM_TOPIC = re.compile(r"^/device_(\d+)/sensor_(\d+)/(Depth|Color)_(\d+)/(.+)$")
#: info topics: /device_<d>/info and /device_<d>/sensor_<s>/info
INFO_TOPIC = re.compile(r"^/device_(\d+)(?:/sensor_(\d+))?/info$")
#: option topics: /device_<d>/sensor_<s>/option/<Name>/value
OPTION_TOPIC = re.compile(r"^/device_(\d+)/sensor_(\d+)/option/([^/]+)/value$")

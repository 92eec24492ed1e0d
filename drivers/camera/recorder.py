"""Writes frames (and the robot's joint states) as a RealSense-layout ROS1 .bag.

The file has the layout that librealsense 2.57 writes and plays back (see
:mod:`._ros1`): ``/file_version`` 4; a depth sensor ``sensor_0`` with the stream
``Depth_0`` (mono16, raw units of ``Depth_Units`` [m]) and a colour sensor ``sensor_1``
with ``Color_0`` (rgb8); per stream ``info``, ``info/camera_info`` and ``tf/0``
(identity: the depth is already aligned to colour, so both streams share the colour
camera's frame and intrinsics); per frame ``image/data`` (``header.seq`` the frame
number, ``header.stamp`` the device timestamp in ms written as seconds, as
librealsense does) and ``image/metadata``. Joint positions go on
:data:`JOINT_STATES_TOPIC` (sensor_msgs/JointState [rad]), which librealsense ignores.

The bag is written to a temporary name and renamed on :meth:`BagRecorder.close`, so a
crash never leaves a half-written file under the requested name.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from vscbf_service.errors import CameraError
from vscbf_service.frame import DistortionModel, Frame, Intrinsics

#: topic of the robot's joint states in a recording (sensor_msgs/JointState)
JOINT_STATES_TOPIC = "/vscbf/joint_states"
#: UR joint names, base to wrist
UR_JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
#: depth unit used for sources that deliver metres (the simulator) [m]
DEFAULT_DEPTH_UNITS_M = 0.0001
FILE_VERSION = 4

_STREAM_INFO_MSG = "uint32 fps\nstring encoding\nbool is_recommended\n"
_RS_DISTORTION_NAMES = {
    DistortionModel.NONE: "None",
    DistortionModel.BROWN_CONRADY: "Brown Conrady",
    DistortionModel.INVERSE_BROWN_CONRADY: "Inverse Brown Conrady",
    DistortionModel.MODIFIED_BROWN_CONRADY: "Modified Brown Conrady",
    DistortionModel.KANNALA_BRANDT4: "Kannala Brandt4",
}
_DEPTH = "/device_0/sensor_0/Depth_0"
_COLOR = "/device_0/sensor_1/Color_0"
#: bag time of the static messages and offset of the first frame [ns]
_STATIC_NS = 1
_FIRST_FRAME_NS = 1000


def raw_depth(depth_m: np.ndarray, depth_units_m: float) -> np.ndarray:
    """Z16 raw units (uint16, 0 for NaN and for depths beyond the range) from metres."""
    with np.errstate(invalid="ignore"):
        units = np.rint(depth_m.astype(np.float64) / depth_units_m)
        units[~np.isfinite(units) | (units > 65535) | (units < 1)] = 0
    return units.astype(np.uint16)


class BagRecorder:
    """Records :class:`Frame` objects into a RealSense-layout ROS1 .bag at ``path``.

    ``depth_units_m`` [m] is the size of one raw depth unit in the file; None takes the
    first frame's ``depth_scale_m`` when it is a sensor unit (< 1 cm), else
    :data:`DEFAULT_DEPTH_UNITS_M`. ``fps`` [Hz] is the nominal rate written in the
    stream info. ``overwrite`` replaces an existing file.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        depth_units_m: float | None = None,
        fps: int = 30,
        joint_names: Sequence[str] = UR_JOINT_NAMES,
        device_name: str = "vscbf recorder",
        overwrite: bool = False,
    ):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise CameraError(f"{self.path}: exists already (pass overwrite to replace it)")
        if depth_units_m is not None and not (math.isfinite(depth_units_m) and 0 < depth_units_m < 1):
            raise CameraError(f"recorder: depth_units_m must be in (0, 1) m, got {depth_units_m}")
        self.depth_units_m = depth_units_m
        self.fps = int(fps)
        self.joint_names = tuple(joint_names)
        self.device_name = device_name
        self.frames_written = 0
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.part")
        self._writer: Any = None
        self._conns: dict[str, Any] = {}
        self._first_device_s: float | None = None
        self._intrinsics: tuple[Intrinsics, Intrinsics] | None = None

        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self._ts = get_typestore(Stores.ROS1_NOETIC)
        self._ts.register(get_types_from_msg(_STREAM_INFO_MSG, "realsense_msgs/msg/StreamInfo"))
        self._tmp.unlink(missing_ok=True)
        try:
            self._writer = Writer(self._tmp)
            self._writer.open()
        except Exception as error:  # rosbags' WriterError, OS errors
            raise CameraError(f"{self.path}: cannot write a bag ({type(error).__name__}: {error})") from error

    # ------------------------------------------------------------------ low level

    def _write(self, topic: str, msgtype: str, msg: Any, t_ns: int) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self._ts)
            self._conns[topic] = conn
        self._writer.write(conn, t_ns, self._ts.serialize_ros1(msg, msgtype))

    def _msg(self, msgtype: str, **fields: Any) -> Any:
        return self._ts.types[msgtype](**fields)

    def _header(self, seq: int, stamp_s: float, frame_id: str = "0") -> Any:
        sec = math.floor(stamp_s)
        nsec = min(999_999_999, round((stamp_s - sec) * 1e9))
        stamp = self._msg("builtin_interfaces/msg/Time", sec=int(sec), nanosec=int(nsec))
        return self._msg("std_msgs/msg/Header", seq=int(seq), stamp=stamp, frame_id=frame_id)

    def _camera_info(self, k: Intrinsics) -> Any:
        roi = self._msg(
            "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self._msg(
            "sensor_msgs/msg/CameraInfo",
            header=self._header(0, 0.0, ""),
            height=k.height,
            width=k.width,
            distortion_model=_RS_DISTORTION_NAMES[k.model],
            D=np.array(k.coeffs, dtype=np.float64),
            K=np.array([k.fx, 0, k.ppx, 0, k.fy, k.ppy, 0, 0, 1], dtype=np.float64),
            R=np.zeros(9),
            P=np.zeros(12),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def _key_value(self, key: str, value: str) -> Any:
        return self._msg("diagnostic_msgs/msg/KeyValue", key=key, value=value)

    def _write_static(self, frame: Frame) -> None:
        t = _STATIC_NS
        units = self.depth_units_m
        if units is None:
            units = frame.depth_scale_m if frame.depth_scale_m < 0.01 else DEFAULT_DEPTH_UNITS_M
        self.depth_units_m = float(np.float32(units))
        self._write(
            "/file_version", "std_msgs/msg/UInt32", self._msg("std_msgs/msg/UInt32", data=FILE_VERSION), t
        )
        kv = "diagnostic_msgs/msg/KeyValue"
        for key, value in (("Name", self.device_name), ("Serial Number", "0"), ("Firmware Version", "0")):
            self._write("/device_0/info", kv, self._key_value(key, value), t)
        self._write("/device_0/sensor_0/info", kv, self._key_value("Name", "Stereo Module"), t)
        self._write("/device_0/sensor_1/info", kv, self._key_value("Name", "RGB Camera"), t)
        self._write(
            "/device_0/sensor_0/option/Depth_Units/value",
            "std_msgs/msg/Float32",
            self._msg("std_msgs/msg/Float32", data=self.depth_units_m),
            t,
        )
        self._write(
            "/device_0/sensor_0/option/Depth_Units/description",
            "std_msgs/msg/String",
            self._msg("std_msgs/msg/String", data="Number of meters represented by a single depth unit"),
            t,
        )
        identity = self._msg(
            "geometry_msgs/msg/Transform",
            translation=self._msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
            rotation=self._msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
        )
        for prefix, encoding, k in (
            (_DEPTH, "mono16", frame.depth_intrinsics),
            (_COLOR, "rgb8", frame.color_intrinsics),
        ):
            info = self._msg(
                "realsense_msgs/msg/StreamInfo", fps=self.fps, encoding=encoding, is_recommended=True
            )
            self._write(f"{prefix}/info", "realsense_msgs/msg/StreamInfo", info, t)
            self._write(f"{prefix}/info/camera_info", "sensor_msgs/msg/CameraInfo", self._camera_info(k), t)
            self._write(f"{prefix}/tf/0", "geometry_msgs/msg/Transform", identity, t)
        self._intrinsics = (frame.color_intrinsics, frame.depth_intrinsics)

    # ------------------------------------------------------------------ public

    def write(self, frame: Frame, joint_positions_rad: Sequence[float] | None = None) -> None:
        """Append one frame (and the joint positions [rad] at its time, if given)."""
        if self._writer is None:
            raise CameraError(f"{self.path}: recorder is closed")
        try:
            if self._intrinsics is None:
                self._write_static(frame)
                self._first_device_s = frame.device_timestamp_s
            elif self._intrinsics != (frame.color_intrinsics, frame.depth_intrinsics):
                raise CameraError(
                    f"{self.path}: frame {frame.frame_number} changes the intrinsics mid-recording"
                )
            assert self._first_device_s is not None and self.depth_units_m is not None
            t_ns = _FIRST_FRAME_NS + max(0, round((frame.device_timestamp_s - self._first_device_s) * 1e9))
            seq = frame.frame_number
            depth = raw_depth(frame.depth_m, self.depth_units_m)
            h, w = depth.shape
            images = (
                (_DEPTH, "mono16", 2 * w, depth.astype("<u2").tobytes()),
                (_COLOR, "rgb8", 3 * w, np.ascontiguousarray(frame.color).tobytes()),
            )
            for prefix, encoding, step, data in images:
                image = self._msg(
                    "sensor_msgs/msg/Image",
                    header=self._header(seq, frame.device_timestamp_s),
                    height=h,
                    width=w,
                    encoding=encoding,
                    is_bigendian=0,
                    step=step,
                    data=np.frombuffer(data, dtype=np.uint8),
                )
                self._write(f"{prefix}/image/data", "sensor_msgs/msg/Image", image, t_ns)
                for key, value in (
                    ("system_time", f"{frame.host_timestamp_s * 1e3:.6f}"),
                    ("timestamp_domain", "Hardware Clock"),
                ):
                    self._write(
                        f"{prefix}/image/metadata",
                        "diagnostic_msgs/msg/KeyValue",
                        self._key_value(key, value),
                        t_ns,
                    )
            if joint_positions_rad is not None:
                q = np.asarray(joint_positions_rad, dtype=np.float64).reshape(-1)
                names = list(self.joint_names[: q.size]) + [
                    f"joint_{i}" for i in range(len(self.joint_names), q.size)
                ]
                js = self._msg(
                    "sensor_msgs/msg/JointState",
                    header=self._header(seq, frame.device_timestamp_s, "base"),
                    name=names,
                    position=q,
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                )
                self._write(JOINT_STATES_TOPIC, "sensor_msgs/msg/JointState", js, t_ns)
        except CameraError:
            raise
        except Exception as error:  # rosbags' serialisation or write errors
            raise CameraError(f"{self.path}: cannot write frame {frame.frame_number} ({error})") from error
        self.frames_written += 1

    def close(self) -> None:
        """Finish the bag (index, chunk info) and move it to its name; an empty recording is removed."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
        except Exception as error:
            self._tmp.unlink(missing_ok=True)
            raise CameraError(f"{self.path}: cannot finish the bag ({error})") from error
        if self.frames_written == 0:
            self._tmp.unlink(missing_ok=True)
            raise CameraError(f"{self.path}: no frames were recorded; nothing written")
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the recording (nothing is written under ``path``)."""
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

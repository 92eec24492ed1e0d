"""Reader of RealSense ROS1 .bag recordings (RealSense Viewer, librealsense up to 2.57).

Layout (librealsense ``src/media/ros/ros_file_format.h``): ``/file_version``;
per stream ``/device_0/sensor_<s>/<Kind>_<i>/info`` (realsense_msgs/StreamInfo: fps,
encoding), ``.../info/camera_info`` (sensor_msgs/CameraInfo: K, D, distortion model
name), ``.../image/data`` (sensor_msgs/Image: ``header.seq`` the frame number,
``header.stamp`` the device timestamp in ms written as seconds), ``.../image/metadata``;
``/device_0/sensor_<s>/option/Depth_Units/value`` (std_msgs/Float32) [m]. Chunks may
be LZ4- or BZ2-compressed (rosbags decompresses both).

librealsense writes a few padding bytes after an Image's data that rosbags' strict
deserializer refuses, so Image messages are parsed here field by field.
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import os
import re
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lz4.block
import lz4.frame

from drivers.camera._recording import (
    INFO_TOPIC,
    OPTION_TOPIC,
    ROS_ENCODINGS,
    STREAM_TOPIC,
    Distortion,
    Extrinsics,
    RawFrame,
    Recording,
    RecordingError,
    StreamIntrinsics,
    StreamKind,
    StreamSpec,
    f32,
    quaternion_matrix,
    unpack_rows,
)

_TF_TOPIC = re.compile(r"/tf/(\d+)$")
#: the oldest layout read here (version 2 used /camera/rs_* topics)
MIN_FILE_VERSION = 3

_U32 = struct.Struct("<I")


_LZ4_MAGIC = b"\x04\x22\x4d\x18"
#: LZ4 frame block sizes by the BD byte's size id [bytes]
_LZ4_BLOCK_SIZES = {4: 1 << 16, 5: 1 << 18, 6: 1 << 20, 7: 1 << 22}
_OP_MSG_DATA, _OP_CONNECTION = 2, 7


def lz4_frame_decompress(data: bytes) -> bytes:
    """An LZ4 frame (a bag's LZ4 chunk) decompressed block by block.

    librealsense writes independent blocks with no block checksums; decompressing
    each with its known maximum size is about twice as fast as ``lz4.frame`` (which
    grows its output and checks the content checksum). Other frames (linked blocks,
    a dictionary) go to ``lz4.frame``.
    """
    if len(data) < 7 or data[:4] != _LZ4_MAGIC:
        raise ValueError("not an LZ4 frame")
    flags, bd = data[4], data[5]
    independent, block_checksum = bool(flags & 0x20), bool(flags & 0x10)
    block_size = _LZ4_BLOCK_SIZES.get((bd >> 4) & 0x7)
    if not independent or flags & 0x01 or block_size is None:
        return bytes(lz4.frame.decompress(data))
    pos = 7 + (8 if flags & 0x08 else 0)
    parts: list[bytes] = []
    view = memoryview(data)
    while True:
        if pos + 4 > len(data):
            raise ValueError("LZ4 frame ends early")
        (size,) = _U32.unpack_from(data, pos)
        pos += 4
        if size == 0:
            break
        stored, size = bool(size & 0x80000000), size & 0x7FFFFFFF
        if pos + size > len(data):
            raise ValueError("LZ4 block ends early")
        block = view[pos : pos + size]
        parts.append(bytes(block) if stored else lz4.block.decompress(block, uncompressed_size=block_size))
        pos += size + (4 if block_checksum else 0)
    return parts[0] if len(parts) == 1 else b"".join(parts)


def message_at(chunk: bytes, offset: int) -> tuple[int, memoryview]:
    """``(connection id, message bytes)`` of the message data record at ``offset`` in a chunk.

    Connection records before it (a bag may repeat them in chunks) are skipped.
    """
    view = memoryview(chunk)
    pos = offset
    while True:
        (hlen,) = _U32.unpack_from(chunk, pos)
        header_end = pos + 4 + hlen
        op, conn = -1, -1
        i = pos + 4
        while i < header_end:
            (flen,) = _U32.unpack_from(chunk, i)
            field = chunk[i + 4 : i + 4 + flen]
            if field.startswith(b"op="):
                op = field[3]
            elif field.startswith(b"conn="):
                (conn,) = _U32.unpack_from(field, 5)
            i += 4 + flen
        (dlen,) = _U32.unpack_from(chunk, header_end)
        start = header_end + 4
        if start + dlen > len(chunk):
            raise ValueError(f"record at {offset} runs past its chunk")
        if op == _OP_CONNECTION:
            pos = start + dlen
            continue
        if op != _OP_MSG_DATA or conn < 0:
            raise ValueError(f"expected a message data record at chunk offset {offset}, found op {op}")
        return conn, view[start : start + dlen]


@functools.lru_cache(maxsize=8)
def _typestore(extra: tuple[tuple[str, str], ...]) -> Any:
    """Rosbags' ROS1 typestore with the bag's own message definitions ``(type, text)`` added.

    Built once per set of definitions: building a typestore takes about 0.1 s.
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    for msgtype, text in extra:
        store.register(get_types_from_msg(text, msgtype))
    return store


class _Cursor:
    """Little-endian ROS1 field reader that raises :class:`RecordingError` on short data."""

    def __init__(self, path: Path, raw: bytes | memoryview, where: str):
        self.path, self.raw, self.pos, self.where = path, memoryview(raw), 0, where

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.raw):
            raise RecordingError(self.path, f"{self.where}: message ends early (truncated or corrupt)")
        out = self.raw[self.pos : self.pos + n]
        self.pos += n
        return out

    def u32(self) -> int:
        return int(_U32.unpack(self.take(4))[0])

    def u8(self) -> int:
        return int(self.take(1)[0])

    def string(self) -> str:
        return bytes(self.take(self.u32())).decode("utf-8", errors="replace")


def parse_image(path: Path, raw: bytes | memoryview, where: str) -> dict[str, Any]:
    """The fields of a ROS1 sensor_msgs/Image (trailing bytes after ``data`` are ignored)."""
    c = _Cursor(path, raw, where)
    seq, sec, nsec = c.u32(), c.u32(), c.u32()
    c.string()  # frame_id
    height, width = c.u32(), c.u32()
    encoding = c.string()
    big_endian = bool(c.u8())
    step = c.u32()
    data = c.take(c.u32())
    return {
        "seq": seq,
        "stamp_s": sec + nsec * 1e-9,
        "stamp_ms": sec * 1e3 + nsec * 1e-6,
        "height": height,
        "width": width,
        "encoding": encoding,
        "big_endian": big_endian,
        "step": step,
        "data": data,
    }


class Ros1Recording(Recording):
    """An open ROS1 .bag recording."""

    def __init__(self, path: Path):
        from rosbags.rosbag1 import Reader

        self.path = path
        self._reader: Any = None
        self._fd = -1
        self._ts = _typestore(())
        try:
            self._reader = Reader(path)
            self._reader.open()
            self._fd = os.open(path, os.O_RDONLY)
        except Exception as error:  # rosbags' ReaderError and OS errors
            self.close()
            raise self.error(f"not a readable ROS1 bag ({type(error).__name__}: {error})") from error
        try:
            self._read_static()
        except RecordingError:
            self.close()
            raise
        except Exception as error:  # a corrupt chunk or record deep in rosbags
            self.close()
            raise self.error(f"corrupt ROS1 bag ({type(error).__name__}: {error})") from error

    def _first(self, connections: list[Any]) -> dict[str, Any]:
        """The first message of each topic, deserialized."""
        out: dict[str, Any] = {}
        if not connections:
            return out
        base = _typestore(())
        own = {(c.msgtype, c.msgdef.data) for c in connections if c.msgtype not in base.types}
        extra = tuple(sorted(own))
        self._ts = _typestore(extra)
        topics = {c.topic for c in connections}
        for conn, _t, raw in self._reader.messages(connections=connections):
            if conn.topic not in out:
                out[conn.topic] = self._ts.deserialize_ros1(raw, conn.msgtype)
                if len(out) == len(topics):
                    break
        return out

    def _read_info(self, connections: list[Any]) -> None:
        """Device and sensor camera info: one diagnostic_msgs/KeyValue message per key."""
        self.device_info, self.sensor_info = {}, {}
        if not connections:
            return
        for conn, _t, raw in self._reader.messages(connections=connections):
            m = INFO_TOPIC.match(conn.topic)
            if m is None or conn.msgtype != "diagnostic_msgs/msg/KeyValue":
                continue
            msg = self._ts.deserialize_ros1(raw, conn.msgtype)
            sensor = m.group(2)
            target = self.device_info if sensor is None else self.sensor_info.setdefault(int(sensor), {})
            target[str(msg.key)] = str(msg.value)

    def _read_static(self) -> None:
        conns = list(self._reader.connections)
        # message counts from the index rosbags read on open (its topics and message_count
        # properties recount every chunk's, twice, which took a third of opening a 300-frame bag)
        counts: dict[str, int] = {}
        for c in conns:
            counts[c.topic] = counts.get(c.topic, 0) + len(self._reader.indexes.get(c.id, ()))
        if not conns or not any(counts.values()):
            raise self.error("the bag holds no messages (empty recording)")
        topics = {c.topic: c for c in conns}
        if "/file_version" not in topics:
            raise self.error(
                "not a RealSense recording: no /file_version topic (topics: "
                + ", ".join(sorted(topics)[:8])
                + ")"
            )
        wanted = [
            c
            for c in conns
            if c.topic == "/file_version"
            or c.topic.endswith(("/info", "/info/camera_info"))
            or OPTION_TOPIC.match(c.topic)
            or _TF_TOPIC.search(c.topic)
        ]
        first = self._first(wanted)
        version = int(first["/file_version"].data)
        if version < MIN_FILE_VERSION:
            raise self.error(
                f"RealSense file version {version} is not supported (need >= {MIN_FILE_VERSION})"
            )
        self.file_version = version
        self._start_ns = int(self._reader.start_time)
        self.duration_ns = max(0, int(self._reader.end_time) - self._start_ns)

        streams: list[StreamSpec] = []
        self._image_conns: dict[str, tuple[StreamSpec, Any]] = {}
        for topic, conn in sorted(topics.items()):
            m = STREAM_TOPIC.match(topic)
            if not m or m.group(5) != "image/data":
                continue
            if conn.msgtype != "sensor_msgs/msg/Image":
                raise self.error(f"{topic}: frames of type {conn.msgtype} are not supported")
            sensor, kind, index = int(m.group(2)), StreamKind(m.group(3)), int(m.group(4))
            prefix = topic[: -len("image/data")]
            info, cam = first.get(prefix + "info"), first.get(prefix + "info/camera_info")
            if info is None or cam is None:
                raise self.error(f"{prefix}: stream has frames but no info or camera_info (truncated?)")
            fmt = ROS_ENCODINGS.get(str(info.encoding).lower())
            if fmt is None:
                raise self.error(f"{prefix}info: encoding {info.encoding!r} is not supported")
            try:
                model = Distortion.from_file(str(cam.distortion_model))
            except ValueError as error:
                raise self.error(f"{prefix}info/camera_info: {error}") from error
            coeffs = tuple(float(x) for x in cam.D)[:5]
            intr = StreamIntrinsics(
                int(cam.width),
                int(cam.height),
                float(cam.K[0]),
                float(cam.K[4]),
                float(cam.K[2]),
                float(cam.K[5]),
                model,
                coeffs + (0.0,) * (5 - len(coeffs)),
            )
            extrinsics = None
            for tf_topic, msg in first.items():
                tf = _TF_TOPIC.search(tf_topic)
                if tf and tf_topic.startswith(prefix + "tf/"):
                    r, t = msg.rotation, msg.translation
                    extrinsics = Extrinsics(
                        int(tf.group(1)),
                        quaternion_matrix(float(r.x), float(r.y), float(r.z), float(r.w)),
                        (float(t.x), float(t.y), float(t.z)),
                    )
            spec = StreamSpec(kind, index, sensor, int(info.fps), fmt, intr, extrinsics)
            streams.append(spec)
            self._image_conns[topic] = (spec, conn)
        for topic in sorted(topics):
            m = STREAM_TOPIC.match(topic)
            if m and m.group(5) == "info" and counts.get(topic[: -len("info")] + "image/data", 0) == 0:
                raise self.error(
                    f"stream {m.group(3)}_{m.group(4)} is recorded ({topic}) but has no frames "
                    "(the recording stopped before its first frame?)"
                )
        if not streams:
            raise self.error("no depth or colour frames in the recording")
        self.streams = tuple(streams)

        self._read_info([c for c in conns if INFO_TOPIC.match(c.topic)])
        self.depth_units_m = None
        depth_sensors = {s.sensor for s in streams if s.kind is StreamKind.DEPTH}
        for topic, msg in first.items():
            m = OPTION_TOPIC.match(topic)
            if m and m.group(3) == "Depth_Units" and (int(m.group(2)) in depth_sensors or not depth_sensors):
                self.depth_units_m = f32(float(msg.data))

    def _chunk(self, pos: int) -> bytes:
        """The decompressed records of the chunk at file offset ``pos``."""
        chunk = self._reader.chunks[pos]
        data = os.pread(self._fd, chunk.datasize, chunk.datapos)
        if len(data) != chunk.datasize:
            raise self.error(f"chunk at byte {pos} ends early (truncated)")
        if chunk.decompressor is lz4.frame.decompress:
            return lz4_frame_decompress(data)
        return chunk.decompressor(data)

    def frames(self, start_ns: int = 0) -> Iterator[RawFrame]:
        """Decoded frames in recording order (rosbags' order: by time, then connection).

        Reads the chunks itself (rosbags' index says where each message is): LZ4
        chunks are decompressed block by block, and the pixels are views of the
        decompressed chunk, so a frame is decoded with no copy of its pixels.
        """
        by_id = {conn.id: (topic, spec) for topic, (spec, conn) in self._image_conns.items()}
        indexes = [self._reader.indexes[cid] for cid in by_id]
        chunk_pos, chunk = -1, b""
        try:
            for entry in heapq.merge(*indexes):
                if int(entry.time) - self._start_ns < start_ns:
                    continue
                if entry.chunk_pos != chunk_pos:
                    chunk, chunk_pos = self._chunk(entry.chunk_pos), entry.chunk_pos
                conn_id, raw = message_at(chunk, entry.offset)
                topic, spec = by_id[conn_id]
                t = int(entry.time) - self._start_ns
                where = f"{topic} at {t * 1e-9:.3f} s"
                img = parse_image(self.path, raw, where)
                if (img["width"], img["height"]) != (spec.intrinsics.width, spec.intrinsics.height):
                    raise self.error(
                        f"{where}: image is {img['width']}x{img['height']}, the stream says "
                        f"{spec.intrinsics.width}x{spec.intrinsics.height}"
                    )
                data = unpack_rows(self.path, spec, img["data"], img["step"], img["big_endian"], where)
                yield RawFrame(spec, data, int(img["seq"]), float(img["stamp_ms"]), t)
        except RecordingError:
            raise
        except Exception as error:  # corrupt chunk, bad compression, short file
            raise self.error(
                f"corrupt ROS1 bag while reading frames ({type(error).__name__}: {error})"
            ) from error

    def joint_states(self, topic: str) -> list[tuple[int, tuple[float, ...]]]:
        """Joint positions [rad] recorded on ``topic`` (sensor_msgs/JointState), with their times [ns]."""
        conns = [c for c in self._reader.connections if c.topic == topic]
        out: list[tuple[int, tuple[float, ...]]] = []
        if not conns:
            return out
        try:
            for conn, t, raw in self._reader.messages(connections=conns):
                msg = self._ts.deserialize_ros1(raw, conn.msgtype)
                out.append((int(t - self._start_ns), tuple(float(x) for x in msg.position)))
        except Exception as error:  # corrupt messages deep in rosbags
            raise self.error(f"{topic}: corrupt joint states ({type(error).__name__}: {error})") from error
        return out

    def close(self) -> None:
        """Close the bag."""
        reader = getattr(self, "_reader", None)
        if reader is not None:
            with contextlib.suppress(Exception):  # a half-opened reader must not mask the real error
                reader.close()
            self._reader = None
        if getattr(self, "_fd", -1) >= 0:
            os.close(self._fd)
            self._fd = -1
